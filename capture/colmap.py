"""COLMAP text models (cameras.txt, images.txt, points3D.txt) and pycolmap conversion.

Reading is our own strict parser so that errors name the file, line and field;
writing uses 17 significant digits so float64 poses survive the round trip.
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import CAMERA_MODELS, Camera
from .files import CaptureError, write_text
from .pose import Pose


@dataclass
class Points3D:
    """Sparse points: xyz (N, 3) float64, rgb (N, 3) uint8, reprojection error (N,), and
    observations (M, 2) int64: one row (point index, image id) per image that sees a point."""

    xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    observations: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass
class SparseModel:
    """What a COLMAP text model holds, keyed the COLMAP way."""

    cameras: dict[int, Camera]
    images: list[tuple[int, str, int, Pose]]  # (image_id, name, camera_id, cam_from_world)
    points: Points3D


def _data_lines(path: Path):
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise CaptureError(f"{path}: file not found") from None
    except UnicodeDecodeError:
        raise CaptureError(f"{path}: not a text file") from None
    except OSError as e:  # a folder, or no permission
        raise CaptureError(f"{path}: cannot be read ({e.strerror})") from None
    for number, line in enumerate(text.splitlines(), start=1):
        yield number, line


def _numbers(path: Path, number: int, tokens: list[str], names: list[str], kind=float):
    values = []
    for token, name in zip(tokens, names):
        try:
            v = kind(token)
        except ValueError:
            raise CaptureError(f"{path}:{number}: field {name} = {token!r} is not a valid {kind.__name__}") from None
        if kind is float and not np.isfinite(v):
            raise CaptureError(f"{path}:{number}: field {name} = {token!r} is not finite")
        values.append(v)
    return values


def _ids(path: Path, number: int, tokens: list[str], names: list[str]) -> list[int]:
    """COLMAP's camera and image ids are 32-bit unsigned integers (camera_t, image_t)."""
    values = _numbers(path, number, tokens, names, int)
    for value, name in zip(values, names):
        if not 0 <= value < 2 ** 32:
            raise CaptureError(f"{path}:{number}: field {name} = {value} is not an id in 0..{2 ** 32 - 1}")
    return values


def check_image_name(name: str, where: str) -> None:
    """A CaptureError naming `where` unless `name` can be an image name of a COLMAP text model: its
    lines are split on whitespace (COLMAP's own reader keeps a name up to its first space), and the
    files are UTF-8."""
    if any(c.isspace() for c in name):
        raise CaptureError(f"{where}: image name {name!r} contains whitespace, which a COLMAP text model "
                           "(images.txt) cannot hold; rename the file")
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        raise CaptureError(f"{where}: image name {name!r} is not valid UTF-8, which a COLMAP text model "
                           "(images.txt) needs; rename the file") from None


def read_cameras_txt(path: Path) -> dict[int, Camera]:
    cameras = {}
    for number, line in _data_lines(path):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        if len(tokens) < 4:
            raise CaptureError(f"{path}:{number}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {line!r}")
        (camera_id,) = _ids(path, number, tokens[:1], ["CAMERA_ID"])
        model = tokens[1]
        if model not in CAMERA_MODELS:
            raise CaptureError(f"{path}:{number}: field MODEL = {model!r} is not supported "
                               f"(supported: {', '.join(CAMERA_MODELS)})")
        width, height = _numbers(path, number, tokens[2:4], ["WIDTH", "HEIGHT"], int)
        names = list(CAMERA_MODELS[model])
        if len(tokens) - 4 != len(names):
            raise CaptureError(f"{path}:{number}: model {model} takes {len(names)} PARAMS "
                               f"({' '.join(names)}), got {len(tokens) - 4}")
        params = _numbers(path, number, tokens[4:], names)
        if camera_id in cameras:
            raise CaptureError(f"{path}:{number}: duplicate CAMERA_ID {camera_id}")
        try:
            cameras[camera_id] = Camera(model, width, height, np.array(params))
        except ValueError as e:
            raise CaptureError(f"{path}:{number}: {e}") from None
    return cameras


def read_images_txt(path: Path, cameras: dict[int, Camera]) -> list[tuple[int, str, int, Pose]]:
    images, seen_ids, seen_names = [], set(), set()
    expect_header = True  # images.txt alternates: header line, then a POINTS2D line (may be empty)
    for number, line in _data_lines(path):
        if line.startswith("#"):
            continue
        if not expect_header:
            expect_header = True
            continue
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) < 10:
            raise CaptureError(f"{path}:{number}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                               f"got {len(tokens)} fields")
        (image_id,) = _ids(path, number, tokens[:1], ["IMAGE_ID"])
        q = _numbers(path, number, tokens[1:5], ["QW", "QX", "QY", "QZ"])
        t = _numbers(path, number, tokens[5:8], ["TX", "TY", "TZ"])
        (camera_id,) = _ids(path, number, tokens[8:9], ["CAMERA_ID"])
        name = " ".join(tokens[9:])
        check_image_name(name, f"{path}:{number}")  # what write_model and COLMAP's reader can hold
        if camera_id not in cameras:
            raise CaptureError(f"{path}:{number}: field CAMERA_ID = {camera_id} of image {name!r} "
                               f"is not in cameras.txt")
        if image_id in seen_ids or name in seen_names:
            raise CaptureError(f"{path}:{number}: duplicate image {image_id} {name!r}")
        try:
            pose = Pose.from_quaternion(q, t)
        except ValueError as e:
            raise CaptureError(f"{path}:{number}: field QW..QZ of image {name!r}: {e}") from None
        seen_ids.add(image_id)
        seen_names.add(name)
        images.append((image_id, name, camera_id, pose))
        expect_header = False
    images.sort(key=lambda item: item[0])
    return images


def read_points3d_txt(path: Path) -> Points3D:
    xyz, rgb, err, observed_point, observed_image = [], [], [], [], []
    for number, line in _data_lines(path):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        if len(tokens) < 8 or len(tokens) % 2:
            raise CaptureError(f"{path}:{number}: expected POINT3D_ID X Y Z R G B ERROR TRACK[] "
                               "(TRACK as IMAGE_ID POINT2D_IDX pairs)")
        xyz.append(_numbers(path, number, tokens[1:4], ["X", "Y", "Z"]))
        colour = _numbers(path, number, tokens[4:7], ["R", "G", "B"], int)
        for value, name in zip(colour, "RGB"):
            if not 0 <= value <= 255:
                raise CaptureError(f"{path}:{number}: field {name} = {value} is not a colour value in 0..255")
        rgb.append(colour)
        err.append(_numbers(path, number, tokens[7:8], ["ERROR"])[0])
        images = _ids(path, number, tokens[8::2], ["TRACK IMAGE_ID"] * len(tokens[8::2]))
        observed_point += [len(xyz) - 1] * len(images)
        observed_image += images
    return Points3D(np.array(xyz, dtype=np.float64).reshape(-1, 3),
                    np.array(rgb, dtype=np.uint8).reshape(-1, 3), np.array(err, dtype=np.float64),
                    np.stack([np.array(observed_point, np.int64), np.array(observed_image, np.int64)], -1))


def read_model(sparse_dir, points: bool = True) -> SparseModel:
    """Read a COLMAP text model; points3D.txt is optional, and not read with points=False (cameras
    and poses only)."""
    sparse_dir = Path(sparse_dir)
    if not sparse_dir.is_dir():
        raise CaptureError(f"{sparse_dir}: COLMAP model folder not found")
    cameras = read_cameras_txt(sparse_dir / "cameras.txt")
    images = read_images_txt(sparse_dir / "images.txt", cameras)
    points_path = sparse_dir / "points3D.txt"
    points = read_points3d_txt(points_path) if points and points_path.exists() else Points3D()
    return SparseModel(cameras, images, points)


def _fmt(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


def write_model(sparse_dir, model: SparseModel) -> None:
    """Write cameras.txt, images.txt, points3D.txt (atomically, each). Tracks are not kept (they
    index keypoints, which images.txt does not hold here)."""
    sparse_dir = Path(sparse_dir)
    cams = ["# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"]
    for cid, cam in sorted(model.cameras.items()):
        cams.append(f"{cid} {cam.model} {cam.width} {cam.height} {_fmt(cam.params)}")
    imgs = ["# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", "# POINTS2D[] as (X, Y, POINT3D_ID)"]
    for image_id, name, camera_id, pose in model.images:
        check_image_name(name, str(sparse_dir / "images.txt"))
        imgs.append(f"{image_id} {_fmt(pose.quaternion)} {_fmt(pose.t)} {camera_id} {name}")
        imgs.append("")
    pts = ["# POINT3D_ID X Y Z R G B ERROR TRACK[]"]
    p = model.points
    for i in range(len(p)):
        r, g, b = (int(c) for c in p.rgb[i])
        pts.append(f"{i + 1} {_fmt(p.xyz[i])} {r} {g} {b} {float(p.error[i]):.17g}")
    write_text(sparse_dir / "cameras.txt", "\n".join(cams) + "\n")
    write_text(sparse_dir / "images.txt", "\n".join(imgs) + "\n")
    write_text(sparse_dir / "points3D.txt", "\n".join(pts) + "\n")


def to_pycolmap(model: SparseModel):
    """SparseModel -> pycolmap.Reconstruction (through its own text reader, so rigs/frames are made for us)."""
    import pycolmap

    with tempfile.TemporaryDirectory() as tmp:
        write_model(tmp, model)
        return pycolmap.Reconstruction(tmp)


def camera_from_pycolmap(camera) -> Camera:
    """pycolmap.Camera -> Camera (same model and parameters)."""
    return Camera(camera.model.name, camera.width, camera.height, np.array(camera.params, np.float64))


def from_pycolmap(reconstruction) -> SparseModel:
    """pycolmap.Reconstruction -> SparseModel (registered images only)."""
    cameras = {int(cid): camera_from_pycolmap(cam) for cid, cam in reconstruction.cameras.items()}
    images = []
    for iid, im in sorted(reconstruction.images.items()):
        if not im.has_pose:
            continue
        T = im.cam_from_world()
        images.append((int(iid), im.name, int(im.camera_id),
                       Pose(T.rotation.matrix(), np.array(T.translation))))
    pts = reconstruction.points3D
    ids = sorted(pts.keys())
    observations = [(row, e.image_id) for row, i in enumerate(ids) for e in pts[i].track.elements]
    points = Points3D(
        np.array([pts[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3),
        np.array([pts[i].color for i in ids], dtype=np.uint8).reshape(-1, 3),
        np.array([pts[i].error for i in ids], dtype=np.float64),
        np.array(observations, np.int64).reshape(-1, 2),
    )
    return SparseModel(cameras, images, points)
