"""Impostors taken out of the tool: `photoimpostor export BUNDLE|OUT --format F --out PATH`.

Formats: 'glb' (impostor.gltf: the textured mesh any glTF viewer shows, the proxies, the reference
cameras, the impostor's data in extras).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from capture import CaptureError

FORMATS = ("glb",)


@dataclass(frozen=True)
class ExportOptions:
    """format: one of FORMATS; frames, size: the octahedral atlas's frames per side and texels per frame."""

    format: str = "glb"
    frames: int = 12
    size: int = 256

    def __post_init__(self):
        if self.format not in FORMATS:
            raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {self.format!r}")
        if not 2 <= self.frames <= 64:
            raise ValueError(f"--frames must be in [2, 64], got {self.frames}")
        if not 16 <= self.size <= 2048:
            raise ValueError(f"--size must be in [16, 2048], got {self.size}")


def bundle_folder(source) -> Path:
    """A bundle folder, or a `run` OUT folder's bundle/."""
    source = Path(source)
    for folder in (source, source / "bundle"):
        if (folder / "manifest.json").is_file():
            return folder
    raise CaptureError(f"{source}: neither a bundle (manifest.json) nor a `run` output with bundle/")


def export(source, out, options: ExportOptions = ExportOptions(), progress: bool = True) -> dict:
    """Export the bundle at `source` (a bundle or a `run` OUT) to `out`; a summary of what was written."""
    from impostor.bundle import read_bundle
    from viewer.camera import world_up

    bundle = read_bundle(bundle_folder(source))
    up = world_up([v.pose for v in bundle.views])
    from impostor.gltf import write_glb

    return write_glb(bundle, Path(out), up)
