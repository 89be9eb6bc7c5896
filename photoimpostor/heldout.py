"""Held-out views to judge an impostor by: new cameras of a synthetic capture (its scene re-rendered
there, exact ground truth), or the photos themselves left out of the bundle one at a time
("virtual rephotography", Waechter et al. 2017).

A case is a camera and pose in the bundle's frame plus the image it must reproduce; `score` renders
every method at every case and compares inside the masks.
"""
from __future__ import annotations

import time

from dataclasses import dataclass, replace
from pathlib import Path, PurePosixPath

import numpy as np

from capture import Camera, CaptureError, Pose, SparseModel, read_capture, read_model, write_model
from capture.colmap import Points3D
from capture.files import contained, read_json
from capture.layouts import ViewSphere, poses_from_directions

METHODS = ("vdtm", "perpixel", "refine", "mesh", "texmesh")


@dataclass
class Case:
    name: str
    camera: Camera
    pose: Pose                 # in the bundle's frame
    image: np.ndarray          # (H, W, 3) float [0, 1], what the render must reproduce
    mask: np.ndarray           # (H, W) bool, the object in it
    depth_scale: float = 1.0   # bundle depth times this = the truth's depth units


def held_out_directions(count: int) -> np.ndarray:
    """Midpoints of octa:1 sphere edges (the level-2 vertices that are not level-1 ones), spread out:
    each is between two neighbouring views of an octa:1 capture."""
    mids = ViewSphere.octahedron(2).vertices[18:]
    return mids[np.linspace(0, len(mids) - 1, count).round().astype(int)]


def held_out_model(size: int, radius_fit: float, count: int, center, fov_deg: float = 50.0) -> SparseModel:
    """A COLMAP model of `count` square `size` pinhole cameras at held_out_directions, each framing a
    sphere of `radius_fit` about `center` (the benchmarks' and tests' held-out cameras of an octa:1
    capture)."""
    from sample_synthetic.synth import frame_distance

    camera = Camera.from_fov(size, size, fov_deg)
    poses = poses_from_directions(held_out_directions(count), frame_distance(radius_fit, camera), center)
    return SparseModel({1: camera}, [(i + 1, f"held_{i:02d}.png", 1, p) for i, p in enumerate(poses)], Points3D())


def between_views(directions: np.ndarray, count: int, neighbours: int = 4) -> np.ndarray:
    """`count` distinct unit directions midway between neighbouring capture directions (N, 3), among
    the midpoints at least half as far from every capture view as the farthest one, spread over the
    sphere (farthest-point order from that farthest one)."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    nearest = np.argsort(-(d @ d.T), axis=1)[:, 1:neighbours + 1]
    mids = (d[:, None] + d[nearest]).reshape(-1, 3)
    mids = mids[np.linalg.norm(mids, axis=1) > 1e-6]
    mids /= np.linalg.norm(mids, axis=1, keepdims=True)
    clearance = np.arccos(np.clip(mids @ d.T, -1, 1)).min(axis=1)
    keep = clearance >= 0.5 * clearance.max()
    mids, clearance = mids[keep], clearance[keep]
    picked = [int(np.argmax(clearance))]
    gap = np.arccos(np.clip(mids @ mids[picked[0]], -1, 1))
    while len(picked) < count and gap.max() > 1e-3:  # a duplicate midpoint is no new view
        picked.append(int(np.argmax(gap)))
        gap = np.minimum(gap, np.arccos(np.clip(mids @ mids[picked[-1]], -1, 1)))
    return mids[picked]


def held_out_cameras(camera: Camera, distance: float, directions: np.ndarray, center) -> SparseModel:
    poses = poses_from_directions(directions, distance, center)
    return SparseModel({1: camera}, [(i + 1, f"held_{i:02d}.png", 1, p) for i, p in enumerate(poses)], Points3D())


def synthetic_cases(capture_root, work, out, count: int = 8, references: list[str] | None = None,
                    progress: bool = False) -> list[Case]:
    """`count` new cameras midway between neighbouring views of the synthetic capture at `capture_root`
    (those named in `references`, the bundle's, when given), at its views' distance, rendered with its settings into `out` (the ground truth), and brought into the frame of
    the reconstruction `work` (the inverse of the similarity of its camera centres to the truth's);
    work=None keeps them in the capture's frame."""
    from reconstruct.evaluate import similarity_to_truth
    from sample_synthetic.synth import synthesize

    capture_root, out = Path(capture_root), Path(out)
    synth, center = synthetic_truth(capture_root)
    truth = read_capture(capture_root)
    distance = float(np.median([np.linalg.norm(v.pose.center - center) for v in truth]))
    camera = truth[0].camera.to_pinhole()
    # by name: the bundle lists its views in SfM's image order, which varies from run to run, and
    # between_views breaks its ties (octahedral layouts are full of them) by order
    around = [truth[n] for n in sorted(references)] if references else sorted(truth, key=lambda v: v.name)
    directions = between_views(np.array([v.pose.center - center for v in around]), count)
    write_model(out / "cameras", held_out_cameras(camera, distance, directions, center))
    rendered = synthesize(out / "truth", replace(synth, cameras=str(out / "cameras")), progress=progress)
    if work is None:
        return [Case(v.name, v.camera, v.pose, v.image / 255.0, v.mask) for v in rendered]
    s, R, t = similarity_to_truth(read_model(Path(work) / "sparse"), truth.sparse_model())
    cases = []
    for v in rendered:
        # x_cam = R_c (s R x + t) + t_c = s (R_c R x + (R_c t + t_c) / s)
        pose = Pose(v.pose.R @ R, (v.pose.R @ t + v.pose.t) / s)
        cases.append(Case(v.name, v.camera, pose, v.image / 255.0, v.mask, s))
    return cases


def synthetic_truth(capture_root):
    """What re-renders a synthetic capture's scene at new cameras: its SynthSettings (capture.json's
    "settings", as sample_synthetic wrote them) and its scene's centre (gt/scene.json's
    "bounding_center"); a CaptureError naming the file and field that is missing or wrong. It reads
    two small files: a capture can be checked with it before any work."""
    from sample_synthetic.synth import SynthSettings

    meta_path, scene_path = Path(capture_root) / "capture.json", Path(capture_root) / "gt" / "scene.json"
    why = "the capture has gt/mesh.ply, so it is judged as a synthetic capture, its scene re-rendered"
    meta = read_json(meta_path) if meta_path.is_file() else {}
    settings = meta.get("settings") if isinstance(meta, dict) else None
    if not isinstance(settings, dict) or not isinstance(settings.get("scene"), str):
        raise CaptureError(f"{meta_path}: no field 'settings' with the 'scene' that made the capture ({why}; "
                           "made by `photoimpostor synth`, or remove gt/ to judge it as photographs)")
    try:
        synth = SynthSettings(**_synth_fields(settings))
    except (TypeError, ValueError, AttributeError) as e:  # a field of the wrong type or shape
        raise CaptureError(f"{meta_path}: field 'settings' does not describe a synthetic scene ({e})") from None
    scene = read_json(scene_path)
    try:
        center = np.asarray(scene["bounding_center"], np.float64).reshape(3)
    except (TypeError, ValueError, KeyError, OverflowError):  # missing, or not 3 numbers
        center = np.full(3, np.nan)
    if not np.isfinite(center).all():
        raise CaptureError(f"{scene_path}: field 'bounding_center' must be 3 finite numbers ({why})")
    return synth, center


def _synth_fields(settings: dict) -> dict:
    """SynthSettings keyword arguments from a capture.json 'settings' entry (what re-renders its scene)."""
    from sample_synthetic.render import Shading
    from sample_synthetic.synth import Photographic, SynthSettings

    known = set(SynthSettings.__dataclass_fields__)
    fields = {k: v for k, v in settings.items() if k in known and k not in ("shading", "photographic", "cameras")}
    if "size" in fields:
        fields["size"] = tuple(fields["size"])
    shading = settings.get("shading") or {}
    fields["shading"] = Shading(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in shading.items()
                                   if k in Shading.__dataclass_fields__})
    photographic = settings.get("photographic") or {}
    fields["photographic"] = Photographic(**{k: (tuple(v) if isinstance(v, list) else v)
                                             for k, v in photographic.items()})
    return fields


def write_cases(cases: list[Case], folder) -> Path:
    """The cases as a capture folder (images/, masks/, sparse/) in the bundle's frame, for the viewer."""
    from capture import Capture, View, write_capture

    views = [View(c.name, c.camera, c.pose, image=(np.clip(c.image, 0, 1) * 255 + 0.5).astype(np.uint8),
                  mask=c.mask) for c in cases]
    return write_capture(Capture(views, Points3D(), {"what": "held-out cameras and their images, bundle frame"}),
                         folder, kinds=("image", "mask"))


def score(bundle, cases: list[Case], rows: list[tuple[str, object]], backend: str = "gl") -> tuple[list[dict], dict]:
    """Render each (method, RenderOptions) row at every case; per-row mean figures (ms_per_frame: the
    render alone, compare_ms: the scoring) and per-case images."""
    from impostor.metrics import compare
    from impostor.render import render

    results, images = [], {}
    for method, options in rows:
        figures, lods, drawing, comparing = [], set(), 0.0, 0.0
        for case in cases:
            t0 = time.perf_counter()
            r = render(bundle, case.camera, case.pose, method, options, backend)
            t1 = time.perf_counter()
            lods.add(r.proxy_faces)
            truth_depth = np.where(case.mask, 1.0, 0.0)  # masks only: the truth's depth units do not matter here
            f = compare(case.image, truth_depth, r.color, np.where(r.depth > 0, 1.0, 0.0))
            figures.append({k: f[k] for k in ("psnr_interior", "ssim_interior", "psnr_union", "ssim_union", "iou")})
            images[(method, options.proxy_faces, case.name)] = (np.clip(r.color, 0, 1) * 255 + 0.5).astype(np.uint8)
            drawing, comparing = drawing + t1 - t0, comparing + time.perf_counter() - t1
        mean = {k: float(np.mean([f[k] for f in figures])) for k in figures[0]}
        results.append({"method": method, "proxy_faces": options.proxy_faces, "lods": sorted(lods - {None}),
                        **mean, "ms_per_frame": drawing * 1e3 / max(len(cases), 1),
                        "compare_ms": comparing * 1e3 / max(len(cases), 1),
                        "per_view": {c.name: f for c, f in zip(cases, figures)}})
    return results, images


def warm_up(bundle, case: Case, rows: list[tuple[str, object]]) -> None:
    """One frame of each row at a 16-pixel-wide `case` camera, untimed: llvmpipe compiles a shader at its
    first draw, and each row's proxy, shell and programs are uploaded at their first frame, which `score`
    would otherwise count as that row's frame time."""
    from impostor.render import render

    camera = case.camera.scaled(16 / case.camera.width)
    for method, options in rows:
        render(bundle, camera, case.pose, method, options)


def proxy_label(row: dict) -> str:
    """The proxy a scored row drew: the LOD it asked for, else the ones drawn (tuned for the bundle, or
    the largest)."""
    if row["proxy_faces"] is not None:
        return f"{row['proxy_faces']}-face proxy"
    return f"{'/'.join(map(str, row['lods']))}-face proxy" if row["lods"] else "no proxy"


def farthest_cameras(centres: np.ndarray, count: int) -> list[int]:
    """Indices of `count` cameras spread over the capture (farthest-point order from the first)."""
    chosen = [0]
    distance = np.linalg.norm(centres - centres[0], axis=1)
    while len(chosen) < min(count, len(centres)):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(centres - centres[chosen[-1]], axis=1))
    return chosen


NEAR_DUPLICATE_DISTANCE = 0.02  # of the median camera distance to the cameras' centroid
NEAR_DUPLICATE_DEG = 3.0         # between viewing axes
# Looser than the renderer's retakes (impostor.views._SAME_PLACE, _SAME_AXIS_DEG: 1 % / 1 deg) on
# purpose: a photo kept beside its near twin left out would score the twin, not a new view, while one
# left out too many costs a fold a reference; the renderer drops only a viewpoint shot again, since
# every view it drops is a candidate lost to every frame.


def near_duplicates(poses: list[Pose], index: int) -> list[int]:
    """The other cameras at (almost) the same place looking (almost) the same way as poses[index]:
    a photo retaken there (templeSparseRing's 0001 and 0011 are one viewpoint) would make leaving
    one out measure nothing."""
    centres = np.array([p.center for p in poses])
    scale = float(np.median(np.linalg.norm(centres - centres.mean(axis=0), axis=1)))
    axes = np.array([p.axis for p in poses])
    close = np.linalg.norm(centres - centres[index], axis=1) < NEAR_DUPLICATE_DISTANCE * scale
    aligned = axes @ axes[index] > np.cos(np.radians(NEAR_DUPLICATE_DEG))
    return [int(i) for i in np.flatnonzero(close & aligned) if i != index]


CEILING_VISIBILITY = 0.03  # of the bundle's radius: a reference sees a point within this of its depth (3x the
                           # renderers' slack: an upper bound should not lose pixels to depth noise)


def selection_ceiling(bundle, case: Case, depth: np.ndarray) -> dict:
    """What the best per-pixel choice among the bundle's reference colours could reach at `case`
    through the case's own reference depth (H, W): each object pixel takes, of the references that see
    its point, the colour closest to the truth. An oracle (it looks at the answer) and an upper bound on
    any method that picks one reference per pixel with geometry this good; what it misses, geometry
    and the lighting that differs between the photos cost, not the renderer."""
    from capture.geometry import depth_to_points, project_points, sample_bilinear

    object_pixels = case.mask & (depth > 0)
    points = depth_to_points(case.camera, case.pose, np.where(object_pixels, depth, 0))[object_pixels]
    truth = case.image[object_pixels]
    best = np.full(len(points), np.inf)
    for view in bundle.views:
        uv, z = project_points(view.camera, view.pose, points)
        seen = np.abs(sample_bilinear(view.depth, uv) - z) < CEILING_VISIBILITY * bundle.radius
        error = np.mean((sample_bilinear(view.color, uv) / 255.0 - truth) ** 2, axis=-1)
        best = np.where(seen & (error < best), error, best)
    covered = np.isfinite(best)
    mse = float(best[covered].mean()) if covered.any() else float("nan")
    return {"psnr_interior": float(10 * np.log10(1 / max(mse, 1e-12))), "covered": float(covered.mean())}


def fold_folder(work, name: str) -> Path:
    """work/leave_one_out/<the photo's name without extension, / as __>: the folder a fold's bundle is
    baked into (and emptied first, so the name must not lead to the folder itself or above it)."""
    return contained(Path(work) / "leave_one_out", str(PurePosixPath(name).with_suffix("")).replace("/", "__"),
                     f"image name in {work}")


@dataclass(frozen=True)
class _FoldTask:
    work: str
    name: str
    exclude: tuple[str, ...]   # the photo and its near-duplicates, and photos not among the references
    held_out: tuple[str, ...]  # the photo and its near-duplicates: the texmesh baseline has every other photo
    rows: tuple                # (method, RenderOptions) pairs
    reference_scale: float = 1.0
    case_scale: float = 1.0    # the photo (and its render) at this much of its size
    ceiling: bool = True       # the selection ceiling measured too


def _fold(task: _FoldTask) -> tuple[dict, dict, tuple[list[dict], dict]]:
    """One leave-one-out fold, as an executor runs it: the bundle baked without the photo into its
    fold folder, scored at the photo's pose; (selection ceiling or None, seconds spent in each step:
    bake, upload, ceiling, render, compare; score()'s results and images)."""
    import shutil

    from impostor.bake import bake
    from impostor.gl import gl_renderer
    from impostor.texmesh import ATLAS_CACHE, TexmeshOptions

    t0 = time.perf_counter()
    view = read_capture(task.work)[task.name]
    case = _photo_case(view, task.case_scale)
    folder = fold_folder(task.work, task.name)
    shutil.rmtree(folder, ignore_errors=True)
    with_texmesh = any(method == "texmesh" for method, _ in task.rows)
    bundle = bake(task.work, folder, exclude=task.exclude, progress=False, reference_scale=task.reference_scale,
                  texmesh=TexmeshOptions() if with_texmesh else None, texmesh_exclude=task.held_out,
                  texmesh_cache=Path(task.work) / ATLAS_CACHE, check_refine=False)
    t1 = time.perf_counter()
    gl_renderer(bundle)  # the uploads and the shaders' compiling, timed apart from the frames
    warm_up(bundle, case, task.rows)
    t2 = time.perf_counter()
    ceiling = selection_ceiling(bundle, _photo_case(view), view.depth) if task.ceiling else None
    t3 = time.perf_counter()
    results, images = score(bundle, [case], list(task.rows))
    seconds = {"bake": t1 - t0, "upload": t2 - t1, "ceiling": t3 - t2, "render": sum(r["ms_per_frame"] for r in results) / 1e3,
               "compare": sum(r["compare_ms"] for r in results) / 1e3}
    return ceiling, {k: round(v, 3) for k, v in seconds.items()}, (results, images)


def fold_seconds(results: list[dict]) -> dict:
    """leave_one_out_cases' seconds per step (bake, upload, ceiling, render, compare), summed over its
    folds (the render and compare of every row)."""
    folds = [f["fold_s"] for f in results[0]["per_view"].values()] if results else []
    return {k: round(sum(f[k] for f in folds), 3) for k in (folds[0] if folds else {})}


def _photo_case(view, scale: float = 1.0) -> Case:
    """A photo as the truth at its calibrated pose: its undistorted colours inside its mask; at `scale` < 1,
    the photo resized (colours averaged over the pixels each covers, the mask where most of them are in)."""
    if scale == 1:
        return Case(view.name, view.camera, view.pose, view.image[..., :3] / 255.0, view.mask)
    import cv2

    camera = view.camera.scaled(scale)
    image = cv2.resize(view.image[..., :3].astype(np.float32) / 255.0, camera.size, interpolation=cv2.INTER_AREA)
    mask = None if view.mask is None else \
        cv2.resize(view.mask.astype(np.float32), camera.size, interpolation=cv2.INTER_AREA) > 0.5
    return Case(view.name, camera, view.pose, image.astype(np.float64), mask)


class TooFewViews(ValueError):
    """Leave-one-out cannot have the folds asked for among these reference views."""


def _reference_photos(capture) -> list:
    # by name: the model's image ids follow the order SfM ingested the photos in, which varies from run to run
    return sorted((v for v in capture if v.has("depth")), key=lambda v: v.name)


def spread_order(work) -> list[str]:
    """The names of `work`'s reference photos (those with depth) in farthest-point order of their camera
    centres from the first by name: the order leave-one-out picks its folds in. Among a prefix of it
    (leave_one_out_cases' `views`) the order is that prefix, so the same photos are picked."""
    references = _reference_photos(read_capture(work))
    order = farthest_cameras(np.array([v.pose.center for v in references]), len(references))
    return [references[i].name for i in order]


def leave_one_out_cases(work, folds: int, rows, progress: bool = False, first: int = 0, executor=None,
                        views: list[str] | None = None, reference_scale: float = 1.0, case_scale: float = 1.0,
                        ceiling: bool = True) -> tuple[list[Case], list[dict], dict]:
    """Virtual rephotography: for each of `folds` reference photos spread over the capture (from the
    `first`-th on in the spread order), a bundle baked from `work` without it and without its
    near-duplicates (no depth map, no colour of them) is rendered at its calibrated pose and compared
    with the undistorted photo inside its mask. `views`: the reference photos the bundles are made of
    (a bundle's own views; None: every photo with depth), the folds picked among them, stored at
    `reference_scale` of their size (impostor.bake); the photos judged (and the renders) at `case_scale`
    of theirs; `ceiling`: each fold's selection_ceiling measured too (at the photo's full size). The closed
    surface, the proxies and the other views' depth were made with every photo, so geometry still owes
    it a little; colour does not.
    Returns the cases and score()'s (results, images) pooled over the folds; each result's per-view
    figures carry that view's selection_ceiling and its fold's seconds per step (fold_s: bake, upload,
    ceiling, render, compare). One task per fold on `executor` (capture.runtime.executor;
    in process by default)."""
    from capture.runtime.executor import InProcess, Resources

    executor = executor or InProcess()
    work = Path(work)
    references = _reference_photos(read_capture(work))
    unknown = sorted(set(views or ()) - {v.name for v in references})
    if unknown:
        raise ValueError(f"leave-one-out: not reference photos of {work}: {', '.join(unknown)}")
    kept = {v.name for v in references} if views is None else set(views)
    left_out = tuple(v.name for v in references if v.name not in kept)
    references = [v for v in references if v.name in kept]
    if len(references) < 3:
        raise TooFewViews(f"--leave-one-out needs at least 3 reference views in {work}, found {len(references)}")
    if not 1 <= folds < len(references) - first:
        raise TooFewViews(f"--leave-one-out must be between 1 and {len(references) - 1 - first} here, got {folds}"
                         + (f" (folds from the {first + 1}th photo of the spread order on)" if first else ""))
    picked = farthest_cameras(np.array([v.pose.center for v in references]), first + folds)[first:]
    poses = [v.pose for v in references]
    cases, tasks, also_left_out = [], [], {}
    for i in picked:
        view = references[i]
        exclude = (view.name,) + tuple(references[j].name for j in near_duplicates(poses, i))
        if len(exclude) >= len(references) - 1:
            raise TooFewViews(f"--leave-one-out: {view.name} and its near-duplicates leave too few reference views")
        cases.append(_photo_case(view, case_scale))
        also_left_out[view.name] = list(exclude[1:])
        tasks.append(_FoldTask(str(work.resolve()), view.name, exclude + left_out, exclude, tuple(rows),
                               reference_scale, case_scale, ceiling))
    done = executor.map(_fold, tasks, Resources(cpus=1), "leave-one-out", progress)
    ceilings = {c.name: ceiling for c, (ceiling, _, _) in zip(cases, done)}
    seconds = {c.name: fold_s for c, (_, fold_s, _) in zip(cases, done)}
    per_fold = [scored for _, _, scored in done]
    images = {k: v for _, fold_images in per_fold for k, v in fold_images.items()}
    results = []
    for i, (method, options) in enumerate(rows):
        fold_rows = [fold[0][i] for fold in per_fold]
        keys = [k for k in fold_rows[0] if k not in ("method", "proxy_faces", "lods", "per_view")]
        results.append({"method": method, "proxy_faces": options.proxy_faces,
                        "lods": sorted({f for r in fold_rows for f in r["lods"]}),
                        **{k: float(np.mean([r[k] for r in fold_rows])) for k in keys},
                        **({"ceiling_psnr_interior": float(np.mean([ceilings[c.name]["psnr_interior"] for c in cases]))}
                           if ceiling else {}),
                        "per_view": {c.name: {**r["per_view"][c.name], "near_duplicates_left_out": also_left_out[c.name],
                                              **({"selection_ceiling": ceilings[c.name]} if ceiling else {}),
                                              "fold_s": seconds[c.name]}
                                     for c, r in zip(cases, fold_rows)}})
    return cases, results, images
