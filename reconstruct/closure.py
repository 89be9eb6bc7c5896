"""Closed-surface stage: the object's surface closed by construction, from free-space carving and a
truncated signed distance of the depth maps in one dense voxel grid, meshed by marching cubes.

Why not the fused TSDF mesh: it has holes wherever no depth map had valid depth, so proxies decimated
from it let rays through and `refine`'s inside tests fail. Here every voxel gets a value:
- free (+1, or its signed distance where that is positive) where at least `free_votes` views see
  through it: it projects onto known background (a mask's 0 or a uniform backdrop) or lies in front of
  that view's depth by more than the truncation; in views without a model of their background (a
  textured room, a forest), a pixel far from any depth of the object counts too, where those views
  make at least `empty_share` of the views that see into the voxel (MVS leaves holes in the object);
- otherwise, near a depth map's surface, the mean truncated signed distance (sub-voxel surface);
- otherwise inside (-1): space no view could carve is not free space (Kutulakos & Seitz 2000).
An object standing on a support (a turntable's cloth, a table, the ground) would be closed together
with it: the support plane, found by RANSAC among the depth points with every camera on one side and
(almost) nothing seen beyond it, is background where its pixels have the support's colour (the
object's bottom lies in the plane's band too) or lie outside the object's footprint in the plane
(where colour cannot tell them apart, the footprint alone decides); the band outside the footprint
and the half-space beyond the support's thickness (its points' scatter about the plane) are free
(`support_plane`, `SupportPlane.cleared`).
The grid is padded with free voxels, so the zero level set is closed; Lorensen marching cubes gives a
watertight 2-manifold mesh (checked). Space outside every view's frustum is free: no reference view
could texture it. Tensor shapes: depth (H, W) float32 camera z (0 invalid), background (H, W) bool.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from capture import Camera, CaptureError, Pose, depth_points
from capture.mesh import Mesh, outward

from .failure import CaptureFailure

_FRUSTUM_FRACTION = 0.8   # a depth point belongs to the object's region if this fraction of the views frame it
_REGION_PERCENTILE = 0.5  # per axis, of those points (outliers do not set the region)
_REGION_MARGIN = 0.08     # of the region's extent, added each side
_EMPTY_HOLE = 0.03        # of the image's smaller side: the radius of the closing that fills holes in the
                          # object's depth (up to about twice this across)
_EMPTY_CLEARANCE = 0.02   # ... and pixels this close to its depth are not empty
_EMPTY_SPECK = 0.02       # of the image's smaller side: pieces of that depth smaller than this squared are
                          # stray matches of the background within the object's depth range (hundreds in a
                          # 640x480 view of a room), which would keep the background around them from carving
_MAX_DEPTH_OUTSIDE = 0.75 # of the object's depth points: on the surface, half lie outside it (a level set through
                          # noise); 0.55-0.64 in the room's 320x240 and 640x480 views, 0.97 where carving ate it
_DEPTH_CHECK_POINTS = 3000  # of them per view, sampled
_CHUNK = 1 << 19          # points projected at once (memory ~ 200 bytes each)
_COARSE = 4               # coarse-to-fine factor of the occupancy grid
_PLANE_SAMPLE = 40_000    # depth points the support-plane RANSAC scores hypotheses on
_PLANE_HYPOTHESES = 3000  # planes through 3 random points
_PLANE_BAND = 0.02        # of the points' extent: a point this close to the plane is on it (cloth wrinkles,
                          # MVS noise); so is the object's bottom, which colour tells apart
_PLANE_THICKNESS_SPREADS = 3.0  # the support's thickness: this many robust spreads of its points' distances
_PLANE_THICKNESS_MIN = 0.05     # ... and at least this share of the band (a plane fitted to exact depth)
_PLANE_THICKNESS_MIN_POINTS = 100  # ... measured outside the object's footprint where that many are there
_PLANE_CORE = 1 / 3       # of the band: the points whose colours model the support's, outside the object's
_FOOTPRINT_PERCENTILE = 95  # footprint (this percentile of the in-plane distances of the points above it)
_PLANE_COLOUR_SHARE = 0.8 # the support's colour spread: this percentile of the core's distances to its median
_PLANE_KEY_FACTOR = 2.0   # a pixel in the band is the support's within this many spreads of its colour ...
_PLANE_KEY_MIN = 0.08     # ... and at least this distance (RGB in [0, 1]);
_PLANE_KEY_MAX = 0.5      # a wider key tells nothing apart (a forest floor, as varied as the trunk on it):
                          # such a plane is not used (on monstree it sliced through the trunk's foot)
_FOOTPRINT_HEIGHT = 0.1   # of the extent: the object's points this far above the band mark its footprint ...
_FOOTPRINT_CELL = 0.25    # ... on a grid of cells this fraction of the band wide, grown by one cell (by
                          # _FOOTPRINT_MARGIN where colour tells the support) ...
_FOOTPRINT_MIN_POINTS = 3 # ... each holding this many of them (a stray depth point above the table is no object)
_FOOTPRINT_MARGIN = 1.0  # of the band: where colour tells the support, its footprint is grown this much: a
                          # plinth or a sole lower than the band may jut out as far as the band is high
_FOOTPRINT_MAX_SHARE = 0.5  # a footprint holding more of the plane's points is the object's own face
_FOOTPRINT_MAX_TILT_DEG = 30.0  # ... and so is a plane farther than this from the cameras' up: a floor or a
                                # table is level, a facade (all cameras on one side too) upright
_PLANE_MIN_SHARE = 0.08   # a support holds at least this share of the depth points ...
_PLANE_MAX_BEYOND = 0.05  # ... and at most this share lies beyond it (a floor hides what is under it)
_PLANE_MIN_ABOVE = 0.05   # ... and at least this share on the cameras' side (the object)
_PLANE_CLEARANCE = 0.05   # of the extent: every camera this far on one side of the plane
_BEYOND_PENALTY = 5.0     # a hypothesis scores its inliers less this many times the points beyond it


@dataclass
class ClosureOptions:
    voxels: int = 200          # voxels along the longest side of the object's region
    truncation: float = 3.0    # signed-distance truncation, in voxels
    free_votes: int = 2        # views that must see through a voxel to carve it (one outlier cannot)
    empty_share: float = 0.3   # ... and, counting pixels far from the object's depth (no background model),
                               # this share of the views that see into it, the rest having depth at or in
                               # front of it: a torus's hole is seen through by the few views aimed through
                               # it (a majority, 0.5, kept it closed: mask IoU 0.72 in a room at 320x240);
                               # 0.35 passes 0.95 at 320x240 and 640x480 too, 0.2 and 0.4 at one of them
    smoothing: float = 1.0     # Gaussian sigma of the field, in voxels: without it, depth noise leaves
                               # hundreds of tiny handles (genus 490 on the torus) that decimation folds
                               # into self-intersections; at 1 voxel the torus comes out of genus 1
    keep_component: float = 0.05  # drop closed components smaller than this fraction of the largest
    support_plane: bool = True    # find the plane the object stands on and carve it away (see support_plane)

    def __post_init__(self):
        if self.voxels < 16:
            raise ValueError(f"closure voxels must be at least 16, got {self.voxels}")
        if self.truncation < 1:
            raise ValueError(f"closure truncation must be at least 1 voxel, got {self.truncation}")
        if self.smoothing < 0:
            raise ValueError(f"closure smoothing must be non-negative, got {self.smoothing}")
        if self.free_votes < 1:
            raise ValueError(f"closure free_votes must be at least 1, got {self.free_votes}")
        if not 0 < self.empty_share <= 1:
            raise ValueError(f"closure empty_share must be in (0, 1], got {self.empty_share}")


@dataclass
class DepthView:
    """What carving needs of one view: camera, pose, depth and the pixels known to be background."""

    name: str
    camera: Camera
    pose: Pose
    depth: np.ndarray
    background: np.ndarray | None = None
    image: np.ndarray | None = None  # (H, W, 3) uint8: tells the support's colour from the object's
    empty_sees_through: bool = False  # no model of this view's background (a textured room, a forest):
                                      # its pixels far from any depth of the object see through (_field_at)
    empty: np.ndarray | None = None   # (H, W) bool: those pixels (set by close_surface)


def estimated_view(view, depth: np.ndarray) -> DepthView:
    """What carving needs of a capture view (reconstruct's WORK folder) with masks estimated: its
    uniform backdrop if it has one (masks.backdrop), else its pixels far from the object's depth."""
    from .masks import backdrop

    background = backdrop(view.image, depth)
    return DepthView(view.name, view.camera, view.pose, depth, background, view.image,
                     empty_sees_through=background is None)


def _project(view: DepthView, X: np.ndarray):
    """Pixel (row, col) of world points X (N, 3), camera z, and whether they land in the image."""
    x = X @ view.pose.R.T + view.pose.t
    z = x[:, 2]
    K = view.camera.K
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * x[:, 0] / z + K[0, 2]
        v = K[1, 1] * x[:, 1] / z + K[1, 2]
    inside = (z > 0) & (u >= 0) & (v >= 0) & (u < view.camera.width) & (v < view.camera.height)
    col = np.where(inside, u, 0).astype(np.int64)
    row = np.where(inside, v, 0).astype(np.int64)
    return row, col, z, inside


def _depth_points(views: list[DepthView], samples_per_view: int = 20_000) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) world points, a random sample of every view's valid depth pixels, and their (N, 3) RGB
    in [0, 1] (None unless every view has its image)."""
    rng = np.random.default_rng(0)
    chunks, colours = [], []
    for view in views:
        v, u = np.nonzero(view.depth > 0)
        if len(v) == 0:
            continue
        pick = rng.choice(len(v), size=min(len(v), samples_per_view), replace=False)
        chunks.append(depth_points(view.camera, view.pose, view.depth, (v[pick], u[pick])))
        if view.image is not None:
            colours.append(view.image[v[pick], u[pick], :3] / 255.0)
    if not chunks:
        raise CaptureFailure("closure", "no depth is left inside the masks: no object to close",
                             next_steps=["masks", "backdrop"])
    return np.concatenate(chunks), np.concatenate(colours) if len(colours) == len(chunks) else None


@dataclass(frozen=True)
class SupportPlane:
    """The plane n.X + offset = 0 the object stands on, n towards the cameras. Within `band` of it a
    point is the support's if its colour (RGB in [0, 1]) lies within `key` of `colour`, or if it lies
    outside the object's footprint, or in it within `thickness` of the plane where no colour is known
    (every band point when neither is known); farther than `thickness` under it, it is hidden by the
    support."""

    normal: np.ndarray
    offset: float
    band: float
    # how far the support's own points scatter about the plane (at most `band`): nothing of the object
    # lies farther under it, and where colour cannot tell, a point in the footprint this close is the support's
    thickness: float
    colour: np.ndarray | None = None
    key: float = 0.0
    footprint: Footprint | None = None  # where the object meets the plane (None: nothing stands on it)

    def distance(self, X: np.ndarray) -> np.ndarray:
        return X @ self.normal + self.offset

    def cleared(self, X: np.ndarray) -> np.ndarray:
        """(N,) bool: points X (N, 3) no object can occupy: under the support's thickness, or in the
        band outside the object's footprint (where there is one)."""
        d = self.distance(X)
        off = np.abs(d) <= self.band
        off &= ~self.footprint.contains(X) if self.footprint is not None else False
        return off | (d < -self.thickness)

    def support(self, X: np.ndarray, rgb: np.ndarray | None) -> np.ndarray:
        """(N,) bool: points X (N, 3) with colours rgb (N, 3) or None that are the support or beyond it:
        cleared, or in the band and of the support's colour, or in its thickness where no colour is known
        (every band point when neither a colour nor a footprint is known)."""
        if self.colour is not None and rgb is not None:
            on = (np.abs(self.distance(X)) <= self.band) & (np.linalg.norm(rgb - self.colour, axis=1) < self.key)
        else:
            on = np.abs(self.distance(X)) <= (self.band if self.footprint is None else self.thickness)
        return on | self.cleared(X)

    def to_dict(self) -> dict:
        return {"normal": self.normal.tolist(), "offset": self.offset, "band": self.band, "thickness": self.thickness,
                "colour": None if self.colour is None else self.colour.tolist(), "colour_key": self.key,
                "footprint_area": None if self.footprint is None else self.footprint.area}


@dataclass
class Footprint:
    """Where the object meets its support: cells of a grid in the plane (axes `axes` (2, 3), cell
    `cell` wide from `origin` (2,)) under the object's points just above the plane's band."""

    axes: np.ndarray
    origin: np.ndarray
    cell: float
    cells: np.ndarray  # (rows, cols) bool

    @classmethod
    def of(cls, points: np.ndarray, normal: np.ndarray, cell: float, grow: float) -> "Footprint":
        """The footprint of points (N, 3): cells with _FOOTPRINT_MIN_POINTS of them, closed over the
        gaps of the sampling, grown by `grow` (world units)."""
        import cv2

        helper = np.eye(3)[np.argmin(np.abs(normal))]
        e1 = np.cross(normal, helper)
        e1 /= np.linalg.norm(e1)
        axes = np.stack([e1, np.cross(normal, e1)])
        uv = points @ axes.T
        pad = grow + 2 * cell
        origin = uv.min(0) - pad
        shape = np.ceil((uv.max(0) + pad - origin) / cell).astype(int) + 1
        ij = ((uv - origin) / cell).astype(int)
        counts = np.zeros(shape, np.int32)
        np.add.at(counts, (ij[:, 0], ij[:, 1]), 1)
        cells = (counts >= _FOOTPRINT_MIN_POINTS).astype(np.uint8)
        cells = cv2.morphologyEx(cells, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        r = max(1, int(np.ceil(grow / cell)))
        cells = cv2.dilate(cells, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        return cls(axes, origin, cell, cells > 0)

    @property
    def area(self) -> float:
        return float(self.cells.sum() * self.cell ** 2)

    def contains(self, X: np.ndarray) -> np.ndarray:
        ij = np.floor((X @ self.axes.T - self.origin) / self.cell).astype(np.int64)
        ok = (ij >= 0).all(1) & (ij[:, 0] < self.cells.shape[0]) & (ij[:, 1] < self.cells.shape[1])
        out = np.zeros(len(X), bool)
        out[ok] = self.cells[ij[ok, 0], ij[ok, 1]]
        return out


def support_plane(points: np.ndarray, centres: np.ndarray, colours: np.ndarray | None = None,
                  up: np.ndarray | None = None) -> tuple[SupportPlane | None, dict]:
    """The support the object stands on, or None: among planes through 3 depth points with every camera
    centre (M, 3) at least _PLANE_CLEARANCE of the extent on one side, the one holding the most points
    (N, 3) within the band, less _BEYOND_PENALTY times those beyond it; kept if it holds at least
    _PLANE_MIN_SHARE of them, hides at most _PLANE_MAX_BEYOND and leaves _PLANE_MIN_ABOVE for the
    object, and, with colours, if they tell the support from the object (a key within _PLANE_KEY_MAX);
    where they do not, only a level plane (within _FOOTPRINT_MAX_TILT_DEG of the cameras' `up`) is kept,
    bounded by the object's footprint alone. Either way its band is the support's outside the footprint.
    A sphere of cameras around the object (no support) leaves no one-sided plane through it.
    The support's colour is modelled on the colours (N, 3) of the points nearest the plane outside
    the object's footprint (the object's bottom lies in the band too, often as much of it)."""
    rng = np.random.default_rng(0)
    lo, hi = np.percentile(points, [_REGION_PERCENTILE, 100 - _REGION_PERCENTILE], axis=0)
    extent = float(np.linalg.norm(hi - lo))
    band = _PLANE_BAND * extent
    sample = points[rng.choice(len(points), size=min(len(points), _PLANE_SAMPLE), replace=False)]
    a, b, c = (sample[rng.integers(len(sample), size=_PLANE_HYPOTHESES)] for _ in range(3))
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    usable = length > 1e-12 * extent ** 2
    normals = normals[usable] / length[usable, None]
    offsets = -np.einsum("ij,ij->i", normals, a[usable])
    side = centres @ normals.T + offsets                     # (M, hypotheses)
    flip = np.where(side.mean(0) < 0, -1.0, 1.0)
    normals, offsets, side = normals * flip[:, None], offsets * flip, side * flip
    one_sided = side.min(0) > _PLANE_CLEARANCE * extent
    best, best_score = None, -np.inf
    for k in np.nonzero(one_sided)[0]:
        d = sample @ normals[k] + offsets[k]
        score = np.count_nonzero(np.abs(d) < band) - _BEYOND_PENALTY * np.count_nonzero(d < -band)
        if score > best_score:
            best, best_score = k, score
    if best is None:
        return None, {"found": False, "reason": "no plane has every camera on one side"}
    normal, offset = normals[best], float(offsets[best])
    d = points @ normal + offset
    on = np.abs(d) < band
    # least squares on the inliers (the centroid and the smallest principal axis), kept towards the cameras
    centroid = points[on].mean(0)
    refined = np.linalg.svd(points[on] - centroid, full_matrices=False)[2][-1]
    refined = refined if refined @ normal > 0 else -refined
    if (centres @ refined - refined @ centroid).min() > _PLANE_CLEARANCE * extent:
        normal, offset = refined, float(-refined @ centroid)
        d = points @ normal + offset
    shares = {"on": float(np.mean(np.abs(d) < band)), "beyond": float(np.mean(d < -band)),
              "above": float(np.mean(d >= band))}
    figures = {"share_on": shares["on"], "share_beyond": shares["beyond"], "share_above": shares["above"]}
    if shares["on"] < _PLANE_MIN_SHARE or shares["beyond"] > _PLANE_MAX_BEYOND or shares["above"] < _PLANE_MIN_ABOVE:
        return None, {"found": False, "reason": "the best one-sided plane is no support", **figures}
    colour = key = None
    if colours is not None:
        in_plane = points - np.outer(d, normal)
        above = in_plane[d >= band]
        centre = np.median(above, axis=0)
        radius = np.percentile(np.linalg.norm(above - centre, axis=1), _FOOTPRINT_PERCENTILE)
        core = (np.abs(d) < _PLANE_CORE * band) & (np.linalg.norm(in_plane - centre, axis=1) > radius)
        if not core.any():
            core = np.abs(d) < _PLANE_CORE * band
        colour = np.median(colours[core], axis=0)
        spread = np.percentile(np.linalg.norm(colours[core] - colour, axis=1), 100 * _PLANE_COLOUR_SHARE)
        key = max(_PLANE_KEY_FACTOR * float(spread), _PLANE_KEY_MIN)
    told_by_colour = colours is not None and key <= _PLANE_KEY_MAX
    if not told_by_colour:  # a table as textured as the object: geometry alone tells
        tilt = None if up is None else float(np.degrees(np.arccos(np.clip(normal @ up / np.linalg.norm(up), -1, 1))))
        figures["tilt_from_up_deg"] = tilt
        if tilt is None or tilt > _FOOTPRINT_MAX_TILT_DEG:
            return None, {"found": False, "reason": ("no colours tell it from the object" if key is None else
                                                     f"its colours (key {key:.2f}) do not tell it from the object")
                          + ", and it is no floor under it (" + ("no up known" if tilt is None else
                                                            f"{tilt:.0f} deg from the cameras' up") +
                          "): a face of the object, e.g. a facade", **figures}
    # the object's bottom lies in the band under its footprint only: outside it, the band is the support's
    # whatever its colour (the support's shading varies, and its pieces left there would be closed with the object)
    footprint, lifted = None, (d >= band) & (d < _FOOTPRINT_HEIGHT * extent)
    if lifted.any():
        grow = _FOOTPRINT_CELL if not told_by_colour else _FOOTPRINT_MARGIN
        footprint = Footprint.of(points[lifted], normal, _FOOTPRINT_CELL * band, grow * band)
        figures["footprint_share"] = float(footprint.contains(points[np.abs(d) < band]).mean())
        if figures["footprint_share"] > _FOOTPRINT_MAX_SHARE and not told_by_colour:
            return None, {"found": False, "reason": "colour cannot tell it from the object, and the object's "
                          "footprint covers most of it: the object's own face, not its support", **figures}
    elif not told_by_colour:
        return None, {"found": False, "reason": "nothing stands on it", **figures}
    if not told_by_colour:
        figures["bounded_by_footprint"] = (f"its colours (key {key:.2f}) do not tell it from the object"
                                           if colours is not None else "no colours")
        colour = key = None
    # the support's scatter (a robust spread, on the half-normal of the distances), of its band's points
    # outside the object's footprint: in it, the object's bottom and lower walls are in the band too
    on_band = np.abs(d) < band
    if footprint is not None:
        outside = on_band & ~footprint.contains(points)
        on_band = outside if outside.sum() >= _PLANE_THICKNESS_MIN_POINTS else on_band
    spread = 1.4826 * float(np.median(np.abs(d[on_band])))
    thickness = float(np.clip(_PLANE_THICKNESS_SPREADS * spread, _PLANE_THICKNESS_MIN * band, band))
    plane = SupportPlane(normal, offset, band, thickness, colour, 0.0 if key is None else key, footprint)
    return plane, {"found": True, **plane.to_dict(), **figures}


def object_region(points: np.ndarray, views: list[DepthView]) -> tuple[np.ndarray, np.ndarray]:
    """Box (lo, hi) around the object: depth points (N, 3) framed by most views (a background behind
    the object, seen by the views facing it, lies outside the others' frusta), trimmed and padded.
    "Most" is of the views the best-framed points have: close-ups frame only part of the object each,
    so no point of it is framed by every view."""
    framed = np.zeros(len(points))
    for view in views:
        framed += _project(view, points)[3]
    kept = points[framed >= _FRUSTUM_FRACTION * framed.max()]
    if len(kept) < 100:
        kept = points  # views that do not share a common field: fall back to every depth point
    lo = np.percentile(kept, _REGION_PERCENTILE, axis=0)
    hi = np.percentile(kept, 100 - _REGION_PERCENTILE, axis=0)
    pad = _REGION_MARGIN * (hi - lo).max()
    return lo - pad, hi + pad


def _object_depth(view: DepthView, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The view's depth of the object: (H, W) bool, its pixels whose depth lies inside the region
    (lo, hi) less the stray specks (_EMPTY_SPECK), and their world points (N, 3) in row-major order."""
    import cv2

    h, w = view.depth.shape
    v, u = np.nonzero(view.depth > 0)
    X = depth_points(view.camera, view.pose, view.depth, (v, u))
    within = np.all((X >= lo) & (X <= hi), axis=1)
    pixels = np.zeros((h, w), np.uint8)
    pixels[v[within], u[within]] = 1
    _, labels, stats, _ = cv2.connectedComponentsWithStats(pixels, connectivity=8)
    pieces = stats[:, cv2.CC_STAT_AREA] >= (_EMPTY_SPECK * min(h, w)) ** 2
    pieces[0] = False  # label 0: no depth
    kept = pieces[labels]
    return kept, X[kept[v, u]]


def _empty_pixels(object_depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels farther than _EMPTY_CLEARANCE (of the image's smaller side) from the
    object's depth (_object_depth), once that is closed with a disk of radius _EMPTY_HOLE (holes up
    to about twice that across filled): MVS leaves holes in the object (grazing limbs, weak texture)
    that must not carve it."""
    import cv2

    h, w = object_depth.shape
    r = max(1, int(round(_EMPTY_HOLE * min(h, w))))
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    near = cv2.morphologyEx(object_depth.astype(np.uint8), cv2.MORPH_CLOSE, disk)
    c = max(1, int(round(_EMPTY_CLEARANCE * min(h, w))))
    near = cv2.dilate(near, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * c + 1, 2 * c + 1)))
    return near == 0


def _field_at(views: list[DepthView], X: np.ndarray, trunc: float, options: ClosureOptions,
              plane: SupportPlane | None) -> np.ndarray:
    """The field's value (see the module docstring) at world points X (N, 3), in chunks."""
    out = np.empty(len(X), np.float32)
    for start in range(0, len(X), _CHUNK):
        P = X[start:start + _CHUNK]
        free = np.zeros(len(P), np.int32)
        empty = np.zeros(len(P), np.int32)
        covered = np.zeros(len(P), np.int32)
        framed = np.zeros(len(P), np.int32)
        sdf_sum = np.zeros(len(P))
        sdf_weight = np.zeros(len(P), np.int32)
        for view in views:
            row, col, z, inside = _project(view, P)
            d = np.where(inside, view.depth[row, col], 0).astype(np.float64)
            background = inside & (view.background[row, col] if view.background is not None else False)
            near = inside & ~background & (d > 0) & (np.abs(z - d) <= trunc)
            sees = background | (inside & (d > 0) & (z < d - trunc))
            free += sees
            open_ = inside & ~sees
            if view.empty is not None:  # one vote per view: a pixel with depth far behind is both
                is_empty = open_ & view.empty[row, col]
                empty += is_empty
                open_ &= ~is_empty
            covered += open_ & ~background & (d > 0)
            framed += inside
            sdf_sum += np.where(near, (d - z) / trunc, 0)
            sdf_weight += near
        sdf = np.where(sdf_weight > 0, sdf_sum / np.maximum(sdf_weight, 1), -1.0)
        # carved: outside, but a voxel just in front of a surface keeps its distance, or the level set
        # would be pulled inwards there (carving sets +1 on one side of it, never -1 on the other).
        # Where no view models its background, a pixel without depth is weaker evidence (the object has
        # MVS holes too): it carves only with a share of the views that see into the voxel, against
        # those whose depth lies at or in front of it: a voxel inside the object is covered in most
        # views, one in a hole of the object is seen through by the few views aimed through it.
        seen_into = free + empty
        carved = ((free >= options.free_votes) | (framed == 0)
                  | ((seen_into >= options.free_votes) & (seen_into >= options.empty_share * (seen_into + covered))))
        if plane is not None:
            carved |= plane.cleared(P)
        value = np.where(carved, np.where(sdf > 0, sdf, 1.0), sdf)
        out[start:start + len(P)] = value
    return out


def _centres(origin: np.ndarray, spacing: float, shape) -> np.ndarray:
    """(Z*Y*X, 3) world centres of a (Z, Y, X) grid, x varying fastest."""
    z, y, x = np.meshgrid(*(origin[k] + spacing * np.arange(shape[2 - k]) for k in (2, 1, 0)), indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], -1)


def occupancy_field(views: list[DepthView], lo: np.ndarray, hi: np.ndarray, options: ClosureOptions,
                    plane: SupportPlane | None = None):
    """Signed field (Z, Y, X) float32 on the voxel centres of the box: > 0 outside, < 0 inside; and
    the grid's origin (first centre) and spacing.

    Coarse to fine: the field is evaluated on a grid _COARSE times coarser, and at full resolution only
    in the coarse cells whose neighbourhood is not uniformly free or uniformly inside."""
    spacing = float((hi - lo).max()) / options.voxels
    coarse_shape = np.maximum(np.ceil((hi - lo) / (spacing * _COARSE)).astype(int), 2)[::-1]  # (Z, Y, X)
    origin = lo + 0.5 * spacing
    trunc = options.truncation * spacing
    coarse_origin = lo + 0.5 * spacing * _COARSE
    coarse = _field_at(views, _centres(coarse_origin, spacing * _COARSE, coarse_shape), trunc,
                       options, plane).reshape(coarse_shape)
    from scipy.ndimage import maximum_filter, minimum_filter

    uniform = (minimum_filter(coarse, 3, mode="nearest") == maximum_filter(coarse, 3, mode="nearest")) \
        & (np.abs(coarse) == 1)
    field = np.repeat(np.repeat(np.repeat(coarse, _COARSE, 0), _COARSE, 1), _COARSE, 2)
    mixed = ~np.repeat(np.repeat(np.repeat(uniform, _COARSE, 0), _COARSE, 1), _COARSE, 2)
    iz, iy, ix = np.nonzero(mixed)
    field[mixed] = _field_at(views, origin + spacing * np.stack([ix, iy, iz], -1), trunc, options, plane)
    return field, origin, spacing


def _carve(views: list[DepthView], lo: np.ndarray, hi: np.ndarray, options: ClosureOptions,
           plane: SupportPlane | None):
    """occupancy_field of the views, with pixels far from the object's depth seeing through in the
    views that have no background model; and what that carving did. Where it carved the object's own
    depth away (more than _MAX_DEPTH_OUTSIDE of those points outside the surface: MVS found too little
    of the object, e.g. in 160x120 views), such pixels count again by majority (empty_share 0.5)."""
    from scipy.ndimage import map_coordinates

    views, object_points = list(views), []
    for i, view in enumerate(views):
        if view.empty_sees_through:
            pixels, X = _object_depth(view, lo, hi)
            views[i] = replace(view, empty=_empty_pixels(pixels))
            object_points.append(X[np.random.default_rng(i).permutation(len(X))[:_DEPTH_CHECK_POINTS]])
    field, origin, spacing = occupancy_field(views, lo, hi, options, plane)
    if not object_points:
        return field, origin, spacing, {"empty_share": None}
    points = np.concatenate(object_points)
    outside = lambda f: float((map_coordinates(f, ((points - origin) / spacing)[:, ::-1].T, order=1,
                                               mode="nearest") > 0).mean()) if len(points) else 0.0
    carving = {"empty_share": options.empty_share, "object_depth_outside": outside(field)}
    if carving["object_depth_outside"] > _MAX_DEPTH_OUTSIDE and options.empty_share < 0.5:
        field, origin, spacing = occupancy_field(views, lo, hi, replace(options, empty_share=0.5), plane)
        carving.update(empty_share=0.5, object_depth_outside=outside(field),
                       retried=f"{carving['object_depth_outside']:.0%} of the object's depth points were carved "
                               f"outside at empty_share {options.empty_share}")
    return field, origin, spacing, carving


def close_surface(views: list[DepthView], options: ClosureOptions | None = None) -> tuple[Mesh, dict]:
    """The closed surface of the object the views' depth maps (and background pixels) describe."""
    from skimage.measure import marching_cubes

    options = options or ClosureOptions()
    points, colours = _depth_points(views)
    up = -np.mean([v.pose.R[1] for v in views], axis=0)  # image up is -y: photos are held upright
    plane, plane_stats = (support_plane(points, np.array([v.pose.center for v in views]), colours, up)
                          if options.support_plane else (None, {"found": False, "reason": "disabled"}))
    if plane is not None:
        views = [_without_support(view, plane) for view in views]
        points = points[~plane.support(points, colours)]
    lo, hi = object_region(points, views)
    field, origin, spacing, carving = _carve(views, lo, hi, options, plane)
    inside, surface = float((field < 0).mean()), float((np.abs(field) < 1).mean())
    if options.smoothing > 0:
        from scipy.ndimage import gaussian_filter

        field = gaussian_filter(field, options.smoothing, mode="nearest")
    padded = _solid(np.pad(field, 1, constant_values=1.0))  # free all around: the level set cannot leave the grid open
    if not (padded < 0).any():
        raise CaptureFailure("closure", "the views carved the whole region: no surface left to close (masks "
                             "or depth maps all background)", next_steps=["masks", "backdrop"])
    verts, faces, _, _ = marching_cubes(padded, level=0.0, spacing=(spacing,) * 3, allow_degenerate=False,
                                     method="lorensen")  # lewiner left non-manifold edges here
    verts = verts[:, ::-1] + (origin - spacing)  # (z, y, x) -> (x, y, z), undo the padding
    mesh = _largest_components(Mesh(verts, faces), options.keep_component)
    check = manifold_check(mesh)
    if not check["watertight"]:
        raise CaptureError(f"the closed surface is not watertight: {check}")
    return mesh, {"support_plane": plane_stats, "carving": carving, "region": [lo.tolist(), hi.tolist()], "voxel": spacing, "grid": list(field.shape[::-1]),
                  "inside_fraction": inside, "surface_fraction": surface,
                  "triangles": int(len(mesh.faces)), **check, "options": asdict(options)}


def _without_support(view: DepthView, plane: SupportPlane) -> DepthView:
    """The view with its pixels whose depth is the support's (see SupportPlane.support) made background."""
    v, u = np.nonzero(view.depth > 0)
    X = depth_points(view.camera, view.pose, view.depth, (v, u))
    background = np.zeros(view.depth.shape, bool) if view.background is None else view.background.copy()
    support = plane.support(X, None if view.image is None else view.image[v, u, :3] / 255.0)
    background[v[support], u[support]] = True
    return replace(view, background=background)


def _solid(field: np.ndarray) -> np.ndarray:
    """The field with its cavities filled: free space not connected to the grid's border (a pocket
    no view could reach) is inside, so the surface has no inner shells."""
    from scipy.ndimage import label

    labels, _ = label(field > 0)
    outside = labels == labels[0, 0, 0]
    return np.where(outside | (field <= 0), field, -field).astype(np.float32)


def _largest_components(mesh: Mesh, keep: float) -> Mesh:
    from capture.mesh import to_open3d

    m = to_open3d(mesh)
    clusters, counts, _ = m.cluster_connected_triangles()
    clusters, counts = np.asarray(clusters), np.asarray(counts)
    m.remove_triangles_by_mask(~(counts >= keep * counts.max())[clusters])
    m.remove_unreferenced_vertices()
    return outward(Mesh(np.asarray(m.vertices), np.asarray(m.triangles))).with_normals()


def manifold_check(mesh: Mesh, self_intersection: bool = False) -> dict:
    """Open3D's topology checks: every edge shared by exactly two triangles (no boundary, no fins),
    every vertex a single fan; optionally no self-intersections (slow on large meshes)."""
    from capture.mesh import to_open3d

    m = to_open3d(mesh)
    edge = bool(m.is_edge_manifold(allow_boundary_edges=False))
    vertex = bool(m.is_vertex_manifold())
    result = {"edge_manifold": edge, "vertex_manifold": vertex, "watertight": edge and vertex}
    if self_intersection:
        result["self_intersecting"] = bool(m.is_self_intersecting())
        result["watertight"] = result["watertight"] and not result["self_intersecting"]
    return result


MASK_MODES = ("auto", "given", "estimate")
MIN_OBJECT_FRACTION = 1e-3  # a mask with less object than this is empty


def close(work, names: list[str], capture_root=None, masks: str = "auto", options: ClosureOptions | None = None,
          progress: bool = True) -> dict:
    """Stage entry: the closed surface of the filtered MVS depth of `names` into work/mesh/closed.ply,
    and a mask per registered image into work/masks/<stem>.png. masks='given' reads them from the
    capture folder `capture_root` (its masks/, in the original image geometry); 'estimate' carves a
    uniform backdrop and writes the closed surface's silhouettes, snapped to the image's edges
    (masks.snap_to_image); 'auto' is 'given' when the capture
    has every depth view's mask."""
    from tqdm import tqdm

    from capture import artifact_path, read_capture, read_model
    from capture.files import contained, read_npy, write_image

    from .masks import read_given_mask, silhouette, snap_to_image
    from .mvs import filtered_depth_path

    if masks not in MASK_MODES:
        raise ValueError(f"masks must be one of {', '.join(MASK_MODES)}, got {masks!r}")
    work = Path(work)
    have_given = capture_root is not None and all(artifact_path(capture_root, "mask", n).is_file() for n in names)
    if masks == "given" and not have_given:
        raise CaptureError(f"{capture_root or 'the source'}: --masks given needs masks/<stem>.png for every depth view")
    mode = "given" if masks == "given" or (masks == "auto" and have_given) else "estimate"
    capture = read_capture(work)
    sfm_model = read_model(work / "sfm" / "model", points=False)
    sfm_cameras = {name: sfm_model.cameras[cid] for _, name, cid, _ in sfm_model.images}

    def given(view):
        # SfM's copy is upright and at its working size (ingest); the capture's own otherwise
        working = contained(work / "sfm" / "masks", view.name + ".png", "image name")
        path = working if working.is_file() else artifact_path(capture_root, "mask", view.name)
        return read_given_mask(path, view.camera, sfm_cameras.get(view.name))

    views, per_view = [], {}
    for view in tqdm([capture[n] for n in names], desc="closure: masks", unit="view", disable=not progress):
        depth = read_npy(filtered_depth_path(work, view.name), (view.camera.height, view.camera.width))
        if mode == "given":
            views.append(DepthView(view.name, view.camera, view.pose, depth, ~given(view), view.image))
        else:
            views.append(estimated_view(view, depth))
        background = views[-1].background
        per_view[view.name] = {"background": None if background is None else float(background.mean())}
    empty = {name: f"its {mode} mask is {100 * v['background']:.2f} % background" for name, v in per_view.items()
             if v["background"] is not None and v["background"] > 1 - MIN_OBJECT_FRACTION}
    if len(empty) == len(views):
        raise CaptureFailure("closure", f"every {mode} mask is empty: no object in any view", empty,
                             ["masks", "backdrop"] if mode == "estimate" else
                             ["check that the masks are white (255) on the object and black elsewhere", "backdrop"])
    try:
        mesh, stats = close_surface(views, options)
    except CaptureFailure as failure:
        failure.photos = {name: (f"mask {100 * (1 - v['background']):.1f} % object" if v["background"] is not None
                                 else "no backdrop found: depth only") for name, v in per_view.items()}
        raise
    mesh.write_ply(work / "mesh" / "closed.ply")
    for view in tqdm(list(capture), desc="closure: silhouettes", unit="view", disable=not progress):
        mask = given(view) if mode == "given" else snap_to_image(view.image, silhouette(mesh, view.camera, view.pose))
        write_image(artifact_path(work, "mask", view.name), mask)
    backdrops = [v["background"] for v in per_view.values()]
    return {**stats, "masks": mode, "backdrop_views": sum(b is not None for b in backdrops) if mode == "estimate" else None,
            "views": per_view}
