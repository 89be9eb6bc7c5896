"""The one rendering API: render(bundle, camera, pose, method, options, backend) -> RenderResult.

Methods: vdtm (§2.2, barycentric on the view sphere or angle/ULR weights, visibility-tested),
perpixel (§4.3, closest back-projected reference point), refine (ray march from a conservative
shell against the reference depth maps, fig. 4.14), mesh (the source mesh, the baseline).
Backends: 'gl' (moderngl shaders, float32 targets) and 'cpu' (numpy reference, float64).
Both render in the bundle's centred frame (`centred`): float32 keeps its precision for an object of
any size at any distance from the origin (1e-3 units across, 1e5 units away).
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from capture import Camera, Pose
from capture.mesh import read_mesh

from . import cpu, lighting
from .bundle import Bundle
from .methods import EXACT_DEPTH_DEFAULTS, METHODS, RECONSTRUCTION_DEFAULTS, RenderOptions, RenderResult
from .views import candidate_views


def frame_views(bundle: Bundle, pose: Pose, method: str, options: RenderOptions):
    """The candidate reference views of this frame and their per-frame weights."""
    k = options.refine_candidates if method == "refine" else options.candidates
    if method == "vdtm" and options.vdtm_weights == "barycentric":
        if bundle.view_sphere_level is None:
            raise ValueError("vdtm_weights='barycentric' needs an octahedral bundle (baked from an octa:K layout)")
        k = 3
    return candidate_views(bundle, pose, k)


def uses_ulr(bundle: Bundle, options: RenderOptions) -> bool:
    if options.vdtm_weights == "auto":
        return bundle.view_sphere_level is None or options.candidates != 3
    return options.vdtm_weights == "ulr"


def source_mesh(bundle: Bundle):
    cache = bundle.__dict__.setdefault("_source_mesh", {})
    if "mesh" not in cache:
        path = bundle.source_mesh_path()
        if path is None:
            raise ValueError("this bundle records no source mesh; the 'mesh' baseline needs one")
        cache["mesh"] = _translated(read_mesh(path), -bundle.__dict__.get("_frame_offset", np.zeros(3)))
    return cache["mesh"]


def _translated(mesh, by: np.ndarray):
    return replace(mesh, vertices=mesh.vertices + by)


def _shifted(pose: Pose, offset: np.ndarray) -> Pose:
    """The same camera in a frame whose origin is `offset` (world): x = R (X' + offset) + t."""
    return Pose(pose.R, pose.t + pose.R @ offset)


def centred(bundle: Bundle) -> Bundle:
    """The bundle in a frame translated to its centre (made once, float64): what the backends render.
    Depth is camera z and normals are directions, so nothing a render returns moves with the frame."""
    offset = np.asarray(bundle.center, dtype=np.float64)
    if not offset.any() or "_frame_offset" in bundle.__dict__:
        return bundle
    if "_centred" not in bundle.__dict__:
        proxies = [replace(p, mesh=_translated(p.mesh, -offset), shell=None if p.shell is None else replace(
            p.shell, mesh=_translated(p.shell.mesh, -offset), field_origin=p.shell.field_origin - offset))
            for p in bundle.proxies]
        frame = replace(bundle, views=[replace(v, pose=_shifted(v.pose, offset)) for v in bundle.views],
                        proxies=proxies, center=np.zeros(3))
        frame.__dict__["_frame_offset"] = offset
        bundle.__dict__["_centred"] = frame
    return bundle.__dict__["_centred"]


def render(bundle: Bundle, camera: Camera, pose: Pose, method: str = "perpixel",
           options: RenderOptions = RenderOptions(), backend: str = "gl") -> RenderResult:
    """Render `bundle` at (camera, pose); see the module docstring for methods and backends."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if not camera.is_pinhole:
        raise ValueError("render cameras must be pinhole (undistorted)")
    if backend not in ("gl", "cpu"):
        raise ValueError(f"backend must be 'gl' or 'cpu', got {backend!r}")
    options = resolved(bundle, options)
    if "_frame_offset" not in bundle.__dict__:
        pose, bundle = _shifted(pose, np.asarray(bundle.center, dtype=np.float64)), centred(bundle)
    if options.supersample > 1:
        return _supersampled(bundle, camera, pose, method, options, backend)
    if options.light is not None:
        return _relit(bundle, camera, pose, method, options, backend)
    t0 = time.perf_counter()
    if backend == "cpu":
        if method == "mesh":
            shading = None if options.light is not None else bundle.provenance.get("shading")
            result = cpu.render_mesh(source_mesh(bundle), camera, pose, shading)
        else:
            ids, w = frame_views(bundle, pose, method, options)
            if method == "vdtm":
                result = cpu.render_vdtm(bundle, camera, pose, ids, w, options, uses_ulr(bundle, options))
            elif method == "perpixel":
                result = cpu.render_perpixel(bundle, camera, pose, ids, options)
            else:
                result = cpu.render_refine(bundle, camera, pose, ids, w, options)
    else:
        from .glbackend import gl_renderer

        result = gl_renderer(bundle).render(camera, pose, method, options)
    if method == "refine" and options.refine_fallback:
        _fill_from(result, render(bundle, camera, pose, "perpixel", options, backend))
    result.timings_ms.setdefault("total", (time.perf_counter() - t0) * 1e3)
    return result


def from_reconstruction(bundle: Bundle) -> bool:
    return (bundle.provenance.get("shading") or {}).get("source") == "photographs"  # as bake marks a WORK folder's


def resolved(bundle: Bundle, options: RenderOptions) -> RenderOptions:
    """`options` with what it left None taken from the defaults for this kind of bundle."""
    defaults = RECONSTRUCTION_DEFAULTS if from_reconstruction(bundle) else EXACT_DEPTH_DEFAULTS
    missing = {k: v for k, v in defaults.items() if getattr(options, k) is None}
    return replace(options, **missing) if missing else options


def _fill_from(result: RenderResult, fallback: RenderResult) -> None:
    """Where `result` is empty, `fallback`'s pixels (blend weights zero: its candidates differ)."""
    fill = ~result.mask & fallback.mask
    result.color[fill], result.depth[fill], result.source[fill] = fallback.color[fill], fallback.depth[fill], \
        fallback.source[fill]
    result.weights[fill] = 0
    if result.normals is not None and fallback.normals is not None:
        result.normals[fill] = fallback.normals[fill]
    result.timings_ms["fallback"] = fallback.timings_ms.get("total", 0.0)
    if "draw" in result.timings_ms:  # refine's cost includes its fallback pass
        result.timings_ms["draw"] += fallback.timings_ms.get("draw", 0.0)


def _supersampled(bundle, camera, pose, method, options, backend) -> RenderResult:
    """Box-filtered color over s x s samples (premultiplied by coverage, as the references are);
    the mask is the majority of samples; depth, source and weights from each block's first sample;
    normals averaged over the covered samples, shadow where most covered samples are shadowed."""
    s = options.supersample
    big = render(bundle, camera.scaled(s), pose, method, replace(options, supersample=1), backend)
    h, w = camera.height, camera.width

    def blocks(a):
        return a[:h * s, :w * s].reshape(h, s, w, s, *a.shape[2:])

    covered = blocks(big.mask).mean(axis=(1, 3)) >= 0.5
    color = blocks(big.color * big.mask[..., None]).mean(axis=(1, 3))
    first = (slice(None), 0, slice(None), 0)
    depth_first = blocks(big.depth)[first]
    depth_any = np.where(blocks(big.mask), blocks(big.depth), np.inf).min(axis=(1, 3))
    depth = np.where(covered, np.where(depth_first > 0, depth_first, depth_any), 0).astype(np.float32)
    samples = np.maximum(blocks(big.mask).sum(axis=(1, 3)), 1)
    normals = shadow = None
    if big.normals is not None:
        normals = (blocks(big.normals * big.mask[..., None]).sum(axis=(1, 3)) / samples[..., None]
                   * covered[..., None]).astype(np.float32)
    if big.shadow is not None:
        shadow = covered & (blocks(big.shadow & big.mask).sum(axis=(1, 3)) * 2 > samples)
    return RenderResult(np.where(covered[..., None], color, 0).astype(np.float32), depth,
                        np.where(covered, blocks(big.source)[first], -1).astype(np.int16),
                        blocks(big.weights)[first] * covered[..., None], big.view_ids,
                        {**big.timings_ms, "supersample": s}, normals, shadow)


def _relit(bundle, camera, pose, method, options, backend) -> RenderResult:
    """Albedo + normals from the method, a shadow map of the impostor seen from the light, then Lambert."""
    if not bundle.relightable:
        raise ValueError("relighting needs a bundle of albedo, baked from an unlit capture (synth --unlit); "
                         "this bundle's colors have their capture's lighting baked in")
    t0 = time.perf_counter()
    result = _render_unlit_with_normals(bundle, camera, pose, method, options, backend)
    shadow = None
    if options.shadows:
        light_camera, light_pose = lighting.light_view(bundle, options.light, options.shadow_size)
        depth = render(bundle, light_camera, light_pose, method, replace(options, light=None), backend).depth
        shadow = (depth, light_camera, light_pose, options.shadow_bias * bundle.radius)
    lighting.relight(result, camera, pose, options.light, options.ambient, shadow)
    result.timings_ms["total"] = (time.perf_counter() - t0) * 1e3
    return result


def _render_unlit_with_normals(bundle, camera, pose, method, options, backend) -> RenderResult:
    """The method's output with normals (the light in `options` asks the backends for them)."""
    if backend == "cpu":
        return render(bundle, camera, pose, method, replace(options, light=None), "cpu")  # CPU always blends normals
    from .glbackend import gl_renderer

    result = gl_renderer(bundle).render(camera, pose, method, options)
    if method == "refine" and options.refine_fallback:
        _fill_from(result, _render_unlit_with_normals(bundle, camera, pose, "perpixel", options, backend))
    return result
