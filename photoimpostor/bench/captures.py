"""`photoimpostor bench captures`: every shared real capture through `run`, one row each, so that a
regression on any of them shows in one run.

Rows: templeSparseRing and dinoSparseRing as they come (poses estimated from the photos alone), the
dino again with its measured intrinsics (`--calibration dinoSR_par.txt --poses estimate`: the
poses still SfM's), and monstree (23 hand-held 12 Mpx phone photos, depth for 12 views). Each row:
registered photos, the run's time, and leave-one-out of FOLDS photos per method (interior and union
PSNR, interior SSIM, IoU) beside the selection ceiling; a capture that cannot become an impostor is
a row too, with the stage that stopped it. Writes captures.json, captures.md and
captures_union_psnr.png (union PSNR per method and capture).
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from capture.files import write_json, write_text
from impostor.methods import BASELINES

SHARED_DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
FOLDS = 4
METHODS = ("vdtm", "perpixel", "refine", "mesh", "texmesh")


@dataclass(frozen=True)
class SharedCapture:
    name: str
    folder: Path
    reconstruct: dict = field(default_factory=dict)  # ReconstructOptions fields the row sets
    quick: bool = False                                # in `bench --quick` too


def shared_captures() -> list[SharedCapture]:
    dino = SHARED_DATA / "middlebury" / "dinoSparseRing"
    return [SharedCapture("temple", SHARED_DATA / "middlebury" / "templeSparseRing"),
            SharedCapture("dino", dino),
            SharedCapture("dino, its intrinsics", dino, {"calibration": str(dino / "dinoSR_par.txt"),
                                                         "poses": "estimate"}, quick=True),
            SharedCapture("monstree", SHARED_DATA / "monstree", {"depth_views": 12})]


def bench_captures(out: Path, quick: bool = False, progress: bool = True) -> dict:
    """Run each shared capture into out/<name>/ (from scratch) and tabulate the leave-one-out figures."""
    from reconstruct.failure import CaptureFailure
    from reconstruct.pipeline import ReconstructOptions

    from .reconstruct import _slug
    from ..run import RunOptions, run

    rows = []
    for capture in shared_captures():
        if quick and not capture.quick:
            continue
        if not capture.folder.is_dir():
            print(f"  {capture.name}: skipped, {capture.folder} not found")
            continue
        options = RunOptions(reconstruct=ReconstructOptions(**capture.reconstruct), folds=FOLDS)
        shutil.rmtree(out / _slug(capture.name), ignore_errors=True)  # timed from scratch, not resumed
        t = time.perf_counter()
        row = {"capture": capture.name, "folder": str(capture.folder), "options": capture.reconstruct}
        try:
            summary = run(capture.folder, out / _slug(capture.name), options, progress=progress)
        except CaptureFailure as failure:
            row.update({"failed": failure.to_dict(), "seconds": time.perf_counter() - t})
            print(f"  {capture.name}: no impostor: stopped at {failure}", flush=True)
            rows.append(row)
            continue
        results = summary["held_out"].get("leave-one-out", [])
        row.update({"registered": summary["registered"], "images": summary["images"],
                    "seconds": summary["wall_s"], "time": summary["time"],
                    "ceiling_psnr_interior": results[0]["ceiling_psnr_interior"] if results else None,
                    "methods": {r["method"]: {k: r[k] for k in ("psnr_interior", "psnr_union", "ssim_interior",
                                                                "iou", "ms_per_frame", "proxy_faces")}
                                for r in results}})
        best = max((m for m in row["methods"] if m not in BASELINES), key=lambda m: row["methods"][m]["psnr_union"],
                   default=None)
        row["best_impostor"] = best
        print(f"  {capture.name}: {row['registered']}/{row['images']} registered, {row['seconds']:.0f} s; "
              + ", ".join(f"{m} {v['psnr_interior']:.2f} / {v['psnr_union']:.2f} dB, IoU {v['iou']:.3f}"
                          for m, v in row["methods"].items()), flush=True)
        rows.append(row)
    results = {"folds": FOLDS, "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "captures.json", results)
    write_text(out / "captures.md", table(results) + "\n")
    _plot(results, out / "captures_union_psnr.png")
    _plot_time(results, out / "captures_time.png")
    return results


def table(results: dict) -> str:
    """The markdown table: one row per capture, interior / union PSNR and IoU per method."""
    head = ("| capture | registered | time | " + " | ".join(METHODS) + " | selection ceiling |\n"
            "|---|---|---|" + "---|" * len(METHODS) + "---|")
    lines = [f"Leave-one-out of {results['folds']} photos: interior / union PSNR (dB), IoU; interior SSIM "
             "in captures.json.", "", head]
    for row in results["rows"]:
        if "failed" in row:
            failure = row["failed"]
            lines.append(f"| {row['capture']} | stopped at {failure['stage']}: {failure['reason']} | "
                         f"{row['seconds']:.0f} s |" + " |" * len(METHODS) + " |")
            continue
        cells = []
        for method in METHODS:
            v = row["methods"].get(method)
            text = f"{v['psnr_interior']:.2f} / {v['psnr_union']:.2f}, {v['iou']:.3f}" if v else ""
            cells.append(f"**{text}**" if method == row.get("best_impostor") else text)
        ceiling = row.get("ceiling_psnr_interior")
        lines.append(f"| {row['capture']} | {row['registered']}/{row['images']} | {row['seconds']:.0f} s | "
                     + " | ".join(cells) + f" | {'' if ceiling is None else f'{ceiling:.2f}'} |")
    return "\n".join(lines)


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = [r for r in results["rows"] if "methods" in r]
    fig, ax = plt.subplots(figsize=(max(5, 2 * len(rows) + 2), 3.5))
    width = 0.8 / len(METHODS)
    for k, method in enumerate(METHODS):
        values = [r["methods"].get(method, {}).get("psnr_union", np.nan) for r in rows]
        ax.bar(np.arange(len(rows)) + (k - (len(METHODS) - 1) / 2) * width, values, width, label=method)
    ax.set_xticks(np.arange(len(rows)), [r["capture"] for r in rows])
    ax.set_ylabel("leave-one-out union PSNR (dB)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_time(results: dict, path: Path) -> None:
    """Each capture's run as stacked seconds per step (photoimpostor.run.where_the_time_goes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in results["rows"] if "time" in r]
    if not rows:
        return
    steps = list(dict.fromkeys(step["step"] for r in rows for step in r["time"]))
    fig, ax = plt.subplots(figsize=(max(5, 1.5 * len(rows) + 3), 3.5))
    bottom = [0.0] * len(rows)
    for step in steps:
        seconds = [next((t["seconds"] for t in r["time"] if t["step"] == step), 0.0) for r in rows]
        ax.bar(range(len(rows)), seconds, 0.6, bottom=bottom, label=step)
        bottom = [b + v for b, v in zip(bottom, seconds)]
    ax.set_xticks(range(len(rows)), [r["capture"] for r in rows])
    ax.set_ylabel("seconds (run, 2 cores here)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
