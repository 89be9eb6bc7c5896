"""The K -> OpenGL projection against numpy, on paper and through the real rasterizer."""
import numpy as np
import pytest

from capture import Camera, Pose, gl_projection
from capture.mesh import Mesh
from capture import gl
from sample_synthetic.render import SceneRenderer


def test_clip_space_maps_to_the_numpy_pixel(rng):
    cam = Camera.pinhole(610.0, 590.0, 333.3, 221.7, 640, 480)
    near, far = 0.1, 50.0
    P = gl_projection(cam.K, cam.width, cam.height, near, far)
    X = np.column_stack([rng.uniform(-2, 2, (100, 2)), rng.uniform(near, far, 100)])
    clip = np.column_stack([X, np.ones(100)]) @ P.T
    ndc = clip[:, :3] / clip[:, 3:]
    window = (ndc[:, :2] + 1) / 2 * [cam.width, cam.height]
    np.testing.assert_allclose(window, cam.project(X)[0], atol=1e-9)
    np.testing.assert_allclose(ndc[:, 2], (far + near - 2 * far * near / X[:, 2]) / (far - near), atol=1e-12)
    np.testing.assert_allclose(
        (np.array([[0, 0, near, 1], [0, 0, far, 1]]) @ P.T)[:, 2] / [near, far], [-1, 1], atol=1e-12)


def test_bad_clip_range_is_refused():
    with pytest.raises(ValueError, match="0 < near < far"):
        gl_projection(np.eye(3), 10, 10, 1.0, 0.5)


def _plane(normal_cam, distance, pose):
    """A big quad on the camera-space plane n.X = d, as a world-space mesh."""
    n = np.asarray(normal_cam, float) / np.linalg.norm(normal_cam)
    u = np.cross(n, [0, 1, 0] if abs(n[1]) < 0.9 else [1, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    c = n * distance
    corners_cam = np.array([c + 30 * (su * u + sv * v) for su, sv in [(-1, -1), (1, -1), (1, 1), (-1, 1)]])
    world = (corners_cam - pose.t) @ pose.R
    return Mesh(world, [[0, 1, 2], [0, 2, 3]]).with_normals()


@pytest.mark.parametrize("tilt_axis", [0, 1])
def test_rasterizer_samples_where_numpy_projects_to_001_px(tilt_axis):
    """On a steeply tilted plane, depth changes fast across the image: a sample taken off the
    pixel center (or a flipped row) shows as an offset of (z_gl - z_expected) / (dz/dpixel)."""
    cam = Camera.pinhole(300.0, 280.0, 97.3, 61.1, 200, 120)
    pose = Pose.look_at([0.3, -2.0, 0.5], [0.0, 0.0, 0.0])
    normal = np.array([0.0, 0.0, -1.0])
    normal[tilt_axis] = 1.6  # about 58 degrees of tilt
    d = -2.0 / np.linalg.norm(normal)
    renderer = SceneRenderer(_plane(normal, d, pose))
    out = renderer.render_pinhole(cam, pose)
    renderer.release()
    n = normal / np.linalg.norm(normal)
    rays = cam.pixel_rays(cam.pixel_centers())
    z_expected = d / (rays @ n)
    ok = out["mask"] & (z_expected > 0)
    assert ok.mean() > 0.95
    grad = np.gradient(z_expected, axis=1 - tilt_axis)  # per pixel along u (axis 0 tilt) or v
    offset_px = (out["depth"][ok] - z_expected[ok]) / grad[ok]
    print(f"GL vs numpy sample offset along {'uv'[tilt_axis]}: median {np.median(offset_px):+.2e} px, "
          f"95% within {np.percentile(np.abs(offset_px), 95):.2e} px")
    assert abs(np.median(offset_px)) < 0.01
    assert np.percentile(np.abs(offset_px), 95) < 0.01


def test_one_context_per_process():
    assert gl.context() is gl.context()
    assert gl.renderer_name()
