"""Per-frame choice of the reference views to interpolate, on the CPU (thesis §2.2.2.2).

Octahedral bundles descend the view-sphere tree (O(log n)) and weight the three views by the
barycentric coordinates of the hit (§2.2.2.3); unstructured bundles take the k nearest views by
angle around the object with Unstructured-Lumigraph-style weights.
"""
from __future__ import annotations

import numpy as np

from capture import Camera, Pose

from .bundle import Bundle
from .methods import RenderOptions, ulr_weights

_ANGLE_EPS = 1e-6  # radians: a candidate this close to the virtual direction takes all the weight
_SAME_PLACE = 0.01   # of the distance to the object: a view this close to a nearer-ranked one ...
_SAME_AXIS_DEG = 1.0 # ... looking the same way is a retake of it and takes no candidate's place
# Tighter than leave-one-out's near duplicates (photoimpostor.heldout.NEAR_DUPLICATE_*, 2 % / 3 deg) on
# purpose: a view dropped here is lost to every frame's candidates, so only a viewpoint shot again
# counts; a fold drops generously, since a near twin of the photo left out would hand it the answer.
# On the Middlebury rings' calibrations both find the same pair (templeSR0001/0011, 0 % / 0 deg) and
# nothing else: the next closest pairs are 14-21 % and 7.5-10.5 deg apart.


def nearest_by_angle(bundle: Bundle, pose: Pose, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k views whose directions from the object center are closest to the camera's,
    with ULR weights (methods.ulr_weights), the threshold angle the (k+1)-th view's."""
    d = pose.center - bundle.center
    d /= np.linalg.norm(d)
    dirs = bundle.view_centers() - bundle.center
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    angles = np.arccos(np.clip(dirs @ d, -1, 1))
    order = _without_retakes(bundle, np.argsort(angles, kind="stable"))
    k = min(k, len(order))
    ids = order[:k]
    a = angles[ids]
    thresh = angles[order[k]] if k < len(order) else a[-1] * 1.5 + 1e-3
    if a[0] < _ANGLE_EPS:
        w = (np.arange(k) == 0).astype(np.float64)
    else:
        w = ulr_weights(a, max(thresh, 1e-12))
    return ids, w / w.sum()


def _without_retakes(bundle: Bundle, order: np.ndarray) -> np.ndarray:
    """`order` without the views shot again from (almost) the place and direction of one before them
    (an exact duplicate, templeSparseRing's 0001 and 0011): they would add a candidate and no view."""
    retake = _retakes(bundle)
    if not retake.any():
        return order
    kept = []
    for i in order:
        if not retake[i, kept].any():
            kept.append(i)
    return np.array(kept, dtype=np.int64)


def _retakes(bundle: Bundle) -> np.ndarray:
    """(n, n) bool, built once per bundle: view i is a retake of view j (per frame, a loop over pairs
    cost 14 ms at 120 views)."""
    if "_retakes" not in bundle.__dict__:
        centres = bundle.view_centers()
        axes = np.array([v.pose.axis for v in bundle.views])
        scale = np.linalg.norm(centres - bundle.center, axis=1)
        near = np.linalg.norm(centres[:, None] - centres[None], axis=-1) < _SAME_PLACE * scale[None]
        same_way = axes @ axes.T > np.cos(np.radians(_SAME_AXIS_DEG))
        bundle.__dict__["_retakes"] = near & same_way & ~np.eye(len(centres), dtype=bool)
    return bundle.__dict__["_retakes"]


def candidate_views(bundle: Bundle, pose: Pose, k: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(view ids, per-frame weights), heaviest first (perpixel's early out takes the first candidate
    good enough). With a view sphere and k = 3, the sphere triangle's vertices."""
    sphere = bundle.view_sphere()
    if sphere is not None and k == 3:
        ids, w, _ = sphere.locate(pose.center - bundle.center)
        w = np.clip(w, 0, None)
        order = np.argsort(-w, kind="stable")
        return np.asarray(ids)[order], (w / w.sum())[order]
    return nearest_by_angle(bundle, pose, k)


def coarsest_lod(bundle: Bundle, camera: Camera, pose: Pose, pixels: float) -> int:
    """The proxy LOD (faces) to draw at (camera, pose): the coarsest whose measured mean error (its
    Chamfer distance to the source surface) projects under `pixels` at the object's nearest point;
    the finest where none does."""
    faces = sorted(p.faces for p in bundle.proxies)
    distance = max(float(np.linalg.norm(pose.center - np.asarray(bundle.center))) - bundle.radius,
                   1e-9 * bundle.radius)
    for f in faces:
        error = bundle.proxy(f).error.get("chamfer", np.inf) * 2 * bundle.radius  # fractions of the diagonal
        if camera.focal[0] * error / distance <= pixels:
            return f
    return faces[-1]


def frame_views(bundle: Bundle, pose: Pose, method: str, options: RenderOptions) -> tuple[np.ndarray, np.ndarray]:
    """The candidate reference views of a frame of `method` and their per-frame weights."""
    k = options.refine.candidates if method == "refine" else options.candidates
    if method == "vdtm" and options.vdtm.weights == "barycentric":
        if bundle.view_sphere_level is None:
            raise ValueError("vdtm.weights='barycentric' needs an octahedral bundle (baked from an octa:K layout)")
        k = 3
    return candidate_views(bundle, pose, k)


def uses_ulr(bundle: Bundle, options: RenderOptions) -> bool:
    """vdtm weighs per pixel by ULR (else by the frame's barycentric weights on the view sphere)."""
    if options.vdtm.weights == "auto":
        return bundle.view_sphere_level is None or options.candidates != 3
    return options.vdtm.weights == "ulr"
