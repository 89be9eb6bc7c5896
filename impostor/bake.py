"""The bake stage: a capture (synthetic, with GT depth and mesh) -> an impostor bundle.

Reference views: all, or a greedy surface-coverage choice (the thesis's manual coverage aid of
§4.3.2, automated). Proxies: Open3D quadric decimation into LODs, each with its measured
distance to the source surface, plus a conservative shell per LOD for the `refine` renderer.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from capture import CaptureError, read_capture
from capture.coverage import choose_views
from capture.mesh import Mesh, outward, read_mesh, simplify_lods, surface_error, surface_samples

from .bundle import Bundle, Proxy, ReferenceView, Shell, write_bundle

DEFAULT_PROXY_FACES = (500, 2000, 8000)
_SURFACE_SAMPLES = 40_000
_VISIBILITY_TOLERANCE = 0.005  # of the bounding radius: a sample is seen if it is this close to the view's depth
_SHELL_MARGIN = 0.002          # of the bounding radius, added to the largest outside distance
_FIELD_RESOLUTION = 96         # grid nodes along the longest side of the distance field
_MVS_AGREEMENT = 0.01          # relative depth difference under which MVS depth is kept over the fused mesh's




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








def conservative_shell(proxy: Mesh, source_points: np.ndarray, radius: float, faces: int) -> Shell:
    """The proxy pushed out along its vertex normals until every source sample is inside it, with
    the band depth below the proxy that holds the source, and the proxy's signed distance field."""
    normals = proxy.vertex_normals()
    offset = 0.0
    for _ in range(4):
        shell = Mesh(proxy.vertices + offset * normals, proxy.faces)
        outside = shell.raycasting_scene().compute_signed_distance(source_points.astype(np.float32)).numpy()
        if outside.max() <= 0:
            break
        offset += float(outside.max()) + _SHELL_MARGIN * radius
    shell = Mesh(proxy.vertices + offset * normals, proxy.faces).with_normals()
    proxy_scene = proxy.raycasting_scene()
    inner = float(max(0.0, -proxy_scene.compute_signed_distance(source_points.astype(np.float32)).numpy().min()))
    lo, hi = shell.bounds
    spacing = float((hi - lo).max()) / (_FIELD_RESOLUTION - 5)
    origin = lo - 2 * spacing
    shape = np.ceil((hi - lo) / spacing).astype(int) + 5
    axes = [origin[k] + spacing * np.arange(shape[k]) for k in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    grid = np.stack([x, y, z], -1).reshape(-1, 3).astype(np.float32)
    field = proxy_scene.compute_signed_distance(grid).numpy().reshape(shape[2], shape[1], shape[0])
    return Shell(shell, offset, inner + _SHELL_MARGIN * radius, field.astype(np.float32), origin, spacing,
                 f"proxy/shell_{faces}.ply", f"proxy/field_{faces}.npy")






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


def _reconstruction_source(source: Path, capture) -> tuple[Mesh, Path, list[ReferenceView], dict]:
    """Reconstruction WORK folder: MVS depth where the dense mesh (ray cast) agrees with it, the mesh's
    depth elsewhere, no depth off the mesh or where a ray meets it from behind (through a hole);
    normals from the dense mesh (smoother than differentiated MVS depth)."""
    from .cpu import _Rays

    mesh_path = source / "mesh" / "dense.ply"
    dense = outward(read_mesh(mesh_path))
    if dense.normals is None:
        dense = dense.with_normals()
    face_normals = dense.face_normals()
    views, filled, total = [], 0, 0
    for v in capture:
        if not v.has("depth"):
            continue  # only the views the reconstruction made depth for become references
        rays = _Rays(v.camera, v.pose)
        t, prim, buv = rays.cast(dense)
        hit = np.isfinite(t)
        # a ray through a hole of the fused surface meets the inside of the far wall: back-facing
        hit[hit] = np.einsum("nd,nd->n", face_normals[prim[hit]], rays.dirs[hit]) < 0
        # MVS depth where the fused mesh confirms it (it keeps sub-voxel relief), the mesh's depth
        # elsewhere (holes, outliers), none where the mesh is missed (MVS windows bleed past silhouettes)
        mvs = v.depth.astype(np.float32).reshape(-1)
        mesh_z = np.where(hit, t, 0).astype(np.float32)
        agrees = hit & (mvs > 0) & (np.abs(mvs - mesh_z) <= _MVS_AGREEMENT * mesh_z)
        hole = hit & ~agrees
        depth = np.where(agrees, mvs, mesh_z).reshape(v.depth.shape).astype(np.float32)
        f = dense.faces[prim[hit]]
        b = np.stack([1 - buv[hit].sum(1), buv[hit, 0], buv[hit, 1]], 1)
        n = np.einsum("nk,nkc->nc", b, dense.normals[f])
        normals = np.zeros((v.camera.height * v.camera.width, 3), np.float32)
        normals[hit] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        normals[depth.reshape(-1) <= 0] = 0
        views.append(ReferenceView(v.name, v.camera, v.pose, v.image, depth, normals.reshape(depth.shape + (3,))))
        filled += int(hole.sum())
        total += int((depth > 0).sum())
    if not views:
        raise CaptureError(f"{source / 'depth'}: no depth maps; the reconstruction has no views to bake")
    # photographs carry their own lighting: the bundle is not relightable
    return dense, mesh_path, views, {"shading": {"lit": True, "source": "photographs"},
                                     "depth_filled_from_mesh": filled / max(total, 1)}


def _given_proxies(source: Path) -> list[Mesh]:
    folder = source / "proxy"
    meshes = [outward(read_mesh(p).with_normals()) for p in folder.glob("*.ply")] if folder.is_dir() else []
    return sorted(meshes, key=lambda m: len(m.faces))


def bake(source, out, proxy_faces=DEFAULT_PROXY_FACES, reference_views: int | None = None,
         coverage: float | None = None, progress: bool = True) -> Bundle:
    """Bake `source` into the bundle folder `out`.

    `source` is a synthetic capture (images/, sparse/, depth/, normals/, gt/mesh.ply) or a
    reconstruction WORK folder (images/ undistorted, sparse/ pinhole cameras, depth/<stem>.npy from
    MVS, mesh/dense.ply, and optionally proxy/*.ply LODs, used as given instead of decimating).
    """
    source, out = Path(source), Path(out)
    t0 = time.perf_counter()
    capture = read_capture(source)
    sizes = {v.camera.size for v in capture}
    if len(sizes) != 1:
        raise CaptureError(f"{source}: reference views must share one image size, found {sorted(sizes)}")
    if any(not v.camera.is_pinhole for v in capture):
        raise CaptureError(f"{source}: reference views must be undistorted (pinhole) images")
    if any(int(n) < 4 for n in proxy_faces):
        raise ValueError(f"--proxy-faces must be at least 4, got {list(proxy_faces)}")
    if (source / "gt" / "mesh.ply").is_file():
        dense, mesh_path, all_views, info = _synthetic_source(source, capture)
        given = []
    elif (source / "mesh" / "dense.ply").is_file():
        dense, mesh_path, all_views, info = _reconstruction_source(source, capture)
        given = _given_proxies(source)
    else:
        raise CaptureError(f"{source}: neither gt/mesh.ply (a synthetic capture) nor mesh/dense.ply "
                           "(a reconstruction) found")

    center, radius = dense.bounding_sphere()
    points, normals = surface_samples(dense, _SURFACE_SAMPLES)
    timings = {}

    t = time.perf_counter()
    vis = visibility_matrix(all_views, points, normals, _VISIBILITY_TOLERANCE * radius)
    if reference_views is None and coverage is None:
        chosen = list(range(len(all_views)))
    else:
        chosen = choose_views(vis, reference_views, coverage)
    covered = float((vis[chosen] >= 0.3).any(axis=0).mean())
    level = _octa_level(capture.metadata) if len(chosen) == len(capture) else None
    timings["choose_views"] = time.perf_counter() - t

    t = time.perf_counter()
    lods = given or simplify_lods(dense, tuple(proxy_faces))
    keys = [len(m.faces) for m in given] if given else sorted(int(n) for n in proxy_faces)
    proxies = [Proxy(n, lod, f"proxy/lod_{n}.ply", surface_error(lod, points, dense, dense.diagonal),
                     conservative_shell(lod, points, radius, n))
               for n, lod in tqdm(list(zip(keys, lods)), desc="bake: proxies", disable=not progress)]
    timings["proxies"] = time.perf_counter() - t

    bundle = Bundle([all_views[i] for i in chosen], proxies, level, center, radius, {
        "source": str(source.resolve()), "source_mesh": str(mesh_path.resolve()),
        "source_triangles": len(dense.faces), **info,
        "chosen_views": [all_views[i].name for i in chosen], "surface_coverage": covered,
        "timings_s": {**{k: round(v, 3) for k, v in timings.items()},
                      "total": round(time.perf_counter() - t0, 3)}})
    write_bundle(bundle, out)
    bundle.root = out
    return bundle
