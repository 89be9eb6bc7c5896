"""`reconstruct`: capture or folder of photos -> WORK folder, as resumable stages.

WORK layout (what `photoimpostor bake` reads): sfm/ (database, model before undistortion),
images/ (undistorted), sparse/ (pinhole COLMAP text model), mvs/ (photometric depth and confidence
per view, filtered/ by multi-view consistency), masks/<stem>.png (given or estimated, every registered
image), mesh/closed.ply (the closed surface), depth/<stem>.npy and normals/<stem>.npy (the reference
depth: the closed surface refined photometrically), mesh/surface.ply (the closed surface snapped onto
the reference depth), mesh/dense.ply (TSDF fusion, textured), proxy/lod_<n>.ply (closed LODs of
mesh/surface.ply), report.json.

A stage is skipped when report.json records it done with the same key (a digest of its settings, the
contents of the files it reads — the photos, the capture's masks —, its code and the key of the stage
before it, capture.digest) and its outputs exist; each stage's entry says why it ran or was skipped. Every file is written atomically, so an
interrupted or failed run keeps what it finished; the depth stage resumes per view.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

from capture import CaptureError, SparseModel, artifact_path, digest, read_capture, read_model
from capture.files import folder_lock, read_json, remove_stale_temporaries, write_json
from capture.runtime.measure import PeakMemory

from .closure import MASK_MODES, ClosureOptions, close
from .failure import CaptureFailure
from .fusion import FusionOptions, fusion_stage
from .mvs import MvsOptions, coverage_views, depth_settings, depth_stage, filtered_depth_path, object_points
from .proxy import proxy_stage
from .reference import SURFACE, ReferenceOptions, reference_stage
from .sfm import SfmOptions, capture_masks_dir, run_sfm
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
    min_registered: float = 0.5       # of the photos SfM was given (screened ones aside): fewer registered
                                      # stops the reconstruction with what to try (the dino without its
                                      # intrinsics: 3 of 16, an 8 dB impostor of one side); 0: go on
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
        if self.proxy_error is not None and not self.proxy_error > 0:
            raise ValueError(f"--proxy-error must be a positive fraction of the diagonal, got {self.proxy_error}")
        if self.masks not in MASK_MODES:
            raise ValueError(f"masks must be one of {', '.join(MASK_MODES)}, got {self.masks!r}")
        if not 0 <= self.min_registered <= 1:
            raise ValueError(f"--min-registered must be a fraction in [0, 1], got {self.min_registered}")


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

    def run(self, name: str, parts: dict, outputs: list[Path], fn) -> tuple[str, dict]:
        """Run `fn() -> stats` unless the stage is up to date; returns (key, stats). `parts`: what the
        outputs depend on ("settings", "inputs": digests of the files read, "code": capture.digest.code_version
        of the stage's modules, "upstream": the key of the stage before); the key is their digest, and
        the report says, per stage, why it ran or was skipped (`why`)."""
        settings, key = parts.get("settings"), stage_key(parts)
        parts = {part: digest.of(value) for part, value in parts.items()}
        entry = self.data["stages"].get(name, {})
        missing = [str(p.relative_to(self.path.parent)) for p in outputs if not p.exists()]
        why = _why_run(entry, parts, key, missing)
        if why is None:
            entry.update({"skipped": True, "why": "up to date"})
            self.save()
            return key, entry.get("statistics", {})
        self.data["stages"][name] = {"key": key, "parts": parts, "status": "running", "why": why,
                                     "settings": settings}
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
        self.data["stages"][name] = {"key": key, "parts": parts, "status": "done", "skipped": False, "why": why,
                                     "settings": settings,
                                     "wall_s": round(time.perf_counter() - t0, 3),
                                     "peak_rss_mb": round(memory.peak / 2 ** 20, 1), "statistics": stats}
        self.save()
        return key, stats


def stage_key(parts: dict) -> str:
    """The key of a stage from what its outputs depend on (_Report.run's `parts`)."""
    return digest.of({part: digest.of(value) for part, value in parts.items()})


def _why_run(entry: dict, parts: dict, key: str, missing: list[str]) -> str | None:
    """Why a stage recorded as `entry` must run for `parts` (None: it is up to date)."""
    if not entry:
        return "not run before"
    if entry.get("key") != key:
        before = entry.get("parts", {})
        changed = [part for part, value in parts.items() if before.get(part) != value]
        return f"changed: {', '.join(changed) or 'the key'}"
    if entry.get("status") != "done":
        return f"the last run stopped in it ({entry.get('status')})"
    if missing:
        return f"outputs missing: {', '.join(missing[:3])}" + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
    return None


def reconstruct(source, work, options: ReconstructOptions | None = None, progress: bool = True,
                executor=None, after_stage=None) -> dict:
    """Run (or resume) every stage of `source` (see read_source) into the folder `work`; returns the
    report. The per-view depth runs on `executor` (capture.runtime.executor; in process by default).
    `after_stage(name, ran)`, when given, is called after each stage (ran: False where it was up to
    date): what only needs the stages so far can start beside the rest."""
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
    with folder_lock(work, f"photoimpostor reconstruct {source}"):
        return _reconstruct(src, Path(source), work, options, poses, progress, executor, after_stage)


def _reconstruct(src: Source, source: Path, work: Path, options: ReconstructOptions, poses: str, progress: bool,
                 executor, after_stage) -> dict:
    remove_stale_temporaries(work)  # a killed run's half-written files (the lock says no one else writes)
    report = _Report(work)
    t0 = time.perf_counter()
    report.data.update({"source": str(Path(source).resolve()), "poses": poses,
                        "images": len(src.names) + len(src.uncalibrated), "calibration": src.calibration,
                        "failure": None, "registered": None, "unregistered": dict(src.uncalibrated)})
    try:
        return _stages(src, work, options, poses, report, t0, progress, executor, after_stage)
    except CaptureFailure as failure:  # said in the report, with what was finished
        report.data["failure"] = failure.to_dict()
        report.save()
        failure.report = report.path
        raise


@dataclass
class _Run:
    """What the stages of one reconstruct call share: the source, WORK, the options, the poses and
    their prior, and the statistics of the stages run so far."""

    src: Source
    work: Path
    options: ReconstructOptions
    poses: str
    prior: SparseModel | None
    progress: bool
    executor: object
    report: "_Report"
    upstream: str = ""  # the key of the stage before
    key: str = ""       # the key of the stage running
    stats: dict = field(default_factory=dict)  # stage name -> its statistics
    views: list[str] | None = None

    @property
    def depth_views(self) -> list[str]:
        """The views depth is made for (mvs.coverage_views of the undistorted model's object points)."""
        if self.views is None:
            self.views = coverage_views(object_points(read_model(self.work / "sparse")), self.options.depth_views)
        return self.views


@dataclass(frozen=True)
class Stage:
    """One reconstruct stage, as the pipeline keys, skips and runs it: each function takes the _Run.
    `settings`: the options its outputs depend on; `inputs`: digests of the files it reads besides the
    stages' before it; `modules`: its code (capture.digest.code_version); `outputs`: what must exist
    for it to count as done; `run`: the stage's entry function, returning its statistics; `then`:
    what the pipeline does with them (a failure said before the next stage starts)."""

    name: str
    modules: tuple[str, ...]
    settings: Callable[[_Run], dict]
    outputs: Callable[[_Run], list[Path]]
    run: Callable[[_Run], dict]
    inputs: Callable[[_Run], dict | None] = lambda r: None
    then: Callable[[_Run, dict], None] = lambda r, stats: None


def _sfm_settings(r: _Run) -> dict:
    settings = {"poses": r.poses, "names": r.src.names, "prior": _model_digest(r.prior), **asdict(r.options.sfm)}
    if r.options.sfm.mapper != "hierarchical":  # its piece size changes nothing else: no reason to map again
        del settings["hierarchical_piece_images"]
    return settings


def _photos(r: _Run) -> dict:
    """The photos' contents (two phones' IMG_0001.jpg are other photos) and the masks SfM reads."""
    masks = capture_masks_dir(r.src.images_dir) if r.options.sfm.feature_masks else None
    return {"images": digest.files_digest(r.src.images_dir, r.src.names), "masks": masks and digest.folder_digest(masks)}


def _registered(r: _Run, stats: dict) -> None:
    """The registration in the report; a CaptureFailure where SfM registered fewer than
    options.min_registered of the photos it was given (an impostor of part of the object, judged on
    that part only, would read as a success)."""
    registered = stats.get("registered") or 0
    r.report.data["registered"] = registered
    r.report.data["unregistered"] = unregistered = {**r.src.uncalibrated, **(stats.get("unregistered") or {})}
    given = stats.get("images", registered) - len(stats.get("screened") or []) - len(stats.get("skipped") or [])
    if registered < r.options.min_registered * given:
        raise CaptureFailure("sfm", f"only {registered} of {given} photos registered, fewer than "
                             f"{r.options.min_registered:.0%} of them (`--min-registered 0` goes on with these)",
                             {n: why for n, why in unregistered.items() if not why.startswith("skipped")},
                             (["calibration"] if r.prior is None else []) + ["texture", "overlap"])


STAGES = (
    Stage("sfm", ("reconstruct.sfm", "reconstruct.ingest", "reconstruct.screen", "reconstruct.masks", "capture.colmap",
                  "capture.camera"),
          _sfm_settings, lambda r: [r.work / "sfm" / "model"],
          lambda r: run_sfm(r.src.images_dir, r.src.names, r.work / "sfm", r.prior, r.poses, r.src.ordered,
                            r.options.sfm, r.progress),
          inputs=_photos, then=_registered),
    Stage("undistort", ("reconstruct.undistort",), lambda r: {"max_size": r.options.dense_max_size},
          lambda r: [r.work / "sparse", r.work / "images"],
          lambda r: undistort(r.work / "sfm" / "images", r.work / "sfm" / "model", r.work, r.progress,
                              r.options.dense_max_size)),
    Stage("depth", ("reconstruct.mvs",), lambda r: depth_settings(r.depth_views, r.options.mvs),
          lambda r: [filtered_depth_path(r.work, n) for n in r.depth_views],
          lambda r: depth_stage(r.work, r.depth_views, r.options.mvs, r.key, r.progress, r.executor),
          then=lambda r, stats: _check_depth_found(stats, r.stats["sfm"], r.report)),
    Stage("closure", ("reconstruct.closure", "reconstruct.masks"),
          lambda r: {"masks": r.options.masks, **asdict(r.options.closure)},
          lambda r: [r.work / "mesh" / "closed.ply", r.work / "masks"],
          lambda r: close(r.work, r.depth_views, r.src.capture_root, r.options.masks, r.options.closure, r.progress),
          inputs=lambda r: {"masks": r.src.capture_root and digest.folder_digest(r.src.capture_root / "masks")}),
    Stage("reference", ("reconstruct.reference",),
          lambda r: {**asdict(r.options.reference), "mvs": asdict(r.options.mvs)},
          lambda r: [r.work / SURFACE] + [artifact_path(r.work, k, n) for n in r.depth_views for k in ("depth", "normals")],
          lambda r: reference_stage(r.work, r.depth_views, r.options.reference, r.options.mvs, r.progress)),
    Stage("fusion", ("reconstruct.fusion",), lambda r: asdict(r.options.fusion), lambda r: [r.work / "mesh" / "dense.ply"],
          lambda r: fusion_stage(r.work, r.depth_views, r.options.fusion, r.progress)),
    Stage("proxy", ("reconstruct.proxy",),
          lambda r: {"faces": list(r.options.proxy_faces), "error_budget": r.options.proxy_error,
                     "cut_by": "the masks' visual hull"},
          lambda r: [r.work / "proxy"],
          lambda r: proxy_stage(r.work, SURFACE, r.options.proxy_faces, r.options.proxy_error)),
)


def _stages(src: Source, work: Path, options: ReconstructOptions, poses: str, report: _Report, t0: float,
            progress: bool, executor, after_stage=None) -> dict:
    """Every stage of STAGES in order, each resumed where it is up to date (reconstruct)."""
    if options.masks == "estimate":  # judged without the capture's masks: SfM must not see them either
        options = replace(options, sfm=replace(options.sfm, feature_masks=False))
    if src.calibration is not None:  # a measured calibration beats SfM's self-calibration: kept as it is
        prior = src.prior
        options = replace(options, sfm=replace(options.sfm, fix_intrinsics=True))
    else:
        prior = src.prior if poses == "given" else _intrinsics_prior(src.prior, options.sfm.camera_model)
    r = _Run(src, work, options, poses, prior, progress, executor, report)
    for stage in STAGES:
        parts = {"settings": stage.settings(r), "inputs": stage.inputs(r),
                 "code": digest.code_version(*stage.modules), "upstream": r.upstream}
        r.key = stage_key(parts)
        r.upstream, r.stats[stage.name] = report.run(stage.name, parts, stage.outputs(r), lambda: stage.run(r))
        stage.then(r, r.stats[stage.name])
        if after_stage is not None:
            after_stage(stage.name, not report.data["stages"][stage.name].get("skipped"))
    stages = report.data["stages"]
    report.data["depth_views"] = r.depth_views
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
    return digest.of({"cameras": {k: [c.model, c.width, c.height, list(map(float, c.params))]
                                  for k, c in model.cameras.items()},
                      "images": [(i, n, c, None if p is None else [list(map(float, p.R.ravel())), list(map(float, p.t))])
                                 for i, n, c, p in model.images]})
