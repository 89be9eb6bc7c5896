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
    directions = ViewSphere.octahedron(2).vertices[18:][[5]]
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


@pytest.mark.parametrize("where", ["on a reference (octahedron vertex)", "on an edge midpoint", "on a face centre"])
def test_degenerate_barycentrics_on_the_view_sphere(unit, where):
    bundle, camera, _ = unit
    sphere = ViewSphere.octahedron(1)
    a, b, c = sphere.vertices[sphere.faces[0]]
    direction = {"on a reference (octahedron vertex)": a, "on an edge midpoint": a + b,
                 "on a face centre": a + b + c}[where]
    pose = poses_from_directions(direction[None] / np.linalg.norm(direction), frame_distance(bundle.radius, camera),
                                 bundle.center)[0]
    bary = render(bundle, camera, pose, "vdtm", RenderOptions(proxy_faces=1500, vdtm_weights="barycentric"))
    chosen = render(bundle, camera, pose, "perpixel", RenderOptions(proxy_faces=1500))
    assert np.isfinite(bary.color).all() and np.isfinite(bary.weights).all()
    weights = bary.weights[bary.mask]
    assert np.allclose(weights.sum(-1), 1, atol=1e-3) and (weights >= 0).all()  # half-float targets
    both = bary.mask & chosen.mask
    assert both.sum() > 0.95 * (bary.mask | chosen.mask).sum()
    assert np.abs(bary.color[both] - chosen.color[both]).mean() < 8 / 255  # a blend against one view


@pytest.mark.parametrize("fov_deg", [1.0, 150.0], ids=["telephoto 1 deg", "wide 150 deg"])
def test_extreme_focal_lengths_render_the_same_in_gl_and_on_the_cpu(unit, fov_deg):
    bundle, _, poses = unit
    camera = Camera.from_fov(SIZE, SIZE, fov_deg)
    direction = poses[0].center - bundle.center
    pose = poses_from_directions(direction[None] / np.linalg.norm(direction), frame_distance(bundle.radius, camera),
                                 bundle.center)[0]  # from near for the wide lens, from 136 radii for the long one
    for method in ("perpixel", "refine"):
        g = render(bundle, camera, pose, method, RenderOptions(proxy_faces=1500), "gl")
        c = render(bundle, camera, pose, method, RenderOptions(proxy_faces=1500), "cpu")
        both = g.mask & c.mask
        assert g.mask.mean() > 0.02 and both.sum() > 0.99 * (g.mask | c.mask).sum(), method
        assert np.abs(g.color[both] - c.color[both]).mean() < 1 / 255, method


def test_duplicate_references_and_hostile_depth_values_stay_finite(unit):
    """An exactly duplicated view, one depth map with holes, one with huge values: no NaN, and the
    duplicate (a retake: it takes no candidate's place) changes nothing."""
    bundle, camera, poses = unit
    duplicated = replace(bundle, views=bundle.views + [bundle.views[0]], view_sphere_level=None)
    hostile_views = [replace(v, depth=v.depth.copy()) for v in bundle.views]
    hostile_views[1].depth[::3, ::3] = 0                                 # holes
    hostile_views[2].depth[hostile_views[2].depth > 0] *= np.float32(1e20)  # far beyond anything
    hostile = replace(bundle, views=hostile_views)
    for method in ("vdtm", "perpixel", "refine"):
        options = RenderOptions(proxy_faces=1500, vdtm_weights="ulr")
        base = render(replace(bundle, view_sphere_level=None), camera, poses[0], method, options)
        dup = render(duplicated, camera, poses[0], method, options)
        assert np.array_equal(dup.color, base.color) and np.array_equal(dup.depth, base.depth), method
        for backend in ("gl", "cpu"):
            r = render(hostile, camera, poses[0], method, options, backend)
            assert np.isfinite(r.color).all() and np.isfinite(r.depth).all() and r.mask.mean() > 0.05, (method, backend)
