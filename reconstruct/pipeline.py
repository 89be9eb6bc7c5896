"""`reconstruct`: capture or folder of photos -> WORK folder, as resumable stages.

WORK layout (what `photoimpostor bake` reads): sfm/ (database, model before undistortion),
images/ (undistorted), sparse/ (pinhole COLMAP text model), mvs/ (photometric depth and confidence
per view, filtered/ by multi-view consistency), masks/<stem>.png (given or estimated, every registered
image), mesh/closed.ply (the closed surface), depth/<stem>.npy and normals/<stem>.npy (the reference
depth: the closed surface refined photometrically), mesh/surface.ply (the closed surface snapped onto
the reference depth), mesh/dense.ply (TSDF fusion, textured), proxy/lod_<n>.ply (closed LODs of
mesh/surface.ply), report.json.

A stage is skipped when report.json records it done with the same key (a hash of its settings and of
the keys of the stages before it) and its outputs exist. Every file is written atomically, so an
interrupted or failed run keeps what it finished; the depth stage resumes per view.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from capture import CaptureError, SparseModel, artifact_path, read_capture, read_model
from capture.files import read_json, write_json
from capture.measure import PeakMemory

from .closure import MASK_MODES, ClosureOptions, close
from .failure import CaptureFailure
from .fusion import FusionOptions, fusion_stage
from .mvs import MvsOptions, coverage_views, depth_settings, depth_stage, filtered_depth_path, object_points
from .proxy import proxy_stage
from .reference import SURFACE, ReferenceOptions, reference_stage
from .sfm import SfmOptions, run_sfm
from .undistort import undistort

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
POSES = ("auto", "given", "estimate")
DEFAULT_PROXY_FACES = (500, 2000, 8000)
REPORT = "report.json"


@dataclass
class ReconstructOptions:
    poses: str = "auto"               # auto: given when the source or calibration has poses
    calibration: str | None = None    # a calibration file or folder (capture.calibration): its cameras, and
                                      # its poses with poses='given'; its intrinsics are held fixed in SfM
    depth_views: int | None = None   # None: every registered image
    proxy_faces: tuple[int, ...] = DEFAULT_PROXY_FACES
    proxy_error: float | None = None  # also the smallest proxy within this Chamfer (fraction of the diagonal)
    masks: str = "auto"               # auto | given (the capture's masks/) | estimate
    dense_max_size: int | None = 1024 # longest side of the undistorted images (depth, reference views)
    sfm: SfmOptions = field(default_factory=SfmOptions)
    mvs: MvsOptions = field(default_factory=MvsOptions)
    closure: ClosureOptions = field(default_factory=ClosureOptions)
    reference: ReferenceOptions = field(default_factory=ReferenceOptions)
    fusion: FusionOptions = field(default_factory=FusionOptions)

    def __post_init__(self):
        if self.poses not in POSES:
            raise ValueError(f"poses must be one of {', '.join(POSES)}, got {self.poses!r}")
        if self.depth_views is not None and self.depth_views < 1:
            raise ValueError(f"depth_views must be at least 1, got {self.depth_views}")
        if self.masks not in MASK_MODES:
            raise ValueError(f"masks must be one of {', '.join(MASK_MODES)}, got {self.masks!r}")


@dataclass
class Source:
    """What to reconstruct: images (by name in `images_dir`) and their calibration, a capture's or a
    calibration file's (`prior`: cameras, and poses where `has_poses`); `capture_root`, the capture
    folder whose masks/ may be given; `calibration`, what the report says of a calibration file;
    `uncalibrated`, photos that file does not cover (left out, each with the reason)."""

    images_dir: Path
    names: list[str]
    prior: SparseModel | None
    ordered: bool
    has_poses: bool = False
    capture_root: Path | None = None
    calibration: dict | None = None
    uncalibrated: dict[str, str] = field(default_factory=dict)


def read_source(path, calibration=None) -> Source:
    """A capture folder (images/ + sparse/) or a plain folder of images (by extension), calibrated by
    `calibration` (a file or folder capture.calibration reads) when given, which wins over a capture's
    sparse/. The SfM stage decodes the images (reconstruct.ingest): an unreadable one is skipped with its
    reason in the report, or is an error naming it with SfmOptions(strict=True)."""
    from capture.calibration import read_calibration

    path = Path(path)
    if not path.is_dir():
        raise CaptureError(f"{path}: folder not found")
    capture_root, ordered, has_poses = None, False, False
    if (path / "sparse").is_dir() and (path / "images").is_dir():
        capture = read_capture(path)
        images_dir, names, prior = path / "images", capture.names, read_model(path / "sparse")
        ordered = str(capture.metadata.get("settings", {}).get("layout", "")).startswith("handheld")
        capture_root, has_poses = path, True
    else:
        images_dir, prior = path, None
        names = sorted(p.name for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    described, uncalibrated = None, {}
    if calibration is not None:
        known = read_calibration(calibration, images_dir)
        prior, missing = known.prior(names)
        has_poses, described = known.has_poses, known.describe()
        uncalibrated = {name: f"not in the calibration {Path(calibration).name}" for name in missing}
        names = [n for n in names if n not in uncalibrated]
    if len(names) < 2:
        raise CaptureError(f"{images_dir}: need at least two images, found {len(names)}"
                           + (f" ({', '.join(names)})" if names else "")
                           + (f"; {len(uncalibrated)} more not in the calibration" if uncalibrated else ""))
    return Source(images_dir, names, prior, ordered, has_poses, capture_root, described, uncalibrated)


class _Report:
    def __init__(self, work: Path):
        self.path = work / REPORT
        self.data = read_json(self.path) if self.path.is_file() else {}
        self.data.setdefault("stages", {})

    def save(self):
        write_json(self.path, self.data)

    def run(self, name: str, settings: dict, upstream: str, outputs: list[Path], fn) -> tuple[str, dict]:
        """Run `fn() -> stats` unless the stage is up to date; returns (key, stats)."""
        key = hashlib.sha256(json.dumps([settings, upstream], sort_keys=True, default=str).encode()).hexdigest()[:16]
        entry = self.data["stages"].get(name, {})
        if entry.get("key") == key and entry.get("status") == "done" and all(p.exists() for p in outputs):
            entry["skipped"] = True
            self.save()
            return key, entry.get("statistics", {})
        self.data["stages"][name] = {"key": key, "status": "running", "settings": settings}
        self.save()
        t0 = time.perf_counter()
        try:
            with PeakMemory() as memory:
                stats = fn()
        except Exception as e:
            self.data["stages"][name].update({"status": "failed", "error": str(e),
                                              "wall_s": round(time.perf_counter() - t0, 3)})
            self.save()
            raise
        self.data["stages"][name] = {"key": key, "status": "done", "skipped": False, "settings": settings,
                                     "wall_s": round(time.perf_counter() - t0, 3),
                                     "peak_rss_mb": round(memory.peak / 2 ** 20, 1), "statistics": stats}
        self.save()
        return key, stats


def reconstruct(source, work, options: ReconstructOptions | None = None, progress: bool = True,
                executor=None) -> dict:
    """Run (or resume) every stage of `source` (see read_source) into the folder `work`; returns the
    report. The per-view depth runs on `executor` (capture.executor; in process by default)."""
    options = options or ReconstructOptions()
    work = Path(work)
    src = read_source(source, options.calibration)
    poses = options.poses
    if poses == "auto":
        poses = "given" if src.has_poses else "estimate"
    if poses == "given" and not src.has_poses:
        raise CaptureError(f"{options.calibration}: --poses given needs poses, and this calibration has intrinsics "
                           "only" if options.calibration else
                           f"{source}: --poses given needs a capture folder with sparse/ (cameras and poses), "
                           "or a --calibration with poses")
    work.mkdir(parents=True, exist_ok=True)
    report = _Report(work)
    t0 = time.perf_counter()
    report.data.update({"source": str(Path(source).resolve()), "poses": poses,
                        "images": len(src.names) + len(src.uncalibrated), "calibration": src.calibration,
                        "failure": None, "registered": None, "unregistered": dict(src.uncalibrated)})
    try:
        return _stages(src, work, options, poses, report, t0, progress, executor)
    except CaptureFailure as failure:  # said in the report, with what was finished
        report.data["failure"] = failure.to_dict()
        report.save()
        failure.report = report.path
        raise


def _stages(src: Source, work: Path, options: ReconstructOptions, poses: str, report: _Report, t0: float,
            progress: bool, executor) -> dict:
    """Every stage in order, each resumed where it is up to date (reconstruct)."""
    if options.masks == "estimate":  # judged without the capture's masks: SfM must not see them either
        options = replace(options, sfm=replace(options.sfm, feature_masks=False))
    if src.calibration is not None:  # a measured calibration beats SfM's self-calibration: kept as it is
        prior = src.prior
        options = replace(options, sfm=replace(options.sfm, fix_intrinsics=True))
    else:
        prior = src.prior if poses == "given" else _intrinsics_prior(src.prior, options.sfm.camera_model)
    sfm_settings = {"poses": poses, "names": src.names, "prior": _model_digest(prior), **asdict(options.sfm)}
    if options.sfm.mapper != "hierarchical":  # its piece size changes nothing else: no reason to map again
        del sfm_settings["hierarchical_piece_images"]
    key, sfm_stats = report.run("sfm", sfm_settings, "", [work / "sfm" / "model"], lambda: run_sfm(
        src.images_dir, src.names, work / "sfm", prior, poses, src.ordered, options.sfm, progress))
    report.data["registered"] = sfm_stats.get("registered")
    report.data["unregistered"] = {**src.uncalibrated, **(sfm_stats.get("unregistered") or {})}
    key, _ = report.run("undistort", {"max_size": options.dense_max_size}, key, [work / "sparse", work / "images"],
                        lambda: undistort(work / "sfm" / "images", work / "sfm" / "model", work, progress,
                                          options.dense_max_size))

    names = coverage_views(object_points(read_model(work / "sparse")), options.depth_views)
    depth_outputs = [filtered_depth_path(work, n) for n in names]
    key, depth_stats = report.run("depth", depth_settings(names, options.mvs), key, depth_outputs,
                                  lambda: depth_stage(work, names, options.mvs, key, progress, executor))
    _check_depth_found(depth_stats, sfm_stats, report)

    capture_root = src.capture_root
    key, _ = report.run("closure", {"masks": options.masks, **asdict(options.closure)}, key,
                        [work / "mesh" / "closed.ply", work / "masks"],
                        lambda: close(work, names, capture_root, options.masks, options.closure, progress))
    key, _ = report.run("reference", {**asdict(options.reference), "mvs": asdict(options.mvs)}, key,
                        [work / SURFACE] + [artifact_path(work, k, n) for n in names for k in ("depth", "normals")],
                        lambda: reference_stage(work, names, options.reference, options.mvs, progress))
    key, _ = report.run("fusion", asdict(options.fusion), key, [work / "mesh" / "dense.ply"],
                        lambda: fusion_stage(work, names, options.fusion, progress))
    report.run("proxy", {"faces": list(options.proxy_faces), "error_budget": options.proxy_error,
                         "cut_by": "the masks' visual hull"}, key,
               [work / "proxy"], lambda: proxy_stage(work, SURFACE, options.proxy_faces, options.proxy_error))
    stages = report.data["stages"]
    report.data["depth_views"] = names
    report.data["wall_s"] = {"this_run": round(time.perf_counter() - t0, 3),
                             "stages_sum": round(sum(s.get("wall_s", 0) for s in stages.values()), 3)}
    report.save()
    return report.data


def _check_depth_found(depth_stats: dict, sfm_stats: dict, report: _Report) -> None:
    """A CaptureFailure at the depth stage when no view has any depth left: each view with what became of
    it, and what to try (more registered photos first, where SfM left many out)."""
    views = depth_stats.get("views", {})
    if any(v.get("valid", 0) > 0 for v in views.values()):
        return
    photos = {name: v.get("skipped") or (f"no depth survived: {100 * v.get('photometric_valid', 0):.1f} % from "
                                         "plane sweeping, none of it consistent with the other views")
              for name, v in views.items()}
    registered, images = sfm_stats.get("registered") or 0, report.data["images"]
    steps = (["registered_few", "overlap", "calibration"] if registered * 2 < images
             else ["texture", "overlap", "depth_planes"])
    raise CaptureFailure("depth", f"every depth map is empty ({registered} of {images} photos registered, "
                         f"{len(views)} swept)", photos, steps)


def _intrinsics_prior(prior: SparseModel | None, camera_model: str) -> SparseModel | None:
    """For pose estimation: the capture's intrinsics, converted to the SfM camera model, as the
    starting point (poses dropped; SfM refines the intrinsics unless told to fix them)."""
    if prior is None:
        return None
    from capture import Camera, Pose

    cameras = {}
    for cid, camera in prior.cameras.items():
        (fx, fy), (cx, cy) = camera.focal, camera.principal_point
        params = {"SIMPLE_PINHOLE": [(fx + fy) / 2, cx, cy], "PINHOLE": [fx, fy, cx, cy],
                  "SIMPLE_RADIAL": [(fx + fy) / 2, cx, cy, 0.0], "RADIAL": [(fx + fy) / 2, cx, cy, 0.0, 0.0],
                  "OPENCV": [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0]}.get(camera_model)
        if params is None:
            raise ValueError(f"camera model {camera_model!r} is not one of SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, "
                             "RADIAL, OPENCV")
        cameras[cid] = Camera(camera_model, camera.width, camera.height, params)
    unknown = Pose.identity()  # placeholder: estimation does not read prior poses
    return SparseModel(cameras, [(i, n, c, unknown) for i, n, c, _ in prior.images], prior.points)


def _model_digest(model: SparseModel | None) -> str | None:
    if model is None:
        return None
    text = json.dumps({"cameras": {k: [c.model, c.width, c.height, list(map(float, c.params))]
                                   for k, c in model.cameras.items()},
                       "images": [(i, n, c, None if p is None else [list(map(float, p.R.ravel())), list(map(float, p.t))])
                                  for i, n, c, p in model.images]})
    return hashlib.sha256(text.encode()).hexdigest()[:16]
