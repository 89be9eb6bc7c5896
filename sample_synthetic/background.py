"""Textured backgrounds for synthetic captures, rendered as their own pass (background.glsl)
and composited under the object per supersample, so only images/ show them.

room: a static world-frame sphere around the object, a real scene SfM can use and MVS must mask;
turntable: a backdrop fixed to the camera, the same pixels in every view (wrong geometry for SfM);
table: the room with a textured table top the object rests on (the horizontal plane through its lowest
point, world up +z, TABLE_RADIUS object radii across), as textured as the object: what a photo of an
object on a table at home looks like, which masks and the closed surface must tell from the object.
"""
from __future__ import annotations

from dataclasses import dataclass

import moderngl
import numpy as np

from capture import Camera, Pose
from capture.runtime import gl

from .render import Shading

BACKGROUNDS = ("none", "room", "turntable", "table")
TABLE_RADIUS = 4.0  # object radii: wide enough that close views see only table behind the object
_MIN_EXTENT = 5.0  # object radii: far enough behind the object to read as scenery
_CAMERA_CLEARANCE = 1.5  # the room encloses the farthest camera with this margin
_TEXTURE_DENSITY = 2.0  # albedo units across one extent: features a few pixels wide at usual sizes
_SEED_OFFSET = 1009  # the background's pattern differs from the object's


@dataclass(frozen=True)
class Background:
    """A textured background: `kind` ("room", "turntable" or "table"), the room's `center` and `extent`
    (room, table: sphere radius; turntable: distance of the backdrop plane fixed to the camera); a
    table's top: the plane z = `table_z` (world), a disc of `table_radius` about the centre's axis."""

    kind: str
    center: tuple[float, float, float]
    extent: float
    table_z: float | None = None
    table_radius: float | None = None

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "center": list(self.center), "extent": self.extent,
             "texture": f"procedural albedo (albedo.glsl) with seed + {_SEED_OFFSET}, unlit"}
        if self.kind == "table":
            d.update(table_z=self.table_z, table_radius=self.table_radius)
        return d


def fit_background(kind: str, center: np.ndarray, radius: float, camera_centers: np.ndarray,
                   lowest_z: float | None = None) -> Background | None:
    """The background of `kind` sized from the object and the cameras (None for "none"); a table's
    top at the object's `lowest_z` (every camera must be above it).

    The extent depends only on the object unless a camera is far, so captures and renders at
    other cameras at similar distances share the same room.
    """
    if kind not in BACKGROUNDS:
        raise ValueError(f"background {kind!r}: use one of {', '.join(BACKGROUNDS)}")
    if kind == "none":
        return None
    farthest = float(np.max(np.linalg.norm(np.asarray(camera_centers) - center, axis=-1)))
    extent = max(_MIN_EXTENT * radius, _CAMERA_CLEARANCE * farthest)
    if kind != "table":
        return Background(kind, tuple(float(c) for c in center), extent)
    if lowest_z is None:
        raise ValueError("a table background needs the object's lowest point (lowest_z)")
    below = int(np.sum(np.asarray(camera_centers)[:, 2] <= lowest_z))
    if below:
        raise ValueError(f"background 'table': {below} camera(s) at or below the table top (z = {lowest_z:.3g}); "
                         "use a layout above the object's base (ring:N@E with E > 0, hemi:N, close:N)")
    return Background(kind, tuple(float(c) for c in center), extent, float(lowest_z), TABLE_RADIUS * radius)


class BackgroundRenderer:
    """Renders a `Background` at pinhole cameras; reuse it for every view of a capture."""

    def __init__(self, background: Background, shading: Shading = Shading()):
        self.background = background
        source = gl.load_shader(__file__, "albedo.glsl") + gl.load_shader(__file__, "background.glsl")
        ctx = gl.context()
        self.program = ctx.program(vertex_shader="#version 330\n#define VERTEX_SHADER\n" + source,
                                   fragment_shader="#version 330\n" + source)
        self.program["u_texture_scale"].value = shading.texture_scale * _TEXTURE_DENSITY / background.extent
        self.program["u_texture_seed"].value = shading.texture_seed + _SEED_OFFSET
        self.program["u_extent"].value = background.extent
        self.program["u_room"].value = background.kind in ("room", "table")
        self.program["u_table"].value = background.kind == "table"
        if background.kind == "table":
            self.program["u_table_z"].value = background.table_z - background.center[2]
            self.program["u_table_radius"].value = background.table_radius
        self.vao = ctx.vertex_array(self.program, [])
        self._targets: dict[tuple[int, int], tuple] = {}

    def render(self, camera: Camera, pose: Pose) -> np.ndarray:
        """The background seen by a pinhole camera, (H, W, 3) float32 in [0, 1]."""
        (fx, fy), (cx, cy) = camera.focal, camera.principal_point
        self.program["u_intrinsics"].value = (fx, fy, cx, cy)
        self.program["u_world_from_cam"].write(pose.R.astype("f4").tobytes())  # column-major: R^T
        self.program["u_camera_center"].value = tuple(pose.center - np.asarray(self.background.center))
        if camera.size not in self._targets:
            self._targets[camera.size] = gl.float_target(camera.size, (4,))
        fbo, (color,) = self._targets[camera.size]
        fbo.use()
        gl.context().disable(moderngl.DEPTH_TEST)
        self.vao.render(moderngl.TRIANGLES, vertices=3)
        return gl.read_texture(color)[..., :3]

    def release(self) -> None:
        for fbo, _ in self._targets.values():
            gl.release_target(fbo)
        for obj in (self.vao, self.program):
            obj.release()
        self._targets.clear()
