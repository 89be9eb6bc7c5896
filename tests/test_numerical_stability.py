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
from impostor.methods import RenderOptions, VdtmOptions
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
    bary = render(bundle, camera, pose, "vdtm", RenderOptions(proxy_faces=1500, vdtm=VdtmOptions("barycentric")))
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
        options = RenderOptions(proxy_faces=1500, vdtm=VdtmOptions("ulr"))
        base = render(replace(bundle, view_sphere_level=None), camera, poses[0], method, options)
        dup = render(duplicated, camera, poses[0], method, options)
        assert np.array_equal(dup.color, base.color) and np.array_equal(dup.depth, base.depth), method
        for backend in ("gl", "cpu"):
            r = render(hostile, camera, poses[0], method, options, backend)
            assert np.isfinite(r.color).all() and np.isfinite(r.depth).all() and r.mask.mean() > 0.05, (method, backend)


def _gl_and_cpu_agree(bundle, camera, pose, methods=("perpixel", "refine"), options=RenderOptions(proxy_faces=1500)):
    out = {}
    for method in methods:
        g = render(bundle, camera, pose, method, options, "gl")
        c = render(bundle, camera, pose, method, options, "cpu")
        for r in (g, c):
            assert np.isfinite(r.color).all() and np.isfinite(r.depth).all(), method
        both = g.mask & c.mask
        assert g.mask.mean() > 0.02 and both.sum() > 0.99 * (g.mask | c.mask).sum(), method
        assert np.abs(g.color[both] - c.color[both]).mean() < 1 / 255, method
        out[method] = g
    return out


def test_near_and_far_planes_far_apart(unit):
    """A camera 1.1 radii from the centre: the near plane a thousandth of the radius, the far one two
    radii away (a 2000:1 depth range in float32)."""
    bundle, _, poses = unit
    camera = Camera.from_fov(SIZE, SIZE, 120)
    direction = poses[0].center - bundle.center
    pose = poses_from_directions(direction[None] / np.linalg.norm(direction), 1.1 * bundle.radius, bundle.center)[0]
    _gl_and_cpu_agree(bundle, camera, pose)


@pytest.mark.parametrize("elevation_deg", [0.0, 0.5], ids=["edge-on", "half a degree above the plane"])
def test_grazing_views_of_the_torus_plane(unit, elevation_deg):
    bundle, camera, _ = unit
    e = np.radians(elevation_deg)
    direction = np.array([np.cos(e) * np.cos(0.3), np.cos(e) * np.sin(0.3), np.sin(e)])  # the torus lies in z = 0
    pose = poses_from_directions(direction[None], frame_distance(bundle.radius, camera), bundle.center)[0]
    _gl_and_cpu_agree(bundle, camera, pose)


def test_a_near_duplicate_reference_changes_nothing(unit):
    """A retake a millionth of the distance away and 1e-6 rad turned: it takes no candidate's place."""
    bundle, camera, poses = unit
    v = bundle.views[0]
    turn = Pose.from_quaternion([1, 1e-6, 0, 0], [0, 0, 0]).R
    retake = replace(v, pose=Pose(turn @ v.pose.R, turn @ v.pose.t + 1e-6 * np.linalg.norm(v.pose.t)))
    base = replace(bundle, view_sphere_level=None)
    near_dup = replace(bundle, views=bundle.views + [retake], view_sphere_level=None)
    for method in ("vdtm", "perpixel", "refine"):
        options = RenderOptions(proxy_faces=1500, vdtm=VdtmOptions("ulr"))
        a, b = render(base, camera, poses[0], method, options), render(near_dup, camera, poses[0], method, options)
        assert np.array_equal(a.color, b.color) and np.array_equal(a.depth, b.depth), method


def test_sliver_and_degenerate_proxy_triangles_change_nothing(unit):
    """The proxy with zero-area triangles (a repeated vertex) and needle slivers along its edges added:
    they cover no pixel centre, so the image is the same and nothing is NaN."""
    bundle, camera, poses = unit
    proxy = bundle.proxy(1500)
    f = proxy.mesh.faces
    degenerate = np.stack([f[:, 0], f[:, 0], f[:, 1]], 1)                           # repeated vertex
    v = proxy.mesh.vertices
    needles = len(v) + np.arange(len(f))                                            # a vertex 1e-9 off each edge
    tip = v[f[:, 0]] + (1 + 1e-9) * (v[f[:, 1]] - v[f[:, 0]])
    slivers = np.stack([f[:, 0], f[:, 1], needles], 1)
    mesh = Mesh(np.vstack([v, tip]), np.vstack([f, degenerate, slivers])).with_normals()
    damaged = replace(bundle, proxies=[replace(proxy, mesh=mesh)])
    for method in ("vdtm", "perpixel"):
        options = RenderOptions(proxy_faces=1500)
        a, b = render(bundle, camera, poses[0], method, options), render(damaged, camera, poses[0], method, options)
        assert np.isfinite(b.color).all() and np.isfinite(b.depth).all()
        assert (a.mask == b.mask).mean() > 0.999 and np.abs(a.color - b.color).mean() < 0.5 / 255, method


def test_depth_quantized_to_16_bits_over_a_wide_range_stays_close(unit):
    """Reference depth in 16-bit steps over [0, 100 radii] (a careless encoder's range, 1.5e-3 radii a
    step): the image moves by less than a grey level on average, with no NaN."""
    from impostor.encoding import decode_depth, encode_depth

    bundle, camera, poses = unit
    step = 100 * bundle.radius / 65534
    quantized = replace(bundle, views=[replace(v, depth=decode_depth(encode_depth(v.depth, 0.0, step), 0.0, step))
                                       for v in bundle.views])
    for method in ("perpixel", "refine"):
        a = render(bundle, camera, poses[0], method, RenderOptions(proxy_faces=1500))
        b = render(quantized, camera, poses[0], method, RenderOptions(proxy_faces=1500))
        assert np.isfinite(b.color).all()
        both = a.mask & b.mask
        assert both.sum() > 0.99 * (a.mask | b.mask).sum() and np.abs(a.color[both] - b.color[both]).mean() < 1 / 255
