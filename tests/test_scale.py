"""Scale-out (capture.runtime.executor): a local Ray cluster of 2 CPUs runs the per-view depth and a batch of
captures with the in-process outputs, bit for bit; a worker killed mid-run loses nothing."""
import json
import os
import shutil
import signal
import sys
import threading
import time

import numpy as np
import psutil
import pytest

from capture.runtime.executor import InProcess, RayExecutor, Resources, executor_for, ray_task_options
from reconstruct.mvs import dense_depth, filtered_depth_path, photometric_paths


def _square(x):
    if x < 0:
        raise ValueError(f"negative item {x}")
    return x * x


def test_in_process_map_keeps_the_order_and_raises_the_item_error():
    assert InProcess().map(_square, [3, 1, 2], progress=False) == [9, 1, 4]
    with pytest.raises(ValueError, match="negative item -1"):
        InProcess().map(_square, [1, -1], progress=False)
    assert isinstance(executor_for(None), InProcess)
    assert InProcess().map(_square, [2, -3, 4], progress=False, return_errors=True)[::2] == [4, 16]


def test_ray_tasks_ask_for_a_gpu_only_where_there_is_one_and_never_more_memory_than_a_node_has():
    cpu_node, gpu_node = {"CPU": 8.0, "memory": 8 * 2 ** 30}, {"CPU": 8.0, "GPU": 1.0, "memory": 8 * 2 ** 30}
    depth = Resources(cpus=1, memory_mb=1000, gpu=True)
    assert ray_task_options(depth, [cpu_node]) == {"num_cpus": 1, "max_retries": 3, "memory": 1000 * 2 ** 20}
    assert ray_task_options(depth, [cpu_node, gpu_node])["num_gpus"] == 1
    assert "num_gpus" not in ray_task_options(Resources(cpus=1), [gpu_node])
    with pytest.raises(ValueError, match="more than any node"):  # it would wait for ever
        ray_task_options(Resources(memory_mb=9000), [cpu_node, gpu_node])


def test_an_address_where_no_cluster_listens_fails_at_once_naming_it():
    # checked before ray.init, which retries for minutes against a closed port
    with pytest.raises(ValueError, match="--ray 127.0.0.1:1: no Ray cluster answers there"):
        RayExecutor("127.0.0.1:1")


@pytest.fixture(scope="module")
def cluster():
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import a test module
    executor = RayExecutor(num_cpus=2, num_gpus=0)
    yield executor
    executor.close()


@pytest.mark.slow
def test_ray_map_keeps_the_order_declares_resources_and_raises_the_item_error(cluster):
    assert cluster.map(_square, list(range(6)), Resources(cpus=1, memory_mb=100), progress=False) == \
        [i * i for i in range(6)]
    with pytest.raises(ValueError, match="negative item -2"):  # the task's own exception type
        cluster.map(_square, [1, -2], progress=False)
    assert cluster.map(_square, [1, -2, 3], progress=False, return_errors=True)[::2] == [1, 9]
    assert cluster.describe() == {"executor": "ray", "address": "local", "cpus": 2.0, "gpus": 0}
    with pytest.raises(ValueError, match="already connected"):
        RayExecutor("127.0.0.1:6379")


def _depth_work(torus_work, folder):
    """A copy of the shared torus reconstruction's inputs to depth (model and undistorted pictures)."""
    _, work, report = torus_work
    for part in ("sparse", "images"):
        shutil.copytree(work / part, folder / part)
    return folder, report["depth_views"]


def _same_depth(work_a, work_b, names):
    for name in names:
        for a, b in zip(photometric_paths(work_a, name) + (filtered_depth_path(work_a, name),),
                        photometric_paths(work_b, name) + (filtered_depth_path(work_b, name),)):
            assert np.array_equal(np.load(a), np.load(b)), (name, a.name)


@pytest.fixture(scope="module")
def in_process_depth(torus_work, tmp_path_factory):
    work, names = _depth_work(torus_work, tmp_path_factory.mktemp("depth_in_process"))
    dense_depth(work, names, progress=False)
    return work, names


@pytest.mark.slow
def test_ray_depth_is_the_in_process_depth_bit_for_bit(torus_work, in_process_depth, cluster, tmp_path):
    reference, names = in_process_depth
    work, _ = _depth_work(torus_work, tmp_path)
    stats = dense_depth(work, names, progress=False, executor=cluster)
    assert stats["executor"]["executor"] == "ray"
    _same_depth(reference, work, names)


def _kill_first_depth_worker(killed: list, stop: threading.Event):
    """SIGKILL the first Ray worker seen running a depth task (its process title names the task)."""
    while not stop.is_set():
        for process in psutil.process_iter(["cmdline"]):
            if any("_photometric_depth" in part for part in process.info["cmdline"] or []):
                os.kill(process.pid, signal.SIGKILL)
                killed.append(process.pid)
                return
        time.sleep(0.002)


@pytest.mark.slow
def test_a_depth_worker_killed_mid_run_loses_nothing(torus_work, in_process_depth, cluster, tmp_path):
    reference, names = in_process_depth
    work, _ = _depth_work(torus_work, tmp_path)
    killed, stop = [], threading.Event()
    killer = threading.Thread(target=_kill_first_depth_worker, args=(killed, stop))
    killer.start()
    try:
        dense_depth(work, names, progress=False, executor=cluster)  # Ray reruns the killed task
    finally:
        stop.set()
        killer.join()
    assert killed, "no depth task was seen running: nothing was killed"
    _same_depth(reference, work, names)
    # and a rerun (a run killed as a whole) keeps every view already written: nothing is swept again
    before = {n: photometric_paths(work, n)[0].stat().st_mtime_ns for n in names}
    stats = dense_depth(work, names, progress=False, executor=cluster)
    assert all("seconds" not in stats["views"][n] for n in names)
    assert before == {n: photometric_paths(work, n)[0].stat().st_mtime_ns for n in names}


def _bundle_files(out):
    """Every file of a run's bundle but the TSDF mesh it keeps (Open3D's fusion is multi-threaded: its
    vertices come out in varying order) and the stamps naming the run."""
    bundle = out / "bundle"
    return {p.relative_to(bundle): p.read_bytes() for p in sorted(bundle.rglob("*"))
            if p.is_file() and p.name not in ("source_mesh.ply", "manifest.json", "run_key.txt")}


@pytest.mark.slow
def test_batch_on_ray_gives_the_in_process_impostors_and_lists_what_failed(cluster, tmp_path):
    from photoimpostor.batch import batch
    from photoimpostor.run import RunOptions
    from reconstruct.pipeline import ReconstructOptions
    from reconstruct.reference import ReferenceOptions
    from sample_synthetic.synth import SynthSettings, synthesize

    captures = tmp_path / "captures"  # one capture that makes an impostor, one that fails (two runs each way)
    synthesize(captures / "torus", SynthSettings(scene="torus", layout="octa:1", size=(96, 72)), progress=False)
    shutil.rmtree(captures / "torus" / "gt")  # calibrated photos, as far as run can tell: leave-one-out
    (captures / "broken").mkdir()
    (captures / "broken" / "notes.txt").write_text("not a photograph")
    recon = ReconstructOptions(depth_views=8, proxy_faces=(200, 800), reference=ReferenceOptions(passes=1))
    recon.closure.voxels = 64
    options = RunOptions(recon, folds=1, methods=("perpixel",), tune=False)
    local = batch(captures, tmp_path / "local", options, progress=False)
    remote = batch(captures, tmp_path / "ray", options, cluster, progress=False)
    assert local["failed"] == remote["failed"] == ["broken"]
    assert "need at least two images, found 0" in remote["objects"][0]["reason"]
    for mine, theirs in zip(local["objects"][1:], remote["objects"][1:]):
        assert mine["registered"] == theirs["registered"] == 18
        assert mine["held_out"] == theirs["held_out"]
        assert _bundle_files(tmp_path / "local" / mine["name"]) == _bundle_files(tmp_path / "ray" / mine["name"])
    summary = (tmp_path / "ray" / "summary.md").read_text()
    assert "| torus | done |" in summary and "| broken | failed:" in summary
    assert remote["executor"]["executor"] == "ray"


_CLUSTER = """
import sys, ray
context = ray.init(num_cpus=2, num_gpus=0, include_dashboard=False)
print(context.address_info["gcs_address"], flush=True)
sys.stdin.read()  # up until the test closes this pipe
ray.shutdown()
"""


@pytest.mark.slow
def test_batch_command_runs_on_an_existing_cluster_and_names_the_capture_that_failed(tmp_path):
    import subprocess

    (tmp_path / "captures" / "broken").mkdir(parents=True)
    (tmp_path / "captures" / "broken" / "notes.txt").write_text("not a photograph")
    head = subprocess.Popen([sys.executable, "-c", _CLUSTER], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        address = head.stdout.readline().strip()
        assert address, "the cluster did not start"
        done = subprocess.run([sys.executable, "-m", "photoimpostor", "batch", str(tmp_path / "captures"),
                               "--out", str(tmp_path / "out"), "--ray", address, "-q"],
                              capture_output=True, text=True, timeout=300)
    finally:
        head.stdin.close()
        head.wait(timeout=60)
    assert done.returncode == 1, done.stderr  # no capture turned into an impostor
    assert "batch: broken failed:" in done.stdout
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["executor"] == {"executor": "ray", "address": address, "cpus": 2.0, "gpus": 0}
    assert summary["failed"] == ["broken"]


@pytest.mark.slow
def test_leave_one_out_folds_on_ray_score_as_in_process(torus_work, cluster, tmp_path):
    from impostor.methods import RenderOptions
    from photoimpostor.heldout import leave_one_out_cases

    _, work, _ = torus_work
    shutil.copytree(work, tmp_path / "work", ignore=shutil.ignore_patterns("leave_one_out"))
    rows = [("perpixel", RenderOptions(proxy_faces=1200))]
    _, mine, my_images = leave_one_out_cases(tmp_path / "work", 2, rows)
    _, theirs, their_images = leave_one_out_cases(tmp_path / "work", 2, rows, executor=cluster)
    def untimed(results):
        timed = ("ms_per_frame", "compare_ms")
        return [{**{k: v for k, v in r.items() if k not in timed},
                 "per_view": {n: {k: v for k, v in f.items() if k != "fold_s"} for n, f in r["per_view"].items()}}
                for r in results]

    assert untimed(mine) == untimed(theirs) and len(mine[0]["per_view"]) == 2
    assert my_images.keys() == their_images.keys()
    assert all(np.array_equal(my_images[k], their_images[k]) for k in my_images)


@pytest.mark.slow
def test_hierarchical_mapping_registers_a_walk_mapped_in_pieces(tmp_path):
    from capture import read_model
    from reconstruct.evaluate import pose_errors
    from reconstruct.pipeline import read_source
    from reconstruct.sfm import SfmOptions, run_sfm
    from sample_synthetic.synth import SynthSettings, synthesize

    capture = synthesize(tmp_path / "walk", SynthSettings(scene="torus", layout="handheld:30", size=(320, 240)),
                         progress=False)
    src = read_source(capture.root)
    # pieces of 20 photos sharing 5, merged, then mapped on over the whole walk: 30/30 at 0.28-0.29 deg
    # median and 0.57-0.59 max rotation error over nine runs (incremental: 0.34 median; COLMAP's merge
    # alone: 0.45-0.56 median and 1.7-10.4 max over 34 runs, and 2.65 median once)
    stats = run_sfm(src.images_dir, src.names, tmp_path / "sfm", poses="estimate", ordered=True,
                    options=SfmOptions(matcher="sequential", mapper="hierarchical", hierarchical_piece_images=20),
                    progress=False)
    assert stats["mapper"] == "hierarchical"  # no wide-baseline retry: the first mapping registered all
    errors = pose_errors(read_model(tmp_path / "sfm" / "model"), read_model(capture.root / "sparse"))
    rotation = errors["relative_rotation_deg"]
    print(f"hierarchical walk: {errors['registered']}/30, rotation error median {rotation['median']:.3f} deg, "
          f"max {rotation['max']:.3f}")
    assert errors["registered"] == 30 and rotation["median"] < 0.4 and rotation["max"] < 1.0
    with pytest.raises(ValueError, match="hierarchical_piece_images"):
        SfmOptions(mapper="hierarchical", hierarchical_piece_images=2)


@pytest.mark.slow
def test_renders_per_camera_on_ray_are_the_in_process_renders(torus_work, cluster, tmp_path):
    from impostor.bake import bake
    from impostor.methods import RenderOptions
    from impostor.render_cameras import render_cameras

    _, work, _ = torus_work
    bake(work, tmp_path / "bundle", progress=False)
    options = RenderOptions(proxy_faces=1200)
    mine = render_cameras(tmp_path / "bundle", work / "sparse", tmp_path / "local", "perpixel", options, progress=False)
    theirs = render_cameras(tmp_path / "bundle", work / "sparse", tmp_path / "ray", "perpixel", options,
                            progress=False, executor=cluster)
    assert mine["views"].keys() == theirs["views"].keys() and len(mine["views"]) == 18
    for kind in ("images", "depth", "masks"):
        files = sorted(p.name for p in (tmp_path / "local" / kind).iterdir())
        assert files == sorted(p.name for p in (tmp_path / "ray" / kind).iterdir()) and len(files) == 18
        assert all((tmp_path / "local" / kind / f).read_bytes() == (tmp_path / "ray" / kind / f).read_bytes()
                   for f in files), kind
