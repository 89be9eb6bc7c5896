"""GL backend: the renderers as moderngl shaders on float32 render targets (headless EGL), the twin of
impostor/cpu.py function by function: render_<method>(bundle, camera, pose, ids, weights, options),
render_mesh / render_texmesh(bundle, camera, pose, options), in the bundle's centred frame
(impostor.frame).

Everything per bundle (reference texture arrays, proxy buffers, programs) is uploaded once;
a frame only sets the candidate views' uniforms and draws. vdtm and perpixel draw in two passes: the
proxy into a surface buffer, then the method's shader on a screen triangle, once per pixel it covers;
their options and refine's are compiled in (methods.option_defines, a program per set). moderngl's
gc_mode is None here: a GL object lives in the context until released, so the renderer owns all it makes
and releases them when its bundle is dropped (gl_renderer); render targets are kept for the last few
sizes drawn.
"""
from __future__ import annotations

import time
import weakref
from collections import OrderedDict

import moderngl
import numpy as np

from capture import Camera, Pose, gl_projection
from capture.runtime import gl as glcontext

from .bundle import Bundle
from .frame import source_mesh, texmesh
from .lighting import mesh_shading
from .methods import (BASELINES, MAX_CANDIDATES, RenderOptions, RenderResult, cubic_support, glsl_defines, march_step,
                      option_defines)
from .views import uses_ulr

_CLIP_MARGIN = 1.05
_SCREEN_PASS = ("vdtm", "perpixel")  # shaded once per pixel the proxy's first pass covers
_TARGET_SIZES = 3  # a frame's own, its supersampled and its shadow map's: sizes beyond are released


def _src(name: str) -> str:
    return glcontext.load_shader(__file__, f"shaders/{name}.glsl")


def _set(prog: moderngl.Program, name: str, value):
    """Set a uniform the compiler kept (unused ones are optimized away); arrays as raw float32/int."""
    if name not in prog:
        return
    if isinstance(value, np.ndarray):
        prog[name].write(value.astype("f4").tobytes())
    else:
        prog[name].value = value


class GLRenderer:
    def __init__(self, bundle: Bundle):
        # the bundle holds its renderer, not the reverse: no cycle, so its last reference releases this
        self._bundle = weakref.ref(bundle)
        ctx = self.ctx = glcontext.context()
        self._objects: list = []  # every GL object made for the bundle, in creation order
        w, h = bundle.image_size
        n = len(bundle.views)
        color = np.zeros((n, h, w, 4), np.uint8)
        for i, v in enumerate(bundle.views):
            color[i, ..., :3] = v.color
            color[i, ..., 3] = cubic_support(v.depth) * 255
        self.ref_color = self._own(ctx.texture_array((w, h, n), 4, color.tobytes()))
        self.ref_depth = self._own(ctx.texture_array((w, h, n), 1, np.stack([v.depth for v in bundle.views])
                                                     .astype("f4").tobytes(), dtype="f4"))
        table = np.zeros((n, 5, 4), np.float32)
        for j, v in enumerate(bundle.views):
            table[j, :3, :3], table[j, :3, 3] = v.pose.R, v.pose.t
            table[j, 3] = (*v.camera.focal, *v.camera.principal_point)
            table[j, 4, :3] = v.pose.center
        self.view_table = self._own(ctx.texture((5, n), 4, table.tobytes(), dtype="f4"))
        for tex in (self.ref_color, self.ref_depth, self.view_table):
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)  # lookups are texelFetch, bilinear by hand
        self.programs: dict = {}  # by (name, option defines): options are compiled in (methods.option_defines)
        self._cache: dict = {}
        self._targets: OrderedDict = OrderedDict()  # by size, least recently drawn first

    @property
    def bundle(self) -> Bundle:
        bundle = self._bundle()
        if bundle is None:
            raise RuntimeError("this GL renderer's bundle was dropped, and its GL objects released with it: "
                               "hold the bundle while using gl_renderer(bundle)")
        return bundle

    # --- resources ---

    def _own(self, obj):
        self._objects.append(obj)
        return obj

    def release(self) -> None:
        """Release every GL object this renderer made (the context keeps them until then)."""
        for size in list(self._targets):
            self._release_target(size)
        for obj in reversed(self._objects):  # vertex arrays before their buffers and programs
            obj.release()
        self._objects.clear()
        self._cache.clear()
        self.programs.clear()

    def _program(self, name: str, defines: str = "") -> moderngl.Program:
        """The program of shaders/{name}_fragment.glsl with these option #defines, compiled on first use:
        proxy_surface is the proxy's first pass; vdtm and perpixel shade the pixels it covers (a screen
        triangle reading its targets); refine marches from its shell."""
        key = (name, defines)
        if key not in self.programs:
            if name == "proxy_surface":
                vertex, fragment = _src("proxy_vertex"), _src("proxy_surface_fragment")
            else:
                front = _src("proxy_gbuffer") if name in _SCREEN_PASS else ""
                vertex = _src("screen_vertex") if name in _SCREEN_PASS else _src("proxy_vertex")
                fragment = ("#version 330\n" + glsl_defines() + defines + _src("outputs") + _src("references")
                            + front + _src(f"{name}_fragment"))
            self.programs[key] = self._own(self.ctx.program(vertex_shader=vertex, fragment_shader=fragment))
        return self.programs[key]

    def _vao(self, key, mesh, program: moderngl.Program):
        if (key, program.glo) not in self._cache:
            if key not in self._cache:
                self._cache[key] = (self._own(self.ctx.buffer(mesh.vertices.astype("f4").tobytes())),
                                   self._own(self.ctx.buffer(mesh.faces.astype("u4").tobytes())))
            vbo, ibo = self._cache[key]
            self._cache[(key, program.glo)] = self._own(self.ctx.vertex_array(
                program, [(vbo, "3f", "in_position")], ibo, index_element_size=4))
        return self._cache[(key, program.glo)]

    def _screen_vao(self, program: moderngl.Program):
        if ("screen", program.glo) not in self._cache:
            self._cache[("screen", program.glo)] = self._own(self.ctx.vertex_array(program, []))
        return self._cache[("screen", program.glo)]

    def _proxy_surface(self, camera, pose, near, far, proxy, target) -> None:
        """The proxy's first pass: its depth, and the world point, camera z and face normal each pixel
        sees, for the shading pass to read. The costly shader then runs once per covered pixel: drawn over
        the proxy's small triangles, llvmpipe shaded each pixel several times (a 4x4 block per triangle
        that touches it) and every layer behind."""
        prog = self._program("proxy_surface")
        self._set_frame(prog, camera, pose, near, far)
        _set(prog, "u_camera_center", tuple(pose.center))
        surface = self._surface_target(target, camera.size)
        surface.use()
        self.ctx.depth_func = "<"
        self._vao(("lod", proxy.faces), proxy.mesh, prog).render()
        point, normal = surface.color_attachments
        point.use(5)
        normal.use(6)

    def _normals(self):
        """The reference normal maps, uploaded on the first lit frame (unlit frames never need them)."""
        if "normals" not in self._cache:
            w, h = self.bundle.image_size
            data = np.stack([v.normals for v in self.bundle.views]).astype("f4")
            tex = self._own(self.ctx.texture_array((w, h, len(self.bundle.views)), 3, data.tobytes(), dtype="f4"))
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self._cache["normals"] = tex
        return self._cache["normals"]

    def _field(self, proxy):
        key = ("field", proxy.faces)
        if key not in self._cache:
            nz, ny, nx = proxy.shell.field.shape
            tex = self._own(self.ctx.texture3d((nx, ny, nz), 1, proxy.shell.field.astype("f4").tobytes(), dtype="f4"))
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self._cache[key] = tex
        return self._cache[key]

    def _mesh_vao(self):
        if "mesh" not in self._cache:
            mesh = source_mesh(self.bundle)
            colors = (mesh.colors / 255.0 if mesh.colors is not None else np.full((len(mesh.vertices), 3), 0.7))
            normals = mesh.normals if mesh.normals is not None else mesh.vertex_normals()
            prog = self._own(self.ctx.program(
                vertex_shader=_src("mesh_vertex"), fragment_shader="#version 330\n" + _src("outputs") + _src("mesh_fragment")))
            vbo = self._own(self.ctx.buffer(np.hstack([mesh.vertices, normals, colors]).astype("f4").tobytes()))
            ibo = self._own(self.ctx.buffer(mesh.faces.astype("u4").tobytes()))
            self._cache["mesh"] = self._own(self.ctx.vertex_array(
                prog, [(vbo, "3f 3f 3f", "in_position", "in_normal", "in_color")], ibo, index_element_size=4))
            shading = mesh_shading(self.bundle.provenance.get("shading"))
            self._mesh_lit = shading is not None
            if shading is not None:
                _set(prog, "u_light_dir", tuple(shading[0]))
                _set(prog, "u_ambient", shading[1])
        return self._cache["mesh"]

    def _texmesh_vao(self):
        """The textured mesh as unindexed triangles (a uv per face corner: charts meet at seams)."""
        if "texmesh" not in self._cache:
            tm = texmesh(self.bundle)
            prog = self._own(self.ctx.program(
                vertex_shader=_src("mesh_vertex").replace("#version 330\n", "#version 330\n#define TEXTURED\n", 1),
                fragment_shader="#version 330\n" + _src("outputs") + _src("texmesh_fragment")))
            corners = np.hstack([tm.vertices[tm.faces].reshape(-1, 3), tm.normals[tm.faces].reshape(-1, 3),
                                 tm.uvs.reshape(-1, 2)])
            vbo = self._own(self.ctx.buffer(corners.astype("f4").tobytes()))
            size = tm.texture.shape[1], tm.texture.shape[0]
            texture = self._own(self.ctx.texture(size, 3, np.ascontiguousarray(tm.texture).tobytes(), alignment=1))
            texture.filter = (moderngl.LINEAR, moderngl.LINEAR)
            texture.repeat_x = texture.repeat_y = False  # clamped to the edge, as the CPU twin reads it
            self._cache["texmesh"] = (self._own(self.ctx.vertex_array(
                prog, [(vbo, "3f 3f 2f", "in_position", "in_normal", "in_uv")])), texture)
        return self._cache["texmesh"]

    def resident_bytes(self) -> int:
        """GPU memory the bundle holds now: reference textures, proxy buffers, and the fields and
        normal maps once a frame has needed them; render targets and the baselines left out."""
        def size(obj) -> int:
            if isinstance(obj, moderngl.Buffer):
                return obj.size
            if isinstance(obj, (moderngl.Texture, moderngl.TextureArray, moderngl.Texture3D)):
                extent = obj.layers if isinstance(obj, moderngl.TextureArray) else \
                    obj.depth if isinstance(obj, moderngl.Texture3D) else 1
                return obj.width * obj.height * extent * obj.components * int(obj.dtype[1:])
            return sum(size(o) for o in obj) if isinstance(obj, tuple) else 0
        return sum(size(o) for key, o in (("refs", self.ref_color), ("refs", self.ref_depth),
                                          ("refs", self.view_table), *self._cache.items()) if key not in BASELINES)

    def _target(self, size):
        if size in self._targets:
            self._targets.move_to_end(size)
        else:
            if len(self._targets) == _TARGET_SIZES:
                self._release_target(next(iter(self._targets)))
            ctx = self.ctx
            # half floats where 11 bits are plenty (color, source id, weights, normals); depth in float32
            textures = [ctx.texture(size, c, dtype=t) for c, t in
                        ((4, "f2"), (1, "f4"), (1, "f2"), (4, "f2"), (4, "f2"), (4, "f2"))]
            depth = ctx.depth_renderbuffer(size)
            # unlit frames write no normals: a framebuffer without that attachment saves the bandwidth
            self._targets[size] = {True: (ctx.framebuffer(textures, depth), textures),
                                   False: (ctx.framebuffer(textures[:5], depth), textures)}
        return self._targets[size]

    def _surface_target(self, target, size):
        """The proxy's first pass's framebuffer at `size` (world point and camera z, face normal), sharing
        the frame's depth; made at the first vdtm or perpixel frame of that size."""
        if "surface" not in target:
            textures = [self.ctx.texture(size, 4, dtype="f4") for _ in range(2)]
            target["surface"] = self.ctx.framebuffer(textures, target[True][0].depth_attachment)
        return target["surface"]

    def _release_target(self, size):
        target = self._targets.pop(size)
        target[False][0].release()
        surface = target.get("surface")
        if surface is not None:
            for texture in surface.color_attachments:
                texture.release()
            surface.release()
        glcontext.release_target(target[True][0])  # the lit framebuffer has every texture attached, and the depth

    # --- frame ---

    def _set_frame(self, prog, camera: Camera, pose: Pose, near, far, ids=None, weights=None, need_normals=False):
        _set(prog, "u_R", pose.R.T)
        _set(prog, "u_t", tuple(pose.t))
        _set(prog, "u_proj", gl_projection(camera.K, camera.width, camera.height, near, far).T)
        if ids is None:
            return
        (fx, fy), (cx, cy) = camera.focal, camera.principal_point
        _set(prog, "u_K", (fx, fy, cx, cy))
        _set(prog, "u_camera_center", tuple(pose.center))
        _set(prog, "u_ref_size", self.bundle.image_size)
        _set(prog, "u_count", len(ids))
        views = [self.bundle.views[int(i)] for i in ids]
        pad = MAX_CANDIDATES - len(ids)
        _set(prog, "u_layer", [int(i) for i in ids] + [0] * pad)
        _set(prog, "u_ref_R", np.concatenate([v.pose.R.T.reshape(-1) for v in views] + [np.zeros(9 * pad)]))
        _set(prog, "u_ref_t", np.concatenate([v.pose.t for v in views] + [np.zeros(3 * pad)]))
        Ks = [(v.camera.focal[0], v.camera.focal[1], *v.camera.principal_point) for v in views]
        _set(prog, "u_ref_K", np.array(Ks + [(1, 1, 0, 0)] * pad))
        _set(prog, "u_ref_C", np.concatenate([v.pose.center for v in views] + [np.zeros(3 * pad)]))
        _set(prog, "u_frame_w", np.concatenate([weights, np.zeros(pad)]))
        self.ref_color.use(0)
        self.ref_depth.use(1)
        self.view_table.use(3)
        _set(prog, "u_ref_color", 0)
        _set(prog, "u_ref_depth", 1)
        _set(prog, "u_view_table", 3)
        _set(prog, "u_view_count", len(self.bundle.views))
        if need_normals:
            self._normals().use(4)
            _set(prog, "u_ref_normal", 4)

    def clip_range(self, pose: Pose) -> tuple[float, float]:
        d = float(np.linalg.norm(pose.center - self.bundle.center))
        r = self.bundle.radius * _CLIP_MARGIN
        return max(d - r, r * 1e-3), d + r

    def render(self, camera: Camera, pose: Pose, method: str, ids, weights, options: RenderOptions) -> RenderResult:
        """One frame of `method` from the candidate views `ids` with per-frame `weights` (ignored by
        the baselines); normals are written when `options.light` is set (the caller relights)."""
        ctx = self.ctx
        t0 = time.perf_counter()
        target = self._target(camera.size)
        fbo, textures = target[options.light is not None]
        near, far = self.clip_range(pose)
        if method in BASELINES:
            ids, weights = np.array([-1]), np.array([1.0])
        radius = self.bundle.radius
        proxy = self.bundle.proxy(options.proxy_faces)
        need_normals = options.light is not None
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.front_face = "cw"  # gl_projection's y flip mirrors the winding

        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        if method == "mesh":
            ctx.disable(moderngl.CULL_FACE)
            vao = self._mesh_vao()
            self._set_frame(vao.program, camera, pose, near, far)
            _set(vao.program, "u_lit", self._mesh_lit and not need_normals)  # relit later
            _set(vao.program, "u_camera_center", tuple(pose.center))
            vao.render()
        elif method == "texmesh":
            ctx.disable(moderngl.CULL_FACE)
            vao, texture = self._texmesh_vao()
            self._set_frame(vao.program, camera, pose, near, far)
            texture.use(0)
            _set(vao.program, "u_texture", 0)
            vao.render()
        elif method in _SCREEN_PASS:
            ctx.disable(moderngl.CULL_FACE)
            self._proxy_surface(camera, pose, near, far, proxy, target)
            prog = self._program(method, option_defines(method, options, ulr=uses_ulr(self.bundle, options)))
            self._set_frame(prog, camera, pose, near, far, ids, weights, need_normals)
            _set(prog, "u_proxy_point", 5)
            _set(prog, "u_proxy_normal", 6)
            if method == "vdtm":
                _set(prog, "u_visibility_eps", options.visibility_eps * radius)
            else:
                _set(prog, "u_blend", options.perpixel.blend * radius)
            fbo.depth_mask = False  # the proxy's depth stays; only the pixels it covers pass GREATER
            fbo.use()
            ctx.depth_func = ">"
            self._screen_vao(prog).render(vertices=3)
            ctx.depth_func = "<"
            fbo.depth_mask = True
        else:
            prog = self._program(method, option_defines(method, options))
            self._set_frame(prog, camera, pose, near, far, ids, weights, need_normals)
            shell = proxy.shell
            self._field(proxy).use(2)
            _set(prog, "u_field", 2)
            _set(prog, "u_field_origin", tuple(shell.field_origin))
            _set(prog, "u_field_spacing", shell.field_spacing)
            _set(prog, "u_offset", shell.offset)
            _set(prog, "u_inner", shell.inner)
            _set(prog, "u_step", march_step(shell, options.refine.march_steps))
            _set(prog, "u_steps_per_band", options.refine.march_steps)
            _set(prog, "u_bisections", options.refine.bisection_steps)
            _set(prog, "u_surface_eps", options.refine.surface_eps * radius)
            _set(prog, "u_visibility_eps", options.visibility_eps * radius)
            _set(prog, "u_agreement", float(options.refine.agreement))
            _set(prog, "u_slides", options.refine.slides)
            _set(prog, "u_near_far", (near, far))
            ctx.enable(moderngl.CULL_FACE)
            ctx.cull_face = "back"
            self._vao(("shell", proxy.faces), shell.mesh, prog).render()
        ctx.disable(moderngl.CULL_FACE)
        ctx.finish()
        t_draw = time.perf_counter()
        # read as stored and convert only the channels kept (half to float is most of a read-back's time);
        # pixels nothing covers hold the clear's zeros (write_empty writes them too), so only source is masked
        color, z, source, w0, w1 = (glcontext.read_texture(t, native=True) for t in textures[:5])
        k = len(ids)
        covered = color[..., 3] > 0.5
        weights = w0[..., :k] if k <= 4 else np.concatenate([w0, w1[..., :k - 4]], -1)
        result = RenderResult(color[..., :3].astype(np.float32), z[..., 0].copy(),
                              np.where(covered, source[..., 0].astype(np.int16), np.int16(-1)),
                              weights.astype(np.float32), np.asarray(ids))
        if need_normals:
            result.normals = glcontext.read_texture(textures[5], native=True)[..., :3].astype(np.float32)
        result.timings_ms = {"draw": (t_draw - t0) * 1e3, "readback": (time.perf_counter() - t_draw) * 1e3}
        return result


def gl_renderer(bundle: Bundle) -> GLRenderer:
    """The bundle's GL renderer, created on first use (uploads happen once) and released when the
    bundle is dropped (its last reference: no garbage-collection pass needed)."""
    renderer = bundle.__dict__.get("_gl_renderer")
    if renderer is None:
        renderer = bundle.__dict__["_gl_renderer"] = GLRenderer(bundle)
        weakref.finalize(bundle, renderer.release).atexit = False  # at exit the context goes with the process
    return renderer


def render_vdtm(bundle: Bundle, camera: Camera, pose: Pose, ids, weights, options: RenderOptions) -> RenderResult:
    return gl_renderer(bundle).render(camera, pose, "vdtm", ids, weights, options)


def render_perpixel(bundle: Bundle, camera: Camera, pose: Pose, ids, weights, options: RenderOptions) -> RenderResult:
    return gl_renderer(bundle).render(camera, pose, "perpixel", ids, weights, options)


def render_refine(bundle: Bundle, camera: Camera, pose: Pose, ids, weights, options: RenderOptions) -> RenderResult:
    return gl_renderer(bundle).render(camera, pose, "refine", ids, weights, options)


def render_mesh(bundle: Bundle, camera: Camera, pose: Pose, options: RenderOptions) -> RenderResult:
    return gl_renderer(bundle).render(camera, pose, "mesh", None, None, options)


def render_texmesh(bundle: Bundle, camera: Camera, pose: Pose, options: RenderOptions) -> RenderResult:
    return gl_renderer(bundle).render(camera, pose, "texmesh", None, None, options)
