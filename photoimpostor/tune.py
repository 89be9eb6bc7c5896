"""Render options measured per bundle: leave-one-out on the capture's own photos picks, for each method
(its settings in GRID, on each proxy LOD), the setting with the best mean union PSNR and writes it to
the bundle (bundle.TUNED), where `impostor.render` takes it for the options a caller leaves None.

Union, not interior PSNR: the interior is where both masks agree, so a setting that leaves holes
drops its worst pixels from it (refine without its fallback gains interior dB that way on the torus).
Why per bundle: what suits `refine` depends on the depth. On the 66-view torus (one reconstruction,
8 held-out cameras) 4 candidate views gave 32.80 / 27.86 dB interior / union against 32.53 / 27.31
with the reconstruction defaults, and dropping the fallback cost union dB in leave-one-out; on
templeSparseRing's first four leave-one-out folds no fallback gave 25.70 / 19.38 dB against 25.27 /
19.17. The folds tuned on are photos other than those that `run` and `evaluate --leave-one-out 4`
score (the 5th and 6th in their spread order), so the figures reported are not the ones the choice
was made on.

The same folds choose each method's proxy LOD (the skip of faces a scene does not need): the coarsest
whose union PSNR is within LOD_TOLERANCE_DB of the method's best row, at that row's other settings.
Measured, not predicted from the proxy's geometric error: on the 320x240 torus the coarsest LOD whose
mean error projects under a pixel (impostor.views.coarsest_lod, the viewer's automatic LOD) cost
perpixel 1.1-2.4 dB (a first version of `bench skips`).

Then the fewest reference views (the skip of views a scene does not need; the bundle's bytes on disk
and on the GPU go with them): bundles of the first 2/3, 1/2 and 1/3 of the photos in leave-one-out's
spread order (heldout.spread_order, down to MIN_REFERENCE_VIEWS), each judged by the same folds
among its own views at every method's tuned setting, against every view; the fewest whose union PSNR
stays within the target (VIEWS_TOLERANCE_DB, `run --views-tolerance`) for every method is kept and the
bundle baked again with it. A fold's photo must be in the view set it is left out of: picking the set
without it (greedy coverage of the rest) fills the hole it leaves with its neighbours, which made
9 of the demo's 18 views look free (+0.00 dB in the folds) while the run's held-out cameras (midway
between the 9) scored 3.3-3.9 dB under the 18-view bundle's.
Measured with exact depth at 320x240 (one-off): 2/3 of the views cost 0.2 dB union on the torus
octa:2 (66 views), 0.6 dB on a hand-held walk of 40 and up to 0.4 dB on one of 120: views are
seldom free, and the default target keeps all of them on every capture we have.

The same folds choose the renderer the bundle is drawn with by default (render, view, turntable): of
vdtm, perpixel and refine (at its tuned setting), the fastest whose union PSNR is within
METHOD_TOLERANCE_DB of the best: refine where its march pays for its frame time, a cheaper renderer
where parallax is small enough that it loses little. Frame times are measured too, not assumed: on
llvmpipe perpixel drew the demo's folds faster than vdtm (344 against 408 ms).
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from capture.files import write_json

GRID = {"refine": [{"refine.candidates": c, "refine.fallback": f} for c in (3, 4) for f in (True, False)]}
METHOD_CHOICES = ("vdtm", "perpixel", "refine")  # mesh needs a source mesh and is no impostor
METHOD_TOLERANCE_DB = 0.3  # union PSNR a faster renderer may lose and still be chosen
LOD_TOLERANCE_DB = 0.1     # union PSNR a coarser proxy may lose against the method's best and be chosen
VIEWS_TOLERANCE_DB = 0.1   # union PSNR fewer reference views may cost each method and be kept (the default
                           # target: no measured loss; a larger one trades dB for a smaller bundle)
VIEW_FRACTIONS = (2 / 3, 1 / 2, 1 / 3)  # of the bundle's views: the counts tried, in turn, until one costs more
FOLDS = 2
FIRST_FOLD = 4   # the spread order's first four photos are the scored ones
# the folds judge the photos at full size: at half size (bench skips, not taken) the temple, the demo and
# monstree chose alike at 0.60-0.62x the time, but the 640x480 torus chose refine on 500 faces, not 2000
# (-0.33 dB union at full size), and the 320x240 one vdtm over refine
MIN_REFERENCE_VIEWS = FIRST_FOLD + FOLDS + 2  # the folds, the photos before them, and two left in a fold's bundle


def tune(work, bundle, progress: bool = True, executor=None,
         views_tolerance_db: float | None = VIEWS_TOLERANCE_DB) -> dict:
    """Leave-one-out over GRID on `work`'s photos for `bundle` (baked from `work` with bake's defaults);
    then the fewest reference views within `views_tolerance_db` (fewest_reference_views; None: every
    view), and the bundle baked again with them where that changes its views. Writes bundle.TUNED next
    to its manifest (read the bundle again for its options) and returns the same record: what was
    measured and chosen, or {"skipped": reason} when the capture has too few reference views for folds
    unseen by the scoring."""
    from impostor.bundle import TUNED, manifest_digest
    from impostor.methods import with_options

    from .heldout import TooFewViews, fold_seconds, leave_one_out_cases, spread_order

    work, root = Path(work), Path(bundle.root)
    base, trials = settings_trials(bundle)
    try:
        cases, results, _ = leave_one_out_cases(work, FOLDS, [(m, with_options(base[m], s)) for m, s in trials],
                                                progress, first=FIRST_FOLD, executor=executor, ceiling=False)
    except TooFewViews as e:  # the defaults stay
        return {"skipped": str(e)}
    measured, best, chosen, method = choices(trials, results)
    record = {"render_options": chosen, "method": method, "folds": [c.name for c in cases], "measured": measured,
              "seconds": {"settings": fold_seconds(results)}}
    if views_tolerance_db is not None:
        order = spread_order(work)
        tuned_rows = [(m, with_options(base[m], chosen[m])) for m in METHOD_CHOICES]

        def measure(count):
            try:
                scored = leave_one_out_cases(work, FOLDS, tuned_rows, progress, first=FIRST_FOLD, executor=executor,
                                             views=order[:count], ceiling=False)[1]
            except TooFewViews:  # near-duplicates leave a fold too few views: not measurable, so not taken
                return None
            record["seconds"][f"{count} views"] = fold_seconds(scored)
            return scored

        kept, trials = fewest_reference_views(len(order), best, measure, views_tolerance_db)
        record["reference_views"] = {"kept": kept, "offered": len(order), "left_out": order[kept:],
                                     "tolerance_db": views_tolerance_db, "measured": trials}
        size_left_out = len(bundle.provenance.get("left_out_for_image_size", []))
        if kept < len(order) or len(bundle.views) + size_left_out < len(order):  # fewer, or all again
            t = time.perf_counter()
            bake_in_place(work, root, exclude=tuple(order[kept:]), progress=progress)
            record["seconds"]["bake again"] = {"bake": round(time.perf_counter() - t, 3)}
    write_json(root / TUNED, {"manifest_sha256": manifest_digest(root), **record})
    return record


def settings_trials(bundle) -> tuple[dict, list[tuple[str, dict]]]:
    """The render options run judges each of METHOD_CHOICES with, untuned (by method), and the
    (method, setting) pairs tuning measures: GRID on each proxy LOD."""
    from .run import render_rows

    base = dict(render_rows(replace(bundle, tuned={}), METHOD_CHOICES))
    lods = sorted(p.faces for p in bundle.proxies)
    return base, [(method, {**setting, "proxy_faces": faces}) for method in METHOD_CHOICES
                  for setting in GRID.get(method, [{}]) for faces in lods]


def choices(trials: list[tuple[str, dict]], results: list[dict]) -> tuple[list[dict], dict, dict, str]:
    """From leave_one_out_cases' results for `trials`: the rows measured, each method's best row
    (fewest_faces), its setting, and the method chosen (choose_method)."""
    measured = [{"method": method, "setting": setting,
                 **{k: r[k] for k in ("psnr_interior", "psnr_union", "iou", "ms_per_frame")}}
                for (method, setting), r in zip(trials, results)]
    best = {method: fewest_faces([m for m in measured if m["method"] == method]) for method in METHOD_CHOICES}
    return measured, best, {method: best[method]["setting"] for method in METHOD_CHOICES}, choose_method(best)


def bake_in_place(work, root, **options):
    """impostor.bake.bake(work, root, **options) as one step: baked into a folder beside `root` that
    starts as a copy of it (hard links: a textured mesh a bake without one keeps, the source mesh),
    then swapped in, so a crash leaves the old bundle or the new one, never a mix. What only held
    for the old manifest (bundle.TUNED, run's stamp) is not carried over."""
    import os
    import shutil

    from impostor.bake import bake
    from impostor.bundle import TUNED

    from .run import RUN_STAMP

    root = Path(root)
    fresh, old = root.with_name(f".{root.name}.baking"), root.with_name(f".{root.name}.old")
    if not root.is_dir() and old.is_dir():  # a crash between the two renames below: the old one back
        os.replace(old, root)
    shutil.rmtree(fresh, ignore_errors=True)
    shutil.rmtree(old, ignore_errors=True)
    if root.is_dir():
        shutil.copytree(root, fresh, copy_function=os.link,
                        ignore=lambda folder, names: [n for n in names if n in (TUNED, RUN_STAMP)])
    bake(work, fresh, **options)
    if root.is_dir():
        os.replace(root, old)
    os.replace(fresh, root)
    shutil.rmtree(old, ignore_errors=True)


def fewest_faces(rows: list[dict]) -> dict:
    """Of one method's measured rows ({"setting": {..., "proxy_faces"}, "psnr_union"}), the one with the
    best union PSNR, or the row of its setting on the coarsest proxy within LOD_TOLERANCE_DB of it."""
    top = max(rows, key=lambda r: r["psnr_union"])
    same = {k: v for k, v in top["setting"].items() if k != "proxy_faces"}
    return min((r for r in rows if {k: v for k, v in r["setting"].items() if k != "proxy_faces"} == same
                and r["psnr_union"] >= top["psnr_union"] - LOD_TOLERANCE_DB),
               key=lambda r: r["setting"]["proxy_faces"])


def view_counts(views: int) -> list[int]:
    """The reference view counts fewest_reference_views tries for a bundle of `views`, most first."""
    counts = {max(MIN_REFERENCE_VIEWS, round(views * f)) for f in VIEW_FRACTIONS}
    return sorted((c for c in counts if c < views), reverse=True)


def fewest_reference_views(views: int, best: dict[str, dict], measure,
                           tolerance_db: float = VIEWS_TOLERANCE_DB) -> tuple[int, list[dict]]:
    """The fewest of view_counts(views) at which every method's union PSNR stays within
    `tolerance_db` of its row in `best` (measured with every view), trying counts from the most and
    stopping at the first that costs more or cannot be measured; `views` where none does.
    `measure(count)` returns one result per method of METHOD_CHOICES, in that order, or None. Returns
    (count kept, the rows measured)."""
    kept, trials = views, []
    for count in view_counts(views):
        results = measure(count)
        if results is None:
            break
        rows = [{"views": count, "method": m, **{k: r[k] for k in ("psnr_interior", "psnr_union", "iou")},
                 "union_change_db": r["psnr_union"] - best[m]["psnr_union"]} for m, r in zip(METHOD_CHOICES, results)]
        trials += rows
        if any(r["union_change_db"] < -tolerance_db for r in rows):
            break
        kept = count
    return kept, trials


def choose_method(best: dict[str, dict]) -> str:
    """Of each method's best measured row ({"psnr_union", "ms_per_frame"}), the fastest within
    METHOD_TOLERANCE_DB of the best union PSNR."""
    top = max(r["psnr_union"] for r in best.values())
    return min((m for m, r in best.items() if r["psnr_union"] >= top - METHOD_TOLERANCE_DB),
               key=lambda m: (best[m]["ms_per_frame"], m))
