"""The plane-sweep MVS against exact answers: textured planes seen by homography-warped views."""
import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from capture import Pose
from reconstruct.mvs import MIN_PLANES, MvsOptions, _box, consistency_votes, epipolar_span, plane_sweep, sweep_planes

W, H = 160, 120
K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])


@pytest.mark.parametrize("window,shape", [(3, (2, 1, 23, 31)), (7, (2, 3, 23, 31)), (11, (1, 2, 23, 31)),
                                          (11, (1, 3, 5, 40)), (9, (2, 1, 30, 9)), (5, (1, 1, 3, 3))])
def test_box_filter_is_the_border_clipped_mean(window, shape, rng):
    """Also where the window is wider than an axis (small pyramid levels)."""
    x = torch.from_numpy(rng.random(shape).astype(np.float32))
    expected = F.avg_pool2d(x, window, stride=1, padding=window // 2, count_include_pad=False)
    assert torch.allclose(_box(x, window), expected, atol=1e-5)


def _plane_views(rng, normal, distance, offsets):
    """A textured plane n.x = d (world) and cameras at `offsets` around (0, 0, -3) looking at the
    origin; each view is the texture mapped through the exact plane-induced homography, with the
    reference's true depth."""
    texture = cv2.GaussianBlur(rng.random((512, 512)).astype(np.float32), (0, 0), 1.2)
    texture = (texture - texture.min()) / np.ptp(texture)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u_axis = np.cross(n, [0, 1.0, 0])
    u_axis /= np.linalg.norm(u_axis)
    v_axis = np.cross(n, u_axis)
    origin = n * distance
    scale = 256 / 2.5  # texture pixels per world unit; the texture spans 5 x 5 units
    # plane point of texture pixel (a, b): origin + (a - 256)/scale u + (b - 256)/scale v
    T = np.column_stack([u_axis / scale, v_axis / scale, origin - 256 / scale * (u_axis + v_axis)])
    views = []
    for offset in offsets:
        pose = Pose.look_at(np.array([offset[0], offset[1], -3.0]), np.zeros(3), up=np.array([0, -1.0, 0]))
        H_tex_to_img = K @ (pose.R @ T + np.outer(pose.t, [0, 0, 1]))
        # OpenCV's pixel centres are integers, ours at +0.5: shift both sides
        shift = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])
        image = cv2.warpPerspective(texture, shift @ H_tex_to_img @ np.linalg.inv(shift), (W, H),
                                    flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT)
        v, u = np.mgrid[0:H, 0:W] + 0.5
        rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        # ray from the centre C: X = C + s R^T ray; n.X = d -> s; depth z = s (ray has z = 1)
        world_rays = pose.R.T @ rays
        s = (distance - n @ pose.center) / (n @ world_rays)
        views.append((image, pose, s.reshape(H, W).astype(np.float32)))
    return views


@pytest.mark.parametrize("normal", [(0, 0, -1.0), (0.5, 0.0, -1.0), (0.0, -0.6, -1.0)])
def test_plane_sweep_recovers_fronto_parallel_and_slanted_planes(rng, normal):
    views = _plane_views(rng, normal, -0.2 if normal[2] < 0 else 0.2,
                         [(0, 0), (0.6, 0), (-0.6, 0), (0, 0.6), (0, -0.6)])
    (ref, pose, truth), others = views[0], views[1:]
    depth, confidence = plane_sweep(ref, K, pose.R, pose.t, [(im, K, p.R, p.t) for im, p, _ in others],
                                    truth.min() * 0.7, truth.max() * 1.3, MvsOptions(planes=64),
                                    device=torch.device("cpu"))
    inner = np.zeros_like(truth, bool)
    inner[12:-12, 12:-12] = True  # the border lacks neighbour coverage
    valid = (depth > 0) & inner
    relative = np.abs(depth[valid] - truth[valid]) / truth[valid]
    print(f"plane {normal}: valid {valid.sum() / inner.sum():.3f}, median relative error {np.median(relative):.2e}")
    assert valid.sum() > 0.9 * inner.sum()
    assert np.median(relative) < 2e-3 and np.percentile(relative, 95) < 1e-2
    assert np.all(confidence[depth > 0] >= MvsOptions().min_ncc) and np.all(confidence[depth == 0] == 0)


@pytest.mark.parametrize("band_rows", [1, 7, 40])
def test_scores_in_bands_of_rows_equal_those_of_the_whole_image(rng, monkeypatch, band_rows):
    """Each band carries its windows' margin: bands thinner than the window (1, 7 rows against 9) and
    a last band shorter than the rest (120 = 2 x 40 + 40, 7 x 17 + 1) give the same ZNCC."""
    from reconstruct import mvs

    views = _plane_views(rng, (0.5, 0.0, -1.0), -0.2, [(0, 0), (0.6, 0), (-0.6, 0)])
    (ref, pose, truth), others = views[0], views[1:]
    stereo = mvs._Stereo(ref, K, pose.R, pose.t, [(im, K, p.R, p.t) for im, p, _ in others], 9, torch.device("cpu"))
    planes = torch.linspace(1 / 4.0, 1 / 2.0, 5)[:, None]
    per_pixel = torch.from_numpy(1 / truth.reshape(1, -1).astype(np.float32)) * torch.linspace(0.98, 1.02, 3)[:, None]
    monkeypatch.setattr(mvs, "_BAND_PIXELS", 10 ** 9)
    whole = [stereo.scores(inverse, 2) for inverse in (planes, per_pixel)]
    monkeypatch.setattr(mvs, "_BAND_PIXELS", band_rows * W)
    banded = [stereo.scores(inverse, 2) for inverse in (planes, per_pixel)]
    for a, b in zip(whole, banded):  # to float32 rounding of the running sums, longer over the whole image
        assert a.shape == b.shape and torch.allclose(a, b, atol=2e-4)
        assert torch.equal(a[:, :band_rows], b[:, :band_rows])  # the first band's sums are the same numbers


def test_untextured_views_give_no_depth(rng):
    flat = np.full((H, W), 0.5, np.float32)
    pose = Pose.look_at(np.array([0, 0, -3.0]), np.zeros(3), up=np.array([0, -1.0, 0]))
    other = Pose.look_at(np.array([0.5, 0, -3.0]), np.zeros(3), up=np.array([0, -1.0, 0]))
    depth, confidence = plane_sweep(flat, K, pose.R, pose.t, [(flat, K, other.R, other.t)] * 2, 2.0, 4.0,
                                    MvsOptions(neighbours=2, best_of=2, planes=16), device=torch.device("cpu"))
    assert not depth.any() and not confidence.any()


def test_plane_sweep_rejects_bad_ranges_and_options():
    with pytest.raises(ValueError, match="near < far"):
        plane_sweep(np.zeros((8, 8), np.float32), K, np.eye(3), np.zeros(3), [], 2.0, 1.0)
    with pytest.raises(ValueError, match="window"):
        MvsOptions(window=4)
    with pytest.raises(ValueError, match="best_of"):
        MvsOptions(neighbours=2, best_of=3)
    with pytest.raises(ValueError, match="plane_pixels"):
        MvsOptions(plane_pixels=0)


def test_the_epipolar_span_of_a_sideways_baseline_is_its_disparity_range():
    """A neighbour shifted by b along x: every pixel's point moves f b (1/near - 1/far) pixels."""
    near, far, b = 2.0, 5.0, 0.3
    beside = [(K, np.eye(3), np.array([-b, 0, 0]))]
    span = epipolar_span(K, np.eye(3), np.zeros(3), (W, H), beside, near, far)
    assert span == pytest.approx(150 * b * (1 / near - 1 / far), rel=1e-12)
    behind = [(K, np.diag([1.0, -1, -1]), np.array([0, 0, 3.0]))]  # faces us from z = 3: `far` is behind it
    assert epipolar_span(K, np.eye(3), np.zeros(3), (W, H), beside + behind, near, far) == np.inf


@pytest.mark.parametrize("span,expected", [(1e4, 48), (4 * 30, 30), (4 * 30 + 1, 31), (10.0, MIN_PLANES),
                                           (np.inf, 48)])
def test_planes_follow_the_span_between_the_fewest_and_the_most(span, expected):
    assert sweep_planes(span, MvsOptions()) == expected  # one plane per 2 half-resolution pixels
    assert sweep_planes(span, MvsOptions(plane_pixels=None)) == 48
    assert sweep_planes(span, MvsOptions(planes=8)) == min(expected, 8)


def test_consistency_votes_count_agreement_and_free_space_violations(rng):
    views = _plane_views(rng, (0, 0, -1.0), -0.2, [(0, 0), (0.6, 0)])
    (_, pose_a, depth_a), (_, pose_b, depth_b) = views
    probe = depth_a.copy()
    probe[60, 80] *= 0.8   # in front of the plane: B sees the plane behind it -> a violation
    probe[60, 40] *= 1.2   # behind the plane: occluded for B -> no vote either way
    support, against = consistency_votes(probe, K, pose_a.R, pose_a.t, [(depth_b, K, pose_b.R, pose_b.t)], 0.01)
    assert against[60, 80] == 1 and support[60, 80] == 0
    assert against[60, 40] == 0 and support[60, 40] == 0
    agree = support[20:100, 20:100]
    assert agree.mean() > 0.95 and against[20:100, 20:100].sum() == 1


def test_views_of_the_same_file_name_in_two_folders_keep_two_depth_maps(tmp_path):
    from reconstruct.mvs import filtered_depth_path, photometric_paths

    a, b = photometric_paths(tmp_path, "left/x.png"), photometric_paths(tmp_path, "right/x.png")
    assert len({*a, *b}) == 4  # a resume must never take another view's depth for its own
    assert photometric_paths(tmp_path, "x.png") == (tmp_path / "mvs" / "x.depth.npy",
                                                    tmp_path / "mvs" / "x.confidence.npy")  # old folders resume
    assert filtered_depth_path(tmp_path, "left/x.png") != filtered_depth_path(tmp_path, "right/x.png")


def _ring_model(points, angles_deg, shared=None, image_ids=None, radius=5.0):
    """Cameras on a circle of `radius` about the z axis, looking at the origin (one per angle), named
    by their angle ('a000', 'a020', ...); each of `points` observed by every camera that frames it, or
    with `shared` ({image index: point indices}) by those cameras only."""
    from capture import Camera, Points3D, SparseModel

    camera = Camera.pinhole(150.0, 150.0, 80.0, 60.0, 160, 120)
    ids = image_ids or list(range(1, len(angles_deg) + 1))
    images = []
    for iid, angle in zip(ids, angles_deg):
        a = np.radians(angle)
        pose = Pose.look_at([radius * np.cos(a), radius * np.sin(a), 0.0], [0.0, 0.0, 0.0])
        images.append((iid, f"a{angle % 360:03.0f}", 1, pose))
    points = np.asarray(points, float).reshape(-1, 3)
    observations = []
    for index, (iid, _, _, pose) in enumerate(images):
        if shared is not None:
            seen = np.asarray(shared.get(index, []), int)
        else:
            uv, z = camera.project(pose.apply(points))
            with np.errstate(invalid="ignore"):
                seen = np.flatnonzero((z > 0) & np.all((uv >= 0) & (uv < [160, 120]), axis=1))
        observations += [(p, iid) for p in seen]
    observations = np.array(observations, np.int64).reshape(-1, 2)
    return SparseModel({1: camera}, images, Points3D(points, np.zeros((len(points), 3), np.uint8),
                                                     np.zeros(len(points)), observations))


def test_object_points_keep_what_most_views_frame_and_leave_a_background_out():
    from reconstruct.mvs import object_points

    rng = np.random.default_rng(5)
    torus_like = rng.uniform(-0.5, 0.5, (60, 3))  # framed by every camera of the ring
    # a wall behind the object as the cameras at 180 degrees see it: 200 points, more than the object's
    wall = np.column_stack([np.full(200, 20.0), rng.uniform(-8, 8, 200), rng.uniform(-5, 5, 200)])
    model = _ring_model(np.concatenate([torus_like, wall]), range(0, 360, 36), image_ids=list(range(20, 10, -1)))
    assert len(model.points.observations) > 10 * 60  # the wall is observed too
    kept = object_points(model)
    np.testing.assert_array_equal(kept.points.xyz, torus_like)
    # every observation still names its own point and an image that saw it
    before = {(tuple(model.points.xyz[p]), i) for p, i in model.points.observations if p < 60}
    after = {(tuple(kept.points.xyz[p]), i) for p, i in kept.points.observations}
    assert after == before and len(kept.points.observations) == 60 * 10
    assert kept.images == model.images and kept.cameras == model.cameras
    # no common field (fewer than 50 points framed by most views): every point stays
    sparse = _ring_model(np.concatenate([torus_like[:40], wall]), range(0, 360, 36))
    assert object_points(sparse) is sparse


def test_neighbours_share_the_most_points_at_a_usable_angle_then_the_nearest_axes():
    from reconstruct.mvs import select_neighbours

    rng = np.random.default_rng(6)
    points = rng.uniform(-0.1, 0.1, (400, 3))  # near the origin: triangulation angle ~ the cameras' angle
    # image 0 at 0 deg shares 30 points with 20 deg, 20 with 40, 10 with -30; 100 with 80 deg (too wide
    # for stereo, over 60) and 100 with 1 deg (too narrow, under 3)
    angles = [0, 20, 40, 80, 1, -30]
    counts = {1: 30, 2: 20, 3: 100, 4: 100, 5: 10}
    shared, start = {0: np.arange(260)}, 0
    for image, count in counts.items():
        shared[image] = np.arange(start, start + count)
        start += count
    model = _ring_model(points, angles, shared)
    assert select_neighbours(model, "a000", 3) == ["a020", "a040", "a330"]
    assert select_neighbours(model, "a000", 1) == ["a020"]
    # more asked than points vouch for: the rest by optical axis, within 90 deg and not under 3
    assert select_neighbours(model, "a000", 5) == ["a020", "a040", "a330", "a080"]
    alone = _ring_model(points, [0, 50, 10, 95], {})  # no shared points at all
    assert select_neighbours(alone, "a000", 3) == ["a010", "a050"]


def test_depth_range_spans_the_points_in_the_frustum_widened():
    from reconstruct.mvs import depth_range

    # image a180 stands at (-5, 0, 0) looking along +x: points on its axis at depths 4..6, two behind
    # it and two beside it, far outside its field of view
    on_axis = np.column_stack([np.linspace(-1, 1, 101), np.zeros(101), np.zeros(101)])
    model = _ring_model(np.concatenate([on_axis, [[-6, 0, 0], [-7, 0, 0], [0, 50, 0], [0.5, -50, 0]]]), [180, 90])
    near, far = depth_range(model, "a180")
    z1, z99 = 4.02, 5.98  # 1st and 99th percentiles of depths 4..6
    span = z99 - z1
    assert near == pytest.approx(z1 - 0.1 * span - 0.05 * z1, rel=1e-9)
    assert far == pytest.approx(z99 + 0.1 * span + 0.05 * z99, rel=1e-9)
    # no points: the depth of the point nearest every optical axis (the origin, 5 away), +- half
    empty = _ring_model(np.zeros((0, 3)), [180, 90, 0])
    assert depth_range(empty, "a180") == pytest.approx((2.5, 7.5), rel=1e-9)
    assert depth_range(_ring_model(np.zeros((0, 3)), [180]), "a180") is None  # one view: no common centre


def test_coverage_views_take_the_views_that_add_most_then_spread_the_rest():
    from reconstruct.mvs import coverage_views

    # names in angle order, image ids the other way round: rows follow the names, not the ids
    shared = {0: np.arange(60), 1: np.arange(40, 100), 2: np.arange(30), 3: []}
    model = _ring_model(np.zeros((100, 3)), [0, 10, 20, 180], shared, image_ids=[4, 3, 2, 1])
    assert coverage_views(model, None) == coverage_views(model, 4) == ["a000", "a010", "a020", "a180"]
    assert coverage_views(model, 1) == ["a000"]
    assert coverage_views(model, 2) == ["a000", "a010"]  # 60 new points, then 40 new + 20 seen twice
    assert coverage_views(model, 3) == ["a000", "a010", "a020"]  # a180 adds nothing, a020 some redundancy
    # one view vouched for by the points: the next is the one facing farthest from it
    alone = _ring_model(np.zeros((10, 3)), [0, 10, 20, 180], {0: np.arange(10)})
    assert coverage_views(alone, 2) == ["a000", "a180"]


def test_refine_around_sweeps_the_box_of_its_prior_to_the_depths_of_the_whole_photo(rng):
    """refine_around crops the reference to its prior's pixels and their windows' reach: the same
    depths and scores as the sweep of the whole photo (to float32 rounding of the box sums), nothing
    outside the prior."""
    from reconstruct.mvs import _sweep_around, refine_around

    views = _plane_views(rng, (0.5, 0.0, -1.0), -0.2, [(0, 0), (0.6, 0), (-0.6, 0), (0, 0.6), (0, -0.6)])
    (ref, pose, truth), others = views[0], views[1:]
    neighbours = [(im, K, p.R, p.t) for im, p, _ in others]
    prior = np.zeros_like(truth)
    prior[30:70, 50:110] = truth[30:70, 50:110] * 1.03
    options, cpu = MvsOptions(neighbours=4, best_of=2), torch.device("cpu")
    depth, score = refine_around(ref, K, pose.R, pose.t, neighbours, prior, 0.1, 21, options, device=cpu)
    whole_depth, whole_score = _sweep_around(ref, K, pose.R, pose.t, neighbours, prior, 0.1, 21, options, cpu)
    assert (depth > 0).sum() > 0.9 * (prior > 0).sum()
    assert ((depth > 0) != (whole_depth > 0)).sum() <= 2
    both = (depth > 0) & (whole_depth > 0)
    np.testing.assert_allclose(depth[both], whole_depth[both], rtol=1e-4)
    np.testing.assert_allclose(score[both], whole_score[both], atol=1e-4)
    assert not depth[prior == 0].any() and not score[prior == 0].any()
    assert not refine_around(ref, K, pose.R, pose.t, neighbours, np.zeros_like(prior), 0.1, 21, options, cpu)[0].any()


def test_refine_around_finds_the_depth_near_its_prior_and_nothing_beyond_its_span(rng):
    from reconstruct.mvs import refine_around

    views = _plane_views(rng, (0.5, 0.0, -1.0), -0.2, [(0, 0), (0.6, 0), (-0.6, 0), (0, 0.6), (0, -0.6)])
    (ref, pose, truth), others = views[0], views[1:]
    neighbours = [(im, K, p.R, p.t) for im, p, _ in others]
    prior = truth * 1.03  # 3 % off: inside a +-10 % span
    prior[:, :40] = 0     # no prior: no depth
    prior[:, 120:] = truth[:, 120:] * 1.5  # far beyond the span: the truth cannot be found
    depth, score = refine_around(ref, K, pose.R, pose.t, neighbours, prior, 0.1, 21,
                                 MvsOptions(neighbours=4, best_of=2), device=torch.device("cpu"))
    inner = np.zeros_like(truth, bool)
    inner[12:-12, 40:120] = True
    valid = (depth > 0) & inner
    relative = np.abs(depth[valid] - truth[valid]) / truth[valid]
    print(f"refine_around: valid {valid.sum() / inner.sum():.3f}, median relative error {np.median(relative):.2e}")
    assert valid.sum() > 0.9 * inner.sum() and np.median(relative) < 2e-3 and np.percentile(relative, 95) < 1e-2
    assert not depth[:, :40].any() and not score[:, :40].any()
    # beyond the span: mostly nothing (16 % of pixels kept, a wrong match that passed min_ncc), and
    # what is kept lies inside the span swept, never at the truth
    beyond = depth[:, 120:] > 0
    assert beyond.mean() < 0.25
    kept = depth[:, 120:][beyond] / prior[:, 120:][beyond]
    assert kept.min() >= 1 / 1.1 - 1e-4 and kept.max() <= 1 / 0.9 + 1e-4
    assert np.all(score[depth > 0] >= MvsOptions().min_ncc) and np.all(score[depth == 0] == 0)
    with pytest.raises(ValueError, match="odd"):
        refine_around(ref, K, pose.R, pose.t, neighbours, prior, 0.1, 20)
