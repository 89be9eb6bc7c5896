"""`photoimpostor bench skips`: the skip decisions of the reconstruction and the renderers, each with and
without in one run.

- Photos screened before SfM (reconstruct.screen): a hand-held walk of 40 photos around the torus
  (320x240), once as it is and once with 12 bad photos added (4 blurred, 2 too dark, 2 washed out,
  4 shot again a little softer), SfM with and without screening: time, and registration and median rotation error of
  the 40 good photos against their true poses (the clean walk's pair is left out by --quick).
- Matching restricted by order (sfm.choose_matcher picks sequential for an ordered capture of at
  least sfm.SEQUENTIAL_MIN_IMAGES frames): the walk with sequential matching (10 neighbours) against
  exhaustive; 40 frames, below that size, where it is measured to cost accuracy.
- The renderers' skips, on the torus octa:1 at 320x240 baked twice, from its exact depth and from its
  reconstruction (given poses), judged at 4 held-out cameras midway between the references, frame
  times interleaved side by side (bench.impostor.interleaved_ms): perpixel's early outs
  (RenderOptions.perpixel.early_out), its candidates facing away skipped (perpixel.skip_facing_away),
  and, on the reconstruction (LODS) tuned by its own leave-one-out (photoimpostor.tune), the proxy LOD
  tuned for perpixel and refine against the largest: held-out cameras the tuning never saw (--quick:
  the exact-depth bundle alone).
- The fewest reference views (photoimpostor.tune), on a video-like hand-held walk of VIDEO_FRAMES
  frames around the torus (320x240, exact depth): the bundle with every view against the one tuning
  cuts at VIEWS_TARGET_DB, and what the default target keeps from the same measurements; bytes on
  disk and on the GPU, the time to load and upload the bundle, and the error at held-out cameras
  midway between the cut bundle's neighbouring views (the hardest places for it; --full only).
- Leave-one-out's fold bakes taking each source's LODs and shells made once per process (capture.runtime.memo; tuning bakes
  ten bundles of one source) against made again in every fold, on the exact-depth capture (--quick: one
  fold) and (--full) the reconstruction: time, and union PSNR, which must not move.
- Scoring a render (impostor.metrics.compare, for every row of every tuning and leave-one-out fold): SSIM
  from one map on the union's padded bounding box against a map per mask on the whole image, as it was:
  seconds a compare, and the SSIMs, which must be equal.
- The reference stage's per-pixel sweep (mvs.refine_around) in the bands of rows its prior's pixels fill,
  each cropped to their columns, against over the whole photo, around the exact-depth capture's own depth in 4 views: seconds, and the depths,
  which must agree to float rounding.
- Tuning's folds (photoimpostor.tune) with the photos and renders at half their size against at full size
  (tuning's), on the exact-depth capture and (--full) one at 640x480: time, the choices, and the half-size
  choices' union PSNR in the full-size folds against the full-size choices'. Not taken: it changed them.
- The proxy stage's error-budget search (reconstruct.proxy.smallest_within) decimating each candidate from the
  smallest level within the budget found so far, against from the whole surface every step: time, and
  the level found (triangles, Chamfer), on the exact-depth capture's surface and (--full) the
  reconstruction's, at PROXY_BUDGETS (--quick: the first, on the scene's mesh).
The other decisions are measured where their stage is: depth for fewer views and fewer reference
passes by the end-to-end benchmark, the wide-baseline retry and fewer MVS planes where the sparse points
bound the depth by the reconstruct one.
"""
from __future__ import annotations

import json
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
HELD_OUT = 4
LODS = (2000, 8000, 32000)
VIDEO_FRAMES = 120
VIEWS_TARGET_DB = 0.5  # a looser target than tune's default, for the smaller bundle it buys
PROXY_BUDGETS = (0.003, 0.0015)  # Chamfer, of the bounding-box diagonal: about 400 and 1300 triangles on the demo
TUNING_HALF_SIZE = 0.5  # tuning's folds judged at this much of the photos' size: the skip measured, not taken
TIMING_ROUNDS = 20  # per held-out camera: the same options timed twice differed by 10 % over 10 rounds of one
# (decision, method, (setting, options changed) with the skip, the same without it), changed from
# the options `run` judges the method with (run.render_rows); LARGEST: the bundle's largest LOD
LARGEST = "largest"
RENDER_SKIPS = (
    ("perpixel early out", "perpixel", ("on (default)", {}), ("off", {"perpixel.early_out": False})),
    ("perpixel facing-away candidates", "perpixel", ("skipped (default)", {}),
     ("looked up", {"perpixel.skip_facing_away": False})),
)
# on the reconstruction, tuned (photoimpostor.tune): the LOD its folds chose against the largest
LOD_SKIPS = tuple(("proxy LOD tuned", m, ("tuned (default)", {}), ("largest", {"proxy_faces": LARGEST}))
                  for m in ("perpixel", "refine"))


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
    render_rows = _render_skips(out / "render", quick, progress)
    from ..tune import FOLDS

    fold_rows = _fold_skips(out / "render" / "capture", out / "folds", 1 if quick else FOLDS)
    if not quick:
        fold_rows += _fold_skips(out / "render" / "work", out / "folds_reconstructed", FOLDS)
    budgets = PROXY_BUDGETS[:1] if quick else PROXY_BUDGETS
    proxy_rows = _budget_skips(out / "render" / "capture" / "gt" / "mesh.ply", "the scene's mesh", budgets)
    if not quick:
        proxy_rows += _budget_skips(out / "render" / "work" / "mesh" / "surface.ply", "the reconstruction", budgets)
    scoring_rows = _scoring_skips(out / "render", out / "scoring")
    tuning_rows = _tuning_scale_skips(out / "render" / "capture", out / "tuning_scale")
    sweep_rows = _sweep_box_skips(out / "render" / "capture")
    if not quick:  # photos twice as large
        big = synthesize(out / "tuning_scale_640", SynthSettings(scene="torus", layout="octa:1", size=(640, 480)),
                         progress=progress)
        tuning_rows += _tuning_scale_skips(big.root, out / "tuning_scale_640" / "folds")
    results = {"rows": rows, "render_rows": render_rows, "fold_rows": fold_rows, "proxy_rows": proxy_rows,
               "scoring_rows": scoring_rows, "tuning_rows": tuning_rows, "sweep_rows": sweep_rows, "size": list(SIZE)}
    if not quick:
        results["views"] = _views_skip(out / "views", progress)
    results["wall_s"] = time.perf_counter() - t0
    write_json(out / "bench_skips.json", results)
    return results


def _render_skips(out: Path, quick: bool, progress: bool) -> list[dict]:
    """RENDER_SKIPS on an exact-depth and a reconstructed bundle of one capture, LOD_SKIPS on the latter
    (`quick`: the exact-depth bundle alone, timed over fewer rounds): rows in (with, without) pairs,
    each with its held-out figures and its frame time measured interleaved with its pair's."""
    from impostor.bake import bake
    from impostor.bundle import read_bundle
    from impostor.methods import with_options
    from reconstruct.pipeline import ReconstructOptions, reconstruct

    from .impostor import interleaved_ms
    from ..heldout import score, synthetic_cases
    from ..run import render_rows
    from ..tune import tune

    capture = synthesize(out / "capture", SynthSettings(scene="torus", layout="octa:1", size=SIZE), progress=progress)
    bundles = {}
    if not quick:
        # LODs past the default 8000 faces: where the views cannot tell a finer proxy, tuning keeps a coarser one
        reconstruct(capture.root, out / "work", ReconstructOptions(poses="given", proxy_faces=LODS), progress=progress)
        tune(out / "work", bake(out / "work", out / "work" / "bundle", progress=False), progress=False)
        reconstructed = read_bundle(out / "work" / "bundle")  # with its tuned options (and views)
        bundles["reconstructed"] = (reconstructed, out / "work", RENDER_SKIPS + LOD_SKIPS)
    bundles["exact depth"] = (bake(capture.root, out / "exact_bundle", progress=False), None, RENDER_SKIPS)
    rows = []
    for kind, (bundle, work, skips) in bundles.items():
        cases = synthetic_cases(capture.root, work, out / f"held_out_{kind.replace(' ', '_')}", HELD_OUT,
                                [v.name for v in bundle.views])
        usual = dict(render_rows(bundle, ("perpixel", "refine")))  # the options run judges each with
        largest = bundle.proxy().faces
        for decision, method, *settings in skips:
            pair = [(name, with_options(usual[method], {k: largest if v == LARGEST else v for k, v in changed.items()}))
                    for name, changed in settings]
            figures = score(bundle, cases, [(method, options) for _, options in pair])[0]
            per_case = interleaved_ms({(name, c.name): (bundle, c.camera, c.pose, method, options)
                                       for name, options in pair for c in cases},
                                      rounds=TIMING_ROUNDS // 2 if quick else TIMING_ROUNDS)
            ms = {name: float(np.mean([per_case[(name, c.name)] for c in cases])) for name, _ in pair}
            for (name, options), f in zip(pair, figures):
                rows.append({"decision": decision, "method": method, "setting": name, "bundle": kind,
                             "frame_ms": ms[name], "proxy_faces": f["lods"], "psnr_interior": f["psnr_interior"],
                             "psnr_union": f["psnr_union"], "iou": f["iou"]})
            a, b = rows[-2:]
            print(f"  {kind:<13} {decision} ({method}): {a['setting']} {a['psnr_interior']:.2f} dB, "
                  f"{a['frame_ms']:.1f} ms; {b['setting']} {b['psnr_interior']:.2f} dB, {b['frame_ms']:.1f} ms: "
                  f"{a['frame_ms'] / b['frame_ms']:.3f}x the time, {a['psnr_interior'] - b['psnr_interior']:+.3f} dB",
                  flush=True)
    return rows


def _fold_skips(source: Path, out: Path, folds: int) -> list[dict]:
    """The first `folds` of tuning's leave-one-out folds of `source` (its rows) with each source's LODs and shells
    made once per process (capture.runtime.memo: what run's bake before tuning made, the folds take)
    against made again in every fold: the time, and the figures, which must not move."""
    from capture.runtime import memo
    from impostor.bake import bake

    from ..heldout import leave_one_out_cases
    from ..run import render_rows
    from ..tune import FIRST_FOLD, METHOD_CHOICES

    rows = render_rows(bake(source, out / "bundle", progress=False), METHOD_CHOICES)
    measured = []
    for setting in ("made once (default)", "made in every fold"):
        t, figures = time.perf_counter(), []
        for k in range(folds):  # fold by fold, as leave_one_out_cases picks them, so the memo can be emptied between
            if setting == "made in every fold":
                memo.forget()
            figures.append(leave_one_out_cases(source, 1, rows, first=FIRST_FOLD + k)[1])
        measured.append({"decision": "fold bakes: LODs and shells", "setting": setting, "source": source.name,
                         "folds": folds,
                         "seconds": time.perf_counter() - t,
                         "methods": {m: float(np.mean([f[i]["psnr_union"] for f in figures]))
                                     for i, (m, _) in enumerate(rows)}})
    a, b = measured
    print(f"  fold bakes of {source.name}, LODs and shells {a['setting']} {a['seconds']:.1f} s, {b['setting']} "
          f"{b['seconds']:.1f} s: {a['seconds'] / b['seconds']:.3f}x the time, union PSNR change "
          + ", ".join(f"{m} {a['methods'][m] - b['methods'][m]:+.3f} dB" for m in a["methods"]), flush=True)
    return measured


def _scoring_skips(render_dir: Path, out: Path, repeats: int = 5) -> list[dict]:
    """Scoring a render (impostor.metrics.compare, what tuning and leave-one-out do for every row of every
    fold): SSIM from one map on the union's padded box against a map per mask on the whole image (as it
    was), on _render_skips' exact-depth bundle's perpixel renders at its held-out cameras; seconds a
    compare (best of `repeats`), and the SSIMs, which must be equal."""
    from impostor.bundle import read_bundle
    from impostor.methods import RenderOptions
    from impostor.metrics import compare, interior_mask, ssim
    from impostor.render import render

    from ..heldout import synthetic_cases

    bundle = read_bundle(render_dir / "exact_bundle")
    cases = synthetic_cases(render_dir / "capture", None, out, HELD_OUT, [v.name for v in bundle.views])
    pairs = []
    for case in cases:
        r = render(bundle, case.camera, case.pose, "perpixel", RenderOptions())
        pairs.append((case.image, np.where(case.mask, 1.0, 0.0), r.color, np.where(r.depth > 0, 1.0, 0.0)))

    def by_mask(gt_color, gt_depth, color, depth):
        gm, m = gt_depth > 0, depth > 0
        gtc, c = np.where(gm[..., None], gt_color, 0.0), np.where(m[..., None], color, 0.0)
        return {"ssim_interior": ssim(gtc, c, interior_mask(gm, m)), "ssim_union": ssim(gtc, c, gm | m)}

    rows = []
    for setting, scoring in (("one map on the union's box (default)", compare),
                             ("a map per mask, whole image (before)", by_mask)):
        best, figures = np.inf, None
        for _ in range(repeats):
            t = time.perf_counter()
            figures = [scoring(*pair) for pair in pairs]
            best = min(best, (time.perf_counter() - t) / len(pairs))
        rows.append({"decision": "scoring: SSIM", "setting": setting, "seconds": best,
                     "ssim_union": float(np.mean([f["ssim_union"] for f in figures])),
                     "ssim_interior": float(np.mean([f["ssim_interior"] for f in figures]))})
    a, b = rows
    print(f"  scoring a {SIZE[0]}x{SIZE[1]} render: {a['setting']} {a['seconds'] * 1e3:.1f} ms (compare's every "
          f"figure), {b['setting']} {b['seconds'] * 1e3:.1f} ms (its SSIMs alone); SSIM change "
          f"{a['ssim_union'] - b['ssim_union']:+.2e} union, {a['ssim_interior'] - b['ssim_interior']:+.2e} interior",
          flush=True)
    return rows


def _sweep_box_skips(source: Path, views: int = 4) -> list[dict]:
    """The reference stage's per-pixel sweep (mvs.refine_around, its options) around each view's depth of
    `source`, in bands cropped to the prior's pixels (their windows' reach included) against over the whole
    photo (mvs._sweep_around, as it was), for the first `views` depth views and their neighbours:
    seconds, and how far the two depths lie apart (the most, relative) and on how many pixels one
    has a depth the other does not, which must be all but none."""
    from capture import read_capture, read_model
    from reconstruct.mvs import (MvsOptions, _sweep_around, default_device, object_points, refine_around,
                                 select_neighbours, view_geometry)
    from reconstruct.reference import ReferenceOptions

    capture = read_capture(source)
    model = object_points(read_model(source / "sparse"))
    options, mvs = ReferenceOptions(), MvsOptions()
    settings = replace(mvs, min_ncc=options.min_ncc)
    device = default_device()
    names = sorted(v.name for v in capture if v.has("depth"))[:views]
    picture = {v.name: v.image[..., :3].astype(np.float32) / 255 for v in capture}
    cases = []
    for name in names:
        view = capture[name]
        others = [(picture[o],) + view_geometry(model, o) for o in select_neighbours(model, name, mvs.neighbours)]
        cases.append((picture[name], view_geometry(model, name), others, view.depth.astype(np.float64)))
    rows, depths = [], {}
    for setting, sweep in (("the prior's bands (default)", refine_around), ("the whole photo (before)", _sweep_around)):
        t, depths[setting], covered = time.perf_counter(), [], []
        for image, (K, R, tv), others, prior in cases:
            depth, _ = sweep(image, K, R, tv, others, prior, options.span, options.steps, settings, device)
            depths[setting].append(depth)
            covered.append(float((prior > 0).mean()))
        rows.append({"decision": "reference sweep", "setting": setting, "source": source.name,
                     "seconds": time.perf_counter() - t, "views": len(cases), "prior_share": float(np.mean(covered))})
    a, b = depths.values()
    both = [(x > 0) & (y > 0) for x, y in zip(a, b)]
    rows[0]["largest_relative_change"] = max(float((np.abs(x - y)[m] / y[m]).max(initial=0)) for x, y, m in zip(a, b, both))
    rows[0]["pixels_changed"] = int(sum(((x > 0) != (y > 0)).sum() for x, y in zip(a, b)))
    rows[0]["pixels"] = int(sum((x > 0).sum() for x in b))
    print(f"  reference sweep of {len(cases)} views of {source.name} (prior on {100 * rows[0]['prior_share']:.0f} % "
          f"of the pixels): the prior's bands {rows[0]['seconds']:.1f} s, the whole photo {rows[1]['seconds']:.1f} s: "
          f"{rows[0]['seconds'] / rows[1]['seconds']:.3f}x the time; depths apart by {rows[0]['largest_relative_change']:.1e} "
          f"at most, {rows[0]['pixels_changed']} of {rows[0]['pixels']} pixels with a depth in one only", flush=True)
    return rows


def _tuning_scale_skips(source: Path, out: Path) -> list[dict]:
    """Tuning's settings folds (photoimpostor.tune: GRID on every LOD, its two folds) with the photos and
    renders at TUNING_HALF_SIZE of their size against at their full size (tuning's), on an exact-depth
    capture: the time, the settings and method each chooses, and what the half-size choices score in
    the full-size folds against the full-size ones (union dB, per method: 0 where they choose alike)."""
    from impostor.bake import bake
    from impostor.methods import with_options

    from ..heldout import leave_one_out_cases
    from ..tune import FIRST_FOLD, FOLDS, METHOD_CHOICES, choices, settings_trials

    bundle = bake(source, out / "bundle", progress=False)
    base, trials = settings_trials(bundle)
    rows = [(m, with_options(base[m], s)) for m, s in trials]
    measured = []
    for setting, scale in ((f"photos at {TUNING_HALF_SIZE:g} of their size (not taken)", TUNING_HALF_SIZE),
                           ("full size (default)", 1.0)):
        t = time.perf_counter()
        results = leave_one_out_cases(source, FOLDS, rows, first=FIRST_FOLD, case_scale=scale, ceiling=False)[1]
        seconds = time.perf_counter() - t
        table, _, chosen, method = choices(trials, results)
        measured.append({"decision": "tuning: the folds' size", "setting": setting, "source": source.name,
                         "photo_size": list(bundle.image_size), "scale": scale,
                         "seconds": seconds, "chosen": chosen, "method": method, "table": table})
    full = {(r["method"], json.dumps(r["setting"], sort_keys=True)): r["psnr_union"] for r in measured[1]["table"]}
    for row in measured:  # each choice's union PSNR in the full-size folds
        row["methods"] = {m: full[(m, json.dumps(row["chosen"][m], sort_keys=True))] for m in METHOD_CHOICES}
    a, b = measured
    print(f"  tuning's folds of {source.name}, {a['setting']} {a['seconds']:.1f} s, {b['setting']} {b['seconds']:.1f} s: "
          f"{a['seconds'] / b['seconds']:.3f}x the time; method {a['method']} / {b['method']}, full-size union PSNR "
          f"of the choices " + ", ".join(f"{m} {a['methods'][m] - b['methods'][m]:+.3f} dB" for m in METHOD_CHOICES),
          flush=True)
    return measured


def _budget_skips(surface: Path, source: str, budgets) -> list[dict]:
    """The error-budget search on the closed `surface` (of `source`) at each of `budgets`, each candidate
    decimated from the best level found so far (the default) and from the surface every step: rows in pairs."""
    from capture.mesh import read_mesh, surface_samples
    from reconstruct.proxy import _SAMPLES, smallest_within

    closed = read_mesh(surface)
    points, _ = surface_samples(closed, _SAMPLES)
    rows = []
    for budget in budgets:
        for setting, from_best in (("from the best level found (default)", True), ("from the surface every step", False)):
            t = time.perf_counter()
            found = smallest_within(closed, points, budget, from_best)
            rows.append({"decision": "proxy budget search", "setting": setting, "source": source,
                         "source_triangles": len(closed.faces), "budget": budget, "seconds": time.perf_counter() - t,
                         "triangles": len(found[0].faces) if found else None,
                         "chamfer": found[1]["chamfer"] if found else None})
        a, b = rows[-2:]
        print(f"  proxy budget {budget} on {a['source']} ({a['source_triangles']} triangles): {a['setting']} "
              f"{a['seconds']:.1f} s, {a['triangles']} triangles; {b['setting']} {b['seconds']:.1f} s, "
              f"{b['triangles']} triangles: {a['seconds'] / b['seconds']:.3f}x the time", flush=True)
    return rows


def _views_skip(out: Path, progress: bool) -> dict:
    """Every reference view against the fewest within VIEWS_TARGET_DB (see the module docstring)."""
    from impostor.bake import bake
    from impostor.bundle import bundle_bytes, read_bundle
    from impostor.frame import centred
    from impostor.gl import gl_renderer

    from ..heldout import score, synthetic_cases
    from ..run import render_rows
    from ..tune import METHOD_CHOICES, VIEWS_TOLERANCE_DB, fewest_reference_views, tune

    capture = synthesize(out / "capture", SynthSettings(scene="torus", layout=f"handheld:{VIDEO_FRAMES}", size=SIZE),
                         progress=progress)
    tunings = {}
    for name, target in (("every view", None), (f"target {VIEWS_TARGET_DB} dB", VIEWS_TARGET_DB)):
        folder = out / name.replace(" ", "_")
        tunings[name] = tune(capture.root, bake(capture.root, folder, progress=False), progress, views_tolerance_db=target)
    cut = tunings[f"target {VIEWS_TARGET_DB} dB"]["reference_views"]
    bundles = {name: read_bundle(out / name.replace(" ", "_")) for name in tunings}
    # the default target's choice, replayed on the same measurements (rows per count, in METHOD_CHOICES order)
    replay = {}
    for r in cut["measured"]:
        replay.setdefault(r["views"], []).append(r)
    every_view = {r["method"]: {"psnr_union": r["psnr_union"] - r["union_change_db"]} for r in cut["measured"]}
    default_kept, _ = fewest_reference_views(cut["offered"], every_view, replay.get, VIEWS_TOLERANCE_DB)
    cases = synthetic_cases(capture.root, None, out / "held_out", HELD_OUT,
                            [v.name for v in bundles[f"target {VIEWS_TARGET_DB} dB"].views])
    load_s, gpu = {name: [] for name in bundles}, {}
    for _ in range(2):  # read and upload, in turn: the faster of two each
        for name, bundle in bundles.items():
            t = time.perf_counter()
            uploaded = centred(read_bundle(bundle.root))  # held while measured: its GL objects go with it
            gpu[name] = gl_renderer(uploaded).resident_bytes()
            load_s[name].append(time.perf_counter() - t)
    rows = []
    for name, bundle in bundles.items():
        figures = score(bundle, cases, render_rows(bundle, METHOD_CHOICES))[0]
        rows.append({"setting": name, "views": len(bundle.views), "disk_bytes": bundle_bytes(bundle.root),
                     "gpu_bytes": gpu[name], "load_s": min(load_s[name]),
                     "methods": {f["method"]: {k: f[k] for k in ("psnr_interior", "psnr_union", "iou", "ms_per_frame")}
                                 for f in figures}})
        print(f"  fewest reference views, {name}: {len(bundle.views)} views, {rows[-1]['disk_bytes'] / 1e6:.1f} MB on "
              f"disk, {gpu[name] / 1e6:.1f} MB on the GPU, loaded in {rows[-1]['load_s']:.2f} s; held out: "
              + ", ".join(f"{f['method']} {f['psnr_interior']:.2f} / {f['psnr_union']:.2f} dB" for f in figures),
              flush=True)
    return {"frames": VIDEO_FRAMES, "target_db": VIEWS_TARGET_DB, "default_target_db": VIEWS_TOLERANCE_DB,
            "default_target_keeps": default_kept, "measured": cut["measured"], "rows": rows}


def skip_pairs(rows: list[dict]) -> list[tuple[dict, dict]]:
    """(with the skip, without it) pairs, in the order measured: each decision's rows come in twos."""
    return [(rows[i], rows[i + 1]) for i in range(0, len(rows) - 1, 2)]
