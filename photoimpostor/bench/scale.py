"""`photoimpostor bench scale`: a local Ray cluster against the in-process executor on this machine,
and SfM's time and memory against the number of photos.

Ray: two rows each, measured in the same run: the per-view depth of the torus octa:1 (18 views, true
poses), and a whole `run` of one small capture, where Ray adds its cost (shipping each task, a
worker's imports) and saves nothing on one object. The cluster's start is timed on its own. Peak
memory is the driver's; Ray's workers are other processes.

Large captures: hand-held walks around the torus of more and more photos (320x240, poses estimated,
sequential matching), mapped incrementally and in pieces merged (--mapper hierarchical): registered
photos, pose error, time and this process's peak memory (pycolmap runs in it).
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from capture import read_model
from capture.runtime.executor import RayExecutor
from capture.files import write_json
from reconstruct.mvs import dense_depth, photometric_paths
from sample_synthetic.synth import SynthSettings, synthesize

from .reconstruct import _sfm_row, _true_pose_work
from ..run import RunOptions, run


def _depth(work: Path, names: list[str], executor) -> tuple[float, dict]:
    shutil.rmtree(work / "mvs", ignore_errors=True)
    t = time.perf_counter()
    dense_depth(work, names, progress=False, executor=executor)
    return time.perf_counter() - t, {n: np.load(photometric_paths(work, n)[0]) for n in names}


def _large_capture_rows(out: Path, counts: tuple[int, ...], piece_images: int, progress: bool) -> list[dict]:
    from capture.runtime.measure import PeakMemory
    from reconstruct.pipeline import read_source
    from reconstruct.sfm import SfmOptions

    rows = []
    for count in counts:
        capture = out / f"handheld{count}"
        synthesize(capture, SynthSettings(scene="torus", layout=f"handheld:{count}", size=(320, 240)), progress=progress)
        src, truth = read_source(capture), read_model(capture / "sparse")
        for mapper in ("incremental", "hierarchical"):
            options = SfmOptions(matcher="sequential", mapper=mapper, hierarchical_piece_images=piece_images)
            with PeakMemory() as memory:
                row = _sfm_row(f"handheld:{count}", mapper, src.images_dir, src.names, truth,
                               out / "sfm" / f"handheld{count}_{mapper}", options)
            rows.append({**row, "mapper": mapper, "photos": count, "peak_rss_mb": memory.peak / 2 ** 20,
                         "piece_images": piece_images if mapper == "hierarchical" else None})
    return rows


def bench_scale(out: Path, quick: bool = False, progress: bool = True) -> dict:
    from reconstruct.pipeline import ReconstructOptions

    out.mkdir(parents=True, exist_ok=True)
    size = (320, 240) if quick else (640, 480)
    capture = out / f"torus_octa1_{size[0]}x{size[1]}"
    synthesize(capture, SynthSettings(scene="torus", layout="octa:1", size=size), progress=progress)
    work = _true_pose_work(capture, out / "mvs_work")
    names = sorted(name for _, name, _, _ in read_model(work / "sparse").images)
    small = out / "small_capture"
    synthesize(small, SynthSettings(scene="torus", layout="octa:1", size=(128, 96)), progress=progress)
    options = RunOptions(ReconstructOptions(proxy_faces=(500, 2000)), held_out=4, tune=False)

    in_process_s, in_process = _depth(work, names, None)
    t = time.perf_counter()
    cluster = RayExecutor(num_cpus=2)
    start_s = time.perf_counter() - t
    try:
        ray_s, on_ray = _depth(work, names, cluster)
        identical = all(np.array_equal(in_process[n], on_ray[n]) for n in names)
        runs = {}
        for label, executor in (("in-process", None), ("ray", cluster)):
            shutil.rmtree(out / f"run_{label}", ignore_errors=True)
            t = time.perf_counter()
            summary = run(small, out / f"run_{label}", options, progress=False, executor=executor)
            runs[label] = {"wall_s": time.perf_counter() - t,
                           "perpixel_psnr_interior": next(r["psnr_interior"] for r in summary["held_out"]["reconstruction"]
                                                          if r["method"] == "perpixel")}
    finally:
        cluster.close()
    print("SfM against the number of photos:", flush=True)
    large = _large_capture_rows(out, (30, 60) if quick else (40, 80, 160), 20 if quick else 40, progress)
    results = {"quick": quick, "cluster_start_s": start_s, "large_captures": large,
               "mvs": [{"executor": "in-process", "views": len(names), "size": list(size), "wall_s": in_process_s},
                       {"executor": "ray", "views": len(names), "size": list(size), "wall_s": ray_s,
                        "identical_to_in_process": identical}],
               "run": [{"executor": label, "size": [128, 96], **r} for label, r in runs.items()]}
    write_json(out / "bench_scale.json", results)
    _plot_large_captures(large, out / "sfm_vs_photos.png")
    print(f"  scale: depth of {len(names)} views at {size[0]}x{size[1]}: in process {in_process_s:.1f} s, Ray "
          f"{ray_s:.1f} s ({ray_s / in_process_s:.2f}x, identical: {identical}); cluster start {start_s:.1f} s; "
          f"run of a 128x96 capture: in process {runs['in-process']['wall_s']:.1f} s, Ray {runs['ray']['wall_s']:.1f} s",
          flush=True)
    return results


def _plot_large_captures(rows: list[dict], path: Path) -> None:
    """SfM time, peak memory and median rotation error against the number of photos, per mapper."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4))
    for mapper in sorted({r["mapper"] for r in rows}):
        mine = sorted((r for r in rows if r["mapper"] == mapper), key=lambda r: r["photos"])
        photos = [r["photos"] for r in mine]
        for ax, key in zip(axes, ("seconds", "peak_rss_mb", "rotation_median_deg")):
            ax.plot(photos, [r.get(key, np.nan) for r in mine], "o-", label=mapper)
    for ax, label in zip(axes, ("SfM seconds", "peak memory of the process (MB)", "median relative rotation error (deg)")):
        ax.set_xlabel("photos (hand-held walk, 320x240)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
