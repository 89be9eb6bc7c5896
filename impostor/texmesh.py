"""The textured-mesh baseline (`texmesh`): what a photogrammetry user would pick instead of an impostor.

The bundle's source surface decimated to a face budget, UV-unwrapped by Open3D's UVAtlas, and textured
from the photos at their own resolution (texels about as dense on the surface as the photos' pixels):
each texel is a point on the surface, coloured from the photos that see it. Three ways, chosen by
measurement (`bench texmesh`, README):
  'best'   per face the one photo that sees it largest and most frontally (sharp; seams where the
           chosen photos disagree in exposure, levelled by the bake's exposure gains),
  'blend'  per texel every photo that sees it, weighted by cos^4 of the viewing angle times its
           resolution there (no seams; a little blur where the photos disagree by a pixel),
  'open3d' Open3D's `project_images_to_albedo` (its own blend and visibility), as a reference.

Conventions: uv in [0, 1] with (0, 0) the top-left corner of the texture's first texel and v down the
rows, as glTF has it (`uv * size` are texel coordinates with centres at half-integers, as pixels are).
Stored in a bundle as texmesh/mesh.obj + mesh.mtl + texture.png (OBJ's v points up: written 1 - v).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capture import CaptureError
from capture.files import contained, read_image, write_bytes, write_image, write_text
from capture.geometry import PixelRays, bilinear_taps, gather_bilinear, project_points
from capture.mesh import Mesh, outward, simplify_lods
from capture.runtime.memo import digest, once

TEXMESH_MODES = ("best", "blend", "open3d")
ATLAS_CACHE = "cache/texmesh"  # under a reconstruction's WORK folder: texmesh_atlas's files for its surfaces
_ATLAS_CACHE_FILES = 4         # kept there, the newest (a run's surface; the ones before it, if it goes back)
_MIN_SIZE, _MAX_SIZE = 256, 4096
_CONSERVATIVE_TEXELS = 0.75   # texels whose centre is this close to a face (texels) belong to it:
                              # bilinear lookups along a chart's border read coloured texels
_GUTTER_TEXELS = 2            # then empty texels next to a chart take their neighbours' colour
_VISIBILITY_EPS = 0.005       # of the bounding radius, plus a pixel's footprint: z against the z-buffer
_ATLAS_FILL = 0.62            # of the texture UVAtlas's charts cover (0.61-0.67 measured on the demo)
_BLEND_POWER = 4              # 'blend': cos^k of the viewing angle (k = 1 blurred the demo by 0.4 dB)


@dataclass(frozen=True)
class TexmeshOptions:
    """faces: the face budget (50k: on the demo 8k faces scored 2 dB under it, leave-one-out; bench texmesh);
    texture_size: texels per side, a power of two; None = the photos' resolution on the surface;
    mode: one of TEXMESH_MODES (module docstring);
    atlas_partitions: pieces UVAtlas charts the surface in, in parallel. Faster, and a little worse: on the
    demo's reconstructed surface (50k faces) 4 took 6.8 s where 1 took 52 at the same fill, and its
    texmesh scored 0.23 dB under at leave-one-out (2 to 8 pieces: 0.2-0.4 dB; one piece twice: 0.2 dB
    apart). The baseline is kept at its best: 1 (docs/MEASUREMENTS.md)."""

    faces: int = 50_000
    texture_size: int | None = None
    mode: str = "blend"
    atlas_partitions: int = 1

    def __post_init__(self):
        if self.faces < 4:
            raise ValueError(f"texmesh faces must be at least 4, got {self.faces}")
        if not 1 <= self.atlas_partitions <= 64:
            raise ValueError(f"texmesh atlas_partitions must be in 1..64, got {self.atlas_partitions}")
        if self.mode not in TEXMESH_MODES:
            raise ValueError(f"texmesh mode must be one of {', '.join(TEXMESH_MODES)}, got {self.mode!r}")
        s = self.texture_size
        if s is not None and (s < 16 or s > _MAX_SIZE or s & (s - 1)):
            raise ValueError(f"texmesh texture_size must be a power of two in [16, {_MAX_SIZE}], got {s}")


@dataclass
class TexturedMesh:
    """vertices (N, 3) float64, faces (M, 3) int64, uvs (M, 3, 2) float64 per face corner (charts meet at
    seams: a vertex has one uv per chart), texture (S, S, 3) uint8, normals (N, 3) unit."""

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    texture: np.ndarray
    normals: np.ndarray

    @property
    def mesh(self) -> Mesh:
        return Mesh(self.vertices, self.faces, self.normals)


def uv_atlas(mesh: Mesh, size: int, partitions: int = 1) -> np.ndarray:
    """(M, 3, 2) uv per face corner from Open3D's UVAtlas (charts packed for a `size`² texture), the
    mesh charted in `partitions` pieces at once (UVAtlas's time grows faster than its faces)."""
    import open3d as o3d

    t = o3d.t.geometry.TriangleMesh()
    t.vertex.positions = o3d.core.Tensor(mesh.vertices.astype(np.float32))
    t.triangle.indices = o3d.core.Tensor(mesh.faces.astype(np.int64))  # int64: partitioning indexes by it
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Warning):  # no INFO line per call
        t.compute_uvatlas(size=int(size), gutter=2.0 + _GUTTER_TEXELS, parallel_partitions=int(partitions))
    return t.triangle.texture_uvs.numpy().astype(np.float64)


@dataclass
class Texels:
    """The texels a face covers: their (row, col), face, barycentric coordinates and surface points."""

    rows: np.ndarray
    cols: np.ndarray
    face: np.ndarray
    bary: np.ndarray    # (T, 3), clamped to the face for the conservative border texels
    points: np.ndarray  # (T, 3) world


def rasterize_uv(mesh: Mesh, uvs: np.ndarray, size: int) -> Texels:
    """Every texel whose centre lies in (or within _CONSERVATIVE_TEXELS of) a face's uv triangle, once:
    a texel two faces claim goes to the one it lies deepest in."""
    p = uvs * size                                          # (M, 3, 2) texel coordinates
    lo = np.floor(p.min(axis=1) - _CONSERVATIVE_TEXELS).astype(np.int64).clip(0, size - 1)
    hi = np.ceil(p.max(axis=1) + _CONSERVATIVE_TEXELS).astype(np.int64).clip(1, size)
    extent = hi - lo                                        # (M, 2) columns, rows of each bounding box
    counts = extent[:, 0] * extent[:, 1]
    face = np.repeat(np.arange(len(p)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    cols = lo[face, 0] + local % extent[face, 0]
    rows = lo[face, 1] + local // extent[face, 0]
    q = np.stack([cols + 0.5, rows + 0.5], axis=1)
    a, b, c = p[face, 0], p[face, 1], p[face, 2]

    def cross(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    area = cross(b - a, c - a)
    sign = np.where(area < 0, -1.0, 1.0)
    # signed distances (texels, positive inside) to the edges opposite a, b, c
    edges = [(b, c), (c, a), (a, b)]
    dist = np.stack([sign * cross(v - u, q - u) / np.maximum(np.linalg.norm(v - u, axis=1), 1e-12)
                     for u, v in edges], axis=1)
    depth = dist.min(axis=1)
    keep = (depth >= -_CONSERVATIVE_TEXELS) & (np.abs(area) > 1e-12)
    face, rows, cols, dist, depth = face[keep], rows[keep], cols[keep], dist[keep], depth[keep]
    order = np.lexsort((-depth, rows * size + cols))        # per texel, the deepest face first
    texel = (rows * size + cols)[order]
    first = np.ones(len(texel), dtype=bool)
    first[1:] = texel[1:] != texel[:-1]
    pick = order[first]
    face, rows, cols, dist = face[pick], rows[pick], cols[pick], dist[pick]
    bary = np.maximum(dist, 0) * np.linalg.norm(
        np.stack([p[face, (k + 2) % 3] - p[face, (k + 1) % 3] for k in range(3)], axis=1), axis=2)
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)  # outside texels: clamped onto the face
    points = np.einsum("tk,tkd->td", bary, mesh.vertices[mesh.faces[face]])
    return Texels(rows, cols, face, bary, points)


def zbuffers(mesh: Mesh, views) -> list[np.ndarray]:
    """Each view's (H, W) camera z of `mesh` (inf where it sees none), for the visibility tests."""
    return [PixelRays(v.camera, v.pose).cast(mesh)[0].reshape(v.camera.height, v.camera.width) for v in views]


def _view_terms(view, zbuf: np.ndarray, points: np.ndarray, normals: np.ndarray, radius: float):
    """Per point: colour in `view` (bilinear), and the weight terms cos(angle) and resolution (pixels per
    world unit, squared); zero where the view does not see the point (behind, off the image, outside
    its object mask where it has one, occluded by the mesh)."""
    uv, z = project_points(view.camera, view.pose, points)
    w, h = view.camera.size
    taps = bilinear_taps(uv, w, h)
    to_camera = view.pose.center - points
    dist = np.linalg.norm(to_camera, axis=1)
    cos = np.einsum("nd,nd->n", normals, to_camera) / np.maximum(dist, 1e-300)
    ok = taps.inside & (z > 0) & (cos > 0)
    px = np.clip(np.floor(uv).astype(np.int64), 0, [w - 1, h - 1])
    if view.depth is not None:  # the object's mask: reference depth is 0 off the object
        ok &= view.depth[px[:, 1], px[:, 0]] > 0
    zbuf = zbuf[px[:, 1], px[:, 0]]
    focal = max(view.camera.focal)
    ok &= z <= zbuf + _VISIBILITY_EPS * radius + 2 * z / focal / np.maximum(cos, 0.1)
    color = gather_bilinear(view.color[..., :3].astype(np.float64), taps)
    resolution = (focal / np.maximum(z, 1e-300)) ** 2
    return color, np.where(ok, cos, 0.0), np.where(ok, resolution, 0.0)


def photo_resolution_size(mesh: Mesh, views, zbufs, radius: float) -> int:
    """Texels per side (a power of two) for about one texel per photo pixel on the surface: the sum over
    faces of their area in the photo that sees them largest, over the part of the texture UVAtlas's
    charts fill (_ATLAS_FILL)."""
    centroids = mesh.vertices[mesh.faces].mean(axis=1)
    normals = mesh.face_normals()
    area = np.linalg.norm(mesh.face_normals(unit=False), axis=1) / 2
    best = np.zeros(len(mesh.faces))
    for view, zbuf in zip(views, zbufs):
        _, cos, resolution = _view_terms(view, zbuf, centroids, normals, radius)
        best = np.maximum(best, area * cos * resolution)
    side = np.sqrt(best.sum() / _ATLAS_FILL)
    return int(np.clip(2 ** np.round(np.log2(max(side, 1))), _MIN_SIZE, _MAX_SIZE))


def atlas_fill(uvs: np.ndarray) -> float:
    """The fraction of the texture the charts cover."""
    e1, e2 = uvs[:, 1] - uvs[:, 0], uvs[:, 2] - uvs[:, 0]
    return float(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum() / 2)


def _fill_gutter(texture: np.ndarray, filled: np.ndarray, rounds: int) -> np.ndarray:
    """Empty texels next to filled ones take their filled neighbours' mean, `rounds` texels deep."""
    import cv2

    color, have = texture.astype(np.float32), filled.astype(np.float32)
    kernel = np.ones((3, 3), np.float32)
    for _ in range(rounds):
        total = cv2.filter2D(color * have[..., None], -1, kernel, borderType=cv2.BORDER_CONSTANT)
        count = cv2.filter2D(have, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        grow = (have == 0) & (count > 0)
        color[grow] = total[grow] / count[grow, None]
        have = np.where(grow, 1.0, have)
    return color


def texture_from_views(mesh: Mesh, uvs: np.ndarray, size: int, views, radius: float,
                       mode: str = "blend", zbufs: list[np.ndarray] | None = None) -> np.ndarray:
    """(size, size, 3) uint8 texture of `mesh` (uv per face corner) coloured from `views` (objects with
    camera, pose, color (H, W, 3) uint8 and depth (H, W) or None), by `mode` (module docstring)."""
    if mode == "open3d":
        return _open3d_albedo(mesh, uvs, size, views)
    zbufs = zbuffers(mesh, views) if zbufs is None else zbufs
    # no photo goes into the texels either: rasterized once per process for leave-one-out's folds (9 s of a
    # monstree fold's 54 s at 2048²; about 70 bytes a texel kept), read here, never written
    texels = once("uv texels", (digest(mesh.vertices, mesh.faces, uvs), size), lambda: rasterize_uv(mesh, uvs, size))
    normals = mesh.face_normals()[texels.face]
    total = np.zeros((len(texels.face), 3))
    weight = np.zeros(len(texels.face))
    best_score = np.zeros((len(views), len(mesh.faces)))
    colors = []
    for i, (view, zbuf) in enumerate(zip(views, zbufs)):
        color, cos, resolution = _view_terms(view, zbuf, texels.points, normals, radius)
        if mode == "best":
            best_score[i] = np.bincount(texels.face, weights=cos * resolution, minlength=len(mesh.faces))
            colors.append((color, cos > 0))
        w = cos ** _BLEND_POWER * resolution
        total += w[:, None] * color
        weight += w
    result = total / np.maximum(weight, 1e-300)[:, None]
    if mode == "best":  # each face from its best photo, where that photo sees the texel
        chosen = best_score.argmax(axis=0)[texels.face]
        for i, (color, seen) in enumerate(colors):
            take = (chosen == i) & seen
            result[take] = color[take]
    texture = np.zeros((size, size, 3))
    filled = np.zeros((size, size), dtype=bool)
    seen = weight > 0
    texture[texels.rows[seen], texels.cols[seen]] = result[seen]
    filled[texels.rows[seen], texels.cols[seen]] = True
    # texels no photo sees (under the object, in a crease) take their chart's neighbours' colour
    texture = _fill_gutter(texture, filled, rounds=_GUTTER_TEXELS + 8)
    return np.clip(texture + 0.5, 0, 255).astype(np.uint8)


def _open3d_albedo(mesh: Mesh, uvs: np.ndarray, size: int, views) -> np.ndarray:
    import open3d as o3d

    t = o3d.t.geometry.TriangleMesh()
    t.vertex.positions = o3d.core.Tensor(mesh.vertices.astype(np.float32))
    t.triangle.indices = o3d.core.Tensor(mesh.faces.astype(np.int32))
    t.triangle.texture_uvs = o3d.core.Tensor(uvs.astype(np.float32))
    images, intrinsics, extrinsics = [], [], []
    for v in views:
        K = v.camera.K.copy()
        K[:2, 2] -= 0.5  # Open3D's first pixel centre is (0, 0)
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = v.pose.R, v.pose.t
        images.append(o3d.t.geometry.Image(np.ascontiguousarray(v.color[..., :3])))
        intrinsics.append(o3d.core.Tensor(K))
        extrinsics.append(o3d.core.Tensor(E))
    albedo = t.project_images_to_albedo(images, intrinsics, extrinsics, int(size), False)
    return np.ascontiguousarray(albedo.as_tensor().numpy()[::-1, :, :3]).astype(np.uint8)  # its rows run up


def _fewer_faces(surface: Mesh, faces: int) -> Mesh:
    """`surface` decimated to `faces` (as it is when it has no more), outward, with normals."""
    fewer = simplify_lods(surface, (faces,))[0] if len(surface.faces) > faces else surface
    return outward(Mesh(fewer.vertices.copy(), fewer.faces.copy())).with_normals()


def atlas_cache_path(cache, surface: Mesh, options: TexmeshOptions) -> Path:
    """The file in the folder `cache` that holds the texmesh's surface and UV atlas made from `surface`
    with `options` by this code and this Open3D (keyed by their digest: another surface, budget or
    version never reads it)."""
    return _atlas_file(cache, digest(surface.vertices, surface.faces), options)


def _atlas_file(cache, surface_digest: str, options: TexmeshOptions) -> Path:
    import open3d as o3d

    from capture.digest import code_version

    made_by = f"{surface_digest} {options.faces} {options.atlas_partitions} {code_version('impostor.texmesh')} {o3d.__version__}"
    return Path(cache) / f"atlas_{digest(np.frombuffer(made_by.encode(), np.uint8))[:32]}.npz"


def _read_atlas(path: Path | None) -> dict | None:
    """A cache file's {'mesh': Mesh, 'uvs': {size: (M, 3, 2)}}, or None where there is none or it does not
    hold together: it is only a cache, made again rather than trusted."""
    if path is None or not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            vertices, faces = f["vertices"].astype(np.float64), f["faces"].astype(np.int64)
            uvs = {int(k[4:]): f[k].astype(np.float64) for k in f.files if k.startswith("uvs_")}
    except Exception:  # noqa: BLE001 - whatever np.load makes of a file that is not what _write_atlas wrote
        return None
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or not len(faces) or \
            faces.min() < 0 or faces.max() >= len(vertices) or not np.isfinite(vertices).all() or \
            any(u.shape != (len(faces), 3, 2) or not np.isfinite(u).all() for u in uvs.values()):
        return None
    return {"mesh": Mesh(vertices, faces).with_normals(), "uvs": uvs}  # outward when written


def _write_atlas(path: Path, entry: dict) -> None:
    """The entry into its cache file (atomically), and the cache's older files out past _ATLAS_CACHE_FILES;
    a cache that cannot be written is said and left."""
    import io
    import sys

    buf = io.BytesIO()
    np.savez(buf, vertices=entry["mesh"].vertices, faces=entry["mesh"].faces,
             **{f"uvs_{size}": uvs for size, uvs in entry["uvs"].items()})
    try:
        write_bytes(path, buf.getvalue())
        for old in sorted(path.parent.glob("atlas_*.npz"), key=lambda p: p.stat().st_mtime)[:-_ATLAS_CACHE_FILES]:
            old.unlink(missing_ok=True)
    except OSError as e:
        print(f"texmesh: the atlas cache {path} not written ({e}); made again next time", file=sys.stderr)


def texmesh_atlas(surface: Mesh, views, radius: float, options: TexmeshOptions = TexmeshOptions(),
                  cache=None) -> tuple[Mesh, int, np.ndarray, list[np.ndarray]]:
    """What the textured mesh of `surface` is made on, before any colour: the surface decimated to the
    face budget, the texture size for `views` (options.texture_size, or the photos' resolution), its UV
    atlas, and each view's z-buffer of it. No photo's colour goes into the surface or the atlas: they are
    made once per process for leave-one-out's folds, and kept in the folder `cache` (when given) for the
    other processes and runs (`prefetch_atlas` makes them while the reconstruction goes on; UVAtlas is
    the slowest step, and not deterministic: a cached atlas also gives every fold the same one)."""
    key = (digest(surface.vertices, surface.faces), options.faces, options.atlas_partitions)
    path = None if cache is None else _atlas_file(cache, key[0], options)
    entry = once("texmesh atlas", key, lambda: _read_atlas(path) or {"mesh": _fewer_faces(surface, options.faces),
                                                                     "uvs": {}})
    mesh = entry["mesh"]
    zbufs = zbuffers(mesh, views)
    size = options.texture_size or photo_resolution_size(mesh, views, zbufs, radius)
    if size not in entry["uvs"]:  # the charts' gutters are packed for the texture size
        entry["uvs"][size] = uv_atlas(mesh, size, options.atlas_partitions)
        if path is not None:
            _write_atlas(path, entry)
    return Mesh(mesh.vertices.copy(), mesh.faces.copy(), mesh.normals.copy()), size, entry["uvs"][size].copy(), zbufs


def make_texmesh(surface: Mesh, views, radius: float, options: TexmeshOptions = TexmeshOptions(),
                 cache=None) -> TexturedMesh:
    """The textured-mesh baseline of `surface` from `views` (module docstring); `cache`: texmesh_atlas's."""
    mesh, size, uvs, zbufs = texmesh_atlas(surface, views, radius, options, cache)
    texture = texture_from_views(mesh, uvs, size, views, radius, options.mode, zbufs)
    return TexturedMesh(mesh.vertices, mesh.faces, uvs, texture, mesh.normals)


def prefetch_atlas(work, cache, options: TexmeshOptions = TexmeshOptions()):
    """A process making texmesh_atlas's cache for the reconstruction in `work` (its mesh/surface.ply and
    reference views, as `bake` reads them) while this one goes on; returns its subprocess.Popen (its
    output in cache/prefetch.log). `bake(..., texmesh_cache=cache)` then reads the atlas."""
    import subprocess
    import sys

    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / "prefetch.log", "wb") as log:
        return subprocess.Popen([sys.executable, "-m", "impostor.texmesh", str(work), str(cache), str(options.faces),
                                 str(options.atlas_partitions)], stdout=log, stderr=subprocess.STDOUT)


def prefetched(process, cache) -> dict:
    """Wait for prefetch_atlas's `process`: {"returncode"} and, where it failed, the end of its log, also
    said on stderr (the bake then makes the atlas itself)."""
    import sys

    returncode = process.wait()
    if returncode == 0:
        return {"returncode": 0}
    log = Path(cache) / "prefetch.log"
    tail = log.read_text(errors="replace")[-800:] if log.is_file() else ""
    print(f"texmesh: the atlas's process stopped with {returncode} (the bake makes it): {tail}", file=sys.stderr)
    return {"returncode": returncode, "log_tail": tail}


def _prefetch_main(argv: list[str]) -> None:
    from capture import read_capture

    from .bake import reconstruction_source

    if len(argv) != 4 or not argv[2].isdigit() or not argv[3].isdigit():
        raise SystemExit(f"usage: python -m impostor.texmesh WORK CACHE FACES PARTITIONS (FACES and PARTITIONS "
                         f"whole numbers), got {argv}")
    work, cache, faces, partitions = Path(argv[0]), Path(argv[1]), int(argv[2]), int(argv[3])
    surface, _, views, _ = reconstruction_source(work, read_capture(work))
    options = TexmeshOptions(faces=faces, atlas_partitions=partitions)
    _, size, _, _ = texmesh_atlas(surface, views, surface.bounding_sphere()[1], options, cache)
    print(f"texmesh atlas of {work / 'mesh' / 'surface.ply'}: {size}² in {atlas_cache_path(cache, surface, options)}")


# --- files: OBJ + MTL + PNG, what every tool reads ---

TEXMESH_OBJ, TEXMESH_MTL, TEXMESH_TEXTURE = "texmesh/mesh.obj", "texmesh/mesh.mtl", "texmesh/texture.png"


def write_texmesh(tm: TexturedMesh, root) -> dict:
    """Write the textured mesh under root/texmesh/ (atomically, file by file); returns its manifest entry."""
    root = Path(root)
    write_image(root / TEXMESH_TEXTURE, tm.texture)
    write_text(root / TEXMESH_MTL, f"newmtl photos\nKa 1 1 1\nKd 1 1 1\nmap_Kd {Path(TEXMESH_TEXTURE).name}\n")
    corner_uv = tm.uvs.reshape(-1, 2)
    lines = [f"mtllib {Path(TEXMESH_MTL).name}", "usemtl photos"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in tm.vertices]
    lines += [f"vn {x:.6g} {y:.6g} {z:.6g}" for x, y, z in tm.normals]
    lines += [f"vt {u:.8g} {1 - v:.8g}" for u, v in corner_uv]
    idx = tm.faces + 1
    lines += [f"f {a}/{3 * i + 1}/{a} {b}/{3 * i + 2}/{b} {c}/{3 * i + 3}/{c}" for i, (a, b, c) in enumerate(idx)]
    write_text(root / TEXMESH_OBJ, "\n".join(lines) + "\n")
    return {"obj": TEXMESH_OBJ, "mtl": TEXMESH_MTL, "texture": TEXMESH_TEXTURE, "faces": int(len(tm.faces)),
            "texture_size": int(tm.texture.shape[0]), "atlas_fill": round(atlas_fill(tm.uvs), 4),
            "bytes": sum((root / f).stat().st_size for f in (TEXMESH_OBJ, TEXMESH_MTL, TEXMESH_TEXTURE))}


def read_texmesh(root, entry: dict, where: str) -> TexturedMesh:
    """The textured mesh a bundle's manifest entry names (files inside `root`), validated."""
    root = Path(root)
    obj = contained(root, str(entry.get("obj", "")), f"{where}: field 'obj'")
    texture_path = contained(root, str(entry.get("texture", "")), f"{where}: field 'texture'")
    if not obj.is_file():
        raise CaptureError(f"{obj}: textured mesh not found")
    v, vn, vt, faces = [], [], [], []
    try:
        for line in obj.read_text().splitlines():
            head, _, rest = line.partition(" ")
            if head == "v":
                v.append([float(x) for x in rest.split()])
            elif head == "vn":
                vn.append([float(x) for x in rest.split()])
            elif head == "vt":
                vt.append([float(x) for x in rest.split()[:2]])
            elif head == "f":
                faces.append([[int(i) for i in corner.split("/")[:2]] for corner in rest.split()])
        vertices, normals = np.array(v, np.float64).reshape(-1, 3), np.array(vn, np.float64).reshape(-1, 3)
        uv_table = np.array(vt, np.float64).reshape(-1, 2)
        corners = np.array(faces, np.int64).reshape(-1, 3, 2) - 1
    except ValueError as err:
        raise CaptureError(f"{obj}: not a triangle OBJ with uv per corner ({err})") from None
    if len(corners) == 0 or corners.min() < 0 or corners[..., 0].max() >= len(vertices) or \
            corners[..., 1].max() >= len(uv_table) or len(normals) != len(vertices):
        raise CaptureError(f"{obj}: faces index vertices or uvs that do not exist")
    if not (np.isfinite(vertices).all() and np.isfinite(uv_table).all()):
        raise CaptureError(f"{obj}: NaN or infinite coordinates")
    uvs = uv_table[corners[..., 1]]
    uvs[..., 1] = 1 - uvs[..., 1]
    texture = read_image(texture_path)
    if texture.ndim != 3 or texture.shape[2] < 3:
        raise CaptureError(f"{texture_path}: expected an RGB texture, got {texture.shape}")
    return TexturedMesh(vertices, corners[..., 0], uvs, np.ascontiguousarray(texture[..., :3]), normals)


if __name__ == "__main__":  # prefetch_atlas's process: python -m impostor.texmesh WORK CACHE FACES PARTITIONS
    import sys

    _prefetch_main(sys.argv[1:])
