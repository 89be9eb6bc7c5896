"""The viewer's camera: an orbit around the object, and camera paths (keyframes played at constant
speed). Geometry in float64, poses in COLMAP's cam_from_world convention like everywhere else."""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from capture import Camera, CaptureError, Pose
from capture.files import write_json
from capture.pose import quaternion_to_rotation, rotation_to_quaternion

PITCH_LIMIT = np.radians(89.0)
PATH_FORMAT = "photoimpostor camera path"


def world_up(poses: list[Pose]) -> np.ndarray:
    """The capture's up: the mean of its cameras' image-up axes (-y), which holds for synthetic
    captures (+z up) and for photographs whatever frame SfM chose."""
    up = -np.mean([p.R[1] for p in poses], axis=0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Orbit:
    """A camera on a sphere around `target`: yaw about `up`, pitch above the horizon, `distance`.
    `forward` fixes yaw 0 (a horizontal direction)."""

    target: np.ndarray
    distance: float
    yaw: float
    pitch: float
    up: np.ndarray
    forward: np.ndarray

    @classmethod
    def around(cls, center, radius: float, up, camera: Camera, direction=None) -> "Orbit":
        """Framing a sphere of `radius` at `center` in `camera`, seen from `direction` (world, from
        the centre towards the camera; default: 30 degrees above the horizon)."""
        up = np.asarray(up, float) / np.linalg.norm(up)
        seed = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        forward = seed - (seed @ up) * up
        forward /= np.linalg.norm(forward)
        half = np.arctan(0.5 * min(camera.width / camera.focal[0], camera.height / camera.focal[1]))
        orbit = cls(np.asarray(center, float), 1.1 * radius / np.sin(half), 0.0, np.radians(30.0), up, forward)
        return orbit.looking_from(direction) if direction is not None else orbit

    def looking_from(self, direction) -> "Orbit":
        """The same orbit, its camera in `direction` from the target."""
        d = np.asarray(direction, float)
        d = d / np.linalg.norm(d)
        side = np.cross(self.up, self.forward)
        pitch = float(np.clip(np.arcsin(np.clip(d @ self.up, -1, 1)), -PITCH_LIMIT, PITCH_LIMIT))
        yaw = float(np.arctan2(d @ side, d @ self.forward))
        return replace(self, yaw=yaw, pitch=pitch)

    @property
    def direction(self) -> np.ndarray:
        side = np.cross(self.up, self.forward)
        horizontal = np.cos(self.yaw) * self.forward + np.sin(self.yaw) * side
        return np.cos(self.pitch) * horizontal + np.sin(self.pitch) * self.up

    @property
    def pose(self) -> Pose:
        return Pose.look_at(self.target + self.distance * self.direction, self.target, self.up)

    def rotated(self, d_yaw: float, d_pitch: float) -> "Orbit":
        return replace(self, yaw=self.yaw + d_yaw,
                       pitch=float(np.clip(self.pitch + d_pitch, -PITCH_LIMIT, PITCH_LIMIT)))

    def panned(self, dx: float, dy: float) -> "Orbit":
        """Move the target in the image plane by (dx, dy) distances (fractions of `distance`)."""
        R = self.pose.R
        return replace(self, target=self.target + self.distance * (dx * R[0] + dy * R[1]))

    def zoomed(self, factor: float) -> "Orbit":
        return replace(self, distance=self.distance * factor)


@dataclass(frozen=True)
class Keyframe:
    center: np.ndarray      # camera centre, world
    rotation: np.ndarray    # cam_from_world quaternion (w, x, y, z)

    @classmethod
    def of(cls, pose: Pose) -> "Keyframe":
        return cls(pose.center.copy(), rotation_to_quaternion(pose.R))

    @property
    def pose(self) -> Pose:
        R = quaternion_to_rotation(self.rotation)
        return Pose(R, -R @ self.center)


def _slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    if q0 @ q1 < 0:
        q1 = -q1
    dot = float(np.clip(q0 @ q1, -1.0, 1.0))
    if dot > 1 - 1e-9:
        q = q0 + s * (q1 - q0)
    else:
        a = np.arccos(dot)
        q = (np.sin((1 - s) * a) * q0 + np.sin(s * a) * q1) / np.sin(a)
    return q / np.linalg.norm(q)


def _catmull_rom(p0, p1, p2, p3, s: float) -> np.ndarray:
    """Centripetal-free uniform Catmull-Rom between p1 and p2 (C1, passes through the keys)."""
    s2, s3 = s * s, s * s * s
    return 0.5 * (2 * p1 + (p2 - p0) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s2 + (3 * p1 - p0 - 3 * p2 + p3) * s3)


@dataclass(frozen=True)
class CameraPath:
    """Keyframes played through smoothly: Catmull-Rom on the camera centres, slerp on the rotations,
    re-timed by arc length so the camera moves at constant speed; `closed` loops back to the first."""

    keyframes: tuple[Keyframe, ...]
    closed: bool = False

    def __post_init__(self):
        if len(self.keyframes) < 2:
            raise ValueError(f"a camera path needs at least 2 keyframes, got {len(self.keyframes)}")

    @property
    def segments(self) -> int:
        return len(self.keyframes) if self.closed else len(self.keyframes) - 1

    def _at_segment(self, i: int, s: float) -> Pose:
        keys, n = self.keyframes, len(self.keyframes)

        def key(j):
            return keys[j % n] if self.closed else keys[min(max(j, 0), n - 1)]

        c = _catmull_rom(key(i - 1).center, key(i).center, key(i + 1).center, key(i + 2).center, s)
        q = _slerp(key(i).rotation, key(i + 1).rotation, s)
        R = quaternion_to_rotation(q)
        return Pose(R, -R @ c)

    def _arc_table(self, samples_per_segment: int = 64):
        if "_arc" not in self.__dict__:
            u = np.linspace(0, self.segments, self.segments * samples_per_segment + 1)
            centers = np.array([self._at(x).center for x in u])
            # rotation counts too, so a camera that turns in place still moves along the path
            angles = [2 * np.arccos(np.clip(abs(self._at(a).quaternion @ self._at(b).quaternion), -1, 1))
                      for a, b in zip(u[:-1], u[1:])]
            scale = max(np.linalg.norm(np.ptp(centers, axis=0)), 1e-12)
            steps = np.linalg.norm(np.diff(centers, axis=0), axis=1) / scale + np.asarray(angles) / np.pi
            object.__setattr__(self, "_arc", (u, np.r_[0.0, np.cumsum(steps)]))
        return self.__dict__["_arc"]

    def _at(self, u: float) -> Pose:
        i = min(int(np.floor(u)), self.segments - 1)
        return self._at_segment(i, u - i)

    def pose(self, fraction: float) -> Pose:
        """The pose `fraction` of the way along the path (0..1), at constant speed."""
        u, arc = self._arc_table()
        if arc[-1] <= 0:
            return self.keyframes[0].pose
        return self._at(float(np.interp(np.clip(fraction, 0, 1) * arc[-1], arc, u)))

    def poses(self, frames: int) -> list[Pose]:
        """`frames` poses evenly spaced in arc length (a closed path leaves out the repeated end)."""
        if frames < 1:
            raise ValueError(f"frames must be >= 1, got {frames}")
        stop = 1 - 1 / frames if self.closed else 1.0
        return [self.pose(f) for f in np.linspace(0, stop, frames)] if frames > 1 else [self.pose(0.0)]

    def to_json(self) -> dict:
        return {"format": PATH_FORMAT, "closed": self.closed,
                "keyframes": [{"center": k.center.tolist(), "quaternion_wxyz": k.rotation.tolist()}
                              for k in self.keyframes]}

    def write(self, path) -> Path:
        return write_json(Path(path), self.to_json())

    @classmethod
    def read(cls, path) -> "CameraPath":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise CaptureError(f"{path}: cannot read a camera path ({e})") from e
        if not isinstance(data, dict) or data.get("format") != PATH_FORMAT:
            raise CaptureError(f"{path}: not a camera path (expected \"format\": \"{PATH_FORMAT}\")")
        keys = []
        for i, k in enumerate(data.get("keyframes") or []):
            try:
                c = np.asarray(k["center"], float).reshape(3)
                q = np.asarray(k["quaternion_wxyz"], float).reshape(4)
            except (KeyError, TypeError, ValueError) as e:
                raise CaptureError(f"{path}: keyframe {i}: needs center [x, y, z] and quaternion_wxyz [w, x, y, z]") from e
            if not (np.all(np.isfinite(c)) and np.all(np.isfinite(q)) and np.linalg.norm(q) > 1e-9):
                raise CaptureError(f"{path}: keyframe {i}: non-finite centre or zero quaternion")
            keys.append(Keyframe(c, q / np.linalg.norm(q)))
        try:
            return cls(tuple(keys), bool(data.get("closed", False)))
        except ValueError as e:
            raise CaptureError(f"{path}: {e}") from e


def orbit_path(orbit: Orbit, keys: int = 8) -> CameraPath:
    """A closed turntable path: `keys` keyframes around the up axis at the orbit's pitch and distance."""
    return CameraPath(tuple(Keyframe.of(replace(orbit, yaw=orbit.yaw + 2 * np.pi * i / keys).pose)
                            for i in range(keys)), closed=True)
