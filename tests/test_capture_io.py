import numpy as np
import pycolmap
import pytest

from capture import (Camera, Capture, CaptureError, Pose, View, from_pycolmap, read_capture, read_model,
                     write_capture)
from capture.colmap import Points3D
from capture.files import write_npy
from conftest import png_header_claiming, random_rotation


def make_capture(rng, n=5, w=32, h=24) -> Capture:
    cams = [Camera.pinhole(40.0, 41.5, 16.25, 11.75, w, h),
            Camera("OPENCV", w, h, np.array([38.0, 38.0, 16.0, 12.0, -0.1, 0.01, 0.001, 0.0]))]
    views = []
    for i in range(n):
        depth = rng.uniform(1, 3, (h, w)).astype(np.float32)
        depth[0, :3] = 0
        normals = rng.normal(size=(h, w, 3)).astype(np.float32)
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        views.append(View(f"sub/img_{i}.png", cams[i % 2],
                          Pose(random_rotation(rng), rng.normal(size=3) * 10 ** rng.uniform(-3, 3)),
                          image=rng.integers(0, 255, (h, w, 3), dtype=np.uint8), depth=depth, normals=normals,
                          mask=depth > 0))
    pts = Points3D(rng.normal(size=(7, 3)), rng.integers(0, 255, (7, 3)).astype(np.uint8), rng.uniform(0, 1, 7))
    return Capture(views, pts, {"note": "test"})


def test_capture_round_trips_through_pycolmap_to_1e9(tmp_path, rng):
    capture = make_capture(rng)
    write_capture(capture, tmp_path)
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    assert rec.num_reg_images() == len(capture) and rec.num_cameras() == 2
    for view in capture:
        im = rec.find_image_with_name(view.name)
        T = im.cam_from_world()
        np.testing.assert_allclose(T.rotation.matrix(), view.pose.R, atol=1e-9)
        np.testing.assert_allclose(T.translation, view.pose.t, atol=1e-9 * max(1, np.abs(view.pose.t).max()))
        np.testing.assert_allclose(rec.cameras[im.camera_id].params, view.camera.params, rtol=1e-15)
    back = from_pycolmap(rec)
    np.testing.assert_allclose(back.points.xyz, capture.points.xyz, atol=1e-12)
    np.testing.assert_array_equal(back.points.rgb, capture.points.rgb)


def test_capture_folder_round_trip_keeps_arrays(tmp_path, rng):
    capture = make_capture(rng)
    write_capture(capture, tmp_path)
    back = read_capture(tmp_path)
    assert back.names == capture.names and back.metadata == {"note": "test"}
    for a, b in zip(capture, back):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.normals, b.normals)
        np.testing.assert_array_equal(a.mask, b.mask)
        np.testing.assert_allclose(a.pose.R, b.pose.R, atol=1e-15)
    assert (tmp_path / "depth" / "sub" / "img_0.npy").is_file()
    assert (tmp_path / "masks" / "sub" / "img_0.png").is_file()


def test_pycolmap_written_model_reads_back(tmp_path, rng):
    capture = make_capture(rng)
    capture.to_pycolmap().write_text(str(tmp_path))  # COLMAP 4 adds rigs.txt and frames.txt
    model = read_model(tmp_path)
    assert [name for _, name, _, _ in model.images] == capture.names


def test_sparse_point_tracks_are_read_as_observations(written):
    _replace_line(written / "sparse/points3D.txt", 0, "1 0.1 0.2 0.3 10 20 30 0.5 1 0 2 5")
    _replace_line(written / "sparse/points3D.txt", 2, "3 0.1 0.2 0.3 10 20 30 0.5 2 7")
    points = read_model(written / "sparse").points
    np.testing.assert_array_equal(points.observations, [[0, 1], [0, 2], [2, 2]])


@pytest.fixture
def written(tmp_path, rng):
    write_capture(make_capture(rng, n=2), tmp_path)
    return tmp_path


def _replace_line(path, index, text):
    lines = path.read_text().splitlines()
    data = [i for i, line in enumerate(lines) if line and not line.startswith("#")]
    lines[data[index]] = text
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("edit,message", [
    (lambda p: _replace_line(p / "sparse/images.txt", 0, "1 1 0 0 zero 0 0 0 1 sub/img_0.png"),
     r"images.txt:\d+: field QZ = 'zero'"),
    (lambda p: _replace_line(p / "sparse/images.txt", 0, "1 1 0 0 0 0 0 0 9 sub/img_0.png"),
     r"images.txt:\d+: field CAMERA_ID = 9"),
    (lambda p: _replace_line(p / "sparse/images.txt", 0, "1 1 0 0"), r"images.txt:\d+: expected IMAGE_ID"),
    (lambda p: _replace_line(p / "sparse/cameras.txt", 0, "1 PINHOLE 32 24 40 41"), r"cameras.txt:\d+: model PINHOLE takes 4"),
    (lambda p: _replace_line(p / "sparse/cameras.txt", 0, "1 FISHEYE 32 24 40 41"), r"cameras.txt:\d+: field MODEL"),
    (lambda p: (p / "sparse/cameras.txt").unlink(), r"cameras.txt: file not found"),
    (lambda p: _replace_line(p / "sparse/points3D.txt", 0, "1 0 0 0 1 2 3 0.5 one 0"), r"points3D.txt:\d+: field TRACK"),
    (lambda p: _replace_line(p / "sparse/points3D.txt", 0, "1 0 0 0 1 2 3 0.5 1"), r"points3D.txt:\d+: expected POINT3D_ID"),
    (lambda p: (p / "images/sub/img_1.png").unlink(), r"img_1.png: image file not found"),
    (lambda p: (p / "images/sub/img_1.png").write_bytes(b"\x89PNG garbage"), r"img_1.png: unreadable or corrupt"),
    (lambda p: write_npy(p / "depth/sub/img_0.npy", np.zeros((5, 5), np.float32)),
     r"img_0.npy: shape \(5, 5\), expected \(24, 32\)"),
    (lambda p: (p / "normals/sub/img_0.npy").write_bytes(b"not numpy"), r"img_0.npy: not a valid .npy"),
    (lambda p: (p / "capture.json").write_text("{"), r"capture.json: not valid JSON"),
])
def test_loading_names_the_file_and_field(written, edit, message):
    edit(written)
    with pytest.raises(CaptureError, match=message):
        read_capture(written)


def test_nan_depth_is_refused_on_load_and_write(written, rng):
    d = np.full((24, 32), np.nan, np.float32)
    write_npy(written / "depth/sub/img_0.npy", d)
    with pytest.raises(CaptureError, match="NaN"):
        read_capture(written)["sub/img_0.png"].depth
    capture = make_capture(rng, n=1)
    capture[0]._arrays["depth"] = d
    with pytest.raises(CaptureError, match="NaN"):
        write_capture(capture, written / "again")


def test_names_differing_only_by_extension_are_refused():
    cam = Camera.from_fov(8, 8, 60)
    with pytest.raises(CaptureError, match="differ only by extension"):
        Capture([View("a.png", cam, Pose.identity()), View("a.jpg", cam, Pose.identity())])


def test_atomic_writes_leave_files_readable_like_a_plain_open(tmp_path):
    import os

    from capture.files import write_text

    old = os.umask(0o022)
    try:
        path = write_text(tmp_path / "a" / "report.json", "{}")
        assert (path.stat().st_mode & 0o777) == 0o644  # not mkstemp's 0600
        assert [p.name for p in path.parent.iterdir()] == ["report.json"]  # no temporary left behind
    finally:
        os.umask(old)


def test_paths_read_from_files_stay_in_their_folder(tmp_path):
    from capture.files import contained

    root = tmp_path / "out"
    root.mkdir()
    assert contained(root, "sub/a.png", "name") == root / "sub" / "a.png"
    for hostile in ("../a.png", "sub/../../a.png", "/etc/passwd", "C:/a.png", "a\\..\\..\\b", "", ".", "./"):
        with pytest.raises(CaptureError, match="name: .* is not a relative path inside"):
            contained(root, hostile, "name")
    (root / "link").symlink_to(tmp_path)
    with pytest.raises(CaptureError, match="leads outside .* symbolic link"):
        contained(root, "link/a.png", "name")
    # a leave-one-out fold's folder is emptied before baking: "...png" must not name WORK itself
    from photoimpostor.heldout import fold_folder

    assert fold_folder(root, "sub/a.png") == root / "leave_one_out" / "sub__a"
    for hostile in ("...png", "..png"):
        with pytest.raises(CaptureError, match="image name in .* is not a relative path inside"):
            fold_folder(root, hostile)


@pytest.mark.parametrize("name", ["../escaped.png", "/tmp/escaped_absolute.png", "sub/../../escaped.png"])
def test_hostile_image_names_in_a_model_write_nothing_outside_the_output(tmp_path, rng, name):
    """A model whose images.txt names a file outside the folder: reading, writing and rendering
    refuse it by name; what was written before survives, nothing appears outside."""
    capture = make_capture(rng, n=2)
    out = tmp_path / "out"
    write_capture(capture, out)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    hostile = Capture([View(name, v.camera, v.pose, image=v.image, depth=v.depth) for v in capture][:1],
                      Points3D(), {})
    with pytest.raises(CaptureError, match="image name in .* is not a relative path inside"):
        write_capture(hostile, out)
    text = (out / "sparse" / "images.txt").read_text()
    (out / "sparse" / "images.txt").write_text(text.replace("sub/img_0.png", name))
    with pytest.raises(CaptureError, match="not a relative path inside"):
        read_capture(out)[0].depth
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert not (tmp_path / "escaped.png").exists() and not __import__("os").path.exists("/tmp/escaped_absolute.png")


@pytest.mark.parametrize("side", [20_000, 40_000])  # past the limit; past twice it (PIL's own bomb error)
def test_decompression_bombs_are_refused_from_the_header(tmp_path, side):
    import warnings

    from capture.files import image_size, read_image

    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(png_header_claiming(side, side))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # PIL warns before our check refuses
        for reader in (image_size, read_image):
            with pytest.raises(CaptureError, match=r"bomb\.png: .*(too many pixels|more than the)"):
                reader(bomb)
    with pytest.raises(ValueError, match="exceeds the .* pixel limit"):
        Camera.pinhole(1000.0, 1000.0, side / 2, side / 2, side, side)


def test_sixteen_bit_images_read_as_eight_bit_without_a_float_copy(tmp_path):
    import cv2

    from capture.files import read_image

    deep = np.array([[0, 257, 32896, 65535]], np.uint16)
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    image = read_image(tmp_path / "deep.png")
    assert image.dtype == np.uint8 and image.tolist() == [[0, 1, 128, 255]]
