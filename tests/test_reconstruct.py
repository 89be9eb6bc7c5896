"""The reconstruct pipeline end to end on a small synthetic capture, SfM on the real temple photos,
resuming, and bad input."""
import json
import shutil

import cv2
import numpy as np
import pytest

from capture import CaptureError, read_capture
from capture.mesh import read_mesh
from impostor.bake import bake
from reconstruct.closure import manifold_check
from capture.calibration import read_calibration
from reconstruct.evaluate import evaluate_reconstruction, pose_errors
from reconstruct.pipeline import ReconstructOptions, reconstruct
from reconstruct.sfm import SfmOptions, run_sfm

pytestmark = pytest.mark.slow  # end-to-end work: outside the fast tier (-m "not slow")

STAGES = ["sfm", "undistort", "depth", "closure", "reference", "fusion", "proxy"]


@pytest.fixture(scope="module")
def capture_dir(torus_work):
    return torus_work[0]


@pytest.fixture(scope="module")
def given(torus_work):
    return torus_work[1], torus_work[2]


def test_given_poses_pipeline_writes_the_work_layout_and_a_full_report(given):
    work, report = given
    assert report["poses"] == "given" and report["registered"] == 18 and not report["unregistered"]
    for name in STAGES:
        stage = report["stages"][name]
        assert stage["status"] == "done" and stage["wall_s"] > 0 and stage["peak_rss_mb"] > 50
    views = read_capture(work)  # sparse/ pinhole + undistorted images/, readable as a capture
    assert len(views) == 18 and all(v.camera.is_pinhole for v in views)
    assert all(v.has("depth") and v.depth.shape == (192, 256) and v.has("normals") and v.has("mask") for v in views)
    assert (work / "mesh" / "dense.ply").is_file() and (work / "mesh" / "closed.ply").is_file()
    assert manifold_check(read_mesh(work / "mesh" / "surface.ply"))["watertight"]  # snapped: still closed
    assert report["stages"]["closure"]["statistics"]["masks"] == "given"  # the capture has masks/
    assert sorted(p.name for p in (work / "proxy").glob("*.ply")) == ["lod_1200.ply", "lod_300.ply"]
    levels = report["stages"]["proxy"]["statistics"]["levels"]
    assert levels["lod_1200.ply"]["chamfer"] < levels["lod_300.ply"]["chamfer"]
    for name in levels:  # every level written is closed, and checked so on the file itself
        assert levels[name]["watertight"] and not levels[name]["self_intersecting"]
        assert manifold_check(read_mesh(work / "proxy" / name), self_intersection=True)["watertight"]


def test_given_poses_reconstruction_against_ground_truth(given, capture_dir):
    """One tight figure per stage, so that a regression fails, not only a breakage: each bound is 1.5x
    the error measured on this fixture (or the share measured less a margin), the figure beside it."""
    from reconstruct.evaluate import depth_errors

    work, report = given
    e = evaluate_reconstruction(work, capture_dir)
    print({k: v for k, v in e["depth"].items() if k != "per_view"}, e["mesh"])
    assert e["poses"]["relative_rotation_deg"]["max"] < 1e-6  # given poses are kept exactly
    assert abs(e["alignment"]["scale"] - 1) < 1e-9
    assert report["stages"]["sfm"]["statistics"]["points3D"] > 200  # sfm: 272 points triangulated
    # depth: the consistency-filtered MVS depth, median relative error 0.0034 on 67 % of the object's pixels
    stereo = depth_errors(work, read_capture(capture_dir), 1.0, stereo_only=True)
    print("MVS depth", {k: v for k, v in stereo.items() if k != "per_view"})
    assert stereo["median_abs_relative"] < 1.5 * 0.0034 and stereo["valid"] > 0.62
    # reference: 0.0021 on 99.9995 %
    assert e["depth"]["median_abs_relative"] < 1.5 * 0.0021 and e["depth"]["valid"] > 0.99
    assert e["masks"]["iou_min"] > 0.99  # closure: the given masks kept (1.0)
    print(f"closed surface Chamfer {e['closed_surface']['chamfer']:.5f}, snapped {e['snapped_surface']['chamfer']:.5f}")
    assert e["closed_surface"]["chamfer"] < 1.5 * 0.00353
    # snapped onto the reference depth, the closed surface comes nearer the truth: 0.00208
    assert e["snapped_surface"]["chamfer"] < min(1.5 * 0.00208, 0.9 * e["closed_surface"]["chamfer"])
    assert e["mesh"]["chamfer"] < 1.5 * 0.00208  # fusion: 0.00208
    assert e["proxy"]["lod_1200.ply"]["chamfer"] < 1.5 * 0.00328  # proxy: 0.00328
    assert e["proxy"]["lod_300.ply"]["chamfer"] < 1.5 * 0.00437  # 0.00437


def test_colmap_patch_match_where_cuda_exists_else_a_clear_refusal(given, capture_dir, tmp_path):
    """The baseline of the MVS benchmark: COLMAP's workspace from our WORK layout (on every machine),
    PatchMatch's depth judged like ours where pycolmap has CUDA, a refusal naming CUDA where not."""
    import pycolmap

    from reconstruct.evaluate import depth_errors
    from reconstruct.patch_match import patch_match_depth, prepare_workspace

    work = tmp_path / "work"
    for part in ("images", "sparse"):
        shutil.copytree(given[0] / part, work / part)
    ours = pycolmap.Reconstruction(work / "sparse")
    theirs = pycolmap.Reconstruction(prepare_workspace(work) / "sparse")
    assert {i.name: i.camera.params.tolist() for i in theirs.images.values()} == \
        {i.name: i.camera.params.tolist() for i in ours.images.values()}  # pinhole pictures kept as they are
    problems = (work / "colmap_mvs" / "stereo" / "patch-match.cfg").read_text().split()
    assert sorted(problems[::3]) == sorted(i.name for i in ours.images.values())  # "name", "__auto__,", "20"
    names = sorted(i.name for i in ours.images.values())[:3]
    if not pycolmap.has_cuda:
        with pytest.raises(CaptureError, match="CUDA"):
            patch_match_depth(work, names)
        return
    result = patch_match_depth(work, names)
    e = depth_errors(work, read_capture(capture_dir), 1.0, stereo_only=True)
    print(result["seconds_per_image"], {k: v for k, v in e.items() if k != "per_view"})
    assert len(e["per_view"]) == 3 and e["median_abs_relative"] < 0.01 and e["valid"] > 0.3


def test_a_reconstruction_bakes_into_an_impostor(given, capture_dir, tmp_path):
    from impostor.methods import RenderOptions
    from photoimpostor.heldout import score, synthetic_cases

    work, _ = given
    bundle = bake(work, tmp_path / "bundle", progress=False)
    assert len(bundle.views) == 18 and [abs(p.faces - n) <= 5 for p, n in zip(bundle.proxies, (300, 1200))] == [True] * 2
    # the bundle at 4 cameras midway between the views, against the scene rendered there: perpixel
    # 29.92 dB interior PSNR, mask IoU 0.969
    cases = synthetic_cases(capture_dir, work, tmp_path / "cases", count=4)
    (row,), _ = score(bundle, cases, [("perpixel", RenderOptions())])
    print(f"perpixel at 4 new cameras: {row['psnr_interior']:.2f} dB interior, IoU {row['iou']:.3f}")
    assert row["psnr_interior"] > 29.92 - 1.0 and row["iou"] > 0.969 - 0.01


def test_the_proxy_error_budget_adds_the_smallest_level_within_it(given, capture_dir, tmp_path):
    """--proxy-error through the pipeline: only the proxy stage runs again, and lod_budget.ply is the
    fewest triangles within the Chamfer budget (432 for 0.003, searched from the best level found; 742 from the
    whole surface every step; the 300 and 1200 levels: 0.0038, 0.0021)."""
    work = tmp_path / "work"
    shutil.copytree(given[0], work)
    budget = reconstruct(capture_dir, work, ReconstructOptions(proxy_faces=(300, 1200), proxy_error=0.003),
                         progress=False)
    assert [budget["stages"][n]["skipped"] for n in STAGES] == [True] * 6 + [False]
    levels = budget["stages"]["proxy"]["statistics"]["levels"]
    assert sorted(levels) == ["lod_1200.ply", "lod_300.ply", "lod_budget.ply"]
    assert levels["lod_budget.ply"]["chamfer"] <= 0.003 < levels["lod_300.ply"]["chamfer"]
    assert 300 < levels["lod_budget.ply"]["triangles"] < 1200 and (work / "proxy" / "lod_budget.ply").is_file()


def test_rerun_skips_what_is_up_to_date_and_redoes_what_changed(given, capture_dir, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(given[0], work)  # the shared reconstruction stays as it was
    stamp = (work / "depth" / "view_000.npy").stat().st_mtime_ns
    again = reconstruct(capture_dir, work, ReconstructOptions(proxy_faces=(300, 1200)), progress=False)
    assert all(again["stages"][name]["skipped"] for name in STAGES)
    assert (work / "depth" / "view_000.npy").stat().st_mtime_ns == stamp
    coarser = ReconstructOptions(proxy_faces=(300, 1200))
    coarser.fusion.voxels = 192
    changed = reconstruct(capture_dir, work, coarser, progress=False)
    assert [changed["stages"][n]["skipped"] for n in STAGES] == [True] * 5 + [False, False]
    assert changed["stages"]["fusion"]["statistics"]["options"]["voxels"] == 192


def test_a_failing_stage_keeps_what_came_before_and_the_rerun_resumes(capture_dir, tmp_path):
    work = tmp_path / "work"
    impossible = ReconstructOptions(depth_views=4, proxy_faces=(300,))
    impossible.mvs.min_ncc = 1.5  # no match can pass: every depth map is empty
    with pytest.raises(CaptureError, match="depth map is empty"):
        reconstruct(capture_dir, work, impossible, progress=False)
    report = json.loads((work / "report.json").read_text())  # the depth stage finished and found nothing
    assert report["stages"]["depth"]["status"] == "done" and "closure" not in report["stages"]
    assert report["failure"]["stage"] == "depth" and report["failure"]["next_steps"]
    assert (work / "sparse" / "images.txt").is_file() and len(list((work / "images").iterdir())) == 18
    finish = ReconstructOptions(depth_views=4, proxy_faces=(300,))
    finish.reference.passes = 1  # what is tested is the resume; one sweep finishes the run soonest
    resumed = reconstruct(capture_dir, work, finish, progress=False)
    assert resumed["stages"]["sfm"]["skipped"] and resumed["stages"]["undistort"]["skipped"]
    assert not resumed["stages"]["depth"]["skipped"] and len(resumed["depth_views"]) == 4


def test_sfm_on_the_temple_photographs_against_their_calibration(shared_data, temple_work):
    """The pipeline's own SfM (the shared temple reconstruction, poses estimated from the photos alone)
    against Middlebury's measured calibration."""
    from capture import read_model

    work, report = temple_work
    stats = report["stages"]["sfm"]["statistics"]
    truth = read_calibration(shared_data / "middlebury" / "templeSparseRing" / "templeSR_par.txt").model()
    e = pose_errors(read_model(work / "sfm" / "model"), truth)
    print(e["relative_rotation_deg"], stats["cameras"], stats["principal_point_refined"])
    # templeSR0011 is templeSR0001's viewpoint shot again, but not the same picture: screening keeps it
    assert stats["screened"] == [] and stats["registered"] == 16 and e["registered"] == 16
    assert e["relative_rotation_deg"]["median"] < 0.3


@pytest.mark.slow
def test_sfm_registers_the_weakly_textured_dino_with_its_intrinsics(shared_data, tmp_path):
    """dinoSparseRing: white plaster on black velvet, 16 views 22 degrees apart with an 11 degree field
    of view. Plain SIFT registers about half of it; the weak-texture attempt (lower DoG threshold, features
    kept off the backdrop) and the global fallback (agreeing with the incremental pieces) register all."""
    from capture import read_model
    from capture.calibration import read_calibration
    from reconstruct.sfm import SfmOptions, run_sfm

    folder = shared_data / "middlebury" / "dinoSparseRing"
    calibration = read_calibration(folder / "dinoSR_par.txt")
    names = sorted(p.name for p in folder.glob("*.png"))
    prior, _ = calibration.prior(names)
    stats = run_sfm(folder, names, tmp_path / "sfm", prior, "estimate", options=SfmOptions(fix_intrinsics=True),
                    progress=False)
    e = pose_errors(read_model(tmp_path / "sfm" / "model"), calibration.model())
    print(stats["weak_texture"], stats["mapper"], e["relative_rotation_deg"])
    assert stats["backdrop_masked"] == names and stats["weak_texture"]["kept"]
    assert e["registered"] >= 14 and e["relative_rotation_deg"]["median"] < 1.5


@pytest.mark.slow
def test_sfm_registers_the_dino_without_intrinsics_as_a_narrow_view(shared_data, tmp_path):
    """The same photos with nothing known of the camera: the first attempt self-calibrates a narrow view
    with radial distortion (registering 3/16, k = -1.7); again without distortion it registers more (7),
    the weak-texture retry and the global fallback then all, and the focal length comes out within 2 % of
    the measured one."""
    from capture import read_model
    from capture.calibration import read_calibration
    from reconstruct.sfm import NARROW_VIEW_DEG, run_sfm

    folder = shared_data / "middlebury" / "dinoSparseRing"
    calibration = read_calibration(folder / "dinoSR_par.txt")
    names = sorted(p.name for p in folder.glob("*.png"))
    stats = run_sfm(folder, names, tmp_path / "sfm", progress=False)
    model = read_model(tmp_path / "sfm" / "model")
    e = pose_errors(model, calibration.model())
    print(stats["narrow_view"], stats["weak_texture"], stats["cameras"], e["relative_rotation_deg"])
    narrow = stats["narrow_view"]
    assert narrow["tried"] and narrow["kept"] and narrow["field_of_view_deg"] < NARROW_VIEW_DEG
    assert narrow["registered_pinhole"] > narrow["registered_plain"]
    assert e["registered"] >= 14 and e["relative_rotation_deg"]["median"] < 0.5
    focal = np.mean(calibration.model().cameras[1].focal)  # fx 3310.4, fy 3325.5 px
    assert [c.model for c in model.cameras.values()] == ["SIMPLE_PINHOLE"]
    assert all(abs(c.focal[0] / focal - 1) < 0.02 for c in model.cameras.values())


def _images(folder, pictures):
    folder.mkdir(parents=True, exist_ok=True)
    for i, picture in enumerate(pictures):
        cv2.imwrite(str(folder / f"im_{i}.png"), picture)
    return folder


def test_bad_input_is_named(capture_dir, tmp_path, rng):
    with pytest.raises(CaptureError, match="at least two images.*im_0.png"):
        reconstruct(_images(tmp_path / "one", [np.zeros((64, 64), np.uint8)]), tmp_path / "w1", progress=False)

    corrupt = _images(tmp_path / "corrupt", [rng.integers(0, 255, (64, 64), dtype=np.uint8)] * 2)
    (corrupt / "im_1.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(CaptureError, match="unreadable or corrupt images: im_1.png"):
        reconstruct(corrupt, tmp_path / "w2", progress=False)

    blank = _images(tmp_path / "blank", [np.full((120, 160), 128, np.uint8)] * 3)
    with pytest.raises(CaptureError, match="SIFT features.*im_0.png, im_1.png, im_2.png"):
        reconstruct(blank, tmp_path / "w3", progress=False)
    assert (tmp_path / "w3" / "sfm" / "database.db").is_file()  # what was computed stays
    assert json.loads((tmp_path / "w3" / "report.json").read_text())["stages"]["sfm"]["status"] == "failed"

    noise = _images(tmp_path / "noise", [cv2.GaussianBlur(rng.integers(0, 255, (240, 320), dtype=np.uint8), (0, 0), 2)
                                         for _ in range(3)])
    with pytest.raises(CaptureError, match="no two images overlap"):
        reconstruct(noise, tmp_path / "w4", progress=False)

    same = _images(tmp_path / "same", [cv2.imread(str(capture_dir / "images" / "view_000.png"))] * 3)
    with pytest.raises(CaptureError, match="registered no images|registered [01] image"):
        reconstruct(same, tmp_path / "w5", progress=False)

    with pytest.raises(CaptureError, match="--poses given needs a capture"):
        reconstruct(_images(tmp_path / "plain", [np.zeros((8, 8), np.uint8)] * 2), tmp_path / "w6",
                    ReconstructOptions(poses="given"), progress=False)
    with pytest.raises(ValueError, match="poses must be one of"):
        ReconstructOptions(poses="guess")


def test_the_matcher_follows_the_capture():
    from reconstruct.sfm import choose_matcher

    auto = SfmOptions()
    assert choose_matcher(66, ordered=False, has_pose_priors=False, options=auto) == "exhaustive"
    assert choose_matcher(66, ordered=True, has_pose_priors=False, options=auto) == "exhaustive"  # short walk
    assert choose_matcher(200, ordered=True, has_pose_priors=False, options=auto) == "sequential"
    assert choose_matcher(1000, ordered=False, has_pose_priors=True, options=auto) == "spatial"
    assert choose_matcher(1000, ordered=False, has_pose_priors=False,
                          options=SfmOptions(vocab_tree="tree.bin")) == "vocabtree"
    assert choose_matcher(10, ordered=True, has_pose_priors=False,
                          options=SfmOptions(matcher="exhaustive")) == "exhaustive"
    with pytest.raises(ValueError, match="vocabulary tree"):
        SfmOptions(matcher="vocabtree")


def test_colmap_maps_on_the_threads_the_options_give():
    """One thread by default (multithreaded mapping gave the dino other points from run to run), every
    core where asked, and nothing else accepted."""
    from reconstruct.sfm import _global_options, _hierarchical_options, _incremental_options

    incremental = _incremental_options(SfmOptions())
    assert incremental.num_threads == incremental.mapper.num_threads == 1
    hierarchy = _hierarchical_options(incremental, SfmOptions())
    assert hierarchy.num_threads == hierarchy.num_workers == hierarchy.incremental_options.num_threads == 1
    assert hierarchy.incremental_options.random_seed == incremental.random_seed
    every_core = _global_options(True, SfmOptions(mapper_threads=-1))
    assert every_core.num_threads == every_core.mapper.num_threads == -1
    assert not every_core.mapper.bundle_adjustment.refine_focal_length
    for threads in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match=r"mapper_threads \(--mapper-threads\)"):
            SfmOptions(mapper_threads=threads)


def test_spatial_matching_from_given_poses(capture_dir, tmp_path):
    from capture import read_model

    src_names = sorted(p.name for p in (capture_dir / "images").iterdir())
    stats = run_sfm(capture_dir / "images", src_names, tmp_path, read_model(capture_dir / "sparse"), "given",
                    options=SfmOptions(matcher="spatial", spatial_neighbours=6), progress=False)
    assert stats["matcher"] == "spatial" and stats["registered"] == 18 and stats["points3D"] > 50
    import pycolmap

    db = pycolmap.Database.open(tmp_path / "database.db")
    pairs = db.num_matched_image_pairs()
    db.close()
    assert pairs <= 18 * 6 < 18 * 17 // 2  # only each image's 6 nearest were paired, not all 153 pairs


def test_undistortion_maps_invert_the_camera_distortion(rng):
    from capture import Camera
    from reconstruct.undistort import undistortion_maps

    camera = Camera("SIMPLE_RADIAL", 160, 120, np.array([150.0, 80.0, 60.0, -0.15]))
    pinhole = camera.to_pinhole()
    sharp = cv2.GaussianBlur(rng.random((120, 160)).astype(np.float32), (0, 0), 2.0)
    # the distorted photograph: each distorted pixel shows what its ray hits in the pinhole image
    v, u = np.mgrid[0:120, 0:160].astype(np.float64) + 0.5
    uv, _ = pinhole.project(camera.pixel_rays(np.stack([u, v], -1)))
    photo = cv2.remap(sharp, (uv[..., 0] - 0.5).astype(np.float32), (uv[..., 1] - 0.5).astype(np.float32),
                      cv2.INTER_CUBIC)
    map_x, map_y = undistortion_maps(camera)
    back = cv2.remap(photo, map_x, map_y, cv2.INTER_CUBIC)
    inner = (slice(20, 100), slice(25, 135))
    restored, distorted = np.abs(back[inner] - sharp[inner]).mean(), np.abs(photo[inner] - sharp[inner]).mean()
    print(f"mean error: distorted {distorted:.4f}, undistorted {restored:.4f}")
    assert restored < 0.01 * np.ptp(sharp) and restored < distorted / 4


@pytest.mark.slow
def test_an_object_on_a_table_as_textured_as_it_leaves_the_table_out_of_the_closed_surface(tmp_path):
    """synth --background table, layout close:12 (every other view cut by the frame), masks estimated:
    the support plane is found at the table top although colour cannot tell it from the torus, and the
    table (4 object radii across) stays out of the closed surface. (The issue's masks IoU >= 0.95 and
    Chamfer <= 1 % are not reached yet: the far views' MVS depth covers 25-43 % of the object.)"""
    from capture.mesh import read_mesh
    from sample_synthetic.synth import SynthSettings, synthesize

    capture = synthesize(tmp_path / "capture", SynthSettings(layout="close:12", size=(192, 144), background="table"),
                         progress=False)
    report = reconstruct(capture.root, tmp_path / "work", ReconstructOptions(masks="estimate", proxy_faces=(500,)),
                         progress=False)
    plane = report["stages"]["closure"]["statistics"]["support_plane"]
    table_z = json.loads((capture.root / "gt" / "scene.json").read_text())["background"]["table_z"]
    assert plane["found"] and "bounded_by_footprint" in plane and plane["normal"][2] > 0.999
    assert abs(-plane["offset"] / plane["normal"][2] - table_z) < plane["band"]
    truth = read_mesh(capture.root / "gt" / "mesh.ply").vertices
    closed = read_mesh(tmp_path / "work" / "mesh" / "closed.ply").vertices
    assert np.ptp(closed[:, :2], axis=0).max() < 1.5 * np.ptp(truth[:, :2], axis=0).max()
    assert closed[:, 2].min() > table_z - 2 * plane["band"]
