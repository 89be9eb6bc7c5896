"""Closed conservative surfaces and proxies from depth maps, object masks, reference depth and
exposure gains: each against exact synthetic ground truth."""
from dataclasses import replace

import numpy as np
import pytest

from capture import Camera, CaptureError, Pose, read_capture
from capture.layouts import layout_poses
from capture.mesh import Mesh, read_mesh, surface_samples
from reconstruct.closure import ClosureOptions, DepthView, _depth_points, close_surface, manifold_check, support_plane
from reconstruct.masks import backdrop, mask_iou, silhouette, snap_to_image
from reconstruct.proxy import decimate_closed, proxy_lods
from reconstruct.reference import surface_depth
from sample_synthetic.scenes import icosphere
from sample_synthetic.synth import SynthSettings, synthesize


@pytest.fixture(scope="module")
def torus(tmp_path_factory):
    root = tmp_path_factory.mktemp("closure") / "torus"
    synthesize(root, SynthSettings(scene="torus", layout="octa:1", size=(160, 120)), progress=False)
    return read_capture(root)


def _views(capture, background=True):
    return [DepthView(v.name, v.camera, v.pose, v.depth, ~v.mask if background else None) for v in capture]


def _inside(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    return mesh.raycasting_scene().compute_signed_distance(points.astype(np.float32)).numpy() < 0


def test_exact_depth_closes_into_a_watertight_surface_near_the_truth(torus):
    mesh, stats = close_surface(_views(torus), ClosureOptions(voxels=96))
    gt = read_mesh(torus.root / "gt" / "mesh.ply")
    points, _ = surface_samples(gt, 20_000)
    distance = mesh.raycasting_scene().compute_distance(points.astype(np.float32)).numpy()
    print(f"closed: {stats['triangles']} triangles, GT samples to it: median {np.median(distance) / gt.diagonal:.5f}, "
          f"p99 {np.percentile(distance, 99) / gt.diagonal:.4f} of the diagonal")
    assert stats["watertight"] and manifold_check(mesh)["watertight"]
    assert not stats["support_plane"]["found"]  # views all around: no plane has every camera on one side
    # depth is sampled at the nearest pixel, whose footprint (0.9 voxel here at 160x120) bounds the accuracy
    assert np.median(distance) < 0.5 * stats["voxel"]
    assert np.percentile(distance, 99) < 1.5 * stats["voxel"]
    # the torus's hole is carved: its centre is outside
    assert not _inside(mesh, gt.bounding_sphere()[0][None])[0]


def test_space_no_view_carves_stays_inside():
    """Views from above only: the underside is never seen, so the closed surface keeps it solid."""
    sphere = icosphere(4)
    camera = Camera.from_fov(96, 96, 40.0)
    poses = [p for p in layout_poses("octa:1", 4.0) if p.center[2] > 0.5]  # upper views only
    views = [DepthView(f"v{i}", camera, pose, *_render(sphere, camera, pose)) for i, pose in enumerate(poses)]
    mesh, _ = close_surface(views, ClosureOptions(voxels=64))
    # the sphere's core, behind every depth map, is never carved (were unseen space free, the closed
    # surface would be a cap); it stays solid down to the region's floor (the seen points' box + margin)
    below = np.array([[0.0, 0.0, -0.4], [0.3, 0.1, -0.35]])
    beside = np.array([[1.5, 0.0, 0.3]])  # beside it, seen against the background
    assert _inside(mesh, below).all() and not _inside(mesh, beside).any()
    points, _ = surface_samples(sphere, 5000)
    seen_side = points[points[:, 2] > 0.2]
    distance = mesh.raycasting_scene().compute_distance(seen_side.astype(np.float32)).numpy()
    assert np.median(distance) < 0.02


def _render(mesh, camera, pose):
    depth, _ = surface_depth(mesh.with_normals(), camera, pose)
    return depth, depth <= 0


def _box_on_a_floor(rng, floor_like_the_box=False, upright=False, lit_around=False, plinth=0.0):
    """A bright unit cube standing on a large dark floor (z = 0; as bright and varied as the cube with
    `floor_like_the_box`), seen from a ring of cameras above: the views' depth and images, and the cube.
    `upright`: the scene turned so that the floor is a wall (x = 0) the cameras face, held level (up +z):
    a relief on a facade. `lit_around`: the floor lit brighter within 1.0 of the cube's axis (light
    thrown back by the cube, as on the temple's stand), out of the dark floor's colour. `plinth`: the cube
    on a slab 0.08 high, jutting out this far beyond it on every side (as bright as the cube)."""
    turn = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]) if upright else np.eye(3)  # +z -> +x
    corners = np.array([[x, y, z] for z in (0, 1) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], float)
    cube_faces = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                           [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    floor = np.array([[-4, -4, 0], [4, -4, 0], [-4, 4, 0], [4, 4, 0]], float)
    vertices, faces = np.concatenate([corners, floor]), np.concatenate([cube_faces, [[8, 9, 10], [9, 11, 10]]])
    if plinth:
        slab = corners * [1 + 2 * plinth, 1 + 2 * plinth, 0.08]
        vertices, faces = np.concatenate([vertices, slab]), np.concatenate([faces, cube_faces + len(vertices)])
    scene = Mesh(vertices @ turn.T, faces).with_normals()
    camera = Camera.from_fov(120, 90, 50.0)
    views = []
    for k in range(12):
        azimuth, elevation = 2 * np.pi * k / 12, np.radians(35 if k % 2 else 60)
        eye = 4.0 * np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
        pose = Pose.look_at(turn @ (eye + (0, 0, 0.5)), turn @ np.array([0, 0, 0.5]), up=(0, 0, 1))
        depth, _ = surface_depth(scene, camera, pose)
        v, u = np.nonzero(depth > 0)
        X = pose.inverse().apply(camera.unproject(np.stack([u + 0.5, v + 0.5], -1), depth[v, u].astype(np.float64)))
        image = np.zeros((90, 120, 3), np.uint8)
        floor_colours = rng.integers(0, 255, (len(v), 3)) if floor_like_the_box else rng.integers(20, 50, (len(v), 3))
        box_colours = rng.integers(0, 255, (len(v), 3)) if floor_like_the_box else rng.integers(150, 255, (len(v), 3))
        if lit_around:
            floor_colours = np.where((np.linalg.norm((X @ turn)[:, :2], axis=1) < 1.0)[:, None],
                                     rng.integers(100, 140, (len(v), 3)), floor_colours)
        image[v, u] = np.where(((X @ turn)[:, 2] > 1e-4)[:, None], box_colours, floor_colours)
        views.append(DepthView(f"v{k}", camera, pose, depth, None, image))
    return views, Mesh(corners @ turn.T, cube_faces)


def test_the_support_an_object_stands_on_is_carved_away_and_its_bottom_kept(rng):
    views, cube = _box_on_a_floor(rng)
    mesh, stats = close_surface(views, ClosureOptions(voxels=64))
    plane = stats["support_plane"]
    print(f"support plane: {plane}")
    assert plane["found"] and abs(plane["normal"][2]) > 0.999 and abs(plane["offset"]) < 0.01
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    assert np.all(np.abs(lo[:2] + 0.5) < 0.06) and np.all(np.abs(hi - (0.5, 0.5, 1)) < 0.06)  # the cube, no floor
    assert lo[2] < 0.03 < plane["band"]  # its bottom lies in the plane's band, kept by its colour
    # and nothing under it: the floor's exact depth makes it thin (a slab the band deep, before)
    assert plane["thickness"] < 0.1 * plane["band"] and lo[2] > -stats["voxel"]
    points, _ = surface_samples(cube, 5000)
    distance = mesh.raycasting_scene().compute_distance(points.astype(np.float32)).numpy()
    assert np.median(distance) < stats["voxel"]
    # without the plane the floor, seen by every view and hiding what is under it, closes with the cube
    floored, _ = close_surface(views, ClosureOptions(voxels=64, support_plane=False))
    assert np.ptp(floored.vertices[:, 0]) > 2


def test_a_support_lit_unevenly_is_carved_outside_the_object_s_footprint(rng):
    """The floor brighter around the cube than its colour model: colour keeps those pieces in the
    band, but no object lies in the band outside its footprint, so they are carved all the same."""
    views, _ = _box_on_a_floor(rng, lit_around=True)
    mesh, stats = close_surface(views, ClosureOptions(voxels=64))
    plane = stats["support_plane"]
    print(f"support plane: {plane}")
    assert plane["found"] and plane["colour"] is not None  # told by colour, and bounded by the footprint too:
    assert 1.0 <= plane["footprint_area"] < (1 + 2 * plane["band"]) ** 2 + 0.1  # the base grown by the band
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    reach = 0.5 + plane["band"] + 0.06  # the lit floor within the grown footprint stays (the old rule kept it to 0.95)
    assert np.all(np.abs(lo[:2]) < reach) and np.all(hi[:2] < reach) and abs(hi[2] - 1) < 0.06
    assert lo[2] < 0.05  # its bottom, inside the footprint, kept


def test_a_plinth_lower_than_the_band_is_kept_by_the_grown_footprint(rng):
    """The cube on a slab lower than the plane's band, jutting out 0.15 (under the band's height) beyond
    what stands above the band: its colour is the object's, and the footprint grown by the band holds it
    (grown by a cell only, as where colour cannot tell, its rim would be cut away)."""
    views, _ = _box_on_a_floor(rng, plinth=0.15)
    mesh, stats = close_surface(views, ClosureOptions(voxels=64))
    plane = stats["support_plane"]
    assert plane["found"] and plane["colour"] is not None and plane["band"] > 0.15  # lower and narrower than the band
    low = mesh.vertices[mesh.vertices[:, 2] < 0.08]
    print(f"band {plane['band']:.3f}; the slab's extent {low[:, :2].min(0)} .. {low[:, :2].max(0)}")
    assert np.all(low[:, :2].min(0) < -0.6) and np.all(low[:, :2].max(0) > 0.6)  # the slab reaches 0.65


def test_one_view_seeing_through_the_object_does_not_carve_it(torus):
    views = _views(torus, background=False)
    liar = views[0]
    views[0] = DepthView(liar.name, liar.camera, liar.pose, np.where(liar.depth > 0, liar.depth * 1.5, 0))
    mesh, _ = close_surface(views, ClosureOptions(voxels=80, free_votes=2))
    gt = read_mesh(torus.root / "gt" / "mesh.ply")
    points, normals = surface_samples(gt, 5000)
    inner = points - 0.03 * normals  # just under the true surface: must stay inside
    assert _inside(mesh, inner).mean() > 0.97


def test_without_a_background_model_pixels_far_from_depth_carve_but_holes_in_the_object_do_not(torus):
    """A textured background (no backdrop, no masks) where MVS found no depth but stray specks:
    pixels far from the object's depth carve with a share of the views that see into a voxel, the
    specks do not stop them, and holes punched in the object's depth (MVS's misses) do not carve."""
    rng = np.random.default_rng(3)
    gt = read_mesh(torus.root / "gt" / "mesh.ply")
    views = []
    for v in torus:
        depth = v.depth.copy()
        for _ in range(6):  # holes 3 px across, over the object and its rim
            r, c = rng.integers(0, depth.shape[0] - 3), rng.integers(0, depth.shape[1] - 3)
            depth[r:r + 3, c:c + 3] = 0
        background = np.argwhere(~v.mask)
        for r, c in background[rng.choice(len(background), 40, replace=False)]:  # stray matches at the object's depth
            depth[r:r + 2, c:c + 2] = np.median(v.depth[v.mask])
        views.append(DepthView(v.name, v.camera, v.pose, depth, None, empty_sees_through=True))
    mesh, stats = close_surface(views, ClosureOptions(voxels=80))
    assert stats["carving"]["empty_share"] == 0.3 and "retried" not in stats["carving"]
    points, normals = surface_samples(gt, 5000)
    assert _inside(mesh, points - 0.03 * normals).mean() > 0.97  # holes did not carve the object
    assert not _inside(mesh, points + 0.08 * normals).any()        # and the space around it is carved
    # the hole, seen through by the few views aimed through it and hidden behind the tube from the rest
    assert not _inside(mesh, gt.bounding_sphere()[0][None])[0]
    lo, hi = gt.vertices.min(0), gt.vertices.max(0)
    corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3)
    assert not _inside(mesh, corners).any()  # the corners of its box too, seen in front of nothing
    # without that evidence, what no view sees in front of the object is not carved: the corners
    boxed, _ = close_surface([replace(v, empty_sees_through=False) for v in views], ClosureOptions(voxels=80))
    assert _inside(boxed, corners).all()


def test_proxy_levels_are_watertight_and_a_broken_decimation_is_rejected(torus):
    closed, _ = close_surface(_views(torus), ClosureOptions(voxels=80))
    lods, failures = proxy_lods(closed, (100, 800))
    assert sorted(lods) == ["lod_100.ply", "lod_800.ply"]
    for name, (mesh, figures) in lods.items():
        assert figures["watertight"] and not figures["self_intersecting"] and manifold_check(mesh, True)["watertight"]
        assert abs(len(mesh.faces) - int(name[4:-4])) <= 0.25 * int(name[4:-4])
    assert lods["lod_800.ply"][1]["chamfer"] < lods["lod_100.ply"][1]["chamfer"] < 0.02
    # an open surface (a grid patch) cannot be decimated into a closed one: rejected with reasons
    v, u = np.mgrid[0:10, 0:10]
    verts = np.stack([u.ravel(), v.ravel(), np.zeros(100)], -1).astype(float)
    quads = (np.arange(9)[:, None] * 10 + np.arange(9)[None]).ravel()
    faces = np.concatenate([np.stack([quads, quads + 1, quads + 10], -1), np.stack([quads + 1, quads + 11, quads + 10], -1)])
    mesh, reasons = decimate_closed(Mesh(verts, faces), 40)
    assert mesh is None and reasons and all("boundary or non-manifold edges" in r for r in reasons)
    lods, failures = proxy_lods(Mesh(verts, faces), (40, 100))  # told at once, before any decimation
    assert lods == {} and all("not closed (boundary or non-manifold edges)" in r[0] for r in failures.values())


def test_the_proxy_error_budget_gives_the_smallest_closed_level_within_it():
    """--proxy-error (ReconstructOptions.proxy_error): lod_budget.ply is within the Chamfer budget
    (a fraction of the diagonal) and a level a third smaller is not; a budget <= 0 is refused."""
    from capture.mesh import surface_error
    from reconstruct.proxy import _SAMPLES

    sphere = icosphere(4)  # 5120 triangles
    budget = 0.004
    lods, _ = proxy_lods(sphere, (500,), error_budget=budget)
    assert sorted(lods) == ["lod_500.ply", "lod_budget.ply"]
    mesh, figures = lods["lod_budget.ply"]
    print(f"budget {budget}: {len(mesh.faces)} triangles, Chamfer {figures['chamfer']:.5f}")
    assert figures["chamfer"] <= budget and figures["watertight"] and not figures["self_intersecting"]
    coarser, _ = decimate_closed(sphere, int(len(mesh.faces) / 1.5))
    points, _ = surface_samples(sphere, _SAMPLES)
    assert surface_error(coarser, points, sphere, sphere.diagonal)["chamfer"] > budget
    assert len(mesh.faces) < len(lods["lod_500.ply"][0].faces)  # 420 here: 500 are more than it takes
    with pytest.raises(ValueError, match="budget must be positive"):
        proxy_lods(sphere, (500,), error_budget=0.0)


def test_a_support_as_textured_as_the_object_is_told_apart_by_the_object_s_footprint(rng):
    """A table as varied as the object on it: colour cannot tell them apart, so the plane's points
    outside where the object meets it are the support, and the object's bottom (inside) stays."""
    views, cube = _box_on_a_floor(rng, floor_like_the_box=True)
    mesh, stats = close_surface(views, ClosureOptions(voxels=64))
    plane = stats["support_plane"]
    print(f"support plane: {plane}")
    assert plane["found"] and plane["colour"] is None and "bounded_by_footprint" in plane
    assert 1.0 <= plane["footprint_area"] < 1.6  # the unit cube's base, grown by a cell
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    assert np.all(np.abs(lo[:2] + 0.5) < 0.12) and np.all(np.abs(hi - (0.5, 0.5, 1)) < 0.12)
    assert -stats["voxel"] < lo[2] < 0.05  # under the footprint too, the floor hides nothing of the cube


def test_a_wall_as_textured_as_its_relief_is_no_support():
    """The same scene turned upright, the cameras held level: the plane is a face of the object (a
    facade and its relief), which the footprint rule must not cut away."""
    views, _ = _box_on_a_floor(np.random.default_rng(5), floor_like_the_box=True, upright=True)
    points, colours = _depth_points(views)
    up = -np.mean([v.pose.R[1] for v in views], axis=0)
    plane, stats = support_plane(points, np.array([v.pose.center for v in views]), colours, up)
    print(stats)
    assert plane is None and "no floor under it" in stats["reason"] and stats["tilt_from_up_deg"] > 80


def test_closing_nothing_is_a_clear_error():
    from reconstruct.failure import CaptureFailure

    camera = Camera.from_fov(32, 32, 40.0)
    empty = [DepthView("a", camera, Pose.look_at((0, 0, 3), (0, 0, 0)), np.zeros((32, 32), np.float32))]
    with pytest.raises(CaptureFailure, match="closure: no depth is left inside the masks: no object to close"):
        close_surface(empty)


def test_backdrop_masks_a_uniform_background_and_holes_without_depth(rng):
    image = np.full((120, 160, 3), 12, np.uint8)
    image += rng.integers(0, 6, image.shape, dtype=np.uint8)          # sensor noise on a black sheet
    image[20:100, 30:130] = rng.integers(80, 255, (80, 100, 3))       # a textured object ...
    image[50:70, 70:90] = 10                                          # ... with a hole through it
    depth = np.zeros((120, 160), np.float32)
    depth[20:100, 30:130] = 2.0
    depth[50:70, 70:90] = 0
    truth = np.zeros((120, 160), bool)
    truth[20:100, 30:130] = True
    truth[50:70, 70:90] = False
    background = backdrop(image, depth)
    import cv2

    near_truth = cv2.dilate(truth.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert background is not None and not (background & truth).any()  # eroded: never bites into the object
    assert (background | near_truth).all()  # and misses only a safety band along the silhouettes
    assert backdrop(image, None)[60, 80] == False  # noqa: E712 (without depth, an enclosed region is kept)
    textured = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    assert backdrop(textured) is None


def test_snapping_moves_a_mask_onto_the_image_edges_within_its_band(rng):
    """A textured object on a textured background, its mask 3 px too wide on one side and 2 px short on
    another (a closed surface a voxel or two off): snapped onto the object's edges; a mask with nothing
    sure on one side is returned as it is."""
    h, w = 240, 320
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)          # a room's texture ...
    yy, xx = np.mgrid[0:h, 0:w]
    truth = (yy - 120) ** 2 / 60 ** 2 + (xx - 160) ** 2 / 90 ** 2 <= 1  # ... behind an ellipse
    image[truth] = rng.integers(20, 90, (truth.sum(), 3)) * np.array([1, 1.8, 0.6])  # darker, greener texture
    off = (yy - 120) ** 2 / 60 ** 2 + (xx - 163) ** 2 / 91 ** 2 <= 1      # shifted and stretched
    snapped = snap_to_image(image, off)
    print(f"snapping: IoU {mask_iou(off, truth):.3f} -> {mask_iou(snapped, truth):.3f}")
    assert mask_iou(off, truth) < 0.96 and mask_iou(snapped, truth) > 0.975
    far = (yy - 120) ** 2 / 40 ** 2 + (xx - 160) ** 2 / 60 ** 2 <= 1       # more than the band off
    assert (snap_to_image(image, far) <= truth).all()  # the band bounds the move: never beyond the truth here
    full = np.ones((h, w), bool)
    assert snap_to_image(image, full).all() and not snap_to_image(image, ~full).any()


def test_estimated_masks_match_the_truth(torus):
    """Carving from exact depth with a backdrop model (no GT masks): silhouettes against GT masks."""
    views = [DepthView(v.name, v.camera, v.pose, v.depth, backdrop(v.image, v.depth)) for v in torus]
    mesh, _ = close_surface(views, ClosureOptions(voxels=96))
    ious = [mask_iou(silhouette(mesh, v.camera, v.pose), v.mask) for v in torus]
    print(f"estimated masks: IoU min {min(ious):.3f}, mean {np.mean(ious):.3f}")
    assert min(ious) > 0.95


def test_surface_depth_is_the_capture_depth(torus):
    gt = read_mesh(torus.root / "gt" / "mesh.ply").with_normals()
    view = torus[3]
    depth, normals = surface_depth(gt, view.camera, view.pose)
    both = (depth > 0) & (view.depth > 0)
    assert mask_iou(depth > 0, view.depth > 0) > 0.99
    assert np.median(np.abs(depth[both] - view.depth[both]) / view.depth[both]) < 1e-5
    cos = np.einsum("hwc,hwc->hw", normals, view.normals)[both]
    assert np.median(cos) > 0.999


def test_exposure_gains_undo_per_view_gains(torus):
    from impostor.bake import exposure_gains, visibility_matrix
    from impostor.bundle import ReferenceView

    gt = read_mesh(torus.root / "gt" / "mesh.ply")
    points, normals = surface_samples(gt, 20_000)
    truth = np.array([[1.0, 1.0, 1.0], [1.25, 1.1, 0.9], [0.8, 0.85, 1.0]] * 6)
    views = []
    for v, gain in zip(torus, truth):
        color = np.clip(v.image[..., :3] * gain, 0, 255).astype(np.uint8)
        views.append(ReferenceView(v.name, v.camera, v.pose, color, v.depth, v.normals))
    vis = visibility_matrix(views, points, normals, 0.01)
    gains = exposure_gains(views, points, vis)
    recovered = gains * truth  # gain x truth is the same for every view up to the global exposure
    spread = recovered / recovered.mean(axis=0)
    print(f"gains recovered: worst relative error {np.abs(spread - 1).max():.4f}")
    assert np.abs(spread - 1).max() < 0.03
    assert np.allclose(np.exp(np.log(gains).mean(axis=0)), 1, atol=1e-9)


def test_smoothed_offsets_average_the_refinement_and_fill_its_holes():
    from reconstruct.reference import smoothed_offsets

    prior = np.full((20, 20), 2.0, np.float32)
    prior[:, :3] = 0  # off the object
    refined = np.where(np.arange(20)[None] % 2 == 0, 2.02, 1.98).astype(np.float32) * np.ones((20, 1), np.float32)
    refined[8:12, 8:12] = 0  # the sweep found nothing here
    refined[:, :3] = 0
    out = smoothed_offsets(prior, refined, 7)
    assert (out[:, :3] == 0).all()                              # no depth appears off the object
    assert np.abs(out[:, 8:17] - 2.0).max() < 0.005            # +-1 % alternating noise drops 4x or more ...
    assert np.abs(out[9, 9] - 2.0) < 0.005                      # ... and the hole takes its neighbours' offset
    step = smoothed_offsets(prior, np.where(prior > 0, 2.1, 0).astype(np.float32), 7)
    assert np.allclose(step[:, 3:], 2.1)                        # a consistent offset (relief) is kept whole


def test_reference_silhouettes_reach_the_mask_but_no_further():
    from reconstruct.reference import fit_to_mask

    depth = np.zeros((30, 30), np.float32)
    depth[10:20, 10:20] = 3.0
    normals = np.zeros((30, 30, 3), np.float32)
    normals[depth > 0] = (0, 0, 1)
    mask = np.zeros((30, 30), bool)
    mask[8:22, 8:22] = True      # two pixels wider than the surface's silhouette: filled
    mask[0:2, 0:2] = True        # far from any surface: not trusted
    d, n = fit_to_mask(depth, normals, mask)
    assert (d[8:22, 8:22] == 3.0).all() and (n[8:22, 8:22, 2] == 1).all()
    assert (d[0:2, 0:2] == 0).all() and (d[~mask] == 0).all()


def test_snapping_moves_a_closed_surface_onto_the_depth_and_keeps_it_closed():
    """A sphere of radius 1 snapped onto the depth of one of radius 1.01 seen from the octa:1 views
    lands on it (to the tessellation's error), stays watertight with the same faces; a depth farther
    than the tolerance is not followed."""
    from reconstruct.reference import ReferenceOptions, snap_to_depth

    sphere, bigger = icosphere(4), icosphere(4)
    bigger = Mesh(bigger.vertices * 1.01, bigger.faces).with_normals()
    camera = Camera.from_fov(128, 128, 40.0)
    views = [(camera, pose, surface_depth(bigger, camera, pose)[0]) for pose in layout_poses("octa:1", 4.0)]
    defaults = ReferenceOptions()
    limits = dict(tolerance=0.02, min_cos=0.5, reach=defaults.snap_reach, min_views=defaults.snap_views)
    snapped, figures = snap_to_depth(sphere, views, **limits)
    radius = np.linalg.norm(snapped.vertices, axis=1)
    print(f"snapped radius: median {np.median(radius):.5f}, spread {radius.min():.5f} .. {radius.max():.5f}")
    assert figures["vertices_seen"] == 1.0
    assert np.abs(np.median(radius) - 1.01) < 1e-3 and np.abs(radius - 1.01).max() < 3e-3
    assert (snapped.faces == sphere.faces).all() and manifold_check(snapped)["watertight"]
    far = [(c, p, d * 1.05) for c, p, d in views]  # 5 % behind: beyond the 2 % tolerance
    unmoved, figures = snap_to_depth(sphere, far, **limits)
    assert figures["vertices_seen"] == 0.0 and np.allclose(unmoved.vertices, sphere.vertices)


def test_masks_that_miss_the_surface_everywhere_leave_it_as_it_is():
    """Masks whose hull holds nothing of the surface (edited masks, masks of another object): the
    surface is kept, with the reason, instead of a marching cubes of an empty field (a ValueError)."""
    from capture import View
    from reconstruct.proxy import consistent_with_masks

    surface = icosphere(3).with_normals()
    camera = Camera.from_fov(64, 64, 40.0)
    views = []
    for i, pose in enumerate(layout_poses("octa:0", 4.0)):
        mask = np.zeros((64, 64), bool)
        mask[:2, :2] = True  # a corner: the object is elsewhere
        views.append(View(f"v{i}", camera, pose, mask=mask))
    kept, figures = consistent_with_masks(surface, views, cells=32)
    assert kept is surface and figures == {"skipped": "the masks' hull leaves nothing of the surface"}


def test_a_surface_short_of_the_masks_is_made_consistent_with_them_and_a_close_up_cuts_nothing_outside_its_frame():
    """An ellipsoid's masks from the octa:1 views and a surface 3 % smaller: consistent_with_masks
    dilates it by what its silhouettes lack and cuts it by the masks' hull, so its silhouettes match
    the masks; a close-up view that frames half the object does not carve the half it does not see."""
    from capture import View
    from reconstruct.proxy import consistent_with_masks

    base = icosphere(4)
    truth = Mesh(base.vertices * [1.0, 0.6, 0.4], base.faces).with_normals()
    surface = Mesh(truth.vertices * 0.97, truth.faces).with_normals()
    camera = Camera.from_fov(128, 128, 40.0)
    views = [View(f"v{i}", camera, pose, mask=silhouette(truth, camera, pose))
             for i, pose in enumerate(layout_poses("octa:1", 4.0))]
    close_up = Pose.look_at(np.array([0.5, -1.0, 0.0]), np.array([0.5, 0.0, 0.0]))  # a patch of its side
    views.append(View("close", camera, close_up, mask=silhouette(truth, camera, close_up)))
    assert views[-1].mask.mean() > 0.9 and views[-1].mask[:, 0].all()  # the object fills the frame, cut by it
    consistent, figures = consistent_with_masks(surface, views, cells=96)
    print(figures)
    assert manifold_check(consistent)["watertight"]
    assert 0.01 < figures["dilation"] < 0.05
    assert figures["mask_iou_surface"]["mean"] < 0.95 and figures["mask_iou_consistent"]["mean"] > 0.97
    far_side = surface_samples(truth, 2000)[0]
    far_side = far_side[far_side[:, 0] < -0.5]  # the half the close-up does not frame
    assert _inside(consistent, far_side * 0.95).mean() > 0.99  # were the unframed free, none would be
