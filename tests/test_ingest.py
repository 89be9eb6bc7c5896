"""Photos as cameras give them: EXIF orientation, focal length priors, working resolution, unreadable
files skipped with their reason, blurry, badly exposed and near-duplicate photos set aside; and SfM on
real phone photos stored sideways."""
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from capture import CaptureError
from capture.files import read_image
from reconstruct.ingest import FALLBACK_FOCAL_FACTOR, ingest, working_size
from conftest import png_header_claiming

EXIF_IFD, ORIENTATION, MAKE, MODEL = 0x8769, 0x0112, 0x010F, 0x0110
FOCAL_35MM, FOCAL_MM, FOCAL_PLANE_X, FOCAL_PLANE_UNIT = 0xA405, 0x920A, 0xA20E, 0xA210


def _photo(path: Path, size=(64, 48), orientation=None, device=None, exif_tags=None) -> Path:
    """A JPEG with a red top-left corner (to see where it turns) and the given EXIF."""
    pixels = np.full((size[1], size[0], 3), 90, np.uint8)
    pixels[: size[1] // 4, : size[0] // 4] = (255, 0, 0)
    exif = Image.Exif()
    if orientation is not None:
        exif[ORIENTATION] = orientation
    if device is not None:
        exif[MAKE], exif[MODEL] = device
    for tag, value in (exif_tags or {}).items():
        exif.get_ifd(EXIF_IFD)[tag] = value
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).save(path, quality=95, exif=exif)
    return path


def test_exif_orientation_6_is_applied_and_the_original_kept(tmp_path):
    original = _photo(tmp_path / "src" / "a.jpg", (64, 48), orientation=6)
    before = original.read_bytes()
    working = ingest(tmp_path / "src", ["a.jpg"], tmp_path / "sfm")
    upright = read_image(working.images_dir / "a.jpg")
    assert upright.shape[:2] == (64, 48)  # stored landscape, shown portrait
    assert upright[2, -3, 0] > 200 and upright[2, 2, 0] < 150  # the top-left turned to the top-right
    assert original.read_bytes() == before and working.scale == {"a.jpg": 1.0}


def test_focal_length_from_the_35mm_equivalent_at_the_working_resolution(tmp_path):
    _photo(tmp_path / "src" / "a.jpg", (800, 600), device=("Apple", "iPhone 7"), exif_tags={FOCAL_35MM: 28})
    working = ingest(tmp_path / "src", ["a.jpg"], tmp_path / "sfm", max_size=400)
    (group,) = working.groups
    assert (group.width, group.height) == (400, 300) and working.scale["a.jpg"] == 0.5
    assert group.focal_source == "exif" and group.focal_px == pytest.approx(28 / 36 * 800 * 0.5)
    assert (group.make, group.model) == ("Apple", "iPhone 7")
    assert Image.open(working.images_dir / "a.jpg").size == (400, 300)


def test_focal_length_from_the_sensor_pixel_pitch(tmp_path):
    # 4 mm lens, 2500 pixels per cm on the sensor (FocalPlaneResolutionUnit 3 = cm): 1000 px
    _photo(tmp_path / "src" / "a.jpg", exif_tags={FOCAL_MM: 4.0, FOCAL_PLANE_X: 2500.0, FOCAL_PLANE_UNIT: 3})
    (group,) = ingest(tmp_path / "src", ["a.jpg"], tmp_path / "sfm").groups
    assert group.focal_source == "exif" and group.focal_px == pytest.approx(1000.0)


def test_without_exif_the_fallback_focal_is_reported_and_the_file_copied(tmp_path):
    source = tmp_path / "src" / "plain.png"
    source.parent.mkdir()
    Image.fromarray(np.zeros((48, 64), np.uint8)).save(source)
    working = ingest(tmp_path / "src", ["plain.png"], tmp_path / "sfm")
    (group,) = working.groups
    assert group.focal_source == "fallback" and group.focal_px == FALLBACK_FOCAL_FACTOR * 64
    assert (working.images_dir / "plain.png").read_bytes() == source.read_bytes()  # nothing to change


def test_one_camera_per_device_and_size(tmp_path):
    src = tmp_path / "src"
    _photo(src / "a.jpg", device=("Canon", "EOS"), exif_tags={FOCAL_35MM: 50})
    _photo(src / "b.jpg", device=("Canon", "EOS"), exif_tags={FOCAL_35MM: 50})
    _photo(src / "c.jpg", device=("Nikon", "D70"), exif_tags={FOCAL_35MM: 50})
    _photo(src / "d.jpg", (64, 48))
    _photo(src / "e.jpg", (80, 60))
    groups = ingest(src, ["a.jpg", "b.jpg", "c.jpg", "d.jpg", "e.jpg"], tmp_path / "sfm").groups
    assert sorted(g.names for g in groups) == [["a.jpg", "b.jpg"], ["c.jpg"], ["d.jpg"], ["e.jpg"]]


def test_truncated_and_non_image_files_are_skipped_with_their_reason(tmp_path):
    src = tmp_path / "src"
    good = _photo(src / "good.jpg", (256, 192))
    (src / "truncated.jpg").write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    (src / "notes.jpg").write_text("not a photo\n")
    (src / "bomb.png").write_bytes(png_header_claiming(40_000, 40_000))
    working = ingest(src, ["good.jpg", "truncated.jpg", "notes.jpg", "bomb.png"], tmp_path / "sfm")
    assert working.names == ["good.jpg"]
    reasons = {s["name"]: s["reason"] for s in working.skipped}
    assert reasons["truncated.jpg"].startswith("truncated or corrupt image")
    assert reasons["notes.jpg"].startswith("not an image")
    assert reasons["bomb.png"].startswith("too many pixels")
    with pytest.raises(CaptureError, match="truncated.jpg: truncated or corrupt"):
        ingest(src, ["good.jpg", "truncated.jpg"], tmp_path / "strict", strict=True)


def _scene(rng, size=(320, 240)) -> np.ndarray:
    """A photo of a view of its own: smooth random shading under sharp dark dots."""
    import cv2

    w, h = size
    shading = cv2.GaussianBlur(rng.uniform(40, 220, (h, w, 3)).astype(np.float32), (0, 0), 12)
    picture = np.clip((shading - shading.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    for x, y, r in zip(rng.integers(0, w, 150), rng.integers(0, h, 150), rng.integers(1, 5, 150)):
        cv2.circle(picture, (int(x), int(y)), int(r), (10, 10, 10), -1)
    return picture


def test_blurry_badly_exposed_and_duplicate_photos_are_set_aside_with_their_reason(tmp_path, rng):
    import cv2

    pictures = {f"view_{i}.png": _scene(rng) for i in range(6)}
    pictures["blurred.png"] = cv2.GaussianBlur(pictures["view_0.png"], (0, 0), 1.5)
    pictures["dark.png"] = (pictures["view_1.png"] * 0.04).astype(np.uint8)
    pictures["washed_out.png"] = (240 + pictures["view_2.png"] * 0.05).astype(np.uint8)
    pictures["blown.png"] = np.where(pictures["view_3.png"] > 60, 255, pictures["view_3.png"]).astype(np.uint8)
    pictures["again.png"] = np.clip(pictures["view_4.png"] * 1.1, 0, 255).astype(np.uint8)  # shot again, brighter
    (tmp_path / "src").mkdir()
    for name, picture in pictures.items():
        Image.fromarray(picture).save(tmp_path / "src" / name)
    working = ingest(tmp_path / "src", list(pictures), tmp_path / "sfm")
    reasons = {s["name"]: s["reason"] for s in working.screened}
    print(reasons)
    assert reasons.pop("blurred.png").startswith("blurry")
    assert reasons.pop("dark.png").startswith("too dark")
    assert reasons.pop("washed_out.png").startswith("washed out")
    assert reasons.pop("blown.png").startswith("overexposed")
    (twin,) = reasons  # of the two shots of view 4, the sharper is kept
    assert twin in ("view_4.png", "again.png") and "near-duplicate of" in reasons[twin]
    assert working.names == [n for n in pictures if n not in {"blurred.png", "dark.png", "washed_out.png",
                                                              "blown.png", twin}]
    assert sum(len(g.names) for g in working.groups) == len(working.names)
    everything = ingest(tmp_path / "src", list(pictures), tmp_path / "sfm_all", screen_photos=False)
    assert everything.names == list(pictures) and everything.screened == []


def test_photos_that_differ_only_by_a_blur_they_all_share_are_all_kept(tmp_path, rng):
    import cv2

    (tmp_path / "src").mkdir()
    names = []
    for i in range(5):  # a soft lens, or synth --blur: every photo alike
        Image.fromarray(cv2.GaussianBlur(_scene(rng), (0, 0), 2.0)).save(tmp_path / "src" / f"v{i}.png")
        names.append(f"v{i}.png")
    assert ingest(tmp_path / "src", names, tmp_path / "sfm").names == names


def test_working_size_caps_the_longest_side():
    assert working_size((4032, 3024), 1600) == ((1600, 1200), 1600 / 4032)
    assert working_size((3024, 4032), 1600) == ((1200, 1600), 1600 / 4032)
    assert working_size((640, 480), 1600) == ((640, 480), 1.0)


def test_capture_masks_turn_and_shrink_with_their_photo(tmp_path):
    _photo(tmp_path / "capture" / "images" / "a.jpg", (200, 100), orientation=6)
    _photo(tmp_path / "capture" / "images" / "b.jpg", (200, 100))
    mask = np.zeros((100, 200), np.uint8)
    mask[:50, :100] = 255  # the object fills the stored top-left quarter
    masks = tmp_path / "capture" / "masks"
    masks.mkdir()
    Image.fromarray(mask).save(masks / "a.png")
    working = ingest(tmp_path / "capture" / "images", ["a.jpg", "b.jpg"], tmp_path / "sfm", max_size=100,
                     masks_dir=masks)
    turned = read_image(working.masks_dir / "a.jpg.png")  # COLMAP's naming: <image name>.png
    assert turned.shape == (100, 50) and set(np.unique(turned)) == {0, 255}
    assert turned[:50, 25:].all() and not turned[50:].any() and not turned[:, :25].any()
    assert read_image(working.masks_dir / "b.jpg.png").all()  # no mask: every feature counts



def test_masks_of_images_in_sub_folders_are_found(tmp_path):
    """An image `left/a.jpg` has its mask at masks/left/a.png (capture.artifact_path), not masks/a.png:
    a lost mask became an all-white one that closure then preferred to the capture's."""
    _photo(tmp_path / "capture" / "images" / "left" / "a.jpg", (100, 100))
    _photo(tmp_path / "capture" / "images" / "right" / "a.jpg", (100, 100))
    masks = tmp_path / "capture" / "masks"
    for side, rows in (("left", slice(0, 50)), ("right", slice(50, 100))):
        mask = np.zeros((100, 100), np.uint8)
        mask[rows] = 255
        (masks / side).mkdir(parents=True)
        Image.fromarray(mask).save(masks / side / "a.png")
    working = ingest(tmp_path / "capture" / "images", ["left/a.jpg", "right/a.jpg"], tmp_path / "sfm",
                     masks_dir=masks)
    left, right = (read_image(working.masks_dir / f"{side}/a.jpg.png") for side in ("left", "right"))
    assert left[:50].all() and not left[50:].any()
    assert right[50:].all() and not right[:50].any()


def test_photos_on_a_uniform_backdrop_get_feature_masks_off_it(tmp_path, rng):
    """A textured object on black: its feature mask is 0 on the backdrop and 255 on the object and a
    margin around it; a photo without a backdrop (texture to its border) keeps every feature."""
    from reconstruct.ingest import BACKDROP_FEATURE_MARGIN_PX

    on_black = np.zeros((120, 160, 3), np.uint8)
    on_black[40:80, 50:110] = rng.integers(60, 255, (40, 60, 3))
    (tmp_path / "src").mkdir()
    Image.fromarray(on_black).save(tmp_path / "src" / "object.png")
    Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(tmp_path / "src" / "busy.png")
    working = ingest(tmp_path / "src", ["busy.png", "object.png"], tmp_path / "sfm", backdrop_masks=True)
    assert working.backdrop_masked == ["object.png"] and working.masks_dir is None
    mask = read_image(working.backdrop_masks_dir / "object.png.png")
    assert mask[40:80, 50:110].min() == 255 and mask[:20].max() == 0 and mask[:, :30].max() == 0
    assert mask[40 - BACKDROP_FEATURE_MARGIN_PX + 1, 80] == 255  # the outline keeps its features
    assert read_image(working.backdrop_masks_dir / "busy.png.png").min() == 255


@pytest.mark.slow
def test_sfm_registers_sideways_phone_photos_upright(shared_data, tmp_path):
    """6 of the monstree photos (4032x3024 stored landscape, EXIF orientation 6): about 20 s on 2 cores."""
    from reconstruct.sfm import run_sfm

    monstree = shared_data / "monstree"

    names = sorted(p.name for p in monstree.glob("*.JPG"))[:6]
    t0 = time.perf_counter()
    stats = run_sfm(monstree, names, tmp_path, progress=False)
    print(f"monstree, 6 photos: {time.perf_counter() - t0:.1f} s", stats["camera_groups"],
          stats["reprojection_error_px"])
    assert stats["registered"] == 6 and not stats["skipped"]
    (group,) = stats["camera_groups"]
    assert group["size"] == [1200, 1600] and group["focal_source"] == "exif"
    (camera,) = stats["cameras"].values()
    assert 0.8 < camera["params"][0] / group["focal_px"] < 1.25  # the EXIF prior was close
    assert Image.open(tmp_path / "images" / names[0]).size == (1200, 1600)


@pytest.mark.slow
def test_sfm_skips_an_unreadable_photo_and_says_why(shared_data, tmp_path):
    import shutil

    from reconstruct.sfm import SfmOptions, run_sfm

    photos = tmp_path / "photos"
    photos.mkdir()
    temple = sorted((shared_data / "middlebury" / "templeSparseRing").glob("*.png"))[:5]
    for path in temple:
        shutil.copy(path, photos / path.name)
    (photos / "broken.png").write_text("not a photo\n")
    names = sorted(p.name for p in photos.iterdir())
    with pytest.raises(CaptureError, match="broken.png: not an image"):
        run_sfm(photos, names, tmp_path / "strict", options=SfmOptions(strict=True), progress=False)
    stats = run_sfm(photos, names, tmp_path / "sfm", progress=False)
    assert stats["images"] == 6 and stats["registered"] + len(stats["unregistered"]) == 6  # every photo accounted for
    assert [s["name"] for s in stats["skipped"]] == ["broken.png"]
    assert stats["unregistered"]["broken.png"].startswith("skipped: not an image")
    (group,) = stats["camera_groups"]  # 640x480 without EXIF: as before, upsampled SIFT and the fallback focal
    assert group["size"] == [640, 480] and group["scale"] == [1.0] and group["focal_source"] == "fallback"
    assert (group["sift_first_octave"], group["sift_max_features"]) == (-1, 16384) and stats["guided_matching"]
