"""Proxy stage: Open3D quadric decimation of the dense mesh into levels of detail, to triangle
counts or to an error budget, each with its measured distance to the dense mesh.

A fused mesh is first clustered to a grid of `cluster_cells` along its diagonal (Open3D vertex
clustering): quadric decimation straight from the noisy, holed marching-cubes surface stalls
(a 500-triangle target stopped at 1885 on the synthetic torus) and keeps noise; clustered first,
the 2k level's Chamfer distance to the truth went from 0.49 % to 0.28 % of the diagonal.
"""
from __future__ import annotations

import numpy as np

from capture.mesh import Mesh, simplify_lods, surface_error, surface_samples, to_open3d

_SAMPLES = 40_000
_BUDGET_SEARCH_STEPS = 10


def presimplify(mesh: Mesh, cells: int) -> Mesh:
    """Vertex clustering on a grid of `cells` along the diagonal, cleaned of what clustering breaks."""
    clustered = to_open3d(mesh).simplify_vertex_clustering(voxel_size=mesh.diagonal / cells)
    clustered.remove_degenerate_triangles()
    clustered.remove_duplicated_triangles()
    clustered.remove_non_manifold_edges()
    clustered.remove_unreferenced_vertices()
    return Mesh(np.asarray(clustered.vertices), np.asarray(clustered.triangles))


def proxy_lods(dense: Mesh, faces: tuple[int, ...], error_budget: float | None = None,
               cluster_cells: int = 100) -> dict[str, tuple[Mesh, dict]]:
    """File name -> (mesh, error to `dense`) of the levels of detail at `faces` triangles
    (lod_<target>.ply; decimation may land a few triangles short) plus, with `error_budget` (Chamfer
    distance as a fraction of the bounding-box diagonal), the smallest level within it
    (lod_budget.ply). The clustering grid is `cluster_cells` for an 8k largest level and grows with
    its square root above that (a surface's triangle count goes with the grid squared);
    cluster_cells = 0 decimates the dense mesh directly."""
    if any(int(n) < 4 for n in faces):
        raise ValueError(f"proxy triangle counts must be at least 4, got {list(faces)}")
    points, _ = surface_samples(dense, _SAMPLES)
    base = dense
    if cluster_cells and len(dense.faces) > 10 * max(faces):
        clustered = presimplify(dense, int(np.ceil(cluster_cells * max(1.0, np.sqrt(max(faces) / 8000)))))
        if len(clustered.faces) > 2 * max(faces):  # a coarser grid than the largest level needs: skip it
            base = clustered
    targets = sorted(int(n) for n in faces)
    lods = {f"lod_{n}.ply": (m, surface_error(m, points, dense, dense.diagonal))
            for n, m in zip(targets, simplify_lods(base, tuple(targets)))}
    if error_budget is not None:
        lods["lod_budget.ply"] = smallest_within(base, points, dense, error_budget)
    return lods


def smallest_within(base: Mesh, points: np.ndarray, dense: Mesh, error_budget: float) -> tuple[Mesh, dict]:
    """Bisection on log(triangle count) for the fewest triangles, decimated from `base`, whose Chamfer
    error to `dense` (sampled at `points`) is within the budget."""
    if error_budget <= 0:
        raise ValueError(f"proxy error budget must be positive, got {error_budget}")
    source = to_open3d(base)
    lo, hi = 4.0, float(len(base.faces))
    best = (base, surface_error(base, points, dense, dense.diagonal))
    for _ in range(_BUDGET_SEARCH_STEPS):
        mid = int(round(np.sqrt(lo * hi)))
        if mid >= hi or mid <= lo:
            break
        m = source.simplify_quadric_decimation(target_number_of_triangles=mid)
        candidate = Mesh(np.asarray(m.vertices), np.asarray(m.triangles)).with_normals()
        error = surface_error(candidate, points, dense, dense.diagonal)
        if error["chamfer"] <= error_budget:
            best, hi = (candidate, error), float(mid)
        else:
            lo = float(mid)
    return best
