"""CPU reference backend (numpy, float64): the same per-pixel math as the GL shaders, the twin of
impostor/gl.py function by function (render_<method>(bundle, camera, pose, ids, weights, options),
render_mesh / render_texmesh(bundle, camera, pose, options)); helpers are named after their shader twins
(view_angle, fallback_view and slide in shaders/references.glsl, closest in perpixel_fragment.glsl,
field_distance, in_band and occupied in refine_fragment.glsl).

Rasterization is ray casting through pixel centers (capture.geometry.PixelRays), which samples exactly
where GL's rasterizer does. Bilinear lookups use the same taps (capture.geometry.bilinear_taps) and
validity rule as the shaders.
"""
from __future__ import annotations

import numpy as np

from capture import Camera, Pose
from capture.geometry import BilinearTaps, PixelRays, bilinear_taps, gather_bilinear, project_points

from .bundle import Bundle
from .frame import source_mesh, texmesh
from .lighting import mesh_shading
from .methods import (EARLY_OUT_PIXELS, FACING_AWAY_COS, MAX_BAND_CROSSINGS, RenderOptions, RenderResult, cubic_support,
                      march_step, ulr_weights)
from .views import uses_ulr

_MAX_LAYERS = 6  # shell layers a refine ray may enter


class _Reference:
    """A reference view as arrays, with the shaders' projection and bilinear taps."""

    def __init__(self, view):
        self.K = view.camera.K
        self.R, self.t, self.C = view.pose.R, view.pose.t, view.pose.center
        self.h, self.w = view.depth.shape
        self.depth = view.depth.astype(np.float64)
        # color and world normal, blended alike (normal maps are interpolated like colors, §2.2.4.2)
        normals = view.normals if view.normals is not None else np.zeros(view.depth.shape + (3,))  # cannot be relit
        self.attrs = np.concatenate([view.color.astype(np.float64) / 255.0, normals.astype(np.float64)], -1)
        self.cubic_ok = cubic_support(view.depth)

    def project(self, X):
        x = X @ self.R.T + self.t
        z = x[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.K[0, 0] * x[:, 0] / z + self.K[0, 2]
            v = self.K[1, 1] * x[:, 1] / z + self.K[1, 2]
        return np.stack([u, v], -1), z

    def unproject(self, uv, d):
        x = np.stack([(uv[:, 0] - self.K[0, 2]) / self.K[0, 0], (uv[:, 1] - self.K[1, 2]) / self.K[1, 1],
                      np.ones(len(uv))], -1) * d[:, None]
        return (x - self.t) @ self.R

    def taps(self, uv) -> BilinearTaps:
        return bilinear_taps(uv, self.w, self.h)

    gather = staticmethod(gather_bilinear)

    def occupancy_depth(self, taps):
        """Depth for the inside/outside test: bilinear where all taps are valid, else the nearest
        tap's (0 = background: free space), so reference silhouettes do not erode the shape."""
        x0, y0, fx, fy, inside = taps
        d = self.depth
        nx, ny = x0 + (fx >= 0.5), y0 + (fy >= 0.5)
        bil = self.depth_at(taps)
        return np.where(np.isfinite(bil), bil, d[ny, nx]), inside

    def attributes(self, taps, bicubic: bool):
        """Color + normal (N, 6) at the taps: Catmull-Rom over the 4x4 texels around them where all
        sixteen have depth (sharper resampling), bilinear otherwise (never blends in background)."""
        lin = self.gather(self.attrs, taps)
        if not bicubic:
            return lin
        x0, y0, fx, fy, _ = taps
        ok = self.cubic_ok[y0, x0]
        xs = np.clip(x0[:, None] + np.arange(-1, 3), 0, self.w - 1)  # (N, 4)
        ys = np.clip(y0[:, None] + np.arange(-1, 3), 0, self.h - 1)
        wx, wy = catmull_rom(fx), catmull_rom(fy)
        cubic = np.einsum("nj,ni,njic->nc", wy, wx, self.attrs[ys[:, :, None], xs[:, None, :]])
        return np.where(ok[:, None], cubic, lin)

    def depth_at(self, taps):
        """Bilinear depth; NaN unless all four taps are valid (no blending across silhouettes)."""
        x0, y0, _, _, inside = taps
        d = self.depth
        ok = inside & (d[y0, x0] > 0) & (d[y0, x0 + 1] > 0) & (d[y0 + 1, x0] > 0) & (d[y0 + 1, x0 + 1] > 0)
        return np.where(ok, self.gather(d, taps), np.nan)


def catmull_rom(t: np.ndarray) -> np.ndarray:
    """(N,) fractions -> (N, 4) Catmull-Rom weights of the taps at -1, 0, 1, 2."""
    t2, t3 = t * t, t * t * t
    return np.stack([-0.5 * t3 + t2 - 0.5 * t, 1.5 * t3 - 2.5 * t2 + 1, -1.5 * t3 + 2 * t2 + 0.5 * t,
                     0.5 * t3 - 0.5 * t2], -1)


def _refs(bundle: Bundle, ids) -> list[_Reference]:
    cache = bundle.__dict__.setdefault("_cpu_refs", {})
    for i in ids:
        if int(i) not in cache:
            cache[int(i)] = _Reference(bundle.views[int(i)])
    return [cache[int(i)] for i in ids]


def _empty(camera: Camera, k: int, ids) -> RenderResult:
    h, w = camera.height, camera.width
    return RenderResult(np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.float32),
                        np.full((h, w), -1, np.int16), np.zeros((h, w, k), np.float32), np.asarray(ids),
                        normals=np.zeros((h, w, 3), np.float32))


def view_angle(P, C_ref, C_virtual):
    """(N,) angle at each point P (N, 3) between the reference centre and the virtual camera's."""
    a = C_ref - P
    b = C_virtual - P
    cos = np.einsum("nd,nd->n", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.arccos(np.clip(cos, -1, 1))


def render_vdtm(bundle: Bundle, camera: Camera, pose: Pose, ids, frame_weights, options: RenderOptions) -> RenderResult:
    """§2.2: the candidates' colors at the proxy point, by the frame's weights (barycentric on the view
    sphere) or per-pixel ULR weights, each kept where the reference sees the point."""
    out = _empty(camera, len(ids), ids)
    rays = PixelRays(camera, pose)
    t, _, _ = rays.cast(bundle.proxy(options.proxy_faces).mesh)
    hit = np.isfinite(t)
    P = rays.origin + t[hit, None] * rays.dirs[hit]
    eps = options.visibility_eps * bundle.radius
    refs = _refs(bundle, ids)
    if uses_ulr(bundle, options):
        base = ulr_weights(np.stack([view_angle(P, r.C, pose.center) for r in refs], 1))
    else:
        base = np.broadcast_to(np.asarray(frame_weights, np.float64), (len(P), len(refs)))
    colors, weights, valid = [], [], []
    for j, ref in enumerate(refs):
        uv, z = ref.project(P)
        taps = ref.taps(uv)
        d = ref.depth_at(taps)
        valid.append(np.isfinite(d))
        colors.append(ref.attributes(taps, options.bicubic))
        weights.append(np.where(valid[-1] & (z <= d + eps), base[:, j], 0.0))
    W = np.stack(weights, 1)
    # where every candidate fails the visibility test (proxy far off the surface), drop the test
    unseen = W.sum(1) == 0
    W[unseen] = (base * np.stack(valid, 1))[unseen]
    total = W.sum(1)
    covered = total > 0
    Wn = np.where(covered[:, None], W / np.where(covered, total, 1)[:, None], 0)
    color = np.einsum("nk,knc->nc", Wn, np.stack(colors))
    _store(out, hit, covered, color, t[hit], Wn, ids)
    return out


def _store(out: RenderResult, hit, covered, color, z, weights, ids, source=None):
    """Write per-hit values (color: 3 channels, or 6 with the normal) into the image; source defaults
    to the view of the largest weight."""
    idx = np.flatnonzero(hit)[covered]
    out.color.reshape(-1, 3)[idx] = color[covered, :3]
    if color.shape[1] == 6:
        out.normals.reshape(-1, 3)[idx] = color[covered, 3:]
    out.depth.reshape(-1)[idx] = z[covered]
    out.weights.reshape(-1, len(ids))[idx] = weights[covered]
    if source is None:
        source = np.asarray(ids)[np.argmax(weights, axis=1)]
    out.source.reshape(-1)[idx] = source[covered]


def render_perpixel(bundle: Bundle, camera: Camera, pose: Pose, ids, frame_weights, options: RenderOptions
                    ) -> RenderResult:
    """§4.3: per pixel, the reference point P_i closest to the proxy point P gives color and depth;
    with options.perpixel.blend > 0, every candidate whose surface on the pixel's ray lies within that
    fraction of the radius of the chosen one's adds its color by ULR weight (the shader's twin)."""
    out = _empty(camera, len(ids), ids)
    rays = PixelRays(camera, pose)
    mesh = bundle.proxy(options.proxy_faces).mesh
    t, prim, _ = rays.cast(mesh)
    hit = np.isfinite(t)
    P = rays.origin + t[hit, None] * rays.dirs[hit]
    pix = camera.pixel_centers().reshape(-1, 2)[hit]
    refs = _refs(bundle, ids)
    blend = options.perpixel.blend * bundle.radius
    W, points, uvs, found = closest(P, pix, refs, camera, pose, options, proxy_normals(mesh, prim[hit], P, pose),
                                    blend > 0)
    best = np.argmax(W, axis=1)
    rows = np.arange(len(P))
    dirs = rays.dirs[hit]
    slid = options.perpixel.selection == "slid"
    if slid:  # every candidate slid onto its surface on the pixel's ray; the closest to the pixel wins
        error = np.full(found.shape, np.inf)
        for j, ref in enumerate(refs):
            sel = found[j]
            points[j][sel], uvs[j][sel] = slide(ref, rays.origin, dirs[sel], pose, points[j][sel], uvs[j][sel],
                                                options.perpixel.iterations, options.perpixel.early_out)
            error[j][sel] = np.linalg.norm(project_points(camera, pose, points[j][sel])[0] - pix[sel], axis=1)
        best = np.where(found.any(axis=0), np.argmin(error, axis=0), best)
        W = np.zeros_like(W)
        W[rows, best] = 1.0
    Pbest, uv, covered = points[best, rows], uvs[best, rows], found[best, rows]
    for j, ref in enumerate([] if slid else refs):
        sel = np.flatnonzero(covered & (best == j))
        Pbest[sel], uv[sel] = slide(ref, rays.origin, dirs[sel], pose, Pbest[sel], uv[sel], options.perpixel.iterations,
                                    options.perpixel.early_out)
    color = np.zeros((len(P), 6))
    for j, ref in enumerate(refs):  # color and normal once, where the lookups ended
        sel = np.flatnonzero(covered & (best == j))
        color[sel] = ref.attributes(ref.taps(uv[sel]), options.bicubic)
    z = (Pbest @ pose.R.T + pose.t)[:, 2]
    if blend > 0:
        W = ulr_weights(np.stack([view_angle(P, r.C, pose.center) for r in refs], 1))
        color *= W[np.arange(len(P)), best][:, None]
        for j, ref in enumerate(refs):
            Pj, q = points[j].copy(), uvs[j].copy()
            if not slid:
                Pj[found[j]], q[found[j]] = slide(ref, rays.origin, dirs[found[j]], pose, Pj[found[j]], q[found[j]],
                                                   options.perpixel.iterations, options.perpixel.early_out)
            agrees = found[j] & (np.abs((Pj @ pose.R.T + pose.t)[:, 2] - z) < blend) & (best != j)
            W[~agrees & (best != j), j] = 0
            color[agrees] += W[agrees, j, None] * ref.attributes(ref.taps(q[agrees]), options.bicubic)
        total = W.sum(1)
        W /= total[:, None]
        color /= total[:, None]
    _store(out, hit, covered, color, z, W, ids)
    return out


def slide(ref, origin, dirs, pose, point, uv, iterations, early_out=False):
    """Slide each point along its view ray (dirs, camera z = 1) to its depth, and look again in `ref`,
    `iterations` times; off valid depth a point keeps its previous estimate (the shader stops there).
    With `early_out`, a point stops once its next lookup would land within EARLY_OUT_PIXELS texels of
    its last."""
    point, uv = point.copy(), uv.copy()
    active = np.arange(len(point))
    for _ in range(iterations):
        q, _ = ref.project(origin + ((point[active] @ pose.R.T + pose.t)[:, 2])[:, None] * dirs[active])
        if early_out:
            moves = np.linalg.norm(q - uv[active], axis=1) >= EARLY_OUT_PIXELS
            active, q = active[moves], q[moves]
        d = ref.depth_at(ref.taps(q))
        ok = np.isfinite(d)
        active = active[ok]
        point[active], uv[active] = ref.unproject(q[ok], d[ok]), q[ok]
    return point, uv


def proxy_normals(mesh, faces, P, pose):
    """(N, 3) normals (unnormalized) of the proxy faces hit at P, turned towards the viewer: the
    shader's cross(dFdx, dFdy) of the interpolated position."""
    v = mesh.vertices[mesh.faces[faces]]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n * np.sign(np.einsum("nd,nd->n", n, pose.center - P))[:, None]


def facing_away(C_ref, P, n):
    """(N,) bool: the reference centre sees the proxy face (normal n at P) from behind."""
    a = C_ref - P
    return np.einsum("nd,nd->n", n, a) < FACING_AWAY_COS * np.linalg.norm(n, axis=1) * np.linalg.norm(a, axis=1)


def closest(P, pix, refs, camera, pose, options, normals, blending):
    """The thesis's rule: per point, the candidate whose back-projected P_i is closest to P, among
    those not facing away (options.perpixel.skip_facing_away: the proxy face's `normals` (N, 3) decide). With
    options.perpixel.early_out, no `blending` and a selection other than 'slid', the first candidate within
    EARLY_OUT_PIXELS of the ideal wins.
    Returns one-hot weights (N, K), and every candidate's P_i (K, N, 3), its pixel (K, N, 2) and
    whether it was looked up with valid depth (K, N) (the candidates after an early out's are not used)."""
    dist, points, uvs = [], [], []
    for ref in refs:
        uv, _ = ref.project(P)
        d = ref.depth_at(ref.taps(uv))
        if options.perpixel.skip_facing_away:
            d[facing_away(ref.C, P, normals)] = np.nan
        Pi = ref.unproject(uv, np.nan_to_num(d, nan=1.0))
        if options.perpixel.selection == "3d":
            e = np.linalg.norm(Pi - P, axis=1)
        else:
            x = Pi @ pose.R.T + pose.t
            with np.errstate(divide="ignore", invalid="ignore"):
                q = np.stack([camera.K[0, 0] * x[:, 0] / x[:, 2] + camera.K[0, 2],
                              camera.K[1, 1] * x[:, 1] / x[:, 2] + camera.K[1, 2]], -1)
            e = np.linalg.norm(q - pix, axis=1)
        dist.append(np.where(np.isfinite(d), e, np.inf))
        points.append(Pi)
        uvs.append(uv)
    D = np.stack(dist, 1)
    best = np.argmin(D, axis=1)
    if options.perpixel.early_out and not blending and options.perpixel.selection != "slid":  # as the shader returns
        scale = 1.0 if options.perpixel.selection == "screen" else (P @ pose.R.T + pose.t)[:, 2:] / camera.K[0, 0]
        near = D < EARLY_OUT_PIXELS * scale
        best = np.where(near.any(axis=1), np.argmax(near, axis=1), best)
    W = np.zeros((len(P), len(refs)))
    W[np.arange(len(P)), best] = 1.0
    return W, np.stack(points), np.stack(uvs), np.isfinite(D).T


def occupied(X, refs, eps):
    """Inside the object as far as every reference can tell: behind (or on) its depth, or unseen."""
    occ = np.ones(len(X), dtype=bool)
    for ref in refs:
        uv, z = ref.project(X)
        d, seen = ref.occupancy_depth(ref.taps(uv))
        occ &= ~(seen & ((d <= 0) | (z < d - eps)))
    return occ


def render_refine(bundle: Bundle, camera: Camera, pose: Pose, ids, frame_weights, options: RenderOptions
                  ) -> RenderResult:
    """March each view ray from every conservative-shell entry against the reference depth maps."""
    out = _empty(camera, len(ids), ids)
    proxy = bundle.proxy(options.proxy_faces)
    rays = PixelRays(camera, pose)
    shell = proxy.shell
    splits, t_all, prim = rays.cast(shell.mesh, layers=True)
    # front faces only: the geometric normal faces the ray
    v = shell.mesh.vertices[shell.mesh.faces[prim]]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    ray_of = np.repeat(np.arange(len(rays.dirs)), np.diff(splits))
    front = np.einsum("nd,nd->n", fn, rays.dirs[ray_of]) < 0
    step_t = march_step(shell, options.refine.march_steps) / np.linalg.norm(rays.dirs, axis=1)
    refs = _refs(bundle, ids)
    all_refs = _refs(bundle, range(len(bundle.views)))
    eps = options.visibility_eps * bundle.radius
    n = len(rays.dirs)
    pix = camera.pixel_centers().reshape(-1, 2)
    best_t = np.full(n, np.inf)
    color, W, source = np.zeros((n, 6)), np.zeros((n, len(ids))), np.full(n, -1)
    rank = _rank_within(ray_of[front], t_all[front])
    for layer in range(_MAX_LAYERS):
        sel = rank == layer
        if not sel.any():
            break
        r = ray_of[front][sel]
        t_hit = _march(rays.origin, rays.dirs[r], t_all[front][sel], step_t[r], shell, refs,
                       options.refine.surface_eps * bundle.radius, options)
        found = np.isfinite(t_hit)
        r, t_hit = r[found], t_hit[found]
        X = rays.origin + t_hit[:, None] * rays.dirs[r]
        c, w, seen = _shade(X, rays.origin, rays.dirs[r], pix[r], refs, camera, pose, eps, options)
        src = np.asarray(ids)[np.argmax(w, axis=1)]
        # surface no candidate sees (disocclusions): the best-aligned view of the whole bundle that does
        lost = np.flatnonzero(~seen)
        if lost.size:
            fb_color, fb_view = fallback_view(X[lost], all_refs, pose, eps, options.bicubic)
            ok = fb_view >= 0
            c[lost[ok]], src[lost[ok]], seen[lost[ok]] = fb_color[ok], fb_view[ok], True
        # a hit no view sees is space no reference could carve, not surface: this layer gives nothing
        nearer = seen & (t_hit < best_t[r])
        r = r[nearer]
        best_t[r], color[r], W[r], source[r] = t_hit[nearer], c[nearer], w[nearer], src[nearer]
    hit = np.isfinite(best_t)
    _store(out, hit, np.ones(hit.sum(), dtype=bool), color[hit], best_t[hit], W[hit], ids, source[hit])
    return out


def fallback_view(X, refs, pose, eps, bicubic):
    """For each point, the view (among all) that sees it with the smallest angle: (color, view or -1)."""
    best_angle = np.full(len(X), np.inf)
    best_view = np.full(len(X), -1)
    color = np.zeros((len(X), 6))
    for j, ref in enumerate(refs):
        uv, z = ref.project(X)
        taps = ref.taps(uv)
        d = ref.depth_at(taps)
        a = view_angle(X, ref.C, pose.center)
        better = np.isfinite(d) & (np.abs(z - d) < eps) & (a < best_angle)
        best_angle[better], best_view[better] = a[better], j
        color[better] = ref.attributes(taps, bicubic)[better]
    return color, best_view


def field_distance(shell, X: np.ndarray) -> np.ndarray:
    """Trilinear signed distance to the proxy at world points X (N, 3); +inf outside the grid."""
    g = (X - shell.field_origin) / shell.field_spacing
    nz, ny, nx = shell.field.shape
    size = np.array([nx, ny, nz])
    finite = np.all(np.isfinite(g), axis=1)
    i0 = np.floor(np.where(finite[:, None], g, -10)).astype(np.int64)
    inside = finite & np.all(i0 >= 0, axis=1) & np.all(i0 + 1 < size, axis=1)
    i0 = np.clip(i0, 0, size - 2)
    f = g - i0
    F = shell.field.astype(np.float64)
    out = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                     * (f[:, 2] if dz else 1 - f[:, 2]))
                out = out + w * F[i0[:, 2] + dz, i0[:, 1] + dy, i0[:, 0] + dx]
    return np.where(inside, out, np.inf)


def in_band(shell, X: np.ndarray) -> np.ndarray:
    """Between the shell (with one grid cell of slack) and the band's inner limit below the proxy."""
    d = field_distance(shell, X)
    return (d >= -shell.inner) & (d <= shell.offset + shell.field_spacing)


def _rank_within(ray_ids, t):
    order = np.lexsort((t, ray_ids))
    ranks = np.empty(len(t), dtype=np.int64)
    sorted_ids = ray_ids[order]
    start = np.r_[0, np.flatnonzero(np.diff(sorted_ids)) + 1]
    counts = np.diff(np.r_[start, len(sorted_ids)])
    ranks[order] = np.arange(len(t)) - np.repeat(start, counts)
    return ranks


def _march(origin, dirs, t0, dt, shell, refs, eps, options):
    """First t from t0 on, in steps dt, where the ray is occupied while it stays in the shell's band;
    refined by bisection. inf = the ray left the band first."""
    n = len(t0)
    found = np.full(n, np.inf)
    lo = t0.copy()
    active = np.ones(n, dtype=bool)
    for s in range(options.refine.march_steps * MAX_BAND_CROSSINGS + 1):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        t = t0[idx] + s * dt[idx]
        X = origin + t[:, None] * dirs[idx]
        band = in_band(shell, X)
        occ = band & occupied(X, refs, eps)
        found[idx[occ]] = t[occ]
        active[idx[occ | ~band]] = False
        lo[idx[~occ]] = t[~occ]
    hit = np.isfinite(found) & (found > t0)  # occupied right at the entry: the shell touches the surface
    a, b = lo[hit], found[hit]
    for _ in range(options.refine.bisection_steps):
        m = 0.5 * (a + b)
        occ = occupied(origin + m[:, None] * dirs[hit], refs, eps)
        b = np.where(occ, m, b)
        a = np.where(occ, a, m)
    found[hit] = b
    return found


def _shade(X, origin, dirs, pix, refs, camera, pose, eps, options):
    """Color the marched surface points X (N, 3) on the rays `dirs` (camera z = 1) of pixels `pix` from the
    candidates that see them (|z - d| < eps), each looked up where the ray meets its own depth (slid
    refine.slides times) and weighted by ULR times its agreement with the ray (refine.agreement).
    Returns (color (N, 6), normalized weights (N, K), seen (N,))."""
    z_virtual = (X @ pose.R.T + pose.t)[:, 2]
    colors, vis, error = [], [], []
    for ref in refs:
        uv, z = ref.project(X)
        d = ref.depth_at(ref.taps(uv))
        seen = np.flatnonzero(np.isfinite(d) & (np.abs(z - d) < eps))
        # in full, no early out (RefineOptions.slides)
        P, q = slide(ref, origin, dirs[seen], pose, ref.unproject(uv[seen], d[seen]), uv[seen], options.refine.slides)
        on = np.abs((P @ pose.R.T + pose.t)[:, 2] - z_virtual[seen]) < eps  # still the surface refine found
        visible = np.zeros(len(X), dtype=bool)
        visible[seen[on]] = True
        uv[seen] = q
        e = np.full(len(X), np.inf)
        e[seen[on]] = np.linalg.norm(project_points(camera, pose, P[on])[0] - pix[seen[on]], axis=1)
        vis.append(visible)
        error.append(e)
        colors.append(ref.attributes(ref.taps(uv), options.bicubic))
    vis = np.stack(vis, 1)
    W = ulr_weights(np.stack([view_angle(X, r.C, pose.center) for r in refs], 1)) * vis
    if options.refine.agreement > 0:  # the views whose surface agrees best with the ray
        error = np.stack(error, 1)
        closest = error.min(axis=1, keepdims=True)  # inf where no view sees the point: its weights are 0
        beyond = np.where(vis, error - np.where(np.isfinite(closest), closest, 0), 0)
        W *= np.exp(-(beyond / options.refine.agreement) ** 2)
    total = W.sum(1)
    covered = total > 0
    Wn = np.where(covered[:, None], W / np.where(covered, total, 1)[:, None], 0)
    return np.einsum("nk,knc->nc", Wn, np.stack(colors)), Wn, covered


def render_mesh(bundle: Bundle, camera: Camera, pose: Pose, options: RenderOptions) -> RenderResult:
    """The source mesh with its vertex colors (and the capture's Lambert shading unless relit), ray cast."""
    mesh = source_mesh(bundle)
    shading = None if options.light is not None else bundle.provenance.get("shading")
    out = _empty(camera, 1, [-1])
    rays = PixelRays(camera, pose)
    t, prim, buv = rays.cast(mesh)
    hit = np.isfinite(t)
    f = mesh.faces[prim[hit]]
    b = np.stack([1 - buv[hit].sum(1), buv[hit, 0], buv[hit, 1]], 1)
    colors = mesh.colors.astype(np.float64) / 255 if mesh.colors is not None else np.full((len(mesh.vertices), 3), 0.7)
    c = np.einsum("nk,nkc->nc", b, colors[f])
    lit = mesh_shading(shading)
    if lit is not None:
        n = np.einsum("nk,nkc->nc", b, mesh.normals[f])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        P = rays.origin + t[hit, None] * rays.dirs[hit]
        n *= np.sign(np.einsum("nd,nd->n", n, pose.center - P))[:, None]
        light, amb = lit
        c = c * (amb + (1 - amb) * np.maximum(n @ light, 0))[:, None]
    n = np.einsum("nk,nkc->nc", b, mesh.normals[f])
    covered = np.ones(hit.sum(), dtype=bool)
    _store(out, hit, covered, np.hstack([c, n]), t[hit], np.ones((hit.sum(), 1)), [-1])
    return out


def render_texmesh(bundle: Bundle, camera: Camera, pose: Pose, options: RenderOptions) -> RenderResult:
    """The textured mesh, ray cast; its texture read bilinearly with clamped edges (GL_LINEAR,
    CLAMP_TO_EDGE, no mipmaps: texmesh_fragment.glsl)."""
    tm = texmesh(bundle)
    if "_mesh" not in tm.__dict__:  # built once: its ray-casting scene is cached on it
        tm.__dict__["_mesh"] = tm.mesh
    mesh = tm.__dict__["_mesh"]
    out = _empty(camera, 1, [-1])
    rays = PixelRays(camera, pose)
    t, prim, buv = rays.cast(mesh)
    hit = np.isfinite(t)
    b = np.stack([1 - buv[hit].sum(1), buv[hit, 0], buv[hit, 1]], 1)
    size = np.array([tm.texture.shape[1], tm.texture.shape[0]])
    texel = np.clip(np.einsum("nk,nkc->nc", b, tm.uvs[prim[hit]]) * size, 0.5, size - 0.5)
    c = gather_bilinear(tm.texture.astype(np.float64) / 255, bilinear_taps(texel, *size))
    n = np.einsum("nk,nkc->nc", b, tm.normals[tm.faces[prim[hit]]])
    _store(out, hit, np.ones(hit.sum(), dtype=bool), np.hstack([c, n]), t[hit], np.ones((hit.sum(), 1)), [-1])
    return out
