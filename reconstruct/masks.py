"""Object masks: given (a capture's masks/), or estimated.

Estimated masks are the silhouettes of the closed surface (reconstruct.closure), which carving has
cut out of the views' depth and, for studio captures, of a uniform backdrop: the pixels connected to
the image border whose colour matches the border's (a turntable on a black or white sheet). A
textured background (a room, a forest) has no such model: its MVS depth behind the object carves it,
and so do its pixels far from any depth of the object (closure._empty_pixels). The silhouette is a
voxel or two off where MVS had no depth near the object's edge, so its edge is then moved to the
image's own edges within a narrow band (`snap_to_image`).
Masks are (H, W) bool, True on the object; files are 8-bit PNG, 255 on the object.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from capture import Camera, Pose
from capture.mesh import Mesh

_BORDER = 0.02            # of the image's smaller side: the band whose colours model the backdrop
_BORDER_SHARE = 0.6       # the backdrop's colour holds at least this share of the border (the rest: the
                          # object cut by the frame, a cloth hung beside the sheet, ...)
_UNIFORM_SPREAD = 0.06    # that share's colour distances to the border median (RGB in [0, 1]) below this
_KEY_FACTOR = 2.5         # a pixel is backdrop within this many border spreads of its colour ...
_KEY_MIN = 0.05           # ... and at least this distance
_HOLE_MIN_AREA = 1e-3     # of the image: enclosed backdrop regions at least this large are holes ...
_HOLE_MAX_DEPTH = 0.35    # ... if MVS found depth on at most this fraction of them (templeSparseRing's gaps
                          # between columns: 2-26 %, the window's bleed from the columns and noise)
_BACKDROP_SAFETY_PX = 2   # backdrop eroded by this much: carving must not bite into the object's edge
_SNAP_BAND = 0.015        # of the image's smaller side (at least _SNAP_MIN_PX): how far snap_to_image may move
_SNAP_MIN_PX = 2          # the silhouette's edge (the closed surface is within a voxel or two of the object)
_SNAP_CONTEXT = 4         # bands of context around it whose colours model the local background
_SNAP_ITERATIONS = 1      # GrabCut's rounds (colour models, then a cut): on the room at 640x480, 1 round gave
                          # 0.975 min IoU at 0.11 s a view, 5 rounds 0.973 at 0.31 s (the silhouette is close)


def backdrop(image: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray | None:
    """(H, W) bool: pixels of a uniform backdrop, or None when most of the image border is not: the
    regions of the border's colour that touch the border, and those that do not (the backdrop seen
    through a hole of the object) where they are large and MVS found depth on little of them (a dark
    region of the object itself has texture, hence depth on most of it). image (H, W, 3) uint8, depth (H, W) or None."""
    rgb = image[..., :3].astype(np.float32) / 255
    h, w = rgb.shape[:2]
    b = max(1, int(round(_BORDER * min(h, w))))
    ring = np.ones((h, w), bool)
    ring[b:-b, b:-b] = False
    border = rgb[ring]
    median = np.median(border, axis=0)
    spread = float(np.percentile(np.linalg.norm(border - median, axis=1), 100 * _BORDER_SHARE))
    if spread > _UNIFORM_SPREAD:
        return None
    close = np.linalg.norm(rgb - median, axis=-1) < max(_KEY_FACTOR * spread, _KEY_MIN)
    count, labels = cv2.connectedComponents(close.astype(np.uint8), connectivity=4)
    keep = np.zeros(count, bool)
    keep[np.unique(labels[ring & close])] = True
    if depth is not None:
        area = np.bincount(labels.ravel(), minlength=count)
        with_depth = np.bincount(labels.ravel(), weights=(depth > 0).ravel(), minlength=count)
        keep |= (area >= _HOLE_MIN_AREA * h * w) & (with_depth <= _HOLE_MAX_DEPTH * area)
    keep[0] = False  # label 0: the pixels that are not of the backdrop's colour
    connected = keep[labels]
    safety = 2 * _BACKDROP_SAFETY_PX + 1
    return cv2.erode(connected.astype(np.uint8), np.ones((safety, safety), np.uint8),
                     borderType=cv2.BORDER_REPLICATE) > 0


def snap_to_image(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: `mask` with its edge moved onto the image's colour edges, at most a band of
    _SNAP_BAND away: GrabCut (Rother et al. 2004; colour models of the object and of its local
    background, then a contrast-sensitive graph cut) where the mask's erosion by the band is object
    and what lies beyond its dilation is background. image (H, W, 3) or (H, W) uint8."""
    h, w = mask.shape
    band = max(_SNAP_MIN_PX, int(round(_SNAP_BAND * min(h, w))))
    kernel = np.ones((2 * band + 1, 2 * band + 1), np.uint8)
    inner = cv2.erode(mask.astype(np.uint8), kernel) > 0
    outer = cv2.dilate(mask.astype(np.uint8), kernel) > 0
    if not inner.any() or outer.all():
        return mask  # nothing sure on one side: no model to cut with
    rows, cols = np.nonzero(outer)
    pad = _SNAP_CONTEXT * band
    r0, r1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, h)
    c0, c1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, w)
    crop = (slice(r0, r1), slice(c0, c1))
    labels = np.where(inner, cv2.GC_FGD, np.where(~outer, cv2.GC_BGD,
                      np.where(mask, cv2.GC_PR_FGD, cv2.GC_PR_BGD)))[crop].astype(np.uint8)
    if not (labels == cv2.GC_BGD).any():
        return mask
    pixels = image[crop] if image.ndim == 3 else np.repeat(image[crop][..., None], 3, -1)
    bgr = np.ascontiguousarray(pixels[..., 2::-1])
    cv2.grabCut(bgr, labels, None, np.zeros((1, 65)), np.zeros((1, 65)), _SNAP_ITERATIONS, cv2.GC_INIT_WITH_MASK)
    out = np.zeros_like(mask, dtype=bool)
    out[crop] = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
    return out


def read_given_mask(path: Path, camera: Camera, distorted: Camera | None = None) -> np.ndarray:
    """A capture's mask (255 = object) in the geometry of the undistorted image of `camera`: resized
    to it, and resampled through the undistortion of `distorted` (the SfM camera) when that is not
    pinhole."""
    from capture.files import read_image

    mask = read_image(path)
    if mask.ndim == 3:
        mask = mask[..., 0]
    if distorted is not None and mask.shape != (distorted.height, distorted.width):
        mask = cv2.resize(mask, (distorted.width, distorted.height), interpolation=cv2.INTER_NEAREST)
    if distorted is not None and not distorted.is_pinhole:
        from .undistort import undistortion_maps

        map_x, map_y = undistortion_maps(distorted)
        mask = cv2.remap(mask, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    if mask.shape != (camera.height, camera.width):
        mask = cv2.resize(mask, (camera.width, camera.height), interpolation=cv2.INTER_NEAREST)
    return mask > 127


def silhouette(mesh: Mesh, camera: Camera, pose: Pose) -> np.ndarray:
    """(H, W) bool: pixels whose centre ray meets `mesh`."""
    rays = camera.pixel_rays(camera.pixel_centers()) @ pose.R
    origin = np.broadcast_to(pose.center, rays.shape)
    cast = mesh.raycasting_scene().cast_rays(np.concatenate([origin, rays], -1).astype(np.float32))
    return np.isfinite(cast["t_hit"].numpy()).reshape(camera.height, camera.width)


def mask_iou(estimate: np.ndarray, truth: np.ndarray) -> float:
    union = np.logical_or(estimate, truth).sum()
    return float(np.logical_and(estimate, truth).sum() / union) if union else 1.0
