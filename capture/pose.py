"""Rigid poses in COLMAP's `cam_from_world` convention: x_cam = R @ x_world + t."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_ORTHONORMAL_TOLERANCE = 1e-6


@dataclass(frozen=True)
class Pose:
    """cam_from_world rigid transform, float64. Camera center C = -R^T t."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self):
        R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise ValueError("pose has non-finite entries")
        err = np.abs(R @ R.T - np.eye(3)).max()
        if err > _ORTHONORMAL_TOLERANCE or np.linalg.det(R) < 0:
            raise ValueError(f"pose rotation is not a proper rotation (|RR^T - I| = {err:.2e})")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @classmethod
    def identity(cls) -> "Pose":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_quaternion(cls, qvec_wxyz, t) -> "Pose":
        """From COLMAP's (QW, QX, QY, QZ) and translation; the quaternion is normalized."""
        return cls(quaternion_to_rotation(qvec_wxyz), t)

    @classmethod
    def look_at(cls, center, target, up=(0.0, 0.0, 1.0)) -> "Pose":
        """Camera at `center` looking at `target`, image 'up' as close to `up` as possible.

        Falls back to another up vector when the view axis is (anti)parallel to `up`.
        """
        center = np.asarray(center, dtype=np.float64)
        z = np.asarray(target, dtype=np.float64) - center
        norm = np.linalg.norm(z)
        if norm < 1e-12:
            raise ValueError("look_at: camera center coincides with target")
        z /= norm
        up = np.asarray(up, dtype=np.float64)
        up = up / np.linalg.norm(up)
        if abs(z @ up) > 1 - 1e-6:
            up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(z, up)  # right-handed x right, y down, z forward: y ends up opposite to `up`
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in world coordinates
        return cls(R, -R @ center)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def axis(self) -> np.ndarray:
        """Viewing direction (camera +z) in world coordinates."""
        return self.R[2].copy()

    @property
    def quaternion(self) -> np.ndarray:
        """COLMAP (QW, QX, QY, QZ) with QW >= 0."""
        return rotation_to_quaternion(self.R)

    @property
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous cam_from_world."""
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = self.R, self.t
        return M

    def inverse(self) -> "Pose":
        return Pose(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: "Pose") -> "Pose":
        """Composition: (a @ b) applies b first."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform world points (..., 3) into camera space."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t


def quaternion_to_rotation(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has no direction")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotation_to_quaternion(R) -> np.ndarray:
    """Rotation matrix -> unit (w, x, y, z), w >= 0 (Shepperd's method, stable for all angles)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    i = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if i == 0:
        s = 2 * np.sqrt(1 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif i == 1:
        s = 2 * np.sqrt(1 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif i == 2:
        s = 2 * np.sqrt(1 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2 * np.sqrt(1 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def nearest_rotation(M) -> tuple[np.ndarray, float]:
    """The proper rotation nearest to the 3x3 matrix M in the Frobenius norm (U V^T of its SVD, the
    last axis flipped if that is a reflection) and how far M was from orthonormal (max |M M^T - I|):
    calibration files print rotations to a few digits (Middlebury's dino: 1.5e-6)."""
    M = np.asarray(M, dtype=np.float64).reshape(3, 3)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt, float(np.abs(M @ M.T - np.eye(3)).max())


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a^T R_b in degrees, accurate for tiny angles (uses the quaternion)."""
    q = rotation_to_quaternion(np.asarray(R_a).T @ np.asarray(R_b))
    return float(np.degrees(2 * np.arctan2(np.linalg.norm(q[1:]), abs(q[0]))))
