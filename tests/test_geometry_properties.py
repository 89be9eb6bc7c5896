"""Property-based tests (hypothesis) of the geometry every stage shares: projection, poses,
quaternions, the view-sphere search and its barycentrics, similarity alignment. Scales run from
1e-3 to 1e4 and offsets to 1e5: float64 must hold there."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from capture import Camera, Pose, depth_points, depth_to_points
from capture.layouts import ViewSphere
from capture.pose import quaternion_to_rotation, rotation_to_quaternion
from reconstruct.evaluate import umeyama

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
scales = st.floats(1e-3, 1e4)
quaternions = arrays(np.float64, 4, elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-3)
directions = arrays(np.float64, 3, elements=finite).filter(lambda d: np.linalg.norm(d) > 1e-3)
SPHERE = ViewSphere.octahedron(3)


def _pose(q, t) -> Pose:
    return Pose.from_quaternion(q / np.linalg.norm(q), t)


@settings(max_examples=200, deadline=None)
@given(quaternions)
def test_quaternion_round_trips_to_the_same_rotation(q):
    R = quaternion_to_rotation(q / np.linalg.norm(q))
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1, atol=1e-12)
    assert np.allclose(quaternion_to_rotation(rotation_to_quaternion(R)), R, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(quaternions, quaternions, arrays(np.float64, 3, elements=finite), arrays(np.float64, 3, elements=finite),
       scales, st.floats(0, 1e5))
def test_pose_composition_and_inversion(qa, qb, ta, tb, scale, offset):
    a, b = _pose(qa, ta * scale + offset), _pose(qb, tb * scale)
    X = np.array([[1.0, -2.0, 3.0], [0.5, 0.25, -4.0]]) * scale + offset
    magnitude = scale + offset
    assert np.allclose((a @ b).apply(X), a.apply(b.apply(X)), rtol=0, atol=1e-11 * magnitude)
    assert np.allclose(a.inverse().apply(a.apply(X)), X, rtol=0, atol=1e-11 * magnitude)
    assert np.allclose(a.apply(a.center[None]), 0, atol=1e-11 * magnitude)  # the centre is the camera's origin


@settings(max_examples=200, deadline=None)
@given(st.floats(5.0, 5e4), st.floats(0.2, 5.0), st.integers(16, 4000), st.integers(16, 4000),
       arrays(np.float64, (5, 2), elements=st.floats(0, 1)), arrays(np.float64, 5, elements=st.floats(1e-3, 1e4)))
def test_unproject_then_project_returns_the_pixel(focal, aspect, width, height, where, depth):
    camera = Camera.pinhole(focal, focal * aspect, width / 2 + 0.3, height / 2 - 0.2, width, height)
    uv = where * (width, height)
    back, z = camera.project(camera.unproject(uv, depth))
    assert np.allclose(back, uv, rtol=0, atol=1e-9 * max(width, height)) and np.allclose(z, depth, rtol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(-0.3, 0.3), st.floats(-0.05, 0.05), arrays(np.float64, (4, 2), elements=st.floats(0.1, 0.9)))
def test_distortion_round_trips_inside_the_image(k1, k2, where):
    camera = Camera("OPENCV", 640, 480, np.array([500.0, 505.0, 320.0, 240.0, k1, k2, 0.001, -0.001]))
    uv = where * (640, 480)
    back, _ = camera.project(camera.unproject(uv, np.full(4, 2.0)))
    assert np.allclose(back, uv, atol=1e-6)


@settings(max_examples=300, deadline=None)
@given(directions)
def test_the_view_sphere_returns_the_face_the_direction_hits(d):
    ids, w, _ = SPHERE.locate(d)
    d = d / np.linalg.norm(d)
    assert np.all(w >= -1e-9) and np.isclose(w.sum(), 1)
    hit = w @ SPHERE.vertices[ids]  # the point on the flat face, along d
    assert np.allclose(np.cross(hit, d), 0, atol=1e-9) and hit @ d > 0


@settings(max_examples=50, deadline=None)
@given(st.sampled_from(range(len(SPHERE.vertices))), st.integers(0, 2))
def test_the_view_sphere_on_a_vertex_or_an_edge_gives_degenerate_barycentrics(vertex, edge):
    """Exactly on a vertex the weights are one-hot; on an edge midpoint the third weight is zero."""
    ids, w, _ = SPHERE.locate(SPHERE.vertices[vertex])
    assert np.isclose(w.max(), 1) and ids[np.argmax(w)] == vertex
    face = SPHERE.faces[vertex % len(SPHERE.faces)]
    a, b = SPHERE.vertices[face[edge]], SPHERE.vertices[face[(edge + 1) % 3]]
    ids, w, _ = SPHERE.locate(a + b)
    assert np.all(w >= -1e-9) and np.isclose(np.sort(w)[0], 0, atol=1e-9)
    assert set(ids[w > 1e-9]) == {face[edge], face[(edge + 1) % 3]}


@settings(max_examples=100, deadline=None)
@given(quaternions, scales, arrays(np.float64, 3, elements=st.floats(-1e5, 1e5)), st.integers(3, 40),
       st.integers(0, 2 ** 31 - 1), st.booleans())
def test_umeyama_recovers_any_similarity_and_never_a_reflection(q, s, t, n, seed, mirrored):
    src = np.random.default_rng(seed).normal(size=(n, 3))
    R = quaternion_to_rotation(q / np.linalg.norm(q))
    dst = s * src @ R.T + t
    if mirrored:  # a mirrored target: the best proper rotation, not the reflection
        dst[:, 0] *= -1
    s_est, R_est, t_est = umeyama(src, dst)
    assert np.isclose(np.linalg.det(R_est), 1, atol=1e-9)
    if not mirrored:
        # dst itself is rounded to |t| * eps: the structure's relative precision is that over s
        tol = 1e-8 + 100 * np.finfo(float).eps * np.abs(t).max() / s
        assert np.isclose(s_est, s, rtol=tol) and np.allclose(R_est, R, atol=tol)
        assert np.allclose(s_est * src @ R_est.T + t_est, dst, rtol=0, atol=1e-8 * (s + np.abs(t).max()))


@settings(max_examples=100, deadline=None)
@given(quaternions, arrays(np.float64, 3, elements=finite), scales, st.floats(0, 1e5),
       st.integers(0, 2 ** 31 - 1), st.sampled_from(["PINHOLE", "OPENCV"]))
def test_depth_points_lie_on_their_pixel_centres_rays_at_their_depth(q, t, scale, offset, seed, model):
    """depth_points: one point per pixel with depth, row-major, that projects back onto the pixel's
    centre at its depth; the points of depth_to_points' grid; a subsample of pixels gives those
    pixels' points, bit for bit, and a pixel without depth is refused."""
    rng = np.random.default_rng(seed)
    distortion = [0.05, -0.01, 0.001, -0.001] if model == "OPENCV" else []
    camera = Camera(model, 32, 24, np.array([40.0, 42.0, 16.3, 11.8] + distortion))
    pose = _pose(q, t * scale + offset)
    depth = np.where(rng.random((24, 32)) < 0.3, 0, rng.uniform(0.5, 2.0, (24, 32)) * scale).astype(np.float32)
    points = depth_points(camera, pose, depth)
    rows, cols = np.nonzero(depth > 0)
    assert points.shape == (len(rows), 3) and points.dtype == np.float64
    relative = 1e-13 * (offset + scale) / scale + 1e-12  # world points are rounded to |t| * eps
    uv, z = camera.project(pose.apply(points))
    assert np.allclose(uv, np.stack([cols + 0.5, rows + 0.5], -1), rtol=0, atol=100 * relative + 1e-9)
    assert np.allclose(z, depth[rows, cols], rtol=relative, atol=0)
    grid = depth_to_points(camera, pose, depth)[depth > 0]
    assert np.allclose(points, grid, rtol=0, atol=1e-11 * (offset + scale))
    pick = rng.permutation(len(rows))[:len(rows) // 3]
    assert np.array_equal(depth_points(camera, pose, depth, (rows[pick], cols[pick])), points[pick])
    with pytest.raises(ValueError, match="have no depth"):
        depth_points(camera, pose, depth, np.nonzero(depth == 0))
