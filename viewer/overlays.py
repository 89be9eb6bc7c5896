"""Drawn over the frame, in place, on the (H, W, 3) uint8 image: the proxy wireframe, the reference
camera frusta, and the text overlay / key map."""
from __future__ import annotations

import cv2
import numpy as np

from capture import Camera, Pose

_NEAR = 1e-6  # segments are clipped to this camera depth (relative to the scene) before projection

WIRE_COLOR = (80, 255, 120)
FRUSTUM_COLOR = (255, 200, 40)


def _segments(image, camera: Camera, pose: Pose, a: np.ndarray, b: np.ndarray, color, scale: float) -> None:
    """Draw world segments a[i]-b[i] (N, 3), clipped against the near plane."""
    za, zb = pose.apply(a)[:, 2], pose.apply(b)[:, 2]
    near = _NEAR * scale
    keep = (za > near) | (zb > near)
    a, b, za, zb = a[keep], b[keep], za[keep], zb[keep]
    # move the end behind the camera onto the near plane
    s = np.clip((near - za) / np.where(np.abs(zb - za) > 0, zb - za, 1), 0, 1)[:, None]
    a = np.where((za <= near)[:, None], a + s * (b - a), a)
    s = np.clip((near - zb) / np.where(np.abs(za - zb) > 0, za - zb, 1), 0, 1)[:, None]
    b = np.where((zb <= near)[:, None], b + s * (a - b), b)
    pa, _ = camera.project(pose.apply(a))
    pb, _ = camera.project(pose.apply(b))
    lines = np.stack([pa, pb], 1) - 0.5  # pixel centres at +0.5 in our convention, integers in OpenCV's
    big = 4 * max(camera.width, camera.height)
    lines = np.clip(lines, -big, big)
    ok = np.all(np.isfinite(lines), axis=(1, 2))
    cv2.polylines(image, [np.round(l * 16).astype(np.int32) for l in lines[ok]], False, color, 1, cv2.LINE_AA,
                  shift=4)


def draw_wireframe(image, mesh, camera: Camera, pose: Pose) -> None:
    """The edges of the proxy's triangles that face the camera."""
    v = mesh.vertices[mesh.faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    front = np.einsum("nd,nd->n", n, pose.center - v[:, 0]) > 0
    edges = np.concatenate([mesh.faces[front][:, [0, 1]], mesh.faces[front][:, [1, 2]], mesh.faces[front][:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    scale = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    _segments(image, camera, pose, mesh.vertices[edges[:, 0]], mesh.vertices[edges[:, 1]], WIRE_COLOR, scale)


def draw_frusta(image, bundle, camera: Camera, pose: Pose, depth_fraction: float = 0.25) -> None:
    """Each reference camera as a pyramid from its centre to its image corners at `depth_fraction`
    of the bundle radius."""
    a, b = [], []
    for view in bundle.views:
        c = view.camera
        corners = np.array([[0, 0], [c.width, 0], [c.width, c.height], [0, c.height]], float)
        d = depth_fraction * bundle.radius
        world = view.pose.inverse().apply(c.unproject(corners, np.full(4, d)))
        C = view.pose.center
        for i in range(4):
            a += [C, world[i]]
            b += [world[i], world[(i + 1) % 4]]
    _segments(image, camera, pose, np.array(a), np.array(b), FRUSTUM_COLOR, bundle.radius)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def draw_text(image: np.ndarray, lines: list[str], help_panel: bool) -> None:
    """The overlay lines top left, and the key map when asked, on translucent panels (blended only
    where the panels are, so the overlay costs little)."""
    from PIL import Image, ImageDraw

    from .frames import KEY_MAP

    h, w = image.shape[:2]
    size = max(10, min(16, h // 40))
    font = _font(size)
    step = size + 4
    blocks = [[(t, None) for t in lines]]
    if help_panel:
        blocks.append(list(KEY_MAP))
    y = 8
    for rows in blocks:
        if not rows:
            continue
        measure = ImageDraw.Draw(Image.new("L", (1, 1)))
        left = max(measure.textlength(k, font=font) for k, _ in rows)
        column = left + 12 if any(what for _, what in rows) else 0
        width = int(column + max(measure.textlength(what or "", font=font) for _, what in rows)) if column else int(left)
        box = (4, y - 4, min(w, 4 + width + 8), min(h, y - 4 + step * len(rows) + 4))
        if box[2] <= box[0] or box[3] <= box[1]:
            break
        panel = Image.new("RGBA", (box[2] - box[0], box[3] - box[1]), (0, 0, 0, 150))
        ink = ImageDraw.Draw(panel)
        for i, (key, what) in enumerate(rows):
            ink.text((4, 4 + i * step), key, font=font, fill=(255, 255, 255, 255))
            if what:
                ink.text((4 + column, 4 + i * step), what, font=font, fill=(255, 255, 255, 255))
        rgba = np.asarray(panel, np.float32) / 255.0
        region = image[box[1]:box[3], box[0]:box[2]]
        alpha = rgba[..., 3:]
        region[:] = (region * (1 - alpha) + rgba[..., :3] * 255 * alpha + 0.5).astype(np.uint8)
        y = box[3] + 12
