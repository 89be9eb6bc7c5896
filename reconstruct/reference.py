"""Reference-depth stage: per depth view, the depth and normals an impostor bakes, consistent with
one closed surface so that `perpixel`'s choice and `refine`'s march see the same object in every
view; and that surface (work/mesh/surface.ply), which the proxies are decimated from.

Per pixel inside the view's mask: the closed surface's depth (ray cast; extended to the mask's edge
where the silhouette falls a few pixels short), then refined photometrically
by a per-pixel sweep of +-`span` around it against the MVS neighbours (mvs.refine_around): the
closed surface fills every MVS hole and bounds the search, so no outlier survives and no stereo
window bleeds past the silhouette, while the sweep restores the relief the voxel grid smooths away.
Measured on the demo capture (torus octa:1, given poses), two views: median depth error 0.34 / 0.24 %
(closed surface) -> 0.15 / 0.09 % refined -> 0.13 / 0.09 % with the offsets averaged over 7 x 7
(p90 1.0 / 0.54 -> 0.75 / 0.45 %). Normals come from the closed surface.

The voxel grid's smoothing rounds crests off, so rays that graze a crest miss it and the sweep,
bounded to +-span, cannot climb back: after each sweep the surface's vertices move along their
normals onto the swept depth (snap_to_depth, same topology, so still closed), and the next pass
sweeps around that surface. Measured on the 66-view torus (poses estimated, 18 depth views, 8 held-out
cameras), interior PSNR: one pass perpixel 29.42 dB, refine 29.90 dB; two passes 31.31 and 31.82 dB;
three 31.47 and 32.17 dB. templeSparseRing, 2 leave-one-out folds: perpixel 25.34 dB with two
passes, 25.79 dB with three.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from capture import CaptureError, artifact_path, read_capture
from capture.mesh import Mesh, outward, read_mesh


SURFACE = "mesh/surface.ply"  # the closed surface snapped onto the reference depth (proxies, bake)
_RIM_REACH_PX = 4  # a mask wider than the closed surface's silhouette by more than this is not trusted there


@dataclass
class ReferenceOptions:
    span: float = 0.01   # relative depth searched each side of the closed surface
    steps: int = 11      # hypotheses over the span (odd)
    min_ncc: float = 0.5 # below: the closed surface's depth is kept
    passes: int = 3      # sweep, then snap the surface onto the swept depth, this many times (each pass
                         # costs one sweep; a third gained 0.15-0.45 dB on the torus and the temple)
    snap_tolerance: float = 0.02  # a vertex takes a view's depth only this close (relative) to its own ...
    snap_min_cos: float = 0.5     # ... and only where it faces that view this much (grazing depth misleads)
    snap_reach: float = 2.0       # ... and moves no farther than this many of the surface's median edges
    snap_views: int = 2           # views that must see a vertex for it to move
    window: int = 7      # the refinement's offsets from the closed surface are averaged over this window
                         # (where refined): per-pixel ZNCC noise goes, the relief stays, holes in the
                         # refinement take their neighbours' offset (demo views: p90 error 1.0 -> 0.75 %)

    def __post_init__(self):
        if not 0 < self.span < 0.5:
            raise ValueError(f"reference span must be in (0, 0.5), got {self.span}")
        if self.steps < 3 or self.steps % 2 == 0:
            raise ValueError(f"reference steps must be odd and at least 3, got {self.steps}")
        if self.passes < 1:
            raise ValueError(f"reference passes must be at least 1, got {self.passes}")
        if not 0 < self.snap_tolerance < 0.5:
            raise ValueError(f"reference snap_tolerance must be in (0, 0.5), got {self.snap_tolerance}")
        if not 0 <= self.snap_min_cos < 1:
            raise ValueError(f"reference snap_min_cos must be in [0, 1), got {self.snap_min_cos}")
        if not self.snap_reach > 0:
            raise ValueError(f"reference snap_reach must be positive, got {self.snap_reach}")
        if self.snap_views < 1:
            raise ValueError(f"reference snap_views must be at least 1, got {self.snap_views}")
        if self.window < 1 or self.window % 2 == 0:
            raise ValueError(f"reference window must be odd and positive, got {self.window}")


def surface_depth(mesh, camera, pose) -> tuple[np.ndarray, np.ndarray]:
    """Camera z (H, W) float32 where a pixel's ray first meets `mesh` from outside (0 = nowhere) and
    the interpolated unit normals there (H, W, 3) float32."""
    rays = camera.pixel_rays(camera.pixel_centers()).reshape(-1, 3) @ pose.R  # z = 1: t is camera z
    origin = np.broadcast_to(pose.center, rays.shape)
    cast = mesh.raycasting_scene().cast_rays(np.concatenate([origin, rays], -1).astype(np.float32))
    t = cast["t_hit"].numpy().astype(np.float64)
    prim, buv = cast["primitive_ids"].numpy(), cast["primitive_uvs"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    hit[hit] = np.einsum("nd,nd->n", mesh.face_normals()[prim[hit]], rays[hit]) < 0
    b = np.stack([1 - buv[hit].sum(1), buv[hit, 0], buv[hit, 1]], 1)
    n = np.einsum("nk,nkc->nc", b, mesh.normals[mesh.faces[prim[hit]]])
    normals = np.zeros((len(t), 3))
    normals[hit] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    shape = (camera.height, camera.width)
    return np.where(hit, t, 0).astype(np.float32).reshape(shape), normals.astype(np.float32).reshape(shape + (3,))


def fit_to_mask(depth: np.ndarray, normals: np.ndarray, mask: np.ndarray, reach: int = _RIM_REACH_PX):
    """Depth (H, W) and normals (H, W, 3) cut to the mask (H, W) bool, and extended to it where the
    closed surface's silhouette falls short by at most `reach` pixels (nearest pixel's values): a
    reference's silhouette is what `refine` carves with, and a given mask is exact."""
    from scipy.ndimage import distance_transform_edt

    depth, normals = np.where(mask, depth, 0), np.where(mask[..., None], normals, 0)
    missing = mask & (depth <= 0)
    if not missing.any() or not (depth > 0).any():
        return depth, normals
    distance, (rows, cols) = distance_transform_edt(depth <= 0, return_indices=True)
    fill = missing & (distance <= reach)
    depth[fill], normals[fill] = depth[rows[fill], cols[fill]], normals[rows[fill], cols[fill]]
    return depth, normals


def smoothed_offsets(prior: np.ndarray, refined: np.ndarray, window: int) -> np.ndarray:
    """prior (H, W) plus the mean, over a window, of refined - prior where refined > 0; 0 stays 0."""
    import cv2

    known = (refined > 0) & (prior > 0)
    offset = np.where(known, refined - prior, 0).astype(np.float32)
    total = cv2.boxFilter(offset, -1, (window, window), normalize=False, borderType=cv2.BORDER_CONSTANT)
    count = cv2.boxFilter(known.astype(np.float32), -1, (window, window), normalize=False,
                          borderType=cv2.BORDER_CONSTANT)
    mean = np.where(count > 0, total / np.maximum(count, 1), 0)
    return np.where(prior > 0, prior + mean, 0).astype(np.float32)


def snap_to_depth(mesh: Mesh, views: list[tuple], tolerance: float, min_cos: float, reach: float,
                  min_views: int) -> tuple[Mesh, dict]:
    """`mesh` with each vertex moved along its normal onto the surface of the depth maps that see it:
    views are (camera, pose, depth (H, W), 0 = none); a view counts where its depth lies within
    `tolerance` (relative) of the vertex's, the vertex faces it by at least `min_cos` and the move is
    at most `reach` median edge lengths (the closure's voxel, about: a farther surface is another
    one, as on templeSparseRing's columns); the offset is the median over those views, where at least
    `min_views` count, then averaged with the vertex's neighbours' (one ring). Other vertices stay.
    Faces are kept: a closed mesh stays closed."""
    import scipy.sparse as sp

    from capture.geometry import sample_bilinear

    v, n = mesh.vertices, mesh.vertex_normals()
    f = mesh.faces
    limit = reach * float(np.median(np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)))
    offsets = np.full((len(views), len(v)), np.nan)
    for k, (camera, pose, depth) in enumerate(views):
        in_camera = pose.apply(v)
        z = in_camera[:, 2]
        uv, _ = camera.project(in_camera)
        d = sample_bilinear(depth, uv)  # NaN off the map and beside holes
        ray = v - pose.center
        along = np.einsum("nd,nd->n", ray, n)
        with np.errstate(invalid="ignore"):
            seen = (z > 0) & (np.abs(d - z) < tolerance * z) & (-along > min_cos * np.linalg.norm(ray, axis=1))
        # the depth's point on the vertex's ray is C + ray * d / z: its offset along the normal
        offset = (d[seen] / z[seen] - 1) * along[seen]
        offsets[k, np.flatnonzero(seen)[np.abs(offset) <= limit]] = offset[np.abs(offset) <= limit]
    seen = np.isfinite(offsets).sum(axis=0) >= min_views
    delta = np.zeros(len(v))
    delta[seen] = np.nanmedian(offsets[:, seen], axis=0)
    ring = sp.csr_matrix((np.ones(6 * len(f)), (f[:, [0, 1, 2, 1, 2, 0]].T.ravel(), f[:, [1, 2, 0, 0, 1, 2]].T.ravel())),
                         shape=(len(v), len(v)))
    weight = seen.astype(np.float64)
    total, count = ring @ (delta * weight) + delta * weight, ring @ weight + weight
    delta = np.where(count > 0, total / np.maximum(count, 1e-12), 0.0)
    moved = Mesh(v + delta[:, None] * n, mesh.faces)
    return outward(moved).with_normals(), {"vertices_seen": float(seen.mean()),
                                           "median_offset": float(np.median(np.abs(delta[seen]))) if seen.any() else 0.0,
                                           "max_offset": float(np.abs(delta).max())}


def reference_depth(work, names: list[str], options: ReferenceOptions | None = None, mvs=None,
                    progress: bool = True) -> dict:
    """Stage entry: work/depth/<stem>.npy and work/normals/<stem>.npy for `names` and work/mesh/surface.ply,
    from work/mesh/closed.ply, work/masks/, and the pictures and cameras of work/images and work/sparse."""
    from tqdm import tqdm

    from capture import read_model
    from capture.files import read_image, write_npy

    from .mvs import MvsOptions, object_points, refine_around, select_neighbours, view_geometry

    options = options or ReferenceOptions()
    mvs = mvs or MvsOptions()
    work = Path(work)
    closed_path = work / "mesh" / "closed.ply"
    if not closed_path.is_file():
        raise CaptureError(f"{closed_path}: not found (the closure stage writes it)")
    surface = outward(read_mesh(closed_path)).with_normals()
    model = object_points(read_model(work / "sparse"))   # the object's tracks, for the neighbours
    capture = read_capture(work)
    pictures, masks = {}, {}

    def picture(name):
        if name not in pictures:
            pictures[name] = read_image(artifact_path(work, "image", name))[..., :3].astype(np.float32) / 255
        return pictures[name]

    def mask(name):
        if name not in masks:
            path = artifact_path(work, "mask", name)
            masks[name] = read_image(path) > 127 if path.is_file() else None
        return masks[name]

    def neighbours_of(name):  # the same in every pass, and not cheap (pairs ranked by their shared points)
        if name not in neighbour_names:
            neighbour_names[name] = select_neighbours(model, name, mvs.neighbours)
        return neighbour_names[name]

    settings = MvsOptions(**{**asdict(mvs), "min_ncc": options.min_ncc})
    per_view, snaps, neighbour_names = {}, [], {}
    for sweep in range(options.passes):
        depths, t_sweep = {}, time.perf_counter()
        label = "reference depth" + (f" (pass {sweep + 1}/{options.passes})" if options.passes > 1 else "")
        for name in tqdm(names, desc=label, unit="view", disable=not progress):
            depth, normals = surface_depth(surface, capture[name].camera, capture[name].pose)
            if mask(name) is not None:
                depth, normals = fit_to_mask(depth, normals, mask(name))
            neighbours = neighbours_of(name)
            refined_fraction = 0.0
            if len(neighbours) >= 2:
                K, R, t = view_geometry(model, name)
                others = [(picture(other),) + view_geometry(model, other) for other in neighbours]
                usable = MvsOptions(**{**asdict(settings), "best_of": min(settings.best_of, len(others))})
                refined, _ = refine_around(picture(name), K, R, t, others, depth, options.span, options.steps, usable)
                depth = smoothed_offsets(depth, refined, options.window)
                refined_fraction = float((refined > 0).sum() / max((depth > 0).sum(), 1))
            write_npy(artifact_path(work, "depth", name), depth)
            write_npy(artifact_path(work, "normals", name), normals)
            depths[name] = depth
            per_view[name] = {"object_pixels": int((depth > 0).sum()), "photometric": refined_fraction}
        t_snap = time.perf_counter()
        surface, figures = snap_to_depth(surface, [(capture[n].camera, capture[n].pose, depths[n]) for n in names],
                                         options.snap_tolerance, options.snap_min_cos, options.snap_reach,
                                         options.snap_views)
        snaps.append({**figures, "sweep_s": round(t_snap - t_sweep, 3),
                      "snap_s": round(time.perf_counter() - t_snap, 3)})
    surface.write_ply(work / SURFACE)
    return {"views": per_view, "photometric_mean": float(np.mean([v["photometric"] for v in per_view.values()])),
            "snaps": snaps, "options": asdict(options)}


def reference_stage(work, names: list[str], options: ReferenceOptions | None = None, mvs=None,
                    progress: bool = True) -> dict:
    """Stage entry: `reference_depth` into fresh work/depth/ and work/normals/ (maps of views no
    longer chosen must go) and work/mesh/surface.ply."""
    import shutil

    for folder in ("depth", "normals"):
        shutil.rmtree(Path(work) / folder, ignore_errors=True)
    return reference_depth(work, names, options, mvs, progress)
