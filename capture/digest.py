"""Digests that key a resumable output by what went into it (after hloc, which names outputs after
their inputs): file contents, settings and the code that made it. A stage whose digest matches the
one recorded beside its outputs is up to date; any other is run again.

Contents, not size and modification time: two phones' `IMG_0001.jpg` may match in both, and reading
is cheap (monstree's 23 photos of 12 Mpx, 85 MB: 0.21 s with SHA-256, measured 2026-12-23).
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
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
    it) and of every module of their source tree that they import, directly or through others (a
    capture/ helper a stage calls is its code too): a stage made by other code is made again."""
    root = Path(importlib.import_module(modules[0].split(".")[0]).__file__).resolve().parent.parent
    files: set[Path] = set()
    pending, seen = [(m, True) for m in modules], set()
    while pending:
        name, whole = pending.pop()
        if (name, whole) in seen:
            continue
        seen.add((name, whole))
        for path in _tree_files(name, root, whole) - files:
            files.add(path)
            pending += [(m, False) for m in _imports(path, root)]
    return of(sorted((str(p.relative_to(root)), hashlib.sha256(p.read_bytes()).hexdigest()) for p in files))


def _tree_files(name: str, root: Path, whole: bool) -> set[Path]:
    """The source files of module `name` if it lies in the source tree under `root` (a package: its
    __init__, or with `whole` all of its .py and shader files), else none (the standard library,
    installed packages, names that are not modules)."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return set()
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        return set()
    path = Path(spec.origin).resolve()
    try:
        inside = path.relative_to(root).parts[0] == name.split(".")[0]
    except ValueError:
        inside = False
    if not inside:
        return set()
    if path.name != "__init__.py" or not whole:
        return {path}
    return {p for p in path.parent.rglob("*") if p.suffix in (".py", ".glsl") and "__pycache__" not in p.parts}


_IMPORTS: dict[tuple[str, int, int], list[str]] = {}  # (file, mtime_ns, size) -> the modules it names


def _imports(path: Path, root: Path) -> list[str]:
    """The modules a Python file under `root` imports (at any depth: imports inside functions count),
    relative ones resolved; `from m import n` also names m.n, which may be a module."""
    import ast

    if path.suffix != ".py":
        return []
    stat = path.stat()
    key = (str(path), stat.st_mtime_ns, stat.st_size)
    if key not in _IMPORTS:
        parts = path.relative_to(root).with_suffix("").parts
        package = ".".join(parts[:-1])  # a package's __init__ resolves against the package itself
        names = []
        for node in ast.walk(ast.parse(path.read_bytes(), str(path))):
            if isinstance(node, ast.Import):
                names += [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                try:
                    module = importlib.util.resolve_name("." * node.level + (node.module or ""), package) \
                        if node.level else node.module
                except (ImportError, ValueError):
                    continue
                names += [module] + [f"{module}.{a.name}" for a in node.names]
        _IMPORTS[key] = names
    return _IMPORTS[key]
