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

The same folds choose the renderer the bundle is drawn with by default (render, view, turntable): of
vdtm, perpixel and refine (at its tuned setting), the fastest whose union PSNR is within
METHOD_TOLERANCE_DB of the best: refine where its march pays for its frame time, a cheaper renderer
where parallax is small enough that it loses little. Frame times are measured too, not assumed: on
llvmpipe perpixel drew the demo's folds faster than vdtm (344 against 408 ms).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from capture.files import write_json

GRID = {"refine": [{"refine_candidates": c, "refine_fallback": f} for c in (3, 4) for f in (True, False)]}
METHOD_CHOICES = ("vdtm", "perpixel", "refine")  # mesh needs a source mesh and is no impostor
METHOD_TOLERANCE_DB = 0.3  # union PSNR a faster renderer may lose and still be chosen
LOD_TOLERANCE_DB = 0.1     # union PSNR a coarser proxy may lose against the method's best and be chosen
FOLDS = 2
FIRST_FOLD = 4   # the spread order's first four photos are the scored ones


def tune(work, bundle, progress: bool = True, executor=None) -> dict:
    """Leave-one-out over GRID on `work`'s photos for `bundle` (read from work/bundle); writes
    bundle.TUNED next to its manifest and sets bundle.tuned. Returns what was measured and chosen;
    {"skipped": reason} when the capture has too few reference views for folds unseen by the scoring."""
    from impostor.bundle import TUNED, manifest_digest

    from .heldout import leave_one_out_cases
    from .run import render_rows

    work, root = Path(work), Path(bundle.root)
    base = dict(render_rows(replace(bundle, tuned={}), METHOD_CHOICES))
    lods = sorted(p.faces for p in bundle.proxies)
    trials = [(method, {**setting, "proxy_faces": faces}) for method in METHOD_CHOICES
              for setting in GRID.get(method, [{}]) for faces in lods]
    try:
        cases, results, _ = leave_one_out_cases(work, FOLDS, [(m, replace(base[m], **s)) for m, s in trials],
                                                progress, first=FIRST_FOLD, executor=executor)
    except ValueError as e:  # too few reference views: the defaults stay
        return {"skipped": str(e)}
    measured = [{"method": method, "setting": setting, **{k: r[k] for k in ("psnr_interior", "psnr_union", "iou")}}
                for (method, setting), r in zip(trials, results)]
    for m, r in zip(measured, results):
        m["ms_per_frame"] = r["ms_per_frame"]
    best = {method: fewest_faces([m for m in measured if m["method"] == method]) for method in METHOD_CHOICES}
    chosen = {method: best[method]["setting"] for method in METHOD_CHOICES}
    method = choose_method(best)
    write_json(root / TUNED, {"manifest_sha256": manifest_digest(root), "render_options": chosen, "method": method,
                              "folds": [c.name for c in cases], "measured": measured})
    bundle.tuned, bundle.method = chosen, method
    return {"folds": [c.name for c in cases], "chosen": chosen, "method": method, "measured": measured}


def fewest_faces(rows: list[dict]) -> dict:
    """Of one method's measured rows ({"setting": {..., "proxy_faces"}, "psnr_union"}), the one with the
    best union PSNR, or the row of its setting on the coarsest proxy within LOD_TOLERANCE_DB of it."""
    top = max(rows, key=lambda r: r["psnr_union"])
    same = {k: v for k, v in top["setting"].items() if k != "proxy_faces"}
    return min((r for r in rows if {k: v for k, v in r["setting"].items() if k != "proxy_faces"} == same
                and r["psnr_union"] >= top["psnr_union"] - LOD_TOLERANCE_DB),
               key=lambda r: r["setting"]["proxy_faces"])


def choose_method(best: dict[str, dict]) -> str:
    """Of each method's best measured row ({"psnr_union", "ms_per_frame"}), the fastest within
    METHOD_TOLERANCE_DB of the best union PSNR."""
    top = max(r["psnr_union"] for r in best.values())
    return min((m for m, r in best.items() if r["psnr_union"] >= top - METHOD_TOLERANCE_DB),
               key=lambda m: (best[m]["ms_per_frame"], m))
