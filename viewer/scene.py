"""What the viewer shows, from any folder the project writes: a bundle, a `run` output, a
reconstruct WORK folder or a capture (the last two baked in memory with the defaults), plus the
cameras with an image to compare against (held-out views, or views that are not references)."""
from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capture import Camera, CaptureError, Pose, read_capture
from impostor.bundle import Bundle, read_bundle


@dataclass
class Shot:
    """A camera with the image it saw (a photograph or a GT render), float [0, 1] (H, W, 3)."""

    name: str
    camera: Camera
    pose: Pose
    image: np.ndarray


@dataclass
class Scene:
    bundle: Bundle
    kind: str                                          # bundle | run | work | capture
    source: Path
    held_out: list[Shot] = field(default_factory=list)
    keep_alive: object = None                          # a bundle baked in memory lives in this folder

    def reference(self, index: int) -> Shot:
        v = self.bundle.views[index]
        return Shot(v.name, v.camera, v.pose, v.color / 255.0)


def folder_kind(path: Path) -> str:
    """Which of the project's folders `path` is, or a CaptureError naming what is missing."""
    if (path / "manifest.json").is_file():
        return "bundle"
    if (path / "bundle" / "manifest.json").is_file():
        return "run"
    if (path / "report.json").is_file() and (path / "mesh").is_dir():
        return "work"
    if (path / "sparse").is_dir() and ((path / "gt" / "mesh.ply").is_file() or (path / "mesh").is_dir()):
        return "capture"
    if not path.is_dir():
        raise CaptureError(f"{path}: folder not found")
    raise CaptureError(f"{path}: not a bundle (manifest.json), a run output (bundle/manifest.json), a reconstruct "
                       "WORK folder (report.json, mesh/) or a capture with geometry (sparse/ and gt/mesh.ply)")


def held_out_shots(folder: Path) -> list[Shot]:
    """The cameras and images of a capture-shaped folder (images/, sparse/): what `run` writes as
    held_out/in_bundle_frame."""
    return [Shot(v.name, v.camera, v.pose, v.image[..., :3] / 255.0) for v in read_capture(folder)]


def load_scene(source, progress: bool = True) -> Scene:
    """The scene for `source`; a WORK folder or capture is baked into a temporary folder first."""
    source = Path(source)
    kind = folder_kind(source)
    if kind == "bundle":
        return Scene(read_bundle(source), kind, source)
    if kind == "run":
        shots = source / "held_out" / "in_bundle_frame"
        return Scene(read_bundle(source / "bundle"), kind, source,
                     held_out_shots(shots) if (shots / "sparse").is_dir() else [])
    from impostor.bake import bake

    keep = tempfile.TemporaryDirectory(prefix="photoimpostor-view-")
    bundle = bake(source, Path(keep.name) / "bundle", progress=progress)
    used = {v.name for v in bundle.views}
    others = [v for v in read_capture(source) if v.name not in used and v.camera.is_pinhole
              and v.has("image")]
    shots = [Shot(v.name, v.camera, v.pose, v.image[..., :3] / 255.0) for v in others]
    return Scene(bundle, kind, source, shots, keep)
