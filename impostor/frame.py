"""The frame both backends render in: the bundle translated to its centre (made once, float64).

float32 keeps its precision there for an object of any size at any distance from the origin (1e-3
units across, 1e5 units away). Depth is camera z and normals are directions, so nothing a render
returns moves with the frame.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from capture import Pose
from capture.mesh import Mesh, read_mesh

from .bundle import TEXMESH, Bundle
from .texmesh import TexturedMesh, read_texmesh


def shifted(pose: Pose, offset: np.ndarray) -> Pose:
    """The same camera in a frame whose origin is `offset` (world): x = R (X' + offset) + t."""
    return Pose(pose.R, pose.t + pose.R @ offset)


def _translated(mesh: Mesh, by: np.ndarray) -> Mesh:
    return replace(mesh, vertices=mesh.vertices + by)


def is_centred(bundle: Bundle) -> bool:
    return "_frame_offset" in bundle.__dict__


def centred(bundle: Bundle) -> Bundle:
    """`bundle` in the frame translated to its centre (itself when that is the origin already)."""
    offset = np.asarray(bundle.center, dtype=np.float64)
    if not offset.any() or is_centred(bundle):
        return bundle
    if "_centred" not in bundle.__dict__:
        proxies = [replace(p, mesh=_translated(p.mesh, -offset), shell=None if p.shell is None else replace(
            p.shell, mesh=_translated(p.shell.mesh, -offset), field_origin=p.shell.field_origin - offset))
            for p in bundle.proxies]
        frame = replace(bundle, views=[replace(v, pose=shifted(v.pose, offset)) for v in bundle.views],
                        proxies=proxies, center=np.zeros(3))
        frame.__dict__["_frame_offset"] = offset
        bundle.__dict__["_centred"] = frame
    return bundle.__dict__["_centred"]


def source_mesh(bundle: Bundle) -> Mesh:
    """The surface the bundle was baked from (the `mesh` baseline), in the bundle's frame, read once."""
    cache = bundle.__dict__.setdefault("_source_mesh", {})
    if "mesh" not in cache:
        path = bundle.source_mesh_path()
        if path is None:
            raise ValueError("this bundle records no source mesh; the 'mesh' baseline needs one")
        cache["mesh"] = _translated(read_mesh(path), -bundle.__dict__.get("_frame_offset", np.zeros(3)))
    return cache["mesh"]


def texmesh(bundle: Bundle) -> TexturedMesh:
    """The textured-mesh baseline (impostor.texmesh), in the bundle's frame, read once."""
    cache = bundle.__dict__.setdefault("_source_mesh", {})
    if "texmesh" not in cache:
        entry = bundle.texmesh_entry()
        if entry is None:
            raise ValueError("this bundle has no textured mesh; the 'texmesh' baseline needs one "
                             "(bake --texmesh, or a bundle `run` made)")
        tm = read_texmesh(bundle.root, entry, str(bundle.root / TEXMESH))
        cache["texmesh"] = replace(tm, vertices=tm.vertices - bundle.__dict__.get("_frame_offset", np.zeros(3)))
    return cache["texmesh"]
