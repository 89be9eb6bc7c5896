"""Pose accuracy against ground truth: registered count, relative rotation and translation-direction
errors over all image pairs, and ATE after a similarity alignment. Images are matched by name.

Ground truth comes from a capture's COLMAP model (synthetic captures) or a Middlebury `*_par.txt`.
"""
from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np

from capture import Camera, CaptureError, Pose, SparseModel, rotation_angle_deg
from capture.colmap import Points3D
from capture.files import image_size

_DIRECTION_EPS = 1e-12  # a relative translation shorter than this has no direction


def read_middlebury(par_file, images_dir=None) -> SparseModel:
    """A Middlebury `*_par.txt` (`name k11..k33 r11..r33 t1 t2 t3`, P = K[R|t]) as a SparseModel.

    K is taken as given (their origin is the top-left; a half-pixel convention difference would only
    shift cx, cy by 0.5 and does not affect pose metrics). Image sizes come from the PNG headers in
    `images_dir` (default: the file's folder).
    """
    par_file = Path(par_file)
    folder = Path(images_dir) if images_dir else par_file.parent
    try:
        lines = par_file.read_text().split("\n")
    except FileNotFoundError:
        raise CaptureError(f"{par_file}: file not found") from None
    cameras, images = {}, []
    for number, line in enumerate(lines[1:], start=2):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 22:
            raise CaptureError(f"{par_file}:{number}: expected name + 21 numbers (K, R, t), got {len(tokens)} fields")
        try:
            values = np.array([float(x) for x in tokens[1:]])
        except ValueError:
            raise CaptureError(f"{par_file}:{number}: a K/R/t field is not a number") from None
        K, R, t = values[:9].reshape(3, 3), values[9:18].reshape(3, 3), values[18:]
        w, h = image_size(folder / tokens[0])
        cameras[len(cameras) + 1] = Camera.pinhole(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h)
        try:
            pose = Pose(R, t)
        except ValueError as e:
            raise CaptureError(f"{par_file}:{number}: R of {tokens[0]}: {e}") from None
        images.append((len(images) + 1, tokens[0], len(cameras), pose))
    if not images:
        raise CaptureError(f"{par_file}: no cameras")
    return SparseModel(cameras, images, Points3D())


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
