"""Resume keyed by what went in (photos, masks, settings, code), crash-safe stages, one run per OUT:
a resumed `run` makes what an uninterrupted one makes, or makes it again."""
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from capture import CaptureError
from capture.files import folder_lock, read_image, write_image
from photoimpostor.run import run
from reconstruct.pipeline import reconstruct
from resume_driver import options

RECONSTRUCT_STAGES = ["sfm", "undistort", "depth", "closure", "reference", "fusion", "proxy"]
DRIVER = Path(__file__).with_name("resume_driver.py")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """An uninterrupted `run` of resume_driver.options() on the 128x96 torus: (capture, OUT, summary)."""
    from sample_synthetic.synth import SynthSettings, synthesize

    root = tmp_path_factory.mktemp("resume")
    capture = root / "capture"
    synthesize(capture, SynthSettings(scene="torus", layout="octa:1", size=(128, 96)), progress=False)
    return capture, root / "out", run(capture, root / "out", options(), progress=False)


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


def _figures(summary: dict) -> dict:
    return {(section, r["method"]): (round(r["psnr_interior"], 6), round(r["psnr_union"], 6), round(r["iou"], 6))
            for section, rows in summary["held_out"].items() for r in rows}


def _copy(out: Path, to: Path) -> Path:
    shutil.copytree(out, to, ignore=shutil.ignore_patterns(".lock"))
    return to


@pytest.mark.slow
def test_other_photos_under_the_same_names_are_reconstructed_again(tiny, tmp_path):
    """Two captures with the same image names and cameras (two phones' IMG_0001..): the second into the
    first's WORK is made anew, not taken for the first (every stage was "up to date")."""
    capture, out, _ = tiny
    other = tmp_path / "other"  # the same names and cameras, another object's colours
    shutil.copytree(capture, other)
    for path in (other / "images").iterdir():
        write_image(path, read_image(path)[..., ::-1])
    work = _copy(out, tmp_path / "work")
    report = reconstruct(other, work, options().reconstruct, progress=False)
    stages = report["stages"]
    assert stages["sfm"]["why"] == "changed: inputs"
    assert all(stages[s]["why"] == "changed: upstream" for s in RECONSTRUCT_STAGES[1:])
    assert not np.array_equal(read_image(work / "images" / "view_000.png"), read_image(out / "images" / "view_000.png"))


@pytest.mark.slow
def test_edited_masks_close_again(tiny, tmp_path):
    """The capture's masks are an input of the closure: edited, the closed surface is made again from
    them, and what came before it stays."""
    capture, out, _ = tiny
    edited = tmp_path / "capture"
    shutil.copytree(capture, edited)
    for path in sorted((edited / "masks").iterdir())[:1]:  # the object's left half cut away in one view
        mask = read_image(path)
        mask[:, : mask.shape[1] // 2] = 0
        write_image(path, mask)
    work = _copy(out, tmp_path / "work")
    before = _report(out)["stages"]["closure"]["statistics"]
    stages = reconstruct(edited, work, options().reconstruct, progress=False)["stages"]
    assert [stages[s]["skipped"] for s in RECONSTRUCT_STAGES[:3]] == [True] * 3
    assert stages["closure"]["why"] == "changed: inputs"
    assert stages["closure"]["statistics"]["triangles"] != before["triangles"]
    assert stages["closure"]["statistics"]["views"]["view_000.png"]["background"] > \
        _report(out)["stages"]["closure"]["statistics"]["views"]["view_000.png"]["background"]


@pytest.mark.slow
def test_each_run_option_takes_effect_on_a_resumed_run(tiny, tmp_path):
    """--no-tune, --views-tolerance and --all-views on an OUT tuned before: each is what the bundle
    then holds and what the report says."""
    from dataclasses import replace

    from impostor.bundle import read_bundle

    capture, out, first = tiny
    assert first["tuning"].get("reference_views"), first["tuning"]
    out = _copy(out, tmp_path / "out")
    untuned = run(capture, out, replace(options(), tune=False), progress=False)
    assert untuned["bundle"]["why"] == "tuned with other settings"
    assert read_bundle(out / "bundle").tuned == {}
    assert "defaults" in (out / "report" / "report.md").read_text()
    looser = run(capture, out, replace(options(), views_tolerance_db=5.0), progress=False)
    assert looser["tuning"]["reference_views"]["tolerance_db"] == 5.0 and "reused" not in looser["tuning"]
    assert read_bundle(out / "bundle").tuned
    every = run(capture, out, replace(options(), views_tolerance_db=None), progress=False)
    assert "reference_views" not in every["tuning"] and "reused" not in every["tuning"]
    assert len(read_bundle(out / "bundle").views) == 18
    again = run(capture, out, replace(options(), views_tolerance_db=None), progress=False)
    assert again["tuning"]["reused"] and again["bundle"]["why"] == "up to date"


@pytest.mark.slow
def test_a_run_killed_in_any_stage_resumes_to_the_same_figures(tiny, tmp_path):
    """SIGKILL inside each stage in turn (after some of its outputs are written), each time resumed by
    a new process: the figures are those of the uninterrupted run, and SfM's features and matches made
    before its kill are not made again."""
    capture, _, uninterrupted = tiny
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(DRIVER.parent.parent), str(DRIVER.parent)])}
    database = out / "sfm" / "database.db"
    # SfM killed after its features and matches, depth after its first view (its stamp, then two maps)
    kills = ["sfm:after=database.key", "undistort", "depth:renames=3"] + RECONSTRUCT_STAGES[3:] + \
        ["bake", "tune", "held_out"]
    for kill in kills:
        done = subprocess.run([sys.executable, str(DRIVER), str(capture), str(out), kill], env=env,
                              capture_output=True, text=True, timeout=900)
        assert done.returncode == -9, (kill, done.returncode, done.stderr[-2000:])
        if kill.startswith("sfm"):
            assert _report(out)["stages"]["sfm"]["status"] == "running"
            made = database.stat().st_ino  # made again: another file renamed onto it (COLMAP writes to it in place)
        if kill.startswith("depth"):
            swept = {p: p.stat().st_ino for p in (out / "mvs").glob("view_*.npy")}  # not the next one's temp file
            assert len(swept) == 2, sorted(swept)  # one view's depth and confidence
    finished = subprocess.run([sys.executable, str(DRIVER), str(capture), str(out)], env=env,
                              capture_output=True, text=True, timeout=900)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert database.stat().st_ino == made
    assert all(p.stat().st_ino == ino for p, ino in swept.items())  # the view swept before the kill was kept
    assert not [p for p in out.rglob("*.tmp*")], "half-written files of the killed runs left behind"
    resumed = json.loads((out / "report" / "report.json").read_text())
    assert _figures(resumed) == _figures(uninterrupted)
    stages = _report(out)["stages"]
    assert all(stages[s]["status"] == "done" for s in RECONSTRUCT_STAGES)


@pytest.mark.slow
def test_a_truncated_depth_map_is_made_again(tiny, tmp_path):
    """A depth stage cut short (a power cut before the fsync-less writes of an older version, a full
    disk) leaves a map that exists but is not whole: the resumed stage sweeps it again."""
    capture, out, _ = tiny
    work = _copy(out, tmp_path / "work")
    report = _report(work)
    report["stages"]["depth"]["status"] = "running"
    (work / "report.json").write_text(json.dumps(report))
    raw = work / "mvs" / "view_003.depth.npy"
    size = raw.stat().st_size
    raw.write_bytes(raw.read_bytes()[: size // 2])
    stages = reconstruct(capture, work, options().reconstruct, progress=False)["stages"]
    assert stages["depth"]["why"].startswith("the last run stopped in it")
    assert raw.stat().st_size == size
    assert np.array_equal(np.load(raw), np.load(out / "mvs" / "view_003.depth.npy"))


def test_a_second_run_on_the_same_out_is_refused(tmp_path):
    """While one process works in OUT, another `run` or `reconstruct` there stops at once, naming OUT
    and the process that holds it; the lock goes with the process, however it ends."""
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from capture.files import folder_lock\n"
        f"with folder_lock({str(tmp_path)!r}, 'photoimpostor run photos'):\n"
        "    print('held', flush=True); time.sleep(60)")],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(DRIVER.parent.parent)})
    try:
        assert holder.stdout.readline().strip() == "held"
        t0 = time.perf_counter()
        with pytest.raises(CaptureError, match=rf"{re.escape(str(tmp_path))}: in use by photoimpostor run photos \(pid {holder.pid}\)"):
            run(tmp_path / "photos", tmp_path, options(), progress=False)
        with pytest.raises(CaptureError, match="in use by"):
            with folder_lock(tmp_path):
                pass
        assert time.perf_counter() - t0 < 5
    finally:
        holder.kill()
        holder.wait()
    with folder_lock(tmp_path):  # the holder was killed: free again
        with folder_lock(tmp_path):  # and re-entrant within a process
            pass


def test_a_stage_is_made_again_when_a_helper_it_imports_changes(tmp_path, monkeypatch):
    """code_version follows the imports of a stage's module through its source tree (a helper called
    from inside a function counts) and stops at installed packages and the standard library."""
    from capture.digest import code_version

    package = tmp_path / "pkg_code_version"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "stage.py").write_text("def run():\n    from .helper import f\n    return f()\n")
    (package / "helper.py").write_text("import json\nimport numpy\n\ndef f():\n    return 1\n")
    (package / "other.py").write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    before = code_version("pkg_code_version.stage")
    (package / "other.py").write_text("X = 2\n")  # not imported by the stage
    assert code_version("pkg_code_version.stage") == before
    (package / "helper.py").write_text("import json\nimport numpy\n\ndef f():\n    return 2\n")
    assert code_version("pkg_code_version.stage") != before
    # a package named whole counts every file in it
    whole = code_version("pkg_code_version")
    (package / "other.py").write_text("X = 3\n")
    assert code_version("pkg_code_version") != whole
