"""Pose metrics against known answers, and the Middlebury calibration reader."""
import numpy as np
import pytest

from capture import Camera, Pose, SparseModel
from capture.colmap import Points3D
from capture.layouts import layout_poses
from capture.pose import quaternion_to_rotation
from capture.calibration import read_calibration
from reconstruct.evaluate import pose_errors, umeyama


def model(poses, names=None):
    names = names or [f"v{i}.png" for i in range(len(poses))]
    return SparseModel({}, [(i + 1, n, 1, p) for i, (n, p) in enumerate(zip(names, poses))], Points3D())


def similarity(poses, s, R, t):
    """The same cameras in a world mapped by x' = s R x + t (what an SfM gauge freedom does)."""
    return [Pose(p.R @ R.T, s * p.t - p.R @ R.T @ t) for p in poses]


def test_a_similar_world_has_zero_error(rng):
    gt = layout_poses("octa:1", 3.0)
    R = quaternion_to_rotation(rng.normal(size=4))
    est = similarity(gt, 0.37, R, np.array([5.0, -2.0, 1.0]))
    e = pose_errors(model(est), model(gt))
    assert e["registered"] == 18 and e["unregistered"] == []
    assert e["relative_rotation_deg"]["max"] < 1e-9
    assert e["relative_translation_direction_deg"]["max"] < 1e-9
    assert e["ate"]["rmse"] < 1e-9 and e["ate"]["scale"] == pytest.approx(1 / 0.37)


def test_a_known_rotation_error_is_measured():
    gt = layout_poses("octa:1", 3.0)
    th = np.radians(0.05)
    Rz = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    est = list(gt)
    est[3] = Pose(Rz @ gt[3].R, Rz @ gt[3].t)  # camera 3 rotated about its own axis, center kept
    e = pose_errors(model(est), model(gt))
    assert e["relative_rotation_deg"]["max"] == pytest.approx(0.05, rel=1e-6)
    assert e["ate"]["rmse"] < 1e-9  # centers unchanged


def test_missing_images_are_named():
    gt = layout_poses("octa:0", 3.0)
    e = pose_errors(model(gt[:4]), model(gt))
    assert e["registered"] == 4 and e["unregistered"] == ["v4.png", "v5.png"]


def test_umeyama_recovers_a_similarity(rng):
    x = rng.normal(size=(20, 3))
    R = quaternion_to_rotation(rng.normal(size=4))
    s, R2, t = umeyama(x, 2.5 * x @ R.T + [1, 2, 3])
    assert s == pytest.approx(2.5) and np.allclose(R2, R) and np.allclose(t, [1, 2, 3])


def test_middlebury_calibration_reads(shared_data):
    m = read_calibration(shared_data / "middlebury" / "templeSparseRing" / "templeSR_par.txt").model()
    assert len(m.images) == 16
    cam = m.cameras[1]
    assert cam.size == (640, 480) and cam.focal == pytest.approx((1520.4, 1525.9))
    # every camera looks at the temple (README bounding box center)
    center = np.array([(-0.073568 + 0.028855) / 2, (0.021728 + 0.181892) / 2, (-0.012445 + 0.062736) / 2])
    for _, name, cid, pose in m.images:
        uv, z = m.cameras[cid].project(pose.apply(center))
        assert z > 0 and 0 < uv[0] < 640 and 0 < uv[1] < 480, name


def test_mesh_errors_of_a_mesh_against_itself_and_a_shifted_copy():
    import open3d as o3d

    from capture.mesh import Mesh
    from reconstruct.evaluate import mesh_errors

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=40)
    mesh = Mesh(np.asarray(sphere.vertices), np.asarray(sphere.triangles))
    same = mesh_errors(mesh, mesh, samples=20_000)
    assert same["chamfer"] < 1e-6 and same["precision_0.005"] == 1.0 and same["recall_0.005"] == 1.0
    shift = 0.01 * mesh.diagonal  # 1 % of the diagonal along x
    moved = mesh_errors(Mesh(mesh.vertices + [shift, 0, 0], mesh.faces), mesh, samples=20_000)
    # a sphere shifted by d: the mean distance between the surfaces is d * E|cos| = d / 2
    assert moved["accuracy_mean"] == pytest.approx(0.005, rel=0.05)
    assert moved["chamfer"] == pytest.approx(0.005, rel=0.05)


def test_depth_errors_scale_and_count_invalid_pixels(tmp_path):
    from capture import Camera, Capture, View, write_capture
    from reconstruct.evaluate import depth_errors

    camera = Camera.pinhole(50, 50, 16, 12, 32, 24)
    truth_depth = np.full((24, 32), 2.0, np.float32)
    truth_depth[:, :4] = 0  # background
    image = np.zeros((24, 32, 3), np.uint8)
    estimate = truth_depth / 4  # an SfM world 4x smaller
    estimate[0, 10] *= 1.02     # one pixel 2 % off
    estimate[1, 10:15] = 0      # five object pixels without depth
    truth = Capture([View("a.png", camera, Pose.identity(), image=image, depth=truth_depth)])
    write_capture(Capture([View("a.png", camera, Pose.identity(), image=image, depth=estimate)]), tmp_path)
    e = depth_errors(tmp_path, truth, scale=4.0)
    objects = 24 * 28
    assert e["valid"] == pytest.approx((objects - 5) / objects)
    assert e["within_tolerance"] == pytest.approx((objects - 6) / objects)
    assert e["median_abs_relative"] < 1e-6


def test_leave_one_out_leaves_out_the_photos_retaken_at_the_same_viewpoint(shared_data):
    from photoimpostor.heldout import near_duplicates

    temple = read_calibration(shared_data / "middlebury" / "templeSparseRing" / "templeSR_par.txt").model()
    names = [name for _, name, _, _ in temple.images]
    poses = [pose for _, _, _, pose in temple.images]
    first = names.index("templeSR0001.png")
    assert [names[i] for i in near_duplicates(poses, first)] == ["templeSR0011.png"]  # one viewpoint, shot twice
    assert near_duplicates(poses, names.index("templeSR0005.png")) == []
    ring = layout_poses("octa:1", 3.0)
    assert all(near_duplicates(ring, i) == [] for i in range(len(ring)))


def test_the_selection_ceiling_takes_the_reference_colour_closest_to_the_truth():
    from impostor.bundle import Bundle, ReferenceView
    from photoimpostor.heldout import Case, selection_ceiling

    camera = Camera.from_fov(32, 24, 40.0)
    depth = np.full((24, 32), 3.0, np.float32)  # a wall facing every camera, 3 units away
    views = [ReferenceView(f"r{x}", camera, Pose.look_at((x, 0, 3), (x, 0, 0)), np.full((24, 32, 3), grey, np.uint8),
                           depth, np.zeros((24, 32, 3), np.float32)) for x, grey in ((0.0, 128), (0.05, 200))]
    held = Pose.look_at((0.02, 0, 3), (0.02, 0, 0))
    mask = np.zeros((24, 32), bool)
    mask[6:18, 8:24] = True
    case = Case("h", camera, held, np.full((24, 32, 3), 0.6), mask)
    ceiling = selection_ceiling(Bundle(views, []), case, depth)
    assert ceiling["covered"] == 1.0
    assert ceiling["psnr_interior"] == pytest.approx(-20 * np.log10(0.6 - 128 / 255), abs=1e-6)  # 128 is closer
    # a view whose depth puts the wall elsewhere does not see it: its colour (the truth's) is not taken
    liar = ReferenceView("liar", camera, held, np.full((24, 32, 3), 153, np.uint8), depth * 1.5, depth[..., None] * 0)
    assert selection_ceiling(Bundle(views + [liar], []), case, depth)["psnr_interior"] == pytest.approx(
        ceiling["psnr_interior"])
