"""`photoimpostor bench scale`: a local Ray cluster against the in-process executor on this machine.

Two rows each, measured in the same run: the per-view depth of the torus octa:1 (18 views, true
poses), and a whole `run` of one small capture, where Ray adds its cost (shipping each task, a
worker's imports) and saves nothing on one object. The cluster's start is timed on its own. Peak
memory is the driver's; Ray's workers are other processes.
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from capture import read_model
from capture.executor import RayExecutor
from capture.files import write_json
from reconstruct.mvs import dense_depth, photometric_paths
from sample_synthetic.synth import SynthSettings, synthesize

from .bench_reconstruct import _true_pose_work
from .run import RunOptions, run


def _depth(work: Path, names: list[str], executor) -> tuple[float, dict]:
    shutil.rmtree(work / "mvs", ignore_errors=True)
    t = time.perf_counter()
    dense_depth(work, names, progress=False, executor=executor)
    return time.perf_counter() - t, {n: np.load(photometric_paths(work, n)[0]) for n in names}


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
    results = {"quick": quick, "cluster_start_s": start_s,
               "mvs": [{"executor": "in-process", "views": len(names), "size": list(size), "wall_s": in_process_s},
                       {"executor": "ray", "views": len(names), "size": list(size), "wall_s": ray_s,
                        "identical_to_in_process": identical}],
               "run": [{"executor": label, "size": [128, 96], **r} for label, r in runs.items()]}
    write_json(out / "bench_scale.json", results)
    print(f"  scale: depth of {len(names)} views at {size[0]}x{size[1]}: in process {in_process_s:.1f} s, Ray "
          f"{ray_s:.1f} s ({ray_s / in_process_s:.2f}x, identical: {identical}); cluster start {start_s:.1f} s; "
          f"run of a 128x96 capture: in process {runs['in-process']['wall_s']:.1f} s, Ray {runs['ray']['wall_s']:.1f} s",
          flush=True)
    return results
