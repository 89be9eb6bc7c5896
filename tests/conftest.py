import os
from pathlib import Path

# xdist's workers share the cores: torch's and Open3D's OpenMP threads spin while they wait, so two
# workers each starting a thread per core fight over them. Two reconstructions of the 256x192 torus side
# by side took 300 s each so (its depth stage 119 s, 6 s alone), 69 s each with one thread per worker
# (50 s alone). Set before numpy, torch or Open3D is imported; the CLI's subprocesses inherit it.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _WORKERS > 1:
    for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_variable, str(max(1, len(os.sched_getaffinity(0)) // _WORKERS)))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
# Files whose tests share what is costly to make (a module fixture, the temple's reconstruction, a Ray
# cluster, an X display) run on one xdist worker each; the CLI's end-to-end tests, which share nothing
# costly, are dealt out one by one.
_ONE_WORKER = {"test_export": "temple", "test_real_and_hard_captures": "temple", "test_reconstruct": "temple"}
_DEALT_OUT = {"test_cli"}


def _module(item) -> str:
    return item.module.__name__.rsplit(".", 1)[-1] if item.module else ""


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(config, items):
    """Each file's tests on one worker but the CLI's, and the slow ones handed out first (xdist deals
    work in this order: the long runs last left one worker idle for minutes); a file's tests stay
    together, so that its module fixtures are made once."""
    slow_modules = {_module(i) for i in items if i.get_closest_marker("slow")}
    position = {}
    for i, item in enumerate(items):
        module = _module(item)
        position.setdefault(module, i)
        if module not in _DEALT_OUT:
            item.add_marker(pytest.mark.xdist_group(_ONE_WORKER.get(module, module)))

    def order(item):
        module = _module(item)
        dealt_slow = module in _DEALT_OUT and item.get_closest_marker("slow") is not None
        return (not dealt_slow, module not in slow_modules, position[module])

    items.sort(key=order)  # stable: a file's tests keep their order


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared reference photographs (../shared/data beside the repository); a test that needs them
    is skipped, with the reason, on a clone without them."""
    path = SHARED / "data"
    if not path.is_dir():
        pytest.skip(f"../shared/data not found (looked for {path})")
    return path


@pytest.fixture(scope="session")
def torus_work(tmp_path_factory, worker_id):
    """One reconstruction shared by the tests that read it: the torus octa:1 at 256x192, given poses,
    proxies of 300 and 1200 faces. (capture folder, WORK folder, report); copy WORK before changing it.
    Made once for all xdist workers (the first to ask makes it, the others wait for it): each worker
    making its own took both 130-160 s side by side."""
    import fcntl

    from capture.files import read_json, write_json
    from reconstruct.pipeline import ReconstructOptions, reconstruct
    from sample_synthetic.synth import SynthSettings, synthesize

    # the workers' temporary folders share one parent; a run without xdist owns its own
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if worker_id != "master" else base) / "torus_work"
    root.mkdir(exist_ok=True)
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the worker dies
        if not (root / "report.json").is_file():
            synthesize(root / "capture", SynthSettings(scene="torus", layout="octa:1", size=(256, 192)),
                       progress=False)
            report = reconstruct(root / "capture", root / "work", ReconstructOptions(proxy_faces=(300, 1200)),
                                 progress=False)
            write_json(root / "report.json", report)  # atomic: its presence says the work is whole
    return root / "capture", root / "work", read_json(root / "report.json")


@pytest.fixture(scope="session")
def temple_work(shared_data, tmp_path_factory):
    """One reconstruction of the templeSparseRing photographs (poses estimated by SfM, 6 depth views at
    480 px, proxies of 500 and 2000 faces), shared by the tests that read it: (WORK folder, report)."""
    from reconstruct.pipeline import ReconstructOptions, reconstruct

    work = tmp_path_factory.mktemp("temple_work") / "work"
    report = reconstruct(shared_data / "middlebury" / "templeSparseRing", work,
                         ReconstructOptions(depth_views=6, proxy_faces=(500, 2000), dense_max_size=480), progress=False)
    return work, report


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    from capture.pose import quaternion_to_rotation

    return quaternion_to_rotation(q)


os.environ.setdefault("PHOTOIMPOSTOR_GL_BACKEND", "egl")


def png_header_claiming(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height RGB pixels over a few bytes of data (a bomb)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + \
        chunk(b"IEND", b"")
