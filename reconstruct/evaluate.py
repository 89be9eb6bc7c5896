"""Pose accuracy against ground truth: registered count, relative rotation and translation-direction
errors over all image pairs, and ATE after a similarity alignment. Images are matched by name.

Ground truth comes from a capture's COLMAP model (synthetic captures) or any calibration file
capture.calibration reads (a Middlebury `*_par.txt`, a COLMAP text or binary model, a transforms.json).
"""
from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np

from capture import CaptureError, Pose, SparseModel, rotation_angle_deg

_DIRECTION_EPS = 1e-12  # a relative translation shorter than this has no direction


def _poses(model: SparseModel) -> dict[str, Pose]:
    return {name: pose for _, name, _, pose in model.images}


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimizing sum |dst - (s R src + t)|^2 (Umeyama 1991); (N, 3) points."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var = (a ** 2).sum() / len(src)
    if var < 1e-300:
        raise ValueError("similarity alignment needs at least two distinct camera centers")
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / var)
    return s, R, mu_d - s * R @ mu_s


def pose_errors(estimate: SparseModel, truth: SparseModel) -> dict:
    """All pose figures of `estimate` against `truth` (images matched by name)."""
    est, gt = _poses(estimate), _poses(truth)
    common = sorted(set(est) & set(gt))
    out = {"images": len(gt), "registered": len(common), "unregistered": sorted(set(gt) - set(est))}
    if len(common) < 2:
        return out
    rot, direction = [], []
    for a, b in combinations(common, 2):
        rel_e, rel_g = est[b] @ est[a].inverse(), gt[b] @ gt[a].inverse()
        rot.append(rotation_angle_deg(rel_e.R, rel_g.R))
        te, tg = rel_e.t, rel_g.t
        ne, ng = np.linalg.norm(te), np.linalg.norm(tg)
        if ne > _DIRECTION_EPS and ng > _DIRECTION_EPS:  # atan2 stays accurate for tiny angles
            direction.append(float(np.degrees(np.arctan2(np.linalg.norm(np.cross(te, tg)), te @ tg))))
    ce = np.array([est[n].center for n in common])
    cg = np.array([gt[n].center for n in common])
    s, R, t = umeyama(ce, cg)
    residual = np.linalg.norm(cg - (s * ce @ R.T + t), axis=1)
    extent = float(np.linalg.norm(cg.max(0) - cg.min(0)))
    out.update({
        "relative_rotation_deg": {"median": float(np.median(rot)), "max": float(np.max(rot))},
        "relative_translation_direction_deg": ({"median": float(np.median(direction)), "max": float(np.max(direction))}
                                               if direction else None),
        "ate": {"rmse": float(np.sqrt(np.mean(residual ** 2))), "max": float(residual.max()),
                "rmse_fraction_of_extent": float(np.sqrt(np.mean(residual ** 2)) / extent) if extent > 0 else None,
                "scale": s},
    })
    return out


def similarity_to_truth(estimate: SparseModel, truth: SparseModel) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) taking the estimate's world into the truth's, from the common camera centres."""
    est, gt = _poses(estimate), _poses(truth)
    common = sorted(set(est) & set(gt))
    if len(common) < 3:
        raise ValueError(f"aligning to the truth needs 3 common cameras, found {len(common)}")
    return umeyama(np.array([est[n].center for n in common]), np.array([gt[n].center for n in common]))


def depth_errors(work, truth_capture, scale: float, tolerance: float = 0.01, stereo_only: bool = False) -> dict:
    """Depth maps of `work` (depth/<stem>.npy) against the GT depth of the same views, on the GT
    object pixels; estimated depth is multiplied by `scale` (the similarity's, 1 for given poses).
    Invalid pixels (0) count against the valid fraction and the within-tolerance fraction.
    stereo_only: judge the consistency-filtered MVS depth (mvs/filtered/) instead of the reference depth."""
    from capture import read_capture

    from capture.files import read_npy

    from .mvs import filtered_depth_path

    estimate = read_capture(work)
    per_view, pooled, object_pixels, valid_pixels, within = {}, [], 0, 0, 0
    for view in estimate:
        stereo = filtered_depth_path(work, view.name)
        if not (stereo.is_file() if stereo_only else view.has("depth")):
            continue
        depth = read_npy(stereo, (view.camera.height, view.camera.width)) if stereo_only else view.depth
        gt_view = truth_capture[view.name]
        gt = gt_view.depth
        mask = (gt_view.mask > 0) if gt_view.has("mask") else gt > 0
        mask &= gt > 0
        d = depth.astype(np.float64) * scale
        valid = mask & (d > 0)
        relative = np.abs(d[valid] - gt[valid]) / gt[valid]
        n_obj, n_valid, n_within = int(mask.sum()), int(valid.sum()), int((relative <= tolerance).sum())
        per_view[view.name] = {"valid": n_valid / max(n_obj, 1), "within_tolerance": n_within / max(n_obj, 1),
                               "median_abs_relative": float(np.median(relative)) if n_valid else None}
        pooled.append(relative)
        object_pixels, valid_pixels, within = object_pixels + n_obj, valid_pixels + n_valid, within + n_within
    if not per_view:
        raise CaptureError(f"{work}: no depth maps to evaluate")
    pooled = np.concatenate(pooled)
    return {"views": len(per_view), "tolerance": tolerance, "scale": scale,
            "median_abs_relative": float(np.median(pooled)) if len(pooled) else None,
            "valid": valid_pixels / max(object_pixels, 1), "within_tolerance": within / max(object_pixels, 1),
            "worst_view_valid": min(v["valid"] for v in per_view.values()), "per_view": per_view}


def mesh_errors(mesh, truth_mesh, samples: int = 100_000, thresholds=(0.005, 0.01)) -> dict:
    """Accuracy (estimate -> truth), completeness (truth -> estimate) and their mean, the Chamfer
    distance, as fractions of the truth's bounding-box diagonal; precision/recall: the fraction of
    each side's samples within each threshold (same unit). `mesh` already in the truth's frame."""
    from capture.mesh import surface_samples

    diagonal = truth_mesh.diagonal
    est_points, _ = surface_samples(mesh, samples, seed=2)
    gt_points, _ = surface_samples(truth_mesh, samples, seed=3)
    to_truth = truth_mesh.raycasting_scene().compute_distance(est_points.astype(np.float32)).numpy() / diagonal
    to_estimate = mesh.raycasting_scene().compute_distance(gt_points.astype(np.float32)).numpy() / diagonal
    return {"triangles": len(mesh.faces), "accuracy_mean": float(to_truth.mean()),
            "accuracy_median": float(np.median(to_truth)), "completeness_mean": float(to_estimate.mean()),
            "completeness_median": float(np.median(to_estimate)),
            "chamfer": float((to_truth.mean() + to_estimate.mean()) / 2),
            **{f"precision_{t}": float((to_truth <= t).mean()) for t in thresholds},
            **{f"recall_{t}": float((to_estimate <= t).mean()) for t in thresholds}}


def read_truth(path, names: list[str]) -> tuple[SparseModel, object | None]:
    """Ground truth for the images `names` of an estimate: a capture folder (poses, and a Capture with
    depth and gt/mesh.ply when it is synthetic) or a calibration with poses (capture.calibration: a
    Middlebury *_par.txt, a COLMAP model, a transforms.json), its entries named after the `names` they
    match, and every other entry kept (the estimate's unregistered images)."""
    from capture import read_capture, read_model
    from capture.calibration import read_calibration

    path = Path(path)
    if (path / "sparse").is_dir() and (path / "images").is_dir():
        return read_model(path / "sparse"), read_capture(path)
    calibration = read_calibration(path)
    if not calibration.has_poses:
        raise CaptureError(f"{path}: intrinsics only; ground truth needs poses")
    return calibration.model(names), None


def mask_errors(work, truth_capture) -> dict:
    """IoU of the masks of `work` (masks/<stem>.png, given or estimated) against the truth's, per view
    (views with a GT mask of the same size), with the worst and the mean."""
    from capture import read_capture

    from .masks import mask_iou

    per_view = {}
    for view in read_capture(work):
        if not view.has("mask") or view.name not in truth_capture.names or not truth_capture[view.name].has("mask"):
            continue
        truth = truth_capture[view.name].mask
        if truth.shape == view.mask.shape:
            per_view[view.name] = mask_iou(view.mask, truth)
    if not per_view:
        return {}
    return {"iou_min": min(per_view.values()), "iou_mean": float(np.mean(list(per_view.values()))),
            "per_view": per_view}


def evaluate_reconstruction(work, truth) -> dict:
    """Every figure `work` can be judged on against `truth` (see read_truth): poses always; depth and
    mesh, closed-surface, proxy and mask accuracy when the truth is a synthetic capture (GT depth,
    gt/mesh.ply, masks/)."""
    from capture import read_model
    from capture.mesh import Mesh, read_mesh

    work = Path(work)
    estimate = read_model(work / "sparse")
    truth_model, truth_capture = read_truth(truth, [name for _, name, _, _ in estimate.images])
    out = {"poses": pose_errors(estimate, truth_model)}
    if truth_capture is None:
        return out
    s, R, t = similarity_to_truth(estimate, truth_model)
    out["alignment"] = {"scale": s}
    if any((work / "depth").glob("*.npy")):
        out["depth"] = depth_errors(work, truth_capture, s)
    gt_mesh_path = Path(truth) / "gt" / "mesh.ply"
    if gt_mesh_path.is_file():
        gt_mesh = read_mesh(gt_mesh_path)
        aligned = lambda m: Mesh(s * m.vertices @ R.T + t, m.faces)
        if (work / "mesh" / "dense.ply").is_file():
            out["mesh"] = mesh_errors(aligned(read_mesh(work / "mesh" / "dense.ply")), gt_mesh)
        if (work / "mesh" / "closed.ply").is_file():
            out["closed_surface"] = mesh_errors(aligned(read_mesh(work / "mesh" / "closed.ply")), gt_mesh)
            out["masks"] = mask_errors(work, truth_capture)
        if (work / "mesh" / "surface.ply").is_file():
            out["snapped_surface"] = mesh_errors(aligned(read_mesh(work / "mesh" / "surface.ply")), gt_mesh)
        out["proxy"] = {p.name: mesh_errors(aligned(read_mesh(p)), gt_mesh)
                        for p in sorted((work / "proxy").glob("*.ply"))}
    return out
