"""Exact ground-truth renders of a mesh through moderngl (headless EGL, float32 targets).

Per view: shaded color, camera-space z, world normals and coverage mask, all sampled
at the pixel centers of COLMAP's corner convention (see capture.geometry.gl_projection).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import moderngl
import numpy as np

from capture import Camera, Pose, gl_projection, sample_bilinear
from capture.mesh import Mesh
from capture.runtime import gl

if TYPE_CHECKING:
    from .background import BackgroundRenderer

_CLIP_MARGIN = 1.02  # near/far bracket the bounding sphere with this margin
_ALBEDO_COLUMNS = 1024


@dataclass(frozen=True)
class Shading:
    """How the scene is lit: Lambert from a fixed directional light plus ambient, or unlit albedo."""

    lit: bool = True
    light_direction: tuple[float, float, float] = (0.45, -0.35, 0.82)
    ambient: float = 0.35
    texture_scale: float = 1.0
    texture_seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def light_unit(self) -> np.ndarray:
        d = np.asarray(self.light_direction, dtype=np.float64)
        n = np.linalg.norm(d)
        if not np.isfinite(n) or n < 1e-12:
            raise ValueError(f"light direction {self.light_direction} has no length")
        return d / n


class SceneRenderer:
    """Renders one mesh with the procedural albedo; reuse it for every view of a capture."""

    def __init__(self, mesh: Mesh, shading: Shading = Shading()):
        self.mesh, self.shading = mesh, shading
        self.center, self.radius = mesh.bounding_sphere()
        ctx = gl.context()
        albedo = gl.load_shader(__file__, "albedo.glsl")
        self.program = ctx.program(
            vertex_shader=gl.load_shader(__file__, "scene_vertex.glsl"),
            fragment_shader="#version 330\n" + albedo + gl.load_shader(__file__, "scene_fragment.glsl"))
        normals = mesh.normals if mesh.normals is not None else mesh.vertex_normals()
        vertices = np.hstack([mesh.vertices, normals]).astype("f4")
        self.vbo = ctx.buffer(vertices.tobytes())
        self.ibo = ctx.buffer(mesh.faces.astype("u4").tobytes())
        self.vao = ctx.vertex_array(self.program, [(self.vbo, "3f 3f", "in_position", "in_normal")],
                                    self.ibo, index_element_size=4)
        self.program["u_light_dir"].value = tuple(self.shading.light_unit)
        self.program["u_ambient"].value = self.shading.ambient
        self.program["u_lit"].value = self.shading.lit
        self._set_texture_uniforms(self.program)
        self._targets: dict[tuple[int, int], tuple] = {}

    def _set_texture_uniforms(self, program: moderngl.Program) -> None:
        program["u_texture_scale"].value = self.shading.texture_scale
        program["u_texture_seed"].value = self.shading.texture_seed

    def clip_range(self, pose: Pose) -> tuple[float, float]:
        d = float(np.linalg.norm(pose.center - self.center))
        r = self.radius * _CLIP_MARGIN
        return max(d - r, r * 1e-3), d + r

    def _target(self, size: tuple[int, int]):
        if size not in self._targets:
            self._targets[size] = gl.float_target(size, (4, 1, 4))
        return self._targets[size]

    def render_pinhole(self, camera: Camera, pose: Pose) -> dict[str, np.ndarray]:
        """One pass at the camera's resolution: color (H,W,3) float32 in [0,1], depth (H,W), normals (H,W,3), mask."""
        if not camera.is_pinhole:
            raise ValueError("render_pinhole needs a pinhole camera; use render() for distorted models")
        ctx = gl.context()
        fbo, (color, z, normal) = self._target(camera.size)
        near, far = self.clip_range(pose)
        proj = gl_projection(camera.K, camera.width, camera.height, near, far)
        self.program["u_R"].write(pose.R.T.astype("f4").tobytes())  # GLSL matrices are column-major
        self.program["u_t"].value = tuple(pose.t)
        self.program["u_proj"].write(proj.T.astype("f4").tobytes())
        self.program["u_camera_center"].value = tuple(pose.center)
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)  # the y-flipped projection reverses winding
        self.vao.render(moderngl.TRIANGLES)
        rgba = gl.read_texture(color)
        depth = gl.read_texture(z)[..., 0]
        normals = gl.read_texture(normal)[..., :3]
        mask = rgba[..., 3] > 0.5
        depth[~mask] = 0.0
        normals[~mask] = 0.0
        return {"color": rgba[..., :3], "depth": depth, "normals": normals, "mask": mask}

    def render(self, camera: Camera, pose: Pose, supersample: int = 2,
               background: BackgroundRenderer | None = None) -> dict[str, np.ndarray]:
        """Ground truth at `camera` (any supported model): color anti-aliased by `supersample`^2
        samples per pixel, over `background` (black if None); depth, normals and mask of the object
        only, exact at pixel centers.

        Distorted cameras render a pinhole canvas covering their field of view and resample it:
        color bilinearly, depth as bilinear inverse depth (exact on planes), mask where all four
        neighbours are covered.
        """
        if camera.is_pinhole:
            out = self.render_pinhole(camera, pose)
            if supersample > 1:
                fine = camera.scaled(supersample)
                out["color"] = _box_downsample(_over(self.render_pinhole(fine, pose), background, fine, pose),
                                               supersample)
            else:
                out["color"] = _over(out, background, camera, pose)
            return out
        canvas, offset = _pinhole_canvas(camera)
        src = self.render(canvas, pose, supersample, background)
        (fx, fy), (cx, cy) = camera.focal, camera.principal_point
        xy = camera.pixel_rays(camera.pixel_centers())[..., :2]
        uv = np.stack([fx * xy[..., 0] + cx, fy * xy[..., 1] + cy], axis=-1) - offset
        inv = np.where(src["depth"] > 0, 1.0 / np.maximum(src["depth"], 1e-30), 0.0)
        inv_d = sample_bilinear(inv, uv)
        valid = np.isfinite(inv_d) & (inv_d > 0)
        depth = np.where(valid, 1.0 / np.where(valid, inv_d, 1.0), 0.0).astype(np.float32)
        normals = np.nan_to_num(sample_bilinear(src["normals"], uv))
        normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
        normals[~valid] = 0.0
        color = _sample_color(src["color"], uv)
        return {"color": color, "depth": depth, "normals": normals.astype(np.float32), "mask": valid}

    def vertex_albedo(self) -> np.ndarray:
        """The procedural albedo evaluated by the same GLSL at every vertex, (N, 3) uint8."""
        ctx = gl.context()
        albedo = gl.load_shader(__file__, "albedo.glsl")
        points = gl.load_shader(__file__, "albedo_points.glsl")
        prog = ctx.program(vertex_shader="#version 330\n#define VERTEX_SHADER\n" + albedo + points,
                           fragment_shader="#version 330\n" + albedo + points)
        self._set_texture_uniforms(prog)
        n = len(self.mesh.vertices)
        rows = -(-n // _ALBEDO_COLUMNS)
        prog["u_columns"].value, prog["u_rows"].value = _ALBEDO_COLUMNS, rows
        fbo, (tex,) = gl.float_target((_ALBEDO_COLUMNS, rows), (4,))
        vao = ctx.vertex_array(prog, [(self.vbo, "3f 12x", "in_position")])
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        ctx.disable(moderngl.DEPTH_TEST)
        vao.render(moderngl.POINTS)
        rgb = gl.read_texture(tex).reshape(-1, 4)[:n, :3]
        for obj in (vao, prog):
            obj.release()
        gl.release_target(fbo)
        return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)

    def release(self) -> None:
        for fbo, _ in self._targets.values():
            gl.release_target(fbo)
        for obj in (self.vao, self.vbo, self.ibo, self.program):
            obj.release()
        self._targets.clear()


def _over(pinhole: dict[str, np.ndarray], background: BackgroundRenderer | None, camera: Camera,
          pose: Pose) -> np.ndarray:
    """The color of a pinhole render over the background; per supersample, so silhouettes blend by coverage."""
    if background is None:
        return pinhole["color"]
    return np.where(pinhole["mask"][..., None], pinhole["color"], background.render(camera, pose))


def _box_downsample(image: np.ndarray, factor: int) -> np.ndarray:
    h, w = image.shape[0] // factor, image.shape[1] // factor
    return image[:h * factor, :w * factor].reshape(h, factor, w, factor, -1).mean(axis=(1, 3))


def _pinhole_canvas(camera: Camera, pad: int = 2) -> tuple[Camera, np.ndarray]:
    """A pinhole camera with the same K whose image covers where `camera`'s pixels look."""
    (fx, fy), (cx, cy) = camera.focal, camera.principal_point
    h, w = camera.height, camera.width
    border = np.concatenate([np.stack([np.linspace(0, w, 64), np.full(64, y)], -1) for y in (0, h)]
                            + [np.stack([np.full(64, x), np.linspace(0, h, 64)], -1) for x in (0, w)])
    xy = camera.pixel_rays(np.concatenate([border, camera.pixel_centers().reshape(-1, 2)[::97]]))[..., :2]
    uv = np.stack([fx * xy[:, 0] + cx, fy * xy[:, 1] + cy], -1)
    lo = np.floor(uv.min(axis=0)) - pad
    hi = np.ceil(uv.max(axis=0)) + pad
    size = (hi - lo).astype(int)
    return Camera.pinhole(fx, fy, cx - lo[0], cy - lo[1], int(size[0]), int(size[1])), lo


def _sample_color(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    import cv2

    maps = (uv - 0.5).astype(np.float32)  # cv2.remap samples at integer pixel centers
    return cv2.remap(image.astype(np.float32), maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
