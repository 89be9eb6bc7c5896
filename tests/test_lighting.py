"""Relighting from reference normal maps and self-shadowing, against GT renders and ray casting."""
import numpy as np
import open3d as o3d
import pytest

from capture import depth_to_points, read_capture, write_model
from capture.mesh import read_mesh
from impostor.bake import bake
from impostor.bundle import read_bundle
from impostor.frame import centred
from impostor.gl import gl_renderer
from impostor.methods import RenderOptions
from impostor.metrics import compare
from impostor.render import render
from photoimpostor.heldout import held_out_model
from sample_synthetic.render import Shading
from sample_synthetic.synth import SynthSettings, synthesize

pytestmark = pytest.mark.slow  # end-to-end work: outside the fast tier (-m "not slow")

SIZE = 128
LIGHT = (0.3, 0.8, 0.5)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("relight")
    synthesize(root / "albedo", SynthSettings(scene="rock", layout="octa:1", size=(SIZE, SIZE),
                                              shading=Shading(lit=False)), progress=False)
    bake(root / "albedo", root / "bundle", (2000,), progress=False)
    bundle = read_bundle(root / "bundle")
    write_model(root / "cams", held_out_model(SIZE, bundle.radius, 2, bundle.center))
    lit = synthesize(root / "lit", SynthSettings(scene="rock", cameras=str(root / "cams"),
                                                 shading=Shading(lit=True, light_direction=LIGHT)), progress=False)
    return root, bundle, lit


def test_a_relightable_bundle_stores_its_normal_maps_within_a_degree(scene):
    root, bundle, _ = scene
    assert bundle.relightable
    capture = read_capture(root / "albedo")
    for view in bundle.views:
        truth = capture[view.name]
        valid = truth.depth > 0
        cos = np.einsum("nc,nc->n", view.normals[valid].astype(np.float64), truth.normals[valid])
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 1.0 and not view.normals[~valid].any()


def test_relit_impostor_matches_the_lit_ground_truth(scene):
    _, bundle, lit = scene
    for view in lit:
        relit = render(bundle, view.camera, view.pose, "refine", RenderOptions(light=LIGHT, shadows=False))
        albedo = render(bundle, view.camera, view.pose, "refine")
        a = compare(view.image / 255.0, view.depth, relit.color, relit.depth)
        b = compare(view.image / 255.0, view.depth, albedo.color, albedo.depth)
        print(f"relit {a['psnr_interior']:.2f} dB vs not relit {b['psnr_interior']:.2f} dB")
        assert a["psnr_interior"] > 28 and a["psnr_interior"] > b["psnr_interior"] + 5


def _raycast_shadow(mesh, view, light):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    X = depth_to_points(view.camera, view.pose, view.depth)[view.mask]
    n = view.normals[view.mask]
    rays = np.hstack([X + 2e-3 * n, np.broadcast_to(light, X.shape)]).astype(np.float32)
    return np.isfinite(scene.cast_rays(rays)["t_hit"].numpy()), (n @ light) > 0.05


def test_shadows_of_the_reconstructed_relief_match_ray_casting(scene):
    root, bundle, lit = scene
    mesh = read_mesh(root / "albedo" / "gt" / "mesh.ply")
    light = np.asarray(LIGHT) / np.linalg.norm(LIGHT)
    for view in lit:
        gl = render(bundle, view.camera, view.pose, "refine", RenderOptions(light=LIGHT), "gl")
        cpu = render(bundle, view.camera, view.pose, "refine", RenderOptions(light=LIGHT), "cpu")
        both = gl.mask & cpu.mask
        assert (gl.shadow[both] == cpu.shadow[both]).mean() > 0.99
        assert np.abs(gl.color[both] - cpu.color[both]).mean() < 1 / 255
        truth, facing = _raycast_shadow(mesh, view, light)
        sel = gl.mask[view.mask] & facing
        agreement = (gl.shadow[view.mask][sel] == truth[sel]).mean()
        print(f"shadow agreement with ray casting: {agreement:.3f} ({truth[sel].mean():.2f} of pixels shadowed)")
        assert agreement > 0.85


@pytest.mark.parametrize("method", ["vdtm", "perpixel", "refine"])
def test_relit_frames_agree_in_gl_and_on_the_cpu(scene, method):
    """The lit half of the backends' parity grid (tests/test_impostor.py has the unlit half)."""
    _, bundle, lit = scene
    view = lit[0]
    options = RenderOptions(light=LIGHT, shadows=False)
    g, c = (render(bundle, view.camera, view.pose, method, options, b) for b in ("gl", "cpu"))
    both = g.mask & c.mask
    assert both.sum() > 0.99 * max(g.mask.sum(), c.mask.sum())
    assert np.abs(g.color[both] - c.color[both]).mean() < 1 / 255
    cos = np.einsum("nc,nc->n", g.normals[both], c.normals[both]) / (
        np.linalg.norm(g.normals[both], axis=1) * np.linalg.norm(c.normals[both], axis=1) + 1e-12)
    assert np.percentile(cos, 1) > 0.999


def test_supersampled_relit_frames_keep_their_normals_and_shadows(scene):
    _, bundle, lit = scene
    view = lit[0]
    one = render(bundle, view.camera, view.pose, "perpixel", RenderOptions(light=LIGHT))
    four = render(bundle, view.camera, view.pose, "perpixel", RenderOptions(light=LIGHT, supersample=2))
    assert four.normals is not None and four.shadow is not None
    both = one.mask & four.mask
    cos = np.einsum("nc,nc->n", one.normals[both], four.normals[both]) / (
        np.linalg.norm(one.normals[both], axis=1) * np.linalg.norm(four.normals[both], axis=1) + 1e-12)
    assert np.median(cos) > 0.99
    assert (one.shadow[both] == four.shadow[both]).mean() > 0.9 and four.shadow[both].any()
    assert not four.shadow[~four.mask].any() and not four.normals[~four.mask].any()


def test_unlit_frames_skip_normals_and_the_shadow_pass(scene):
    _, bundle, lit = scene
    view = lit[0]
    fresh = read_bundle(bundle.root)
    r = render(fresh, view.camera, view.pose, "perpixel")
    assert r.shadow is None and r.normals is None
    assert "normals" not in gl_renderer(centred(fresh))._cache  # the normal maps were never uploaded
    r = render(fresh, view.camera, view.pose, "perpixel", RenderOptions(light=LIGHT, shadows=False))
    assert r.normals is not None and not r.shadow.any()


def test_baked_lighting_cannot_be_relit(tmp_path):
    synthesize(tmp_path / "c", SynthSettings(layout="octa:0", size=(48, 48)), progress=False)
    bundle = bake(tmp_path / "c", tmp_path / "b", (300,), progress=False)
    v = bundle.views[0]
    with pytest.raises(ValueError, match="unlit capture"):
        render(read_bundle(tmp_path / "b"), v.camera, v.pose, "perpixel", RenderOptions(light=LIGHT))
