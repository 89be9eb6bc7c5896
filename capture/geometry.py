"""Vectorized multi-view geometry on depth maps, and the one K -> OpenGL conversion.

Shapes: images are (H, W[, C]); pixel coordinates (..., 2) as (u, v) in the
corner convention; depth is camera-space z with 0 = invalid.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .camera import Camera
from .pose import Pose


def gl_projection(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """4x4 projection taking OpenCV camera space (x right, y down, +z forward) to GL clip space.

    The y flip: NDC y = 2 v / H - 1 grows with the image row, so GL's first framebuffer
    row (what `fbo.read` returns first) is the image's top row; no flip on read-back.
    Pixel (u, v) in the corner convention lands on window coordinate (u, v), so GL's
    sample at the pixel center (col + 0.5, row + 0.5) is COLMAP's pixel center too.
    Depth maps z in [near, far] to NDC [-1, 1]. The flip reverses triangle winding:
    render with culling off or glFrontFace(GL_CW).
    """
    if not (0 < near < far):
        raise ValueError(f"gl_projection needs 0 < near < far, got near={near}, far={far}")
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    return np.array([
        [2 * fx / width, 2 * skew / width, 2 * cx / width - 1, 0.0],
        [0.0, 2 * fy / height, 2 * cy / height - 1, 0.0],
        [0.0, 0.0, (far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, 1.0, 0.0],
    ])


def depth_to_points(camera: Camera, pose: Pose, depth: np.ndarray) -> np.ndarray:
    """(H, W) z-depth -> (H, W, 3) world points; invalid pixels (depth <= 0) are NaN."""
    depth = np.asarray(depth, dtype=np.float64)
    _check_image_shape(camera, depth, "depth")
    X_cam = camera.unproject(camera.pixel_centers(), depth)
    X = (X_cam - pose.t) @ pose.R  # R^T (x - t), row-vector form
    X[~(depth > 0)] = np.nan
    return X


def depth_points(camera: Camera, pose: Pose, depth: np.ndarray,
                 pixels: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """World points (N, 3) float64 of valid depth pixels: the (H, W) z-depth's pixels at `pixels`, a
    (rows, cols) pair of N integer indices (a caller's subsample), or, when None, of every pixel with
    depth > 0 in row-major order (np.nonzero's). Each point lies on the ray through its pixel's centre
    (col + 0.5, row + 0.5). Unlike depth_to_points, no (H, W, 3) grid: only the valid pixels' points."""
    rows, cols = np.nonzero(np.asarray(depth) > 0) if pixels is None else pixels
    z = np.asarray(depth)[rows, cols].astype(np.float64)
    if not np.all(z > 0):
        raise ValueError(f"depth_points: {int(np.sum(~(z > 0)))} of the {len(z)} pixels asked for have no depth")
    return pose.inverse().apply(camera.unproject(np.stack([cols + 0.5, rows + 0.5], -1), z))


def project_points(camera: Camera, pose: Pose, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (..., 3) -> pixel coordinates (..., 2) and camera z (...)."""
    return camera.project(pose.apply(points_world))


def reproject_depth(camera_a: Camera, pose_a: Pose, depth_a: np.ndarray,
                    camera_b: Camera, pose_b: Pose) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel of view a, through its depth, into view b: (H, W, 2) uv_b and (H, W) z_b."""
    return project_points(camera_b, pose_b, depth_to_points(camera_a, pose_a, depth_a))


class BilinearTaps(NamedTuple):
    """The 2x2 texel lattice cell under pixel coordinates uv (N, 2): top-left texel (x0, y0), the
    fractions (fx, fy) towards the next, and whether the whole cell lies in the image. Texel centres
    sit at half-integers, as GL's texelFetch lattice does (the shaders' Taps)."""

    x0: np.ndarray
    y0: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    inside: np.ndarray


def bilinear_taps(uv: np.ndarray, width: int, height: int) -> BilinearTaps:
    x, y = uv[..., 0] - 0.5, uv[..., 1] - 0.5
    finite = np.isfinite(x) & np.isfinite(y)
    x0 = np.floor(np.where(finite, x, -10)).astype(np.int64)
    y0 = np.floor(np.where(finite, y, -10)).astype(np.int64)
    inside = finite & (x0 >= 0) & (y0 >= 0) & (x0 + 1 < width) & (y0 + 1 < height)
    x0, y0 = np.clip(x0, 0, width - 2), np.clip(y0, 0, height - 2)
    return BilinearTaps(x0, y0, x - x0, y - y0, inside)


def gather_bilinear(image: np.ndarray, taps: BilinearTaps) -> np.ndarray:
    """The bilinear blend of an (H, W[, C]) image's four texels at `taps` (no validity test)."""
    x0, y0, fx, fy, _ = taps
    if image.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    return ((image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx) * (1 - fy)
            + (image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx) * fy)


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear sample of an (H, W[, C]) image at pixel coordinates uv (..., 2).

    Outside the pixel-center lattice or next to an invalid (0 or NaN) sample the result is NaN,
    so depth discontinuities never blend (the §4.2.4.2 lookup with validity).
    """
    img = np.asarray(image, dtype=np.float64)
    taps = bilinear_taps(uv, img.shape[1], img.shape[0])
    x0, y0 = taps.x0, taps.y0
    corners = np.stack([img[y0, x0], img[y0, x0 + 1], img[y0 + 1, x0], img[y0 + 1, x0 + 1]])
    out = gather_bilinear(img, taps)
    bad = ~taps.inside
    if img.ndim == 3:
        bad |= np.any(~np.isfinite(corners) | np.all(corners == 0, axis=-1, keepdims=True), axis=(0, -1))
    else:
        bad |= np.any(~np.isfinite(corners) | (corners == 0), axis=0)
    out[bad] = np.nan
    return out


class PixelRays:
    """World rays through a camera's pixel centres (row-major), with z = 1 in camera space so that a
    ray's t is camera z; cast against a Mesh (Open3D, float32, hits taken on in float64). Sampling at
    the pixel centres is where GL's rasterizer samples."""

    def __init__(self, camera: Camera, pose: Pose):
        self.camera, self.pose = camera, pose
        self.origin = pose.center
        self.dirs = (camera.pixel_rays(camera.pixel_centers()) @ pose.R).reshape(-1, 3)

    def cast(self, mesh, layers: bool = False):
        """First hits (t, primitive ids, barycentric uv) per ray, inf where none; or with `layers`,
        every intersection: (ray_splits, t, primitive ids)."""
        scene = mesh.raycasting_scene()
        rays = np.hstack([np.broadcast_to(self.origin, self.dirs.shape), self.dirs]).astype(np.float32)
        if not layers:
            hit = scene.cast_rays(rays)
            return hit["t_hit"].numpy().astype(np.float64), hit["primitive_ids"].numpy(), \
                hit["primitive_uvs"].numpy().astype(np.float64)
        lx = scene.list_intersections(rays)
        return lx["ray_splits"].numpy(), lx["t_hit"].numpy().astype(np.float64), lx["primitive_ids"].numpy()


def normals_from_depth(camera: Camera, pose: Pose, depth: np.ndarray,
                       max_relative_step: float = 0.02) -> np.ndarray:
    """World-space unit normals (H, W, 3) from central differences of back-projected depth.

    Pixels whose neighbours are invalid, or differ in depth by more than
    `max_relative_step` (a discontinuity), get the 0-vector. Normals face the camera.
    """
    X = depth_to_points(camera, pose, depth)
    d = np.asarray(depth, dtype=np.float64)
    n = np.zeros_like(X)
    du = X[1:-1, 2:] - X[1:-1, :-2]
    dv = X[2:, 1:-1] - X[:-2, 1:-1]
    c = np.cross(du, dv)
    center = d[1:-1, 1:-1]
    neighbours = np.stack([d[1:-1, 2:], d[1:-1, :-2], d[2:, 1:-1], d[:-2, 1:-1]])
    with np.errstate(invalid="ignore", divide="ignore"):
        smooth = np.all(np.abs(neighbours - center) <= max_relative_step * center, axis=0) & (center > 0)
        length = np.linalg.norm(c, axis=-1, keepdims=True)
        c = np.where(smooth[..., None] & (length > 0), c / length, 0.0)
    to_camera = pose.center - X[1:-1, 1:-1]
    flip = np.einsum("...i,...i->...", c, to_camera) < 0
    c[flip] *= -1
    n[1:-1, 1:-1] = np.nan_to_num(c)
    return n


def _check_image_shape(camera: Camera, array: np.ndarray, what: str) -> None:
    if array.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"{what} has shape {array.shape[:2]}, camera is {camera.height}x{camera.width} (HxW)")


def reprojection_residuals(camera_a: Camera, pose_a: Pose, depth_a: np.ndarray,
                           camera_b: Camera, pose_b: Pose, depth_b: np.ndarray,
                           planar_tolerance: float | None = None) -> np.ndarray:
    """Relative depth residuals |z_ab - z_b| / z_b for pixels of view a that land on valid depth in b.

    z_ab is a pixel's depth-derived point seen from b; z_b is b's depth there, interpolated as
    inverse depth (bilinear in 1/z is exact on planes). Pixels hidden in b give large residuals,
    so summarize with the median or a quantile. With `planar_tolerance`, keep only points whose
    2x2 neighbourhood in b is planar to that relative tolerance (1/z affine: c00 + c11 = c10 + c01),
    where the interpolation itself is exact and the residual measures the two depth maps alone.
    """
    uv, z_ab = reproject_depth(camera_a, pose_a, depth_a, camera_b, pose_b)
    depth_b = np.asarray(depth_b, np.float64)
    with np.errstate(divide="ignore"):
        inv_b = np.where(depth_b > 0, 1.0 / depth_b, 0.0)
    z_b = 1.0 / sample_bilinear(inv_b, uv)
    ok = np.isfinite(z_b) & (z_ab > 0)
    if planar_tolerance is not None:
        x0 = np.floor(np.where(ok, uv[..., 0] - 0.5, 0)).astype(np.int64)
        y0 = np.floor(np.where(ok, uv[..., 1] - 0.5, 0)).astype(np.int64)
        twist = inv_b[y0, x0] + inv_b[y0 + 1, x0 + 1] - inv_b[y0, x0 + 1] - inv_b[y0 + 1, x0]
        ok &= np.abs(twist) <= planar_tolerance * inv_b[y0, x0]
    return np.abs(z_ab[ok] - z_b[ok]) / z_b[ok]
