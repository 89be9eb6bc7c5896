"""Photos as cameras give them -> SfM input: every image upright (EXIF orientation applied), at a working
resolution, with a focal length prior per camera from EXIF, and unreadable files set aside with the
reason. Originals are never modified: the working images are written (atomically) to a folder of their
own, under the same names, and SfM and every stage after it read them there.

Why 1600 px: COLMAP's defaults run SIFT on the 2x-upsampled image (6400 px across for a 4032x3024
photo). On the 23 monstree photos (2 busy cores) that took 817 s; at 1600 px with first octave 0
(sfm.sift_settings) 45 s, and all 23 registered with both. Per photo, at first octave 0: 1000 px
0.5 s but 3300 features, 1600 px 1.2 s and the 8192 that SfM keeps, 2400 px 3.2 s for no more.
"""
from __future__ import annotations

import io
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from capture import CaptureError
from capture.colmap import check_image_name
from capture.files import MAX_IMAGE_PIXELS, contained, pil_image, write_bytes, write_image

DEFAULT_MAX_SIZE = 1600          # longest side of a working image, in pixels
# features kept this far beyond the object's edge on a backdrop: the outline's corners are features too
# (dinoSparseRing at DoG threshold 0.001 with these masks: every pair of ring neighbours verified >= 49 inliers)
BACKDROP_FEATURE_MARGIN_PX = 7
FALLBACK_FOCAL_FACTOR = 1.2      # focal = 1.2 x longest side without EXIF: COLMAP's default_focal_length_factor
FILM_WIDTH_MM = 36.0             # a 35 mm film frame is 36 mm wide: FocalLengthIn35mmFilm's reference
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}   # EXIF FocalPlaneResolutionUnit: inch, cm, mm, um
_ORIENTATION, _MAKE, _MODEL = 0x0112, 0x010F, 0x0110   # EXIF tags of the main image directory


@dataclass
class CameraGroup:
    """Images taken by one device at one focal length, at one working size: one camera for SfM."""

    make: str | None
    model: str | None
    width: int                   # working size
    height: int
    focal_px: float              # prior focal length at the working size
    focal_source: str            # "exif" or "fallback" (FALLBACK_FOCAL_FACTOR x longest side)
    names: list[str] = field(default_factory=list)

    @property
    def label(self) -> str:
        device = " ".join(p for p in (self.make, self.model) if p) or "no EXIF camera"
        return f"{device}, {self.width}x{self.height}"


@dataclass
class WorkingImages:
    """What `ingest` prepared: `names` (readable and not screened out, in input order) in `images_dir`,
    their masks in `masks_dir` when the capture has masks, the scale working / original per image, the
    camera groups, the files skipped (unreadable) and the photos screened out (blurry, badly exposed,
    near-duplicates: reconstruct.screen), each {"name", "reason"}."""

    images_dir: Path
    masks_dir: Path | None
    names: list[str]
    scale: dict[str, float]
    groups: list[CameraGroup]
    skipped: list[dict[str, str]]
    screened: list[dict[str, str]] = field(default_factory=list)
    screening_s: float = 0.0     # what screening cost (figures of every photo, then the decisions)
    backdrop_masks_dir: Path | None = None  # feature masks off each photo's uniform backdrop, for photos
    backdrop_masked: list[str] = field(default_factory=list)  # without masks of their own: those that have one


def ingest(source_dir, names: list[str], out_dir, max_size: int = DEFAULT_MAX_SIZE, strict: bool = False,
           masks_dir=None, screen_photos: bool = True, backdrop_masks: bool = False) -> WorkingImages:
    """Prepare `names` of `source_dir` for SfM into `out_dir`/images (and `out_dir`/masks from the
    capture masks `masks_dir`/<stem>.png, white = object, when that folder exists; without them and
    with `backdrop_masks`, `out_dir`/backdrop_masks from each photo's uniform backdrop where one has it). An
    unreadable image is skipped with its reason, or raises CaptureError naming it when `strict`; with
    `screen_photos`, blurry, badly exposed and near-duplicate photos are set aside with theirs."""
    from .screen import photo_figures, screen

    source_dir, out_dir = Path(source_dir), Path(out_dir)
    if max_size < 64:
        raise ValueError(f"max_size (longest side of the working images) must be at least 64 px, got {max_size}")
    images_out, masks_out, backdrop_out = out_dir / "images", out_dir / "masks", out_dir / "backdrop_masks"
    if images_out.resolve() == source_dir.resolve():
        raise ValueError(f"{source_dir}: the working images cannot overwrite the originals")
    _clear(images_out, masks_out, backdrop_out)  # files of an earlier run (other names, other masks) must not linger
    masks_dir = Path(masks_dir) if masks_dir is not None and Path(masks_dir).is_dir() else None
    kept, scale, skipped, groups, figures, screening_s, backdrops = [], {}, [], {}, {}, 0.0, {}
    for name in names:  # names from a model file: none may read or write outside the folders
        contained(source_dir, name, "image name")
        contained(images_out, name, "image name")
        check_image_name(name, str(source_dir / name))  # SfM's model is COLMAP text: refused now, not after SfM
    for name in names:
        try:
            data, image = _decode(source_dir / name)
        except _Unreadable as e:
            if strict:
                raise CaptureError(f"{source_dir / name}: {e}") from None
            skipped.append({"name": name, "reason": str(e)})
            continue
        exif = image.getexif()
        orientation = exif.get(_ORIENTATION, 1)
        size, scale[name], working = _write_working_image(data, image, orientation, max_size, images_out / name)
        if screen_photos:
            t = time.perf_counter()
            figures[name] = photo_figures(np.asarray(working if working.mode in ("L", "RGB") else working.convert("RGB")))
            screening_s += time.perf_counter() - t
        if masks_dir is not None:
            _write_working_mask(masks_dir, name, image.size, orientation, size, masks_out)
        elif backdrop_masks:
            backdrops[name] = (_backdrop_feature_mask(working), size)
        _group(groups, exif, image.size, size, scale[name]).names.append(name)
        kept.append(name)
    t = time.perf_counter()
    screened = screen(figures)[1] if screen_photos else []
    screening_s += time.perf_counter() - t
    if len(screened) > len(kept) - 2:  # a capture screened down to nothing tells more with all its photos
        screened = []
    out = {s["name"] for s in screened}
    for group in groups.values():
        group.names = [n for n in group.names if n not in out]
    backdrop_masked = sorted(n for n, (mask, _) in backdrops.items() if mask is not None)
    for name, (mask, (width, height)) in backdrops.items() if backdrop_masked else ():  # a mask per image, or none
        write_image(backdrop_out / (name + ".png"), np.full((height, width), 255, np.uint8) if mask is None else mask)
    return WorkingImages(images_out, masks_out if masks_dir is not None else None,
                         [n for n in kept if n not in out], scale, [g for g in groups.values() if g.names],
                         skipped, screened, screening_s, backdrop_out if backdrop_masked else None, backdrop_masked)


def _backdrop_feature_mask(working) -> np.ndarray | None:
    """COLMAP's feature mask of a working image (PIL) with a uniform backdrop: 0 on the backdrop, 255 on
    the object and BACKDROP_FEATURE_MARGIN_PX around it (its outline's features); None without one."""
    import cv2

    from .masks import backdrop

    rgb = np.asarray(working.convert("RGB"))
    found = backdrop(rgb)
    if found is None:
        return None
    kernel = np.ones((2 * BACKDROP_FEATURE_MARGIN_PX + 1,) * 2, np.uint8)
    return cv2.dilate((~found).astype(np.uint8) * 255, kernel)


def working_size(size: tuple[int, int], max_size: int) -> tuple[tuple[int, int], float]:
    """(width, height) of the working image and the scale working / original (longest side capped)."""
    longest = max(size)
    if longest <= max_size:
        return tuple(size), 1.0
    factor = max_size / longest
    return (max(1, round(size[0] * factor)), max(1, round(size[1] * factor))), factor


class _Unreadable(Exception):
    """Why a file cannot be used as a photo."""


def _decode(path: Path):
    """The file's bytes and its fully decoded image (PIL): a truncated file fails here, not in SIFT."""
    from PIL import UnidentifiedImageError

    if not path.is_file():
        raise _Unreadable("file not found")
    data = path.read_bytes()
    if not data:
        raise _Unreadable("empty file")
    Image = pil_image()
    try:
        image = Image.open(io.BytesIO(data))
        if image.size[0] * image.size[1] > MAX_IMAGE_PIXELS:  # before decoding a byte of it
            raise _Unreadable(f"{image.size[0]}x{image.size[1]} pixels, more than the {MAX_IMAGE_PIXELS} allowed")
        image.load()
    except UnidentifiedImageError as e:
        raise _Unreadable(f"not an image ({e})") from None
    except Image.DecompressionBombError as e:
        raise _Unreadable(f"too many pixels ({e})") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise _Unreadable(f"truncated or corrupt image ({e})") from None
    return data, image


def _upright(image, orientation: int):
    """`image` turned as EXIF `orientation` says (the same object when it is already upright). The
    orientation is set explicitly so that a mask turns exactly as its photo."""
    from PIL import ImageOps

    if orientation in (None, 1):
        return image
    image.getexif()[_ORIENTATION] = orientation
    return ImageOps.exif_transpose(image)


def _write_working_image(data: bytes, image, orientation: int, max_size: int, out: Path):
    """Upright and at most `max_size` px; a file that needs neither is copied as it is (no re-encoding).
    Returns the working size, the scale working / original and the working image (PIL)."""
    from PIL import Image

    upright = _upright(image, orientation)
    size, factor = working_size(upright.size, max_size)
    if upright is image and size == image.size:
        write_bytes(out, data)
        return size, factor, image
    if upright.mode not in ("L", "RGB"):
        upright = upright.convert("RGB")
    if upright.size != size:
        upright = upright.resize(size, Image.Resampling.LANCZOS, reducing_gap=3.0)
    write_image(out, np.asarray(upright))
    return size, factor, upright


def _group(groups: dict, exif, stored_size: tuple[int, int], size: tuple[int, int], factor: float) -> CameraGroup:
    """The camera group of a photo: same EXIF device, working size and focal length (a zoom lens is
    one camera per focal length); created with its focal prior on first sight."""
    focal = _exif_focal_px(exif, stored_size)
    key = (_text(exif.get(_MAKE)), _text(exif.get(_MODEL)), size, None if focal is None else round(focal * factor, 2))
    if key not in groups:
        prior = (focal * factor, "exif") if focal is not None else (FALLBACK_FOCAL_FACTOR * max(size), "fallback")
        groups[key] = CameraGroup(key[0], key[1], size[0], size[1], *prior)
    return groups[key]


def _write_working_mask(masks_dir: Path, name: str, stored_size: tuple[int, int], orientation: int,
                        size: tuple[int, int], out_dir: Path) -> None:
    """COLMAP's mask for `name`: <name>.png, 0 = no features there. A view without a mask gets an
    all-white one: COLMAP drops an image whose mask file is missing."""
    from PIL import UnidentifiedImageError

    Image = pil_image()
    path = contained(masks_dir, str(PurePosixPath(name).with_suffix(".png")), "image name")  # artifact_path's place
    if not path.is_file():
        mask = Image.new("L", stored_size, 255)
    else:
        try:
            with Image.open(path) as opened:
                mask = opened.convert("L")
        except (UnidentifiedImageError, OSError, SyntaxError, Image.DecompressionBombError) as e:
            raise CaptureError(f"{path}: unreadable or corrupt mask ({e})") from None
        if mask.size != stored_size:
            raise CaptureError(f"{path}: mask is {mask.size[0]}x{mask.size[1]}, its image {name} is "
                               f"{stored_size[0]}x{stored_size[1]}")
    mask = _upright(mask, orientation).resize(size, Image.Resampling.NEAREST)
    write_image(out_dir / (name + ".png"), np.where(np.asarray(mask) >= 128, 255, 0).astype(np.uint8))


def _exif_focal_px(exif, stored_size: tuple[int, int]) -> float | None:
    """Focal length in pixels of the stored image from EXIF: the 35 mm equivalent, else the focal
    length in mm over the sensor's pixel pitch (FocalPlaneXResolution); None when EXIF says neither."""
    tags = exif.get_ifd(0x8769)  # the Exif sub-IFD holds the focal tags
    f35 = _number(tags.get(0xA405))  # FocalLengthIn35mmFilm
    if f35:
        return f35 / FILM_WIDTH_MM * max(stored_size)
    f_mm, per_unit = _number(tags.get(0x920A)), _number(tags.get(0xA20E))  # FocalLength, FocalPlaneXResolution
    unit_mm = _UNIT_MM.get(tags.get(0xA210, 2))  # FocalPlaneResolutionUnit, inches by default
    if f_mm and per_unit and unit_mm:
        # FocalPlaneXResolution counts pixels at ExifImageWidth across; the file may have been resized since
        exif_width = _number(tags.get(0xA002)) or stored_size[0]
        return f_mm * per_unit / unit_mm * stored_size[0] / exif_width
    return None


def _number(value) -> float | None:
    """A positive finite EXIF number, else None (missing, zero or a 0/0 rational)."""
    try:
        number = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def _text(value) -> str | None:
    text = str(value).strip("\x00 ") if value is not None else ""
    return text or None


def _clear(*folders: Path) -> None:
    for folder in folders:
        shutil.rmtree(folder, ignore_errors=True)
