import os
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = SHARED / "data"
    assert path.is_dir(), f"shared reference data expected at {path} (the folder beside the repository)"
    return path


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    from capture.pose import quaternion_to_rotation

    return quaternion_to_rotation(q)


os.environ.setdefault("PHOTOIMPOSTOR_GL_BACKEND", "egl")
