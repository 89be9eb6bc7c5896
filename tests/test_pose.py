import numpy as np
import pytest

from capture import Pose, rotation_angle_deg
from capture.pose import quaternion_to_rotation, rotation_to_quaternion
from conftest import random_rotation


def test_quaternion_round_trip_including_half_turns(rng):
    rotations = [random_rotation(rng) for _ in range(200)]
    rotations += [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)]
    for R in rotations:
        q = rotation_to_quaternion(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-15
        np.testing.assert_allclose(quaternion_to_rotation(q), R, atol=1e-14)


def test_colmap_quaternion_convention():
    # 90 degrees about +z (QW, QX, QY, QZ): x -> y
    R = quaternion_to_rotation([np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_center_inverse_and_composition(rng):
    a = Pose(random_rotation(rng), rng.normal(size=3))
    b = Pose(random_rotation(rng), rng.normal(size=3))
    np.testing.assert_allclose(a.apply(a.center), 0, atol=1e-14)
    np.testing.assert_allclose((a @ a.inverse()).matrix, np.eye(4), atol=1e-14)
    X = rng.normal(size=(10, 3))
    np.testing.assert_allclose((a @ b).apply(X), a.apply(b.apply(X)), atol=1e-13)


@pytest.mark.parametrize("center", [[3, 0, 0], [0, -3, 1], [0, 0, 5], [0, 0, -5], [1e-6, 0, 1e6]])
def test_look_at_points_the_optical_axis_at_the_target(center):
    target = np.array([0.1, -0.2, 0.3])
    pose = Pose.look_at(center, target)
    x_cam = pose.apply(target)
    assert x_cam[2] > 0
    np.testing.assert_allclose(x_cam[:2] / x_cam[2], 0, atol=1e-12)
    if abs(pose.axis[2]) < 0.99:  # away from the poles, image 'down' is world -z
        assert pose.R[1] @ [0, 0, 1] < 0


def test_rotation_angle_is_accurate_for_tiny_and_large_angles():
    for deg in [1e-9, 1e-3, 0.03, 45.0, 179.9]:
        th = np.radians(deg)
        R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
        assert rotation_angle_deg(np.eye(3), R) == pytest.approx(deg, rel=1e-6)


def test_invalid_rotation_is_rejected():
    with pytest.raises(ValueError, match="not a proper rotation"):
        Pose(np.diag([1.0, 1, -1]), np.zeros(3))
    with pytest.raises(ValueError, match="no direction"):
        Pose.from_quaternion([0, 0, 0, 0], [0, 0, 0])
