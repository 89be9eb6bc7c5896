"""Compact encodings of the bundle's per-pixel maps and fields (float64 in, float32 out).

Each encoder has its decoder beside it; the round-trip error is bounded as each docstring says and
measured by `photoimpostor bench impostor` (the same renders from the encoded and the raw maps).
"""
from __future__ import annotations

import numpy as np

DEPTH_LEVELS = 65535         # 16-bit codes; 0 marks an invalid pixel
DEPTH_STEP_PIXELS = 1 / 16   # depth resolved to this fraction of a pixel's footprint at the nearest depth
OCTAHEDRAL_LEVELS = 255      # 8-bit codes per axis; 0 marks an invalid normal
FIELD_LEVELS = 255           # 8-bit codes of the distance field within its clip range


def depth_quantization(depth: np.ndarray, focal: float) -> tuple[float, float]:
    """(near, step) of the 16-bit code of a depth map (H, W) with 0 = invalid.

    The step is DEPTH_STEP_PIXELS of a pixel's footprint at the nearest depth (finer is invisible
    and costs bytes), coarser only where the depth range needs more than 16 bits."""
    valid = depth[depth > 0]
    if valid.size == 0:
        return 0.0, 1.0
    near, far = float(valid.min()), float(valid.max())
    return near, max((far - near) / (DEPTH_LEVELS - 1), near / focal * DEPTH_STEP_PIXELS)


def encode_depth(depth: np.ndarray, near: float, step: float) -> np.ndarray:
    """(H, W) depth, 0 = invalid -> (H, W) uint16 codes; error at most step / 2."""
    valid = depth > 0
    codes = np.zeros(depth.shape, np.uint16)
    codes[valid] = 1 + np.clip(np.rint((depth[valid] - near) / step), 0, DEPTH_LEVELS - 1).astype(np.uint16)
    return codes


def decode_depth(codes: np.ndarray, near: float, step: float) -> np.ndarray:
    """(H, W) uint16 codes -> (H, W) float32 depth, 0 where the code is 0."""
    depth = near + (codes.astype(np.float64) - 1) * step
    return np.where(codes > 0, depth, 0).astype(np.float32)


def encode_normals(normals: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals, zero = invalid -> (H, W, 2) uint8 octahedral codes (Cigolle et al.
    2014), each axis in 1..255; angular error below 1 degree (0.3 on average)."""
    n = normals.astype(np.float64)
    norm1 = np.abs(n).sum(axis=-1, keepdims=True)
    valid = norm1[..., 0] > 1e-6
    p = n / np.where(norm1 > 1e-6, norm1, 1.0)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    sign_x, sign_y = np.where(x >= 0, 1.0, -1.0), np.where(y >= 0, 1.0, -1.0)
    u = np.where(z >= 0, x, (1 - np.abs(y)) * sign_x)  # the lower half folded over the diagonals
    v = np.where(z >= 0, y, (1 - np.abs(x)) * sign_y)
    half = (OCTAHEDRAL_LEVELS - 1) / 2
    codes = np.stack([np.rint((u + 1) * half) + 1, np.rint((v + 1) * half) + 1], axis=-1)
    return np.where(valid[..., None], codes, 0).astype(np.uint8)


def decode_normals(codes: np.ndarray) -> np.ndarray:
    """(H, W, 2) uint8 octahedral codes -> (H, W, 3) float32 unit normals, zero where invalid."""
    half = (OCTAHEDRAL_LEVELS - 1) / 2
    u = (codes[..., 0].astype(np.float64) - 1) / half - 1
    v = (codes[..., 1].astype(np.float64) - 1) / half - 1
    z = 1 - np.abs(u) - np.abs(v)
    fold = np.maximum(-z, 0)  # unfold the lower half
    n = np.stack([u - np.where(u >= 0, fold, -fold), v - np.where(v >= 0, fold, -fold), z], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where((codes[..., :1] > 0), n, 0).astype(np.float32)


def encode_field(field: np.ndarray, clip: float) -> np.ndarray:
    """Signed distances (any shape) -> uint8 codes of the values clipped to [-clip, clip]; error at
    most clip / (FIELD_LEVELS - 1). Clipping changes no band test when `clip` exceeds the band's
    limits by a grid cell's diagonal: a distance is 1-Lipschitz, so no corner of a cell that a band
    point lies in is clipped."""
    scaled = (np.clip(field.astype(np.float64), -clip, clip) + clip) / (2 * clip) * (FIELD_LEVELS - 1)
    return np.rint(scaled).astype(np.uint8)


def decode_field(codes: np.ndarray, clip: float) -> np.ndarray:
    """uint8 codes (any shape) -> float32 signed distances in [-clip, clip]."""
    return (codes.astype(np.float64) / (FIELD_LEVELS - 1) * 2 * clip - clip).astype(np.float32)
