"""`photoimpostor turntable`: an orbit (or a saved camera path) rendered headless into a video, a GIF
or a folder of PNGs, through the same frames as the window."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from capture.files import atomic_path, write_bytes, write_image

from . import frames as F
from .camera import CameraPath, orbit_path
from .scene import Scene

GIF_FPS = 15
VIDEO_FPS = 30


def turntable_poses(scene: Scene, size, frames: int, path: CameraPath | None = None):
    """`frames` poses along `path`, or around the object's up axis from its home view."""
    return (path or orbit_path(F.home_orbit(scene, size))).poses(frames)


def render_turntable(scene: Scene, out, frames: int = 60, size=(480, 360), method: str | None = None,
                     path: CameraPath | None = None, progress: bool = True, backend: str = "gl") -> Path:
    """Render `frames` views along `path` (default: a closed orbit at the home pitch) and write `out`:
    .mp4 (H.264 through imageio-ffmpeg), .gif, or a folder of frame_NNNN.png."""
    from tqdm import tqdm

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".mp4", ".gif", ""):
        raise ValueError(f"--out must end in .mp4 or .gif, or be a folder, got {out}")
    if frames < 1:
        raise ValueError(f"--frames must be at least 1, got {frames}")
    if suffix == ".mp4" and (size[0] % 2 or size[1] % 2):
        raise ValueError(f"--size {size[0]}x{size[1]}: H.264 video needs an even width and height")
    state = replace(F.initial_state(scene, size, method), overlay=False)
    images = []
    for i, pose in enumerate(tqdm(turntable_poses(scene, size, frames, path), desc="turntable", unit="frame",
                                  disable=not progress)):
        frame = F.draw(scene, state, size, backend, pose)
        if suffix == "":
            write_image(out / f"frame_{i:04d}.png", frame.image)
        else:
            images.append(frame.image)
    if suffix == ".gif":
        import imageio.v3 as iio

        write_bytes(out, iio.imwrite("<bytes>", np.stack(images), extension=".gif", duration=1000 / GIF_FPS, loop=0))
    elif suffix == ".mp4":
        _write_video(out, images)
    return out


def _write_video(out: Path, images: list[np.ndarray]) -> None:
    import imageio.v2 as imageio

    with atomic_path(out) as tmp:
        with imageio.get_writer(tmp, format="FFMPEG", fps=VIDEO_FPS, codec="libx264", quality=8,
                                macro_block_size=1, ffmpeg_log_level="error") as writer:
            for image in images:
                writer.append_data(image)
