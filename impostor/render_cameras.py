"""The render stage: a bundle rendered at every camera of a COLMAP text model, written as a
capture folder (images/, depth/, masks/, sparse/) named after the model's images. One task per
camera on an executor (capture.runtime.executor); each process reads the bundle, and uploads it to its GL
context, once."""
from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from capture import Camera, Capture, CaptureError, Pose, View, read_capture, read_model, write_capture
from capture.files import write_image, write_json
from capture.model import artifact_path

from .bundle import read_bundle
from .methods import RenderOptions
from .metrics import compare, error_heatmap, source_coloring
from .render import render


@dataclass(frozen=True)
class _CameraTask:
    bundle: str
    name: str                # the camera's image name in the model
    camera: Camera
    pose: Pose
    out: str
    method: str
    options: RenderOptions
    backend: str
    gt: str | None
    debug: bool


@functools.lru_cache(maxsize=1)
def _bundle(path: str, stamp: int):
    return read_bundle(path)


@functools.lru_cache(maxsize=1)
def _capture(path: str, stamp: int):
    return read_capture(path)


def _stamp(path) -> int:
    """What a cached read is keyed on besides the path: a rewritten folder is read again."""
    return max((p.stat().st_mtime_ns for p in Path(path).iterdir()), default=0)


def _render_camera(task: _CameraTask) -> dict:
    """One camera of render_cameras, as an executor runs it: writes its image, depth and mask (and
    debug images) into task.out; returns its timing and, with a ground truth, its metrics."""
    bundle = _bundle(task.bundle, _stamp(task.bundle))
    name, camera, pose, out = task.name, task.camera, task.pose, Path(task.out)
    t = time.perf_counter()
    r = render(bundle, camera, pose, task.method, task.options, task.backend)
    entry = {"ms": (time.perf_counter() - t) * 1e3}
    image = (np.clip(r.color, 0, 1) * 255 + 0.5).astype(np.uint8)
    write_capture(Capture([View(name, camera, pose, image=image, depth=r.depth, mask=r.mask)]), out,
                  kinds=("image", "depth", "mask"))
    stem = artifact_path(out, "depth", name).relative_to(out / "depth").with_suffix("")
    if task.gt is not None:
        g = _capture(task.gt, _stamp(Path(task.gt) / "sparse"))[name]
        entry.update(compare(g.image / 255.0, g.depth, r.color, r.depth))
        if task.debug:
            write_image(out / "debug" / f"{stem}.error.png", error_heatmap(g.image / 255.0, r.color, g.mask, r.mask))
    if task.debug:
        write_image(out / "debug" / f"{stem}.source.png", source_coloring(r.source, len(bundle.views)))
    return entry


def render_cameras(bundle_dir, cameras, out, method: str = "perpixel", options: RenderOptions = RenderOptions(),
                   backend: str = "gl", gt=None, debug: bool = False, progress: bool = True, executor=None) -> dict:
    """Render `bundle_dir` at the cameras of the COLMAP model `cameras`, one task per camera on
    `executor` (in process by default); returns per-view timings and, with `gt` (a capture at the same
    cameras), metrics; debug images go to out/debug/."""
    from capture.runtime.executor import InProcess, Resources

    out, bundle_dir = Path(out).resolve(), Path(bundle_dir).resolve()
    _bundle(str(bundle_dir), _stamp(bundle_dir))  # a broken bundle fails here, before any task
    model = read_model(cameras)
    distorted = [name for _, name, cid, _ in model.images if not model.cameras[cid].is_pinhole]
    if distorted:
        raise CaptureError(f"{cameras}: render cameras must be pinhole; distorted: {', '.join(distorted[:5])}")
    if gt is not None:
        read_capture(gt)
    tasks = [_CameraTask(str(bundle_dir), name, model.cameras[cid], pose, str(out), method, options, backend,
                         None if gt is None else str(Path(gt).resolve()), debug)
             for _, name, cid, pose in model.images]
    entries = (executor or InProcess()).map(_render_camera, tasks, Resources(cpus=1), f"render: {method}", progress)
    views = [View(t.name, t.camera, t.pose, root=out) for t in tasks]
    write_capture(Capture(views, metadata={"generator": "photoimpostor render", "bundle": str(bundle_dir),
                                           "method": method}), out, kinds=())
    report = {"method": method, "backend": backend, "options": asdict(options),
              "views": {task.name: entry for task, entry in zip(tasks, entries)}}
    write_json(out / "render_report.json", report)
    return report
