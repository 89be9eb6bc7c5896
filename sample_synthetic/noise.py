"""Deterministic 3D value noise in numpy (integer hashing), for procedural relief."""
from __future__ import annotations

import numpy as np


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice -> uniform [0, 1), via a multiply-xorshift mix in uint32 (wraps by design)."""
    h = (ix.astype(np.uint32) * np.uint32(0x8DA6B343)) ^ (iy.astype(np.uint32) * np.uint32(0xD8163841))
    h ^= iz.astype(np.uint32) * np.uint32(0xCB1AB31F)
    h ^= np.uint32((seed * 0x9E3779B9) & 0xFFFFFFFF)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return h.astype(np.float64) / 4294967296.0


def value_noise(p: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth noise in [0, 1) at points p (..., 3), unit lattice, quintic interpolation."""
    p = np.asarray(p, dtype=np.float64)
    i = np.floor(p)
    f = p - i
    w = f * f * f * (f * (f * 6 - 15) + 10)
    i = i.astype(np.int64)
    out = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                corner = _hash01(i[..., 0] + dx, i[..., 1] + dy, i[..., 2] + dz, seed)
                weight = ((w[..., 0] if dx else 1 - w[..., 0]) * (w[..., 1] if dy else 1 - w[..., 1])
                          * (w[..., 2] if dz else 1 - w[..., 2]))
                out = out + corner * weight
    return out


def fbm(p: np.ndarray, octaves: int = 5, seed: int = 0, lacunarity: float = 2.0, gain: float = 0.5) -> np.ndarray:
    """Fractal sum of value noise, centered: roughly in [-0.5, 0.5]."""
    total, amp, norm = 0.0, 1.0, 0.0
    p = np.asarray(p, dtype=np.float64)
    for o in range(octaves):
        total = total + amp * (value_noise(p, seed + 101 * o) - 0.5)
        norm += amp
        p = p * lacunarity
        amp *= gain
    return total / norm
