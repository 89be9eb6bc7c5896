"""Bad inputs: each is an exit-2 message naming the file or parameter, before any work; and the readers
of untrusted text (image names, COLMAP text models, bundle manifests) either load what they are given
or raise CaptureError, never another exception (property-based, hypothesis)."""
import copy
import json
import shutil

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture import CAMERA_MODELS, Camera, CaptureError, Pose, read_model, write_capture, write_model
from capture.colmap import check_image_name, read_cameras_txt, read_images_txt, read_points3d_txt
from capture.files import contained
from capture.mesh import Mesh
from test_capture_io import make_capture
from test_cli import failed_run, run_here

PROPERTY = settings(max_examples=150, deadline=None, derandomize=True)


def noise_photos(folder, names):
    """Photos of unrelated noise: each has features, no pair verifies (SfM stops with a report)."""
    rng = np.random.default_rng(0)
    folder.mkdir()
    for name in names:
        cv2.imwrite(str(folder / name), rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
    return folder


def _replace_data_line(path, text):
    lines = path.read_text().splitlines()
    lines[next(i for i, line in enumerate(lines) if line and not line.startswith("#"))] = text
    path.write_text("\n".join(lines) + "\n")


# ---- 1. --camera-model: the options refuse an unknown model, before any photo is read

def test_an_unknown_camera_model_is_refused_where_the_options_are_made(tmp_path):
    from reconstruct.sfm import SfmOptions

    with pytest.raises(ValueError, match=r"camera_model \(--camera-model\) must be one of SIMPLE_PINHOLE, .*"
                                         r"SIMPLE_RADIAL.*, got 'FOO'"):
        SfmOptions(camera_model="FOO")
    photos = noise_photos(tmp_path / "photos", ["p0.png", "p1.png", "p2.png"])
    for command in ("run", "reconstruct"):
        out = tmp_path / command
        p = run_here(command, str(photos), "--out", str(out), "--camera-model", "FOO", check=False)
        assert p.returncode == 2 and "--camera-model" in p.stderr and "'FOO'" in p.stderr, p.stderr
        assert all(model in p.stderr for model in CAMERA_MODELS)
        assert not out.exists()  # refused before any work


# ---- 2. a colour past 8 bits in points3D.txt

def test_a_points3d_colour_past_255_names_the_file_and_line(tmp_path, rng):
    write_capture(make_capture(rng, n=2), tmp_path / "capture")
    points = tmp_path / "capture" / "sparse" / "points3D.txt"
    _replace_data_line(points, "1 0 0 0 10 300 30 0.5")
    with pytest.raises(CaptureError, match=r"points3D.txt:\d+: field G = 300 is not a colour value in 0..255"):
        read_points3d_txt(points)
    _replace_data_line(points, "1 0 0 0 -1 0 0 0.5")
    with pytest.raises(CaptureError, match=r"points3D.txt:\d+: field R = -1 is not a colour"):
        read_points3d_txt(points)
    _replace_data_line(points, "1 0 0 0 10 300 30 0.5")
    p = run_here("reconstruct", str(tmp_path / "capture"), "--out", str(tmp_path / "work"), check=False)
    assert p.returncode == 2 and "points3D.txt:" in p.stderr and "field G = 300" in p.stderr, p.stderr
    assert not (tmp_path / "work" / "sfm").exists()


# ---- 3. a capture with gt/mesh.ply (judged as synthetic) but without the settings that re-render it

def _synthetic_without_settings(root, rng):
    """A capture with ground truth (gt/mesh.ply, gt/scene.json) whose capture.json has no 'settings'."""
    write_capture(make_capture(rng, n=2), root)  # capture.json: {"note": "test"}
    Mesh(np.eye(3), [[0, 1, 2]]).write_ply(root / "gt" / "mesh.ply")
    (root / "gt" / "scene.json").write_text(json.dumps({"bounding_center": [0, 0, 0]}))
    return root


@pytest.mark.parametrize("meta,scene,message", [
    ({"note": "test"}, {"bounding_center": [0, 0, 0]}, r"capture.json: no field 'settings' with the 'scene'"),
    ({"settings": {"scene": "torus", "size": 640}}, {"bounding_center": [0, 0, 0]},
     r"capture.json: field 'settings' does not describe a synthetic scene"),
    ({"settings": {"scene": "torus", "shading": [1]}}, {"bounding_center": [0, 0, 0]},
     r"capture.json: field 'settings' does not describe a synthetic scene"),
    ({"settings": {"scene": "torus"}}, {}, r"scene.json: field 'bounding_center' must be 3 finite numbers"),
    ({"settings": {"scene": "torus"}}, {"bounding_center": [0, "x"]}, r"scene.json: field 'bounding_center'"),
])
def test_held_out_truth_names_the_missing_field_of_a_synthetic_capture(tmp_path, rng, meta, scene, message):
    from photoimpostor.heldout import synthetic_cases

    root = _synthetic_without_settings(tmp_path / "capture", rng)
    (root / "capture.json").write_text(json.dumps(meta))
    (root / "gt" / "scene.json").write_text(json.dumps(scene))
    with pytest.raises(CaptureError, match=message):
        synthetic_cases(root, None, tmp_path / "held_out", 2)
    assert not (tmp_path / "held_out").exists()  # nothing rendered


def test_run_of_a_synthetic_capture_without_settings_exits_2_naming_capture_json(tmp_path):
    """Refused before any work: its held-out views would need the scene re-rendered, after the
    reconstruction and the bake."""
    from sample_synthetic.synth import SynthSettings, synthesize

    capture = tmp_path / "capture"
    synthesize(capture, SynthSettings(layout="octa:0", size=(64, 48)), progress=False)
    meta = json.loads((capture / "capture.json").read_text())
    del meta["settings"]
    (capture / "capture.json").write_text(json.dumps(meta))
    p = run_here("run", str(capture), "--out", str(tmp_path / "out"), check=False)
    assert p.returncode == 2 and "capture.json: no field 'settings'" in p.stderr, p.stderr
    assert not (tmp_path / "out").exists()  # nothing made, not even the folder


# ---- 4. names: ':' is legal, leaving the folder is not; whitespace cannot go through COLMAP's text model

def test_a_colon_in_a_name_is_read_and_drive_letters_stay_refused(tmp_path):
    root = tmp_path / "photos"
    root.mkdir()
    for legal in ("12:30:01.jpg", "sub/12:30:01.jpg", "a.jpg:b"):
        assert contained(root, legal, "image name") == root / legal
    for hostile in ("C:a.png", "C:/a.png", "c:\\a.png", "a\0b.png", "//server/share/a.png"):
        with pytest.raises(CaptureError, match="image name: .* is not a relative path inside"):
            contained(root, hostile, "image name")


def test_a_photo_named_with_colons_goes_to_sfm(tmp_path):
    photos = noise_photos(tmp_path / "photos", ["p0.png", "p1.png", "12:30:01.png"])
    stderr, failure = failed_run(tmp_path / "out", str(photos))
    assert failure["stage"] == "sfm" and "12:30:01.png" in failure["photos"], stderr  # read, not refused


def test_a_photo_named_with_a_space_is_refused_before_sfm(tmp_path):
    photos = noise_photos(tmp_path / "photos", ["p0.png", "p1.png", "my photo.png"])
    p = run_here("run", str(photos), "--out", str(tmp_path / "out"), check=False)
    assert p.returncode == 2, p.stderr
    assert "my photo.png: image name 'my photo.png' contains whitespace" in p.stderr and "rename" in p.stderr
    assert not (tmp_path / "out" / "sfm" / "database.db").exists()  # before any features


def test_images_txt_with_a_space_in_a_name_is_refused_as_on_writing(tmp_path, rng):
    capture = make_capture(rng, n=2)
    write_capture(capture, tmp_path)
    images = tmp_path / "sparse" / "images.txt"
    images.write_text(images.read_text().replace("sub/img_0.png", "sub/img 0.png"))
    with pytest.raises(CaptureError, match=r"images.txt:\d+: image name 'sub/img 0.png' contains whitespace"):
        read_model(tmp_path / "sparse")
    model = capture.sparse_model()
    image_id, _, camera_id, pose = model.images[0]
    model.images[0] = (image_id, "sub/img 0.png", camera_id, pose)
    with pytest.raises(CaptureError, match=r"images.txt: image name 'sub/img 0.png' contains whitespace"):
        write_model(tmp_path / "again", model)


def test_a_folder_where_a_model_file_belongs_is_named(tmp_path):
    (tmp_path / "cameras.txt").mkdir()
    with pytest.raises(CaptureError, match=r"cameras.txt: cannot be read \(Is a directory\)"):
        read_model(tmp_path)


# ---- 5. property-based: the readers of untrusted text load it or raise CaptureError

NAME_PARTS = st.sampled_from(["a", "b.png", "..", ".", "", "C:", "c:", "12:30:01.jpg", " ", "\t", "\\", "\0", "~",
                              "é", "\u2028", "\x85", "link", "//"])
NAMES = st.one_of(st.text(max_size=24), st.lists(NAME_PARTS, min_size=1, max_size=5).map("/".join),
                  st.lists(NAME_PARTS, min_size=1, max_size=5).map("".join))


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("names") / "root"
    (root / "sub").mkdir(parents=True)
    (root / "link").symlink_to(root.parent)  # leads outside
    return root


@PROPERTY
@given(name=NAMES)
def test_a_name_read_from_a_file_is_a_path_inside_its_folder_or_refused(folder, name):
    try:
        path = contained(folder, name, "image name")
    except CaptureError:
        pass
    else:
        assert path.resolve().is_relative_to(folder.resolve()) and path.resolve() != folder.resolve()
    try:
        check_image_name(name, "images.txt")
    except CaptureError:
        pass


NUMBERS = st.one_of(st.integers(-2 ** 40, 2 ** 70).map(str), st.floats().map(repr),
                    st.sampled_from(["nan", "inf", "-inf", "1e400", "-1e400", "0x10", "1_000", "\u0663", "+1", "-0",
                                     "1.5", "#", "00", "9" * 5000]))
TOKENS = st.one_of(NUMBERS, st.text(max_size=6),
                   st.sampled_from([*CAMERA_MODELS, "FISHEYE", "a.png", "12:30:01.jpg", "../x.png", "/etc/passwd"]))
# fields mostly valid, sometimes at or past their limits (one_of draws its branches alike: valid ones repeated)
IDS = st.one_of(*[st.integers(0, 40)] * 3, st.sampled_from([-1, 2 ** 32 - 1, 2 ** 32, 2 ** 63, 2 ** 64 + 1])).map(str)
SIZES = st.one_of(*[st.integers(1, 4000)] * 3, st.sampled_from([0, -1, 2 ** 31, 10 ** 30])).map(str)
FLOATS = st.one_of(*[st.floats(-1e3, 1e3)] * 3, st.floats()).map(repr)
COLOURS = st.one_of(*[st.integers(0, 255)] * 3, st.integers(-3, 2 ** 70)).map(str)


@st.composite
def line(draw, *fields):
    """A line of these fields (a list-valued one gives several tokens), up to two of them replaced by any
    token; now and then cut short or with more tokens; or up to 14 tokens of anything."""
    if draw(st.integers(0, 9)) == 0:
        return " ".join(draw(st.lists(TOKENS, max_size=14)))
    values = [draw(f) for f in fields]
    for _ in range(draw(st.sampled_from([0, 0, 1, 2]))):
        values[draw(st.integers(0, len(values) - 1))] = draw(TOKENS)
    tokens = [t for v in values for t in (v if isinstance(v, list) else [v])]
    change = draw(st.sampled_from(["none"] * 6 + ["cut", "more"]))
    if change == "cut":
        tokens = tokens[:draw(st.integers(0, len(tokens)))]
    elif change == "more":
        tokens += draw(st.lists(TOKENS, min_size=1, max_size=3))
    return " ".join(tokens)


def text_file(one_line):
    """A file of such lines with comments and blank lines, or now and then bytes that may not be text."""
    lines = st.lists(st.one_of(one_line, one_line, one_line, st.sampled_from(["", "# comment", "  "])), max_size=5)
    return st.one_of(*[lines.map(lambda ls: "\n".join(ls).encode())] * 5, st.binary(max_size=40))


CAMERA_LINE = line(IDS, st.sampled_from([*CAMERA_MODELS, "FISHEYE"]), SIZES, SIZES,
                   st.lists(FLOATS, min_size=3, max_size=12))
IMAGE_LINES = st.tuples(line(IDS, st.lists(FLOATS, min_size=7, max_size=7), st.sampled_from(["1", "2", "0"]),
                             NAMES.map(lambda n: n or "x")),
                        line(st.lists(FLOATS | IDS, max_size=6))).map("\n".join)
POINT_LINE = line(IDS, st.lists(FLOATS, min_size=3, max_size=3), st.lists(COLOURS, min_size=3, max_size=3), FLOATS,
                  st.lists(IDS, max_size=6).map(lambda ids: ids[:len(ids) // 2 * 2]))


@pytest.fixture(scope="module")
def sparse(tmp_path_factory):
    root = tmp_path_factory.mktemp("sparse")
    (root / "cameras.txt").write_text("1 PINHOLE 32 24 40 40 16 12\n2 SIMPLE_RADIAL 32 24 40 16 12 0.01\n")
    return root


def _loads_or_names(reader, path, data):
    """reader(path) on `data`: what it loads, or None where it raised CaptureError naming the file."""
    path.write_bytes(data)
    try:
        return reader(path)
    except CaptureError as e:
        assert path.name in str(e)
        return None


@PROPERTY
@given(data=text_file(CAMERA_LINE))
def test_any_cameras_txt_loads_or_is_refused_by_name(sparse, data):
    cameras = _loads_or_names(read_cameras_txt, sparse / "generated_cameras.txt", data)
    assert cameras is None or all(isinstance(c, Camera) and 0 <= cid < 2 ** 32 for cid, c in cameras.items())


@PROPERTY
@given(data=text_file(IMAGE_LINES))
def test_any_images_txt_loads_or_is_refused_by_name(sparse, data):
    cameras = read_cameras_txt(sparse / "cameras.txt")
    images = _loads_or_names(lambda path: read_images_txt(path, cameras), sparse / "images.txt", data)
    for _, name, _, pose in images or []:  # what was read can be written back
        check_image_name(name, "images.txt")
        assert np.isfinite(pose.R).all() and np.isfinite(pose.t).all()


@PROPERTY
@given(data=text_file(POINT_LINE))
def test_any_points3d_txt_loads_or_is_refused_by_name(sparse, data):
    points = _loads_or_names(read_points3d_txt, sparse / "points3D.txt", data)
    assert points is None or (points.rgb.dtype == np.uint8 and np.isfinite(points.xyz).all())


def _bundle(root):
    """A valid bundle of six 8x6 views (the level-0 view sphere) and one proxy with its shell: what the
    manifest tests mutate."""
    from impostor.bundle import Bundle, Proxy, ReferenceView, Shell, write_bundle

    camera = Camera.pinhole(8.0, 8.0, 4.0, 3.0, 8, 6)
    normals = np.zeros((6, 8, 3), np.float32)
    normals[..., 2] = -1
    views = [ReferenceView(f"v{i}.png", camera, Pose.identity(), np.full((6, 8, 3), 128, np.uint8),
                           np.full((6, 8), 2.0, np.float32), normals) for i in range(6)]
    tetrahedron = Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    shell = Shell(tetrahedron, 0.1, 0.1, np.zeros((2, 2, 2), np.float32), np.zeros(3), 1.0,
                  "proxy/shell_4.ply", "proxy/field_4.png")
    write_bundle(Bundle(views, [Proxy(4, tetrahedron, "proxy/lod_4.ply", {"chamfer": 0.0}, shell)], 0,
                        np.zeros(3), 1.0, {"shading": {"lit": False}}), root)
    return root


def _paths(value, prefix=()):
    """Every place in a JSON document, as the keys and indices that lead there."""
    yield prefix
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in items:
        yield from _paths(child, (*prefix, key))


MANIFEST_KEYS = ["format", "version", "views", "name", "camera", "model", "width", "height", "params", "pose",
                 "qvec_wxyz", "t", "files", "color", "depth", "normals", "depth_code", "near", "step", "proxies",
                 "faces", "file", "error", "shell", "offset", "inner", "field_file", "field_origin", "field_clip",
                 "field_spacing", "field_shape", "view_sphere", "level", "bounding_sphere", "center", "radius",
                 "provenance", "shading", "lit", "render_defaults", "refine", "refine.fallback", "refine_fallback"]
EDGES = st.sampled_from([0, 1, -1, 9, 2 ** 32, 2 ** 64, 10 ** 400, -(10 ** 400), 0.5, 1e308, float("nan"),
                         float("inf"), "", "views/v0.color.webp", "views/v0.depth.png", "proxy/lod_4.ply",
                         "proxy/field_4.png", "../x", "/etc/passwd", "views", "manifest.json", "OPENCV"])
JSON = st.recursive(EDGES | EDGES | st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats()
                    | st.text(max_size=8),
                    lambda children: st.lists(children, max_size=4)
                    | st.dictionaries(st.sampled_from(MANIFEST_KEYS) | st.text(max_size=4), children, max_size=4),
                    max_leaves=6)


@pytest.fixture(scope="module")
def bundle_root(tmp_path_factory):
    from impostor.bundle import read_bundle

    root = _bundle(tmp_path_factory.mktemp("bundle") / "bundle")
    read_bundle(root)  # the unmutated bundle loads
    return root


@PROPERTY
@given(data=st.data())
def test_any_manifest_loads_or_is_refused_by_name(bundle_root, data):
    from impostor.bundle import MANIFEST, read_bundle

    original = json.loads((bundle_root / MANIFEST).read_text())
    manifest = copy.deepcopy(original)
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(list(_paths(manifest))))
        action = data.draw(st.sampled_from(["replace", "edge", "edge", "delete", "add"]))
        parent, node = None, manifest
        for key in path:
            parent, node = node, node[key]
        if action == "add" and isinstance(node, dict):
            node[data.draw(st.sampled_from(MANIFEST_KEYS))] = data.draw(JSON)
        elif parent is None:
            manifest = data.draw(JSON)
        elif action == "delete":
            del parent[path[-1]]
        else:
            parent[path[-1]] = data.draw(EDGES if action == "edge" else JSON)
    (bundle_root / MANIFEST).write_text(json.dumps(manifest))
    try:
        read_bundle(bundle_root)
    except CaptureError as e:
        assert MANIFEST in str(e) or str(bundle_root) in str(e)
    finally:
        (bundle_root / MANIFEST).write_text(json.dumps(original))


def _tuned(root, render_options, method=None):
    from impostor.bundle import TUNED, manifest_digest

    (root / TUNED).write_text(json.dumps({"manifest_sha256": manifest_digest(root), "method": method,
                                          "render_options": render_options}))


def test_a_tuned_selection_is_read_as_the_string_it_is(bundle_root):
    from impostor.bundle import TUNED, read_bundle

    try:
        _tuned(bundle_root, {"perpixel": {"perpixel.selection": "slid", "perpixel.blend": 0}}, "perpixel")
        assert read_bundle(bundle_root).tuned == {"perpixel": {"perpixel.selection": "slid", "perpixel.blend": 0}}
        _tuned(bundle_root, {"perpixel": {"perpixel.selection": 3}})
        with pytest.raises(CaptureError, match=r"tuned.json: render_options.perpixel: perpixel.selection must be str"):
            read_bundle(bundle_root)
        _tuned(bundle_root, {"perpixel": {"selection": "slid"}})  # an older photoimpostor's name
        with pytest.raises(CaptureError, match=r"selection \(now perpixel\.selection\): option names of an older"):
            read_bundle(bundle_root)
    finally:
        (bundle_root / TUNED).unlink()


def test_render_defaults_of_an_older_bake_are_read_by_their_paths(bundle_root):
    """provenance.render_defaults (the bake's refine check) of a bundle baked before the options were
    split per method holds flat names: read as the paths they became; an unknown one is refused by name."""
    from impostor.bundle import MANIFEST, read_bundle
    from impostor.render import resolved
    from impostor.methods import RenderOptions

    original = json.loads((bundle_root / MANIFEST).read_text())
    try:
        for defaults in ({"refine": {"refine_fallback": True}}, {"refine": {"refine.fallback": True}}):
            manifest = copy.deepcopy(original)
            manifest.setdefault("provenance", {})["render_defaults"] = defaults
            (bundle_root / MANIFEST).write_text(json.dumps(manifest))
            bundle = read_bundle(bundle_root)
            assert bundle.provenance["render_defaults"] == {"refine": {"refine.fallback": True}}
            assert resolved(bundle, RenderOptions(), "refine").refine.fallback
        manifest["provenance"]["render_defaults"] = {"refine": {"refine.fallbak": True}}
        (bundle_root / MANIFEST).write_text(json.dumps(manifest))
        with pytest.raises(CaptureError, match=r"provenance.render_defaults.refine: unknown render option 'refine.fallbak'"):
            read_bundle(bundle_root)
    finally:
        (bundle_root / MANIFEST).write_text(json.dumps(original))


def _tuned_options():
    from impostor.methods import METHODS, TUNABLE

    values = EDGES | JSON | st.sampled_from(["slid", "screen", "3d", True, False, 3, 0.02, 4])
    per_method = st.dictionaries(st.sampled_from([*TUNABLE, "refine.march_steps", "selection", "perpixel"]), values, max_size=3)
    return st.dictionaries(st.sampled_from([*METHODS, "warp"]), per_method | JSON, max_size=3) | JSON


@PROPERTY
@given(options=_tuned_options(), method=st.sampled_from([None, "vdtm", "perpixel", "warp", 3]))
def test_any_tuned_json_loads_or_is_refused_by_name(bundle_root, options, method):
    from impostor.bundle import TUNED, read_bundle

    _tuned(bundle_root, options, method)
    try:
        read_bundle(bundle_root)
    except CaptureError as e:
        assert TUNED in str(e)
    finally:
        (bundle_root / TUNED).unlink()
