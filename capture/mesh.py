"""Triangle meshes shared by every stage: float64 vertices, int faces, PLY I/O."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .files import CaptureError, write_bytes


@dataclass
class Mesh:
    """vertices (N, 3) float64, faces (M, 3) int64, optional normals (N, 3) and colors (N, 3) uint8."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError("mesh faces index vertices that do not exist")

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @property
    def diagonal(self) -> float:
        lo, hi = self.bounds
        return float(np.linalg.norm(hi - lo))

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """Center of the bounding box and the radius that encloses every vertex."""
        lo, hi = self.bounds
        c = (lo + hi) / 2
        return c, float(np.linalg.norm(self.vertices - c, axis=1).max())

    def face_normals(self, unit: bool = True) -> np.ndarray:
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        if unit:
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        return n

    def vertex_normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals."""
        fn = self.face_normals(unit=False)  # length = 2 * area: area weighting for free
        n = np.zeros_like(self.vertices)
        for k in range(3):
            for axis in range(3):
                n[:, axis] += np.bincount(self.faces[:, k], weights=fn[:, axis], minlength=len(self.vertices))
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def raycasting_scene(self):
        """Open3D ray-casting scene of this mesh (float32), built once per mesh: meshes are not
        edited after construction, and every renderer/bake step that casts or measures reuses it."""
        if "_raycasting_scene" not in self.__dict__:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(self.vertices.astype(np.float32), self.faces.astype(np.uint32))
            self.__dict__["_raycasting_scene"] = scene
        return self.__dict__["_raycasting_scene"]

    def with_normals(self) -> "Mesh":
        return Mesh(self.vertices, self.faces, self.vertex_normals(), self.colors)

    @staticmethod
    def concatenate(meshes: list["Mesh"]) -> "Mesh":
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        normals = None
        if all(m.normals is not None for m in meshes):
            normals = np.concatenate([m.normals for m in meshes])
        return Mesh(np.concatenate([m.vertices for m in meshes]),
                    np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]), normals)

    def write_ply(self, path) -> Path:
        """Binary little-endian PLY (float32 positions as rendered, uint32 indices), atomically."""
        n = len(self.vertices)
        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        if self.normals is not None:
            fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        if self.colors is not None:
            fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        vert = np.empty(n, dtype=fields)
        vert["x"], vert["y"], vert["z"] = self.vertices.T
        if self.normals is not None:
            vert["nx"], vert["ny"], vert["nz"] = self.normals.T
        if self.colors is not None:
            vert["red"], vert["green"], vert["blue"] = np.asarray(self.colors, np.uint8).T
        face = np.empty(len(self.faces), dtype=[("n", "u1"), ("i", "<u4", (3,))])
        face["n"], face["i"] = 3, self.faces
        ply_types = {"<f4": "float", "u1": "uchar"}
        header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
        header += [f"property {ply_types[t]} {name}" for name, t in fields]
        header += [f"element face {len(self.faces)}", "property list uchar uint vertex_indices", "end_header", ""]
        return write_bytes(path, "\n".join(header).encode() + vert.tobytes() + face.tobytes())


def read_mesh(path) -> Mesh:
    """Any mesh Open3D reads (PLY, OBJ, OFF, STL, glTF), validated."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: mesh file not found")
    m = o3d.io.read_triangle_mesh(str(path))
    if len(m.triangles) == 0:
        raise CaptureError(f"{path}: no triangles (unreadable, corrupt or not a triangle mesh)")
    verts = np.asarray(m.vertices, dtype=np.float64)
    if not np.all(np.isfinite(verts)):
        raise CaptureError(f"{path}: vertices contain NaN or infinite coordinates")
    normals = np.asarray(m.vertex_normals, dtype=np.float64) if m.has_vertex_normals() else None
    colors = (np.asarray(m.vertex_colors) * 255 + 0.5).astype(np.uint8) if m.has_vertex_colors() else None
    return Mesh(verts, np.asarray(m.triangles), normals, colors)


def surface_samples(mesh: Mesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random points (count, 3) on the mesh and their face normals."""
    rng = np.random.default_rng(seed)
    v = mesh.vertices[mesh.faces]
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    area = np.linalg.norm(cross, axis=1)
    face = rng.choice(len(area), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], -1)
    points = np.einsum("nk,nkd->nd", bary, v[face])
    return points, cross[face] / np.maximum(area[face, None], 1e-300)


def grid_nodes(origin: np.ndarray, spacing: float, shape) -> np.ndarray:
    """(Z*Y*X, 3) float32 world positions of a grid's nodes, x varying fastest; shape is (X, Y, Z)."""
    axes = [origin[k] + spacing * np.arange(shape[k]) for k in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], -1).astype(np.float32)


def clipped_signed_distance(mesh: Mesh, origin: np.ndarray, spacing: float, shape, clip: float,
                            coarse: int = 4, signed: bool = True) -> np.ndarray:
    """Signed distance to the closed `mesh` (negative inside) at a grid's nodes, clipped to
    [-clip, clip]: (Z, Y, X) float32 for shape (X, Y, Z). Exact where it is not clipped, at a fraction
    of the cost: it is measured on a grid `coarse` times sparser first, and a node whose nearest coarse
    node is farther than clip plus their distance from the surface takes that node's sign times clip
    (a distance is 1-Lipschitz, so the surface cannot come between them). `signed` off: the unsigned
    distance, which any mesh has (open or self-intersecting ones too)."""
    scene = mesh.raycasting_scene()
    distance = scene.compute_signed_distance if signed else scene.compute_distance
    nx, ny, nz = (int(n) for n in shape)
    coarse_shape = [int(np.ceil((n - 1) / coarse)) + 1 for n in (nx, ny, nz)]
    far_values = distance(grid_nodes(origin, spacing * coarse, coarse_shape)).numpy()
    far_values = far_values.reshape(coarse_shape[2], coarse_shape[1], coarse_shape[0])
    nearest = [np.rint(np.arange(n) / coarse).astype(np.int64) for n in (nz, ny, nx)]
    at_nearest = far_values[np.ix_(*nearest)]
    reach = coarse / 2 * np.sqrt(3) * spacing  # farthest a node lies from its nearest coarse node
    far = np.abs(at_nearest) - reach > clip
    field = np.where(far, np.sign(at_nearest) * clip, 0.0).astype(np.float32)
    iz, iy, ix = np.nonzero(~far)
    near = (np.asarray(origin) + spacing * np.stack([ix, iy, iz], -1)).astype(np.float32)
    field[~far] = np.clip(distance(near).numpy(), -clip, clip)
    return field


def to_open3d(mesh: Mesh):
    """The mesh as an Open3D TriangleMesh (geometry only)."""
    import open3d as o3d

    # int32 indices: pybind converts an int64 array element by element, 30x slower
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.ascontiguousarray(mesh.vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.ascontiguousarray(mesh.faces, np.int32)))


def surface_error(proxy: Mesh, source_points: np.ndarray, source: Mesh, diagonal: float) -> dict:
    """Distances between proxy and source surfaces as fractions of the bbox diagonal."""
    to_proxy = proxy.raycasting_scene().compute_distance(source_points.astype(np.float32)).numpy()
    proxy_points, _ = surface_samples(proxy, len(source_points) // 2, seed=1)
    to_source = source.raycasting_scene().compute_distance(proxy_points.astype(np.float32)).numpy()
    return {"source_to_proxy_mean": float(to_proxy.mean() / diagonal),
            "source_to_proxy_max": float(to_proxy.max() / diagonal),
            "proxy_to_source_mean": float(to_source.mean() / diagonal),
            "chamfer": float((to_proxy.mean() + to_source.mean()) / 2 / diagonal)}


def outward(mesh: Mesh) -> Mesh:
    """The mesh with faces wound so that the signed volume is positive (normals point out)."""
    v = mesh.vertices[mesh.faces]
    if np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() < 0:
        return Mesh(mesh.vertices, mesh.faces[:, ::-1]).with_normals()
    return mesh


def simplify_lods(source: Mesh, faces: tuple[int, ...]) -> list[Mesh]:
    """Quadric decimation, largest LOD from the source, each smaller one from the previous LOD."""
    lods, current = [], to_open3d(outward(source))
    for n in sorted(faces, reverse=True):
        current = current.simplify_quadric_decimation(target_number_of_triangles=int(n))
        lods.append(outward(Mesh(np.asarray(current.vertices), np.asarray(current.triangles)).with_normals()))
    return lods[::-1]
