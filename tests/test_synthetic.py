"""The synthetic ground truth is exact: depth against independent ray casting, depth maps
against each other, normals against depth, and renders reproducible at given cameras."""

import json
import subprocess
import sys
from dataclasses import replace

import cv2
import numpy as np
import open3d as o3d
import pycolmap
import pytest

from capture import Camera, CaptureError, normals_from_depth, reprojection_residuals, sample_bilinear
from capture.layouts import poses_from_directions, ring_directions
from capture.mesh import read_mesh
from photoimpostor.cli import _synth_settings, build_parser
from sample_synthetic.background import BACKGROUNDS, BackgroundRenderer, fit_background
from sample_synthetic.render import Shading, _box_downsample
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


# --- backgrounds: only images/ show them, the ground truth stays the object's ---

BACKGROUND_SIZE = (128, 96)


@pytest.fixture(scope="module")
def backgrounds(tmp_path_factory):
    """The same torus capture with each background."""
    root = tmp_path_factory.mktemp("backgrounds")
    return {kind: synthesize(root / kind, SynthSettings(layout="octa:0", size=BACKGROUND_SIZE, background=kind),
                             progress=False)
            for kind in BACKGROUNDS if kind != "table"}  # octa:0 looks up from below: no table there


def _grown(mask, pixels):
    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * pixels + 1,) * 2, np.uint8)) > 0


def _shrunk(mask, pixels):
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * pixels + 1,) * 2, np.uint8)) > 0


def test_background_none_is_the_default_capture(torus):
    assert SynthSettings(background="none").describe() == SynthSettings().describe()
    before = {p: p.stat().st_mtime_ns for p in (torus.root / "images").iterdir()}
    synthesize(torus.root, SynthSettings(scene="torus", layout="octa:1", size=SMALL, background="none"),
               progress=False)
    assert {p: p.stat().st_mtime_ns for p in (torus.root / "images").iterdir()} == before  # resumed


@pytest.mark.parametrize("kind", ["room", "turntable"])
def test_background_shows_only_in_the_images_outside_the_object(backgrounds, kind):
    plain, capture = backgrounds["none"], backgrounds[kind]
    assert capture.metadata["settings"]["background"] == kind
    assert (capture.root / "gt" / "mesh.ply").read_bytes() == (plain.root / "gt" / "mesh.ply").read_bytes()
    for a, b in zip(plain, capture):
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.normals, b.normals)
        np.testing.assert_array_equal(a.mask, b.mask)
        inside = _shrunk(a.mask, 2)  # beyond the anti-aliased silhouette
        np.testing.assert_array_equal(a.image[inside], b.image[inside])
        outside = ~_grown(a.mask, 1)
        gray = cv2.cvtColor(b.image, cv2.COLOR_RGB2GRAY)[outside]
        assert np.mean(gray > 0) > 0.99 and gray.std() > 25  # textured everywhere behind the object


def test_background_blends_into_the_silhouette_without_a_black_fringe(backgrounds):
    for plain, view in zip(backgrounds["none"], backgrounds["room"]):
        rim = view.mask & ~_shrunk(view.mask, 1)  # object pixels partly covering the background
        lift = view.image[rim].astype(int) - plain.image[rim].astype(int)
        print(f"{view.name}: silhouette pixels lifted by the background by {lift.mean():.1f} levels on average")
        assert lift.min() >= 0 and lift.mean() > 3


def test_turntable_background_is_the_same_in_every_view(backgrounds):
    views = list(backgrounds["turntable"])
    for a, b in zip(views, views[1:]):
        shared = ~_grown(a.mask, 1) & ~_grown(b.mask, 1)
        assert shared.mean() > 0.3
        np.testing.assert_array_equal(a.image[shared], b.image[shared])


def test_room_background_differs_between_views(backgrounds):
    a, b = backgrounds["room"][0], backgrounds["room"][1]
    shared = ~_grown(a.mask, 1) & ~_grown(b.mask, 1)
    assert np.abs(a.image[shared].astype(int) - b.image[shared].astype(int)).mean() > 20


def _room_points(camera, pose, background, radius):
    """Where the rays of `camera`'s pixels leave a sphere of `radius` around the room center (world)."""
    d = camera.pixel_rays(camera.pixel_centers()) @ pose.R
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = pose.center - np.asarray(background.center)
    b = d @ o
    return pose.center + (-b + np.sqrt(b * b - (o @ o - radius ** 2)))[..., None] * d


def test_room_is_a_static_scene_consistent_with_the_poses():
    camera, supersample = Camera.from_fov(160, 120, 50), 4
    a, b = poses_from_directions(ring_directions(24, [20]), 3.3)[:2]  # 15 degrees apart
    room = fit_background("room", np.zeros(3), 1.0, np.array([a.center, b.center]))
    renderer = BackgroundRenderer(room)
    fine = camera.scaled(supersample)
    image_a, image_b = (_box_downsample(renderer.render(fine, pose), supersample) for pose in (a, b))
    renderer.release()

    def median_error(radius):  # view a's pixels on a sphere of `radius`, looked up in view b
        uv, _ = camera.project(b.apply(_room_points(camera, a, room, radius)))
        seen = sample_bilinear(image_b, uv)
        ok = np.isfinite(seen).all(axis=-1)
        assert ok.mean() > 0.5
        return np.median(np.abs(seen[ok] - image_a[ok]))

    error, wrong = median_error(room.extent), median_error(0.8 * room.extent)
    print(f"room reprojected between views 15 deg apart: median color error {error:.4f} (radius 20 % off: {wrong:.4f})")
    assert error < 0.02 and error < 0.2 * wrong


def test_room_encloses_every_camera():
    center = np.zeros(3)
    assert fit_background("none", center, 1.0, np.ones((1, 3))) is None
    assert fit_background("room", center, 1.0, np.array([[3.3, 0, 0]])).extent == pytest.approx(5.0)
    far = fit_background("room", center, 1.0, np.array([[0, 0, 3.3], [0, 10.0, 0]]))
    assert far.extent >= 1.5 * 10.0
    with pytest.raises(ValueError, match="background 'forest'"):
        fit_background("forest", center, 1.0, np.ones((1, 3)))


def test_a_table_top_under_the_object_and_close_views_that_cut_it(tmp_path):
    """background 'table' with layout close:N: the ground truth stays the object's; the table top is a
    static plane at the object's lowest point (its pixels reproject between views); every other view
    is close enough that the object leaves its frame."""
    settings = SynthSettings(layout="close:6", size=BACKGROUND_SIZE)
    plain = synthesize(tmp_path / "plain", settings, progress=False)
    table = synthesize(tmp_path / "table", replace(settings, background="table"), progress=False)
    scene = json.loads((table.root / "gt" / "scene.json").read_text())["background"]
    assert scene["kind"] == "table" and scene["table_z"] == pytest.approx(read_mesh(table.root / "gt" / "mesh.ply")
                                                                           .vertices[:, 2].min())
    cut = []
    for a, b in zip(plain, table):
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.mask, b.mask)
        border = np.concatenate([a.mask[0], a.mask[-1], a.mask[:, 0], a.mask[:, -1]])
        cut.append(bool(border.any()))
    assert cut == [False, True] * 3

    a, b = table[0], table[2]  # two framed views: table points of a, looked up in b where b sees them too

    def median_error(height):  # view a's pixels on the plane z = height, looked up in view b
        d = a.camera.pixel_rays(a.camera.pixel_centers()) @ a.pose.R
        points = a.pose.center + ((height - a.pose.center[2]) / d[..., 2])[..., None] * d
        on_table = (d[..., 2] < 0) & (np.linalg.norm(points[..., :2] - np.array(scene["center"][:2]), axis=-1)
                                      < scene["table_radius"]) & ~_grown(a.mask, 2)
        uv, z = b.camera.project(b.pose.apply(points))
        seen = sample_bilinear(b.image.astype(np.float32) / 255, uv)
        ok = on_table & np.isfinite(seen).all(axis=-1) & (z > 0)
        ok[ok] &= ~_grown(b.mask, 2)[np.clip(uv[ok][:, 1].astype(int), 0, 95), np.clip(uv[ok][:, 0].astype(int), 0, 127)]
        assert ok.sum() > 500
        return np.median(np.abs(seen[ok] - a.image[ok] / 255))

    error, wrong = median_error(scene["table_z"]), median_error(scene["table_z"] - 0.1)
    print(f"table reprojected between views: median colour error {error:.4f} (0.1 lower: {wrong:.4f})")
    assert error < 0.03 and error < 0.3 * wrong
    with pytest.raises(ValueError, match="camera\\(s\\) at or below the table top"):
        fit_background("table", np.zeros(3), 1.0, np.array([[0, 0, 3.0], [0, 0, -3.0]]), lowest_z=-0.5)


def test_distorted_images_show_the_background_to_their_borders(tmp_path):
    capture = synthesize(tmp_path, SynthSettings(layout="octa:0", size=BACKGROUND_SIZE, background="room",
                                                 photographic=Photographic(distortion=(-0.12, 0.02))),
                         progress=False)
    view = capture[0]
    border = np.ones(view.mask.shape, bool)
    border[1:-1, 1:-1] = False
    assert np.all(view.image[border & ~view.mask].max(axis=-1) > 0)


def test_synth_cli_documents_and_passes_the_background():
    help_text = subprocess.run([sys.executable, "-m", "photoimpostor", "synth", "--help"], capture_output=True,
                               text=True, check=True).stdout
    assert "--background {none,room,turntable,table}" in help_text
    args = build_parser().parse_args(["synth", "--background", "turntable", "--out", "unused"])
    assert _synth_settings(args).background == "turntable"
