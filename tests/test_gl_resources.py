"""GL objects live as long as what they draw: a loop of bake -> render -> drop, as tuning and
leave-one-out run it, keeps the context's live objects and the process's resident memory flat."""
import ctypes

import numpy as np
import psutil
import pytest

from capture import Camera
from capture.runtime import gl
from capture.layouts import ViewSphere, poses_from_directions
from capture.mesh import read_mesh
from impostor.bake import bake
from impostor.bundle import read_bundle
from impostor.methods import RenderOptions
from impostor.render import render
from impostor.texmesh import TexmeshOptions
from sample_synthetic.render import SceneRenderer, Shading
from sample_synthetic.synth import SynthSettings, frame_distance, synthesize

SIZE = 96
ITERATIONS = 8
LIGHT = (0.3, 0.2, 0.9)
# Resident growth from the 2nd iteration to the 8th, llvmpipe: 0.0-0.2 MiB in 3 runs with each bundle's
# objects released; 307 MiB (612 -> 919) when they were not, up to 67 MiB a dropped bundle (its
# textures, targets and JIT-compiled programs). The bound sits between: 40x the noise, 1/8 of one leak.
RSS_GROWTH_MIB = 8.0
_GL_IS = {"texture": "glIsTexture", "buffer": "glIsBuffer", "vertex array": "glIsVertexArray",
          "framebuffer": "glIsFramebuffer", "renderbuffer": "glIsRenderbuffer", "program": "glIsProgram"}


def _gl_library():
    for name in ("libOpenGL.so.0", "libGL.so.1"):  # glvnd dispatches to the current (EGL) context
        try:
            lib = ctypes.CDLL(name)
        except OSError:
            continue
        for function in _GL_IS.values():
            getattr(lib, function).restype, getattr(lib, function).argtypes = ctypes.c_ubyte, [ctypes.c_uint]
        return lib
    pytest.skip("neither libOpenGL.so.0 nor libGL.so.1 to ask the context for its objects")


def live_gl_objects() -> dict[str, int]:
    """The context's live objects of each kind, asked of GL itself (moderngl keeps no registry, and
    an object whose Python wrapper was collected without release() lives on in the context): every
    name up to one made now is tested."""
    lib, ctx = _gl_library(), gl.context()
    probes = [ctx.texture((1, 1), 1), ctx.buffer(reserve=4), ctx.renderbuffer((1, 1))]
    probes.append(ctx.framebuffer(probes[2]))
    probes.append(ctx.program(vertex_shader="#version 330\nvoid main() { gl_Position = vec4(0); }\n"))
    probes.append(ctx.vertex_array(probes[4], []))
    highest = max(p.glo for p in probes)
    for p in reversed(probes):
        p.release()
    return {kind: sum(getattr(lib, function)(n) for n in range(1, highest + 1)) for kind, function in _GL_IS.items()}


def resident_mib() -> float:
    return psutil.Process().memory_info().rss / 2**20


@pytest.fixture(scope="module")
def capture_root(tmp_path_factory):
    """An unlit (relightable) torus, so every cache is filled: normal maps, shadow maps, baselines."""
    root = tmp_path_factory.mktemp("gl_resources")
    synthesize(root / "capture", SynthSettings(scene="torus", layout="octa:1", size=(SIZE, SIZE),
                                               shading=Shading(lit=False)), progress=False)
    return root


def _render_everything(bundle, camera, pose):
    for method in ("vdtm", "perpixel", "refine", "mesh", "texmesh"):
        render(bundle, camera, pose, method)
    render(bundle, camera, pose, "refine", RenderOptions(light=LIGHT))  # normal maps, a shadow-map target
    render(bundle, camera, pose, "perpixel", RenderOptions(supersample=2))  # a target twice the size


@pytest.mark.slow  # eight bakes: about a minute on llvmpipe
def test_bake_render_drop_keeps_gl_objects_and_memory_flat(capture_root):
    camera = Camera.from_fov(SIZE, SIZE, 50)
    objects, rss = [], []
    for i in range(ITERATIONS):
        # the first bake makes the textured mesh; later bakes keep it beside the manifest
        bundle = bake(capture_root / "capture", capture_root / "bundle", (300,),
                      texmesh=TexmeshOptions(faces=1000, texture_size=64) if i == 0 else None, progress=False)
        direction = ViewSphere.octahedron(2).vertices[18 + i:19 + i]
        pose = poses_from_directions(direction, frame_distance(bundle.radius, camera), bundle.center)[0]
        _render_everything(bundle, camera, pose)
        del bundle  # no gc.collect(): dropping the last reference is what releases
        objects.append(live_gl_objects())
        rss.append(resident_mib())
    print("live GL objects per iteration:", objects, "resident MiB:", np.round(rss, 1).tolist())
    assert all(o == objects[0] for o in objects[1:]), f"GL objects grow with each dropped bundle: {objects}"
    assert rss[-1] - rss[1] <= RSS_GROWTH_MIB, \
        f"resident memory grew {rss[-1] - rss[1]:.1f} MiB over {ITERATIONS - 2} dropped bundles: {np.round(rss, 1)}"


def test_render_targets_are_reused_not_kept_per_size(capture_root):
    """A resized window renders at a new size each frame: old sizes' targets do not pile up."""
    if not (capture_root / "bundle" / "manifest.json").is_file():
        bake(capture_root / "capture", capture_root / "bundle", (300,), progress=False)
    bundle = read_bundle(capture_root / "bundle")
    counts = []
    for i in range(8):
        camera = Camera.from_fov(SIZE + 8 * i, SIZE, 50)
        pose = poses_from_directions(ViewSphere.octahedron(2).vertices[18:19],
                                     frame_distance(bundle.radius, camera), bundle.center)[0]
        render(bundle, camera, pose, "perpixel")
        counts.append(live_gl_objects())
    assert all(c == counts[3] for c in counts[4:]), f"targets grow with each size drawn: {counts}"


def test_a_released_scene_renderer_leaves_nothing_in_the_context(capture_root):
    """The synthetic renderer's targets carry a depth buffer: releasing it releases that too."""
    mesh = read_mesh(capture_root / "capture" / "gt" / "mesh.ply")
    camera = Camera.from_fov(SIZE, SIZE, 50)
    before = live_gl_objects()
    renderer = SceneRenderer(mesh)
    pose = poses_from_directions(ViewSphere.octahedron(2).vertices[18:19], frame_distance(renderer.radius, camera),
                                 renderer.center)[0]
    renderer.render(camera, pose)  # supersampled: targets of two sizes
    renderer.vertex_albedo()
    renderer.release()
    after = live_gl_objects()
    assert after == before, f"left in the context: {after}, against {before} before"
