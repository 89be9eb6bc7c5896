"""The K -> OpenGL projection against numpy, on paper and through the real rasterizer."""
import numpy as np
import pytest

from capture import Camera, Pose, gl_projection
from capture.mesh import Mesh
from capture.runtime import gl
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


_POINT_VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 world;
in float id;
flat out float point_id;
void main() { gl_Position = mvp * vec4(world, 1.0); point_id = id; }
"""
_POINT_FRAGMENT = """
#version 330
flat in float point_id;
out float color;
void main() { color = point_id; }
"""


def test_points_drawn_through_the_projection_light_the_pixels_numpy_projects_them_to(rng):
    """World points at known pixels (off-centre principal point, fx != fy, depths 0.5-40), drawn as GL
    points through the pose and gl_projection: each lights the pixel Camera.project puts it in, rows
    from the image top (a flipped y, a half-pixel shift or a swapped fx/fy moves them)."""
    cam = Camera.pinhole(300.0, 280.0, 97.3, 61.1, 200, 120)
    pose = Pose.look_at([0.3, -2.0, 0.5], [0.0, 0.0, 0.0])
    cells = rng.choice(cam.width * cam.height, 300, replace=False)  # one point per pixel at most
    pixel = np.column_stack([cells % cam.width, cells // cam.width]) + rng.uniform(0.25, 0.75, (300, 2))
    depth = rng.uniform(0.5, 40.0, 300)
    world = (cam.pixel_rays(pixel) * depth[:, None] - pose.t) @ pose.R
    uv, z = cam.project(pose.apply(world))
    np.testing.assert_allclose(uv, pixel, atol=1e-9)
    mvp = gl_projection(cam.K, cam.width, cam.height, 0.1, 50.0) @ np.vstack([np.column_stack([pose.R, pose.t]),
                                                                                [0, 0, 0, 1]])
    ctx = gl.context()
    program = ctx.program(vertex_shader=_POINT_VERTEX, fragment_shader=_POINT_FRAGMENT)
    program["mvp"].write(mvp.T.astype("f4").tobytes())  # GL matrices are column-major
    data = np.column_stack([world, np.arange(1, 301)]).astype("f4")
    vbo = ctx.buffer(data.tobytes())
    vao = ctx.vertex_array(program, [(vbo, "3f 1f", "world", "id")])
    target = ctx.texture(cam.size, 1, dtype="f4")
    fbo = ctx.framebuffer(color_attachments=[target])
    try:
        fbo.use()
        fbo.clear(0.0)
        ctx.disable(ctx.DEPTH_TEST)
        vao.render(ctx.POINTS)
        image = gl.read_texture(target)[..., 0]
    finally:
        for obj in (fbo, target, vao, vbo, program):
            obj.release()
    rows, cols = np.nonzero(image)
    lit = {int(image[r, c]): (c, r) for r, c in zip(rows, cols)}
    assert len(rows) == len(lit) == 300  # one pixel each
    np.testing.assert_array_equal([lit[i + 1] for i in range(300)], np.floor(uv).astype(int))
