"""The shared data model: View (image + camera + pose + optional depth/normals/mask)
and Capture (ordered views + sparse points + metadata), with capture-folder I/O.

Folder layout (docs/ARCHITECTURE.md): images/<name>, sparse/{cameras,images,points3D}.txt,
depth/<stem>.npy (float32 z, 0 invalid), normals/<stem>.npy (float32 world, unit),
masks/<stem>.png (0/255), gt/ (ground truth), capture.json (metadata).
<stem> is the image name without its extension (sub-folders kept).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from .camera import Camera
from .colmap import Points3D, SparseModel, read_model, to_pycolmap, write_model
from .files import (CaptureError, check_npy, contained, image_size, read_image, read_json, read_npy, write_bytes,
                    write_image, write_json, write_npy)
from .pose import Pose

ARRAY_KINDS = ("depth", "normals", "mask")
_FOLDERS = {"depth": ("depth", ".npy"), "normals": ("normals", ".npy"), "mask": ("masks", ".png")}
METADATA_FILE = "capture.json"


def artifact_path(root, kind: str, name: str) -> Path:
    """Where a view's image / depth / normals / mask lives in a capture folder; the image name (read
    from a model) must stay inside it (capture.files.contained)."""
    if kind == "image":
        return contained(Path(root) / "images", name, f"image name in {root}")
    folder, ext = _FOLDERS[kind]
    return contained(Path(root) / folder, str(PurePosixPath(name).with_suffix("")) + ext, f"image name in {root}")


class _Loaded:
    """A view's array of the kind named like the attribute: given, or read from its file on first use
    (read-only: a view's arrays are replaced by making another view)."""

    def __init__(self, doc: str):
        self.__doc__ = doc

    def __set_name__(self, owner, name: str):
        self.kind = name

    def __get__(self, view, owner=None):
        return self if view is None else view._load(self.kind)

    def __set__(self, view, value):
        raise AttributeError(f"a View's {self.kind} is read-only")


class View:
    """One calibrated image. Arrays given here win; otherwise they load lazily from `root`."""

    def __init__(self, name: str, camera: Camera, pose: Pose, *, image=None, depth=None,
                 normals=None, mask=None, root: Path | None = None):
        self.name, self.camera, self.pose, self.root = name, camera, pose, root
        self._arrays = {"image": image, "depth": depth, "normals": normals, "mask": mask}

    def __repr__(self) -> str:
        return f"View({self.name!r}, {self.camera.model} {self.camera.width}x{self.camera.height})"

    def path(self, kind: str) -> Path | None:
        return artifact_path(self.root, kind, self.name) if self.root is not None else None

    def has(self, kind: str) -> bool:
        return self._arrays[kind] is not None or (self.root is not None and self.path(kind).exists())

    def _load(self, kind: str):
        if self._arrays[kind] is None and self.root is not None and self.path(kind).exists():
            h, w = self.camera.height, self.camera.width
            p = self.path(kind)
            if kind == "image":
                arr = read_image(p)
            elif kind == "depth":
                arr = read_npy(p, (h, w))
            elif kind == "normals":
                arr = read_npy(p, (h, w, 3))
            else:
                arr = read_image(p)
                if arr.ndim == 3:
                    arr = arr[..., 0]
                arr = arr > 127
            if arr.shape[:2] != (h, w):
                raise CaptureError(f"{p}: size {arr.shape[1]}x{arr.shape[0]}, camera is {w}x{h}")
            self._arrays[kind] = arr
        return self._arrays[kind]

    image = _Loaded("(H, W, 3) uint8 RGB.")
    depth = _Loaded("(H, W) float32 camera z, 0 = invalid.")
    normals = _Loaded("(H, W, 3) float32 world-space unit normals, 0-vector = invalid.")
    mask = _Loaded("(H, W) bool object mask.")


@dataclass
class Capture:
    views: list[View]
    points: Points3D = field(default_factory=Points3D)
    metadata: dict = field(default_factory=dict)
    root: Path | None = None

    def __post_init__(self):
        names = [v.name for v in self.views]
        if len(set(names)) != len(names):
            raise CaptureError("capture has duplicate image names")
        stems = [str(PurePosixPath(n).with_suffix("")) for n in names]
        if len(set(stems)) != len(stems):
            raise CaptureError("capture has image names that differ only by extension; "
                               "their depth/normals/mask files would collide")
        self._by_name = {v.name: v for v in self.views}

    def __len__(self) -> int:
        return len(self.views)

    def __iter__(self):
        return iter(self.views)

    def __getitem__(self, key: str | int) -> View:
        if isinstance(key, int):
            return self.views[key]
        try:
            return self._by_name[key]
        except KeyError:
            raise KeyError(f"no view named {key!r} in the capture") from None

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]

    def sparse_model(self) -> SparseModel:
        """COLMAP-keyed model; views with identical cameras share one camera id."""
        camera_ids: dict[tuple, int] = {}
        cameras, images = {}, []
        for image_id, view in enumerate(self.views, start=1):
            c = view.camera
            key = (c.model, c.width, c.height, c.params.tobytes())
            if key not in camera_ids:
                camera_ids[key] = len(camera_ids) + 1
                cameras[camera_ids[key]] = c
            images.append((image_id, view.name, camera_ids[key], view.pose))
        return SparseModel(cameras, images, self.points)

    def to_pycolmap(self):
        return to_pycolmap(self.sparse_model())

    @classmethod
    def from_sparse(cls, model: SparseModel, root: Path | None = None, metadata: dict | None = None) -> "Capture":
        views = [View(name, model.cameras[cid], pose, root=root) for _, name, cid, pose in model.images]
        return cls(views, model.points, dict(metadata or {}), root)


def read_capture(root) -> Capture:
    """Read and validate a capture folder. Arrays load lazily; file headers are checked now."""
    root = Path(root)
    if not root.is_dir():
        raise CaptureError(f"{root}: capture folder not found")
    if not (root / "sparse").is_dir():
        raise CaptureError(f"{root / 'sparse'}: missing COLMAP model folder (cameras.txt, images.txt)")
    model = read_model(root / "sparse")
    if not model.images:
        raise CaptureError(f"{root / 'sparse' / 'images.txt'}: no images")
    meta_path = root / METADATA_FILE
    metadata = read_json(meta_path) if meta_path.exists() else {}
    capture = Capture.from_sparse(model, root, metadata)
    for view in capture:
        w, h = view.camera.size
        size = image_size(view.path("image"))
        if size != (w, h):
            raise CaptureError(f"{view.path('image')}: size {size[0]}x{size[1]}, but its camera in "
                               f"sparse/cameras.txt is {w}x{h}")
        if view.has("depth"):
            check_npy(view.path("depth"), (h, w))
        if view.has("normals"):
            check_npy(view.path("normals"), (h, w, 3))
        if view.has("mask") and image_size(view.path("mask")) != (w, h):
            raise CaptureError(f"{view.path('mask')}: size differs from the image's {w}x{h}")
    return capture


def write_capture(capture: Capture, root, kinds=("image",) + ARRAY_KINDS) -> Path:
    """Write a capture folder (each file atomically). Images not in memory are copied from their folder."""
    root = Path(root)
    for view in capture:
        h, w = view.camera.height, view.camera.width
        for kind in kinds:
            if not view.has(kind):
                continue
            dst = artifact_path(root, kind, view.name)
            src = view.path(kind)
            if view._arrays[kind] is None and src is not None:
                if src.resolve() != dst.resolve():
                    write_bytes(dst, src.read_bytes())
                continue
            arr = view._arrays[kind]
            expected = {"image": (h, w), "depth": (h, w), "normals": (h, w, 3), "mask": (h, w)}[kind]
            if arr.shape[:len(expected)] != expected:
                raise CaptureError(f"view {view.name!r}: {kind} has shape {arr.shape}, expected {expected}")
            if kind == "image" or kind == "mask":
                write_image(dst, arr)
            else:
                arr = np.asarray(arr, dtype=np.float32)
                if not np.all(np.isfinite(arr)):
                    raise CaptureError(f"view {view.name!r}: {kind} has NaN/inf (invalid pixels must be 0)")
                write_npy(dst, arr)
    write_model(root / "sparse", capture.sparse_model())
    if capture.metadata:
        write_json(root / METADATA_FILE, capture.metadata)
    return root
