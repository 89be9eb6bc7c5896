"""Camera intrinsics in COLMAP's conventions, with vectorized projection.

Pixel coordinates put the image origin at the top-left *corner*: the first
pixel's center is (0.5, 0.5). Camera space: x right, y down, z forward.
All geometry is float64.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .files import MAX_IMAGE_PIXELS

# COLMAP model name -> parameter names, in COLMAP's order.
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    # OpenCV's rational model (calibrateCamera's k3, and k4..k6 with CALIB_RATIONAL_MODEL)
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}

_UNDISTORT_ITERATIONS = 50
_UNDISTORT_TOLERANCE = 1e-14  # in normalized image coordinates


@dataclass(frozen=True)
class Camera:
    """A COLMAP camera: model name, image size in pixels and parameter vector."""

    model: str
    width: int
    height: int
    params: np.ndarray

    def __post_init__(self):
        if self.model not in CAMERA_MODELS:
            raise ValueError(
                f"camera model {self.model!r} is not supported (supported: {', '.join(CAMERA_MODELS)})")
        params = np.asarray(self.params, dtype=np.float64).reshape(-1)
        expected = CAMERA_MODELS[self.model]
        if params.size != len(expected):
            raise ValueError(f"camera model {self.model} takes {len(expected)} params "
                             f"({' '.join(expected)}), got {params.size}")
        if not np.all(np.isfinite(params)):
            raise ValueError(f"camera params must be finite, got {params.tolist()}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if int(self.width) * int(self.height) > MAX_IMAGE_PIXELS:
            raise ValueError(f"camera size {self.width}x{self.height} exceeds the {MAX_IMAGE_PIXELS} pixel limit")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "params", params)
        if min(self.focal) <= 0:
            raise ValueError(f"camera focal length must be positive, got {self.focal}")

    @classmethod
    def pinhole(cls, fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> "Camera":
        return cls("PINHOLE", width, height, np.array([fx, fy, cx, cy], dtype=np.float64))

    @classmethod
    def from_fov(cls, width: int, height: int, fov_x_deg: float) -> "Camera":
        """Pinhole camera with square pixels, centered principal point, horizontal FOV."""
        f = 0.5 * width / np.tan(np.radians(fov_x_deg) / 2)
        return cls.pinhole(f, f, width / 2, height / 2, width, height)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    @property
    def focal(self) -> tuple[float, float]:
        p = self.params
        return (p[0], p[0]) if CAMERA_MODELS[self.model][0] == "f" else (p[0], p[1])

    @property
    def principal_point(self) -> tuple[float, float]:
        i = CAMERA_MODELS[self.model].index("cx")
        return self.params[i], self.params[i + 1]

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix (float64)."""
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def distortion(self) -> dict[str, float]:
        """Distortion coefficients by name (empty for pinhole models)."""
        names = CAMERA_MODELS[self.model]
        return {n: float(v) for n, v in zip(names, self.params) if n[0] in "kp"}

    @property
    def is_pinhole(self) -> bool:
        return not any(self.distortion.values())

    def to_pinhole(self) -> "Camera":
        """The same K without distortion (what undistorted images use)."""
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return Camera.pinhole(fx, fy, cx, cy, self.width, self.height)

    def scaled(self, factor: float) -> "Camera":
        """The camera of the image resized by `factor` (exact in the corner convention)."""
        w, h = round(self.width * factor), round(self.height * factor)
        sx, sy = w / self.width, h / self.height
        p = self.params.copy()
        names = CAMERA_MODELS[self.model]
        for i, n in enumerate(names):
            if n in ("f", "fx", "cx"):
                p[i] *= sx
            elif n in ("fy", "cy"):
                p[i] *= sy
        if names[0] == "f" and not np.isclose(sx, sy, rtol=1e-12):
            raise ValueError(f"{self.model} has one focal length; scaling {self.size} by {factor} is anisotropic")
        return Camera(self.model, w, h, p)

    # --- distortion in normalized coordinates (x/z, y/z) ---

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalized coordinates (..., 2) -> distorted, as COLMAP does."""
        xy = np.asarray(xy, dtype=np.float64)
        d = self.distortion
        if not d:
            return xy.copy()
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        k = lambda name: d.get(name, 0.0)
        radial = ((1.0 + (k("k") + k("k1")) * r2 + k("k2") * r2 * r2 + k("k3") * r2 ** 3)
                  / (1.0 + k("k4") * r2 + k("k5") * r2 * r2 + k("k6") * r2 ** 3))
        p1, p2 = d.get("p1", 0.0), d.get("p2", 0.0)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
        return np.stack([xd, yd], axis=-1)

    def undistort(self, xy_distorted: np.ndarray) -> np.ndarray:
        """Inverse of `distort` by Newton's method (numerical Jacobian), vectorized."""
        xd = np.asarray(xy_distorted, dtype=np.float64)
        if not self.distortion:
            return xd.copy()
        xu = xd.copy()
        h = 1e-7
        for _ in range(_UNDISTORT_ITERATIONS):
            f = self.distort(xu) - xd
            if np.max(np.abs(f), initial=0.0) < _UNDISTORT_TOLERANCE:
                break
            jx = (self.distort(xu + [h, 0.0]) - self.distort(xu - [h, 0.0])) / (2 * h)
            jy = (self.distort(xu + [0.0, h]) - self.distort(xu - [0.0, h])) / (2 * h)
            a, c = jx[..., 0], jx[..., 1]  # d(xd, yd)/dx
            b, d = jy[..., 0], jy[..., 1]  # d(xd, yd)/dy
            det = a * d - b * c
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            dx = (d * f[..., 0] - b * f[..., 1]) / det
            dy = (-c * f[..., 0] + a * f[..., 1]) / det
            xu = xu - np.stack([dx, dy], axis=-1)
        return xu

    # --- projection ---

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-space points (..., 3) -> pixel coordinates (..., 2) and z (...).

        Points with z <= 0 get NaN pixel coordinates.
        """
        X = np.asarray(points_cam, dtype=np.float64)
        z = X[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = X[..., :2] / np.where(z > 0, z, np.nan)[..., None]
        xy = self.distort(xy)
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        uv = np.stack([fx * xy[..., 0] + cx, fy * xy[..., 1] + cy], axis=-1)
        return uv, z

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) -> camera-space rays (..., 3) with z = 1."""
        uv = np.asarray(uv, dtype=np.float64)
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        xy = self.undistort(np.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy], axis=-1))
        return np.concatenate([xy, np.ones_like(xy[..., :1])], axis=-1)

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) and z-depth (...) -> camera-space points (..., 3)."""
        return self.pixel_rays(uv) * np.asarray(depth, dtype=np.float64)[..., None]

    def pixel_centers(self) -> np.ndarray:
        """(H, W, 2) pixel-center coordinates (u, v) = (col + 0.5, row + 0.5)."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        return np.stack([u, v], axis=-1)
