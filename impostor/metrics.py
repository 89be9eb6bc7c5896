"""Image metrics against ground truth: PSNR and SSIM (scikit-image) inside masks, mask IoU, depth error."""
from __future__ import annotations

import cv2
import numpy as np
from skimage.metrics import structural_similarity

INTERIOR_EROSION_PX = 2
_SSIM_WINDOW = 7  # scikit-image's default window (gaussian_weights off)


def interior_mask(gt_mask: np.ndarray, mask: np.ndarray, erosion: int = INTERIOR_EROSION_PX) -> np.ndarray:
    """Pixels covered by both, eroded by `erosion` px (silhouettes excluded)."""
    both = (gt_mask & mask).astype(np.uint8)
    k = 2 * erosion + 1
    return cv2.erode(both, np.ones((k, k), np.uint8)) > 0 if erosion else both > 0


def psnr(gt: np.ndarray, image: np.ndarray, mask: np.ndarray) -> float:
    """PSNR in dB over mask pixels of [0, 1] images; inf when identical."""
    if not mask.any():
        return float("nan")
    mse = float(np.mean((gt[mask].astype(np.float64) - image[mask].astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(1.0 / mse)


def ssim_map(gt: np.ndarray, image: np.ndarray, region: np.ndarray) -> np.ndarray:
    """(H, W) scikit-image SSIM map (channels averaged) of [0, 1] images that are both 0 outside `region`,
    valid on `region`: computed on its bounding box padded by two windows, where the zeros around it
    make the box's border handling (reflection) see what the whole image would."""
    rows, cols = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    smap = np.ones(region.shape)
    if not rows.size:
        return smap
    pad = 2 * _SSIM_WINDOW
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, region.shape[0])
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, region.shape[1])
    _, box = structural_similarity(gt[r0:r1, c0:c1].astype(np.float64), image[r0:r1, c0:c1].astype(np.float64),
                                   channel_axis=-1, data_range=1.0, full=True, win_size=_SSIM_WINDOW)
    smap[r0:r1, c0:c1] = box.mean(axis=-1)
    return smap


def ssim(gt: np.ndarray, image: np.ndarray, mask: np.ndarray) -> float:
    """Mean of scikit-image's SSIM map over mask pixels."""
    if not mask.any():
        return float("nan")
    _, smap = structural_similarity(gt.astype(np.float64), image.astype(np.float64), channel_axis=-1,
                                    data_range=1.0, full=True)
    return float(smap.mean(axis=-1)[mask].mean())


def _mean_on(values: np.ndarray, mask: np.ndarray) -> float:
    return float(values[mask].mean()) if mask.any() else float("nan")


def compare(gt_color, gt_depth, color, depth) -> dict:
    """All figures for one rendered view against its ground truth (colors in [0, 1], depth 0 = empty)."""
    gm, m = gt_depth > 0, depth > 0
    union = gm | m
    inner = interior_mask(gm, m)
    gtc = np.where(gm[..., None], gt_color, 0.0)
    c = np.where(m[..., None], color, 0.0)
    rel = np.abs(depth[inner] - gt_depth[inner]) / gt_depth[inner]
    smap = ssim_map(gtc, c, union)  # one map for both means: both images are 0 outside the union
    return {"psnr_interior": psnr(gtc, c, inner), "ssim_interior": _mean_on(smap, inner),
            "psnr_union": psnr(gtc, c, union), "ssim_union": _mean_on(smap, union),
            "iou": float((gm & m).sum() / max(union.sum(), 1)),
            "depth_median_rel_error": float(np.median(rel)) if rel.size else float("nan")}


def error_heatmap(gt_color, color, gt_mask, mask, scale: float = 4.0) -> np.ndarray:
    """uint8 RGB heatmap of |error| (turbo), with missing pixels red and extra pixels green."""
    err = np.abs(gt_color.astype(np.float64) - color).mean(axis=-1) * scale
    heat = cv2.applyColorMap((np.clip(err, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    heat[~(gt_mask | mask)] = 0
    heat[gt_mask & ~mask] = (255, 0, 0)
    heat[mask & ~gt_mask] = (0, 255, 0)
    return heat


def source_coloring(source: np.ndarray, views: int) -> np.ndarray:
    """uint8 RGB image of which reference view gave each pixel (thesis fig. 4.5); black = none."""
    hues = (np.arange(views) * 0.61803398875 % 1.0 * 179).astype(np.uint8)
    hsv = np.stack([hues, np.full(views, 200, np.uint8), np.full(views, 255, np.uint8)], -1)[None]
    palette = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]
    out = np.zeros(source.shape + (3,), np.uint8)
    ok = source >= 0
    out[ok] = palette[source[ok] % views]
    return out
