"""Proxy stage: levels of detail of the closed surface (reconstruct.closure), each one watertight
and 2-manifold, checked after decimation, with its measured distance to the surface.

Open3D's quadric decimation does not preserve topology (FIELD-NOTES: Open3D#4083): a level that
fails the check (boundary or non-manifold edges, non-manifold vertices, self-intersections) is
decimated again from the full surface rather than from the next finer level, then rebuilt: the
surface re-extracted by marching cubes from its signed distance on coarser grids (4x, 2x, 1x the
target's triangle count) and decimated from there (on templeSparseRing's thin columns every direct
decimation self-intersected); a level that no attempt makes closed is rejected with the reasons,
never written.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from capture import CaptureError
from capture.mesh import (Mesh, clipped_signed_distance, outward, read_mesh, surface_error, surface_samples,
                          to_open3d)

from .closure import manifold_check

_SAMPLES = 40_000
_BUDGET_SEARCH_STEPS = 10
_REMESH_RATIOS = (4, 2, 1)  # coarser surfaces tried, in triangles per target triangle, when decimation breaks it


def remeshed(closed: Mesh, triangles: int) -> Mesh:
    """`closed` re-extracted by marching cubes from its signed distance on a grid sized to give about
    `triangles` triangles (a watertight surface of area A on spacing h has about 2 A / h^2 of them):
    thin parts that quadric decimation folds into self-intersections at high ratios survive a
    coarser grid whole."""
    from skimage.measure import marching_cubes

    from .closure import _largest_components

    area = float(np.linalg.norm(closed.face_normals(unit=False), axis=1).sum() / 2)
    spacing = np.sqrt(2 * area / triangles)
    lo, hi = closed.bounds
    lo, hi = lo - 2 * spacing, hi + 2 * spacing
    shape = [int(np.ceil((hi[k] - lo[k]) / spacing)) + 1 for k in range(3)]
    sdf = clipped_signed_distance(closed, lo, spacing, shape, 2 * spacing)  # only the zero level is read
    verts, faces, _, _ = marching_cubes(sdf, 0.0, spacing=(spacing,) * 3, allow_degenerate=False, method="lorensen")
    return _largest_components(Mesh(verts[:, ::-1] + lo, faces), 0.05)


def decimate_closed(source: Mesh, target: int, finer: Mesh | None = None) -> tuple[Mesh | None, list[str]]:
    """Quadric decimation to about `target` triangles, checked closed: from `finer` (a closed level
    above, faster) or the full `source`, then from `source` re-extracted on coarser grids (see
    `remeshed`); (None, failures) when no attempt is closed."""
    failures = []
    starts = [("the level above", lambda: finer)] if finer is not None else []
    starts += [("the closed surface", lambda: source)]
    starts += [(f"the surface remeshed to ~{k}x", lambda k=k: remeshed(source, k * target)) for k in _REMESH_RATIOS]
    for label, start in starts:
        base = start()
        n = max(4, int(target))
        m = to_open3d(base).simplify_quadric_decimation(target_number_of_triangles=n) if len(base.faces) > n \
            else to_open3d(base)
        m.remove_degenerate_triangles()
        m.remove_unreferenced_vertices()
        # checked as it will be stored: PLY positions are float32, and rounding can make a near-touching
        # pair of faces intersect (a templeSparseRing level passed in float64 and failed once re-read)
        candidate = Mesh(np.asarray(m.vertices).astype(np.float32), np.asarray(m.triangles))
        check = manifold_check(candidate, self_intersection=True)
        if check["watertight"] and len(candidate.faces) >= 4:
            return outward(candidate).with_normals(), failures
        failures.append(f"{n} triangles from {label} ({len(base.faces)}): {_broken(check)}")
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
    check = manifold_check(closed)
    if not check["watertight"]:  # decimation keeps boundaries, and remeshing needs an inside: no level can close
        reason = f"the surface to decimate is not closed ({_broken(check)})"
        return {}, {f"lod_{int(n)}.ply": [reason] for n in faces}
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


def proxy_stage(work, surface: str, faces: tuple[int, ...], error_budget: float | None = None) -> dict:
    """Stage entry: closed LODs of work/`surface` into work/proxy/lod_<n>.ply (the folder emptied first:
    levels of an earlier run with other targets must not linger); returns each level's figures, the
    rejected levels and the decimations retried. No closed level at all is an error."""
    work = Path(work)
    folder = work / "proxy"
    shutil.rmtree(folder, ignore_errors=True)
    lods, failures = proxy_lods(read_mesh(work / surface), faces, error_budget)
    for name, (mesh, _) in lods.items():
        mesh.write_ply(folder / name)
    levels = {name: {"triangles": len(mesh.faces), **figures} for name, (mesh, figures) in lods.items()}
    rejected = {name: reasons for name, reasons in failures.items() if name not in lods}
    if not lods:
        raise CaptureError(f"{work / surface}: no proxy level stayed watertight: {rejected}")
    return {"levels": levels, "rejected": rejected,
            "retried": {name: reasons for name, reasons in failures.items() if reasons and name in lods}}
