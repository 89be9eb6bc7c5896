"""Dense depth per view: a plane-sweep multi-view stereo in torch (CPU, or torch's CUDA device).
COLMAP's PatchMatch (CUDA only) is its baseline in the benchmark (reconstruct.patch_match).

Plane sweep (Collins 1996; Gallup et al. 2007): fronto-parallel planes uniform in inverse depth
between the sparse points' depth range, as many as that range needs along the epipolar lines
(sweep_planes: fewer where the sparse points bound the depth tightly); each neighbour view warped onto each plane by its
homography; ZNCC over a square window computed with box filters (cost independent of the window
size); per plane the mean of the best `best_of` neighbour scores (robust to occlusion in the
others); winner-take-all with a parabola through the three best planes (sub-plane refinement);
the winning ZNCC as confidence. Then multi-view geometric consistency between the computed
views rejects depths that another view's depth map sees through.

Tensor shapes: images (H, W) gray or (H, W, C) colour, float32 in [0, 1] (colour windows are
compared as one vector of per-channel-centred values); K (3, 3); R (3, 3), t (3,) cam_from_world;
depth and confidence (H, W) float32, depth 0 where invalid.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path, PurePosixPath

import numpy as np
import torch
import torch.nn.functional as F

from capture import Camera, CaptureError, Pose, SparseModel, artifact_path
from capture.files import contained

_DENOMINATOR_EPS = 1e-6   # ZNCC: variance products below this are untextured
_RANGE_MARGIN = 0.1       # widen the sparse depth range by this fraction each side
OBJECT_FRAMED_SHARE = 0.8 # a point is the object's if at least this share of the views frame it
_MIN_OBJECT_POINTS = 50   # fewer than this framed by most views: no common field, keep every point
MIN_PLANES = 16           # the fewest planes sweep_planes gives a view (torus 640x480: 16 planes, 3 px
                          # apart, raised the median error of a 50 px range by half; 25 planes, 2 px, did not)
_SPAN_SAMPLES = 5         # image points per side whose epipolar span is measured
_SWEEP_BAND_ROWS = 48     # refine_around sweeps bands of rows this high, each in its prior's columns (more
                          # bands, fewer pixels beside the object; each adds its windows' margin of rows) ...
_SWEEP_BANDS_MAX_SHARE = 0.8  # ... unless they hold more of the photo than this: then the prior's one box
                              # (monstree, a prior on 58-87 % of each photo: 0.82-1.08x the whole photo's time)
_BAND_PIXELS = 32768      # CPU sweep bands of rows x width (51 rows of 640): with chunks of 4 planes, a
                          # VGA sweep took 0.98 s against 1.42 s in whole images and chunks of 8


@dataclass
class MvsOptions:
    neighbours: int = 4        # views compared with each reference view
    planes: int = 48           # depth planes of the half-resolution sweep, at most (see sweep_planes)
    plane_pixels: float | None = 2.0  # fewer planes where a plane this many half-resolution pixels apart
                                      # along the epipolar lines spans the depth range; None: always `planes`
    refine_steps: int = 9      # per-pixel hypotheses of the full-resolution pass (odd)
    window: int = 9            # ZNCC window side at full resolution (pixels, odd)
    coarse_window: int = 7     # ... at half resolution (covers 14 full-resolution pixels)
    best_of: int = 3           # neighbour scores averaged per plane (the best ones)
    color: bool = True         # ZNCC over the RGB window (luminance alone loses chroma texture)
    min_ncc: float = 0.3       # below: no confident match
    min_texture: float = 1e-4  # window variance of the reference (summed over channels, [0, 1]^2): below, untextured
    consistency: float = 0.01  # relative depth agreement between views
    chunk: int = 4             # planes warped at once (memory ~ chunk x neighbours x band floats; a band is
                               # _BAND_PIXELS on the CPU, the whole image on a GPU)

    def __post_init__(self):
        for name in ("window", "coarse_window"):
            if getattr(self, name) < 3 or getattr(self, name) % 2 == 0:
                raise ValueError(f"{name} must be odd and at least 3, got {getattr(self, name)}")
        if self.refine_steps < 3 or self.refine_steps % 2 == 0:
            raise ValueError(f"refine_steps must be odd and at least 3, got {self.refine_steps}")
        if not 1 <= self.best_of <= self.neighbours:
            raise ValueError(f"best_of must be in 1..neighbours ({self.neighbours}), got {self.best_of}")
        if self.planes < 3:
            raise ValueError(f"planes must be at least 3, got {self.planes}")
        if self.plane_pixels is not None and not self.plane_pixels > 0:
            raise ValueError(f"plane_pixels must be positive (or None: always `planes`), got {self.plane_pixels}")


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 or float -> (H, W) float32 luminance in [0, 1]."""
    image = np.asarray(image)
    scale = 255.0 if image.dtype == np.uint8 else 1.0
    if image.ndim == 2:
        return (image / scale).astype(np.float32)
    return (image[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / scale


def _box(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a window x window square, clipped at the borders, of (B, C, H, W): separable running
    sums differenced by slicing (no gather, no copy), so the cost does not grow with the window."""
    r = window // 2
    out = x
    for dim in (3, 2):
        n = out.shape[dim]
        i = torch.arange(n, device=x.device)
        hi, lo = (i + r).clamp_max(n - 1), i - r - 1
        scale = (1 / (hi - lo.clamp_min(-1)).to(x.dtype)).reshape((-1, 1) if dim == 2 else (-1,))
        c = torch.cumsum(out, dim)
        # sum over [i - r, i + r] clipped to [0, n - 1] = c[min(i + r, n - 1)] - c[i - r - 1] (0 below 0)
        if n <= 2 * r + 1:  # windows wider than the axis (tiny images): gathered
            zero = torch.zeros_like(c.narrow(dim, 0, 1))
            padded = torch.cat([zero, c], dim)
            out = (padded.index_select(dim, hi + 1) - padded.index_select(dim, lo.clamp_min(-1) + 1)) * scale
            continue
        sums = torch.empty_like(c)
        part = lambda t, start, length: t.narrow(dim, start, length)
        part(sums, 0, r + 1).copy_(part(c, r, r + 1))
        torch.sub(part(c, 2 * r + 1, n - 2 * r - 1), part(c, 0, n - 2 * r - 1), out=part(sums, r + 1, n - 2 * r - 1))
        torch.sub(part(c, n - 1, 1), part(c, n - 2 * r - 1, r), out=part(sums, n - r, r))
        out = sums.mul_(scale)
    return out


class _Stereo:
    """One reference view and its neighbours at one image scale, on one torch device (neighbour images as
    arrays (h, w[, C]) or as _tensor made them)."""

    def __init__(self, reference, K, R, t, neighbours, window, device):
        self.h, self.w = reference.shape[:2]
        self.window, self.device = window, device
        self.ref = _tensor(reference, device)
        self.mu = _box(self.ref, window)
        self.var = (_box((self.ref * self.ref).sum(1, keepdim=True), window)
                    - (self.mu ** 2).sum(1, keepdim=True)).clamp_min(0)
        v, u = np.mgrid[0:self.h, 0:self.w].astype(np.float64) + 0.5  # pixel centres, COLMAP convention
        rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(self.h * self.w)])
        self.views = []
        for image, Kn, Rn, tn in neighbours:
            R_rel = Rn @ R.T
            t_rel = tn - R_rel @ t
            # x_n ~ K_n R_rel K^-1 p + K_n t_rel / z: the plane-induced homography, per pixel; scaled
            # so that x / z - 1 is grid_sample's coordinate (pixel edges at -1 and 1)
            image = image if isinstance(image, torch.Tensor) else _tensor(image, device)  # (1, C, h, w)
            hn, wn = image.shape[-2:]
            to_grid = np.diag([2 / wn, 2 / hn, 1.0]) @ Kn
            M = torch.from_numpy((to_grid @ R_rel @ rays).astype(np.float32)).to(device)
            e = torch.from_numpy((to_grid @ t_rel).astype(np.float32)).to(device)
            self.views.append((M, e, image))

    def scores(self, inverse: torch.Tensor, best_of: int) -> torch.Tensor:
        """ZNCC, mean of the best `best_of` neighbours, for inverse depths (c, 1) (planes) or
        (c, H*W) (per-pixel hypotheses) -> (c, H, W). On the CPU in bands of _BAND_PIXELS (each with
        the window's margin), whose warps and sums stay in cache."""
        c, h, w = len(inverse), self.h, self.w
        rows = max(1, _BAND_PIXELS // w) if self.device.type == "cpu" else h
        margin = self.window // 2
        out = torch.empty(c, h, w, device=self.device)
        for top in range(0, h, rows):
            bottom = min(top + rows, h)
            a, b = max(0, top - margin), min(h, bottom + margin)  # the band's windows lie within a:b
            out[:, top:bottom] = self._band_scores(inverse, best_of, a, b)[:, top - a:bottom - a]
        return out

    def _band_scores(self, inverse: torch.Tensor, best_of: int, a: int, b: int) -> torch.Tensor:
        """scores() of rows a:b, each window clipped to those rows: (c, b - a, W)."""
        c, w = len(inverse), self.w
        pixels = slice(a * w, b * w)
        inverse = inverse[:, pixels] if inverse.shape[1] > 1 else inverse
        ref, mu, var = self.ref[:, :, a:b], self.mu[:, :, a:b], self.var[:, 0, a:b]
        per_view = []
        for M, e, img in self.views:
            q = M[None, :, pixels] + e[None, :, None] * inverse[:, None, :]   # (c, 3, pixels)
            inverse_z = 1 / q[:, 2].clamp_min(1e-12)
            # M and e carry the grid's scale: x / z is already in grid_sample's [-1, 1] (+1)
            gx, gy = q[:, 0] * inverse_z - 1, q[:, 1] * inverse_z - 1
            warped = F.grid_sample(img.expand(c, -1, -1, -1), torch.stack([gx, gy], -1).reshape(c, b - a, w, 2),
                                   mode="bilinear", padding_mode="zeros", align_corners=False)  # (c, C, b - a, w)
            # channels pooled: the window is one vector of its per-channel-centred values, so the
            # squares and products are summed over channels before the box (C + 2 maps, not 3 C)
            channels = warped.shape[1]
            sums = _box(torch.cat([warped, (warped * warped).sum(1, keepdim=True),
                                   (warped * ref).sum(1, keepdim=True)], 1), self.window)
            mu_w = sums[:, :channels]
            var_w = (sums[:, channels] - (mu_w * mu_w).sum(1)).clamp_min(0)
            cov = sums[:, channels + 1] - (mu_w * mu).sum(1)
            ncc = cov / torch.sqrt(var_w * var + _DENOMINATOR_EPS)
            outside = (q[:, 2] <= 0) | (gx.abs() > 1) | (gy.abs() > 1)
            per_view.append(ncc.masked_fill_(outside.reshape(c, b - a, w), -1.0))
        per_view = torch.stack(per_view)
        if best_of == len(per_view) - 1:  # the usual case: all but the worst, without a sort
            return (per_view.sum(0) - per_view.min(0).values) / best_of
        return per_view.topk(best_of, dim=0).values.mean(0)


def _winner(scores: torch.Tensor, inverse: torch.Tensor, step) -> tuple[torch.Tensor, ...]:
    """Best hypothesis per pixel of scores (c, H, W) over inverse depths (c, H*W or 1), refined by a
    parabola through its neighbours (hypotheses `step` apart: a float, or per pixel (H, W)): inverse
    depth (H, W) float64, score, index."""
    c, h, w = scores.shape
    score, best = scores.max(0)
    inner = best.clamp(1, c - 2)
    s0, s1, s2 = (scores.gather(0, (inner + k)[None])[0] for k in (-1, 0, 1))
    curvature = s0 - 2 * s1 + s2
    offset = torch.where(curvature < -1e-9, 0.5 * (s0 - s2) / curvature.clamp_max(-1e-9), torch.zeros_like(s1))
    base = inverse.double().expand(c, h * w).gather(0, inner.reshape(1, -1))[0].reshape(h, w)
    return base + offset.clamp(-0.5, 0.5).double() * step, score, best


def _tensor(image: np.ndarray, device) -> torch.Tensor:
    """(H, W) or (H, W, C) -> (1, C, H, W) float32."""
    image = np.asarray(image, np.float32)
    image = image[..., None] if image.ndim == 2 else image
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).to(device)[None]


def _half(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[0] // 2 * 2, image.shape[1] // 2 * 2
    return image[:h, :w].reshape(h // 2, 2, w // 2, 2, *image.shape[2:]).mean((1, 3))


def epipolar_span(K: np.ndarray, R: np.ndarray, t: np.ndarray, size: tuple[int, int],
                   neighbours: list[tuple[np.ndarray, np.ndarray, np.ndarray]], near: float, far: float) -> float:
    """The longest path, in the neighbours' pixels, that a reference pixel's point sweeps between depths
    `near` and `far`: over a grid of image points (size (W, H)) and the neighbours (K, R, t), float64.
    Infinite when a point at `near` or `far` lies behind a neighbour (its epipolar line is unbounded)."""
    w, h = size
    grid = (np.arange(_SPAN_SAMPLES) + 0.5) / _SPAN_SAMPLES
    u, v = np.meshgrid(grid * w, grid * h)
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    world = [R.T @ (rays * depth - t[:, None]) for depth in (near, far)]
    longest = 0.0
    for Kn, Rn, tn in neighbours:
        ends = [Kn @ (Rn @ x + tn[:, None]) for x in world]
        if min(end[2].min() for end in ends) <= 0:
            return float("inf")
        a, b = (end[:2] / end[2] for end in ends)
        longest = max(longest, float(np.linalg.norm(a - b, axis=0).max()))
    return longest


def sweep_planes(span: float, options: MvsOptions) -> int:
    """Planes of the half-resolution sweep for a view whose depth range spans `span` full-resolution
    pixels (epipolar_span): one every options.plane_pixels half-resolution pixels, between MIN_PLANES
    and options.planes; options.planes when plane_pixels is None. A view the sparse points bound tightly
    (a flat object seen from above, a short baseline) needs fewer planes for the same step."""
    if options.plane_pixels is None or not np.isfinite(span):
        return options.planes
    return int(np.clip(np.ceil(span / 2 / options.plane_pixels), min(MIN_PLANES, options.planes), options.planes))


def plane_sweep(reference: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                neighbours: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                near: float, far: float, options: MvsOptions | None = None,
                device: torch.device | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth and confidence of the reference view (image (H, W[, C]), K, R, t) from `neighbours`,
    each (image (h, w[, C]), K, R, t), over depths [near, far].

    Two levels: a sweep of options.planes planes at half resolution (its window covers twice the
    surface, which weakly textured regions need), then at full resolution a local sweep of
    options.refine_steps per-pixel hypotheses around the upsampled coarse depth. Geometry in float64,
    images in float32."""
    options = options or MvsOptions()
    device = device or default_device()
    if not 0 < near < far:
        raise ValueError(f"depth range must satisfy 0 < near < far, got {near}, {far}")
    h, w = reference.shape[:2]
    half = np.diag([0.5, 0.5, 1.0])  # corner-origin pixels: halving the image halves K's first two rows
    coarse = _Stereo(_half(reference), half @ K, R, t, [(_half(i), half @ Kn, Rn, tn) for i, Kn, Rn, tn in neighbours],
                     options.coarse_window, device)
    planes = torch.from_numpy(np.linspace(1 / near, 1 / far, options.planes)).to(device)
    step = float(planes[1] - planes[0])
    scores = torch.cat([coarse.scores(planes[i:i + options.chunk, None].float(), options.best_of)
                        for i in range(0, options.planes, options.chunk)])
    inverse, _, best = _winner(scores, planes[:, None], step)
    interior = (best > 0) & (best < options.planes - 1)
    del scores

    # full resolution: hypotheses every half coarse step, +-refine_steps/4 coarse steps around the coarse depth
    up = lambda x: F.interpolate(x[None, None], size=(h, w), mode="bilinear", align_corners=False)[0, 0]
    start = up(inverse.float()).reshape(1, -1).double()
    fine_step = step / 2
    offsets = (torch.arange(options.refine_steps, device=device, dtype=torch.float64)
               - (options.refine_steps - 1) / 2) * fine_step
    hypotheses = start + offsets[:, None]
    full = _Stereo(reference, K, R, t, neighbours, options.window, device)
    scores = torch.cat([full.scores(hypotheses[i:i + options.chunk].float(), options.best_of)
                        for i in range(0, options.refine_steps, options.chunk)])
    inverse, score, best = _winner(scores, hypotheses, fine_step)
    valid = ((score >= options.min_ncc) & (inverse > 0) & (up(interior.float()) > 0.5)
             & (best > 0) & (best < options.refine_steps - 1) & (full.var[0, 0] >= options.min_texture))
    depth = torch.where(valid, 1.0 / inverse.clamp_min(1e-12), torch.zeros_like(inverse)).float()
    return depth.cpu().numpy(), torch.where(valid, score, torch.zeros_like(score)).cpu().numpy()


def refine_around(reference: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                  neighbours: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], prior: np.ndarray,
                  span: float, steps: int, options: MvsOptions | None = None,
                  device: torch.device | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel sweep around a prior depth (H, W) (0 = none): `steps` hypotheses over a relative
    depth span of +-`span`, scored like plane_sweep's full-resolution pass. Returns (depth, score):
    the best hypothesis (parabola-refined) where it is confident and not at the span's ends, else 0.
    An object's pixels are a fraction of its photo: swept in bands of _SWEEP_BAND_ROWS rows, each in the
    box of its prior's columns, with their windows' reach (the reference cropped, its principal point
    moved); the same depths as the whole photo's sweep, to float rounding."""
    options = options or MvsOptions()
    device = device or default_device()
    if steps < 3 or steps % 2 == 0:
        raise ValueError(f"steps must be odd and at least 3, got {steps}")
    h, w = prior.shape
    reach = options.window // 2
    boxes = []  # (top, bottom, left, right): a band's rows and its prior's columns, with the windows' reach
    for top in range(0, h, _SWEEP_BAND_ROWS):
        bottom = min(top + _SWEEP_BAND_ROWS, h)
        cols = np.flatnonzero((prior[top:bottom] > 0).any(axis=0))
        if len(cols):
            boxes.append((top, bottom, max(cols[0] - reach, 0), min(cols[-1] + reach + 1, w)))
    if sum((b - t + 2 * reach) * (r - l) for t, b, l, r in boxes) > _SWEEP_BANDS_MAX_SHARE * h * w:
        # a prior on most of the photo: one box (each band's margin would cost more than its crop saves)
        boxes = [(boxes[0][0], boxes[-1][1], min(b[2] for b in boxes), max(b[3] for b in boxes))]
    depth, score = np.zeros(prior.shape, np.float32), np.zeros(prior.shape, np.float32)
    neighbours = [(_tensor(image, device), Kn, Rn, tn) for image, Kn, Rn, tn in neighbours]  # once, not per band
    for top, bottom, left, right in boxes:
        a, b = max(top - reach, 0), min(bottom + reach, h)  # the band's windows lie within rows a:b
        shifted = np.array(K, np.float64)
        shifted[:2, 2] -= [left, a]  # pixel (u, v) of the box is (u + left, v + a) of the photo
        # the margins' rows swept too (a window reads its pixels at their own hypotheses), kept by their bands
        d, c = _sweep_around(np.ascontiguousarray(reference[a:b, left:right]), shifted, R, t, neighbours,
                             np.ascontiguousarray(prior[a:b, left:right]), span, steps, options, device)
        depth[top:bottom, left:right], score[top:bottom, left:right] = d[top - a:bottom - a], c[top - a:bottom - a]
    return depth, score


def _sweep_around(reference, K, R, t, neighbours, prior, span, steps, options, device):
    """refine_around of the whole (cropped) reference."""
    known = prior > 0
    inverse0 = torch.from_numpy(np.where(known, 1 / np.where(known, prior, 1), 0).astype(np.float64).reshape(1, -1))
    inverse0 = inverse0.to(device)
    offsets = torch.linspace(-span, span, steps, dtype=torch.float64, device=device)
    hypotheses = inverse0 * (1 + offsets[:, None])  # (steps, H*W): relative steps in inverse depth
    stereo = _Stereo(reference, K, R, t, neighbours, options.window, device)
    scores = torch.cat([stereo.scores(hypotheses[i:i + options.chunk].float(), options.best_of)
                        for i in range(0, steps, options.chunk)])
    step = (inverse0 * (2 * span / (steps - 1))).reshape(prior.shape)
    inverse, score, best = _winner(scores, hypotheses, step)
    valid = (torch.from_numpy(known).to(device) & (score >= options.min_ncc) & (best > 0) & (best < steps - 1)
             & (stereo.var[0, 0] >= options.min_texture))
    depth = torch.where(valid, 1.0 / inverse.clamp_min(1e-12), torch.zeros_like(inverse)).float()
    return depth.cpu().numpy(), torch.where(valid, score, torch.zeros_like(score)).cpu().numpy()


def consistency_votes(depth: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                      others: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                      tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of `depth` (H, W): how many other views (depth, K, R, t) agree with its 3D point
    within `tolerance` (relative depth), and how many see *through* it (their surface lies farther
    along the ray, so the point is in their free space). Occluded points count neither way."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    valid = depth > 0
    # capture.depth_points' rounding (within 1e-15) moves a few votes at the tolerance's edge (4 on the torus)
    rays = np.linalg.inv(K) @ np.stack([u[valid], v[valid], np.ones(valid.sum())])
    world = R.T @ (rays * depth[valid].astype(np.float64) - t[:, None])
    support = np.zeros(valid.sum(), np.int32)
    against = np.zeros(valid.sum(), np.int32)
    for depth_o, Ko, Ro, to in others:
        cam = Ro @ world + to[:, None]
        z = cam[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            px = (Ko @ cam)[:2] / z
        ho, wo = depth_o.shape
        col, row = np.floor(px[0]), np.floor(px[1])
        inside = (z > 0) & (col >= 0) & (row >= 0) & (col < wo) & (row < ho)
        d = np.zeros_like(z)
        d[inside] = depth_o[row[inside].astype(np.int64), col[inside].astype(np.int64)]
        seen = inside & (d > 0)
        relative = np.where(seen, (z - d) / np.where(seen, d, 1), 0)
        support += seen & (np.abs(relative) <= tolerance)
        against += seen & (relative < -tolerance)
    out_s, out_a = np.zeros((h, w), np.int32), np.zeros((h, w), np.int32)
    out_s[valid], out_a[valid] = support, against
    return out_s, out_a


def select_neighbours(model: SparseModel, name: str, count: int, min_angle_deg: float = 3.0,
                      max_angle_deg: float = 60.0) -> list[str]:
    """The `count` registered images best suited to stereo with image `name`: most shared sparse points
    seen at a triangulation angle in [min_angle_deg, max_angle_deg], weighted up to 10 degrees
    (COLMAP's view selection in spirit); too few of those (sparse tracks from given poses), then the
    images whose optical axes are closest in angle, up to 90 degrees."""
    ids = {n: iid for iid, n, _, _ in model.images}
    names = {iid: n for n, iid in ids.items()}
    me = ids[name]
    image_ids = np.array(sorted(names))
    centers = np.array([pose.center for _, _, _, pose in sorted(model.images, key=lambda im: im[0])]).reshape(-1, 3)
    observations = model.points.observations
    seen = np.zeros(len(model.points), bool)
    seen[observations[observations[:, 1] == me, 0]] = True
    shared = observations[seen[observations[:, 0]] & (observations[:, 1] != me) & np.isin(observations[:, 1], image_ids)]
    xyz = model.points.xyz[shared[:, 0]]
    to_ref = centers[np.searchsorted(image_ids, me)] - xyz
    to_other = centers[np.searchsorted(image_ids, shared[:, 1])] - xyz
    cos = (to_ref * to_other).sum(1) / (np.linalg.norm(to_ref, axis=1) * np.linalg.norm(to_other, axis=1))
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    usable = (angle >= min_angle_deg) & (angle <= max_angle_deg)
    others, index = np.unique(shared[usable, 1], return_inverse=True)
    scores = np.bincount(index, np.minimum(1.0, angle[usable] / 10.0), len(others))
    chosen = [int(i) for _, _, i in sorted(zip(-scores, (names[i] for i in others.tolist()), others.tolist()))[:count]]
    if len(chosen) < count:
        axes = {iid: pose.axis for iid, _, _, pose in model.images}
        by_angle = []
        for other, axis in axes.items():
            if other == me or other in chosen:
                continue
            angle = float(np.degrees(np.arccos(np.clip(axes[me] @ axis, -1, 1))))
            if min_angle_deg <= angle <= 90.0:
                by_angle.append((angle, names[other], other))
        chosen += [i for _, _, i in sorted(by_angle)[:count - len(chosen)]]
    return [names[i] for i in chosen]


def object_points(model: SparseModel) -> SparseModel:
    """The model with only its sparse points framed by at least OBJECT_FRAMED_SHARE of its views: the
    object they are all aimed at. A textured background (a room, a forest) is framed only by the views
    that face it, and its points can outnumber the object's (5186 of 5610 on the torus in a room): left
    in, they stretch every depth range across the room and pick neighbours that share the room rather
    than the object (object depth on 19-46 % of an edge-on view's object pixels, against 57-70 % with
    the object's points only). The model as it is when fewer than _MIN_OBJECT_POINTS are framed by most
    views (captures with no common field)."""
    from capture.colmap import Points3D

    points = model.points
    framed = np.zeros(len(points), np.int64)
    for _, _, cid, pose in model.images:
        camera = model.cameras[cid]
        uv, z = camera.project(pose.apply(points.xyz))
        with np.errstate(invalid="ignore"):
            framed += (z > 0) & np.all((uv >= 0) & (uv < [camera.width, camera.height]), axis=1)
    keep = framed >= OBJECT_FRAMED_SHARE * len(model.images)
    if keep.sum() < _MIN_OBJECT_POINTS or keep.all():
        return model
    index = np.cumsum(keep) - 1
    observations = points.observations[keep[points.observations[:, 0]]]
    observations = np.stack([index[observations[:, 0]], observations[:, 1]], -1)
    return SparseModel(model.cameras, model.images,
                       Points3D(points.xyz[keep], points.rgb[keep], points.error[keep], observations))


def depth_range(model: SparseModel, name: str) -> tuple[float, float] | None:
    """Near and far depth of the sparse points in the image's view frustum (1st/99th percentile,
    widened). All of them, not only those it observes: with few tracks (given poses, small images)
    its own points can cover a sliver of the object's depth."""
    camera, pose = _camera_and_pose(model, name)
    cam = pose.apply(model.points.xyz)
    (fx, fy), (cx, cy) = camera.focal, camera.principal_point
    with np.errstate(divide="ignore", invalid="ignore"):
        u = fx * cam[:, 0] / cam[:, 2] + cx
        v = fy * cam[:, 1] / cam[:, 2] + cy
    inside = (cam[:, 2] > 0) & (u >= 0) & (v >= 0) & (u < camera.width) & (v < camera.height)
    z = cam[inside, 2]
    if len(z) < 3:
        return _range_from_view_axes(model, pose)
    near, far = np.percentile(z, [1, 99])
    span = far - near
    return float(max(near - _RANGE_MARGIN * span - 0.05 * near, 0.2 * near)), float(far + _RANGE_MARGIN * span + 0.05 * far)


def _range_from_view_axes(model: SparseModel, pose: Pose) -> tuple[float, float] | None:
    """Without sparse points (given poses, no matches): the point nearest to every optical axis is
    taken as the object's centre, and depths within half its distance either side are swept."""
    if len(model.images) < 2:
        return None
    A, b = np.zeros((3, 3)), np.zeros(3)
    for _, _, _, other in model.images:
        P = np.eye(3) - np.outer(other.axis, other.axis)  # projector orthogonal to the axis
        A += P
        b += P @ other.center
    if np.linalg.cond(A) > 1e8:  # parallel axes: no common centre
        return None
    z = float(pose.apply(np.linalg.solve(A, b)[None])[0, 2])
    return (0.5 * z, 1.5 * z) if z > 0 else None


def coverage_views(model: SparseModel, count: int | None) -> list[str]:
    """Names of `count` registered images chosen greedily to cover the sparse points (all if None)."""
    from capture.coverage import choose_views

    images = sorted(model.images, key=lambda im: im[1])
    if count is None or count >= len(images):
        return [name for _, name, _, _ in images]
    row = {iid: i for i, (iid, _, _, _) in enumerate(images)}
    visibility = np.zeros((len(images), len(model.points)))
    for point, image in model.points.observations:
        if image in row:
            visibility[row[image], point] = 1.0
    chosen = choose_views(visibility, count)
    # views no sparse point vouches for (few tracks): spread the rest by viewing direction
    return [images[i][1] for i in sorted(_spread([pose for *_, pose in images], count, chosen))]


def spread_views(model: SparseModel, count: int) -> list[str]:
    """Names of `count` registered images whose viewing directions are spread farthest apart (greedy
    from the first by name): deterministic, where the sparse points are not (benchmarks at true
    poses, whose triangulation varies from run to run)."""
    images = sorted(model.images, key=lambda im: im[1])
    chosen = _spread([pose for *_, pose in images], min(count, len(images)), [])
    return [images[i][1] for i in sorted(chosen)]


def _spread(poses: list[Pose], count: int, chosen: list[int]) -> list[int]:
    """`chosen` grown to `count` indices of `poses`, each new one the farthest in viewing direction
    from those already chosen."""
    directions = np.array([-pose.axis for pose in poses])
    chosen = list(chosen)
    while len(chosen) < count:
        if chosen:
            nearest = (directions @ directions[chosen].T).max(axis=1)
            nearest[chosen] = np.inf
            chosen.append(int(np.argmin(nearest)))
        else:
            chosen.append(0)
    return chosen


def _camera_and_pose(model: SparseModel, name: str) -> tuple[Camera, Pose]:
    return next((model.cameras[cid], pose) for _, n, cid, pose in model.images if n == name)


def view_geometry(model: SparseModel, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, R, t) of image `name`, float64: what the sweeps take."""
    camera, pose = _camera_and_pose(model, name)
    return camera.K, pose.R, pose.t


def photometric_paths(work, name: str) -> tuple[Path, Path]:
    """Where dense_depth keeps a view's photometric depth and confidence (sub-folders of names kept:
    a/x.png and b/x.png are two views)."""
    stem = str(PurePosixPath(name).with_suffix(""))
    return (contained(Path(work) / "mvs", stem + ".depth.npy", "image name"),
            contained(Path(work) / "mvs", stem + ".confidence.npy", "image name"))


def filtered_depth_path(work, name: str) -> Path:
    """Where dense_depth writes a view's consistency-filtered depth (sub-folders of names kept)."""
    return contained(Path(work) / "mvs" / "filtered", str(PurePosixPath(name).with_suffix("")) + ".npy", "image name")


@dataclass(frozen=True)
class _ViewTask:
    """One view's photometric depth, as an executor runs it: everything but the pictures, which the
    task reads from the work folder itself (a Ray worker gets paths, not megabytes of pixels)."""

    work: str
    name: str
    geometry: tuple          # (K, R, t) of the view
    neighbours: tuple        # ((name, K, R, t), ...)
    span: tuple[float, float]
    options: MvsOptions
    device: str | None       # None: the worker's own default_device()


def _picture(work, name: str, color: bool) -> np.ndarray:
    from capture.files import read_image

    pixels = read_image(artifact_path(work, "image", name))
    return (pixels[..., :3].astype(np.float32) / 255) if color else to_gray(pixels)


def _photometric_depth(task: _ViewTask) -> dict:
    """Plane sweep of one view, written atomically to work/mvs/: the per-view task of dense_depth."""
    from capture.files import write_npy

    device = torch.device(task.device) if task.device else default_device()
    color = task.options.color
    others = [(_picture(task.work, other, color), K, R, t) for other, K, R, t in task.neighbours]
    options = replace(task.options, best_of=min(task.options.best_of, len(others)))
    t0 = time.perf_counter()
    depth, confidence = plane_sweep(_picture(task.work, task.name, color), *task.geometry, others,
                                    task.span[0], task.span[1], options, device)
    seconds = round(time.perf_counter() - t0, 3)
    raw, conf = photometric_paths(task.work, task.name)
    write_npy(raw, depth)
    write_npy(conf, confidence)
    return {"seconds": seconds, "device": str(device)}


def depth_task_memory_mb(camera: Camera, options: MvsOptions) -> float:
    """Memory one view's sweep needs, as declared to a cluster: the warped neighbours of a chunk of
    planes and their ZNCC terms (about 8 float32 maps each), plus the interpreter and torch."""
    return 400 + 8 * 4 * options.chunk * options.neighbours * camera.width * camera.height / 2 ** 20


def dense_depth(work, names: list[str], options: MvsOptions | None = None, device: torch.device | None = None,
                progress: bool = True, executor=None) -> dict:
    """Depth for each of `names` (registered images of work/sparse, pictures in work/images):
    photometric depth and confidence in work/mvs/ (kept, so an interrupted run resumes per view; one
    task per view on `executor`, capture.runtime.executor, in process by default), then the
    geometric-consistency-filtered depth in work/mvs/filtered/<stem>.npy."""
    from tqdm import tqdm

    from capture import read_model
    from capture.runtime.executor import InProcess, Resources
    from capture.files import read_npy, write_npy

    options = options or MvsOptions()
    executor = executor or InProcess()
    work = Path(work)
    model = object_points(read_model(work / "sparse"))
    cameras = {name: model.cameras[cid] for _, name, cid, _ in model.images}
    missing = [n for n in names if n not in cameras]
    if missing:
        raise CaptureError(f"{work / 'sparse'}: not registered, no depth possible: {', '.join(missing)}")

    per_view, tasks = {}, []
    geometry = {name: view_geometry(model, name) for name in names}
    for name in names:
        camera = cameras[name]
        raw, conf = photometric_paths(work, name)
        neighbours = select_neighbours(model, name, options.neighbours)
        depths = depth_range(model, name)
        per_view[name] = {"neighbours": neighbours, "depth_range": list(depths) if depths else None}
        done = _complete(raw, camera) and _complete(conf, camera)  # a map cut short by a crash is made again
        if len(neighbours) < 2 or depths is None:
            if not done:
                write_npy(raw, np.zeros((camera.height, camera.width), np.float32))
                write_npy(conf, np.zeros((camera.height, camera.width), np.float32))
            per_view[name]["skipped"] = "too few neighbour views or sparse points"
            continue
        others = tuple((other,) + view_geometry(model, other) for other in neighbours)
        span = epipolar_span(*geometry[name], camera.size, [o[1:] for o in others], *depths)
        planes = sweep_planes(span, options)
        per_view[name].update({"epipolar_span_px": span if np.isfinite(span) else None, "planes": planes})
        if done:
            continue
        tasks.append(_ViewTask(str(work.resolve()), name, geometry[name], others, depths,
                               replace(options, planes=planes), None if device is None else str(device)))
    memory = max((depth_task_memory_mb(cameras[t.name], options) for t in tasks), default=None)
    done = executor.map(_photometric_depth, tasks, Resources(cpus=1, memory_mb=memory, gpu=True), "depth", progress)
    for task, result in zip(tasks, done):
        per_view[task.name].update(result)

    raw_depth = {n: read_npy(photometric_paths(work, n)[0], (cameras[n].height, cameras[n].width)) for n in names}
    for name in tqdm(names, desc="depth: consistency", unit="view", disable=not progress):
        K, R, t = geometry[name]
        axis = R[2]
        others = [(raw_depth[o],) + geometry[o] for o in names
                  if o != name and geometry[o][1][2] @ axis > 0]  # views facing the same hemisphere
        support, against = consistency_votes(raw_depth[name], K, R, t, others, options.consistency)
        depth = np.where(against > support, 0, raw_depth[name]).astype(np.float32)
        write_npy(filtered_depth_path(work, name), depth)
        total = depth.size
        per_view[name].update({"photometric_valid": float((raw_depth[name] > 0).sum() / total),
                               "valid": float((depth > 0).sum() / total),
                               "rejected_by_consistency": int(((raw_depth[name] > 0) & (depth == 0)).sum())})
    devices = sorted({r["device"] for r in done}) or [str(device or default_device())]
    return {"device": ", ".join(devices), "executor": executor.describe(), "views": per_view,
            "options": asdict(options)}


def _complete(path: Path, camera: Camera) -> bool:
    """Whether `path` holds a whole, valid depth or confidence map of `camera`'s size."""
    from capture.files import read_npy

    try:
        read_npy(path, (camera.height, camera.width))
    except (CaptureError, ValueError, OSError):  # missing, truncated, or not a map
        return False
    return True


def depth_settings(names: list[str], options: MvsOptions) -> dict:
    """What the depth stage's outputs depend on, besides the model: its resume key and stamp."""
    return {"views": names, **asdict(options)}


def depth_stage(work, names: list[str], options: MvsOptions, key: str, progress: bool = True,
                executor=None) -> dict:
    """Stage entry: `dense_depth` of `names`, resumable per view. The photometric depth in work/mvs/ is
    reused only if it was made with these settings from this model by this code (`key`: the stage's
    own, reconstruct.pipeline.stage_key);
    the filtered depth is rebuilt (maps of views no longer chosen must go)."""
    import json
    import shutil

    from capture.files import write_json

    work = Path(work)
    stamp = work / "mvs" / "settings.json"
    mine = {"settings": depth_settings(names, options), "key": key}
    if not stamp.is_file() or json.loads(stamp.read_text()) != json.loads(json.dumps(mine, default=str)):
        shutil.rmtree(work / "mvs", ignore_errors=True)
        write_json(stamp, mine)
    shutil.rmtree(work / "mvs" / "filtered", ignore_errors=True)
    return dense_depth(work, names, options, progress=progress, executor=executor)
