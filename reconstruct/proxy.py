"""Proxy stage: levels of detail of the closed surface (reconstruct.closure), each one watertight
and 2-manifold, checked after decimation, with its measured distance to the surface.

Open3D's quadric decimation does not preserve topology (FIELD-NOTES: Open3D#4083): a level that
fails the check (boundary or non-manifold edges, non-manifold vertices, self-intersections) is
decimated again from the full surface rather than from the next finer level, then rebuilt: the
surface re-extracted by marching cubes from its signed distance on coarser grids (4x, 2x, 1x the
target's triangle count) and decimated from there (on templeSparseRing's thin columns every direct
decimation self-intersected); a level that no attempt makes closed is rejected with the reasons,
never written.

The levels are decimated from the surface made consistent with the masks (`consistent_with_masks`):
the closed surface lies a pixel or two inside the object's silhouettes (the truncated distance
follows MVS depth, which stops short of an edge), so a proxy decimated from it cut the outline of
every renderer that draws its silhouette (templeSparseRing: its silhouettes held 91 % of the masks'
pixels; perpixel's leave-one-out union PSNR 17.9 dB). Dilated by as much as it falls short and cut by
the masks' visual hull, the outline is the masks' wherever a mask is tight, and the relief the
surface's elsewhere.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from capture import CaptureError
from capture.mesh import (Mesh, clipped_signed_distance, grid_nodes, outward, read_mesh, surface_error,
                          surface_samples, to_open3d)

from .closure import _largest_components, manifold_check

_SAMPLES = 40_000
_BUDGET_SEARCH_STEPS = 10
_REMESH_RATIOS = (4, 2, 1)  # coarser surfaces tried, in triangles per target triangle, when decimation breaks it


_HULL_CELLS = 256            # grid cells along the longest side of the dilated surface's box (temple: 0.6 px)
_SHORTFALL_PERCENTILE = 75   # of the mask pixels outside the surface's silhouette: the dilation covers this
                             # many of them (the rest: pieces of backdrop a mask kept, far from the object)
_MAX_SHORTFALL = 0.05        # of the surface's bounding radius: a dilation no larger than this
_CREASE_SMOOTHING = 0.5      # grid cells (Gaussian sigma): on the dino the 8000-face level came from the
                             # coarsest remesh without it and from a finer one with it (2x in a run, 4x in a
                             # one-off decimation: its silhouettes' mask IoU 0.956 -> 0.966); the surface's
                             # own IoU 0.976 -> 0.975


def mask_distances(view) -> np.ndarray:
    """(H, W) float32 signed distance in pixels from each pixel centre to the mask's edge (negative
    inside the mask; the edge lies halfway between a mask pixel and its background neighbour)."""
    import cv2

    mask = view.mask.astype(np.uint8)
    inside = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    outside = cv2.distanceTransform(1 - mask, cv2.DIST_L2, 5)
    return np.where(mask > 0, 0.5 - inside, outside - 0.5).astype(np.float32)


def hull_distance(views, distances: list[np.ndarray], X: np.ndarray) -> np.ndarray:
    """(N,) approximate signed distance (world units, positive outside) of points X (N, 3) to the
    visual hull of the views' masks: the largest over views of the point's image distance to the mask
    (`distances`, from mask_distances) times its depth over the focal length. A view does not cut what
    it does not frame (outside its image or behind it: unknown, not free)."""
    from capture.geometry import bilinear_taps, gather_bilinear, project_points

    field = np.full(len(X), -np.inf)
    for view, distance in zip(views, distances):
        uv, z = project_points(view.camera, view.pose, X)  # behind the camera: NaN, never inside
        taps = bilinear_taps(uv, view.camera.width, view.camera.height)
        d = gather_bilinear(distance, taps) * z / view.camera.K[0, 0]
        field = np.where(taps.inside, np.maximum(field, d), field)
    return field


def silhouette_shortfall(surface: Mesh, views, silhouettes: list[np.ndarray]) -> float:
    """World distance by which `surface`'s `silhouettes` (one per view) fall short of the views' masks:
    each mask pixel outside the silhouette at its distance (pixels) to it, times the surface centre's
    depth over the focal length; the _SHORTFALL_PERCENTILE-th of them over every view (0 when none is
    short)."""
    import cv2

    centre = surface.vertices.mean(axis=0)
    short = []
    for view, inside in zip(views, silhouettes):
        inside = inside.astype(np.uint8)
        outside_px = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 5)[view.mask & (inside == 0)]
        short.append(outside_px * (view.pose.R @ centre + view.pose.t)[2] / view.camera.K[0, 0])
    short = np.concatenate(short) if short else np.zeros(0)
    return float(np.percentile(short, _SHORTFALL_PERCENTILE)) if short.size else 0.0


def consistent_with_masks(surface: Mesh, views, cells: int = _HULL_CELLS) -> tuple[Mesh, dict]:
    """`surface` (closed) dilated by its silhouette_shortfall (at most _MAX_SHORTFALL of its radius)
    and cut by the visual hull of the views' masks (views: camera, pose, mask): the zero level of
    max(distance to the surface - dilation, hull_distance) by marching cubes on `cells` along the
    longest side, its largest pieces kept.
    Returns the mesh and the figures (dilation, silhouette IoU against the masks before and after);
    the surface itself when fewer than two views have a mask."""
    from scipy.ndimage import gaussian_filter
    from skimage.measure import marching_cubes

    from .masks import mask_iou, silhouette

    views = [v for v in views if v.mask is not None and v.mask.any()]
    if len(views) < 2:
        return surface, {"skipped": f"{len(views)} view(s) with a mask: no hull to cut by"}
    _, radius = surface.bounding_sphere()
    outlines = [silhouette(surface, v.camera, v.pose) for v in views]
    dilation = min(silhouette_shortfall(surface, views, outlines), _MAX_SHORTFALL * radius)
    lo, hi = surface.bounds
    spacing = float((hi - lo).max() + 2 * dilation) / cells
    lo, hi = lo - dilation - 3 * spacing, hi + dilation + 3 * spacing
    shape = [int(np.ceil((hi[k] - lo[k]) / spacing)) + 1 for k in range(3)]
    clip = dilation + 3 * spacing  # only the zero level is read
    field = clipped_signed_distance(surface, lo, spacing, shape, clip) - dilation  # (Z, Y, X)
    # the hull can only cut what the dilated surface holds (and the nodes next to its level, for the
    # crossings' interpolation)
    held = field < 2 * spacing
    nodes = grid_nodes(lo, spacing, shape).astype(np.float64)[held.ravel()]
    distances = [mask_distances(v) for v in views]
    field[held] = np.maximum(field[held], hull_distance(views, distances, nodes))
    # the max() leaves a crease where the hull cuts the surface, which quadric decimation folds into
    # self-intersections: rounded off, the levels decimate from finer starts (see _CREASE_SMOOTHING)
    field = gaussian_filter(field, _CREASE_SMOOTHING, mode="nearest")
    field[[0, -1]] = field[:, [0, -1]] = field[:, :, [0, -1]] = clip  # closed: the box's faces are outside
    if not (field < 0).any():  # masks that disagree with the surface everywhere: nothing left to draw
        return surface, {"skipped": "the masks' hull leaves nothing of the surface"}
    # degenerate triangles kept: dropping those the max() of two fields makes at its crease opens holes
    verts, faces, _, _ = marching_cubes(field, 0.0, spacing=(spacing,) * 3)
    mesh = _largest_components(Mesh(verts[:, ::-1] + lo, faces[:, ::-1].astype(np.int64)), 0.05)
    check = manifold_check(mesh)
    if not check["watertight"]:  # decimating it could give no closed level: the surface as it is
        return surface, {"skipped": f"the surface cut by the masks' hull is not closed ({_broken(check)})"}
    iou = {"surface": [mask_iou(s, v.mask) for s, v in zip(outlines, views)],
           "consistent": [mask_iou(silhouette(mesh, v.camera, v.pose), v.mask) for v in views]}
    return mesh, {"dilation": dilation / radius, "grid_spacing": spacing / radius,
                  **{f"mask_iou_{k}": {"mean": float(np.mean(v)), "min": float(np.min(v))} for k, v in iou.items()}}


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


def smallest_within(closed: Mesh, points: np.ndarray, error_budget: float, from_best: bool = True
                    ) -> tuple[Mesh, dict] | None:
    """Bisection on log(triangle count) for the fewest triangles of a closed decimation of `closed`
    whose Chamfer error to it (sampled at `points`) is within the budget. `from_best`: each candidate
    decimated from the smallest level within the budget found so far (every later candidate has fewer
    triangles than it), as the LODs are from the level above, rather than from `closed` each time
    (templeSparseRing-sized surfaces: 6 s a step; `bench skips`)."""
    if error_budget <= 0:
        raise ValueError(f"proxy error budget must be positive, got {error_budget}")
    lo, hi = 4.0, float(len(closed.faces))
    best = None
    for _ in range(_BUDGET_SEARCH_STEPS):
        mid = int(round(np.sqrt(lo * hi)))
        if mid >= hi or mid <= lo:
            break
        candidate, _ = decimate_closed(closed, mid, best[0] if from_best and best is not None else None)
        error = _figures(candidate, points, closed) if candidate is not None else None
        if error is not None and error["chamfer"] <= error_budget:
            best, hi = (candidate, error), float(mid)
        else:
            lo = float(mid)
    return best


def proxy_stage(work, surface: str, faces: tuple[int, ...], error_budget: float | None = None) -> dict:
    """Stage entry: closed LODs of work/`surface`, made consistent with work's masks
    (consistent_with_masks), into work/proxy/lod_<n>.ply (the folder emptied first: levels of an
    earlier run with other targets must not linger); returns each level's figures, the silhouettes'
    (the dilation, mask IoU before and after), the rejected levels and the decimations retried. No
    closed level at all is an error."""
    from capture import read_capture

    work = Path(work)
    folder = work / "proxy"
    shutil.rmtree(folder, ignore_errors=True)
    consistent, silhouettes = consistent_with_masks(read_mesh(work / surface), list(read_capture(work)))
    lods, failures = proxy_lods(consistent, faces, error_budget)
    for name, (mesh, _) in lods.items():
        mesh.write_ply(folder / name)
    levels = {name: {"triangles": len(mesh.faces), **figures} for name, (mesh, figures) in lods.items()}
    rejected = {name: reasons for name, reasons in failures.items() if name not in lods}
    if not lods:
        raise CaptureError(f"{work / surface}: no proxy level stayed watertight: {rejected}")
    return {"levels": levels, "silhouettes": silhouettes, "rejected": rejected,
            "retried": {name: reasons for name, reasons in failures.items() if reasons and name in lods}}
