"""Results computed once per process, keyed by what went into them: leave-one-out and tuning bake one
source about ten times, and what does not depend on the photo left out (a source's LODs, their shells,
the textured mesh's UV atlas) need not be made again. Callers copy what they hand on."""
from __future__ import annotations

import hashlib

import numpy as np

PER_KIND = 8  # results kept of each kind: a few sources at a time (a bench's, a test module's)
_made: dict = {}


def once(what: str, key: tuple, make):
    """make(), computed once per process for (`what`, `key`); the oldest of its kind is dropped past PER_KIND."""
    if (what, key) not in _made:
        same = [k for k in _made if k[0] == what]
        if len(same) >= PER_KIND:
            del _made[same[0]]
        _made[(what, key)] = make()
    return _made[(what, key)]


def forget() -> None:
    """Drop every result (the benchmarks measure what they save)."""
    _made.clear()


def digest(*arrays: np.ndarray) -> str:
    """SHA-256 of the arrays' bytes, in order."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()
