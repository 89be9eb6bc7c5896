"""The one rendering API: render(bundle, camera, pose, method, options, backend) -> RenderResult.

Methods: vdtm (§2.2, barycentric on the view sphere or angle/ULR weights, visibility-tested),
perpixel (§4.3, closest back-projected reference point), refine (ray march from a conservative
shell against the reference depth maps, fig. 4.14); the baselines mesh (the source mesh, vertex
colours) and texmesh (a decimated surface textured from the photos, impostor.texmesh).
Backends: 'gl' (impostor/gl.py, moderngl shaders, float32 targets) and 'cpu' (impostor/cpu.py, numpy,
float64), twins with one signature: the candidate views are chosen here, once, and both render in the
bundle's centred frame (impostor.frame). Supersampling, relighting and refine's fallback are built
here on top of either.
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from capture import Camera, Pose

from . import cpu, gl, lighting
from .bundle import Bundle
from .frame import centred, is_centred, shifted
from .methods import (BASELINES, EXACT_DEPTH_DEFAULTS, METHODS, RECONSTRUCTION_DEFAULTS, RenderOptions, RenderResult,
                      option, with_options)
from .views import frame_views

BACKENDS = {"gl": gl, "cpu": cpu}


def render(bundle: Bundle, camera: Camera, pose: Pose, method: str = "perpixel",
           options: RenderOptions = RenderOptions(), backend: str = "gl") -> RenderResult:
    """Render `bundle` at (camera, pose); see the module docstring for methods and backends."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if not camera.is_pinhole:
        raise ValueError("render cameras must be pinhole (undistorted)")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be 'gl' or 'cpu', got {backend!r}")
    options = resolved(bundle, options, method)
    options = replace(options, proxy_faces=bundle.proxy(options.proxy_faces).faces)
    if not is_centred(bundle):
        pose, bundle = shifted(pose, np.asarray(bundle.center, dtype=np.float64)), centred(bundle)
    t0 = time.perf_counter()
    if options.supersample > 1:
        result = _supersampled(bundle, camera, pose, method, options, backend)
    elif options.light is not None:
        result = _relit(bundle, camera, pose, method, options, backend)
    else:
        result = _draw(bundle, camera, pose, method, options, backend)
        result.timings_ms.setdefault("total", (time.perf_counter() - t0) * 1e3)
    result.proxy_faces = None if method in BASELINES else options.proxy_faces
    return result


def _draw(bundle, camera, pose, method, options, backend) -> RenderResult:
    """The backend's frame of `method` (with normals when `options.light` is set), and refine's
    fallback pass."""
    module = BACKENDS[backend]
    if method in BASELINES:
        return getattr(module, f"render_{method}")(bundle, camera, pose, options)
    ids, weights = frame_views(bundle, pose, method, options)
    result = getattr(module, f"render_{method}")(bundle, camera, pose, ids, weights, options)
    if method == "refine" and options.refine.fallback:
        t0 = time.perf_counter()
        fallback = _draw(bundle, camera, pose, "perpixel", options, backend)
        fallback.timings_ms["total"] = (time.perf_counter() - t0) * 1e3
        _fill_from(result, fallback)
    return result


def from_reconstruction(bundle: Bundle) -> bool:
    return (bundle.provenance.get("shading") or {}).get("source") == "photographs"  # as bake marks a WORK folder's


def resolved(bundle: Bundle, options: RenderOptions, method: str | None = None) -> RenderOptions:
    """`options` with what it left None taken from what was measured best for `method` on this bundle
    (bundle.tuned), else from what its bake's check set (provenance render_defaults: refine's
    fallback, impostor.bake.refine_check), else from the defaults for this kind of bundle."""
    defaults = RECONSTRUCTION_DEFAULTS if from_reconstruction(bundle) else EXACT_DEPTH_DEFAULTS
    defaults = {**defaults, **bundle.provenance.get("render_defaults", {}).get(method, {}),
                **bundle.tuned.get(method, {})}
    missing = {k: v for k, v in defaults.items() if option(options, k) is None}
    return with_options(options, missing) if missing else options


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
    result = _draw(bundle, camera, pose, method, options, backend)
    shadow = None
    if options.shadows:
        light_camera, light_pose = lighting.light_view(bundle, options.light, options.shadow_size)
        depth = render(bundle, light_camera, light_pose, method, replace(options, light=None), backend).depth
        shadow = (depth, light_camera, light_pose, options.shadow_bias * bundle.radius)
    lighting.relight(result, camera, pose, options.light, options.ambient, shadow)
    result.timings_ms["total"] = (time.perf_counter() - t0) * 1e3
    return result
