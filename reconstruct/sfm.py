"""SfM stage (pycolmap): SIFT features, matching, mapping or triangulation from given poses, and a
final refinement; writes the COLMAP text model of the largest reconstruction.

SfM reads the working images that `ingest` prepares in sfm/images (upright, longest side capped at
`max_image_size`, one camera per device with its EXIF focal length as prior); the model refers to
them, and so does every stage downstream.

Measured choices (`photoimpostor bench reconstruct`): SIFT on the 2x-upsampled image (first octave
-1) with a low peak threshold and guided matching for small images (up to UPSAMPLED_MAX_SIZE px),
on the image itself with fewer features and plain matching beyond (large photos register without
them, at a fraction of the time), and 3 rounds of "drop observations over 1 px, bundle-adjust with
a Cauchy loss" after mapping. That refinement is what brings the pose error to the level of the
features' own bias (on the synthetic torus, bundle adjustment started *at the true poses* settles
0.02-0.03 deg away from them).
"""
from __future__ import annotations

import contextlib
import os
import shutil
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from capture import Camera, CaptureError, SparseModel, digest
from capture.camera import CAMERA_MODELS
from capture.files import fsync, write_text

from .failure import CaptureFailure
from .ingest import DEFAULT_MAX_SIZE, WorkingImages, ingest

MATCHERS = ("auto", "exhaustive", "sequential", "spatial", "vocabtree")
MAPPERS = ("incremental", "global", "hierarchical")
WIDE_BASELINE = ("auto", "always", "never")
HIERARCHICAL_OVERLAP_FRACTION = 4  # pieces of the hierarchical mapper share a quarter of their images
EXHAUSTIVE_MAX_IMAGES = 300   # beyond this, exhaustive matching's n^2 pairs cost more than SfM itself
# ordered frames (a hand-held walk) are matched with their neighbours in order from this many on: on
# walks around the torus at 320x240 (bench skips and one-off runs), sequential against exhaustive took
# 0.83x / 0.81x / 0.56x the time at 40 / 80 / 160 frames, at a median rotation error 0.10 deg / 0.15 deg
# worse, then 0.02 deg better (without loop closure, a short walk's ends drift apart)
SEQUENTIAL_MIN_IMAGES = 120
# the wide-baseline retry is tried again, with the next seed, when it registers no more than plain SIFT:
# one bench run of it registered 5/18 of the octa:1 torus where eight others registered 18/18 (those
# runs varied by the order threaded SIFT numbered the images in, now fixed: extract_features)
WIDE_BASELINE_TRIES = 2
_MIN_FEATURES = 16            # an image with fewer SIFT features cannot be registered
# a global model whose relative rotations differ by more from the incremental model's, on the photos
# both registered, found another minimum (dinoSparseRing: 0.4-0.6 deg for runs 0.3 deg from the truth,
# 9.5 deg for one 2.3 deg from it; with a narrow field of view the reprojection error is the same)
GLOBAL_AGREEMENT_DEG = 1.0
# ... and it is only tried where the incremental model holds this share of the photos: agreeing with a
# few says nothing of the rest (torus octa:1, 5/18 registered incrementally:
# a global model agreeing with those 5 had the others 8 deg median, 72 deg max off)
GLOBAL_MIN_SHARE = 0.5
PRINCIPAL_POINT_GAIN = 0.01   # relative drop in mean reprojection error that justifies 2 more parameters
# a field of view this narrow cannot fit radial distortion beside the focal length: at the image's edge
# a telephoto ray is a tenth of the focal length off the axis, so k r^2 trades against f (dinoSparseRing,
# 11 deg, no intrinsics given: SIMPLE_RADIAL self-calibrated 13.6 deg with k = -1.7 and registered 3/16;
# SIMPLE_PINHOLE 7/16, then with the weak-texture retry and the global fallback 16/16 at 0.41 deg median
# rotation error, f within 0.8 % of the measured one)
NARROW_VIEW_DEG = 15.0
# SIFT on the 2x-upsampled image helps small images (templeSparseRing and the torus at 640x480);
# beyond this longest side it runs on the image itself, with fewer features
UPSAMPLED_MAX_SIZE = 1000
UPSAMPLED_FEATURES, LARGE_IMAGE_FEATURES = 16384, 8192


@dataclass
class SfmOptions:
    matcher: str = "auto"
    # incremental by measurement: on the 18-view torus (45 degrees apart) global mapping "registers"
    # all views with relative rotations tens of degrees off at sub-pixel reprojection error, where
    # incremental registers 5 correctly; on the 66-view one both register all, equally accurate
    mapper: str = "incremental"
    # mapper 'hierarchical' (large captures): the scene cut into pieces of at most this many images,
    # each sharing a quarter of that with its neighbours, mapped incrementally, then merged
    # (pycolmap.hierarchical_mapping)
    hierarchical_piece_images: int = 500
    seed: int = 0   # COLMAP's RANSAC, mappers and two-view verification: the same seed, the same run
    # threads of COLMAP's mappers and bundle adjustment (-1: every core). On several threads the mapping
    # is not the same from run to run (the order threads finish in): two runs on the dino with its
    # calibration gave other poses and points in the last digits, and other depth ranges and surfaces
    # after them; on one thread they are the same to the bit, at 0.8-1.1x the time on 2 cores (the dino
    # 32-40 s against 39-43 s, monstree 1.10x)
    mapper_threads: int = 1
    camera_model: str = "SIMPLE_RADIAL"   # for images without known intrinsics; one camera per EXIF device, size and focal
    fix_intrinsics: bool = False          # keep given intrinsics fixed while estimating poses
    # principal point in a last bundle adjustment: 'auto' keeps it only where it lowers the mean
    # reprojection error by more than PRINCIPAL_POINT_GAIN (templeSparseRing's is 18 px off centre;
    # freeing it on a synthetic capture with a centred one only absorbs feature bias)
    refine_principal_point: str = "auto"
    max_image_size: int = DEFAULT_MAX_SIZE   # longest side of the working images SfM and later stages see
    max_features: int | None = None   # None: by image size (UPSAMPLED_FEATURES / LARGE_IMAGE_FEATURES)
    first_octave: int | None = None   # None: -1 (2x upsampled) up to UPSAMPLED_MAX_SIZE px, else 0
    strict: bool = False              # an unreadable image is an error instead of being skipped
    screen_photos: bool = True        # blurry, badly exposed and near-duplicate photos set aside (reconstruct.screen)
    feature_masks: bool = True        # a capture's masks/ (white = object): no SIFT features elsewhere
    peak_threshold: float = 0.004
    # photos with a uniform backdrop (reconstruct.masks.backdrop) and no masks of their own: SIFT keeps
    # off the backdrop (the image noise of black velvet gives thousands of features at low thresholds)
    backdrop_masks: bool = True
    # when plain SIFT leaves photos out and features are masked (a capture's masks or a backdrop), SfM
    # again at this DoG threshold: weak texture has little contrast (dinoSparseRing, known intrinsics:
    # 0.004 gives 412 features per photo and 7-10/16 registered; 0.002, 730 and 16/16 with the global
    # fallback below, median rotation error 0.84 deg, 0.26-0.67 deg in four runs with other RANSAC
    # seeds; 0.001, 1530 features and worse poses)
    weak_texture_peak_threshold: float = 0.002
    # when incremental mapping leaves photos out (at least GLOBAL_MIN_SHARE of them registered), in
    # each attempt: global mapping (rotation averaging needs no 3-view tracks) with the intrinsics
    # fixed, the capture's or the incremental model's, kept if it registers more and its relative
    # rotations agree with the incremental model's within GLOBAL_AGREEMENT_DEG
    global_fallback: bool = True
    # views too far apart for plain SIFT (torus octa:1, 45 degrees apart: 5/18 registered): when
    # mapping leaves images out ('auto'), SfM again with affine-adapted SIFT (CPU only in COLMAP) and
    # fewer 2D-3D inliers to register an image, kept if it registers more. Not from the start: on
    # templeSparseRing it gave 0.31 deg median rotation error against 0.18, on octa:2 1.5x the time
    wide_baseline: str = "auto"
    # 2D-3D inliers that register an image in that second try (COLMAP's bar is 30): views 45 degrees
    # apart share few 3-view tracks (octa:1: 17 for the 6th view)
    wide_baseline_pose_inliers: int = 15
    # None: only when every working image is at most UPSAMPLED_MAX_SIZE px; on 6 monstree photos at 1600 px
    # (8k features) COLMAP's CPU guided matching took 100 s against 5.5 s without
    guided_matching: bool | None = None
    sequential_overlap: int = 10
    spatial_neighbours: int = 30
    vocab_tree: str | None = None
    refine_rounds: int = 3
    refine_max_error_px: float = 1.0
    refine_min_angle_deg: float = 1.5
    refine_loss_scale_px: float = 0.5

    def __post_init__(self):
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher must be one of {', '.join(MATCHERS)}, got {self.matcher!r}")
        if self.mapper not in MAPPERS:
            raise ValueError(f"mapper must be one of {', '.join(MAPPERS)}, got {self.mapper!r}")
        if self.camera_model not in CAMERA_MODELS:
            raise ValueError(f"camera_model (--camera-model) must be one of {', '.join(CAMERA_MODELS)}, "
                             f"got {self.camera_model!r}")
        if self.hierarchical_piece_images < 3:
            raise ValueError(f"hierarchical_piece_images (--piece-images) must be at least 3, "
                             f"got {self.hierarchical_piece_images}")
        if (not isinstance(self.mapper_threads, int) or isinstance(self.mapper_threads, bool)
                or self.mapper_threads == 0 or self.mapper_threads < -1):
            raise ValueError(f"mapper_threads (--mapper-threads) must be -1 (every core) or at least 1, "
                             f"got {self.mapper_threads}")
        if self.wide_baseline not in WIDE_BASELINE:
            raise ValueError(f"wide_baseline must be one of {', '.join(WIDE_BASELINE)}, got {self.wide_baseline!r}")
        if self.refine_principal_point not in ("auto", "yes", "no"):
            raise ValueError(f"refine_principal_point must be auto, yes or no, got {self.refine_principal_point!r}")
        if self.matcher == "vocabtree" and not self.vocab_tree:
            raise ValueError("matcher 'vocabtree' needs a vocabulary tree file (vocab_tree)")


def quiet_colmap() -> None:
    """COLMAP's glog INFO and WARNING lines would drown the progress bars; errors still show."""
    import pycolmap

    pycolmap.logging.minloglevel = 2


def choose_matcher(count: int, ordered: bool, has_pose_priors: bool, options: SfmOptions) -> str:
    """The pairing strategy for `count` images (overridable with options.matcher)."""
    if options.matcher != "auto":
        return options.matcher
    if ordered and count >= SEQUENTIAL_MIN_IMAGES:
        return "sequential"
    if count <= EXHAUSTIVE_MAX_IMAGES:
        return "exhaustive"
    if has_pose_priors:
        return "spatial"
    if options.vocab_tree:
        return "vocabtree"
    return "exhaustive"


def sift_settings(size: tuple[int, int], options: SfmOptions) -> tuple[int, int]:
    """(first octave, max features) for images of `size`; explicit options win."""
    upsampled = max(size) <= UPSAMPLED_MAX_SIZE
    first_octave = options.first_octave if options.first_octave is not None else (-1 if upsampled else 0)
    features = options.max_features or (UPSAMPLED_FEATURES if upsampled else LARGE_IMAGE_FEATURES)
    return first_octave, features


@dataclass
class CameraPlan:
    """One camera of the database: its images, intrinsics (at the working size) and where its focal
    length comes from: "exif", "fallback" (no EXIF: COLMAP's 1.2 x longest side) or "given" (a capture)."""

    names: list[str]
    camera: Camera
    focal_source: str
    label: str


def camera_plans(working: WorkingImages, prior: SparseModel | None, camera_model: str) -> list[CameraPlan]:
    """A capture's cameras (scaled to the working size), else one camera per EXIF device group."""
    if prior is None:
        return [CameraPlan(g.names, _camera_with_focal(camera_model, g.width, g.height, g.focal_px),
                           g.focal_source, g.label) for g in working.groups]
    by_camera: dict[int, list[str]] = {}
    prior_camera = {name: cid for _, name, cid, _ in prior.images}
    for name in working.names:
        if name not in prior_camera:
            raise CaptureError(f"{name}: not in the capture's model (sparse/images.txt)")
        by_camera.setdefault(prior_camera[name], []).append(name)
    plans = []
    for cid, names in by_camera.items():
        size = _working_size_of(working, names[0])
        plans.append(CameraPlan(names, _scaled_camera(prior.cameras[cid], size, names[0]), "given",
                                f"capture camera {cid}"))
    return plans


def _working_size_of(working: WorkingImages, name: str) -> tuple[int, int]:
    return next((g.width, g.height) for g in working.groups if name in g.names)


def _camera_with_focal(model: str, width: int, height: int, focal: float) -> Camera:
    """`model` with this focal length, the principal point at the centre and no distortion."""
    defaults = {"f": focal, "fx": focal, "fy": focal, "cx": width / 2, "cy": height / 2}
    return Camera(model, width, height, np.array([defaults.get(n, 0.0) for n in CAMERA_MODELS[model]]))


def _scaled_camera(camera: Camera, size: tuple[int, int], name: str) -> Camera:
    """`camera` for its image resized to `size` (a single focal length takes the mean scale: the
    rounding of the working size makes the two differ by under 1/size)."""
    if camera.size == size:
        return camera
    sx, sy = size[0] / camera.width, size[1] / camera.height
    if abs(sx / sy - 1) > 0.01:
        raise CaptureError(f"{name}: the capture's camera is {camera.width}x{camera.height}, its upright image "
                           f"{size[0]}x{size[1]} at the working resolution (rotated by EXIF?)")
    factors = {"f": (sx + sy) / 2, "fx": sx, "cx": sx, "fy": sy, "cy": sy}
    params = [p * factors.get(n, 1.0) for n, p in zip(CAMERA_MODELS[camera.model], camera.params)]
    return Camera(camera.model, size[0], size[1], np.array(params))


def extract_features(database: Path, working: WorkingImages, plans: list[CameraPlan], options: SfmOptions,
                     affine: bool = False, masks_dir: Path | None = None) -> None:
    """SIFT per camera (its settings follow its image size; affine-adapted if `affine`; DoG threshold
    options.peak_threshold; none where `masks_dir`/<name>.png is 0), then each database camera set to
    its plan."""
    import pycolmap

    pycolmap.Database.open(database).close()
    readers = []
    for plan in plans:
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = plan.camera.model
        # the images entered first, in order: threaded extraction numbers them as they finish, and
        # mapping follows the numbers (the 30-photo walk's hierarchical model varied from 0.45 to 0.56
        # deg median rotation error over eight runs; one run 2.65 deg)
        pycolmap.import_images(database, working.images_dir, camera_mode=pycolmap.CameraMode.SINGLE,
                               image_names=plan.names, options=reader)
        readers.append(reader)
    for plan, reader in zip(plans, readers):
        if masks_dir is not None:
            reader.mask_path = str(masks_dir)
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.sift.first_octave, extraction.sift.max_num_features = sift_settings(plan.camera.size, options)
        extraction.sift.peak_threshold = options.peak_threshold
        extraction.sift.estimate_affine_shape = affine
        pycolmap.extract_features(database, working.images_dir, image_names=plan.names,
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction)
    db = pycolmap.Database.open(database)
    camera_of = {image.name: image.camera_id for image in db.read_all_images()}
    for plan in plans:
        missing = [n for n in plan.names if n not in camera_of]
        if missing:
            db.close()
            raise CaptureError(f"{working.images_dir}: COLMAP could not read {', '.join(missing)}")
        camera = pycolmap.Camera(model=plan.camera.model, width=plan.camera.width, height=plan.camera.height,
                                 params=list(plan.camera.params), camera_id=camera_of[plan.names[0]])
        # COLMAP trusts a prior focal length (calibrated two-view geometry, no focal in absolute pose)
        camera.has_prior_focal_length = plan.focal_source != "fallback"
        db.update_camera(camera)
    db.close()


def _write_pose_priors(database: Path, prior: SparseModel) -> None:
    import pycolmap

    centers = {name: pose.center for _, name, _, pose in prior.images}
    db = pycolmap.Database.open(database)
    for image in db.read_all_images():
        db.write_pose_prior(pycolmap.PosePrior(position=centers[image.name], corr_data_id=image.data_id,
                                               coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
    db.close()


def guided_matching(plans: list[CameraPlan], options: SfmOptions) -> bool:
    if options.guided_matching is not None:
        return options.guided_matching
    return all(max(plan.camera.size) <= UPSAMPLED_MAX_SIZE for plan in plans)


def match_features(database: Path, matcher: str, guided: bool, options: SfmOptions) -> None:
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.guided_matching = guided
    # COLMAP's guided matching on several threads varies from run to run (the 30-photo walk: 3 sets of
    # matches in 10 runs, 1 in 10 on one thread, which took as long here, on 2 cores)
    matching.num_threads = 1 if guided else -1
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = options.seed
    common = {"matching_options": matching, "verification_options": verification}
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, **common)
    elif matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pycolmap.match_sequential(database, pairing_options=pairing, **common)
    elif matcher == "spatial":
        pairing = pycolmap.SpatialPairingOptions()
        pairing.ignore_z, pairing.max_distance = False, 1e30  # object captures: 3D positions, nearest by count
        pairing.max_num_neighbors = options.spatial_neighbours
        pycolmap.match_spatial(database, pairing_options=pairing, **common)
    else:
        pairing = pycolmap.VocabTreePairingOptions()
        pairing.vocab_tree_path = options.vocab_tree
        pycolmap.match_vocabtree(database, pairing_options=pairing, **common)


def database_statistics(database: Path) -> tuple[dict[str, int], dict[str, dict[str, int]]]:
    """Features per image name, and per image name the verified inlier counts to other images."""
    import pycolmap

    db = pycolmap.Database.open(database)
    images = {im.image_id: im.name for im in db.read_all_images()}
    features = {name: db.num_keypoints_for_image(i) for i, name in images.items()}
    pair_ids, geometries = db.read_two_view_geometries()
    db.close()
    links: dict[str, dict[str, int]] = {name: {} for name in images.values()}
    for pair_id, geometry in zip(pair_ids, geometries):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        inliers = len(geometry.inlier_matches)
        if inliers:
            links[images[a]][images[b]] = inliers
            links[images[b]][images[a]] = inliers
    return features, links


def _match_problem(features: dict[str, int], links: dict[str, dict[str, int]]) -> str | None:
    """Why these matches cannot make a model, if they cannot."""
    featureless = sorted(n for n, c in features.items() if c < _MIN_FEATURES)
    if len(features) - len(featureless) < 2:
        return f"fewer than two images have SIFT features (under {_MIN_FEATURES}): {', '.join(featureless)}"
    if not any(links.values()):
        return f"no two images overlap: geometric verification kept no image pair among {', '.join(sorted(features))}"
    return None


def _model_from_database(database: Path, prior: SparseModel):
    """A pycolmap Reconstruction with the database's images and cameras (`extract_features` gave them the
    capture's intrinsics) and the capture's poses."""
    import pycolmap

    poses = {name: pose for _, name, _, pose in prior.images}
    db = pycolmap.Database.open(database)
    images = db.read_all_images()
    db_cameras = {c.camera_id: c for c in db.read_all_cameras()}
    db.close()
    model = pycolmap.Reconstruction()
    for camera_id in sorted({im.camera_id for im in images}):
        model.add_camera_with_trivial_rig(db_cameras[camera_id])
    for im in images:
        pose = poses[im.name]
        model.add_image_with_trivial_frame(
            pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
            pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), pose.t))
    return model


@contextlib.contextmanager
def _stderr_silenced():
    """pycolmap.bundle_adjustment logs its INFO heading whatever minloglevel says; glog writes to
    file descriptor 2, so that is what is muted (failures still raise Python exceptions)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _bundle_adjust(reconstruction, options: SfmOptions, fix_poses: bool, fix_intrinsics: bool,
                   principal_point: bool = False) -> None:
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    ba.ceres.loss_function_scale = options.refine_loss_scale_px
    ba.refine_focal_length = ba.refine_extra_params = not fix_intrinsics
    ba.refine_principal_point = principal_point and not fix_intrinsics
    ba.refine_rig_from_world = not fix_poses
    ba.ceres.solver_options.num_threads = options.mapper_threads
    with _stderr_silenced():
        pycolmap.bundle_adjustment(reconstruction, ba)


def refine(reconstruction, options: SfmOptions, fix_poses: bool, fix_intrinsics: bool):
    """Rounds of: drop observations over options.refine_max_error_px (and points seen at too small an
    angle), then bundle adjustment with a Cauchy loss; then the principal point question. Returns
    the refined model (a new object when the principal point was freed) and whether it was."""
    import pycolmap

    for _ in range(options.refine_rounds):
        pycolmap.ObservationManager(reconstruction).filter_all_points3D(options.refine_max_error_px,
                                                                        options.refine_min_angle_deg)
        _bundle_adjust(reconstruction, options, fix_poses, fix_intrinsics)
    if fix_intrinsics or options.refine_principal_point == "no":
        return reconstruction, False
    freed = pycolmap.Reconstruction(reconstruction)
    _bundle_adjust(freed, options, fix_poses, fix_intrinsics, principal_point=True)
    if options.refine_principal_point == "yes":
        return freed, True
    gain = 1 - freed.compute_mean_reprojection_error() / max(reconstruction.compute_mean_reprojection_error(), 1e-12)
    return (freed, True) if gain > PRINCIPAL_POINT_GAIN else (reconstruction, False)


def unregistered_reasons(names: list[str], registered: set[str], features: dict[str, int],
                         links: dict[str, dict[str, int]]) -> dict[str, str]:
    """Why each image missing from the model is missing."""
    reasons = {}
    for name in names:
        if name in registered:
            continue
        if features.get(name, 0) < _MIN_FEATURES:
            reasons[name] = f"{features.get(name, 0)} SIFT features"
        elif not links.get(name):
            reasons[name] = "no verified matches with any other image"
        else:
            to_model = {other: n for other, n in links[name].items() if other in registered}
            reasons[name] = (f"verified matches with {len(to_model)} registered images (best {max(to_model.values())} "
                             "inliers) but pose estimation failed" if to_model else
                             "matches only images outside the largest model")
    return reasons


def write_reconstruction(reconstruction, out: Path) -> None:
    """Text model written to a temporary folder, then swapped in (a crash leaves the old one)."""
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    reconstruction.write_text(tmp)
    old = out.with_name(out.name + ".old")
    if out.exists():
        os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def capture_masks_dir(images_dir: Path) -> Path | None:
    """A capture folder's masks/ beside its images/ (white = object), if it has one."""
    masks = images_dir.parent / "masks"
    return masks if images_dir.name == "images" and masks.is_dir() else None


def map_images(database: Path, working: WorkingImages, prior: SparseModel | None, poses: str,
               options: SfmOptions, scratch: Path, wide: bool = False):
    """The model of the matched database: triangulated at `prior`'s poses (poses='given'), else mapped
    (incremental, global, or hierarchical: overlapping pieces mapped incrementally and merged; the
    model with most registered images; `wide`: incremental mapping for views far apart). `scratch` is emptied and removed.
    Returns (pycolmap Reconstruction or None if mapping made no model, the mapper in words)."""
    import pycolmap

    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir()
    try:
        if poses == "given":
            triangulation = _incremental_options(options)
            triangulation.triangulation.ignore_two_view_tracks = False  # poses are known: two views suffice
            return pycolmap.triangulate_points(_model_from_database(database, prior), database, working.images_dir,
                                               scratch, options=triangulation), "triangulation (given poses)"
        fixed = prior is not None and options.fix_intrinsics
        if options.mapper == "global":
            models = pycolmap.global_mapping(database, working.images_dir, scratch, _global_options(fixed, options))
        else:
            hierarchy = None
            mapping = _incremental_options(options)
            if options.mapper == "hierarchical":
                hierarchy = _hierarchical_options(mapping, options)
                mapping = hierarchy.incremental_options  # a copy: the changes below go to the held one
            if wide:
                mapping.mapper.abs_pose_min_num_inliers = options.wide_baseline_pose_inliers
                # most correspondences between views 45 degrees apart are in two views only, and they
                # constrain the relative poses (octa:1: median / max rotation error 0.08 / 0.25 deg
                # against 0.10 / 0.55 without them)
                mapping.triangulation.ignore_two_view_tracks = False
            if fixed:
                mapping.ba_refine_focal_length = mapping.ba_refine_extra_params = False
            if hierarchy:
                clusters = hierarchy.clustering_options
                clusters.leaf_max_num_images = options.hierarchical_piece_images
                # COLMAP's overlap is 50 images whatever the piece size: pieces of 40 would each hold
                # most of a 160-photo walk
                clusters.image_overlap = max(2, options.hierarchical_piece_images // HIERARCHICAL_OVERLAP_FRACTION)
                models = _continued(database, working, mapping, scratch,
                                    pycolmap.hierarchical_mapping(database, working.images_dir, scratch, hierarchy))
            else:
                models = pycolmap.incremental_mapping(database, working.images_dir, scratch, mapping)
        best = max(models.values(), key=lambda m: (m.num_reg_images(), m.num_points3D())) if models else None
        return best, options.mapper
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _continued(database: Path, working: WorkingImages, mapping, scratch: Path, models: dict) -> dict:
    """The largest of the hierarchical mapper's `models`, mapped on incrementally (`mapping`) over the
    whole database: tracks triangulated again across the pieces, all bundle-adjusted together, and
    the images no merged piece holds tried again. COLMAP aligns each piece onto the others once, and
    which alignment it finds varies between runs, a fixed seed included (its workers' threads): on
    the 30-photo walk, pieces of 20, median / max rotation error after `refine` 0.45-0.56 / 1.9-10.4
    deg over ten runs of one database, 0.29 / 0.59 deg in each of them continued."""
    import pycolmap

    if not models:
        return models
    merged = max(models.values(), key=lambda m: (m.num_reg_images(), m.num_points3D()))
    (scratch / "merged").mkdir()
    merged.write(str(scratch / "merged"))
    (scratch / "continued").mkdir()
    continued = pycolmap.incremental_mapping(database, working.images_dir, scratch / "continued", mapping,
                                             input_path=str(scratch / "merged"))
    return continued or models


def _incremental_options(options: SfmOptions):
    """COLMAP's incremental mapper's options, seeded and on options.mapper_threads."""
    import pycolmap

    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.random_seed = mapping.mapper.random_seed = mapping.triangulation.random_seed = options.seed
    mapping.num_threads = mapping.mapper.num_threads = options.mapper_threads
    return mapping


def _hierarchical_options(mapping, options: SfmOptions):
    """COLMAP's hierarchical mapper's options around the incremental `mapping` (copied in): its pieces
    mapped side by side, as many as options.mapper_threads, and merged in the order they finish."""
    import pycolmap

    hierarchy = pycolmap.HierarchicalPipelineOptions()
    hierarchy.incremental_options = mapping
    hierarchy.num_threads = hierarchy.num_workers = options.mapper_threads
    return hierarchy


def _global_options(fixed_intrinsics: bool, options: SfmOptions):
    import pycolmap

    mapping = pycolmap.GlobalPipelineOptions()
    mapping.random_seed = mapping.mapper.random_seed = options.seed
    mapping.mapper.rotation_averaging.random_seed = mapping.mapper.global_positioning.random_seed = options.seed
    mapping.num_threads = mapping.mapper.num_threads = options.mapper_threads
    if fixed_intrinsics:
        mapping.mapper.bundle_adjustment.refine_focal_length = False
        mapping.mapper.bundle_adjustment.refine_extra_params = False
    return mapping


def _global_fallback(database: Path, working: WorkingImages, incremental, fixed: bool, scratch: Path,
                     options: SfmOptions):
    """The global model of `database` with the cameras held at `incremental`'s intrinsics (or the
    given ones, `fixed`), if it registers more photos than `incremental` and agrees with it: on the
    photos both registered (at least 3), relative rotations within GLOBAL_AGREEMENT_DEG. Else None.
    `scratch` is emptied and removed."""
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    try:
        return _agreeing_global_model(database, working, incremental, fixed, scratch, options)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _agreeing_global_model(database: Path, working: WorkingImages, incremental, fixed: bool, scratch: Path,
                           options: SfmOptions):
    import pycolmap

    from capture.colmap import from_pycolmap

    from .evaluate import pose_errors

    copy = scratch / "database.db"
    shutil.copy(database, copy)
    if not fixed:  # the incremental model's self-calibration, held: a narrow view cannot also fit focal lengths
        db = pycolmap.Database.open(copy)
        try:
            by_image = {im.name: im.camera_id for im in incremental.images.values() if im.has_pose}
            for image in db.read_all_images():
                if image.name in by_image:
                    camera = incremental.cameras[by_image[image.name]]
                    stored = db.read_camera(image.camera_id)
                    if stored.model == camera.model:
                        stored.params, stored.has_prior_focal_length = camera.params, True
                        db.update_camera(stored)
        finally:
            db.close()
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3  # a fallback that finds no model is an answer, not an error to print
    try:
        models = pycolmap.global_mapping(copy, working.images_dir, scratch / "models", _global_options(True, options))
    finally:
        pycolmap.logging.minloglevel = level
    if not models:
        return None
    model = max(models.values(), key=lambda m: (m.num_reg_images(), m.num_points3D()))
    if model.num_reg_images() <= incremental.num_reg_images():
        return None
    agreement = pose_errors(from_pycolmap(model), from_pycolmap(incremental))
    if agreement["registered"] < 3 or agreement["relative_rotation_deg"]["max"] > GLOBAL_AGREEMENT_DEG:
        return None
    # incremental mapping continued from it: every match triangulated again, two-view tracks included
    # (they are what links the photos incremental mapping could not chain), then global bundle
    # adjustment (dinoSparseRing, known intrinsics: median rotation error 2.9 -> 2.0 deg, 0.84 after refine)
    (scratch / "global_model").mkdir()
    model.write(str(scratch / "global_model"))
    continued = _incremental_options(options)
    continued.ba_refine_focal_length = continued.ba_refine_extra_params = False
    continued.triangulation.ignore_two_view_tracks = False
    (scratch / "continued").mkdir()
    models = pycolmap.incremental_mapping(copy, working.images_dir, scratch / "continued", continued,
                                          input_path=str(scratch / "global_model"))
    best = max(models.values(), key=lambda m: (m.num_reg_images(), m.num_points3D())) if models else None
    return best if best is not None and best.num_reg_images() >= model.num_reg_images() else model


def run_sfm(images_dir, names: list[str], out_dir, prior: SparseModel | None = None, poses: str = "estimate",
            ordered: bool = False, options: SfmOptions | None = None, progress: bool = True) -> dict:
    """Calibrate `names` in `images_dir` into `out_dir`/model (COLMAP text), whose images are the
    working images in `out_dir`/images (see ingest); `out_dir`/database.db keeps features and matches.
    The steps, each its own function: ingest, extract_features, match_features, map_images, refine.
    poses='given' triangulates with `prior`'s intrinsics and poses; 'estimate' runs SfM (seeding
    intrinsics from `prior` when there is one). Returns statistics."""
    options = options or SfmOptions()
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    if poses == "given" and prior is None:
        raise ValueError("poses='given' needs a prior model with the poses")
    working = ingest(images_dir, names, out_dir, options.max_image_size, options.strict,
                     capture_masks_dir(images_dir) if options.feature_masks else None, options.screen_photos,
                     backdrop_masks=options.feature_masks and options.backdrop_masks)
    _check_readable(images_dir, working)
    plans = camera_plans(working, prior, options.camera_model)
    quiet_colmap()
    # the poses of a prior are only real with poses="given" (estimation passes placeholders)
    matcher = choose_matcher(len(working.names), ordered, poses == "given", options)
    if matcher == "spatial" and poses != "given":
        raise ValueError("matcher 'spatial' needs pose priors: a capture with poses, and --poses given")
    guided = guided_matching(plans, options)
    steps = tqdm(total=4, desc="sfm", unit="step", disable=not progress)
    database = out_dir / "database.db"
    wide = options.wide_baseline == "always"
    masks = working.masks_dir
    attempt = _calibrate(database, working, plans, prior, poses, matcher, guided, options, wide, out_dir, steps,
                         masks)
    # a narrow view self-calibrated with the default model's distortion: again without it (NARROW_VIEW_DEG),
    # kept if it registers more
    narrow_view = {"tried": False, "field_of_view_deg": _field_of_view_deg(attempt.model)}
    if (prior is None and attempt.registered < len(working.names) and options.camera_model == SfmOptions.camera_model
            and narrow_view["field_of_view_deg"] is not None and narrow_view["field_of_view_deg"] < NARROW_VIEW_DEG):
        _retry_progress(steps, "narrow view")
        pinhole = replace(options, camera_model="SIMPLE_PINHOLE")
        pinhole_plans = camera_plans(working, prior, pinhole.camera_model)
        retry = _calibrate(out_dir / "database.pinhole.db", working, pinhole_plans, prior, poses, matcher, guided,
                           pinhole, wide, out_dir, steps, masks)
        narrow_view.update(tried=True, kept=retry.registered > attempt.registered, registered_plain=attempt.registered,
                           registered_pinhole=retry.registered)
        if narrow_view["kept"]:
            attempt, options, plans = retry, pinhole, pinhole_plans
    # weak texture: a lower DoG threshold, only where features can be kept off the background (on a
    # backdrop's image noise it finds thousands); the backdrop's own features help the plain attempt
    # where the backdrop stands still in the world (dinoSparseRing: 7/16 with them, 3/16 without)
    weak_masks = working.masks_dir or working.backdrop_masks_dir
    weak_texture = {"tried": False}
    if (poses != "given" and weak_masks is not None and attempt.registered < len(working.names)
            and options.weak_texture_peak_threshold < options.peak_threshold):
        _retry_progress(steps, "weak texture")
        weak = replace(options, peak_threshold=options.weak_texture_peak_threshold)
        retry = _calibrate(out_dir / "database.weak.db", working, plans, prior, poses, matcher, guided, weak, wide,
                           out_dir, steps, weak_masks)
        weak_texture = {"tried": True, "kept": retry.registered > attempt.registered,
                        "registered_plain": attempt.registered, "registered_weak_texture": retry.registered}
        if weak_texture["kept"]:
            attempt, options, masks = retry, weak, weak_masks
    wide_baseline = {"tried": wide, "kept": wide}
    if (options.wide_baseline == "auto" and poses != "given"
            and attempt.registered < len(working.names)):
        _retry_progress(steps, "wide baseline")
        for tries in range(1, WIDE_BASELINE_TRIES + 1):
            if tries > 1:
                steps.total += 3  # features, matches, mapping once more
                steps.refresh()
            retry = _calibrate(out_dir / "database.wide.db", working, plans, prior, poses, matcher, guided,
                               replace(options, seed=options.seed + tries - 1), True, out_dir, steps, masks, tries)
            if retry.registered > attempt.registered:
                break
        wide_baseline = {"tried": True, "kept": retry.registered > attempt.registered, "tries": tries,
                         "registered_plain": attempt.registered, "registered_wide": retry.registered}
        if wide_baseline["kept"]:
            attempt = retry
    if attempt.model is None:
        raise _registration_failure(attempt.problem or f"SfM registered no images (mapper {options.mapper})",
                                    working, set(), attempt.features, attempt.links, prior)
    model, mapper_used, features, links = attempt.model, attempt.mapper, attempt.features, attempt.links

    steps.set_postfix_str("refinement")
    error_before = model.compute_mean_reprojection_error()
    model, principal_point = refine(model, options, fix_poses=poses == "given",
                                    fix_intrinsics=poses == "given" or (prior is not None and options.fix_intrinsics))
    write_reconstruction(model, out_dir / "model")
    _keep_database(attempt.database, database)
    steps.update()
    steps.close()

    registered = {im.name for im in model.images.values() if im.has_pose}
    if len(registered) < 2:
        raise _registration_failure(f"SfM registered {len(registered)} image(s); a model needs two", working,
                                    registered, features, links, prior)
    unregistered = {s["name"]: f"skipped: {s['reason']}" for s in working.skipped}
    unregistered.update({s["name"]: f"screened out: {s['reason']}" for s in working.screened})
    unregistered.update(unregistered_reasons(working.names, registered, features, links))
    return {
        "matcher": matcher, "guided_matching": guided, "mapper": mapper_used, "narrow_view": narrow_view,
        "weak_texture": weak_texture,
        "wide_baseline": wide_baseline, "global_fallback": attempt.global_fallback,
        "backdrop_masked": working.backdrop_masked,
        "options": asdict(options), "images": len(names), "registered": len(registered),
        "unregistered": unregistered, "skipped": working.skipped, "screened": working.screened,
        "screening_s": round(working.screening_s, 3),
        "working_images": str(working.images_dir), "masks": working.masks_dir is not None,
        "feature_masks": None if masks is None else masks.name,
        "camera_groups": _group_statistics(plans, working, options),
        "features_median": int(np.median(list(features.values()))),
        "verified_pairs": sum(len(v) for v in links.values()) // 2,
        "points3D": model.num_points3D(),
        "principal_point_refined": principal_point,
        "mean_track_length": float(model.compute_mean_track_length()),
        "reprojection_error_px": {"after_mapping": float(error_before),
                                  "after_refinement": float(model.compute_mean_reprojection_error())},
        "cameras": {int(cid): {"model": c.model.name, "params": [float(p) for p in c.params]}
                    for cid, c in model.cameras.items()},
    }


def _retry_progress(steps, what: str) -> None:
    """The progress bar of SfM again: ingest, features and matches done once, its own three steps to come."""
    steps.reset(total=7)
    steps.update(3)
    steps.set_description(f"sfm, {what}")


def _field_of_view_deg(model) -> float | None:
    """The widest horizontal field of view among the cameras of a pycolmap model's registered images
    (an unregistered device's camera keeps its prior), None without any."""
    if model is None:
        return None
    cameras = {im.camera_id for im in model.images.values() if im.has_pose}
    if not cameras:
        return None
    return max(float(np.degrees(2 * np.arctan(model.cameras[c].width / (2 * model.cameras[c].focal_length_x))))
               for c in cameras)


def _keep_database(kept: Path, database: Path) -> None:
    """The kept attempt's database (and its key) as `database`; the other attempts' removed."""
    if kept != database:  # the key last: a crash between leaves a database without one, made again
        database.with_suffix(".key").unlink(missing_ok=True)
        os.replace(kept, database)
        os.replace(kept.with_suffix(".key"), database.with_suffix(".key"))
    for other in ("database.pinhole", "database.weak", "database.wide"):
        for suffix in (".db", ".key"):
            (database.parent / (other + suffix)).unlink(missing_ok=True)


def _registration_failure(reason: str, working: WorkingImages, registered: set[str], features: dict[str, int],
                          links: dict[str, dict[str, int]], prior: SparseModel | None) -> CaptureFailure:
    """Why SfM made no model, each photo's part in it, and what to try (texture first where features
    are few, overlap where photos found no partner; a calibration where there is none)."""
    photos = unregistered_reasons(working.names, registered, features, links)
    photos.update({s["name"]: f"skipped: {s['reason']}" for s in working.skipped})
    featureless = sum(features.get(n, 0) < _MIN_FEATURES for n in working.names)
    steps = ["texture", "overlap"] if featureless * 2 >= len(working.names) else ["overlap", "texture"]
    steps += ["backdrop"] + ([] if prior is not None else ["calibration"])
    return CaptureFailure("sfm", reason, photos, steps)


@dataclass
class _Attempt:
    model: object | None   # pycolmap.Reconstruction; None: no model (`problem` says why, if known)
    mapper: str
    features: dict[str, int]
    links: dict[str, dict[str, int]]
    problem: str | None = None
    global_fallback: dict = field(default_factory=lambda: {"tried": False})
    database: Path | None = None  # its features and matches

    @property
    def registered(self) -> int:
        return self.model.num_reg_images() if self.model is not None else 0


def _calibrate(database: Path, working: WorkingImages, plans: list[CameraPlan], prior: SparseModel | None,
               poses: str, matcher: str, guided: bool, options: SfmOptions, wide: bool, out_dir: Path,
               steps, masks_dir: Path | None, attempt: int = 1) -> _Attempt:
    """Features (off `masks_dir`'s 0s) and matches in `database`, and the mapped (or triangulated)
    model; `wide`: affine-adapted SIFT and options.wide_baseline_pose_inliers. The database is kept
    with the key of what made it (its `.key` file): a run resumed after a crash maps again but does
    not extract and match again (`attempt` counts the tries of one setting, each matched afresh at
    its own seed)."""
    key = digest.of({"images": digest.files_digest(working.images_dir, working.names),
                     "masks": masks_dir and digest.folder_digest(masks_dir), "plans": repr(plans),
                     "options": asdict(options), "affine": wide, "matcher": matcher, "guided": guided,
                     "priors": [(n, p.R.tolist(), p.t.tolist()) for _, n, _, p in prior.images] if matcher == "spatial" else None,
                     "try": attempt})
    stamp = database.with_suffix(".key")
    if database.is_file() and stamp.is_file() and stamp.read_text() == key:  # kept across a crash
        steps.update(2)
    else:
        stamp.unlink(missing_ok=True)
        partial = database.with_name(database.name + ".partial")  # a crash leaves no half-filled database
        partial.unlink(missing_ok=True)
        steps.set_postfix_str("affine SIFT" if wide else "SIFT")
        extract_features(partial, working, plans, options, affine=wide, masks_dir=masks_dir)
        if matcher == "spatial":
            _write_pose_priors(partial, prior)
        steps.update()
        steps.set_postfix_str(f"{matcher} matching")
        match_features(partial, matcher, guided, options)
        fsync(partial)
        os.replace(partial, database)
        write_text(stamp, key)
        steps.update()
    features, links = database_statistics(database)
    # with given poses, matches only add sparse points (MVS has a fallback)
    problem = _match_problem(features, links) if poses != "given" else None
    steps.set_postfix_str("triangulation" if poses == "given" else f"{options.mapper} mapping")
    model, mapper = (None, options.mapper) if problem else map_images(
        database, working, prior, poses, options, out_dir / "mapping", wide)
    mapper += ", wide baseline" if wide else ""
    global_fallback = {"tried": False}
    registered = model.num_reg_images() if model is not None else 0
    if (options.global_fallback and options.mapper == "incremental" and poses != "given"
            and len(working.names) > registered >= GLOBAL_MIN_SHARE * len(working.names)):
        steps.set_postfix_str("global mapping")
        rescued = _global_fallback(database, working, model, prior is not None and options.fix_intrinsics,
                                   out_dir / "mapping_global", options)
        global_fallback = {"tried": True, "kept": rescued is not None, "registered_incremental": registered,
                           "registered_global": None if rescued is None else rescued.num_reg_images()}
        if rescued is not None:
            model, mapper = rescued, mapper + ", then global (agreeing)"
    steps.update()
    return _Attempt(model, mapper, features, links, problem, global_fallback, database)


def _check_readable(images_dir: Path, working: WorkingImages) -> None:
    if len(working.names) >= 2:
        return
    skipped = ", ".join(f"{s['name']} ({s['reason']})" for s in working.skipped)
    raise CaptureError(f"{images_dir}: SfM needs at least two readable images, got {len(working.names)}"
                       + (f" ({', '.join(working.names)})" if working.names else "")
                       + (f"; unreadable or corrupt images: {skipped}" if skipped else ""))


def _group_statistics(plans: list[CameraPlan], working: WorkingImages, options: SfmOptions) -> list[dict]:
    """Per database camera: its device, working size, scale from the originals, focal prior and source,
    and the SIFT settings its size chose."""
    rows = []
    for plan in plans:
        first_octave, features = sift_settings(plan.camera.size, options)
        rows.append({"camera": plan.label, "images": len(plan.names), "size": list(plan.camera.size),
                     "scale": sorted({round(working.scale[n], 6) for n in plan.names}),
                     "focal_px": float(plan.camera.focal[0]), "focal_source": plan.focal_source,
                     "sift_first_octave": first_octave, "sift_max_features": features})
    return rows
