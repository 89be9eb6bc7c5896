"""The console script, in the exact forms the README and issues give."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from capture import read_capture


def run(*args, check=True):
    """The console script in a process of its own, as a user runs it."""
    proc = subprocess.run([sys.executable, "-m", "photoimpostor", *args, "-q"], capture_output=True, text=True)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def run_here(*args, check=True):
    """The same entry point (photoimpostor.cli.main) in this process: for the quick checks, which would
    otherwise spend most of their time importing torch and Open3D in a new interpreter."""
    import contextlib
    import io

    from photoimpostor.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([*args, "-q"] if args[-1] != "--help" else list(args))
        except SystemExit as e:  # argparse: --help and bad arguments
            code = e.code
    proc = subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_help_explains_each_subcommand():
    out = run("--help").stdout
    for command in ("synth", "demo"):
        assert command in out
    synth_help = run_here("synth", "--help").stdout
    for option in ("--scene", "--layout", "--cameras", "--size", "--out", "octa:K"):
        assert option in synth_help


def test_option_defaults_are_the_modules_own():
    """Each subcommand's parser takes its defaults from the option classes, so the CLI and the
    library cannot drift apart."""
    from impostor.methods import RenderOptions
    from photoimpostor.cli import _reconstruct_options, _render_options, build_parser
    from reconstruct.pipeline import ReconstructOptions

    parser = build_parser()
    for command in ("run", "reconstruct"):
        assert _reconstruct_options(parser.parse_args([command, "photos", "--out", "o"])) == ReconstructOptions()
    every_plane = _reconstruct_options(parser.parse_args(["run", "photos", "--out", "o", "--all-planes"])).mvs
    assert every_plane.plane_pixels is None and every_plane.planes == ReconstructOptions().mvs.planes
    assert _render_options(parser.parse_args(["render", "b", "--cameras", "c", "--out", "o"])) == RenderOptions()
    from photoimpostor.cli import _run_options
    from photoimpostor.run import RunOptions

    assert _run_options(parser.parse_args(["run", "photos", "--out", "o"])).methods == RunOptions.methods
    assert "texmesh" not in _run_options(parser.parse_args(["run", "photos", "--out", "o", "--no-texmesh"])).methods


def test_proxy_error_is_the_reconstruct_option_of_run_and_reconstruct():
    from photoimpostor.cli import _reconstruct_options, build_parser

    parser = build_parser()
    for command in ("run", "reconstruct"):
        options = _reconstruct_options(parser.parse_args([command, "photos", "--out", "o", "--proxy-error", "0.004"]))
        assert options.proxy_error == 0.004
        with pytest.raises(ValueError, match="--proxy-error must be a positive"):  # before any work, not at the proxy stage
            _reconstruct_options(parser.parse_args([command, "photos", "--out", "o", "--proxy-error", "0"]))


@pytest.mark.slow
def test_synth_layout_then_synth_at_its_cameras(tmp_path):
    run("synth", "--scene", "torus", "--layout", "octa:1", "--size", "96x72", "--out", str(tmp_path / "a"))
    assert pycolmap.Reconstruction(str(tmp_path / "a" / "sparse")).num_reg_images() == 18
    run("synth", "--scene", "torus", "--cameras", str(tmp_path / "a" / "sparse"), "--out", str(tmp_path / "b"))
    a, b = read_capture(tmp_path / "a"), read_capture(tmp_path / "b")
    for va, vb in zip(a, b):
        np.testing.assert_array_equal(va.image, vb.image)


@pytest.mark.slow
def test_demo_runs_the_whole_pipeline_and_leave_one_out_judges_it(tmp_path):
    out = run("demo", "--size", "160x120", "--layout", "octa:1", "--out", str(tmp_path)).stdout
    assert "18 views" in out and "median relative residual" in out
    for method in ("vdtm", "perpixel", "refine", "mesh", "texmesh"):
        assert f"demo: held-out, reconstruction: {method:>8}" in out and "exact depth" in out
    assert (tmp_path / "capture_preview.png").stat().st_size > 1000
    report = json.loads((tmp_path / "run" / "report" / "report.json").read_text())
    assert report["registered"] == 18 and set(report["held_out"]) == {"reconstruction",
                                                                      "exact depth (the synthetic capture's own)"}
    md = (tmp_path / "run" / "report" / "report.md").read_text()
    assert "| perpixel |" in md and "comparison_0.png" in md and (tmp_path / "run" / "report" / "comparison_0.png").is_file()
    assert "| texmesh |" in md and "- textured mesh (the `texmesh` baseline)" in md and report["bundle"]["texmesh"]["bytes"] > 0
    # each depth view's plane count, in the stage report and stated in the run's
    depth = report["reconstruct"]["stages"]["depth"]["statistics"]["views"]
    assert all(16 <= v["planes"] <= 48 for v in depth.values()) and "- depth: 18 views swept; " in md
    # render options measured on the bundle by leave-one-out, kept in it, and stated in the report
    from impostor.bundle import read_bundle
    from photoimpostor.heldout import spread_order
    from photoimpostor.tune import GRID, METHOD_CHOICES, view_counts

    tuning = report["tuning"]
    bundle = read_bundle(tmp_path / "run" / "bundle")
    lods = sorted(p.faces for p in bundle.proxies)
    assert {k: v for k, v in tuning["render_options"]["refine"].items() if k != "proxy_faces"} in GRID["refine"]
    assert all(tuning["render_options"][m]["proxy_faces"] in lods for m in METHOD_CHOICES)  # each method's LOD, tuned
    assert len(tuning["measured"]) == (len(GRID["refine"]) + 2) * len(lods)
    assert bundle.tuned == tuning["render_options"] and "render options tuned" in md
    # and the fewest reference views: counts tried in the same way, the bundle baked with those kept
    views = tuning["reference_views"]
    assert views["offered"] == 18 and len(bundle.views) == views["kept"] and "reference views kept" in md
    assert views["measured"] and {r["views"] for r in views["measured"]} <= set(view_counts(18))
    assert sorted(v.name for v in bundle.views) == sorted(set(spread_order(tmp_path / "run")) - set(views["left_out"]))
    # and the renderer drawn by default: measured in the same folds, stated in the report
    assert tuning["method"] in METHOD_CHOICES and bundle.method == tuning["method"] and "renderer chosen" in md
    # where the time went: every step of the run, the slow ones taken apart, adding up to the run's time
    steps = {t["step"]: t for t in report["time"]}
    assert list(steps)[-3:] == ["bake", "tuning", "held-out renders"] and "reference" in steps and "## Where the time goes" in md
    assert 0.8 * report["wall_s"] <= sum(t["seconds"] for t in report["time"]) <= report["wall_s"]
    assert {"pass 1 sweep", "pass 1 snap"} <= set(steps["reference"]["inside"]) and "proxies" in steps["bake"]["inside"]
    assert {"settings: bake", "settings: render"} <= set(steps["tuning"]["inside"])
    assert sum(steps["tuning"]["inside"].values()) <= steps["tuning"]["seconds"]
    # leave-one-out on the run's output: bundles without each photo, judged against it
    out = run("evaluate", str(tmp_path / "run"), "--leave-one-out", "1", "--json", str(tmp_path / "loo.json")).stdout
    loo = json.loads((tmp_path / "loo.json").read_text())
    assert len(loo["views"]) == 1 and {r["method"] for r in loo["results"]} == {"vdtm", "perpixel", "refine", "mesh",
                                                                                 "texmesh"}
    assert all(np.isfinite(r["psnr_interior"]) and 0 < r["iou"] <= 1 for r in loo["results"])
    assert "leave-one-out" in out
    assert not set(loo["views"]) & set(tuning["folds"])  # tuned on other photos than those scored
    for view in loo["views"]:
        manifest = json.loads((tmp_path / "run" / "leave_one_out" / view.replace(".png", "") / "manifest.json").read_text())
        assert view not in [v["name"] for v in manifest["views"]]  # the photo judged is not in its bundle
        textured = json.loads((tmp_path / "run" / "leave_one_out" / view.replace(".png", "") / "texmesh.json").read_text())
        assert view not in textured["photos"] and len(textured["photos"]) >= len(manifest["views"])  # nor in its texture
    p = run("evaluate", str(tmp_path / "run"), "--leave-one-out", "40", check=False)
    assert p.returncode == 2 and "--leave-one-out must be between 1 and" in p.stderr
    # run again: every stage, the bundle and its tuning reused, and reported as such
    run("run", str(tmp_path / "capture"), "--out", str(tmp_path / "run"))
    again = json.loads((tmp_path / "run" / "report" / "report.json").read_text())
    assert again["tuning"]["reused"] and again["tuning"]["render_options"] == tuning["render_options"]
    assert "reference views kept" in (tmp_path / "run" / "report" / "report.md").read_text()


def test_bad_arguments_name_the_parameter(tmp_path):
    p = run_here("synth", "--layout", "cube:2", "--out", str(tmp_path / "x"), check=False)
    assert p.returncode == 2 and "layout 'cube:2'" in p.stderr
    p = run_here("synth", "--cameras", str(tmp_path / "missing"), "--out", str(tmp_path / "y"), check=False)
    assert p.returncode == 2 and "missing" in p.stderr and "cameras.txt" in p.stderr
    p = run_here("synth", "--size", "640by480", "--out", str(tmp_path / "z"), check=False)
    assert p.returncode == 2 and "WIDTHxHEIGHT" in p.stderr
    p = run_here("synth", "--scene", str(tmp_path / "nope.obj"), "--out", str(tmp_path / "w"), check=False)
    assert p.returncode == 2 and "nope.obj: mesh file not found" in p.stderr
    p = run_here("run", str(tmp_path), "--out", str(tmp_path / "v"), "--views-tolerance", "-1", check=False)
    assert p.returncode == 2 and "--views-tolerance must be a non-negative" in p.stderr


def failed_run(out, *args):
    """`run` that cannot make an impostor: exit 2, the report written, its path on the last line; the
    report's failure section."""
    p = run_here("run", *args, "--out", str(out), check=False)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines()[-1] == f"photoimpostor run: report in {out / 'report' / 'report.md'}"
    assert "try:" in p.stderr
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["failure"]["next_steps"] and "What to try" in (out / "report" / "report.md").read_text()
    return p.stderr, report["failure"]


def test_photos_that_do_not_overlap_stop_at_sfm_with_a_report(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "photos").mkdir()
    for i in range(3):  # unrelated noise: features, and no pair that verifies
        cv2.imwrite(str(tmp_path / "photos" / f"p{i}.png"), rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
    stderr, failure = failed_run(tmp_path / "out", str(tmp_path / "photos"))
    assert failure["stage"] == "sfm" and "stopped at sfm:" in stderr
    assert set(failure["photos"]) == {"p0.png", "p1.png", "p2.png"}


@pytest.mark.slow
def test_a_minority_of_photos_registered_stops_at_sfm_with_a_report(tmp_path):
    """12 photos of a hand-held walk around the torus and 13 of noise: fewer than --min-registered's
    half of the 25 register, so the run stops at SfM naming the photos left out, rather than judging
    an impostor of part of what was photographed; --min-registered 0 goes on from the same SfM."""
    run_here("synth", "--scene", "torus", "--layout", "handheld:12", "--size", "320x240", "--out", str(tmp_path / "c"))
    photos = tmp_path / "photos"
    shutil.copytree(tmp_path / "c" / "images", photos)
    rng = np.random.default_rng(0)
    for i in range(13):
        cv2.imwrite(str(photos / f"noise_{i}.png"), rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
    # (all kept: beside noise, screening would set the walk's photos aside as the blurry ones)
    stderr, failure = failed_run(tmp_path / "out", str(photos), "--keep-all-photos")
    registered = json.loads((tmp_path / "out" / "report.json").read_text())["registered"]
    assert failure["stage"] == "sfm" and 2 <= registered <= 12
    assert f"only {registered} of 25 photos registered" in failure["reason"] and "--min-registered 0" in stderr
    assert {f"noise_{i}.png" for i in range(13)} <= set(failure["photos"]) and len(failure["photos"]) == 25 - registered
    assert "calibration" in failure["next_steps"][0]  # no intrinsics were given
    p = run_here("reconstruct", str(photos), "--out", str(tmp_path / "out"), "--min-registered", "0",
                 "--keep-all-photos", "--depth-views", "4", "--proxy-faces", "300", "--reference-passes", "1",
                 check=False)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["stages"]["sfm"]["skipped"] and report["registered"] == registered  # the same SfM, gone on from
    assert report["failure"] is None or report["failure"]["stage"] != "sfm", p.stderr


def test_views_without_neighbours_stop_at_depth_with_a_report(tmp_path):
    run_here("synth", "--scene", "torus", "--layout", "ring:2@20", "--size", "128x96", "--out", str(tmp_path / "c"))
    stderr, failure = failed_run(tmp_path / "out", str(tmp_path / "c"))
    assert failure["stage"] == "depth" and "stopped at depth: every depth map is empty" in stderr
    assert all("too few neighbour views" in why for why in failure["photos"].values())


@pytest.mark.slow
def test_empty_masks_stop_at_closure_with_a_report(torus_work, tmp_path):
    capture, work, _ = torus_work
    shutil.copytree(capture, tmp_path / "capture")
    shutil.copytree(work, tmp_path / "out")
    for folder in (tmp_path / "capture" / "masks", tmp_path / "out" / "sfm" / "masks"):
        for mask in folder.glob("*.png"):  # masks given with the object left out of them
            cv2.imwrite(str(mask), np.zeros_like(cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE)))
    (tmp_path / "out" / "mesh" / "closed.ply").unlink()  # the closure runs again, on these masks
    stderr, failure = failed_run(tmp_path / "out", str(tmp_path / "capture"), "--proxy-faces", "300", "1200")
    assert failure["stage"] == "closure" and "every given mask is empty" in stderr
    report = json.loads((tmp_path / "out" / "report" / "report.json").read_text())
    assert report["reconstruct"]["stages"]["depth"]["status"] == "done"  # what was finished is kept


@pytest.mark.slow
def test_too_few_reference_views_to_judge_stop_at_held_out_with_a_report(torus_work, tmp_path):
    capture, work, _ = torus_work
    shutil.copytree(capture, tmp_path / "photos", ignore=shutil.ignore_patterns("gt"))  # judged as photographs
    shutil.copytree(work, tmp_path / "out")
    # folds that do not fit a capture that registered: an option error, not a capture's failure
    p = run_here("run", str(tmp_path / "photos"), "--out", str(tmp_path / "out"), "--proxy-faces", "300", "1200",
                 "--no-tune", "--no-texmesh", "--folds", "30", check=False)
    assert p.returncode == 2 and "--leave-one-out must be between 1 and" in p.stderr and "try:" not in p.stderr
    # an impostor of two of the photos cannot be judged by leaving one out: the capture's failure
    stderr, failure = failed_run(tmp_path / "out", str(tmp_path / "photos"), "--proxy-faces", "300", "1200",
                                 "--no-tune", "--no-texmesh", "--depth-views", "2")
    assert failure["stage"] == "held-out" and "stopped at held-out:" in stderr
    assert (tmp_path / "out" / "bundle" / "manifest.json").is_file()  # the impostor made is kept


@pytest.mark.slow
def test_bake_render_and_bench_commands(tmp_path):
    run("synth", "--layout", "octa:1", "--size", "64x64", "--out", str(tmp_path / "cap"))
    out = run("bake", str(tmp_path / "cap"), "--out", str(tmp_path / "bundle"), "--proxy-faces", "300").stdout
    assert "18 reference views" in out and "300 faces" in out
    out = run("render", str(tmp_path / "bundle"), "--cameras", str(tmp_path / "cap" / "sparse"), "--out",
              str(tmp_path / "r"), "--method", "perpixel", "--gt", str(tmp_path / "cap")).stdout
    assert "18 views" in out and "interior PSNR" in out
    assert len(list((tmp_path / "r" / "images").iterdir())) == 18
    p = run("bake", str(tmp_path / "nothing"), "--out", str(tmp_path / "b2"), check=False)
    assert p.returncode == 2 and "nothing: capture folder not found" in p.stderr


@pytest.mark.parametrize("par", ["templeSparseRing/templeSR_par.txt", "dinoSparseRing/dinoSR_par.txt"])
def test_evaluate_poses_against_middlebury(shared_data, tmp_path, par):
    """Both Middlebury files as distributed (the dino's rotations are orthonormal to 1.5e-6 only)."""
    from capture import write_model
    from capture.calibration import read_calibration

    par = shared_data / "middlebury" / par
    write_model(tmp_path / "est", read_calibration(par).model())  # the calibration judged against itself
    out = run_here("evaluate", str(tmp_path / "est"), "--truth", str(par), "--json",
              str(tmp_path / "e.json")).stdout
    report = json.loads((tmp_path / "e.json").read_text())
    poses = report["poses"]
    assert poses["registered"] == 16 and poses["relative_rotation_deg"]["max"] < 1e-6 and "registered" in out


@pytest.mark.slow
def test_reconstruct_resumes_and_evaluate_judges_it(torus_work, tmp_path):
    capture, work, _ = torus_work
    shutil.copytree(work, tmp_path / "work")
    out = run("reconstruct", str(capture), "--out", str(tmp_path / "work"), "--proxy-faces", "300", "1200").stdout
    assert "18/18 images registered (given poses); depth for 18 views" in out and "closed proxies" in out
    assert out.count("(up to date)") == 7  # the CLI's defaults are the pipeline's: nothing to redo
    out = run("evaluate", str(tmp_path / "work"), "--truth", str(capture), "--json", str(tmp_path / "e.json")).stdout
    report = json.loads((tmp_path / "e.json").read_text())
    assert report["depth"]["views"] == 18 and report["depth"]["median_abs_relative"] < 0.01
    assert set(report["proxy"]) == {"lod_300.ply", "lod_1200.ply"} and "chamfer" in out
    p = run("reconstruct", str(capture / "images" / "view_000.png"), "--out", str(tmp_path / "w2"), check=False)
    assert p.returncode == 2 and "view_000.png: folder not found" in p.stderr


@pytest.mark.slow
def test_bench_skips_measures_each_skip_decision_with_and_without(tmp_path):
    run("bench", "skips", "--quick", "--out", str(tmp_path))
    raw = json.loads((tmp_path / "skips" / "bench_skips.json").read_text())
    rows = {(r["decision"], r["setting"]): r for r in raw["rows"]}
    screened = rows[("screening", "12 bad photos added, screened")]
    kept = rows[("screening", "12 bad photos added, all kept")]
    print({k: (r["seconds"], r["registered"], r["rotation_median_deg"], r["screened"]) for k, r in rows.items()})
    assert screened["screened"] == 12 and kept["screened"] == 0 and screened["photos"] == kept["photos"] == 52
    assert screened["registered"] == screened["of"] == 40 and screened["rotation_median_deg"] < 0.5
    assert {r["matcher"] for r in raw["rows"] if r["decision"] == "sequential matching"} == {"sequential", "exhaustive"}
    # the renderers' skips (--quick: on the exact-depth bundle), each losing nothing measurable
    from photoimpostor.bench.skips import skip_pairs

    renders = raw["render_rows"]
    assert {r["decision"] for r in renders} == {"perpixel early out", "perpixel facing-away candidates"}
    assert all(r["frame_ms"] > 0 and abs(a["psnr_interior"] - b["psnr_interior"]) < 0.1
               for a, b in skip_pairs(renders) for r in (a, b))
    # fold bakes with the source's shells made once: the same figures (that they are made once is
    # tests/test_memo.py's and test_impostor's to show; the time saved is the benchmark's to report)
    once, every = raw["fold_rows"]
    assert once["methods"] == every["methods"]
    # the proxy budget search from the best level found: within the budget with no more triangles (its
    # time, 0.13x measured, is the benchmark's figure to report, not this test's to bound)
    best, every_step = raw["proxy_rows"]
    assert best["chamfer"] <= best["budget"] and every_step["chamfer"] <= every_step["budget"]
    assert best["triangles"] <= every_step["triangles"]
    # SSIM from one map on the union's box: the same figures as a map per mask on the whole image
    box, whole = raw["scoring_rows"]
    assert box["ssim_union"] == whole["ssim_union"] and box["ssim_interior"] == whole["ssim_interior"]
    # tuning's folds at half size, each choice scored in the full-size folds: no better than what full size
    # chose there, give or take the coarser LOD full size may take (tune.LOD_TOLERANCE_DB)
    from photoimpostor.tune import LOD_TOLERANCE_DB

    half, full = raw["tuning_rows"]
    assert half["scale"] == 0.5 and full["scale"] == 1.0
    assert set(half["methods"]) == set(full["methods"]) == {"vdtm", "perpixel", "refine"}
    assert all(full["methods"][m] >= half["methods"][m] - LOD_TOLERANCE_DB - 1e-9 for m in full["methods"])
    # the reference sweep in its prior's bands: the whole photo's depths, a tie or two aside
    bands, whole = raw["sweep_rows"]
    assert bands["pixels"] > 1000 and bands["pixels_changed"] <= 0.001 * bands["pixels"]
    assert bands["views"] == whole["views"] == 4 and 0 < bands["prior_share"] < 1
    ratios = json.loads((tmp_path / "bench.json").read_text())["ratios"]
    assert sum(k.startswith("skip ") and k.endswith(", time") for k in ratios) == 7  # one per decision measured
    assert sum(k.startswith("skip ") and k.endswith(", frame time") for k in ratios) == 2


@pytest.mark.slow
def test_bench_impostor_quick_measures_every_method_on_every_axis(tmp_path):
    out = run("bench", "impostor", "--quick", "--out", str(tmp_path)).stdout
    assert "bench: impostor" in out and "bench: reconstruct" not in out  # only the benchmark named
    impostor = json.loads((tmp_path / "impostor" / "bench_impostor.json").read_text())
    assert {row["method"] for row in impostor["rows"]} == {"vdtm", "perpixel", "refine", "mesh", "texmesh"}
    assert all(np.isfinite(row["psnr_interior"]) and row["frame_ms"] > 0 for row in impostor["rows"])
    storage = impostor["axes"]["storage"]["torus"]
    assert storage["disk_bytes"] < storage["format1_view_and_field_bytes"] / 5
    assert all(abs(m["encoding_loss_db"]) < 0.2 for m in storage["methods"].values())
    assert (tmp_path / "impostor" / "time_vs_psnr.png").stat().st_size > 10_000
    viewer = impostor["axes"]["viewer"]  # the scripted orbit: its moving frames logged, the still one render's
    assert [r["method"] for r in viewer] == ["perpixel", "refine"] and all(r["moving_frames"] == 6 for r in viewer)
    assert all(r["still_vs_render_mad"] == 0.0 for r in viewer)
    frames = {r["method"]: r for r in impostor["axes"]["frames"]}  # every method's frame beside the mesh's
    assert set(frames) == {"perpixel", "perpixel_thesis", "vdtm", "refine", "mesh"} and frames["mesh"]["over_mesh"] == 1
    assert all(r["frame_ms"] > 0 and r["psnr_interior"] > 25 for r in frames.values())
    _assert_tabulated(tmp_path, {"render", "storage", "viewer"}, "render torus: perpixel / mesh", ("render",))


@pytest.mark.slow
def test_bench_reconstruct_quick_compares_each_stage_with_colmaps_defaults(tmp_path):
    run("bench", "reconstruct", "--quick", "--out", str(tmp_path))
    results = json.loads((tmp_path / "reconstruct" / "bench_reconstruct.json").read_text())
    # views 45 degrees apart (octa:1 at 640x480): plain SIFT registers 5, the wide-baseline retry (affine
    # SIFT, fewer pose inliers, two-view tracks) all, and is kept because it registers more
    sfm = {r["setting"]: r for r in results["sfm"]}
    assert set(sfm) >= {"COLMAP defaults", "ours", "ours, no wide-baseline retry"}
    ours, plain = sfm["ours"], sfm["ours, no wide-baseline retry"]
    assert ours["wide_baseline"]["tried"] and ours["wide_baseline"]["kept"] and not plain["wide_baseline"]["tried"]
    assert ours["registered"] >= 16 > plain["registered"] and ours["rotation_median_deg"] < 0.15
    assert all(r["median_abs_relative"] < 0.02 for r in results["mvs"])
    assert all(r["vga_ratio_to_yardstick"] > 0 for r in results["mvs"])
    # fewer planes where the sparse points bound the depth (the torus seen from above), at no loss
    from photoimpostor.bench.reconstruct import ALL_PLANES

    mvs = {r["setting"]: r for r in results["mvs"]}
    ours, every = mvs["ours"], mvs[ALL_PLANES]
    assert min(ours["planes"]) < max(ours["planes"]) == 48 and set(every["planes"]) == {48}
    assert abs(ours["median_abs_relative"] - every["median_abs_relative"]) < 2e-4
    assert ours["within_1_percent"] > every["within_1_percent"] - 0.01
    assert any(r["variant"].startswith("GT mesh") for r in results["proxy"])
    closed = [r for r in results["proxy"] if r["variant"].startswith("closed") and r["triangles"] > 0]
    before = [r for r in results["proxy"] if r["variant"].startswith("fused TSDF mesh")]
    assert closed and all(r["watertight"] for r in closed) and not any(r["watertight"] for r in before)
    # the point of closing: silhouettes that hold (6 depth views at 320x240, spread by direction: far
    # from GT; measured IoU 0.95 closed with the given masks against 0.37 / 0.94 before for perpixel /
    # refine; with views chosen from the run-to-run sparse points it once fell to 0.83)
    ours = [r for r in closed if r["variant"].endswith("(ours)")]
    for method in ("perpixel", "refine"):
        iou = min(r["held_out"][method]["iou"] for r in ours)
        assert iou > 0.85 and iou > before[0]["held_out"][method]["iou"]
    for plot in ("time_vs_pose_error.png", "time_vs_depth_error.png", "triangles_vs_proxy_error.png",
                 "proxy_method_vs_held_out_psnr.png"):
        assert (tmp_path / "reconstruct" / plot).stat().st_size > 10_000
    _assert_tabulated(tmp_path, {"sfm", "mvs", "fusion", "proxy"}, "mvs: ours per VGA view",
                      ("mvs", "proxy"))  # (--quick's SfM has one row with a rotation error: no front)


def _assert_tabulated(out: Path, stages: set[str], ratio: str, fronts: tuple[str, ...]):
    """bench's own table of one benchmark's run in `out`: its stages' records, a ratio, Pareto plots."""
    table = json.loads((out / "bench.json").read_text())
    assert {r["stage"] for r in table["records"]} == stages
    assert all(r["peak_rss_mb"] > 50 for r in table["records"])
    assert any(k.startswith(ratio) for k in table["ratios"])
    md = (out / "bench.md").read_text()
    for stage in fronts:
        assert (out / f"pareto_{stage}.png").stat().st_size > 10_000 and f"pareto_{stage}.png" in md


def test_end_to_end_ratios_pair_each_variant_with_its_baseline():
    from photoimpostor.bench import _end_to_end_ratios

    def row(views, passes, seconds, psnr):
        name = f"depth_views_{views}" + ("" if passes == 3 else f"_passes_{passes}")
        return {"variant": name, "depth_views": views, "reference_passes": passes, "wall_s": seconds,
                "held_out": {"perpixel": {"psnr_interior": psnr}}}

    ratios = _end_to_end_ratios({"rows": [row(6, 3, 70, 20.0), row(18, 1, 60, 26.0), row(18, 3, 90, 27.5)]})
    assert ratios == pytest.approx({
        "end to end: depth_views_6 / depth_views_18, time": 70 / 90,
        "end to end: depth_views_6 - depth_views_18, perpixel dB": -7.5,
        "end to end: depth_views_18_passes_1 / depth_views_18, time": 60 / 90,
        "end to end: depth_views_18_passes_1 - depth_views_18, perpixel dB": -1.5})
    # and the renderer tuning chose for the default run, against the most accurate one in its folds
    measured = [{"method": "vdtm", "setting": {"proxy_faces": 8000}, "psnr_union": 20.0, "ms_per_frame": 10.0},
                {"method": "refine", "setting": {"proxy_faces": 2000}, "psnr_union": 19.0, "ms_per_frame": 30.0},
                {"method": "refine", "setting": {"proxy_faces": 8000}, "psnr_union": 20.2, "ms_per_frame": 40.0}]
    rows = [row(6, 3, 70, 20.0), {**row(18, 3, 90, 27.5), "tuning": {"method": "vdtm", "measured": measured}}]
    ratios = _end_to_end_ratios({"rows": rows})
    label = "end to end: renderer chosen (vdtm) / most accurate (refine)"
    assert ratios[f"{label}, frame time"] == pytest.approx(0.25) and ratios[f"{label}, union dB"] == pytest.approx(-0.2)


def test_the_held_out_step_is_taken_apart_by_its_folds():
    from photoimpostor.run import where_the_time_goes

    def fold(bake, render):
        return {"fold_s": {"bake": bake, "upload": 0.1, "ceiling": 0.0, "render": render, "compare": 0.2}}

    results = [{"method": "perpixel", "per_view": {"a.png": fold(3.0, 1.0), "b.png": fold(4.0, 2.0)}}]
    summary = {"bundle": {}, "bake_s": 1.0, "tune_s": 0.0, "held_out_s": 11.0, "held_out": {"leave-one-out": results}}
    held = where_the_time_goes(summary, {"stages": {}})[-1]
    assert held["step"] == "held-out renders" and held["seconds"] == 11.0
    assert held["inside"] == {"2 folds: bake": 7.0, "2 folds: upload": 0.2, "2 folds: render": 3.0, "2 folds: compare": 0.4}
    summary["held_out"] = {"reconstruction": results}  # synthetic: scored at cameras, no folds
    assert where_the_time_goes(summary, {"stages": {}})[-1]["inside"] == {}


def test_the_fewest_views_ratios_put_the_cut_bundle_against_every_view():
    from photoimpostor.bench import _skips_ratios, _skips_records

    def row(setting, views, disk, gpu, load, perpixel):
        return {"setting": setting, "views": views, "disk_bytes": disk, "gpu_bytes": gpu, "load_s": load,
                "methods": {"perpixel": {"psnr_interior": perpixel, "psnr_union": perpixel - 5}}}

    raw = {"rows": [], "render_rows": [], "size": [320, 240],
           "views": {"frames": 120, "target_db": 0.5, "rows": [row("every view", 120, 8e6, 7e7, 0.6, 34.0),
                                                               row("target 0.5 dB", 60, 4e6, 3.5e7, 0.2, 33.9)]}}
    label = "skip fewest reference views (60 / 120, target 0.5 dB)"
    assert _skips_ratios(raw) == pytest.approx({f"{label}, disk bytes": 0.5, f"{label}, gpu bytes": 0.5,
                                                f"{label}, load time": 0.2 / 0.6,
                                                f"{label}, perpixel held-out interior dB change": -0.1})
    records = _skips_records(raw, 100.0)
    assert [r["parameters"]["views"] for r in records] == [120, 60]
    assert records[1]["errors"] == pytest.approx({"perpixel_psnr_interior": 33.9, "perpixel_psnr_union": 28.9})


def test_pareto_plots_take_records_with_and_without_registration_counts(tmp_path):
    from photoimpostor.bench import _end_to_end_records, _pareto

    rows = [{"variant": f"depth_views_{n}", "layout": "octa:2", "size": [320, 240], "wall_s": 10.0 * n,
             "peak_rss_mb": 100.0, "registered": 66, "views": 66, "depth_views": n, "reference_passes": 3,
             "stages_s": {}, "held_out": {"perpixel": {"psnr_interior": 20.0 + n}}} for n in (6, 18)]
    records = _end_to_end_records({"rows": rows}, 100.0)
    assert all(r["errors"]["of"] == 66 for r in records)
    assert _pareto(records, "end_to_end", "perpixel_psnr_interior", True, tmp_path) == "pareto_end_to_end.png"
    records[0]["errors"].pop("of")  # a record that counts registrations without their total still plots
    assert _pareto(records, "end_to_end", "perpixel_psnr_interior", True, tmp_path) == "pareto_end_to_end.png"


def test_the_pareto_front_keeps_what_nothing_beats_in_both_time_and_error():
    from photoimpostor.bench import pareto_front

    times = np.array([1.0, 2.0, 3.0, 0.5, 2.5])
    errors = np.array([0.3, 0.1, 0.2, 0.9, 0.05])
    assert pareto_front(times, errors, larger_is_better=False).tolist() == [3, 0, 1, 4]
    assert pareto_front(times, -errors, larger_is_better=True).tolist() == [3, 0, 1, 4]
    assert pareto_front(np.ones(3), np.array([2.0, 1.0, 3.0]), False).tolist() == [1]  # ties in time: the best


def test_the_captures_table_has_a_row_per_capture_failures_included():
    from photoimpostor.bench import _captures_ratios
    from photoimpostor.bench.captures import table

    figures = {"vdtm": (25.0, 18.0, 0.90), "perpixel": (25.5, 18.5, 0.91), "refine": (25.2, 19.0, 0.92),
               "mesh": (23.0, 17.0, 0.88)}
    done = {"capture": "temple", "registered": 16, "images": 16, "seconds": 198.0, "ceiling_psnr_interior": 26.0,
            "best_impostor": "refine",
            "methods": {m: {"psnr_interior": i, "psnr_union": u, "iou": iou} for m, (i, u, iou) in figures.items()}}
    failed = {"capture": "dino", "seconds": 30.0, "failed": {"stage": "sfm", "reason": "no two images overlap"}}
    text = table({"folds": 4, "rows": [done, failed]})
    assert "| temple | 16/16 | 198 s | 25.00 / 18.00, 0.900 |" in text and "**25.20 / 19.00, 0.920**" in text
    assert "| dino | stopped at sfm: no two images overlap |" in text
    ratios = _captures_ratios({"rows": [done, failed]})
    assert ratios["captures: temple, refine - mesh, union PSNR (dB)"] == pytest.approx(2.0)
    assert ratios["captures: temple, selection ceiling - refine, interior PSNR (dB)"] == pytest.approx(0.8)
