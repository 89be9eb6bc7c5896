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
