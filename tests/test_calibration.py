"""Calibrations a user brings (capture.calibration): every format read back to the cameras and poses
it was written from, and bad files refused naming the file and line."""
import json

import cv2
import numpy as np
import pycolmap
import pytest

from capture import Camera, Pose, SparseModel, write_model
from capture.calibration import ORTHONORMAL_TOLERANCE, read_calibration
from capture.colmap import Points3D
from capture.files import CaptureError


def a_model() -> SparseModel:
    cameras = {1: Camera("OPENCV", 320, 240, np.array([300.0, 305.0, 161.0, 119.0, -0.1, 0.02, 1e-3, -2e-3])),
               2: Camera.pinhole(400.0, 400.0, 160.0, 120.0, 320, 240)}
    poses = [Pose.look_at([3.0, 0.0, 1.0], [0, 0, 0]), Pose.look_at([0.0, 3.0, 0.5], [0, 0, 0]),
             Pose.look_at([-2.0, -2.0, 1.5], [0, 0.1, 0])]
    images = [(1, "a.png", 1, poses[0]), (2, "b.png", 1, poses[1]), (3, "c.png", 2, poses[2])]
    return SparseModel(cameras, images, Points3D())


def same_cameras_and_poses(calibration, model: SparseModel):
    read = calibration.model()
    assert [name for _, name, _, _ in read.images] == [name for _, name, _, _ in model.images]
    for (_, _, cid_a, pose_a), (_, _, cid_b, pose_b) in zip(read.images, model.images):
        a, b = read.cameras[cid_a], model.cameras[cid_b]
        assert a.model == b.model and a.size == b.size and np.allclose(a.params, b.params, atol=1e-12)
        assert np.allclose(pose_a.R, pose_b.R, atol=1e-12) and np.allclose(pose_a.t, pose_b.t, atol=1e-12)


@pytest.mark.parametrize("nesting", ["", "sparse", "sparse/0"])
def test_a_colmap_binary_model_reads_back_as_pycolmap_wrote_it(tmp_path, nesting):
    model = a_model()
    write_model(tmp_path / "text", model)
    folder = tmp_path / "bin" / nesting
    folder.mkdir(parents=True)
    pycolmap.Reconstruction(str(tmp_path / "text")).write_binary(str(folder))
    calibration = read_calibration(tmp_path / "bin")
    assert calibration.format == "colmap-binary" and calibration.has_poses
    same_cameras_and_poses(calibration, model)
    assert calibration.orthonormalized["rotations"] == 0


def test_a_colmap_text_model_and_cameras_alone(tmp_path):
    model = a_model()
    write_model(tmp_path, model)
    same_cameras_and_poses(read_calibration(tmp_path), model)
    with pytest.raises(CaptureError, match="2 cameras.*intrinsics only must be one camera"):
        read_calibration(tmp_path / "cameras.txt")
    write_model(tmp_path / "one", SparseModel({1: model.cameras[1]}, [], Points3D()))
    intrinsics = read_calibration(tmp_path / "one" / "cameras.txt")
    assert not intrinsics.has_poses and intrinsics.shared_camera == 1
    prior, missing = intrinsics.prior(["x.jpg", "y.jpg"])
    assert missing == [] and [name for _, name, _, _ in prior.images] == ["x.jpg", "y.jpg"]


def test_transforms_json_opengl_cameras_project_like_colmap_ones(tmp_path):
    """A camera-to-world matrix in OpenGL axes (y up, z backwards) must give the pose under which a
    world point lands on the same pixel as under the COLMAP pose it was made from."""
    camera = Camera("OPENCV", 320, 240, np.array([280.0, 282.0, 158.0, 121.0, -0.05, 0.01, 0.0, 0.0]))
    pose = Pose.look_at([2.0, -1.0, 1.2], [0.1, 0.0, 0.2])
    c2w = np.eye(4)
    c2w[:3, :3] = pose.R.T @ np.diag([1.0, -1.0, -1.0])  # COLMAP camera axes -> OpenGL's
    c2w[:3, 3] = pose.center
    frames = [{"file_path": "images/frame_0001", "transform_matrix": c2w.tolist()},
              {"file_path": "images/frame_0002", "transform_matrix": c2w.tolist(), "fl_x": 300.0, "fl_y": 300.0}]
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"fl_x": 280.0, "fl_y": 282.0, "cx": 158.0, "cy": 121.0, "w": 320, "h": 240, "k1": -0.05, "k2": 0.01,
         "frames": frames}, indent=1))
    calibration = read_calibration(tmp_path / "transforms.json")
    matched, missing = calibration.match(["frame_0001.png", "frame_0002.png", "other.png"])
    assert missing == ["other.png"] and matched["frame_0001.png"] == "images/frame_0001"
    camera_id, read_pose = calibration.images["images/frame_0001"]
    read_camera = calibration.cameras[camera_id]
    assert np.allclose(read_camera.params, camera.params)
    assert calibration.cameras[calibration.images["images/frame_0002"][0]].focal == (300.0, 300.0)
    world = np.array([[0.3, -0.2, 0.4], [0.0, 0.0, 0.0], [-0.2, 0.3, 0.1]])
    expected, _ = camera.project(pose.apply(world))
    got, _ = read_camera.project(read_pose.apply(world))
    assert np.abs(got - expected).max() < 1e-9


def test_transforms_json_intrinsics_from_the_field_of_view_and_the_image_headers(tmp_path):
    cv2.imwrite(str(tmp_path / "p.png"), np.zeros((30, 40, 3), np.uint8))
    fov = 2 * np.arctan(20 / 35.0)
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"camera_angle_x": fov, "frames": [{"file_path": "p", "transform_matrix": np.eye(4).tolist()}]}))
    camera = next(iter(read_calibration(tmp_path / "transforms.json").cameras.values()))
    assert camera.size == (40, 30) and np.allclose(camera.focal, 35.0) and camera.principal_point == (20, 15)
    (tmp_path / "intrinsics.json").write_text(json.dumps({"fl_x": 35.0, "w": 40, "h": 30}))
    assert read_calibration(tmp_path / "intrinsics.json").shared_camera == 1
    for bad, field in (({"camera_angle_x": 0.0, "w": 40, "h": 30}, "camera_angle_x"),
                       ({"fl_x": 35.0, "w": True, "h": 30}, "'w'")):
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(CaptureError, match=field):
            read_calibration(tmp_path / "bad.json")


def test_the_truth_keeps_the_images_an_estimate_left_out(shared_data):
    """evaluate --truth: photos the estimate did not register count against it."""
    from reconstruct.evaluate import pose_errors, read_truth

    par = shared_data / "middlebury" / "dinoSparseRing" / "dinoSR_par.txt"
    full = read_calibration(par).model()
    estimate = SparseModel(full.cameras, full.images[:10], Points3D())
    truth, _ = read_truth(par, [name for _, name, _, _ in estimate.images])
    e = pose_errors(estimate, truth)
    assert e["images"] == 16 and e["registered"] == 10 and len(e["unregistered"]) == 6


@pytest.mark.parametrize("capture, rotations", [("templeSparseRing/templeSR_par.txt", 0),
                                                ("dinoSparseRing/dinoSR_par.txt", 16)])
def test_both_middlebury_files_as_distributed(shared_data, capture, rotations):
    calibration = read_calibration(shared_data / "middlebury" / capture)
    assert len(calibration.images) == 16 and calibration.has_poses
    counts = calibration.orthonormalized
    assert counts["rotations"] >= rotations and counts["max_deviation"] < 1e-5
    if rotations:  # the dino's are printed to 6-7 digits: projected, and the amount said
        assert counts["max_deviation"] > 1e-7


def test_a_rotation_beyond_rounding_is_refused_naming_the_file_and_line(tmp_path):
    cv2.imwrite(str(tmp_path / "v.png"), np.zeros((20, 30, 3), np.uint8))
    R = np.eye(3)
    good = " ".join(map(str, [100, 0, 15, 0, 100, 10, 0, 0, 1, *R.ravel(), 0, 0, 2]))
    R_off = R + np.diag([0, 0, 10 * ORTHONORMAL_TOLERANCE])
    bad = " ".join(map(str, [100, 0, 15, 0, 100, 10, 0, 0, 1, *R_off.ravel(), 0, 0, 2]))
    (tmp_path / "x_par.txt").write_text(f"2\nv.png {good}\nw.png {bad}\n")
    cv2.imwrite(str(tmp_path / "w.png"), np.zeros((20, 30, 3), np.uint8))
    with pytest.raises(CaptureError, match=r"x_par\.txt:3: R of w\.png: the rotation is not a rotation"):
        read_calibration(tmp_path / "x_par.txt")
    M = np.eye(4)
    M[:3, :3] = R_off
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"fl_x": 10.0, "w": 30, "h": 20, "frames": [{"file_path": "v.png", "transform_matrix": np.eye(4).tolist()},
                                                    {"file_path": "w.png", "transform_matrix": M.tolist()}]},
        indent=2))
    with pytest.raises(CaptureError, match=r"transforms\.json:\d+: frames\[1\] \(w\.png\)"):
        read_calibration(tmp_path / "transforms.json")


def test_a_name_in_the_file_never_reads_outside_the_photos_folder(tmp_path):
    (tmp_path / "photos").mkdir()
    cv2.imwrite(str(tmp_path / "secret.png"), np.zeros((20, 30, 3), np.uint8))
    fields = " ".join(map(str, [100, 0, 15, 0, 100, 10, 0, 0, 1, *np.eye(3).ravel(), 0, 0, 2]))
    (tmp_path / "photos" / "x_par.txt").write_text(f"1\n../secret.png {fields}\n")
    with pytest.raises(CaptureError, match="the image size is not in the file"):
        read_calibration(tmp_path / "photos" / "x_par.txt")


def test_an_opencv_calibration_file_is_one_camera(tmp_path):
    path = str(tmp_path / "calib.yml")
    storage = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    storage.write("camera_matrix", np.array([[500.0, 0, 320], [0, 502.0, 240], [0, 0, 1]]))
    storage.write("distortion_coefficients", np.array([[-0.2, 0.05, 0.001, 0.0, 0.01]]))
    storage.write("image_width", 640)
    storage.write("image_height", 480)
    storage.release()
    calibration = read_calibration(path)
    camera = calibration.cameras[calibration.shared_camera]
    assert camera.model == "FULL_OPENCV" and camera.size == (640, 480)  # OpenCV's (0, 0) pixel centre is our (0.5, 0.5)
    assert np.allclose(camera.params[:9], [500, 502, 320.5, 240.5, -0.2, 0.05, 0.001, 0.0, 0.01])
    storage = cv2.FileStorage(str(tmp_path / "nosize.xml"), cv2.FILE_STORAGE_WRITE)
    storage.write("camera_matrix", np.eye(3))
    storage.release()
    with pytest.raises(CaptureError, match="nosize.xml: no 'image_width'"):
        read_calibration(tmp_path / "nosize.xml")
    (tmp_path / "broken.xml").write_text("<?xml version='1.0'?><opencv_storage><camera_matrix>")
    with pytest.raises(CaptureError, match="broken.xml: not an OpenCV FileStorage file"):
        read_calibration(tmp_path / "broken.xml")


def test_ambiguous_names_are_an_error_naming_both(tmp_path):
    M = np.eye(4).tolist()
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"fl_x": 10.0, "w": 30, "h": 20, "frames": [{"file_path": "a/v.png", "transform_matrix": M},
                                                    {"file_path": "b/v.png", "transform_matrix": M}]}))
    with pytest.raises(CaptureError, match="matches 2 entries.*'a/v.png', 'b/v.png'"):
        read_calibration(tmp_path / "transforms.json").match(["v.png"])


def test_a_calibration_file_calibrates_a_folder_of_photos(tmp_path):
    """read_source: the file's cameras and poses are the prior; photos it does not name are left out with
    the reason; intrinsics only cannot be --poses given."""
    from reconstruct.pipeline import ReconstructOptions, read_source, reconstruct

    model = a_model()
    for name in ("a.png", "b.png", "c.png", "d.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((240, 320, 3), np.uint8))
    write_model(tmp_path / "model", model)
    source = read_source(tmp_path, tmp_path / "model")
    assert source.names == ["a.png", "b.png", "c.png"] and source.has_poses
    assert source.uncalibrated == {"d.png": "not in the calibration model"}
    assert source.calibration["format"] == "colmap-text"
    assert [pose.center.round(9).tolist() for _, _, _, pose in source.prior.images] == \
        [pose.center.round(9).tolist() for _, _, _, pose in model.images]
    write_model(tmp_path / "one", SparseModel({1: model.cameras[2]}, [], Points3D()))
    with pytest.raises(CaptureError, match="cameras.txt: --poses given needs poses, and this calibration has intrinsics"):
        reconstruct(tmp_path, tmp_path / "work", ReconstructOptions(poses="given",
                                                                     calibration=str(tmp_path / "one" / "cameras.txt")))
