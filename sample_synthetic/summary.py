"""A human-readable check of a synthetic capture's ground truth."""
from __future__ import annotations

import numpy as np

from capture import Capture, reprojection_residuals


def neighbour_pairs(capture: Capture, max_pairs: int = 24) -> list[tuple[int, int]]:
    """Each view with its closest other view by viewing direction (deduplicated)."""
    axes = np.array([v.pose.axis for v in capture])
    cos = axes @ axes.T
    np.fill_diagonal(cos, -2)
    pairs = sorted({tuple(sorted((i, int(np.argmax(cos[i]))))) for i in range(len(capture))})
    return pairs[:max_pairs]


def depth_consistency(capture: Capture, max_pairs: int = 24) -> np.ndarray:
    """Relative reprojection residuals pooled over neighbouring view pairs (both directions)."""
    res = []
    for i, j in neighbour_pairs(capture, max_pairs):
        for a, b in ((capture[i], capture[j]), (capture[j], capture[i])):
            res.append(reprojection_residuals(a.camera, a.pose, a.depth, b.camera, b.pose, b.depth))
    return np.concatenate(res) if res else np.zeros(0)


def consistency_summary(capture: Capture) -> str:
    r = depth_consistency(capture)
    if r.size == 0:
        return "depth consistency: no overlapping view pairs"
    return (f"depth consistency over {len(neighbour_pairs(capture))} neighbouring pairs, {r.size} pixels: "
            f"median relative residual {np.median(r):.2e}, {100 * np.mean(r < 1e-3):.1f}% below 1e-3 "
            f"(the rest: occlusions and sub-pixel relief)")


def contact_sheet(capture: Capture, path, columns: int = 6, thumb_width: int = 160, max_views: int = 36):
    """A PNG of the first views: color above depth (turbo colormap, near = red) per tile."""
    import cv2

    from capture.files import write_image

    tiles = []
    for view in capture.views[:max_views]:
        scale = thumb_width / view.camera.width
        size = (thumb_width, max(1, round(view.camera.height * scale)))
        color = cv2.resize(view.image, size, interpolation=cv2.INTER_AREA)
        d = view.depth
        valid = d > 0
        if valid.any():
            lo, hi = d[valid].min(), d[valid].max()
            t = np.where(valid, 1 - (d - lo) / max(hi - lo, 1e-12), 0)
        else:
            t = np.zeros_like(d)
        depth = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
        depth[~valid] = 0
        depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
        tiles.append(np.vstack([color, depth]))
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + columns]) for i in range(0, len(tiles), columns)]
    return write_image(path, np.vstack(rows))
