"""The bake stage: a synthetic capture (GT depth and mesh) or a reconstruction WORK folder -> an
impostor bundle.

Reference views: all, or a greedy surface-coverage choice (the thesis's manual coverage aid of
§4.3.2, automated); from photographs, their colours equalized by per-view gains fitted where they
overlap. Proxies: the reconstruction's closed LODs, or Open3D quadric decimations of a synthetic
source, each with its measured distance to the source surface, plus a conservative shell per LOD
for the `refine` renderer (a tube about the LOD where the source is open or not consistently wound),
and refine checked against perpixel at references left out (refine_check). Optionally the
textured-mesh baseline (impostor.texmesh) from every photo the bake was given, beside the manifest.
"""
from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from capture import CaptureError, read_capture
from capture.files import write_bytes, write_json
from capture.geometry import sample_bilinear
from capture.runtime.memo import digest, once
from capture.coverage import choose_views
from capture.mesh import (Mesh, clipped_signed_distance, outward, read_mesh, simplify_lods, surface_error,
                          surface_samples)

from .bundle import SOURCE_MESH, TEXMESH, Bundle, Proxy, ReferenceView, Shell, band_clip, read_bundle, write_bundle
from .methods import RenderOptions
from .metrics import compare
from .render import render, resolved
from .texmesh import TexmeshOptions, make_texmesh, write_texmesh

DEFAULT_PROXY_FACES = (500, 2000, 8000)
_SURFACE_SAMPLES = 40_000
_VISIBILITY_TOLERANCE = 0.005  # of the bounding radius: a sample is seen if it is this close to the view's depth
_SHELL_MARGIN = 0.002          # of the bounding radius, added to the largest outside distance
_FIELD_RESOLUTION = 96         # grid nodes along the longest side of the distance field
_TUBE_SHELL_FACES = 5000       # a tube shell is decimated to this many faces, or 2 per proxy face if more
_SHELL_ROUNDS = 8              # rounds of pushes along the proxy's normals before the iso-surface
_GAIN_DARKEST, _GAIN_BRIGHTEST = 8, 247  # 8-bit colours outside this range (noise, clipping) fit no gain
_GAIN_MAX_ROUNDS = 50
_GAIN_TOLERANCE = 1e-4         # log-gain change at which the fit stops
_GAIN_MIN_SAMPLES = 50         # shared samples a view needs for a gain of its own
_CHECK_VIEWS = 2               # references left out in turn to judge refine against perpixel at bake time
_CHECK_SIZE = 96               # longest side of those renders, in pixels (CPU: about a second in all)
REFINE_MARGIN_DB = 1.0         # refine is worse than perpixel past this much union PSNR below it,
REFINE_MARGIN_IOU = 0.05       # or this much mask IoU


def refine_check(bundle: Bundle, name) -> dict:
    """Refine against perpixel where the truth is known at bake time: each of `_CHECK_VIEWS` spread
    references left out of the bundle in turn and rendered small (CPU, the bundle kind's defaults),
    its own colour and depth the truth. Refine is worse when its union PSNR is more than
    REFINE_MARGIN_DB under perpixel's or its IoU more than REFINE_MARGIN_IOU under (a shell or band
    that does not hold the surface draws only part of it); then its fallback to perpixel is turned on
    for this bundle (provenance render_defaults, read by impostor.render.resolved), or, where it was
    on, refine is marked not usable, and a message naming the bundle `name` says so. The figures go
    into the provenance (refine_check)."""
    if len(bundle.views) < 2:
        check = bundle.provenance["refine_check"] = {"skipped": "one reference view: none to leave out"}
        return check
    centres = np.array([v.pose.center for v in bundle.views])
    picks = [0, int(np.argmax(np.linalg.norm(centres - centres[0], axis=1)))][:min(_CHECK_VIEWS, len(bundle.views) - 1)]
    figures = {"perpixel": [], "refine": []}
    for i in picks:
        rest = replace(bundle, views=[v for j, v in enumerate(bundle.views) if j != i], view_sphere_level=None,
                       tuned={})
        truth = _resized(bundle.views[i], _CHECK_SIZE / max(bundle.views[i].camera.size))
        for method, rows in figures.items():
            r = render(rest, truth.camera, truth.pose, method, RenderOptions(), backend="cpu")
            rows.append(compare(truth.color[..., :3] / 255.0, truth.depth, r.color, r.depth))
    mean = {m: {k: round(float(np.mean([row[k] for row in rows])), 3) for k in ("psnr_union", "iou")}
            for m, rows in figures.items()}
    check = {"left_out": [bundle.views[i].name for i in picks], "size": _CHECK_SIZE, **mean,
             "worse": bool(mean["refine"]["psnr_union"] < mean["perpixel"]["psnr_union"] - REFINE_MARGIN_DB
                           or mean["refine"]["iou"] < mean["perpixel"]["iou"] - REFINE_MARGIN_IOU)}
    if check["worse"]:
        fallback_on = resolved(bundle, RenderOptions(), "refine").refine.fallback
        check["action"] = "refine not usable" if fallback_on else "refine.fallback on"
        if not fallback_on:
            bundle.provenance["render_defaults"] = {"refine": {"refine.fallback": True}}
        print(f"bake {name}: refine is worse than perpixel at {len(picks)} references left out (union PSNR "
              f"{mean['refine']['psnr_union']:.2f} against {mean['perpixel']['psnr_union']:.2f} dB, IoU "
              f"{mean['refine']['iou']:.3f} against {mean['perpixel']['iou']:.3f}): {check['action']}",
              file=sys.stderr)
    bundle.provenance["refine_check"] = check
    return check


def visibility_matrix(views, points: np.ndarray, normals: np.ndarray, tolerance: float) -> np.ndarray:
    """(views, points) float: cos(view angle) where a view sees a surface point, else 0."""
    out = np.zeros((len(views), len(points)))
    for i, view in enumerate(views):
        uv, z = view.camera.project(view.pose.apply(points))
        col = np.floor(uv[:, 0]).astype(np.int64, copy=False) if np.all(np.isfinite(uv)) else \
            np.floor(np.nan_to_num(uv[:, 0], nan=-1)).astype(np.int64)
        row = np.floor(np.nan_to_num(uv[:, 1], nan=-1)).astype(np.int64)
        inside = (col >= 0) & (row >= 0) & (col < view.camera.width) & (row < view.camera.height) & (z > 0)
        d = np.zeros(len(points))
        d[inside] = view.depth[row[inside], col[inside]]
        to_cam = view.pose.center - points
        cos = np.einsum("nd,nd->n", normals, to_cam) / np.linalg.norm(to_cam, axis=1)
        seen = inside & (d > 0) & (np.abs(z - d) < tolerance) & (cos > 0)
        out[i, seen] = cos[seen]
    return out








def conservative_shell(proxy: Mesh, source: Mesh, source_points: np.ndarray, radius: float, faces: int,
                       source_closed: bool | None = None) -> Shell:
    """A closed mesh that holds the source surface, for `refine`, with the band about the proxy that
    holds the source and the proxy's distance field. A closed source and LOD: the proxy pushed out
    along its vertex normals, each vertex as far as the source samples near it need (thin where the
    proxy is close, so refine marches little empty space); where normals cannot get there (thin parts
    the LOD lost, concavities), the iso-surface a few grid cells out of the union of the proxy and the
    source; the band from `inner` below the proxy to the shell. A source that is not closed (open, or not
    consistently wound): inside and outside mean nothing, a tube about the proxy (_tube_shell). `source_closed`:
    closed(source), when the caller knows it. Checked: every source sample is inside, or this raises."""
    points = source_points.astype(np.float32)
    margin = _SHELL_MARGIN * radius
    # the source decides: an open LOD of a closed source keeps the signed path (the bench's fused TSDF
    # LODs, open: refine 23.86 dB interior there, 19.45 with a tube)
    if not (closed(source) if source_closed is None else source_closed):
        return _tube_shell(proxy, points, margin, faces)
    proxy_scene = proxy.raycasting_scene()
    shell = _pushed_along_normals(proxy, points, margin)
    if shell is None:
        shell = _union_isosurface(proxy, source, points, margin, faces)
    offset = float(max(0.0, proxy_scene.compute_signed_distance(shell.vertices.astype(np.float32)).numpy().max()))
    inner = float(max(0.0, -proxy_scene.compute_signed_distance(points).numpy().min()))
    origin, spacing, shape = _grid(*shell.bounds)
    # only the band's neighbourhood is ever read (and stored): the field is clipped past it
    field = clipped_signed_distance(proxy, origin, spacing, shape, band_clip(inner + margin, offset, spacing))
    return Shell(shell, offset, inner + margin, field, origin, spacing, f"proxy/shell_{faces}.ply",
                 f"proxy/field_{faces}.png")


def closed(mesh: Mesh) -> bool:
    """Every edge shared by exactly two faces that run along it in opposite directions: a mesh whose
    signed distance (ray parity, Open3D) and pushed normals mean inside and outside."""
    a, b = mesh.faces.T, mesh.faces[:, [1, 2, 0]].T
    n = len(mesh.vertices)  # edges as int64 keys: np.unique on rows is 50x slower
    _, counts = np.unique(np.minimum(a, b) * n + np.maximum(a, b), return_counts=True)
    return bool(np.all(counts == 2)) and len(np.unique(a * n + b)) == a.size


def _tube_shell(proxy: Mesh, points: np.ndarray, margin: float, faces: int) -> Shell:
    """For a proxy of an open source (bake.closed): the band is every point within `reach` of
    the proxy, both sides (the unsigned distance, which any mesh has), and the shell its boundary, a
    marching-cubes iso-surface (closed, and wound outward from the band). Rays that look into an open
    part (a scan's missing base) enter the band's inner side and find the inside walls there."""
    from skimage.measure import marching_cubes

    reach = float(proxy.raycasting_scene().compute_distance(points).numpy().max()) + margin
    levels = (0.5, 1.0, 1.5, 2.0, 3.0)  # grid cells past the farthest sample, until every sample is inside
    lo = np.minimum(points.min(axis=0), proxy.vertices.min(axis=0)) - reach
    hi = np.maximum(points.max(axis=0), proxy.vertices.max(axis=0)) + reach
    origin, spacing, shape = _grid(lo, hi, pad=12)  # room for the level's cells on every side
    clip = band_clip(0.0, reach + (levels[-1] + 1) * spacing, spacing)  # a cell past the highest level
    field = clipped_signed_distance(proxy, origin, spacing, shape, clip, signed=False)
    for cells in levels:
        level = reach + cells * spacing
        verts, tris, _, _ = marching_cubes(field, level=level, spacing=(spacing,) * 3)
        shell = outward(Mesh(verts[:, ::-1] + origin, tris[:, ::-1].astype(np.int64))).with_normals()
        outside = _outside(shell, points)
        if outside.max() <= 0:
            break
    else:
        raise RuntimeError(f"proxy LOD {faces}: no tube encloses the source surface ({int((outside > 0).sum())} "
                           f"samples stay up to {outside.max():.3g} outside)")
    # marching cubes makes ~100k faces: decimated, refine draws twice as fast, its figures unchanged
    fewer = simplify_lods(shell, (max(_TUBE_SHELL_FACES, 2 * faces),))[0]
    if closed(fewer) and _outside(fewer, points).max() <= 0:  # an opened decimation has no outside to test
        shell = fewer
    offset = float(proxy.raycasting_scene().compute_distance(shell.vertices.astype(np.float32)).numpy().max())
    # the band's inner limit: a distance is never negative; a margin keeps the stored codes of 0 in it
    return Shell(shell, offset, margin, np.minimum(field, band_clip(margin, offset, spacing)), origin, spacing,
                 f"proxy/shell_{faces}.ply", f"proxy/field_{faces}.png")


def _outside(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    return mesh.raycasting_scene().compute_signed_distance(points).numpy()


def _pushed_along_normals(proxy: Mesh, points: np.ndarray, margin: float) -> Mesh | None:
    """Each vertex pushed out along its normal by what the samples escaping its triangles (and its
    neighbours') need, round after round; None when that does not enclose them all."""
    normals = proxy.vertex_normals()
    edges = proxy.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    offsets = np.zeros(len(proxy.vertices))
    for _ in range(_SHELL_ROUNDS):
        scene = Mesh(proxy.vertices + offsets[:, None] * normals, proxy.faces).raycasting_scene()
        outside = scene.compute_signed_distance(points).numpy()
        if outside.max() <= 0:
            offsets += margin  # the surface between the samples bulges a little past what they enclose
            return Mesh(proxy.vertices + offsets[:, None] * normals, proxy.faces).with_normals()
        out = np.flatnonzero(outside > 0)
        prim = scene.compute_closest_points(points[out])["primitive_ids"].numpy()
        push = np.zeros(len(offsets))
        np.maximum.at(push, proxy.faces[prim].ravel(), np.repeat(outside[out] + margin, 3))
        ring = push.copy()  # and their neighbours, so a pushed vertex does not leave a spike between them
        np.maximum.at(ring, edges[:, 0], push[edges[:, 1]])
        offsets += ring
    return None


def _union_isosurface(proxy: Mesh, source: Mesh, points: np.ndarray, margin: float, faces: int) -> Mesh:
    """Marching cubes of min(distance to the proxy, distance to the source) at a level of a few grid
    cells: closed, and holding both; the level grows until every sample is inside."""
    from skimage.measure import marching_cubes

    lo = np.minimum(points.min(axis=0), proxy.vertices.min(axis=0)) - 4 * margin
    hi = np.maximum(points.max(axis=0), proxy.vertices.max(axis=0)) + 4 * margin
    origin, spacing, shape = _grid(lo, hi, pad=12)  # room for the level's cells on every side
    levels = (1.0, 1.5, 2.0, 3.0)
    # clipped a cell past the highest level: an edge that crosses a level has both ends within a cell of it
    clip = (levels[-1] + 1) * spacing + margin
    union = np.minimum(clipped_signed_distance(proxy, origin, spacing, shape, clip),
                       clipped_signed_distance(source, origin, spacing, shape, clip))
    for cells in levels:
        level = cells * spacing + margin
        verts, tris, _, _ = marching_cubes(union, level=level, spacing=(spacing,) * 3)
        shell = outward(Mesh(verts[:, ::-1] + origin, tris[:, ::-1].astype(np.int64))).with_normals()
        outside = _outside(shell, points)
        if outside.max() <= 0:
            return shell
    raise RuntimeError(f"proxy LOD {faces}: no shell encloses the source surface ({int((outside > 0).sum())} samples "
                       f"stay up to {outside.max():.3g} outside)")


def _grid(lo, hi, pad: int = 5):
    """A cubic-cell grid over [lo, hi] with `pad` cells around it: origin, spacing, shape (x, y, z)."""
    spacing = float((hi - lo).max()) / (_FIELD_RESOLUTION - pad)
    origin = lo - (pad // 2) * spacing
    return origin, spacing, np.ceil((hi - lo) / spacing).astype(int) + pad


def _octa_level(metadata: dict) -> int | None:
    layout = metadata.get("settings", {}).get("layout", "")
    return int(layout.split(":")[1]) if layout.startswith("octa:") else None


def _synthetic_source(source: Path, capture) -> tuple[Mesh, Path, list[ReferenceView], dict]:
    """Synthetic capture: GT depth and normals per view, the GT mesh as the source surface."""
    mesh_path = source / "gt" / "mesh.ply"
    missing = [v.name for v in capture if not (v.has("depth") and v.has("normals"))]
    if missing:
        raise CaptureError(f"{source}: views without depth/normals: {', '.join(missing[:5])}")
    views = [ReferenceView(v.name, v.camera, v.pose, v.image, v.depth, v.normals) for v in capture]
    return read_mesh(mesh_path), mesh_path, views, {"shading": capture.metadata.get("settings", {}).get("shading")}


def reconstruction_source(source: Path, capture) -> tuple[Mesh, Path, list[ReferenceView], dict]:
    """Reconstruction WORK folder: the reference depth and normals of its depth views and the closed
    surface they were made consistent with (mesh/surface.ply, written by the reconstruct stage
    `reference`) as the surface proxies and shells must hold, and the textured fused mesh
    (mesh/dense.ply) as the `mesh` baseline."""
    surface_path = source / "mesh" / "surface.ply"
    if not surface_path.is_file():
        raise CaptureError(f"{surface_path}: not found; re-run `photoimpostor reconstruct` (its reference stage "
                           "writes it)")
    # by name: the model lists the images in SfM's order, which varies from run to run
    views = [ReferenceView(v.name, v.camera, v.pose, v.image, v.depth, v.normals)
             for v in sorted(capture, key=lambda v: v.name) if v.has("depth") and v.has("normals")]
    if not views:
        raise CaptureError(f"{source / 'depth'}: no reference depth and normals; re-run `photoimpostor reconstruct`")
    textured = source / "mesh" / "dense.ply"
    # photographs carry their own lighting: the bundle is not relightable
    return outward(read_mesh(surface_path)).with_normals(), textured if textured.is_file() else surface_path, views, \
        {"shading": {"lit": True, "source": "photographs"}}


def exposure_gains(views: list[ReferenceView], points: np.ndarray, visibility: np.ndarray) -> np.ndarray:
    """(views, 3) per-channel gains that make the views agree on the colour of the surface points they
    share (least squares in log colour, by median: robust to specular highlights and occlusion
    errors); their geometric mean is 1, so the overall exposure is kept."""
    logs = np.full((len(views), len(points), 3), np.nan)
    for i, view in enumerate(views):
        seen = visibility[i] > 0
        uv, _ = view.camera.project(view.pose.apply(points[seen]))
        c = sample_bilinear(view.color[..., :3], uv)  # NaN off the image
        with np.errstate(invalid="ignore"):
            usable = np.all((c > _GAIN_DARKEST) & (c < _GAIN_BRIGHTEST), axis=1)
        rows = np.flatnonzero(seen)[usable]
        logs[i, rows] = np.log(c[usable])
    shared = np.sum(np.isfinite(logs[..., 0]), axis=0) >= 2
    logs = logs[:, shared]
    samples = [np.flatnonzero(np.isfinite(row[:, 0])) for row in logs]  # the same in every round
    gains = np.zeros((len(views), 3))
    for _ in range(_GAIN_MAX_ROUNDS):  # alternate: the points' mean colour, then each view's offset to it
        corrected = logs + gains[:, None]
        residual = corrected - np.nanmean(corrected, axis=0)
        # each view's median over its own samples: np.nanmedian's, without its NaN removal per channel
        offset = np.array([np.median(r[i], axis=0) if len(i) >= _GAIN_MIN_SAMPLES else np.zeros(3)
                           for r, i in zip(residual, samples)]).reshape(len(views), 3)
        gains -= offset
        gains -= gains.mean(axis=0)
        if np.abs(offset).max() < _GAIN_TOLERANCE:  # gains spread from view to view through the overlaps
            break
    return np.exp(gains)


def _copied(mesh: Mesh) -> Mesh:  # a bundle's meshes are its own (and their cached ray-casting scenes)
    return replace(mesh, vertices=mesh.vertices.copy(), faces=mesh.faces.copy(),
                   normals=None if mesh.normals is None else mesh.normals.copy())


def _decimated(dense: Mesh, faces: tuple[int, ...]) -> list[Mesh]:
    """simplify_lods(dense, faces), decimated once per process for each mesh."""
    key = (digest(dense.vertices, dense.faces), tuple(sorted(int(n) for n in faces)))
    return [_copied(m) for m in once("lods", key, lambda: simplify_lods(dense, key[1]))]


def _shell(lod: Mesh, dense: Mesh, points: np.ndarray, radius: float, faces: int, dense_closed: bool) -> Shell:
    """conservative_shell, made once per process for each LOD of each source: what the folds of
    leave-one-out bake again is the same (80 % of a fold's bake on templeSparseRing's three LODs)."""
    key = (digest(lod.vertices, lod.faces, dense.vertices, dense.faces, points), float(radius), faces, dense_closed)
    shell = once("shells", key, lambda: conservative_shell(lod, dense, points, radius, faces, dense_closed))
    return replace(shell, mesh=_copied(shell.mesh), field=shell.field.copy(), field_origin=shell.field_origin.copy())


def _resized(view: ReferenceView, scale: float) -> ReferenceView:
    """The view at `scale` of its size: colour averaged over the texels it covers; depth and normals by
    the nearest texel (an average would blend across silhouettes, where 0 means none)."""
    import cv2

    camera = view.camera.scaled(scale)
    size = camera.size

    def nearest(a):
        return None if a is None else cv2.resize(a, size, interpolation=cv2.INTER_NEAREST)

    return replace(view, camera=camera, color=cv2.resize(view.color, size, interpolation=cv2.INTER_AREA),
                   depth=nearest(view.depth), normals=nearest(view.normals))


def _given_proxies(source: Path) -> list[Mesh]:
    folder = source / "proxy"
    meshes = [outward(read_mesh(p).with_normals()) for p in folder.glob("*.ply")] if folder.is_dir() else []
    return sorted(meshes, key=lambda m: len(m.faces))


def bake(source, out, proxy_faces=DEFAULT_PROXY_FACES, reference_views: int | None = None,
         coverage: float | None = None, exclude: tuple[str, ...] = (), proxies: list[Mesh] | None = None,
         keep_source_mesh: bool = True, texmesh: TexmeshOptions | None = None,
         texmesh_exclude: tuple[str, ...] | None = None, texmesh_cache=None, reference_scale: float = 1.0,
         check_refine: bool = True, progress: bool = True) -> Bundle:
    """Bake `source` into the bundle folder `out`.

    `source` is a synthetic capture (images/, sparse/, depth/, normals/, gt/mesh.ply) or a
    reconstruction WORK folder (images/ undistorted, sparse/ pinhole cameras, depth/<stem>.npy from
    MVS, mesh/surface.ply and mesh/dense.ply, and optionally proxy/*.ply LODs, used as given instead of
    decimating). Views named in `exclude` are left out (leave-one-out evaluation); `proxies`, when
    given, replace the source's LODs (to compare proxy constructions). The source mesh is copied in
    for the `mesh` baseline unless `keep_source_mesh` is off (the impostor itself never reads it).
    With `texmesh`, the textured-mesh baseline is made from every view not in `texmesh_exclude`
    (default: `exclude`; of any image size, levelled by exposure gains of their own) and written beside
    the manifest (bundle.TEXMESH); without, a textured mesh an earlier bake left there is kept (tuning
    bakes again with fewer references: the baseline keeps every photo). `texmesh_cache`: a folder where
    its surface and UV atlas are kept (texmesh.texmesh_atlas; `run` makes them while it reconstructs). `reference_scale` < 1 stores the
    reference views resized by it (a smaller bundle; `export --max-bytes` measures what it costs).
    `check_refine`: refine judged against perpixel at two references left out (refine_check, 1-3 s).
    """
    source, out = Path(source), Path(out)
    t0 = time.perf_counter()
    capture = read_capture(source)
    if any(not v.camera.is_pinhole for v in capture):
        raise CaptureError(f"{source}: reference views must be undistorted (pinhole) images")
    if any(int(n) < 4 for n in proxy_faces):
        raise ValueError(f"--proxy-faces must be at least 4, got {list(proxy_faces)}")
    if not 0.1 <= reference_scale <= 1:
        raise ValueError(f"reference_scale must be in [0.1, 1], got {reference_scale}")
    if (source / "gt" / "mesh.ply").is_file():
        dense, mesh_path, all_views, info = _synthetic_source(source, capture)
        given = []
    elif (source / "mesh").is_dir():
        dense, mesh_path, all_views, info = reconstruction_source(source, capture)
        given = _given_proxies(source)
    else:
        raise CaptureError(f"{source}: neither gt/mesh.ply (a synthetic capture) nor mesh/ (a reconstruction) "
                           "found")
    if proxies is not None:
        given = sorted((outward(m).with_normals() for m in proxies), key=lambda m: len(m.faces))
    unknown = sorted(set(exclude) - {v.name for v in all_views})
    if unknown:
        raise ValueError(f"exclude: not reference views of {source}: {', '.join(unknown)}")
    photos = [v for v in all_views if v.name not in set(exclude if texmesh_exclude is None else texmesh_exclude)]
    all_views = [v for v in all_views if v.name not in set(exclude)]
    if not all_views:
        raise ValueError(f"exclude: leaves no reference view of {source}")
    # the renderers hold the references in one texture array: the most common image size is kept
    # (a phone capture with a few landscape photos among portrait ones loses those few)
    sizes = [v.camera.size for v in all_views]
    size = max(set(sizes), key=sizes.count)
    if len(set(sizes)) > 1:
        info["left_out_for_image_size"] = [v.name for v in all_views if v.camera.size != size]
        all_views = [v for v in all_views if v.camera.size == size]

    center, radius = dense.bounding_sphere()
    points, normals = surface_samples(dense, _SURFACE_SAMPLES)
    timings = {}

    t = time.perf_counter()
    lit_photos = info["shading"].get("source") == "photographs"  # they differ in exposure and white balance
    vis = visibility_matrix(all_views, points, normals, _VISIBILITY_TOLERANCE * radius)
    same_photos = [v.name for v in photos] == [v.name for v in all_views]
    if texmesh is not None:
        photos = [replace(v) for v in photos]  # their own colours: references get their gains in place below
        if lit_photos and not same_photos:  # gains fitted among the photos the texture is made of
            photo_vis = visibility_matrix(photos, points, normals, _VISIBILITY_TOLERANCE * radius)
            for view, gain in zip(photos, exposure_gains(photos, points, photo_vis)):
                view.color = np.clip(view.color[..., :3] * gain + 0.5, 0, 255).astype(np.uint8)
    if lit_photos:
        gains = exposure_gains(all_views, points, vis)
        for view, gain in zip(all_views, gains):
            view.color = np.clip(view.color[..., :3] * gain + 0.5, 0, 255).astype(np.uint8)
        if texmesh is not None and same_photos:  # the same photos: the same gains, fitted once
            photos = [replace(p, color=v.color) for p, v in zip(photos, all_views)]
        info["exposure_gains"] = {v.name: [round(float(g), 4) for g in gain] for v, gain in zip(all_views, gains)}
    timings["exposure"] = time.perf_counter() - t
    if reference_views is None and coverage is None:
        chosen = list(range(len(all_views)))
    else:
        chosen = choose_views(vis, reference_views, coverage)
    covered = float((vis[chosen] >= 0.3).any(axis=0).mean())
    level = _octa_level(capture.metadata) if len(chosen) == len(capture) else None
    timings["choose_views"] = time.perf_counter() - t

    t = time.perf_counter()
    lods = given or _decimated(dense, tuple(proxy_faces))
    keys = [len(m.faces) for m in given] if given else sorted(int(n) for n in proxy_faces)
    dense_closed = closed(dense)
    proxies = [Proxy(n, lod, f"proxy/lod_{n}.ply", surface_error(lod, points, dense, dense.diagonal),
                     _shell(lod, dense, points, radius, n, dense_closed))
               for n, lod in tqdm(list(zip(keys, lods)), desc="bake: proxies", disable=not progress)]
    timings["proxies"] = time.perf_counter() - t

    out = Path(out)
    if texmesh is not None:
        t = time.perf_counter()
        entry = write_texmesh(make_texmesh(dense, photos, radius, texmesh, texmesh_cache), out)
        write_json(out / TEXMESH, {**entry, "mode": texmesh.mode, "budget_faces": texmesh.faces,
                                   "photos": [v.name for v in photos], "source": str(source.resolve()),
                                   "seconds": round(time.perf_counter() - t, 3)})
        timings["texmesh"] = time.perf_counter() - t
    if keep_source_mesh:  # inside the bundle: it moves with it, and names nothing outside
        write_bytes(out / SOURCE_MESH, mesh_path.read_bytes())
    references = [all_views[i] if reference_scale == 1 else _resized(all_views[i], reference_scale) for i in chosen]
    if reference_scale != 1:
        info["reference_scale"] = reference_scale
    bundle = Bundle(references, proxies, level, center, radius, {
        "source": str(source.resolve()), **({"source_mesh": SOURCE_MESH} if keep_source_mesh else {}),
        "source_triangles": len(dense.faces), **info,
        "chosen_views": [all_views[i].name for i in chosen], "surface_coverage": covered,
        "timings_s": {**{k: round(v, 3) for k, v in timings.items()},
                      "total": round(time.perf_counter() - t0, 3)}})
    if not dense_closed:  # a tube's rays miss grazing silhouettes a reference carves: perpixel fills them
        # (docs/MEASUREMENTS.md, open sources: the character's union 28.52 -> 29.99 dB, IoU 0.986 -> 0.997)
        bundle.provenance["render_defaults"] = {"refine": {"refine.fallback": True}}
    if check_refine:  # off for leave-one-out's bundles: they judge the bundle that was checked
        t = time.perf_counter()
        refine_check(bundle, out)
        bundle.provenance["timings_s"]["refine_check"] = round(time.perf_counter() - t, 3)
    write_bundle(bundle, out)
    bundle = read_bundle(out)  # what the renderers get is what was stored, encodings included
    return bundle
