"""Greedy view selection by surface coverage (the thesis's manual coverage aid of §4.3.2, automated)."""
from __future__ import annotations

import numpy as np


def choose_views(visibility: np.ndarray, count: int | None = None, coverage: float | None = None,
                 min_cos: float = 0.3) -> list[int]:
    """Greedy coverage: repeatedly take the view that adds most, a surface point counting 1 when newly
    seen and half as much for each time it is already seen (so past full coverage, views add redundancy
    where it is thinnest). Stops at `count` views or once `coverage` of the surface is seen."""
    good = visibility >= min_cos
    seen = np.zeros(visibility.shape[1])
    chosen: list[int] = []
    target = count if count is not None else len(visibility)
    while len(chosen) < target:
        gain = good @ (0.5 ** seen)
        gain[chosen] = -1
        best = int(np.argmax(gain))
        if gain[best] <= 0:
            break
        chosen.append(best)
        seen += good[best]
        if coverage is not None and np.mean(seen > 0) >= coverage:
            break
    return sorted(chosen)
