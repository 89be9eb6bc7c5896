"""`photoimpostor batch CAPTURES_DIR --out OUT`: one `run` per capture folder, and a table of them all.

Every sub-folder of CAPTURES_DIR (hidden ones aside) is a capture: a capture folder (images/ and
sparse/) or a folder of photos. OUT/<name>/ is that capture's `run` output, bundle included;
OUT/summary.json and OUT/summary.md tabulate every object (poses, depth, proxy, held-out PSNR,
time). A capture that fails is listed with its reason while the others go on. Each run is one task
of the executor (capture.runtime.executor: in process, or one Ray task per capture), and resumes like `run`
itself, so a batch killed half way picks up where it was.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from capture import CaptureError
from capture.files import contained, read_json, write_json, write_text

from .run import RunOptions, run


@dataclass(frozen=True)
class _RunTask:
    name: str
    source: str
    out: str
    options: RunOptions


def capture_folders(root, out=None) -> list[Path]:
    """The captures of a batch: the sub-folders of `root`, by name (but the batch's own `out`, when it
    lies there)."""
    root = Path(root)
    if not root.is_dir():
        raise CaptureError(f"{root}: not a folder of captures")
    skip = Path(out).resolve() if out is not None else None
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and p.resolve() != skip)
    if not folders:
        raise CaptureError(f"{root}: no capture folders in it (one sub-folder per object)")
    return folders


def _held_out_row(summary: dict) -> dict:
    """method -> mean interior / union PSNR and IoU of the run's first held-out section."""
    sections = list(summary["held_out"].values())
    if not sections:
        return {}
    return {r["method"]: {k: round(r[k], 3) for k in ("psnr_interior", "psnr_union", "iou")} for r in sections[0]}


def _failed(name: str, error: BaseException, seconds: float | None) -> dict:
    return {"name": name, "status": "failed", "reason": f"{type(error).__name__}: {error}",
            "wall_s": None if seconds is None else round(seconds, 3)}


def _run_one(task: _RunTask) -> dict:
    """One capture's `run`, as a batch task: its summary row, or the reason it failed."""
    t0 = time.perf_counter()
    try:
        summary = run(task.source, task.out, task.options, progress=False)
    except Exception as error:  # one broken capture must not stop the batch: its reason goes in the table
        return _failed(task.name, error, time.perf_counter() - t0)
    recon = read_json(Path(task.out) / "report.json")
    return {"name": task.name, "status": "done", "poses": recon["poses"], "registered": summary["registered"],
            "images": summary["images"], "depth_views": len(recon["depth_views"]),
            "bundle_views": summary["bundle"]["views"], "proxies": summary["bundle"]["proxies"],
            "held_out": _held_out_row(summary), "stages_s": summary["stages_s"],
            "wall_s": round(time.perf_counter() - t0, 3)}


def batch(captures_dir, out, options: RunOptions | None = None, executor=None, progress: bool = True) -> dict:
    """`run` every capture of `captures_dir` into out/<name>/ on `executor`; out/summary.{json,md}."""
    from capture.runtime.executor import InProcess, Resources

    executor = executor or InProcess()
    out = Path(out).resolve()  # tasks get absolute paths: a Ray worker's working folder is not ours
    tasks = [_RunTask(folder.name, str(folder.resolve()), str(contained(out, folder.name, "capture name")),
                      options or RunOptions()) for folder in capture_folders(captures_dir, out)]
    t0 = time.perf_counter()
    # one CPU per run, each run in process inside its task (its depth on the task's own CPU); a worker
    # that died after its retries is that capture's failure, not the batch's
    done = executor.map(_run_one, tasks, Resources(cpus=1), "batch", progress, return_errors=True)
    rows = [row if isinstance(row, dict) else _failed(task.name, row, None) for task, row in zip(tasks, done)]
    summary = {"captures": str(Path(captures_dir).resolve()), "executor": executor.describe(),
               "wall_s": round(time.perf_counter() - t0, 3), "objects": rows,
               "failed": [r["name"] for r in rows if r["status"] != "done"]}
    write_json(out / "summary.json", summary)
    write_text(out / "summary.md", summary_markdown(summary))
    return summary


def summary_markdown(summary: dict) -> str:
    methods = sorted({m for r in summary["objects"] for m in r.get("held_out", {})})
    head = ["object", "status", "poses", "registered", "depth views", "bundle views", "proxies"] + [f"{m} (dB, IoU)" for m in methods] + ["time"]
    lines = [f"# Batch of {len(summary['objects'])} captures ({summary['executor']['executor']}, "
             f"{summary['wall_s']:.0f} s)", "", "Held-out figures: interior / union PSNR, IoU.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in summary["objects"]:
        if r["status"] != "done":
            reason = " ".join(r["reason"].replace("|", "/").split())
            lines.append(f"| {r['name']} | failed: {reason} |" + " |" * (len(head) - 2))
            continue
        cells = [r["name"], "done", r["poses"], f"{r['registered']}/{r['images']}", str(r["depth_views"]),
                 str(r["bundle_views"]),
                 ", ".join(str(f) for f in r["proxies"])]
        for m in methods:
            f = r["held_out"].get(m)
            cells.append(f"{f['psnr_interior']:.2f} / {f['psnr_union']:.2f}, {f['iou']:.3f}" if f else "")
        cells.append(f"{r['wall_s']:.0f} s")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
