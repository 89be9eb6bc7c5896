"""The render stage: a bundle rendered at every camera of a COLMAP text model, written as a
capture folder (images/, depth/, masks/, sparse/) named after the model's images."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from capture import Capture, CaptureError, View, read_capture, read_model, write_capture
from capture.files import write_image, write_json
from capture.model import artifact_path

from .bundle import read_bundle
from .methods import RenderOptions
from .metrics import compare, error_heatmap, source_coloring
from .render import render


def render_cameras(bundle_dir, cameras, out, method: str = "perpixel", options: RenderOptions = RenderOptions(),
                   backend: str = "gl", gt=None, debug: bool = False, progress: bool = True) -> dict:
    """Render `bundle_dir` at the cameras of the COLMAP model `cameras`; returns per-view timings
    and, with `gt` (a capture at the same cameras), metrics; debug images go to out/debug/."""
    out = Path(out)
    bundle = read_bundle(bundle_dir)
    model = read_model(cameras)
    distorted = [name for _, name, cid, _ in model.images if not model.cameras[cid].is_pinhole]
    if distorted:
        raise CaptureError(f"{cameras}: render cameras must be pinhole; distorted: {', '.join(distorted[:5])}")
    truth = read_capture(gt) if gt is not None else None
    report = {"method": method, "backend": backend, "options": vars(options), "views": {}}
    views = []
    for _, name, cid, pose in tqdm(model.images, desc=f"render: {method}", unit="view", disable=not progress):
        camera = model.cameras[cid]
        t = time.perf_counter()
        r = render(bundle, camera, pose, method, options, backend)
        entry = {"ms": (time.perf_counter() - t) * 1e3}
        image = (np.clip(r.color, 0, 1) * 255 + 0.5).astype(np.uint8)
        views.append(View(name, camera, pose, image=image, depth=r.depth, mask=r.mask))
        write_capture(Capture([views[-1]]), out, kinds=("image", "depth", "mask"))
        stem = artifact_path(out, "depth", name).relative_to(out / "depth").with_suffix("")
        if truth is not None:
            g = truth[name]
            entry.update(compare(g.image / 255.0, g.depth, r.color, r.depth))
            if debug:
                write_image(out / "debug" / f"{stem}.error.png",
                            error_heatmap(g.image / 255.0, r.color, g.mask, r.mask))
        if debug:
            write_image(out / "debug" / f"{stem}.source.png", source_coloring(r.source, len(bundle.views)))
        report["views"][name] = entry
        views[-1] = View(name, camera, pose, root=out)
    write_capture(Capture(views, metadata={"generator": "photoimpostor render", "bundle": str(bundle_dir),
                                           "method": method}), out, kinds=())
    write_json(out / "render_report.json", report)
    return report
