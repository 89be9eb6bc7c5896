"""Headless OpenGL helpers below every renderer (impostor's GL backend, the synthetic renderer, the
viewer): one EGL context per process (two standalone contexts render silently wrong images here),
float32 targets, read-back, shader sources."""
from __future__ import annotations

import os

import moderngl
import numpy as np

_CONTEXT: moderngl.Context | None = None
GL_VERSION = 330


def context() -> moderngl.Context:
    """The process's one standalone GL context (EGL: no display needed; llvmpipe or a GPU)."""
    global _CONTEXT
    if _CONTEXT is None:
        backend = os.environ.get("PHOTOIMPOSTOR_GL_BACKEND", "egl")
        try:
            _CONTEXT = moderngl.create_standalone_context(require=GL_VERSION, backend=backend)
        except Exception as e:  # moderngl raises plain Exception for missing drivers
            raise RuntimeError(
                f"could not create a headless OpenGL {GL_VERSION / 100:.1f} context with backend {backend!r}: {e}. "
                "On Debian/Ubuntu install libegl1 libegl-mesa0 libgl1-mesa-dri (bash setup.sh does).") from e
    return _CONTEXT


def adopt_context(ctx: moderngl.Context) -> None:
    """Make a window's context the process's one context (the viewer), before anything rendered."""
    global _CONTEXT
    if _CONTEXT is not None and _CONTEXT is not ctx:
        raise RuntimeError("a GL context is in use already: adopt the window's context before the first render")
    _CONTEXT = ctx


def renderer_name() -> str:
    return context().info["GL_RENDERER"]


def float_target(size: tuple[int, int], channels: tuple[int, ...]) -> tuple[moderngl.Framebuffer, list]:
    """Framebuffer with one float32 texture per entry of `channels` (components each) and a depth buffer."""
    ctx = context()
    textures = [ctx.texture(size, c, dtype="f4") for c in channels]
    depth = ctx.depth_renderbuffer(size)
    return ctx.framebuffer(color_attachments=textures, depth_attachment=depth), textures


def release_target(fbo: moderngl.Framebuffer) -> None:
    """Release a framebuffer and what is attached to it (releasing the framebuffer alone leaves its
    textures and depth buffer in the context)."""
    attached = [*fbo.color_attachments, fbo.depth_attachment]
    fbo.release()
    for obj in attached:
        if obj is not None:
            obj.release()


def read_texture(texture: moderngl.Texture, native: bool = False) -> np.ndarray:
    """(H, W, C) float32 (from f4 or f2 textures), first row = first GL row (our projections put the
    image top there); native: in the texture's own dtype (float16 from f2), unconverted and read-only."""
    w, h = texture.size
    dtype = {"f4": np.float32, "f2": np.float16}[texture.dtype]
    pixels = np.frombuffer(texture.read(), dtype=dtype).reshape(h, w, texture.components)
    return pixels if native else pixels.astype(np.float32)


def load_shader(package_file: str, name: str) -> str:
    """Source of a .glsl file next to `package_file` (a module's __file__)."""
    path = os.path.join(os.path.dirname(package_file), name)
    with open(path) as f:
        return f.read()
