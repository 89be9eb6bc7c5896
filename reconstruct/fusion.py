"""Fusion and meshing stage: the reference depth maps (work/depth, inside their masks) integrated into
a TSDF (Open3D's tensor VoxelBlockGrid; Curless & Levoy 1996) with the undistorted images' colours,
marching cubes, then only the object kept: connected components smaller than a fraction of the
largest (floaters) are dropped. The result is the textured `mesh` baseline, not the proxy.

TSDF needs no normals, adds no surface where no view saw one, and its voxel size bounds the
error; `bench reconstruct` measures its voxel count against the GT mesh. COLMAP's stereo fusion +
Poisson meshing (which needs COLMAP's own MVS workspace layout) has not been measured against it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from capture import CaptureError, depth_points, read_capture
from capture.mesh import Mesh


@dataclass
class FusionOptions:
    voxels: int = 384            # voxels along the diagonal of the depth points' bounding box
    truncation: float = 4.0      # TSDF truncation distance, in voxels
    keep_component: float = 0.05 # drop components with fewer triangles than this fraction of the largest
    min_weight: float = 1.0      # voxels seen by fewer depth maps than this carry no surface

    def __post_init__(self):
        if self.voxels < 16:
            raise ValueError(f"voxels must be at least 16, got {self.voxels}")
        if self.truncation <= 1:
            raise ValueError(f"truncation must exceed 1 voxel, got {self.truncation}")


def _views(work: Path, names: list[str]):
    """(view, its depth inside its mask) per name, from the WORK folder's capture model: depth off
    the object (background, window bleed) is not fused."""
    capture = read_capture(work)
    for name in names:
        view = capture[name]
        yield view, np.where(view.mask, view.depth, 0).astype(np.float32) if view.has("mask") else view.depth


def robust_extent(work: Path, names: list[str], percentile: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of the depth maps' points, percentile-trimmed per axis (outliers do not set the voxel size)."""
    chunks = []
    for view, depth in _views(work, names):
        v, u = np.nonzero(depth > 0)
        if len(v) == 0:
            continue
        pick = np.random.default_rng(0).choice(len(v), size=min(len(v), 20_000), replace=False)
        chunks.append(depth_points(view.camera, view.pose, depth, (v[pick], u[pick])))
    if not chunks:
        raise CaptureError(f"{work / 'depth'}: every depth map is empty; nothing to fuse")
    points = np.concatenate(chunks)
    return np.percentile(points, percentile, axis=0), np.percentile(points, 100 - percentile, axis=0)


def fuse(work, names: list[str], options: FusionOptions | None = None, progress: bool = True) -> tuple[Mesh, dict]:
    """Integrate work/depth/<stem>.npy of `names` (cameras from work/sparse, colours from work/images)
    into the object's mesh."""
    import open3d as o3d
    import open3d.core as o3c

    options = options or FusionOptions()
    work = Path(work)
    lo, hi = robust_extent(work, names)
    diagonal = float(np.linalg.norm(hi - lo))
    voxel = diagonal / options.voxels
    # the tensor VoxelBlockGrid: the legacy ScalableTSDFVolume of Open3D 0.20 extracts nothing here
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=voxel, block_resolution=8, block_count=100_000,
        device=o3c.Device("CPU:0"))
    for view, depth in tqdm(list(_views(work, names)), desc="fusion", unit="view", disable=not progress):
        if not (depth > 0).any():
            continue
        K = view.camera.K.copy()
        K[:2, 2] -= 0.5  # Open3D's pixel centres are integers; COLMAP's (ours) are at +0.5
        intrinsic = o3c.Tensor(K)
        extrinsic = o3c.Tensor(np.vstack([np.hstack([view.pose.R, view.pose.t[:, None]]), [0, 0, 0, 1]]))
        color = view.image[..., :3].astype(np.float32) / 255
        depth_image = o3d.t.geometry.Image(np.ascontiguousarray(depth, np.float32))
        depth_max = float(depth.max()) * 1.01
        blocks = grid.compute_unique_block_coordinates(depth_image, intrinsic, extrinsic, 1.0, depth_max,
                                                       options.truncation)
        grid.integrate(blocks, depth_image, o3d.t.geometry.Image(np.ascontiguousarray(color)), intrinsic, intrinsic,
                       extrinsic, 1.0, depth_max, options.truncation)
    mesh = grid.extract_triangle_mesh(weight_threshold=options.min_weight).to_legacy()
    if len(mesh.triangles) == 0:
        raise CaptureError(f"{work / 'depth'}: the depth maps fused into an empty surface")
    clusters, counts, _ = mesh.cluster_connected_triangles()
    clusters, counts = np.asarray(clusters), np.asarray(counts)
    keep = counts >= options.keep_component * counts.max()
    mesh.remove_triangles_by_mask(~keep[clusters])
    mesh.remove_unreferenced_vertices()
    colors = (np.asarray(mesh.vertex_colors) * 255 + 0.5).astype(np.uint8) if mesh.has_vertex_colors() else None
    result = Mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), colors=colors).with_normals()
    return result, {"voxel": voxel, "extent_diagonal": diagonal, "components": int(len(counts)),
                    "components_kept": int(keep.sum()), "triangles": int(len(result.faces)),
                    "options": asdict(options)}


def fusion_stage(work, names: list[str], options: FusionOptions | None = None, progress: bool = True) -> dict:
    """Stage entry: the fused, vertex-coloured mesh of `names`' reference depth into work/mesh/dense.ply
    (the textured `mesh` baseline); returns its statistics."""
    mesh, stats = fuse(work, names, options, progress)
    mesh.write_ply(Path(work) / "mesh" / "dense.ply")
    return stats
