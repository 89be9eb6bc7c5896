"""The impostor as an octahedral atlas for game engines, and the reference shader that draws one.

Engines' octahedral impostors (Brucks' ImposterBaker for Unreal, Amplify Impostors for Unity, the
three.js ports) read N x N frames, each an orthographic view of the object from one direction of an
octahedral grid, in two atlases: albedo (RGBA, alpha = coverage) and normal + depth (RGBA: world normal
* 0.5 + 0.5, depth). `bake_atlas` renders them with this project's renderer (a pinhole camera
ORTHO_DISTANCE radii away: orthographic within 0.1 % of the radius); `draw_atlas` is the reference
shader (numpy): per pixel, the three frames around the view direction, each read on its own plane
with one depth offset (parallax), blended by the grid's barycentric weights. ATLAS_CONVENTION is what
atlas.json states for an engine to read it.

Directions are in the glb export's frame (impostor.gltf: +Y up, the object's centre at the origin).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture import Camera, Pose
from capture.geometry import PixelRays, bilinear_taps, gather_bilinear, normals_from_depth

ORTHO_DISTANCE = 1000.0  # radii: a pinhole this far away is orthographic within 1/1000 of the radius
FRAME_MARGIN = 1.02      # the frame spans this times the bounding sphere's diameter
LAYOUTS = ("full", "hemi")
ATLAS_CONVENTION = (
    "frames: N x N tiles of S x S texels, tile (i, j) at texels [j*S, (j+1)*S) x [i*S, (i+1)*S) (column i, "
    "row j, rows from the top); tile (i, j) is the view from direction oct_decode((i, j) / (N - 1)) "
    "(towards the camera, +Y up): full: p = (x, z) / (|x| + |y| + |z|), for y < 0 p = (1 - |p.yx|) sign(p), "
    "uv = p / 2 + 0.5; hemi (y >= 0 only): p as full, uv = (p.x + p.y, p.x - p.y) / 2 + 0.5. Each tile is "
    "an orthographic view of the bounding sphere (radius * margin across half a tile) with image right = "
    "normalize(cross(Y, d)) (X where d is along Y) and image down = cross(right, d); albedo alpha = coverage; "
    "normal_depth: rgb = world normal / 2 + 0.5 (glTF frame), a = 0.5 + 0.5 * dot(P, d) / (radius * margin) "
    "(1 = towards the camera), 0 where not covered")


@dataclass(frozen=True)
class AtlasOptions:
    frames: int = 12
    size: int = 256
    layout: str = "full"

    def __post_init__(self):
        if self.layout not in LAYOUTS:
            raise ValueError(f"atlas layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")


def oct_encode(d: np.ndarray, layout: str) -> np.ndarray:
    """Unit directions (..., 3), +Y up -> atlas uv (..., 2) in [0, 1]."""
    d = np.asarray(d, np.float64)
    p = np.stack([d[..., 0], d[..., 2]], -1) / np.abs(d).sum(-1, keepdims=True)
    if layout == "hemi":
        return np.stack([p[..., 0] + p[..., 1], p[..., 0] - p[..., 1]], -1) * 0.5 + 0.5
    folded = (1 - np.abs(p[..., ::-1])) * np.where(p >= 0, 1.0, -1.0)
    return np.where((d[..., 1] < 0)[..., None], folded, p) * 0.5 + 0.5


def oct_decode(uv: np.ndarray, layout: str) -> np.ndarray:
    """Atlas uv (..., 2) -> unit directions (..., 3), +Y up (the inverse of oct_encode)."""
    p = np.asarray(uv, np.float64) * 2 - 1
    if layout == "hemi":
        p = np.stack([p[..., 0] + p[..., 1], p[..., 0] - p[..., 1]], -1) * 0.5
        y = 1 - np.abs(p).sum(-1)
    else:
        y = 1 - np.abs(p).sum(-1)
        unfolded = (1 - np.abs(p[..., ::-1])) * np.where(p >= 0, 1.0, -1.0)
        p = np.where((y < 0)[..., None], unfolded, p)
    d = np.stack([p[..., 0], y, p[..., 1]], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def frame_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tile's image axes (right, down) for direction `d` (towards the camera), +Y up."""
    right = np.cross([0.0, 1.0, 0.0], d)
    if np.linalg.norm(right) < 1e-9:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    return right, np.cross(right, d)  # x right, y down, z = -d forward: a proper rotation


def frame_camera(d: np.ndarray, radius: float, size: int) -> tuple[Camera, Pose]:
    """A pinhole ORTHO_DISTANCE radii along `d` (glTF frame, centre at the origin) framing the sphere."""
    right, down = frame_basis(d)
    R = np.stack([right, down, -d])  # rows: camera x (right), y (down), z (forward, towards the centre)
    distance = ORTHO_DISTANCE * radius
    focal = size / 2 * distance / (radius * FRAME_MARGIN)
    camera = Camera("PINHOLE", size, size, np.array([focal, focal, size / 2, size / 2]))
    return camera, Pose(R, -R @ (d * distance))


def bake_atlas(bundle, to_gltf: np.ndarray, method: str, options: AtlasOptions = AtlasOptions(),
               progress: bool = False) -> tuple[np.ndarray, np.ndarray, dict]:
    """(albedo (N*S, N*S, 4) uint8, normal_depth (N*S, N*S, 4) uint8, metadata) of `bundle` drawn by
    `method`; `to_gltf` is the 4x4 world -> glTF frame of the glb export (impostor.gltf.gltf_frame)."""
    from tqdm import tqdm

    from .render import render

    n, s = options.frames, options.size
    radius = bundle.radius
    rotation, origin = to_gltf[:3, :3], np.asarray(bundle.center, np.float64)
    albedo = np.zeros((n * s, n * s, 4), np.uint8)
    normal_depth = np.zeros((n * s, n * s, 4), np.uint8)
    grid = [(i, j) for j in range(n) for i in range(n)]
    for i, j in tqdm(grid, desc="octa-atlas: frames", disable=not progress):
        d = oct_decode(np.array([i, j]) / (n - 1), options.layout)
        camera, local = frame_camera(d, radius, s)
        pose = Pose(local.R @ rotation, local.t - local.R @ rotation @ origin)  # from the bundle's world
        r = render(bundle, camera, pose, method)
        tile = (slice(j * s, (j + 1) * s), slice(i * s, (i + 1) * s))
        covered = r.mask
        albedo[tile][..., :3] = (np.clip(r.color, 0, 1) * 255 + 0.5).astype(np.uint8) * covered[..., None]
        albedo[tile][..., 3] = covered * 255
        depth = np.where(covered, r.depth, 0).astype(np.float32)
        normals = normals_from_depth(camera, local, depth)  # in the glTF frame (the local pose's world)
        normals = np.where(np.isfinite(normals), normals, 0)
        points = PixelRays(camera, local)
        P = points.origin + depth.reshape(-1, 1) * points.dirs
        height = (P @ d).reshape(s, s) / (radius * FRAME_MARGIN)
        normal_depth[tile][..., :3] = np.clip((normals * 0.5 + 0.5) * 255 + 0.5, 0, 255).astype(np.uint8) \
            * covered[..., None]
        normal_depth[tile][..., 3] = np.clip((0.5 + 0.5 * height) * 255 + 0.5, 0, 255).astype(np.uint8) * covered
    meta = {"frames": n, "frame_size": s, "layout": options.layout, "radius": radius, "margin": FRAME_MARGIN,
            "method": method, "world_to_gltf": to_gltf.reshape(-1).tolist(), "convention": ATLAS_CONVENTION}
    return albedo, normal_depth, meta


def _tile_sample(atlas: np.ndarray, i: int, j: int, s: int, texel: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, C) of tile (i, j) at its texel coordinates (N, 2), clamped inside the tile."""
    texel = np.clip(texel, 0.5, s - 0.5)
    tile = atlas[j * s:(j + 1) * s, i * s:(i + 1) * s].astype(np.float64) / 255
    return gather_bilinear(tile, bilinear_taps(texel, s, s))


def draw_atlas(albedo: np.ndarray, normal_depth: np.ndarray, meta: dict, camera: Camera, pose_gltf: Pose,
               march_steps: int = 16, refinements: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The reference octahedral-impostor shader: (H, W, 3) colour and (H, W) coverage of the atlas at a
    pinhole camera whose pose is in the glTF frame. Per pixel, the three frames of the grid triangle
    around the camera's direction; in each, the pixel's ray is marched through the frame's height field
    from its front (`march_steps` planes, parallax occlusion mapping: rays that graze the silhouette
    find it) and the crossing refined by bisection; the three blended by the triangle's barycentric
    weights."""
    n, s, layout = meta["frames"], meta["frame_size"], meta["layout"]
    half = meta["radius"] * meta["margin"]
    rays = PixelRays(camera, pose_gltf)
    o, v = rays.origin, rays.dirs
    direction = o / np.linalg.norm(o)
    g = oct_encode(direction, layout) * (n - 1)
    cell = np.clip(np.floor(g).astype(int), 0, n - 2)
    fx, fy = g - cell
    if fx + fy < 1:
        frames = [((cell[0], cell[1]), 1 - fx - fy), ((cell[0] + 1, cell[1]), fx), ((cell[0], cell[1] + 1), fy)]
    else:
        frames = [((cell[0] + 1, cell[1] + 1), fx + fy - 1), ((cell[0], cell[1] + 1), 1 - fx),
                  ((cell[0] + 1, cell[1]), 1 - fy)]
    color = np.zeros((len(v), 3))
    coverage = np.zeros(len(v))
    for (i, j), weight in frames:
        if weight <= 0:
            continue
        d = oct_decode(np.array([i, j]) / (n - 1), layout)
        right, down = frame_basis(d)
        facing = v @ d
        facing = np.where(np.abs(facing) > 1e-12, facing, -1e-12)

        def at(h):  # the ray's texel where it crosses height h (fractions of `half` along d), and the field there
            X = o + ((h * half - o @ d) / facing)[:, None] * v
            texel = np.stack([X @ right, X @ down], 1) / half * (s / 2) + s / 2
            a = _tile_sample(normal_depth, i, j, s, texel)[:, 3]
            inside = np.all((texel >= 0) & (texel <= s), axis=1)
            return texel, np.where((a > 0) & inside, a * 2 - 1, -np.inf)

        above, hit = np.full(len(v), 1.0), np.zeros(len(v), dtype=bool)
        below = np.full(len(v), -1.0)
        for h in np.linspace(1, -1, march_steps + 1)[1:]:  # first plane at or under the field: the crossing
            _, field = at(np.full(len(v), h))
            crossed = ~hit & (field >= h)
            below[crossed], hit = h, hit | crossed
            above[~hit] = h
        lo, hi = below, above  # the ray is under the field at lo, over it at hi
        for _ in range(refinements):
            mid = (lo + hi) / 2
            _, field = at(mid)
            under = field >= mid
            lo, hi = np.where(under, mid, lo), np.where(under, hi, mid)
        texel, _ = at(lo)
        a = _tile_sample(albedo, i, j, s, texel)
        alpha = a[:, 3] * hit
        color += weight * a[:, :3] * hit[:, None]  # albedo is premultiplied by coverage (black outside)
        coverage += weight * alpha
    shown = coverage > 0.5
    color = np.where(shown[:, None], color / np.maximum(coverage, 1e-9)[:, None], 0)
    h, w = camera.height, camera.width
    return color.reshape(h, w, 3), shown.reshape(h, w)
