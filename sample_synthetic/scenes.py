"""Procedural high-detail models with fine relief and self-occlusion.

Every scene is deterministic for (name, seed) and has a bounding radius near 1.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from capture.mesh import Mesh, read_mesh

from .noise import fbm


def torus_grid(n_major: int, n_minor: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angles (u, v) per vertex and faces of a closed (n_major x n_minor) torus grid."""
    u, v = np.meshgrid(2 * np.pi * np.arange(n_major) / n_major, 2 * np.pi * np.arange(n_minor) / n_minor,
                       indexing="ij")
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a = i * n_minor + j
    b = ((i + 1) % n_major) * n_minor + j
    c = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = i * n_minor + (j + 1) % n_minor
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return u.ravel(), v.ravel(), faces


def displaced_torus(seed: int = 0, n_major: int = 512, n_minor: int = 256, major: float = 0.75,
                    minor: float = 0.28, relief: float = 0.06) -> Mesh:
    """The thesis's test object: a torus with bumps and ridges along its normal (2 * n_major * n_minor triangles)."""
    u, v, faces = torus_grid(n_major, n_minor)
    ring = np.stack([np.cos(u), np.sin(u), np.zeros_like(u)], -1)
    normal = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], -1)
    base = major * ring + minor * normal
    height = relief * (0.6 * np.sin(12 * u) * np.sin(5 * v + 2 * np.sin(3 * u))
                       + 0.9 * (np.abs(fbm(base * 5, 4, seed)) * 2 - 0.25)
                       + 0.35 * fbm(base * 22, 3, seed + 7))
    return Mesh(base + height[:, None] * normal, faces).with_normals()


def icosphere(subdivisions: int) -> Mesh:
    """Unit icosphere with 20 * 4^subdivisions triangles (vectorized edge splitting)."""
    t = (1 + np.sqrt(5)) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        mids = v[unique[:, 0]] + v[unique[:, 1]]
        mids /= np.linalg.norm(mids, axis=1, keepdims=True)
        m = inverse.reshape(3, -1).T + len(v)  # midpoint ids of edges (01, 12, 20) per face
        v = np.concatenate([v, mids])
        a, b, c = f.T
        ab, bc, ca = m.T
        f = np.concatenate([np.stack(x, -1) for x in ([a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca])])
    return Mesh(v, f)


def noise_rock(seed: int = 0, subdivisions: int = 7, craters: int = 6, crater_depth: float = 0.35) -> Mesh:
    """A lumpy rock/statue with deep pits (radial displacement), 20 * 4^subdivisions triangles."""
    sphere = icosphere(subdivisions)
    d = sphere.vertices
    rng = np.random.default_rng(seed)
    radius = 1 + 0.35 * fbm(d * 1.2, 3, seed) + 0.12 * fbm(d * 5, 4, seed + 3) + 0.03 * fbm(d * 24, 2, seed + 5)
    centers = rng.normal(size=(craters, 3))
    centers /= np.linalg.norm(centers, axis=1, keepdims=True)
    widths = rng.uniform(0.18, 0.32, craters)
    for c, w in zip(centers, widths):
        angle = np.arccos(np.clip(d @ c, -1, 1))
        radius -= crater_depth * np.exp(-((angle / w) ** 2)) * (1 - 0.4 * (angle / w) ** 2).clip(0)
    verts = d * radius[:, None]
    verts /= np.linalg.norm(verts, axis=1).max()
    return Mesh(verts, sphere.faces).with_normals()


def occluder_cluster(seed: int = 0) -> Mesh:
    """Several objects that occlude each other: two rocks, an upright torus and a twisted pillar."""
    rock_a = noise_rock(seed + 1, subdivisions=6, craters=4)
    rock_b = noise_rock(seed + 2, subdivisions=5, craters=3)
    ring = displaced_torus(seed + 3, n_major=256, n_minor=96, major=0.45, minor=0.12, relief=0.025)
    pillar = _twisted_pillar(seed + 4)
    parts = [
        _placed(rock_a, 0.45, [-0.35, -0.25, -0.1]),
        _placed(rock_b, 0.3, [0.45, 0.3, -0.2]),
        _placed(ring, 1.0, [0.15, -0.05, 0.05], rotate_x=np.pi / 2),
        _placed(pillar, 1.0, [-0.1, 0.45, 0.0]),
    ]
    return Mesh.concatenate(parts).with_normals()


def _twisted_pillar(seed: int, n_around: int = 96, n_up: int = 192) -> Mesh:
    """A vertical column with a twisted fluted cross-section, capped at both ends."""
    a, z = np.meshgrid(2 * np.pi * np.arange(n_around) / n_around, np.linspace(-0.6, 0.6, n_up), indexing="ij")
    r = 0.13 * (1 + 0.18 * np.cos(6 * a + 4 * z)) * (1 + 0.25 * fbm(np.stack([np.cos(a), np.sin(a), z * 3], -1),
                                                                     3, seed))
    verts = np.stack([r * np.cos(a), r * np.sin(a), z], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_around), np.arange(n_up - 1), indexing="ij")
    p = i * n_up + j
    q = ((i + 1) % n_around) * n_up + j
    faces = np.concatenate([np.stack([p, q, q + 1], -1).reshape(-1, 3), np.stack([p, q + 1, p + 1], -1).reshape(-1, 3)])
    bottom, top = len(verts), len(verts) + 1
    verts = np.concatenate([verts, [[0, 0, -0.6], [0, 0, 0.6]]])
    k = np.arange(n_around)
    ring0, ring1 = k * n_up, ((k + 1) % n_around) * n_up
    caps = [np.stack([np.full(n_around, bottom), ring1, ring0], -1),
            np.stack([np.full(n_around, top), ring0 + n_up - 1, ring1 + n_up - 1], -1)]
    return Mesh(verts, np.concatenate([faces] + caps))


def _placed(mesh: Mesh, scale: float, offset, rotate_x: float = 0.0) -> Mesh:
    c, s = np.cos(rotate_x), np.sin(rotate_x)
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return Mesh(mesh.vertices @ R.T * scale + np.asarray(offset), mesh.faces)


_Y_UP_TO_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def normalized(mesh: Mesh) -> tuple[Mesh, dict]:
    """Y-up file (OBJ/glTF convention) -> our z-up world, centered on the bounding box, bounding radius 1.

    Returns the mesh and the transform x_world = scale * R (x_file + translate).
    """
    center, radius = mesh.bounding_sphere()
    if radius <= 0:
        raise ValueError("mesh has zero extent")
    out = Mesh((mesh.vertices - center) @ _Y_UP_TO_Z_UP.T / radius, mesh.faces).with_normals()
    return out, {"translate": (-center).tolist(), "rotate": _Y_UP_TO_Z_UP.tolist(), "scale": 1.0 / radius}


SCENES = {
    "torus": displaced_torus,
    "torus-hd": lambda seed=0: displaced_torus(seed, n_major=1600, n_minor=800),  # same surface, 2.56M triangles
    "rock": noise_rock,
    "cluster": occluder_cluster,
}


def load_scene(name_or_path: str, seed: int = 0) -> tuple[Mesh, dict]:
    """A built-in scene by name, or any OBJ/PLY by path (normalized to radius 1). Returns (mesh, description)."""
    if name_or_path in SCENES:
        return SCENES[name_or_path](seed), {"scene": name_or_path, "seed": seed}
    path = Path(name_or_path)
    if path.suffix.lower() not in (".obj", ".ply", ".off", ".stl", ".gltf", ".glb"):
        raise ValueError(f"--scene {name_or_path!r}: not a built-in scene ({', '.join(SCENES)}) nor a mesh file")
    mesh, transform = normalized(read_mesh(path))
    return mesh, {"scene": str(path.resolve()), "seed": seed, "normalization": transform}
