"""The synthetic ground truth is exact: depth against independent ray casting, depth maps
against each other, normals against depth, and renders reproducible at given cameras."""

import cv2
import numpy as np
import open3d as o3d
import pycolmap
import pytest

from capture import CaptureError, normals_from_depth, reprojection_residuals
from capture.mesh import read_mesh
from sample_synthetic.render import Shading
from sample_synthetic.scenes import displaced_torus, icosphere, load_scene
from sample_synthetic.summary import depth_consistency, neighbour_pairs
from sample_synthetic.synth import Photographic, SynthSettings, synthesize

SMALL = (160, 120)


@pytest.fixture(scope="module")
def torus(tmp_path_factory):
    out = tmp_path_factory.mktemp("torus")
    return synthesize(out, SynthSettings(scene="torus", layout="octa:1", size=SMALL), progress=False)


@pytest.fixture(scope="module")
def facets(tmp_path_factory):
    """A 320-face icosahedral ball: its flat faces span many pixels, so resampling is exact."""
    folder = tmp_path_factory.mktemp("facets")
    icosphere(2).write_ply(folder / "facets.ply")
    return synthesize(folder / "capture", SynthSettings(scene=str(folder / "facets.ply"), layout="octa:1",
                                                        size=(320, 240)), progress=False)


def _raycast_depth(mesh, view):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    rays_cam = view.camera.pixel_rays(view.camera.pixel_centers())
    dirs = rays_cam @ view.pose.R
    length = np.linalg.norm(dirs, axis=-1, keepdims=True)
    origin = np.broadcast_to(view.pose.center, dirs.shape)
    hit = scene.cast_rays(np.concatenate([origin, dirs / length], -1).astype(np.float32).reshape(-1, 6))
    return hit["t_hit"].numpy().reshape(view.depth.shape) / length[..., 0]


def test_octa1_capture_has_18_views_pycolmap_reads(torus):
    assert len(torus) == 18
    rec = pycolmap.Reconstruction(str(torus.root / "sparse"))
    assert rec.num_reg_images() == 18
    assert torus.metadata["complete"] is True
    assert (torus.root / "gt" / "mesh.ply").is_file() and (torus.root / "gt" / "scene.json").is_file()


@pytest.mark.parametrize("index", [0, 4, 11])
def test_depth_matches_independent_ray_casting_to_float32(torus, index):
    mesh = read_mesh(torus.root / "gt" / "mesh.ply")
    view = torus[index]
    z = _raycast_depth(mesh, view)
    both = view.mask & np.isfinite(z)
    rel = np.abs(view.depth[both] - z[both]) / z[both]
    print(f"view {index}: depth vs Open3D ray casting, median relative error {np.median(rel):.2e}")
    assert np.median(rel) < 1e-6
    assert np.mean(view.mask == np.isfinite(z)) > 0.998  # only silhouette pixels may disagree


def test_depth_maps_agree_across_views_to_float32_on_flat_faces(facets):
    r = depth_consistency(facets)
    print(f"facets: median relative reprojection residual {np.median(r):.2e} over {r.size} pixels")
    assert np.median(r) < 1e-6


def test_depth_maps_agree_across_views_on_the_torus(torus):
    r = depth_consistency(torus)
    print(f"torus {SMALL}: median relative reprojection residual {np.median(r):.2e} "
          f"(sub-pixel relief resampled bilinearly)")
    assert np.median(r) < 2e-3
    assert len(neighbour_pairs(torus)) >= 9


def test_normals_are_unit_face_the_camera_and_agree_with_depth(tmp_path):
    smooth = tmp_path / "smooth.ply"
    displaced_torus(relief=0.0).write_ply(smooth)
    capture = synthesize(tmp_path / "c", SynthSettings(scene=str(smooth), layout="octa:0", size=(320, 240)),
                         progress=False)
    angles = []
    for view in capture:
        n, m = view.normals, view.mask
        np.testing.assert_allclose(np.linalg.norm(n[m], axis=-1), 1, atol=1e-5)
        assert not np.any(n[~m])
        from capture import depth_to_points
        X = depth_to_points(view.camera, view.pose, view.depth)
        assert np.all(np.einsum("...i,...i->...", n[m], view.pose.center - X[m]) > 0)
        nd = normals_from_depth(view.camera, view.pose, view.depth)
        ok = m & (np.linalg.norm(nd, axis=-1) > 0)
        angles.append(np.degrees(np.arccos(np.clip(np.einsum("...i,...i->...", nd[ok], n[ok]), -1, 1))))
    angles = np.concatenate(angles)
    print(f"smooth torus: normals vs depth-derived normals, median {np.median(angles):.3f} deg")
    assert np.median(angles) < 0.5


def test_masks_and_background(torus):
    for view in torus:
        np.testing.assert_array_equal(view.mask, view.depth > 0)
        near_object = cv2.dilate(view.mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert not np.any(view.image[~near_object])  # black background (anti-aliased silhouettes aside)
        assert 0.05 < view.mask.mean() < 0.9


def test_rendering_at_given_cameras_reproduces_the_capture(torus, tmp_path):
    again = synthesize(tmp_path / "again", SynthSettings(scene="torus", cameras=str(torus.root / "sparse")),
                       progress=False)
    assert again.names == torus.names
    for a, b in zip(torus, again):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.depth, b.depth)


def test_a_second_run_resumes_without_rewriting(torus):
    before = {p: p.stat().st_mtime_ns for p in (torus.root / "images").iterdir()}
    synthesize(torus.root, SynthSettings(scene="torus", layout="octa:1", size=SMALL), progress=False)
    assert {p: p.stat().st_mtime_ns for p in (torus.root / "images").iterdir()} == before


def test_refuses_to_write_into_a_foreign_folder(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(CaptureError, match="not empty"):
        synthesize(tmp_path, SynthSettings(size=SMALL), progress=False)
    assert (tmp_path / "precious.txt").read_text() == "keep me"


def test_distorted_capture_is_consistent_with_its_camera_model(tmp_path):
    capture = synthesize(tmp_path, SynthSettings(scene="torus", layout="octa:0", size=SMALL,
                                                 photographic=Photographic(distortion=(-0.12, 0.02))),
                         progress=False)
    assert capture[0].camera.model == "OPENCV" and not capture[0].camera.is_pinhole
    mesh = read_mesh(tmp_path / "gt" / "mesh.ply")
    view = capture[1]
    z = _raycast_depth(mesh, view)  # rays through the distortion model
    both = view.mask & np.isfinite(z)
    rel = np.abs(view.depth[both] - z[both]) / z[both]
    print(f"distorted: depth vs ray casting median {np.median(rel):.2e}")
    assert np.median(rel) < 1e-3
    # resampling drops silhouette pixels whose four canvas neighbours are not all covered
    assert both.sum() > 0.9 * np.isfinite(z).sum()


def test_photographic_effects_are_deterministic_and_visible(tmp_path):
    fx = Photographic(noise=3.0, blur=0.7, exposure=0.2)
    a = synthesize(tmp_path / "a", SynthSettings(layout="octa:0", size=SMALL, photographic=fx), progress=False)
    b = synthesize(tmp_path / "b", SynthSettings(layout="octa:0", size=SMALL, photographic=fx), progress=False)
    clean = synthesize(tmp_path / "c", SynthSettings(layout="octa:0", size=SMALL), progress=False)
    np.testing.assert_array_equal(a[2].image, b[2].image)
    diff = np.abs(a[2].image.astype(int) - clean[2].image.astype(int))
    assert diff.mean() > 1.0
    gains = [a[i].image[a[i].mask].mean() / clean[i].image[clean[i].mask].mean() for i in range(6)]
    assert np.std(gains) > 0.02  # exposure varies per view


def test_unlit_shading_is_the_albedo(tmp_path):
    lit = synthesize(tmp_path / "lit", SynthSettings(layout="octa:0", size=SMALL), progress=False)
    unlit = synthesize(tmp_path / "unlit", SynthSettings(layout="octa:0", size=SMALL, shading=Shading(lit=False)),
                       progress=False)
    m = lit[0].mask
    assert unlit[0].image[m].mean() > lit[0].image[m].mean() * 1.2


def test_procedural_texture_is_rich_enough_for_sift(tmp_path):
    capture = synthesize(tmp_path, SynthSettings(layout="octa:0", size=(640, 480)), progress=False)
    top = capture[4]  # looking down at the whole ring
    gray = cv2.cvtColor(top.image, cv2.COLOR_RGB2GRAY)
    keypoints = cv2.SIFT_create().detect(gray, (top.mask * 255).astype(np.uint8))
    print(f"SIFT keypoints on a 640x480 torus view: {len(keypoints)} on {top.mask.sum()} object pixels")
    assert len(keypoints) > 800


@pytest.mark.parametrize("name,min_triangles", [("torus", 250_000), ("rock", 250_000), ("cluster", 100_000)])
def test_builtin_scenes_are_detailed_and_deterministic(name, min_triangles):
    a, _ = load_scene(name, seed=5)
    b, _ = load_scene(name, seed=5)
    c, _ = load_scene(name, seed=6)
    assert len(a.faces) >= min_triangles
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert not np.array_equal(a.vertices, c.vertices)
    assert 0.5 < a.bounding_sphere()[1] < 1.5


def test_rock_has_deep_concavities():
    rock, _ = load_scene("rock")
    r = np.linalg.norm(rock.vertices, axis=1)
    assert r.min() < 0.6 * r.max()


def test_cluster_objects_occlude_each_other(tmp_path):
    capture = synthesize(tmp_path, SynthSettings(scene="cluster", layout="octa:1", size=SMALL), progress=False)
    mesh = read_mesh(tmp_path / "gt" / "mesh.ply")
    triangles = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                          o3d.utility.Vector3iVector(mesh.faces))
    labels = np.asarray(triangles.cluster_connected_triangles()[0])
    assert len(np.unique(labels)) >= 4
    # occlusion: some pixels of one view are hidden in its neighbour (large residuals)
    r = reprojection_residuals(capture[0].camera, capture[0].pose, capture[0].depth,
                               capture[6].camera, capture[6].pose, capture[6].depth)
    assert np.mean(r > 0.05) > 0.02


def test_mesh_files_load_by_path(shared_data):
    mesh, info = load_scene(str(shared_data / "meshes" / "stanford-bunny.obj"))
    assert len(mesh.faces) > 60_000
    assert mesh.bounding_sphere()[1] == pytest.approx(1.0)
    assert info["normalization"]["scale"] > 0
    with pytest.raises(ValueError, match="not a built-in scene"):
        load_scene("teapot")
