"""Numerical stability: the same impostor at extreme scales and far from the origin renders the same
image, in GL (float32) and on the CPU (float64), with no NaN; each case is named."""
from dataclasses import replace

import numpy as np
import pytest

from capture import Camera, Pose
from capture.layouts import ViewSphere, poses_from_directions
from capture.mesh import Mesh
from impostor.bake import bake
from impostor.bundle import read_bundle
from impostor.methods import RenderOptions
from impostor.render import render
from sample_synthetic.synth import SynthSettings, frame_distance, synthesize

SIZE = 96


@pytest.fixture(scope="module")
def unit(tmp_path_factory):
    root = tmp_path_factory.mktemp("stability")
    synthesize(root / "capture", SynthSettings(scene="torus", layout="octa:1", size=(SIZE, SIZE)), progress=False)
    bundle = bake(root / "capture", root / "bundle", (300, 1500), progress=False)
    camera = Camera.from_fov(SIZE, SIZE, 50)
    directions = ViewSphere.octahedron(2).vertices[18:][[0, 5]]
    return read_bundle(root / "bundle"), camera, poses_from_directions(directions, frame_distance(bundle.radius, camera),
                                                                       bundle.center)


def _moved(pose: Pose, scale: float, offset: np.ndarray) -> Pose:
    centre = scale * pose.center + offset
    return Pose(pose.R, -pose.R @ centre)


def _similar(bundle, scale: float, offset: np.ndarray):
    """The bundle scaled about the origin and moved by `offset`: the same scene, other numbers."""
    def mesh(m):
        return Mesh(m.vertices * scale + offset, m.faces).with_normals()

    views = [replace(v, pose=_moved(v.pose, scale, offset), depth=(v.depth * scale).astype(np.float32))
             for v in bundle.views]
    proxies = [replace(p, mesh=mesh(p.mesh), shell=replace(
        p.shell, mesh=mesh(p.shell.mesh), offset=p.shell.offset * scale, inner=p.shell.inner * scale,
        field=(p.shell.field * scale).astype(np.float32), field_origin=p.shell.field_origin * scale + offset,
        field_spacing=p.shell.field_spacing * scale)) for p in bundle.proxies]
    return replace(bundle, views=views, proxies=proxies, center=bundle.center * scale + offset,
                   radius=bundle.radius * scale)


CASES = {"tiny (1e-3)": (1e-3, 0.0), "huge (1e4)": (1e4, 0.0), "1e5 from the origin": (1.0, 1e5),
         "tiny and 1e5 from the origin": (1e-3, 1e5), "huge and 1e5 from the origin": (1e4, 1e5)}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("method", ["vdtm", "perpixel", "refine"])
def test_scale_and_offset_do_not_change_the_image(unit, case, method):
    bundle, camera, poses = unit
    scale, distance = CASES[case]
    offset = distance * np.array([1.0, 0.3, -0.2])
    moved = _similar(bundle, scale, offset)
    options = RenderOptions(proxy_faces=1500)
    for pose in poses:
        reference = render(bundle, camera, pose, method, options, "gl")
        for backend in ("gl", "cpu"):
            r = render(moved, camera, _moved(pose, scale, offset), method, options, backend)
            assert np.isfinite(r.color).all() and np.isfinite(r.depth).all()
            both, union = r.mask & reference.mask, r.mask | reference.mask
            assert both.sum() >= 0.995 * union.sum(), (backend, both.sum() / union.sum())
            assert np.abs(r.color[both] - reference.color[both]).mean() < 0.2 / 255, backend
            rel = np.abs(r.depth[both] / scale - reference.depth[both]) / reference.depth[both]
            assert np.median(rel) < 1e-5, backend
