"""Bundles, view choice, and the four renderers: GL against the CPU reference, and against GT."""
import json
import shutil

import numpy as np
import pytest

from capture import Camera, CaptureError, read_capture, write_model
from capture.colmap import Points3D, SparseModel
from capture.layouts import ViewSphere, poses_from_directions
from capture.mesh import read_mesh
from capture.coverage import choose_views
from capture.mesh import surface_samples
from impostor.bake import bake, visibility_matrix
from impostor.bundle import bundle_bytes, read_bundle
from impostor.methods import (RECONSTRUCTION_DEFAULTS, PerpixelOptions, RefineOptions, RenderOptions, VdtmOptions,
                              with_options)
from impostor.metrics import compare
from impostor.render import render, resolved
from impostor.render_cameras import render_cameras
from impostor.views import candidate_views, nearest_by_angle
from sample_synthetic.synth import SynthSettings, frame_distance, synthesize

SIZE = 96


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    root = tmp_path_factory.mktemp("impostor")
    synthesize(root / "capture", SynthSettings(scene="torus", layout="octa:1", size=(SIZE, SIZE)), progress=False)
    bake(root / "capture", root / "bundle", (300, 1500), progress=False)
    return root


@pytest.fixture(scope="module")
def bundle(work):
    return read_bundle(work / "bundle")


def held_out(bundle, count=3, size=SIZE):
    camera = Camera.from_fov(size, size, 50)
    mids = ViewSphere.octahedron(2).vertices[18:]
    dirs = mids[np.linspace(0, len(mids) - 1, count).round().astype(int)]
    return camera, poses_from_directions(dirs, frame_distance(bundle.radius, camera), bundle.center)


@pytest.mark.parametrize("box", [(50, 430, 100, 540), (0, 480, 0, 640), (0, 4, 630, 640), (200, 202, 300, 301)],
                         ids=["inside", "whole image", "a corner", "under a window"])
def test_compare_takes_its_ssim_from_one_map_on_the_union_box_and_gets_the_whole_images(box):
    from impostor.metrics import interior_mask, ssim

    rng = np.random.default_rng(3)
    truth = rng.random((480, 640, 3))
    color = np.clip(truth + 0.05 * rng.standard_normal(truth.shape), 0, 1)
    truth_depth, depth = np.zeros((480, 640)), np.zeros((480, 640))
    truth_depth[box[0]:box[1], box[2]:box[3]] = 1
    depth[box[0] + 3:box[1] + 2, box[2] - 1:box[3]] = 1  # a little off: union, interior and IoU differ
    f = compare(truth, truth_depth, color, depth)
    gm, m = truth_depth > 0, depth > 0
    gtc, c = np.where(gm[..., None], truth, 0.0), np.where(m[..., None], color, 0.0)
    assert f["ssim_union"] == ssim(gtc, c, gm | m)
    inner = interior_mask(gm, m)
    assert f["ssim_interior"] == ssim(gtc, c, inner) if inner.any() else np.isnan(f["ssim_interior"])


def test_bundle_holds_views_proxies_and_the_view_sphere(bundle):
    assert len(bundle.views) == 18 and bundle.view_sphere_level == 1
    assert [p.faces for p in bundle.proxies] == [300, 1500]
    coarse, fine = bundle.proxies
    assert fine.error["chamfer"] < coarse.error["chamfer"] < 0.02
    assert len(fine.mesh.faces) <= 1500


def test_stored_views_match_the_capture_within_their_encodings(bundle, work):
    capture = read_capture(work / "capture")
    m = json.loads((work / "bundle" / "manifest.json").read_text())
    for view, entry in zip(bundle.views, m["views"]):
        truth = capture[view.name]
        valid = truth.depth > 0
        assert ((view.depth > 0) == valid).all()
        assert np.abs(view.depth - truth.depth)[valid].max() <= entry["depth_code"]["step"] / 2 + 1e-6
        np.testing.assert_array_equal(view.color, truth.image[..., :3])  # lossless
        assert view.normals is None  # a lit capture cannot be relit: its normal maps are not stored
    raw = sum(16 * v.depth.size for v in bundle.views)  # what float32 depth and normals took before
    assert bundle_bytes(work / "bundle") < raw / 3
    assert bundle_bytes(work / "bundle", with_source_mesh=True) > bundle_bytes(work / "bundle")


def test_a_bundle_baked_without_its_source_mesh_renders_and_refuses_only_the_mesh_baseline(work, tmp_path):
    lean = bake(work / "capture", tmp_path / "lean", (300,), keep_source_mesh=False, progress=False)
    assert not (tmp_path / "lean" / "source_mesh.ply").exists() and lean.source_mesh_path() is None
    camera, poses = held_out(lean, 1)
    assert render(lean, camera, poses[0], "perpixel").mask.mean() > 0.05
    with pytest.raises(ValueError, match="no source mesh"):
        render(lean, camera, poses[0], "mesh")


def test_a_bundle_baked_again_with_fewer_views_keeps_no_file_it_no_longer_names(work, tmp_path):
    root = tmp_path / "b"
    shutil.copytree(work / "bundle", root)  # 18 views, LODs 300 and 1500
    fewer = bake(work / "capture", root, (300,), reference_views=6, progress=False)
    assert len(fewer.views) == 6
    manifest = json.loads((root / "manifest.json").read_text())
    named = {f for v in manifest["views"] for f in v["files"].values()} | {
        f for p in manifest["proxies"] for f in (p["file"], p["shell"]["file"], p["shell"]["field_file"])}
    on_disk = {p.relative_to(root).as_posix() for d in ("views", "proxy") for p in (root / d).rglob("*") if p.is_file()}
    assert on_disk == named and len(manifest["views"]) == 6 and len(manifest["proxies"]) == 1
    assert bundle_bytes(root) < bundle_bytes(work / "bundle") / 2


def test_a_source_is_decimated_once_and_each_bake_gets_its_own_copy(work):
    from capture.mesh import simplify_lods
    from impostor.bake import _decimated

    source = read_mesh(work / "capture" / "gt" / "mesh.ply")
    first = _decimated(source, (1500, 300))
    for a, b in zip(first, simplify_lods(source, (300, 1500))):  # what decimating again gives
        np.testing.assert_array_equal(a.faces, b.faces)
        np.testing.assert_array_equal(a.vertices, b.vertices)
    first[0].vertices[:] = 0
    assert np.abs(_decimated(source, (300, 1500))[0].vertices).max() > 0


def test_a_shell_is_made_once_per_lod_and_each_bake_gets_its_own_copy(work):
    from capture.mesh import surface_samples
    from impostor.bake import _decimated, _shell, closed, conservative_shell

    source = read_mesh(work / "capture" / "gt" / "mesh.ply")
    lod = _decimated(source, (300,))[0]
    points, _ = surface_samples(source, 2000)
    center, radius = source.bounding_sphere()
    first = _shell(lod, source, points, radius, 300, closed(source))
    made = conservative_shell(lod, source, points, radius, 300, closed(source))  # what making it again gives
    np.testing.assert_array_equal(first.field, made.field)
    np.testing.assert_array_equal(first.mesh.vertices, made.mesh.vertices)
    assert (first.offset, first.inner) == (made.offset, made.inner)
    first.field[:] = 0
    first.mesh.vertices[:] = 0
    again = _shell(lod, source, points, radius, 300, closed(source))
    np.testing.assert_array_equal(again.field, made.field)
    np.testing.assert_array_equal(again.mesh.vertices, made.mesh.vertices)


def test_shells_enclose_the_source_surface(bundle, work):
    points, _ = surface_samples(read_mesh(work / "capture" / "gt" / "mesh.ply"), 5000, seed=7)
    for p in bundle.proxies:
        signed = p.shell.mesh.raycasting_scene().compute_signed_distance(points.astype(np.float32)).numpy()
        assert signed.max() <= 1e-6 and p.shell.offset > 0
        from impostor.cpu import field_distance, in_band

        to_proxy = p.mesh.raycasting_scene().compute_signed_distance(points.astype(np.float32)).numpy()
        np.testing.assert_allclose(field_distance(p.shell, points), to_proxy, atol=p.shell.field_spacing)
        assert in_band(p.shell, points).all()  # the band holds the whole source surface


def test_octahedral_bundles_blend_the_sphere_triangle(bundle):
    _, poses = held_out(bundle, 1)
    ids, w = candidate_views(bundle, poses[0], 3)
    face = {tuple(sorted(f)) for f in ViewSphere.octahedron(1).faces}
    assert tuple(sorted(ids)) in face and w.sum() == pytest.approx(1) and np.all(w >= 0)
    ids4, w4 = nearest_by_angle(bundle, poses[0], 4)
    assert len(ids4) == 4 and w4.sum() == pytest.approx(1) and set(ids) <= set(ids4)


def test_greedy_coverage_picks_the_views_that_add_most():
    vis = np.array([[1, 1, 0, 0, 0], [1, 1, 1, 0, 0], [0, 0, 0, 1, 1.0]])
    assert choose_views(vis, count=1) == [1]
    assert choose_views(vis, count=2) == [1, 2]  # the point nobody sees yet beats re-seeing two
    assert choose_views(vis, count=5) == [0, 1, 2]  # then redundancy, until the views run out
    assert choose_views(vis, coverage=0.6) == [1]
    assert choose_views(vis, coverage=0.7) == [1, 2]
    assert choose_views(np.zeros((2, 3)), count=2) == []  # views that see nothing add nothing


def test_a_view_subset_is_unstructured(work):
    sub = bake(work / "capture", work / "bundle_8", (300,), reference_views=8, progress=False)
    assert len(sub.views) == 8 and sub.view_sphere_level is None
    capture = read_capture(work / "capture")
    points, normals = surface_samples(read_mesh(work / "capture" / "gt" / "mesh.ply"), 40_000)
    vis = visibility_matrix(list(capture), points, normals, 0.005 * sub.radius) >= 0.3
    first_eight = vis[:8].any(axis=0).mean()
    print(f"8 views: greedy coverage {sub.provenance['surface_coverage']:.3f}, views 0-7 {first_eight:.3f}")
    assert sub.provenance["surface_coverage"] > first_eight + 0.05
    ids, w = candidate_views(read_bundle(work / "bundle_8"), sub.views[0].pose, 3)
    assert ids[0] == 0 and w[0] == pytest.approx(1.0)  # at a reference camera, that view takes all the weight


# the option grid both backends must agree over: K 3-8, bilinear / Catmull-Rom, selection screen / 3d / slid,
# frame or per-pixel weights, blending, supersampling (lit / unlit: tests/test_lighting.py)
PARITY_GRID = [("mesh", {}),
               ("vdtm", {}), ("vdtm", {"vdtm.weights": "ulr"}), ("vdtm", {"candidates": 5}),
               ("vdtm", {"candidates": 8, "bicubic": False}),
               ("perpixel", {}), ("perpixel", {"perpixel.blend": 0.02}), ("perpixel", {"perpixel.selection": "3d"}),
               ("perpixel", {"perpixel.selection": "slid"}),
               ("perpixel", {"perpixel.selection": "slid", "perpixel.blend": 0.02}),
               ("perpixel", {"candidates": 6, "bicubic": False}), ("perpixel", {"candidates": 8, "perpixel.blend": 0.02}),
               ("perpixel", {"supersample": 2}),
               ("perpixel", {"perpixel.early_out": False, "perpixel.skip_facing_away": False}),
               ("perpixel", {"perpixel.blend": 0.02, "perpixel.early_out": False}),
               ("refine", {}), ("refine", {"refine.candidates": 3, "bicubic": False}), ("refine", {"refine.candidates": 8}),
               ("refine", {"supersample": 2, "refine.fallback": True}),
               ("refine", {"refine.agreement": 0.0}), ("refine", {"refine.agreement": 1.0, "refine.slides": 0})]


@pytest.mark.parametrize("method, settings", PARITY_GRID, ids=[f"{m}-{s}" for m, s in PARITY_GRID])
def test_gl_and_cpu_backends_agree(bundle, method, settings):
    camera, poses = held_out(bundle, 3)
    options = with_options(RenderOptions(proxy_faces=300), settings)
    for pose in poses:
        g = render(bundle, camera, pose, method, options, backend="gl")
        c = render(bundle, camera, pose, method, options, backend="cpu")
        both = g.mask & c.mask
        assert both.sum() > 0.99 * max(g.mask.sum(), c.mask.sum())
        mad = np.abs(g.color[both] - c.color[both]).mean()
        same_source = (g.source[both] == c.source[both]).mean()
        print(f"{method}: mean |GL - CPU| = {255 * mad:.4f}/255, same source on {100 * same_source:.2f}%")
        assert mad <= 1 / 255 and same_source >= 0.99
        rel = np.abs(g.depth[both] - c.depth[both]) / c.depth[both]
        assert np.median(rel) < 1e-5 and np.percentile(rel, 99) < 1e-4  # float32 vs float64 bisection flips


def test_at_a_reference_camera_perpixel_returns_the_reference(bundle):
    view = bundle.views[5]
    r = render(bundle, view.camera, view.pose, "perpixel", RenderOptions(proxy_faces=1500))
    both = r.mask & (view.depth > 0)
    assert np.mean(r.source[both] == 5) > 0.95
    figures = compare(view.color / 255.0, view.depth, r.color, r.depth)
    assert figures["psnr_interior"] > 40


@pytest.fixture(scope="module")
def truth(work, bundle):
    camera, poses = held_out(bundle, 3)
    model = SparseModel({1: camera}, [(i + 1, f"held_{i}.png", 1, p) for i, p in enumerate(poses)], Points3D())
    write_model(work / "held_cameras", model)
    return synthesize(work / "held_gt", SynthSettings(scene="torus", cameras=str(work / "held_cameras")),
                      progress=False)


def _mean(bundle, truth, method, **kw):
    rows = []
    for v in truth:
        r = render(bundle, v.camera, v.pose, method, RenderOptions(**kw))
        rows.append(compare(v.image / 255.0, v.depth, r.color, r.depth))
    return {k: float(np.mean([row[k] for row in rows])) for k in rows[0]}


def test_refine_takes_relief_and_silhouettes_from_the_references(bundle, truth):
    perpixel = _mean(bundle, truth, "perpixel", proxy_faces=300, perpixel=PerpixelOptions(iterations=0))  # the thesis's rule
    refine = _mean(bundle, truth, "refine", proxy_faces=300)
    print(f"coarse proxy: perpixel {perpixel['psnr_interior']:.2f} dB IoU {perpixel['iou']:.3f}; "
          f"refine {refine['psnr_interior']:.2f} dB IoU {refine['iou']:.3f}")
    assert refine["iou"] > 0.95 and refine["iou"] > perpixel["iou"]
    assert refine["psnr_union"] > perpixel["psnr_union"] + 2
    assert refine["depth_median_rel_error"] < perpixel["depth_median_rel_error"]


def test_finer_proxies_help_the_thesis_perpixel_rule(bundle, truth):
    coarse = _mean(bundle, truth, "perpixel", proxy_faces=300, perpixel=PerpixelOptions(iterations=0))
    fine = _mean(bundle, truth, "perpixel", proxy_faces=1500, perpixel=PerpixelOptions(iterations=0))
    assert fine["psnr_interior"] > coarse["psnr_interior"] + 1


def test_blending_the_views_that_agree_removes_the_seams_of_noisy_depth(bundle, truth):
    """Reference depth off by a smooth +-1 % (a reconstruction's): the hard choice flips between
    views that disagree by a pixel; blending those within 2 % of the radius of the chosen surface
    does better. On exact depth it is off unless asked (it would only add resampling blur)."""
    from dataclasses import replace

    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE] / SIZE
    views = []
    for view in bundle.views:
        phase = rng.uniform(0, 2 * np.pi, 2)
        wobble = 0.01 * np.sin(2 * np.pi * 3 * xx + phase[0]) * np.cos(2 * np.pi * 3 * yy + phase[1])
        views.append(replace(view, depth=(view.depth * (1 + wobble)).astype(np.float32)))
    noisy = replace(bundle, views=views)  # a new bundle: no textures cached from the exact one
    hard = _mean(noisy, truth, "perpixel", proxy_faces=1500, perpixel=PerpixelOptions(blend=0.0))
    soft = _mean(noisy, truth, "perpixel", proxy_faces=1500, perpixel=PerpixelOptions(blend=0.02))
    print(f"noisy depth: perpixel {hard['psnr_interior']:.2f} dB -> blended {soft['psnr_interior']:.2f} dB")
    assert soft["psnr_interior"] > hard["psnr_interior"] + 0.4
    exact = [render(bundle, v.camera, v.pose, "perpixel", RenderOptions(proxy_faces=1500)).color for v in truth]
    chosen = [render(bundle, v.camera, v.pose, "perpixel",
                     RenderOptions(proxy_faces=1500, perpixel=PerpixelOptions(blend=0))).color
              for v in truth]
    assert all(np.array_equal(a, b) for a, b in zip(exact, chosen))


def test_one_perpixel_iteration_corrects_depth(bundle, truth):
    thesis = _mean(bundle, truth, "perpixel", proxy_faces=300, perpixel=PerpixelOptions(iterations=0))
    iterated = _mean(bundle, truth, "perpixel", proxy_faces=300, perpixel=PerpixelOptions(iterations=1))
    print(f"perpixel on 300 faces: {thesis['psnr_interior']:.2f} dB -> {iterated['psnr_interior']:.2f} dB, "
          f"depth {thesis['depth_median_rel_error']:.2e} -> {iterated['depth_median_rel_error']:.2e}")
    assert iterated["depth_median_rel_error"] < 0.7 * thesis["depth_median_rel_error"]
    assert iterated["psnr_interior"] > thesis["psnr_interior"]


def test_on_a_proxy_off_the_surface_the_candidates_slid_onto_the_ray_choose_better(bundle, truth):
    """The 1500-face proxy pushed 4 % of the radius out along its normals (as a proxy dilated to the
    masks' outline is): the thesis's rule judges each candidate by the proxy point, off the surface;
    sliding every candidate first and judging where it lands does better."""
    from dataclasses import replace

    from capture.mesh import Mesh

    def pushed(proxy):
        m = proxy.mesh
        return replace(proxy, mesh=Mesh(m.vertices + 0.04 * bundle.radius * m.vertex_normals(), m.faces).with_normals())

    fat = replace(bundle, proxies=[pushed(p) for p in bundle.proxies])
    screen = _mean(fat, truth, "perpixel", proxy_faces=1500, perpixel=PerpixelOptions(selection="screen"))
    slid = _mean(fat, truth, "perpixel", proxy_faces=1500, perpixel=PerpixelOptions(selection="slid"))
    print(f"proxy 4 % out: screen {screen['psnr_interior']:.2f} dB, slid {slid['psnr_interior']:.2f} dB")
    assert slid["psnr_interior"] > screen["psnr_interior"] + 0.5


def test_perpixel_early_outs_change_the_result_by_less_than_their_tolerance(bundle, truth):
    """A slide stops when its next lookup would land within EARLY_OUT_PIXELS texels of its last, and the
    selection at the first candidate that close to the ideal: the renders barely move."""
    for v in truth:
        on, off = (render(bundle, v.camera, v.pose, "perpixel",
                          RenderOptions(proxy_faces=300, perpixel=PerpixelOptions(early_out=e))) for e in (True, False))
        assert np.array_equal(on.mask, off.mask)
        moved = np.abs(on.color - off.color).max(-1)[on.mask]
        print(f"early out: mean |on - off| {255 * moved.mean():.3f}/255, {100 * np.mean(moved > 0):.1f}% of pixels moved")
        assert moved.mean() < 0.5 / 255 and np.mean(moved > 0) > 0  # it does stop somewhere


def test_candidates_facing_away_are_not_looked_up(bundle):
    """The reference opposite the virtual camera sees the proxy faces the camera sees from behind, all
    but those within 30 deg of grazing (FACING_AWAY_COS)."""
    from impostor import cpu
    from capture.geometry import PixelRays

    camera, poses = held_out(bundle, 1)
    pose = poses[0]
    behind = int(np.argmin([v.pose.center @ pose.center for v in bundle.views]))
    front = int(np.argmax([v.pose.center @ pose.center for v in bundle.views]))
    rays = PixelRays(camera, pose)
    mesh = bundle.proxy(300).mesh
    t, prim, _ = rays.cast(mesh)
    hit = np.isfinite(t)
    P = rays.origin + t[hit, None] * rays.dirs[hit]
    normals = cpu.proxy_normals(mesh, prim[hit], P, pose)
    refs = cpu._refs(bundle, [front, behind])
    pix = camera.pixel_centers().reshape(-1, 2)[hit]
    found = {skip: cpu.closest(P, pix, refs, camera, pose, RenderOptions(perpixel=PerpixelOptions(skip_facing_away=skip)),
                               normals, False)[3] for skip in (True, False)}
    print(f"opposite view looked up on {found[False][1].mean():.2f} of the pixels, skipped on "
          f"{1 - found[True][1].mean():.2f}")
    assert found[False][1].mean() > 0.3 and found[True][1].mean() < 0.15
    assert np.array_equal(found[True][0], found[False][0])  # the view in front is never skipped


def test_visibility_test_stops_hidden_surfaces_bleeding_in(bundle, truth):
    plain = _mean(bundle, truth, "vdtm", proxy_faces=1500, vdtm=VdtmOptions("ulr"), candidates=4, visibility_eps=1e9)
    tested = _mean(bundle, truth, "vdtm", proxy_faces=1500, vdtm=VdtmOptions("ulr"), candidates=4)
    assert tested["psnr_interior"] > plain["psnr_interior"] + 0.5


def test_render_stage_writes_a_capture_named_after_the_cameras(work, truth):
    out = work / "rendered"
    report = render_cameras(work / "bundle", work / "held_cameras", out, "refine", RenderOptions(proxy_faces=300),
                            gt=work / "held_gt", debug=True, progress=False)
    rendered = read_capture(out)
    assert rendered.names == truth.names
    assert rendered[0].depth.dtype == np.float32 and rendered[0].depth.max() > 0
    assert (out / "debug" / "held_0.source.png").is_file() and (out / "debug" / "held_0.error.png").is_file()
    assert json.loads((out / "render_report.json").read_text())["views"]["held_1.png"]["iou"] == \
        report["views"]["held_1.png"]["iou"] > 0.9


@pytest.mark.parametrize("damage,message", [
    (lambda b: (b / "manifest.json").unlink(), "manifest not found"),
    (lambda b: next((b / "views").glob("*.depth.png")).unlink(), r"\.depth\.png: image file not found"),
    (lambda b: next((b / "views").glob("*.color.webp")).write_bytes(b"junk"), r"\.color\.webp: unreadable or corrupt"),
    (lambda b: shutil.copy(next((b / "views").glob("*.color.webp")), next((b / "views").glob("*.depth.png"))),
     "depth codes must be a 16-bit image"),
    (lambda b: (b / "proxy" / "lod_300.ply").write_bytes(b"ply\nformat garbage"), r"lod_300\.ply"),
    (lambda b: _edit_manifest(b, version=0), "format version 0.*re-bake"),
    (lambda b: _edit_manifest(b, format="other"), "field 'format'"),
    (lambda b: _edit_view_file(b, "depth", "../../../etc/passwd"), r"views\[0\]: files: field 'depth'.*not a relative path"),
    (lambda b: _edit_view_file(b, "color", "/etc/hostname"), r"views\[0\]: files: field 'color'.*not a relative path"),
    (lambda b: _edit_manifest(b, bounding_sphere={"center": [0, 0, 0], "radius": -1}), "radius: must be a positive"),
    (lambda b: _edit_manifest(b, bounding_sphere={"center": [0, 0, "x"], "radius": 1}), "field 'center' must be"),
    (lambda b: _edit_view(b, lambda v: v["camera"].update(width="640")), r"views\[0\]: camera: field 'width' must be"),
    (lambda b: _edit_view(b, lambda v: v["pose"].update(t=[0, 0])), r"views\[0\]: pose: field 't' must be 3"),
    (lambda b: _edit_view(b, lambda v: v["depth_code"].update(step=0)), r"depth_code: step: must be a positive"),
    (lambda b: _edit_view(b, lambda v: v.pop("depth_code")), r"views\[0\]: missing field 'depth_code'"),
    (lambda b: _edit_shell(b, field_spacing=float("nan")), r"proxies\[0\]: shell: field 'field_spacing' must be"),
    (lambda b: _edit_shell(b, field_shape=[2, 2, 2]), r"field_\d+\.png: .* expected 4x2"),
    (lambda b: _edit_manifest(b, views={}), "field 'views' must be a list"),
])
def test_damaged_bundles_fail_naming_the_file(work, tmp_path, damage, message):
    broken = tmp_path / "b"
    shutil.copytree(work / "bundle", broken)
    damage(broken)
    with pytest.raises(CaptureError, match=message):
        read_bundle(broken)


def _edit_view_file(root, kind, name):
    _edit_view(root, lambda v: v["files"].update({kind: name}))


def _edit_view(root, edit):
    m = json.loads((root / "manifest.json").read_text())
    edit(m["views"][0])
    (root / "manifest.json").write_text(json.dumps(m))


def _edit_shell(root, **fields):
    m = json.loads((root / "manifest.json").read_text())
    m["proxies"][0]["shell"].update(fields)
    (root / "manifest.json").write_text(json.dumps(m))


def test_a_moved_bundle_keeps_its_source_mesh_and_names_nothing_outside_itself(work, tmp_path):
    moved = tmp_path / "elsewhere" / "bundle"
    shutil.copytree(work / "bundle", moved)
    bundle = read_bundle(moved)
    assert bundle.source_mesh_path() == moved / "source_mesh.ply"
    camera, poses = held_out(bundle, 1)
    assert render(bundle, camera, poses[0], "mesh").mask.mean() > 0.05
    bundle.provenance["source_mesh"] = str(work / "capture" / "gt" / "mesh.ply")  # as bundles once stored it
    with pytest.raises(CaptureError, match="provenance.source_mesh.*re-bake"):
        bundle.source_mesh_path()


def _edit_manifest(root, **fields):
    m = json.loads((root / "manifest.json").read_text())
    m.update(fields)
    (root / "manifest.json").write_text(json.dumps(m))


def test_bad_render_requests_are_refused(bundle):
    camera, poses = held_out(bundle, 1)
    with pytest.raises(ValueError, match="method must be one of"):
        render(bundle, camera, poses[0], "raytrace")
    with pytest.raises(ValueError, match="candidates must be in"):
        RenderOptions(candidates=12)
    with pytest.raises(KeyError, match="no proxy with 999 faces"):
        render(bundle, camera, poses[0], "perpixel", RenderOptions(proxy_faces=999))
    distorted = Camera("SIMPLE_RADIAL", camera.width, camera.height,
                       np.array([camera.focal[0], *camera.principal_point, 0.1]))
    for options in (RenderOptions(), RenderOptions(light=(0, 0, 1)), RenderOptions(supersample=2)):
        with pytest.raises(ValueError, match="must be pinhole"):  # lit and supersampled frames too
            render(bundle, distorted, poses[0], "perpixel", options)
    with pytest.raises(ValueError, match="backend must be"):
        render(bundle, camera, poses[0], "perpixel", RenderOptions(light=(0, 0, 1)), backend="vulkan")


def test_reconstruction_folders_bake_and_every_method_renders_them(work, tmp_path):
    """A WORK folder as the reconstruct stage writes it: reference depth and normals for the depth views,
    the closed surface, the textured fused mesh and closed proxy LODs; its bundle is of photographs."""
    from capture import Capture, CaptureError, View, write_capture
    from capture.mesh import simplify_lods

    capture = read_capture(work / "capture")
    views = [View(v.name, v.camera, v.pose, image=v.image, depth=v.depth, normals=v.normals)
             for v in list(capture)[:6]]  # depth for some views only, as `--depth-views` leaves it
    views += [View(v.name, v.camera, v.pose, image=v.image) for v in list(capture)[6:]]
    work_dir = tmp_path / "WORK"
    write_capture(Capture(views), work_dir)
    surface = read_mesh(work / "capture" / "gt" / "mesh.ply")
    surface.write_ply(work_dir / "mesh" / "dense.ply")
    with pytest.raises(CaptureError, match="surface.ply: not found"):
        bake(work_dir, tmp_path / "nothing", progress=False)
    surface.write_ply(work_dir / "mesh" / "surface.ply")
    simplify_lods(surface, (700,))[0].write_ply(work_dir / "proxy" / "lod_700.ply")
    bundle = bake(work_dir, tmp_path / "bundle", progress=False)
    assert [v.name for v in bundle.views] == [v.name for v in views[:6]]
    assert [p.faces for p in bundle.proxies] == [len(read_mesh(work_dir / "proxy" / "lod_700.ply").faces)]
    gains = np.array(list(bundle.provenance["exposure_gains"].values()))
    # one exposure: nothing to equalize, up to the aliasing of the texture at this size (0.2 % at 640x480)
    assert gains.shape == (6, 3) and np.abs(gains - 1).max() < 0.05
    for ref in bundle.views:  # the work's reference depth, within its 16-bit code (1/16 pixel here)
        truth = capture[ref.name].depth
        assert ((ref.depth > 0) == (truth > 0)).all()
        np.testing.assert_allclose(ref.depth, truth, atol=truth.max() / ref.camera.focal[0] / 32 + 1e-6)
    camera, poses = held_out(bundle, 1)
    for method in ("vdtm", "perpixel", "refine", "mesh"):  # mesh: photographs record no light, and need none
        assert render(read_bundle(tmp_path / "bundle"), camera, poses[0], method).mask.mean() > 0.05, method
    with pytest.raises(ValueError, match="unlit capture"):
        render(read_bundle(tmp_path / "bundle"), camera, poses[0], "refine", RenderOptions(light=(0, 0, 1)))


@pytest.mark.parametrize("backend", ("gl", "cpu"))
def test_refine_fills_what_its_march_cannot_find_from_perpixel(work, backend):
    # a reference whose depth map lost the object (a failed MVS view) carves every ray refine marches
    bundle = read_bundle(work / "bundle")
    camera, poses = held_out(bundle, 1)
    ids, _ = candidate_views(bundle, poses[0], resolved(bundle, RenderOptions()).refine.candidates)
    bundle.views[ids[0]].depth[:] = 0
    holes, filled = (render(bundle, camera, poses[0], "refine",
                            RenderOptions(proxy_faces=300, refine=RefineOptions(fallback=f)), backend) for f in (False, True))
    assert np.array_equal(render(bundle, camera, poses[0], "refine", RenderOptions(proxy_faces=300), backend).mask,
                          holes.mask)  # exact depth: on by default only for bundles of reconstructions
    perpixel = render(bundle, camera, poses[0], "perpixel", RenderOptions(proxy_faces=300), backend)
    assert holes.mask.sum() < 0.2 * perpixel.mask.sum()
    assert np.array_equal(filled.mask, holes.mask | perpixel.mask)
    fill = filled.mask & ~holes.mask
    assert np.array_equal(filled.color[fill], perpixel.color[fill]) and not filled.weights[fill].any()
    bundle.provenance["shading"] = {"lit": True, "source": "photographs"}  # as bake marks a reconstruction's
    assert resolved(bundle, RenderOptions()) == with_options(RenderOptions(), RECONSTRUCTION_DEFAULTS)
    exact = RenderOptions(proxy_faces=300, visibility_eps=0.01, refine=RefineOptions(candidates=4, agreement=0.02))
    assert np.array_equal(render(bundle, camera, poses[0], "refine", exact, backend).mask, filled.mask)


def test_options_tuned_for_a_bundle_fill_what_the_caller_leaves_unset(work, tmp_path):
    import shutil

    from capture import CaptureError
    from capture.files import write_json
    from impostor.bundle import TUNED, manifest_digest

    root = tmp_path / "bundle"
    shutil.copytree(work / "bundle", root)

    def tuned_file(options, digest=None):
        write_json(root / TUNED, {"manifest_sha256": digest or manifest_digest(root), "render_options": options})

    tuned_file({"refine": {"refine.candidates": 5, "refine.fallback": True}})
    bundle = read_bundle(root)
    assert bundle.tuned == {"refine": {"refine.candidates": 5, "refine.fallback": True}} and bundle.method is None
    picked = resolved(bundle, RenderOptions(), "refine")
    assert picked.refine.candidates == 5 and picked.refine.fallback
    assert picked.visibility_eps == resolved(bundle, RenderOptions()).visibility_eps  # not tuned: the default
    caller = RenderOptions(refine=RefineOptions(candidates=2))
    assert resolved(bundle, caller, "refine").refine.candidates == 2  # the caller wins
    assert resolved(bundle, RenderOptions(), "perpixel") == resolved(bundle, RenderOptions())
    tuned_file({"perpixel": {"proxy_faces": 300}})  # the LOD tuned is the one drawn unless asked otherwise
    bundle = read_bundle(root)
    camera, poses = held_out(bundle, 1)
    assert render(bundle, camera, poses[0], "perpixel").proxy_faces == 300
    assert render(bundle, camera, poses[0], "perpixel", RenderOptions(proxy_faces=1500)).proxy_faces == 1500
    assert render(bundle, camera, poses[0], "vdtm").proxy_faces == 1500  # untuned: the largest
    tuned_file({"refine": {"refine.candidates": 5}}, digest="0" * 64)  # measured on another bake
    assert read_bundle(root).tuned == {}
    for options, message in (({"refine": {"refine.march_steps": 3}}, "refine.march_steps cannot be tuned"),
                             ({"refine": {"refine.candidates": 4.5}}, "refine.candidates must be int"),
                             ({"refine": {"refine.candidates": 99}}, r"refine\.candidates must be in"),
                             ({"refine": {"refine_candidates": 4}}, r"refine_candidates \(now refine\.candidates\): "
                                                                    "option names of an older photoimpostor"),
                             ({"refine": {"proxy_faces": 123}}, "proxy_faces: the bundle has no 123-face proxy"),
                             ({"warp": {}}, "warp: expected an object")):
        tuned_file(options)
        with pytest.raises(CaptureError, match=f"tuned.json: render_options.*{message}"):
            read_bundle(root)
    write_json(root / TUNED, {"manifest_sha256": manifest_digest(root), "render_options": {}, "method": "vdtm"})
    assert read_bundle(root).method == "vdtm"
    write_json(root / TUNED, {"manifest_sha256": manifest_digest(root), "render_options": {}, "method": "warp"})
    with pytest.raises(CaptureError, match="tuned.json: method must be one of"):
        read_bundle(root)


def test_the_renderer_chosen_is_the_fastest_within_the_tolerance_of_the_best():
    from photoimpostor.tune import METHOD_TOLERANCE_DB, choose_method

    best = {"vdtm": {"psnr_union": 20.0, "ms_per_frame": 10.0}, "perpixel": {"psnr_union": 20.2, "ms_per_frame": 12.0},
            "refine": {"psnr_union": 20.25, "ms_per_frame": 40.0}}
    assert choose_method(best) == "vdtm"  # negligible parallax: blending alone is within the tolerance
    best["refine"]["psnr_union"] = 20.0 + METHOD_TOLERANCE_DB + 0.01
    assert choose_method(best) == "perpixel"
    best["refine"]["psnr_union"] = 22.0
    assert choose_method(best) == "refine"  # what parallax costs the others is more than its frame time


def test_the_coarsest_proxy_within_the_tolerance_of_the_best_is_tuned():
    from photoimpostor.tune import LOD_TOLERANCE_DB, fewest_faces

    def row(faces, union, candidates):
        return {"setting": {"refine.candidates": candidates, "proxy_faces": faces}, "psnr_union": union}

    rows = [row(500, 20.0, 3), row(2000, 21.0 - LOD_TOLERANCE_DB / 2, 3), row(8000, 21.0, 3), row(500, 20.95, 4)]
    assert fewest_faces(rows)["setting"] == {"refine.candidates": 3, "proxy_faces": 2000}  # the best row's setting
    rows[1]["psnr_union"] = 21.0 - 2 * LOD_TOLERANCE_DB
    assert fewest_faces(rows)["setting"] == {"refine.candidates": 3, "proxy_faces": 8000}


def test_the_fewest_reference_views_within_the_tolerance_for_every_renderer_are_kept():
    from photoimpostor.tune import (METHOD_CHOICES, MIN_REFERENCE_VIEWS, VIEWS_TOLERANCE_DB, fewest_reference_views,
                                    view_counts)

    assert view_counts(66) == [44, 33, 22] and view_counts(18) == [12, 9, 8] and view_counts(9) == [8]
    assert view_counts(MIN_REFERENCE_VIEWS) == []  # nothing fewer to try
    best = {m: {"psnr_union": 30.0} for m in METHOD_CHOICES}
    loss = {44: 0.0, 33: VIEWS_TOLERANCE_DB / 2, 22: 0.5}  # what each count costs; refine alone pays it
    asked = []

    def measure(count):
        asked.append(count)
        return [{"psnr_interior": 31.0, "psnr_union": 30.0 - (loss[count] if m == "refine" else 0), "iou": 0.9}
                for m in METHOD_CHOICES]

    kept, rows = fewest_reference_views(66, best, measure)
    assert kept == 33 and asked == [44, 33, 22] and len(rows) == 3 * len(METHOD_CHOICES)
    loss[44] = 2 * VIEWS_TOLERANCE_DB  # the first cut already costs too much: every view stays, nothing more is tried
    asked.clear()
    assert fewest_reference_views(66, best, measure)[0] == 66 and asked == [44]
    assert fewest_reference_views(66, best, lambda count: None) == (66, [])  # not measurable: not taken


@pytest.mark.slow
def test_tuning_that_keeps_fewer_views_bakes_the_bundle_with_them_and_its_options_still_apply(work, tmp_path,
                                                                                              monkeypatch):
    import photoimpostor.tune as T
    from photoimpostor.heldout import leave_one_out_cases, spread_order

    capture = work / "capture"
    bundle = bake(capture, tmp_path / "b", progress=False)
    monkeypatch.setattr(T, "GRID", {})  # refine at its defaults alone: what is tested here is the views' cut
    tuning = T.tune(capture, bundle, progress=False, views_tolerance_db=100.0)  # any loss: the fewest tried kept
    views = tuning["reference_views"]
    assert views["kept"] == T.MIN_REFERENCE_VIEWS and {r["views"] for r in views["measured"]} == set(T.view_counts(18))
    again = read_bundle(tmp_path / "b")
    assert [v.name for v in again.views] == sorted(spread_order(capture)[:views["kept"]])
    assert again.tuned == tuning["render_options"] and again.method == tuning["method"]  # measured on this manifest
    assert len(list((tmp_path / "b" / "views").iterdir())) == 2 * views["kept"]  # colour and depth, nothing stale
    # leave-one-out of the cut bundle is over its own views, the photos it left out not among the scored
    cases, _, _ = leave_one_out_cases(capture, 2, [("perpixel", RenderOptions())], views=[v.name for v in again.views])
    assert {c.name for c in cases} <= {v.name for v in again.views}
    assert T.tune(capture, again, progress=False, views_tolerance_db=-100.0)["reference_views"]["kept"] == 18  # none
    assert len(read_bundle(tmp_path / "b").views) == 18


@pytest.mark.slow
def test_bench_bundles_are_baked_again_when_their_settings_change(work, tmp_path):
    from photoimpostor.bench.impostor import _bundle

    first = _bundle(work / "capture", tmp_path / "b", (300,))
    assert [p.faces for p in first.proxies] == [300]
    again = _bundle(work / "capture", tmp_path / "b", (300, 1500))  # a full run after a --quick one
    assert [p.faces for p in again.proxies] == [300, 1500]
    assert [p.faces for p in _bundle(work / "capture", tmp_path / "b", (300, 1500)).proxies] == [300, 1500]


def _character(path):
    """An artist's kind of mesh: a body with a ring through it, their triangles concatenated (no
    boolean: the parts intersect) and the body's base cut away (open), written as a PLY file."""
    from capture.mesh import Mesh
    from sample_synthetic.scenes import displaced_torus, icosphere

    body = icosphere(4)
    keep = body.vertices[body.faces][:, :, 2].max(axis=1) > -0.75  # the base cut away: open
    ring = displaced_torus(3, n_major=128, n_minor=48, major=0.95, minor=0.22, relief=0.03)
    c, s = np.cos(0.5), np.sin(0.5)
    tilt = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    Mesh.concatenate([Mesh(body.vertices, body.faces[keep]),
                      Mesh(ring.vertices @ tilt.T + [0.15, 0, 0.15], ring.faces)]).write_ply(path)
    return path


@pytest.fixture(scope="module", params=["character", "bunny"])
def open_source(request, tmp_path_factory):
    """(bundle, held-out truth) of a source that is not closed: the character above (self-intersecting
    and open) or the Stanford bunny (open at its base)."""
    root = tmp_path_factory.mktemp(f"open_{request.param}")
    if request.param == "bunny":
        scene = request.getfixturevalue("shared_data") / "meshes" / "stanford-bunny.obj"
    else:
        scene = _character(root / "character.ply")
    synthesize(root / "capture", SynthSettings(scene=str(scene), layout="octa:1", size=(SIZE, SIZE)), progress=False)
    bundle = bake(root / "capture", root / "bundle", (300, 1500), progress=False)
    camera, poses = held_out(bundle, 4)
    model = SparseModel({1: camera}, [(i + 1, f"held_{i}.png", 1, p) for i, p in enumerate(poses)], Points3D())
    write_model(root / "held_cameras", model)
    truth = synthesize(root / "held_gt", SynthSettings(scene=str(scene), cameras=str(root / "held_cameras")),
                       progress=False)
    return bundle, truth


def test_refine_from_exact_depth_draws_open_and_self_intersecting_sources_as_well_as_perpixel(open_source):
    """The shells and band of a source whose inside is undefined (open, or parts that intersect) hold
    its surface: refine draws it whole (it drew only the outline when they assumed a closed source:
    union PSNR 10-13 dB, IoU 0.3-0.4 at 320x240)."""
    bundle, truth = open_source
    perpixel = _mean(bundle, truth, "perpixel")
    refine = _mean(bundle, truth, "refine", refine=RefineOptions(fallback=False))
    print(f"perpixel {perpixel['psnr_interior']:.2f} / {perpixel['psnr_union']:.2f} dB IoU {perpixel['iou']:.3f}; "
          f"refine {refine['psnr_interior']:.2f} / {refine['psnr_union']:.2f} dB IoU {refine['iou']:.3f}")
    # measured at this size: union -2.1 / -1.5 dB, IoU -0.012 / -0.015 (character / bunny): refine's pixels at
    # grazing silhouettes that a reference carves; with the fallback, none lost
    assert refine["psnr_union"] > perpixel["psnr_union"] - 3 and refine["iou"] > perpixel["iou"] - 0.03
    # each on its own interior, +0.07 / +1.48 dB (at 6c31ec4, which looked each view up at the marched point
    # and blended them by ULR alone, -0.51 dB for the character; RefineOptions.agreement). On the pixels
    # inside both interiors refine is still 1.2 / 0.3 dB under perpixel at these 96^2 references, and 0.7 to
    # 2.2 dB above it at 320x240 (docs/MEASUREMENTS.md)
    assert refine["psnr_interior"] > perpixel["psnr_interior"] - 0.25
    # the bake turns the fallback on for an open source: refine by default is as good as perpixel over
    # every pixel either draws, and covers more of the object (measured: union +0.45 / +0.27 dB, IoU
    # +0.009 / +0.011; the interior 1.0 / 0.3 dB under perpixel's, above it at 320x240)
    assert resolved(bundle, RenderOptions(), "refine").refine.fallback
    filled = _mean(bundle, truth, "refine")  # the fallback left None: the bake's
    assert filled["psnr_union"] >= perpixel["psnr_union"] and filled["iou"] > perpixel["iou"]


def test_the_bake_checks_refine_against_perpixel_and_turns_its_fallback_on_where_it_is_worse(bundle, capsys):
    from dataclasses import replace

    from impostor.bake import REFINE_MARGIN_IOU, refine_check

    assert bundle.provenance["refine_check"]["worse"] is False and "render_defaults" not in bundle.provenance
    # a band that holds nothing, as the shells of an open source did: refine draws no pixel
    broken = replace(bundle, proxies=[replace(p, shell=replace(p.shell, field=np.full_like(p.shell.field, 1e3)))
                                      for p in bundle.proxies], provenance=dict(bundle.provenance))
    check = refine_check(broken, "broken")
    assert check["worse"] and check["refine"]["iou"] < 0.05 < check["perpixel"]["iou"] - REFINE_MARGIN_IOU
    assert "bake broken: refine is worse than perpixel" in capsys.readouterr().err
    assert check["action"] == "refine.fallback on" and broken.provenance["refine_check"] is check
    assert resolved(broken, RenderOptions(), "refine").refine.fallback
    assert not resolved(bundle, RenderOptions(), "refine").refine.fallback
    assert not refine_check(replace(broken, provenance=dict(broken.provenance)), "filled")["worse"]  # by perpixel


def test_the_shells_of_open_sources_hold_them_and_closed_tells_them_apart(open_source):
    from capture.mesh import Mesh
    from impostor.bake import closed
    from impostor.cpu import in_band
    from sample_synthetic.scenes import icosphere

    bundle, _ = open_source
    source = read_mesh(bundle.source_mesh_path())
    assert not closed(source)
    points, _ = surface_samples(source, 5000, seed=7)
    for p in bundle.proxies:
        signed = p.shell.mesh.raycasting_scene().compute_signed_distance(points.astype(np.float32)).numpy()
        assert signed.max() <= 1e-6 and in_band(p.shell, points).all()
    sphere = icosphere(2)
    flipped = sphere.faces.copy()
    flipped[0] = flipped[0, ::-1]
    assert closed(sphere) and not closed(Mesh(sphere.vertices, sphere.faces[1:]))
    assert not closed(Mesh(sphere.vertices, flipped))
