"""`photoimpostor bench skips`: the skip decisions of the reconstruction, each with and without in one run.

- Photos screened before SfM (reconstruct.screen): a hand-held walk of 40 photos around the torus
  (320x240), once as it is and once with 12 bad photos added (4 blurred, 2 too dark, 2 washed out,
  4 shot again a little softer), SfM with and without screening: time, and registration and median rotation error of
  the 40 good photos against their true poses (the clean walk's pair is left out by --quick).
- Matching restricted by order (sfm.choose_matcher picks sequential for an ordered capture of at
  least sfm.SEQUENTIAL_MIN_IMAGES frames): the walk with sequential matching (10 neighbours) against
  exhaustive; 40 frames, below that size, where it is measured to cost accuracy.
The other decisions are measured where their stage is: depth for fewer views and fewer reference
passes by the end-to-end benchmark, the wide-baseline retry by the reconstruct one.
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from capture import read_model
from capture.files import write_json
from reconstruct.evaluate import pose_errors
from reconstruct.sfm import SfmOptions, run_sfm
from sample_synthetic.synth import SynthSettings, synthesize

WALK_PHOTOS = 40
SIZE = (320, 240)


def _bad_photos(images: Path, names: list[str], out: Path, rng) -> list[str]:
    """12 bad photos made from the walk's, written beside copies of the good ones into `out`."""
    import cv2

    from capture.files import read_image, write_image

    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        write_image(out / name, read_image(images / name))
    picks = rng.choice(len(names), 12, replace=False)
    made = []
    for k, i in enumerate(picks):
        picture = read_image(images / names[i]).astype(np.float32)
        if k < 4:
            bad, kind = cv2.GaussianBlur(picture, (0, 0), 2.0), "blurred"
        elif k < 6:
            bad, kind = picture * 0.04, "dark"
        elif k < 8:
            bad, kind = 235 + picture * 0.06, "washed_out"
        else:
            bad, kind = cv2.GaussianBlur(picture, (0, 0), 0.5) * 1.05, "again"  # shot again, a little softer
        made.append(f"{kind}_{k}.png")
        write_image(out / made[-1], np.clip(bad, 0, 255).astype(np.uint8))
    return made


def _row(decision: str, setting: str, images: Path, names: list[str], truth, out: Path, options: SfmOptions) -> dict:
    t = time.perf_counter()
    stats = run_sfm(images, names, out, None, "estimate", options=options, progress=False)
    seconds = time.perf_counter() - t
    e = pose_errors(read_model(out / "model"), truth)
    row = {"decision": decision, "setting": setting, "seconds": seconds, "photos": len(names),
           "screened": len(stats.get("screened") or []), "screening_s": stats.get("screening_s"),
           "matcher": stats["matcher"],
           "registered": e["registered"], "of": e["images"],
           "rotation_median_deg": (e.get("relative_rotation_deg") or {}).get("median")}
    print(f"  {decision:<22} {setting:<34} {row['registered']:>3}/{row['of']} good photos registered, "
          f"median rotation {row['rotation_median_deg'] or float('nan'):.4f} deg, {seconds:.1f} s"
          + (f", {row['screened']} screened out" if row["screened"] else "")
          + (f" (screening {row['screening_s']:.2f} s)" if row["screening_s"] else ""), flush=True)
    return row


def bench_skips(out: Path, quick: bool = False, progress: bool = True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    walk = synthesize(out / "walk", SynthSettings(scene="torus", layout=f"handheld:{WALK_PHOTOS}", size=SIZE),
                      progress=progress)
    truth = read_model(walk.root / "sparse")
    names = sorted(v.name for v in walk)
    bad_dir = out / "walk_with_bad_photos"
    bad = _bad_photos(walk.root / "images", names, bad_dir, np.random.default_rng(7))
    sequential = SfmOptions(matcher="sequential")
    t0 = time.perf_counter()
    print("Skip decisions, with and without:", flush=True)
    rows = [
        _row("screening", "12 bad photos added, screened", bad_dir, names + bad, truth, out / "screened", sequential),
        _row("screening", "12 bad photos added, all kept", bad_dir, names + bad, truth, out / "unscreened",
             replace(sequential, screen_photos=False)),
    ]
    if not quick:  # what screening costs where it drops nothing
        rows += [_row("screening", "clean walk, screened", walk.root / "images", names, truth, out / "clean_screened",
                      sequential),
                 _row("screening", "clean walk, all kept", walk.root / "images", names, truth, out / "clean_unscreened",
                      replace(sequential, screen_photos=False))]
    rows += [
        _row("sequential matching", "sequential", walk.root / "images", names, truth,
             out / "sequential", sequential),
        _row("sequential matching", "exhaustive (auto, under 120 frames)", walk.root / "images", names, truth,
             out / "exhaustive", SfmOptions(matcher="exhaustive")),
    ]
    results = {"rows": rows, "size": list(SIZE), "wall_s": time.perf_counter() - t0}
    write_json(out / "bench_skips.json", results)
    return results


def skip_pairs(rows: list[dict]) -> list[tuple[dict, dict]]:
    """(with the skip, without it) pairs, in the order measured: each decision's rows come in twos."""
    return [(rows[i], rows[i + 1]) for i in range(0, len(rows) - 1, 2)]
