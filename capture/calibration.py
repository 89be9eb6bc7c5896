"""Calibrations a user brings: the photos' cameras, and their poses where the file has them, read from
the formats calibration tools write.

- a COLMAP model folder, text or binary (cameras.txt/.bin, and images.txt/.bin for poses; a folder
  holding sparse/ or sparse/0 is looked into), or a cameras.txt/.bin alone (intrinsics only);
- a Middlebury / DTU-style `*_par.txt` (`name k11..k33 r11..r33 t1 t2 t3`, P = K[R|t], world to
  camera, origin at the top-left corner);
- a nerfstudio / instant-ngp `transforms.json`: intrinsics (`fl_x`, `fl_y` or `camera_angle_x`,
  `cx`, `cy`, `w`, `h`, `k1`, `k2`, `k3`, `p1`, `p2`; per frame where a frame has its own) and per
  frame a camera-to-world `transform_matrix` in the OpenGL/Blender camera axes (x right, y up,
  z backwards), converted here to COLMAP's (x right, y down, z forwards) by negating its y and z
  columns. A JSON file with intrinsics and no frames is intrinsics only;
- an OpenCV FileStorage file (`.yml`, `.yaml`, `.xml`, as `calibrateCamera` users save it:
  `camera_matrix`, `distortion_coefficients`, `image_width`, `image_height`): intrinsics only, the
  principal point moved by half a pixel (OpenCV's first pixel centre is (0, 0), COLMAP's (0.5, 0.5)).

Intrinsics only means one camera for every photo. Rotations within ORTHONORMAL_TOLERANCE of
orthonormal (files print them to 6 or 7 digits: Middlebury's dino to 1.5e-6) are projected onto the
nearest rotation and the calibration says how many and by how much; worse ones are refused naming the
file and line. Names read from a file are only compared with the photos' names (exactly, else by file
name, else by stem), and image headers are read only through capture.files.contained.
"""
from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from .camera import CAMERA_MODELS, Camera
from .colmap import Points3D, SparseModel, read_cameras_txt, read_images_txt
from .files import CaptureError, contained, image_size, read_json
from .pose import Pose, nearest_rotation

ORTHONORMAL_TOLERANCE = 1e-4   # max |R R^T - I| that is rounding, not a wrong matrix
_FLOAT64_ROUNDING = 1e-12      # ... and below this, float64's own: not counted as projected
FORMATS = ("colmap-text", "colmap-binary", "middlebury", "transforms-json", "opencv")
# COLMAP's binary model ids (colmap/sensor/models.h), for the models this project reads
_COLMAP_MODEL_IDS = {0: "SIMPLE_PINHOLE", 1: "PINHOLE", 2: "SIMPLE_RADIAL", 3: "RADIAL", 4: "OPENCV",
                     6: "FULL_OPENCV"}
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])  # camera axes: OpenGL (y up, z back) -> COLMAP (y down, z forward)
_MAX_BINARY_COUNT = 10_000_000          # cameras, images or keypoints per image in a binary model
_PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".JPG", ".PNG", ".tif", ".tiff", ".bmp")


@dataclass
class Calibration:
    """What a calibration file says: `cameras` by id, and per image name in the file its camera id and
    cam_from_world pose (None: intrinsics only); `shared_camera`, the one camera of every photo where
    the file names no images. `orthonormalized`: rotations projected onto the nearest rotation."""

    path: Path
    format: str
    cameras: dict[int, Camera]
    images: dict[str, tuple[int, Pose | None]] = field(default_factory=dict)
    shared_camera: int | None = None
    orthonormalized: dict = field(default_factory=lambda: {"rotations": 0, "max_deviation": 0.0})

    @property
    def has_poses(self) -> bool:
        return any(pose is not None for _, pose in self.images.values())

    def match(self, photos: list[str]) -> tuple[dict[str, str], list[str]]:
        """({photo name: the file's name for it}, photos the file does not cover). Exact names first,
        then the same file name, then the same stem (transforms.json's paths often lack the extension);
        an ambiguous match is an error naming both entries."""
        if self.shared_camera is not None:
            return {name: name for name in photos}, []
        keys = {"name": {}, "file": {}, "stem": {}}
        for entry in self.images:
            pure = PurePosixPath(entry.replace("\\", "/"))
            for kind, key in (("name", entry), ("file", pure.name), ("stem", pure.stem)):
                keys[kind].setdefault(key, []).append(entry)
        matched, missing = {}, []
        for photo in photos:
            pure = PurePosixPath(photo)
            for kind, key in (("name", photo), ("file", pure.name), ("stem", pure.stem)):
                entries = keys[kind].get(key, [])
                if len(entries) > 1:
                    raise CaptureError(f"{self.path}: photo {photo!r} matches {len(entries)} entries "
                                       f"({', '.join(map(repr, entries[:3]))}); rename them apart")
                if entries:
                    matched[photo] = entries[0]
                    break
            else:
                missing.append(photo)
        return matched, missing

    def prior(self, photos: list[str]) -> tuple[SparseModel, list[str]]:
        """The photos the file covers as a SparseModel in the photos' names (poses: the file's, or the
        identity where it has none), and the photos it does not cover."""
        matched, missing = self.match(photos)
        if not matched:
            listed = ", ".join(list(self.images)[:3]) or "none"
            raise CaptureError(f"{self.path}: names none of the photos ({', '.join(photos[:3])}, ...); "
                               f"it lists {listed}{', ...' if len(self.images) > 3 else ''}")
        images = []
        for image_id, photo in enumerate(sorted(matched), start=1):
            camera_id, pose = ((self.shared_camera, None) if self.shared_camera is not None
                               else self.images[matched[photo]])
            images.append((image_id, photo, camera_id, pose or Pose.identity()))
        used = {cid for _, _, cid, _ in images}
        return SparseModel({cid: c for cid, c in self.cameras.items() if cid in used}, images, Points3D()), missing

    def model(self, photos: list[str] = ()) -> SparseModel:
        """Every image of the file with its pose (a calibration with poses), under the name of the photo
        among `photos` it matches (see match), else its own: the truth for an estimate of `photos`,
        the images it left out included."""
        if not self.has_poses:
            raise CaptureError(f"{self.path}: intrinsics only, no poses")
        renamed = {entry: photo for photo, entry in self.match(list(photos))[0].items()}
        images = [(i, renamed.get(name, name), cid, pose)
                  for i, (name, (cid, pose)) in enumerate(sorted(self.images.items()), start=1)]
        return SparseModel(dict(self.cameras), images, Points3D())

    def describe(self) -> dict:
        """What the reports say about it."""
        return {"path": str(self.path), "format": self.format, "cameras": len(self.cameras),
                "images": len(self.images), "poses": self.has_poses,
                "intrinsics_only": self.shared_camera is not None, "orthonormalized": self.orthonormalized}


def summarize(described: dict) -> str:
    """One line on a calibration (`Calibration.describe()`), for the reports and the console."""
    what = "intrinsics only" if described["intrinsics_only"] else (
        f"{described['images']} images, {described['cameras']} camera(s)" + (", poses" if described["poses"] else ""))
    fixes = described["orthonormalized"]
    projected = (f"; {fixes['rotations']} rotation(s) projected onto the nearest rotation (|R R^T - I| up to "
                 f"{fixes['max_deviation']:.2e})" if fixes["rotations"] else "")
    return f"{described['format']} `{described['path']}`: {what}{projected}"


def read_calibration(path, images_dir=None) -> Calibration:
    """The calibration in `path` (see the module docstring for the formats). Formats that do not state
    the image size (a `*_par.txt`, a transforms.json frame without `w`/`h`) take it from the image headers in `images_dir` (default: the file's folder)."""
    path = Path(path)
    if not path.exists():
        raise CaptureError(f"{path}: calibration not found")
    sizes = _ImageSizes(Path(images_dir) if images_dir is not None else (path if path.is_dir() else path.parent))
    if path.is_dir():
        return _read_colmap_folder(path)
    name = path.name.lower()
    if name in ("cameras.txt", "cameras.bin"):
        return _intrinsics_only(path, _read_colmap_cameras(path), "colmap-" + ("text" if name.endswith("txt") else "binary"))
    if name.endswith("_par.txt"):
        return _read_middlebury(path, sizes)
    if name.endswith(".json"):
        return _read_transforms(path, sizes)
    if name.endswith((".yml", ".yaml", ".xml")):
        return _read_opencv(path)
    raise CaptureError(f"{path}: not a calibration this tool reads (a COLMAP model folder or cameras.txt/.bin, "
                       "a Middlebury *_par.txt, a transforms.json, an OpenCV .yml/.xml)")


class _ImageSizes:
    """(width, height) of a photo named in a calibration file, from its header in the photos' folder
    (by the name as written, else by its file name)."""

    def __init__(self, folder: Path):
        self.folder = folder

    def __call__(self, name: str, where: str) -> tuple[int, int]:
        base = PurePosixPath(name.replace("\\", "/")).name
        # transforms.json's file_path often has no extension: try the photo suffixes after it
        for candidate in (name, base, *(base + suffix for suffix in _PHOTO_SUFFIXES if "." not in base)):
            try:
                path = contained(self.folder, candidate, where)
            except CaptureError:
                continue
            if path.is_file():
                return image_size(path)
        raise CaptureError(f"{where}: the image size is not in the file and {self.folder / name} is not there to "
                           "read it from")


def _checked_rotation(R: np.ndarray, where: str, counts: dict) -> np.ndarray:
    """R, or its nearest rotation if it is off by at most ORTHONORMAL_TOLERANCE (counted in `counts`);
    otherwise an error naming `where`."""
    if not np.all(np.isfinite(R)):
        raise CaptureError(f"{where}: the rotation has non-finite entries")
    rotation, deviation = nearest_rotation(R)
    if deviation > ORTHONORMAL_TOLERANCE or np.linalg.det(R) <= 0:
        raise CaptureError(f"{where}: the rotation is not a rotation (|R R^T - I| = {deviation:.2e}, det "
                           f"{np.linalg.det(R):.3f}; up to {ORTHONORMAL_TOLERANCE:g} is taken as rounding)")
    if deviation > _FLOAT64_ROUNDING:
        counts["rotations"] += 1
        counts["max_deviation"] = max(counts["max_deviation"], deviation)
    return rotation


def _intrinsics_only(path: Path, cameras: dict[int, Camera], fmt: str) -> Calibration:
    if len(cameras) != 1:
        raise CaptureError(f"{path}: {len(cameras)} cameras and no images file to say which photo has which; "
                           "intrinsics only must be one camera")
    return Calibration(path, fmt, cameras, shared_camera=next(iter(cameras)))


# --- COLMAP ---

def _read_colmap_folder(folder: Path) -> Calibration:
    for candidate in (folder, folder / "sparse", folder / "sparse" / "0"):
        text, binary = candidate / "cameras.txt", candidate / "cameras.bin"
        if text.is_file() or binary.is_file():
            break
    else:
        raise CaptureError(f"{folder}: no COLMAP model here (cameras.txt or cameras.bin, also looked in sparse/ "
                           "and sparse/0)")
    if text.is_file():
        cameras = read_cameras_txt(text)
        if not (candidate / "images.txt").is_file():
            return _intrinsics_only(text, cameras, "colmap-text")
        images = {name: (cid, pose) for _, name, cid, pose in read_images_txt(candidate / "images.txt", cameras)}
        return Calibration(candidate, "colmap-text", cameras, images)
    cameras = _read_colmap_cameras(binary)
    if not (candidate / "images.bin").is_file():
        return _intrinsics_only(binary, cameras, "colmap-binary")
    return Calibration(candidate, "colmap-binary", cameras, _read_images_bin(candidate / "images.bin", cameras))


def _read_colmap_cameras(path: Path) -> dict[int, Camera]:
    return read_cameras_txt(path) if path.suffix == ".txt" else _read_cameras_bin(path)


class _Binary:
    """A little-endian reader of a COLMAP binary file whose errors name the file and the offset."""

    def __init__(self, path: Path):
        self.path, self.data, self.offset = path, path.read_bytes(), 0

    def read(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.offset + size > len(self.data):
            raise CaptureError(f"{self.path}: truncated at byte {self.offset} (expected {size} more bytes)")
        values = struct.unpack_from("<" + fmt, self.data, self.offset)
        self.offset += size
        return values

    def count(self, what: str) -> int:
        (n,) = self.read("Q")
        if n > _MAX_BINARY_COUNT:
            raise CaptureError(f"{self.path}: byte {self.offset - 8}: {n} {what} is not a plausible count")
        return n

    def name(self) -> str:
        end = self.data.find(b"\0", self.offset)
        if end < 0:
            raise CaptureError(f"{self.path}: truncated in an image name at byte {self.offset}")
        raw, self.offset = self.data[self.offset:end], end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise CaptureError(f"{self.path}: byte {self.offset}: an image name that is not UTF-8") from None


def _read_cameras_bin(path: Path) -> dict[int, Camera]:
    reader, cameras = _Binary(path), {}
    for _ in range(reader.count("cameras")):
        at = reader.offset
        camera_id, model_id, width, height = reader.read("iiQQ")
        model = _COLMAP_MODEL_IDS.get(model_id)
        if model is None:
            raise CaptureError(f"{path}: byte {at}: camera {camera_id} has COLMAP model id {model_id}, not one of "
                               f"{', '.join(f'{k} ({v})' for k, v in _COLMAP_MODEL_IDS.items())}")
        params = reader.read("d" * len(CAMERA_MODELS[model]))
        try:
            cameras[camera_id] = Camera(model, width, height, np.array(params))
        except ValueError as e:
            raise CaptureError(f"{path}: byte {at}: camera {camera_id}: {e}") from None
    return cameras


def _read_images_bin(path: Path, cameras: dict[int, Camera]) -> dict[str, tuple[int, Pose]]:
    reader, images = _Binary(path), {}
    for _ in range(reader.count("images")):
        at = reader.offset
        image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = reader.read("I7dI")
        name = reader.name()
        keypoints = reader.count("keypoints")  # (x, y, point3D id) each: not needed here
        reader.offset += 24 * keypoints
        if camera_id not in cameras:
            raise CaptureError(f"{path}: byte {at}: image {name!r} has camera {camera_id}, not in cameras.bin")
        if name in images:
            raise CaptureError(f"{path}: byte {at}: image {name!r} twice")
        try:
            images[name] = (camera_id, Pose.from_quaternion([qw, qx, qy, qz], [tx, ty, tz]))
        except ValueError as e:
            raise CaptureError(f"{path}: byte {at}: image {name!r}: {e}") from None
    if reader.offset > len(reader.data):
        raise CaptureError(f"{path}: truncated in the keypoints of its last image")
    return images


# --- Middlebury ---

def _read_middlebury(path: Path, sizes: _ImageSizes) -> Calibration:
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise CaptureError(f"{path}: not a text file") from None
    cameras, images, counts = {}, {}, {"rotations": 0, "max_deviation": 0.0}
    for number, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens or (number == 1 and len(tokens) == 1):  # the first line is the count
            continue
        where = f"{path}:{number}"
        if len(tokens) != 22:
            raise CaptureError(f"{where}: expected a name and 21 numbers (K, R, t), got {len(tokens)} fields")
        try:
            values = np.array([float(x) for x in tokens[1:]])
        except ValueError:
            raise CaptureError(f"{where}: a K, R or t field of {tokens[0]} is not a number") from None
        if not np.all(np.isfinite(values)):
            raise CaptureError(f"{where}: a K, R or t field of {tokens[0]} is not finite")
        K, R, t = values[:9].reshape(3, 3), values[9:18].reshape(3, 3), values[18:]
        if abs(K[0, 1]) > 1e-9 * K[0, 0] or np.abs(K[2] - [0, 0, 1]).max() > 1e-12 or K[1, 0] != 0:
            raise CaptureError(f"{where}: K of {tokens[0]} has skew or is not normalized (k31 k32 k33 = 0 0 1)")
        if tokens[0] in images:
            raise CaptureError(f"{where}: {tokens[0]} appears twice")
        width, height = sizes(tokens[0], where)
        try:
            camera = Camera.pinhole(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
        except ValueError as e:
            raise CaptureError(f"{where}: {e}") from None
        cameras[len(cameras) + 1] = camera
        images[tokens[0]] = (len(cameras), Pose(_checked_rotation(R, f"{where}: R of {tokens[0]}", counts), t))
    if not images:
        raise CaptureError(f"{path}: no cameras")
    return Calibration(path, "middlebury", cameras, images, orthonormalized=counts)


# --- nerfstudio / instant-ngp ---

_INTRINSIC_KEYS = ("camera_model", "fl_x", "fl_y", "camera_angle_x", "camera_angle_y", "cx", "cy", "w", "h",
                   "k1", "k2", "k3", "k4", "p1", "p2")


def _read_transforms(path: Path, sizes: _ImageSizes) -> Calibration:
    data = read_json(path)
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: expected a JSON object with intrinsics and 'frames'")
    text = path.read_text()
    frames = data.get("frames")
    if frames is None:
        camera = _transforms_camera(data, {}, path, "the file's intrinsics", None, sizes)
        return Calibration(path, "transforms-json", {1: camera}, shared_camera=1)
    if not isinstance(frames, list) or not frames:
        raise CaptureError(f"{path}: field 'frames' must be a non-empty list")
    cameras, images, counts, ids = {}, {}, {"rotations": 0, "max_deviation": 0.0}, {}
    for index, frame in enumerate(frames):
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            raise CaptureError(f"{path}: frames[{index}] has no 'file_path' string")
        name = frame["file_path"]
        where = f"{path}:{_line_of(text, name)}: frames[{index}] ({name})"
        camera = _transforms_camera(data, frame, path, where, name, sizes)
        key = (camera.model, camera.size, camera.params.tobytes())
        if key not in ids:
            ids[key] = len(ids) + 1
            cameras[ids[key]] = camera
        matrix = frame.get("transform_matrix")
        try:
            M = np.array(matrix, dtype=np.float64)
        except (TypeError, ValueError):
            M = np.zeros(0)
        if M.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(M)):
            raise CaptureError(f"{where}: 'transform_matrix' must be a finite 4x4 (or 3x4) camera-to-world matrix")
        if M.shape == (4, 4) and np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise CaptureError(f"{where}: 'transform_matrix' last row must be 0 0 0 1")
        world_from_cam = _checked_rotation(M[:3, :3], f"{where}: transform_matrix", counts) @ _GL_TO_CV
        if name in images:
            raise CaptureError(f"{where}: the same file_path twice")
        R = world_from_cam.T
        images[name] = (ids[key], Pose(R, -R @ M[:3, 3]))
    return Calibration(path, "transforms-json", cameras, images, orthonormalized=counts)


def _transforms_camera(data: dict, frame: dict, path: Path, where: str, name: str | None,
                       sizes: _ImageSizes) -> Camera:
    """A frame's camera: its own intrinsics where it has them, the file's otherwise."""
    values = {k: frame.get(k, data.get(k)) for k in _INTRINSIC_KEYS}
    model = values["camera_model"] or "OPENCV"
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise CaptureError(f"{where}: camera_model {model!r} is not supported (OPENCV, PINHOLE, SIMPLE_PINHOLE; "
                           "fisheye and equirectangular photos must be undistorted first)")
    for key, value in values.items():
        if key != "camera_model" and value is not None and (isinstance(value, bool) or not (
                isinstance(value, (int, float)) and math.isfinite(value))):
            raise CaptureError(f"{where}: field {key!r} = {value!r} is not a finite number")
    for key in ("camera_angle_x", "camera_angle_y", "fl_x", "fl_y", "w", "h"):
        if values[key] is not None and not (0 < values[key] < (math.pi if key.startswith("camera_angle") else math.inf)):
            raise CaptureError(f"{where}: field {key!r} = {values[key]!r} is out of range"
                               + (" (an angle in radians, between 0 and pi)" if key.startswith("camera_angle") else
                                  " (must be positive)"))
    if values["w"] is not None and values["h"] is not None:
        width, height = int(values["w"]), int(values["h"])
    elif name is not None:
        width, height = sizes(name, where)
    else:
        raise CaptureError(f"{path}: intrinsics without frames need 'w' and 'h'")
    fx = values["fl_x"]
    if fx is None and values["camera_angle_x"] is not None:
        fx = 0.5 * width / math.tan(0.5 * values["camera_angle_x"])
    if fx is None:
        raise CaptureError(f"{where}: no focal length ('fl_x' or 'camera_angle_x')")
    fy = values["fl_y"]
    if fy is None:
        fy = 0.5 * height / math.tan(0.5 * values["camera_angle_y"]) if values["camera_angle_y"] is not None else fx
    cx = values["cx"] if values["cx"] is not None else width / 2
    cy = values["cy"] if values["cy"] is not None else height / 2
    k = {key: float(values[key] or 0.0) for key in ("k1", "k2", "k3", "k4", "p1", "p2")}
    if k["k4"]:
        raise CaptureError(f"{where}: k4 is a fisheye coefficient; fisheye photos must be undistorted first")
    try:
        if k["k3"]:
            return Camera("FULL_OPENCV", width, height, np.array([fx, fy, cx, cy, k["k1"], k["k2"], k["p1"], k["p2"],
                                                                   k["k3"], 0.0, 0.0, 0.0]))
        if any(k.values()):
            return Camera("OPENCV", width, height, np.array([fx, fy, cx, cy, k["k1"], k["k2"], k["p1"], k["p2"]]))
        return Camera.pinhole(fx, fy, cx, cy, width, height)
    except ValueError as e:
        raise CaptureError(f"{where}: {e}") from None


def _line_of(text: str, needle: str) -> int:
    """The line of the first occurrence of the JSON string `needle` in `text` (1 if not found)."""
    at = text.find(json.dumps(needle))
    return text.count("\n", 0, at) + 1 if at >= 0 else 1


# --- OpenCV FileStorage ---

def _read_opencv(path: Path) -> Calibration:
    import cv2

    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:  # a malformed file: SystemError from the binding, not cv2.error
        raise CaptureError(f"{path}: not an OpenCV FileStorage file ({getattr(e, 'err', e)})") from None
    if not storage.isOpened():
        raise CaptureError(f"{path}: not an OpenCV FileStorage file")
    try:
        def node(*names):
            for n in names:
                value = storage.getNode(n)
                if not value.empty():
                    return value
            return None

        matrix = node("camera_matrix", "cameraMatrix", "K")
        if matrix is None or matrix.mat() is None or matrix.mat().shape != (3, 3):
            raise CaptureError(f"{path}: no 3x3 'camera_matrix' (or 'cameraMatrix', 'K')")
        K = matrix.mat().astype(np.float64)
        dist = node("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")
        d = np.zeros(8) if dist is None or dist.mat() is None else dist.mat().astype(np.float64).ravel()
        width, height = (node("image_width", "width"), node("image_height", "height"))
        size = (int(width.real()), int(height.real())) if width is not None and height is not None else None
    finally:
        storage.release()
    if size is None:
        raise CaptureError(f"{path}: no 'image_width' and 'image_height' (the size the intrinsics are for)")
    if abs(K[0, 1]) > 1e-9 * K[0, 0] or np.abs(K[2] - [0, 0, 1]).max() > 1e-12:
        raise CaptureError(f"{path}: camera_matrix has skew or a last row other than 0 0 1")
    if len(d) not in (4, 5, 8, 12, 14) or np.any(d[8:]):
        raise CaptureError(f"{path}: distortion_coefficients must be 4, 5 or 8 numbers (k1 k2 p1 p2 [k3 [k4 k5 k6]]); "
                           "thin-prism and tilt terms are not supported")
    d = np.concatenate([d, np.zeros(8 - min(len(d), 8))])[:8]
    # OpenCV puts the first pixel's centre at (0, 0); this project (COLMAP) at (0.5, 0.5)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    try:
        if np.any(d[4:]):
            camera = Camera("FULL_OPENCV", *size, np.array([fx, fy, cx, cy, d[0], d[1], d[2], d[3], *d[4:8]]))
        elif np.any(d[:4]):
            camera = Camera("OPENCV", *size, np.array([fx, fy, cx, cy, *d[:4]]))
        else:
            camera = Camera.pinhole(fx, fy, cx, cy, *size)
    except ValueError as e:
        raise CaptureError(f"{path}: {e}") from None
    return Calibration(path, "opencv", {1: camera}, shared_camera=1)
