"""Exports: the glb (Khronos validator, a second reader, the impostor's data round-tripped)."""
import json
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
        codes = np.array(Image.open(io.BytesIO(buffer_view_bytes(gltf, blob, gltf["images"][entry["depth_image"]]
                                                                 ["bufferView"]))))
        depth = decode_depth(codes.astype(np.uint16), entry["depth_code"]["near"], entry["depth_code"]["step"])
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
    bake(work, tmp_path / "bundle", texmesh=TexmeshOptions(faces=5000), progress=False)
    export(tmp_path / "bundle", tmp_path / "torus.glb")
    report = validate(tmp_path / "torus.glb")
    assert report["issues"]["numErrors"] == 0, [m for m in report["issues"]["messages"] if m["severity"] == 0]


@pytest.mark.slow
def test_the_glb_of_the_temple_is_valid(temple_work, tmp_path):
    work, _ = temple_work
    bake(work, tmp_path / "bundle", texmesh=TexmeshOptions(faces=5000), progress=False)
    export(tmp_path / "bundle", tmp_path / "temple.glb")
    report = validate(tmp_path / "temple.glb")
    assert report["issues"]["numErrors"] == 0, [m for m in report["issues"]["messages"] if m["severity"] == 0]
