"""Relighting and self-shadowing of a rendered impostor (deferred: one pass shared by every method).

Lambert from the blended reference normal maps; shadows from a shadow map of the *reconstructed*
relief (thesis §4.3.3.1): the impostor rendered from the light, compared per pixel (Williams 1978).
"""
from __future__ import annotations

import numpy as np

from capture import Camera, Pose, depth_to_points, project_points

from .bundle import Bundle
from .methods import RenderResult

_LIGHT_DISTANCE = 20.0  # in bounding radii: far enough that the light camera is nearly orthographic


def light_direction(light) -> np.ndarray:
    d = np.asarray(light, dtype=np.float64)
    return d / np.linalg.norm(d)


def mesh_shading(shading: dict | None) -> tuple[np.ndarray, float] | None:
    """(unit light direction, ambient) with which the `mesh` baseline shades its vertex albedo, or None:
    for an unlit capture, and for photographs, whose vertex colours already hold their lighting."""
    if not shading or not shading.get("lit", False) or "light_direction" not in shading:
        return None
    return light_direction(shading["light_direction"]), float(shading["ambient"])


def light_view(bundle: Bundle, light, size: int) -> tuple[Camera, Pose]:
    """A narrow pinhole far along the light direction, framing the bounding sphere."""
    d = _LIGHT_DISTANCE * bundle.radius
    pose = Pose.look_at(bundle.center + light_direction(light) * d, bundle.center)
    half = np.arcsin(min(1.05 * bundle.radius / d, 0.99))
    f = size / 2 / np.tan(half)
    return Camera.pinhole(f, f, size / 2, size / 2, size, size), pose


def in_shadow(points: np.ndarray, shadow_depth: np.ndarray, light_camera: Camera, light_pose: Pose,
              bias: float) -> np.ndarray:
    """(N,) True where the light's depth map has something nearer the light than the point (+ bias)."""
    uv, z = project_points(light_camera, light_pose, points)
    col = np.floor(np.nan_to_num(uv[:, 0], nan=-1)).astype(np.int64)
    row = np.floor(np.nan_to_num(uv[:, 1], nan=-1)).astype(np.int64)
    inside = (col >= 0) & (row >= 0) & (col < light_camera.width) & (row < light_camera.height)
    d = np.zeros(len(points))
    d[inside] = shadow_depth[row[inside], col[inside]]
    return inside & (d > 0) & (z > d + bias)


def relight(result: RenderResult, camera: Camera, pose: Pose, light, ambient: float,
            shadow: tuple[np.ndarray, Camera, Pose, float] | None) -> RenderResult:
    """Shade `result` (its color is albedo) in place; `shadow` = (light depth map, camera, pose, bias)."""
    m = result.mask
    n = result.normals[m].astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    X = depth_to_points(camera, pose, result.depth)[m]
    n *= np.where(np.einsum("nd,nd->n", n, pose.center - X) < 0, -1.0, 1.0)[:, None]  # face the viewer
    lambert = np.maximum(n @ light_direction(light), 0.0)
    shadowed = np.zeros(len(X), dtype=bool)
    if shadow is not None:
        shadowed = in_shadow(X, *shadow)
    shade = ambient + (1 - ambient) * lambert * ~shadowed
    result.color[m] = (result.color[m] * shade[:, None]).astype(np.float32)
    result.shadow = np.zeros(m.shape, dtype=bool)
    result.shadow[m] = shadowed
    return result
