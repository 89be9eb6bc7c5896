"""Render options measured per bundle: leave-one-out on the capture's own photos picks, for each method
in GRID, the setting with the best mean union PSNR and writes it to the bundle (bundle.TUNED), where
`impostor.render` takes it for the options a caller leaves None.

Union, not interior PSNR: the interior is where both masks agree, so a setting that leaves holes
drops its worst pixels from it (refine without its fallback gains interior dB that way on the torus).
Why per bundle: what suits `refine` depends on the depth. On the 66-view torus (one reconstruction,
8 held-out cameras) 4 candidate views gave 32.80 / 27.86 dB interior / union against 32.53 / 27.31
with the reconstruction defaults, and dropping the fallback cost union dB in leave-one-out; on
templeSparseRing's first four leave-one-out folds no fallback gave 25.70 / 19.38 dB against 25.27 /
19.17. The folds tuned on are photos other than those that `run` and `evaluate --leave-one-out 4`
score (the 5th and 6th in their spread order), so the figures reported are not the ones the choice
was made on.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from capture.files import write_json

GRID = {"refine": [{"refine_candidates": c, "refine_fallback": f} for c in (3, 4) for f in (True, False)]}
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
    base = dict(render_rows(replace(bundle, tuned={}), tuple(GRID)))
    trials = [(method, setting) for method, settings in GRID.items() for setting in settings]
    try:
        cases, results, _ = leave_one_out_cases(work, FOLDS, [(m, replace(base[m], **s)) for m, s in trials],
                                                progress, first=FIRST_FOLD, executor=executor)
    except ValueError as e:  # too few reference views: the defaults stay
        return {"skipped": str(e)}
    measured = [{"method": method, "setting": setting, **{k: r[k] for k in ("psnr_interior", "psnr_union", "iou")}}
                for (method, setting), r in zip(trials, results)]
    chosen = {method: max((m for m in measured if m["method"] == method), key=lambda m: m["psnr_union"])["setting"]
              for method in GRID}
    write_json(root / TUNED, {"manifest_sha256": manifest_digest(root), "render_options": chosen,
                              "folds": [c.name for c in cases], "measured": measured})
    bundle.tuned = chosen
    return {"folds": [c.name for c in cases], "chosen": chosen, "measured": measured}
