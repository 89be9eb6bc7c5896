"""Exports: the glb (Khronos validator, a second reader, the impostor's data round-tripped)."""
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from capture import CaptureError
from impostor.bake import bake
from impostor.bundle import read_bundle
from impostor.encoding import decode_depth
from impostor.frame import texmesh
from impostor.gltf import buffer_view_bytes, read_glb
from impostor.texmesh import TexmeshOptions
from photoimpostor.export import ExportOptions, export
from sample_synthetic.synth import SynthSettings, synthesize

WEB = Path(__file__).resolve().parents[1] / "viewer" / "web"


def validate(glb: Path) -> dict:
    """The Khronos glTF validator's report (viewer/web's npm package, installed by setup.sh)."""
    run = subprocess.run(["node", str(WEB / "tools" / "validate_gltf.cjs"), str(glb)], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode in (0, 1), run.stderr
    return json.loads(run.stdout)


def errors_and_warnings(report: dict) -> list:
    return [m for m in report["issues"]["messages"] if m["severity"] <= 1]  # 0 error, 1 warning, 2 info, 3 hint


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    synthesize(root / "capture", SynthSettings(scene="torus", layout="octa:1", size=(64, 64)), progress=False)
    bake(root / "capture", root / "bundle", (300,), texmesh=TexmeshOptions(faces=2000), progress=False)
    return root


def test_the_glb_is_valid_and_another_reader_sees_the_textured_mesh(synthetic):
    import trimesh

    glb = synthetic / "torus.glb"
    summary = export(synthetic / "bundle", glb, ExportOptions("glb"))
    assert summary["shown"] == "texmesh" and summary["bytes"] == glb.stat().st_size
    report = validate(glb)
    assert report["issues"]["numErrors"] == 0 and not errors_and_warnings(report), errors_and_warnings(report)

    scene = trimesh.load(glb)
    assert set(scene.geometry) == {"texmesh", "proxy_300"}
    shown = scene.to_geometry()  # the default scene, its node transforms applied
    assert shown.visual.uv is not None and shown.visual.material.baseColorTexture is not None
    bundle = read_bundle(synthetic / "bundle")
    tm = texmesh(bundle)
    gltf, _ = read_glb(glb)
    frame = np.array(gltf["extras"]["photoimpostor"]["world_to_gltf"]).reshape(4, 4)
    expected = tm.vertices @ frame[:3, :3].T + frame[:3, 3]
    assert len(shown.faces) == len(tm.faces)
    positions = np.unique(np.round(np.asarray(shown.vertices), 5), axis=0)  # seams split vertices in glTF
    np.testing.assert_allclose(positions, np.unique(np.round(expected, 5), axis=0), atol=2e-5)
    # +Y is the cameras' up, as the viewer takes it (viewer.camera.world_up): near the scene's +z here
    np.testing.assert_allclose(frame[:3, :3] @ frame[:3, :3].T, np.eye(3), atol=1e-12)
    assert frame[1, 2] > np.cos(np.radians(10))


def test_the_glb_carries_the_impostor_reference_views_exactly(synthetic):
    from PIL import Image
    import io

    glb = synthetic / "torus.glb"
    export(synthetic / "bundle", glb)
    gltf, blob = read_glb(glb)
    data = gltf["extras"]["photoimpostor"]
    bundle = read_bundle(synthetic / "bundle")
    assert [v["name"] for v in data["views"]] == [v.name for v in bundle.views]
    for entry, view in zip(data["views"], bundle.views):
        rg = np.array(Image.open(io.BytesIO(buffer_view_bytes(gltf, blob, gltf["images"][entry["depth_image"]]
                                                              ["bufferView"])))).astype(np.uint16)
        codes = rg[..., 0] * 256 + rg[..., 1]  # 16-bit codes as two bytes: browsers decode 8-bit PNG exactly
        depth = decode_depth(codes, entry["depth_code"]["near"], entry["depth_code"]["step"])
        np.testing.assert_array_equal(depth, view.depth)
        color = np.array(Image.open(io.BytesIO(buffer_view_bytes(gltf, blob, gltf["images"][entry["color_image"]]
                                                                 ["bufferView"]))))
        np.testing.assert_array_equal(color, view.color)
        np.testing.assert_allclose(np.reshape(entry["cam_from_world"]["R"], (3, 3)), view.pose.R)


def test_glb_cameras_see_the_object_where_the_reference_views_do(synthetic):
    """A texmesh vertex through a glTF camera node (its world matrix, yfov) lands on the same pixel as
    through the reference view's own camera."""
    glb = synthetic / "torus.glb"
    export(synthetic / "bundle", glb)
    gltf, _ = read_glb(glb)
    data = gltf["extras"]["photoimpostor"]
    frame = np.array(data["world_to_gltf"]).reshape(4, 4)
    bundle = read_bundle(synthetic / "bundle")
    X = texmesh(bundle).vertices[::97]
    for entry, view in zip(data["views"][::5], bundle.views[::5]):
        node = gltf["nodes"][entry["camera_node"]]
        x, y, z, w = node["rotation"]
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        local = (X @ frame[:3, :3].T + frame[:3, 3] - node["translation"]) @ R  # glTF camera space
        camera = gltf["cameras"][node["camera"]]["perspective"]
        fy = view.camera.height / 2 / np.tan(camera["yfov"] / 2)
        fx = fy * view.camera.width / view.camera.height / camera["aspectRatio"]
        u = view.camera.width / 2 + fx * local[:, 0] / -local[:, 2]
        v = view.camera.height / 2 - fy * local[:, 1] / -local[:, 2]
        expected, _ = view.camera.project(view.pose.apply(X))
        np.testing.assert_allclose(np.column_stack([u, v]), expected, atol=1e-6)  # the synthetic K is centred


def test_a_bundle_without_a_textured_mesh_exports_its_vertex_coloured_source_mesh(synthetic, tmp_path):
    bake(synthetic / "capture", tmp_path / "plain", (300,), progress=False)
    summary = export(tmp_path / "plain", tmp_path / "plain.glb")
    assert summary["shown"] == "source mesh"
    assert validate(tmp_path / "plain.glb")["issues"]["numErrors"] == 0


def test_export_names_what_is_not_a_bundle(tmp_path):
    with pytest.raises(CaptureError, match="neither a bundle"):
        export(tmp_path, tmp_path / "x.glb")
    with pytest.raises(ValueError, match="--format"):
        ExportOptions("fbx")


@pytest.mark.slow
def test_the_glb_of_a_reconstruction_is_valid(torus_work, tmp_path):
    """The demo's kind of bundle: reconstructed proxies (marching cubes), a texmesh of the snapped surface."""
    _, work, _ = torus_work
    bake(work, tmp_path / "bundle", texmesh=TexmeshOptions(faces=2000, texture_size=256), progress=False)
    export(tmp_path / "bundle", tmp_path / "torus.glb")
    report = validate(tmp_path / "torus.glb")
    assert report["issues"]["numErrors"] == 0, [m for m in report["issues"]["messages"] if m["severity"] == 0]


@pytest.mark.slow
def test_the_glb_of_the_temple_is_valid(temple_work, tmp_path):
    work, _ = temple_work
    bake(work, tmp_path / "bundle", texmesh=TexmeshOptions(faces=2000, texture_size=256), progress=False)
    export(tmp_path / "bundle", tmp_path / "temple.glb")
    report = validate(tmp_path / "temple.glb")
    assert report["issues"]["numErrors"] == 0, [m for m in report["issues"]["messages"] if m["severity"] == 0]


# --- the web export in a real browser (Debian's Chromium, installed by setup.sh; driven by Playwright) ---

BROWSER_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=shutil.which("chromium"), args=BROWSER_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def served(synthetic):
    """The web export of the synthetic bundle, served on localhost as any static host would."""
    import functools
    import http.server
    import threading

    folder = synthetic / "web"
    export(synthetic / "bundle", folder, ExportOptions("web"))
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield folder, f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


def _open(browser, url: str, until: str):
    """The page at `url` once its status starts with `until` (or with 'error'); its console errors."""
    page = browser.new_page()
    problems = []
    page.on("console", lambda m: problems.append(m.text) if m.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.goto(url)
    page.wait_for_function(f"(s => s.startsWith({until!r}) || s.startsWith('error'))"
                           "(document.getElementById('status').textContent)", timeout=120_000)
    return page, problems


@pytest.mark.parametrize("method", ["perpixel", "vdtm"])
def test_the_browser_draws_what_the_gl_renderer_draws(browser, served, synthetic, method):
    import base64

    from capture import Camera
    from capture.layouts import poses_from_directions
    from impostor.frame import centred, shifted
    from impostor.methods import RenderOptions
    from impostor.render import render, resolved
    from impostor.views import frame_views
    from sample_synthetic.synth import frame_distance

    folder, url = served
    bundle = read_bundle(synthetic / "bundle")
    camera = Camera.from_fov(320, 240, 50)  # between the references (no view-sphere edge: no tie to break)
    direction = np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81])
    pose = poses_from_directions(direction[None], frame_distance(bundle.radius, camera), bundle.center)[0]
    local = shifted(pose, np.asarray(bundle.center))  # the bundle's centred frame, as the page draws
    (fx, fy), (cx, cy) = camera.focal, camera.principal_point
    (folder / f"{method}.json").write_text(json.dumps({
        "width": camera.width, "height": camera.height, "K": [fx, fy, cx, cy], "R": local.R.reshape(-1).tolist(),
        "t": local.t.tolist(), "method": method}))
    page, problems = _open(browser, f"{url}/index.html?test={method}.json", "ready")
    assert page.text_content("#status") == "ready" and not problems, (page.text_content("#status"), problems)
    drawn = json.loads(page.get_attribute("#frame", "data-views"))
    ids, weights = frame_views(centred(bundle), local, method, resolved(bundle, RenderOptions(), method))
    assert drawn["ids"] == ids.tolist()  # the same candidate views, chosen by the port of impostor/views.py
    np.testing.assert_allclose(drawn["weights"], weights, atol=1e-9)
    pixels = np.frombuffer(base64.b64decode(page.text_content("#frame")), np.uint8).reshape(240, 320, 4)
    page.close()
    ours = render(bundle, camera, pose, method)
    truth = (np.clip(ours.color, 0, 1) * 255 + 0.5).astype(np.uint8).astype(float)
    mse = np.mean((pixels[..., :3] - truth) ** 2)
    assert 10 * np.log10(255 ** 2 / mse) >= 40  # measured 43.6 dB (perpixel), 45.4 dB (vdtm)
    assert np.mean((pixels[..., 3] > 127) == ours.mask) > 0.999


def test_the_web_page_runs_interactively_without_errors(browser, served):
    folder, url = served
    page, problems = _open(browser, f"{url}/index.html", "perpixel:")
    assert "ms/frame" in page.text_content("#status") and not problems, (page.text_content("#status"), problems)
    page.check("input[value=texmesh]")  # the textured mesh, drawn by three.js from the same glb
    page.wait_for_function("document.getElementById('status').textContent.startsWith('texmesh:')", timeout=60_000)
    assert not problems, problems
    page.close()


# --- the octahedral atlas ---

@pytest.mark.parametrize("layout", ["full", "hemi"])
def test_octahedral_encoding_round_trips_and_frames_are_proper_cameras(layout):
    from impostor.octa_atlas import frame_basis, oct_decode, oct_encode

    uv = np.random.default_rng(0).random((500, 2))
    d = oct_decode(uv, layout)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(oct_encode(d, layout), uv, atol=1e-12)
    if layout == "hemi":
        assert d[:, 1].min() >= -1e-12  # the upper hemisphere only
    for direction in oct_decode(np.stack(np.meshgrid(np.linspace(0, 1, 5), np.linspace(0, 1, 5)), -1).reshape(-1, 2),
                                layout):
        right, down = frame_basis(direction)
        R = np.stack([right, down, -direction])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0


def test_the_octahedral_atlas_holds_the_impostor_and_the_reference_shader_draws_it(synthetic, tmp_path):
    from PIL import Image

    from impostor.octa_atlas import draw_atlas, frame_camera, oct_decode

    summary = export(synthetic / "bundle", tmp_path / "atlas", ExportOptions("octa-atlas", frames=8, size=64))
    meta = json.loads((tmp_path / "atlas" / "atlas.json").read_text())
    albedo = np.array(Image.open(tmp_path / "atlas" / "albedo.png"))
    normal_depth = np.array(Image.open(tmp_path / "atlas" / "normal_depth.png"))
    assert albedo.shape == normal_depth.shape == (8 * 64, 8 * 64, 4)
    assert summary["bytes"] == sum(meta["bytes"].values())
    # at a frame's own direction, from afar, the shader gives back that frame
    i, j = 3, 2
    camera, pose = frame_camera(oct_decode(np.array([i, j]) / 7, "full"), meta["radius"], 64)
    color, shown = draw_atlas(albedo, normal_depth, meta, camera, pose)
    tile = albedo[j * 64:(j + 1) * 64, i * 64:(i + 1) * 64]
    assert np.mean(shown == (tile[..., 3] > 127)) > 0.99
    assert np.abs(color * 255 - tile[..., :3])[shown & (tile[..., 3] == 255)].mean() < 2
    # between the frames, near: what an engine's impostor costs against this project's renderers
    against = meta["drawn_by_the_reference_shader_against"]
    assert set(against) == {"perpixel", "refine"}
    assert against["perpixel"]["iou"] > 0.85 and against["perpixel"]["psnr_interior"] > 27  # measured 0.905, 30.5


def test_max_bytes_trades_views_and_resolution_by_leave_one_out(synthetic, tmp_path):
    full = export(synthetic / "bundle", tmp_path / "full.glb")
    budget = int(full["bytes"] - 0.4 * full["view_image_bytes"])  # 60 % of the views' images
    summary = export(synthetic / "bundle", tmp_path / "small.glb", ExportOptions("glb", max_bytes=budget))
    assert summary["bytes"] <= budget < full["bytes"]
    trade, (gltf, _) = summary["max_bytes"], read_glb(tmp_path / "small.glb")
    chosen, views = trade["chosen"], gltf["extras"]["photoimpostor"]["views"]
    assert len(views) == chosen["views"] and views[0]["width"] == round(64 * chosen["scale"])
    assert chosen["psnr_union"] == max(t["psnr_union"] for t in trade["tried"])  # the best of those that fit
    assert trade["union_loss_db"] == trade["full"]["psnr_union"] - chosen["psnr_union"]
    assert validate(tmp_path / "small.glb")["issues"]["numErrors"] == 0
    with pytest.raises(CaptureError, match="--max-bytes 1000: even"):
        export(synthetic / "bundle", tmp_path / "tiny.glb", ExportOptions("glb", max_bytes=1000))
