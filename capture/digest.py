"""Digests that key a resumable output by what went into it (after hloc, which names outputs after
their inputs): file contents, settings and the code that made it. A stage whose digest matches the
one recorded beside its outputs is up to date; any other is run again.

Contents, not size and modification time: two phones' `IMG_0001.jpg` may match in both, and reading
is cheap (monstree's 23 photos of 12 Mpx, 85 MB: 0.21 s with SHA-256, measured 2026-12-23).
"""
from __future__ import annotations

import hashlib
import importlib
import json
from pathlib import Path

KEY_HEX = 16  # hex digits of a key: 64 bits, no collision between the runs of one folder


def of(value) -> str:
    """The key of a JSON-able value (dicts by sorted keys; other objects by str)."""
    text = json.dumps(value, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:KEY_HEX]


def file_digest(path) -> str:
    """SHA-256 of a file's bytes; "missing" for a file that is not there."""
    path = Path(path)
    if not path.is_file():
        return "missing"
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def files_digest(root, names) -> str:
    """The key of the files `names` under `root` (their names and contents, in the order given)."""
    root = Path(root)
    return of([(name, file_digest(root / name)) for name in names])


def folder_digest(folder) -> str | None:
    """The key of every file under `folder` (relative names and contents); None without the folder."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    return files_digest(folder, sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()))


def code_version(*modules: str) -> str:
    """The key of the source of `modules` (dotted names; a package counts every .py and shader file in
    it): a stage made by other code is made again."""
    parts = []
    for name in modules:
        module = importlib.import_module(name)
        path = Path(module.__file__)
        files = ([path] if path.name != "__init__.py" else
                 sorted(p for p in path.parent.rglob("*") if p.suffix in (".py", ".glsl")))
        parts += [(str(p.relative_to(path.parent)), hashlib.sha256(p.read_bytes()).hexdigest()) for p in files]
    return of(parts)
