"""Photos a reconstruction does not need, set aside before SfM: blurry ones, badly exposed ones and
near-duplicates. Each costs feature extraction and matching against every other photo, and a blurry
or badly exposed one that registers gives MVS and the reference colours its blur.

Every figure is relative or normalized, so that a capture's own look (a black backdrop, weak texture,
a blur shared by every photo) drops nothing:
- sharpness: the Laplacian's variance over that of the half-size image's Laplacian. Blur takes the
  finest scale away first; weak texture lowers both. Measured on the working images at 640 px: every
  photo of templeSparseRing, the torus octa:2 (66 views), a room capture and a 160-photo hand-held walk
  lies within 0.83-1.45 of its capture's median, monstree's hand-held phone photos within 0.54-1.14;
  a Gaussian blur of sigma 1 px gives 0.11-0.33 of it.
- exposure: the 99th percentile of luminance under 0.08 (nothing lit), the 1st over 0.92 (washed out),
  or over 40 % of the pixels clipped white.
- near-duplicates: 32x24 thumbnails, each over its mean (exposure aside), mean absolute difference.
  Distinct views of those captures lie 0.17-0.41 apart (nearest neighbour), a copy of a photo
  brightened or re-encoded about 0.001. templeSparseRing's 0001 and 0011, one viewpoint shot twice,
  lie 0.009 apart and both are kept: with 0011 set aside, leave-one-out of 4 photos scored 25.08 dB
  perpixel against 26.41 with it (one run each), its second look helps MVS. So only what is the
  same picture within noise goes. Of two such photos the sharper is kept.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_ANALYSIS_SIZE = 640      # longest side the figures are measured at (the working images can be 1600)
_THUMBNAIL = (32, 24)     # (width, height) of the near-duplicate thumbnails
_BLUR_RATIO = 0.4         # sharpness below this fraction of the capture's median: blurry
_DARK_P99 = 0.08          # 99th percentile of luminance (in [0, 1]) below this: too dark
_BRIGHT_P1 = 0.92         # 1st percentile above this: washed out
_CLIPPED_SHARE = 0.4      # share of pixels at 0.99 or more above this: overexposed
_DUPLICATE_DISTANCE = 0.005  # thumbnails closer than this (mean absolute difference): near-duplicates


@dataclass(frozen=True)
class PhotoFigures:
    sharpness: float
    p1: float               # 1st and 99th percentiles of luminance, in [0, 1]
    p99: float
    clipped: float          # share of pixels at 0.99 or more
    thumbnail: np.ndarray   # (24, 32) float32, over its mean


def photo_figures(image: np.ndarray) -> PhotoFigures:
    """The screening figures of one photo, (H, W, 3) or (H, W) uint8."""
    import cv2

    grey = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY)
    scale = _ANALYSIS_SIZE / max(grey.shape)
    if scale < 1:
        grey = cv2.resize(grey, (max(1, round(grey.shape[1] * scale)), max(1, round(grey.shape[0] * scale))),
                          interpolation=cv2.INTER_AREA)
    grey = grey.astype(np.float32) / 255
    fine = cv2.Laplacian(grey, cv2.CV_32F).var()
    coarse = cv2.Laplacian(cv2.pyrDown(grey), cv2.CV_32F).var() if min(grey.shape) >= 8 else 0.0
    thumbnail = cv2.resize(grey, _THUMBNAIL, interpolation=cv2.INTER_AREA)
    p1, p99 = np.percentile(grey, [1, 99])
    return PhotoFigures(float(fine / coarse) if coarse > 1e-12 else 0.0, float(p1), float(p99),
                        float((grey >= 0.99).mean()), thumbnail / max(float(thumbnail.mean()), 1e-6))


def screen(figures: dict[str, PhotoFigures]) -> tuple[list[str], list[dict[str, str]]]:
    """The photos to keep (in the order given) and those set aside, each {"name", "reason"}."""
    if not figures:
        return [], []
    median = float(np.median([f.sharpness for f in figures.values()]))
    dropped: dict[str, str] = {}
    for name, f in figures.items():
        if f.p99 < _DARK_P99:
            dropped[name] = f"too dark (99th percentile of luminance {f.p99:.3f} < {_DARK_P99})"
        elif f.p1 > _BRIGHT_P1:
            dropped[name] = f"washed out (1st percentile of luminance {f.p1:.3f} > {_BRIGHT_P1})"
        elif f.clipped > _CLIPPED_SHARE:
            dropped[name] = f"overexposed ({f.clipped:.0%} of the pixels clipped white)"
        elif median > 0 and f.sharpness < _BLUR_RATIO * median:
            dropped[name] = (f"blurry (sharpness {f.sharpness:.3f}, {f.sharpness / median:.2f} of the capture's "
                             f"median {median:.3f})")
    kept_order, thumbnails = [], np.empty((len(figures),) + _THUMBNAIL[::-1], np.float32)
    for name in sorted((n for n in figures if n not in dropped), key=lambda n: (-figures[n].sharpness, n)):
        distances = np.abs(thumbnails[:len(kept_order)] - figures[name].thumbnail).mean(axis=(1, 2))
        if len(distances) and distances.min() < _DUPLICATE_DISTANCE:
            twin = kept_order[int(distances.argmin())]
            dropped[name] = (f"near-duplicate of {twin} (thumbnail distance {distances.min():.4f} < "
                             f"{_DUPLICATE_DISTANCE})")
            continue
        thumbnails[len(kept_order)] = figures[name].thumbnail
        kept_order.append(name)
    kept = set(kept_order)
    return ([n for n in figures if n in kept],
            [{"name": n, "reason": dropped[n]} for n in figures if n in dropped])
