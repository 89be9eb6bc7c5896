import numpy as np
import pycolmap
import pytest

from capture import CAMERA_MODELS, Camera

MODELS = {
    "SIMPLE_PINHOLE": [500.0, 320.0, 240.0],
    "PINHOLE": [520.0, 480.0, 300.5, 250.25],
    "SIMPLE_RADIAL": [500.0, 320.0, 240.0, -0.12],
    "RADIAL": [500.0, 320.0, 240.0, -0.1, 0.02],
    "OPENCV": [510.0, 505.0, 322.0, 238.0, -0.15, 0.03, 0.001, -0.0008],
    "FULL_OPENCV": [510.0, 505.0, 322.0, 238.0, -0.15, 0.03, 0.001, -0.0008, 0.004, 0.02, -0.01, 0.002],
}


def test_every_model_is_covered():
    assert set(MODELS) == set(CAMERA_MODELS)


@pytest.mark.parametrize("model", MODELS)
def test_projection_matches_pycolmap(model, rng):
    cam = Camera(model, 640, 480, np.array(MODELS[model]))
    ref = pycolmap.Camera(model=model, width=640, height=480, params=MODELS[model])
    X = np.column_stack([rng.uniform(-0.5, 0.5, (200, 2)), rng.uniform(0.5, 5, 200)])
    uv, z = cam.project(X)
    np.testing.assert_allclose(uv, ref.img_from_cam(X), atol=1e-9)
    np.testing.assert_allclose(z, X[:, 2])
    rays = cam.pixel_rays(uv)
    np.testing.assert_allclose(rays[:, :2], ref.cam_from_img(uv), atol=1e-9)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("depth", [1e-4, 1.0, 1e5])
def test_unproject_project_round_trip_at_extreme_depths(model, depth, rng):
    cam = Camera(model, 640, 480, np.array(MODELS[model]))
    uv = rng.uniform(0, [640, 480], (500, 2))
    X = cam.unproject(uv, np.full(500, depth))
    uv2, z = cam.project(X)
    np.testing.assert_allclose(uv2, uv, atol=1e-7)
    np.testing.assert_allclose(z, depth, rtol=1e-15)


def test_wide_angle_pinhole_round_trip():
    cam = Camera.from_fov(2000, 2000, 170.0)
    uv = np.array([[0.0, 0.0], [2000.0, 2000.0], [1000.0, 1000.0], [0.5, 1999.5]])
    uv2, _ = cam.project(cam.unproject(uv, np.ones(4)))
    np.testing.assert_allclose(uv2, uv, atol=1e-8)


def test_pixel_centers_follow_corner_convention():
    cam = Camera.pinhole(100, 100, 2, 1.5, 4, 3)
    c = cam.pixel_centers()
    assert c.shape == (3, 4, 2)
    np.testing.assert_array_equal(c[0, 0], [0.5, 0.5])
    np.testing.assert_array_equal(c[2, 3], [3.5, 2.5])
    # the principal point (2, 1.5) is the image center: the ray there is the optical axis
    np.testing.assert_allclose(cam.pixel_rays(np.array([2.0, 1.5])), [0, 0, 1])


def test_points_behind_the_camera_do_not_project():
    uv, z = Camera.from_fov(64, 48, 60).project(np.array([[0.1, 0.1, -1.0], [0.0, 0.0, 0.0]]))
    assert np.all(np.isnan(uv)) and z[0] == -1.0


def test_scaled_camera_maps_pixel_centers_exactly():
    cam = Camera.pinhole(500, 510, 320, 240, 640, 480)
    half = cam.scaled(0.5)
    X = np.array([[0.3, -0.2, 2.0]])
    np.testing.assert_allclose(half.project(X)[0], cam.project(X)[0] * 0.5, atol=1e-12)
    assert half.size == (320, 240)


def test_K_and_distortion_accessors():
    cam = Camera("OPENCV", 640, 480, np.array(MODELS["OPENCV"]))
    np.testing.assert_array_equal(cam.K, [[510, 0, 322], [0, 505, 238], [0, 0, 1]])
    assert cam.distortion == {"k1": -0.15, "k2": 0.03, "p1": 0.001, "p2": -0.0008}
    assert not cam.is_pinhole and cam.to_pinhole().is_pinhole


@pytest.mark.parametrize("model,params,message", [
    ("KANNALA", [1, 2, 3], "not supported"),
    ("PINHOLE", [500, 500, 320], "takes 4 params"),
    ("PINHOLE", [500, np.nan, 320, 240], "finite"),
    ("PINHOLE", [-500, 500, 320, 240], "focal length must be positive"),
])
def test_bad_cameras_are_rejected_with_a_reason(model, params, message):
    with pytest.raises(ValueError, match=message):
        Camera(model, 640, 480, np.array(params, dtype=float))
