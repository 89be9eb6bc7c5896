"""Proxy stage: levels of detail of the closed surface (reconstruct.closure), each one watertight
and 2-manifold, checked after decimation, with its measured distance to the surface.

Open3D's quadric decimation does not preserve topology (FIELD-NOTES: Open3D#4083): a level that
fails the check (boundary or non-manifold edges, non-manifold vertices, self-intersections) is
decimated again from the full surface rather than from the next finer level, then at nearby triangle
counts; a level that no attempt makes closed is rejected with the reasons, never written.
"""
from __future__ import annotations

import numpy as np

from capture.mesh import Mesh, outward, surface_error, surface_samples, to_open3d

from .closure import manifold_check

_SAMPLES = 40_000
_BUDGET_SEARCH_STEPS = 10
_RETRY_SCALES = (1.0, 0.9, 1.1, 0.8, 1.25)  # target multipliers tried when a decimation breaks the topology


def decimate_closed(source: Mesh, target: int, finer: Mesh | None = None) -> tuple[Mesh | None, list[str]]:
    """Quadric decimation of `source` (or of `finer`, a closed level above, which is faster) to about
    `target` triangles, checked closed; (None, failures) when no attempt is."""
    failures = []
    starts = [finer, source] if finer is not None else [source]
    for scale in _RETRY_SCALES:
        for start in starts:
            n = max(4, int(round(target * scale)))
            m = to_open3d(start).simplify_quadric_decimation(target_number_of_triangles=n)
            m.remove_degenerate_triangles()
            m.remove_unreferenced_vertices()
            candidate = Mesh(np.asarray(m.vertices), np.asarray(m.triangles))
            check = manifold_check(candidate, self_intersection=True)
            if check["watertight"] and len(candidate.faces) >= 4:
                return outward(candidate).with_normals(), failures
            failures.append(f"{n} triangles from {len(start.faces)}: {_broken(check)}")
        starts = [source]
    return None, failures


def _broken(check: dict) -> str:
    """What a failed manifold_check found, in words."""
    found = [words for key, words in (("edge_manifold", "boundary or non-manifold edges"),
                                      ("vertex_manifold", "non-manifold vertices")) if not check[key]]
    if check.get("self_intersecting"):
        found.append("self-intersections")
    return ", ".join(found) or "fewer than 4 triangles"


def proxy_lods(closed: Mesh, faces: tuple[int, ...], error_budget: float | None = None
               ) -> tuple[dict[str, tuple[Mesh, dict]], dict[str, list[str]]]:
    """File name -> (mesh, error to `closed` and topology checks) of the levels at `faces` triangles
    (lod_<target>.ply; decimation may land a few triangles off) plus, with `error_budget` (Chamfer
    distance as a fraction of the bounding-box diagonal), the smallest closed level within it
    (lod_budget.ply); and, per level, the decimations that broke the topology (rejected levels have
    no mesh)."""
    if any(int(n) < 4 for n in faces):
        raise ValueError(f"proxy triangle counts must be at least 4, got {list(faces)}")
    points, _ = surface_samples(closed, _SAMPLES)
    lods, failures, finer = {}, {}, None
    for n in sorted((int(n) for n in faces), reverse=True):
        name = f"lod_{n}.ply"
        mesh, failures[name] = decimate_closed(closed, n, finer)
        if mesh is not None:
            lods[name] = (mesh, _figures(mesh, points, closed))
            finer = mesh
    if error_budget is not None:
        budget = smallest_within(closed, points, error_budget)
        if budget is not None:
            lods["lod_budget.ply"] = budget
    return dict(sorted(lods.items(), key=lambda kv: len(kv[1][0].faces))), failures


def _figures(mesh: Mesh, points: np.ndarray, closed: Mesh) -> dict:
    return {**surface_error(mesh, points, closed, closed.diagonal), **manifold_check(mesh, self_intersection=True)}


def smallest_within(closed: Mesh, points: np.ndarray, error_budget: float) -> tuple[Mesh, dict] | None:
    """Bisection on log(triangle count) for the fewest triangles of a closed decimation of `closed`
    whose Chamfer error to it (sampled at `points`) is within the budget."""
    if error_budget <= 0:
        raise ValueError(f"proxy error budget must be positive, got {error_budget}")
    lo, hi = 4.0, float(len(closed.faces))
    best = None
    for _ in range(_BUDGET_SEARCH_STEPS):
        mid = int(round(np.sqrt(lo * hi)))
        if mid >= hi or mid <= lo:
            break
        candidate, _ = decimate_closed(closed, mid)
        error = _figures(candidate, points, closed) if candidate is not None else None
        if error is not None and error["chamfer"] <= error_budget:
            best, hi = (candidate, error), float(mid)
        else:
            lo = float(mid)
    return best
