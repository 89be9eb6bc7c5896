"""Atomic file writes and validated reads: a crash never leaves a half-written output,
and a bad file is reported by path."""
from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path, PurePosixPath, PureWindowsPath

import cv2
import numpy as np


class CaptureError(ValueError):
    """Invalid input data; the message names the file (and field) at fault."""


MAX_IMAGE_PIXELS = 1 << 28  # 268 Mpx, past any camera's photo: a larger header is a decompression bomb


def contained(root: str | os.PathLike, name: str, what: str) -> Path:
    """root / name, for a `name` read from a file (an image name in a model, a file in a manifest):
    a relative POSIX path that stays inside `root`, through symbolic links too, and would on Windows
    too (no drive, no backslash); anything else is a CaptureError naming `what`, before any file is
    opened or written. A ':' elsewhere is a legal name ("12:30:01.jpg")."""
    name = str(name)
    pure = PurePosixPath(name)
    if not pure.parts or pure.is_absolute() or "\\" in name or ".." in pure.parts or \
            PureWindowsPath(name).drive or "\0" in name:  # no parts: "" or ".", the folder itself
        raise CaptureError(f"{what}: {name!r} is not a relative path inside {root}")
    path = Path(root) / pure
    base = Path(root).resolve()
    if not path.resolve().is_relative_to(base):
        raise CaptureError(f"{what}: {name!r} leads outside {root} (through a symbolic link)")
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_path(path: str | os.PathLike):
    """Context manager: a temporary path next to `path` to write, renamed onto `path` on success
    with the mode a plain open() would give (mkstemp's files are 0600), removed on failure."""
    from contextlib import contextmanager

    @contextmanager
    def managed():
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + target.suffix, dir=target.parent)
        os.close(fd)
        try:
            yield Path(tmp)
            os.chmod(tmp, 0o666 & ~_umask())
            fsync(tmp)  # on disk before it takes the name: a power cut never leaves a named, empty file
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    return managed()


def fsync(path) -> None:
    """`path`'s data on disk (before a rename gives it the name a resume trusts)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_TEMPORARY = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp")  # atomic_path's names: .<target>.<mkstemp's 8>.tmp<suffix>


def remove_stale_temporaries(folder) -> int:
    """Delete what atomic_path left under `folder` when its process was killed mid-write; only safe
    under folder_lock (no other writer). Returns how many."""
    stale = [p for p in Path(folder).rglob(".*") if p.is_file() and _TEMPORARY.match(p.name)]
    for path in stale:
        path.unlink(missing_ok=True)
    return len(stale)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` atomically (temp file in the same folder, then rename)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def write_json(path, obj) -> Path:
    return write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_npy(path, array: np.ndarray) -> Path:
    import io

    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return write_bytes(path, buf.getvalue())


def write_image(path, image: np.ndarray) -> Path:
    """RGB(A) or single-channel uint8/uint16 image, encoded by the path's extension (atomic).

    PNG and WebP are lossless; JPEG is written at quality 95.
    """
    path = Path(path)
    img = np.asarray(image)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if path.suffix.lower() == ".webp" and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] in (3, 4):
        return write_bytes(path, _lossless_webp(img))
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR if img.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    ext = path.suffix.lower() or ".png"
    params = {".jpg": [cv2.IMWRITE_JPEG_QUALITY, 95], ".jpeg": [cv2.IMWRITE_JPEG_QUALITY, 95],
              ".webp": [cv2.IMWRITE_WEBP_QUALITY, 101]}.get(ext, [])  # WebP past 100: lossless (grey)
    try:
        ok, data = cv2.imencode(ext, img, params)
    except cv2.error:
        ok = False
    if not ok:
        raise CaptureError(f"{path}: could not encode {ext} from array {img.shape} {img.dtype}")
    return write_bytes(path, data.tobytes())


def _lossless_webp(rgb: np.ndarray) -> bytes:
    """Lossless WebP at libwebp's effort 1: the 15 colour views of a temple bundle (640x480) in 0.26x the
    time OpenCV's encoder took (3.5 s, a bake's and each leave-one-out fold's), 4 % larger."""
    import io

    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(out, format="WEBP", lossless=True, method=1, quality=0, exact=True)
    return out.getvalue()


def read_json(path) -> dict:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CaptureError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise CaptureError(f"{path}: nested too deeply to be a photoimpostor file") from None


def read_image(path, keep_16bit: bool = False) -> np.ndarray:
    """PNG/JPEG/... -> RGB uint8 (H, W, 3), or (H, W) for single-channel files; 16-bit files are
    scaled to 8 bits unless `keep_16bit` (codes, e.g. depth). The header is checked against
    MAX_IMAGE_PIXELS before anything is decoded."""
    path = Path(path)
    image_size(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{path}: unreadable or corrupt image")
    if img.dtype == np.uint16 and not keep_16bit:  # in integers: a float64 copy of a large 16-bit image is 4x its size
        img = ((img.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    elif img.dtype not in (np.uint8, np.uint16):
        raise CaptureError(f"{path}: {img.dtype} pixels; 8- or 16-bit images only")
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    return img


def pil_image():
    """PIL's Image module with its own bomb check set to MAX_IMAGE_PIXELS (it warns past it and
    raises past twice it): every PIL reader of the project opens images through this."""
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = MAX_IMAGE_PIXELS
    return Image


def image_size(path) -> tuple[int, int]:
    """(width, height) from the file header only; more than MAX_IMAGE_PIXELS is an error."""
    from PIL import UnidentifiedImageError

    Image = pil_image()
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: image file not found")
    try:
        with Image.open(path) as im:
            width, height = im.size
    except Image.DecompressionBombError as e:
        raise CaptureError(f"{path}: too many pixels ({e})") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise CaptureError(f"{path}: unreadable or corrupt image ({e})") from None
    if width * height > MAX_IMAGE_PIXELS:
        raise CaptureError(f"{path}: {width}x{height} pixels, more than the {MAX_IMAGE_PIXELS} allowed")
    return width, height


def check_npy(path, shape: tuple[int, ...], dtype=np.float32) -> None:
    """Validate a .npy file's header (shape, dtype) without reading its data."""
    path = Path(path)
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise CaptureError(f"{path}: file not found") from None
    except (ValueError, OSError) as e:
        raise CaptureError(f"{path}: not a valid .npy file ({e})") from None
    if arr.shape != tuple(shape):
        raise CaptureError(f"{path}: shape {arr.shape}, expected {tuple(shape)}")
    if arr.dtype != np.dtype(dtype):
        raise CaptureError(f"{path}: dtype {arr.dtype}, expected {np.dtype(dtype)}")


def read_npy(path, shape: tuple[int, ...], dtype=np.float32) -> np.ndarray:
    check_npy(path, shape, dtype)
    arr = np.load(path, allow_pickle=False)
    if not np.all(np.isfinite(arr)):
        raise CaptureError(f"{path}: contains NaN or infinite values (invalid pixels must be 0)")
    return arr


_HELD_LOCKS: dict[Path, list] = {}  # folder -> [open lock file, depth]: nested entries in one process share it


def folder_lock(folder, what: str = "photoimpostor"):
    """Context manager: `folder`/.lock held exclusively (flock, released by the kernel when the
    process ends, however it ends), or a CaptureError naming the folder and the process that holds
    it. Re-entrant within a process (run holds OUT while reconstruct, inside it, asks again). A folder
    the lock made and nothing else wrote to is removed with it (input refused before any work)."""
    import fcntl
    from contextlib import contextmanager

    @contextmanager
    def held():
        key = Path(folder).resolve()
        made = not key.exists()
        if key in _HELD_LOCKS:
            _HELD_LOCKS[key][1] += 1
        else:
            key.mkdir(parents=True, exist_ok=True)
            handle = open(key / ".lock", "a+")
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.seek(0)
                holder = handle.read().strip() or "another process"
                handle.close()
                raise CaptureError(f"{folder}: in use by {holder}; wait for it to finish, or give another output "
                                   "folder") from None
            handle.seek(0)
            handle.truncate()
            handle.write(f"{what} (pid {os.getpid()})\n")
            handle.flush()
            _HELD_LOCKS[key] = [handle, 1]
        try:
            yield
        finally:
            _HELD_LOCKS[key][1] -= 1
            if not _HELD_LOCKS[key][1]:
                handle = _HELD_LOCKS.pop(key)[0]
                if made and [p.name for p in key.iterdir()] == [".lock"]:  # refused before any work: no folder left
                    (key / ".lock").unlink()
                    key.rmdir()
                handle.close()  # the flock goes with the file description

    return held()
