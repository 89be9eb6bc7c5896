"""The viewer's state and its frames, with no window: what a key does, what the camera is, and the
image shown (the impostor through `impostor.render.render`, the one rendering API, then the
overlays). The window, the scripted mode and `turntable` all draw through `draw`."""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from capture import Camera, Pose
from impostor.methods import BASELINES, MAX_CANDIDATES, RefineOptions, RenderOptions
from impostor.render import render, resolved
from impostor.views import coarsest_lod

from .camera import CameraPath, Keyframe, Orbit, world_up
from .scene import Scene, Shot

VERTICAL_FOV_DEG = 40.0
LIGHT_STEP = np.radians(15.0)
AUTO_LOD_PIXELS = 1.0  # auto LOD: the coarsest proxy whose mean error projects under this many pixels
COMPARE_MODES = ("off", "split", "blend", "reference")
PREVIEW_MS = 60.0     # while the camera moves, what a frame's render may cost: 10 frames a second with the rest
                      # of the frame (overlays, upload, events)
PREVIEW_SCALES = (1.0, 1 / 2, 1 / 3, 1 / 4, 1 / 6, 1 / 8)  # a few sizes: the renderer keeps a target per size
# refine's march gets cheaper with fewer pixels more slowly than perpixel (960x720 on llvmpipe, a quarter
# of the pixels: refine 0.50x the time, perpixel 0.33x): while moving, its own fallback stands in for it
PREVIEW_METHODS = {"refine": "perpixel"}

KEY_MAP = (
    ("drag left", "orbit"), ("drag right / shift+drag", "pan"), ("scroll", "zoom"),
    ("ctrl+drag", "move the light"), ("r", "reset the view"),
    ("m", "next method (vdtm, perpixel, refine, mesh, texmesh)"), (", .", "coarser / finer proxy LOD"),
    ("a", "automatic LOD (screen-space error)"), ("- =", "fewer / more candidate views K"),
    ("[ ]", "previous / next reference camera"), ("b n", "previous / next held-out camera"),
    ("c", "compare: off, split, blend, reference image only"), ("l", "relight on / off"),
    ("arrows", "move the light"), ("s", "shadows on / off"), ("v", "colour by source view (fig. 4.5)"),
    ("f", "reference camera frusta"), ("w", "proxy wireframe"), ("space", "add a keyframe to the path"),
    ("enter", "play / stop the camera path"), ("o", "overlay"), ("h", "this help"), ("esc", "quit"),
)


def methods_of(scene: Scene) -> tuple[str, ...]:
    has_mesh = scene.bundle.source_mesh_path() is not None
    has_texmesh = scene.bundle.texmesh_entry() is not None
    return ("vdtm", "perpixel", "refine") + (("mesh",) if has_mesh else ()) + (("texmesh",) if has_texmesh else ())


def relightable(scene: Scene) -> bool:
    return not (scene.bundle.provenance.get("shading") or {}).get("lit", False)


def home_orbit(scene: Scene, size) -> Orbit:
    poses = [v.pose for v in scene.bundle.views]
    d = np.mean([p.center for p in poses], axis=0) - scene.bundle.center
    up = world_up(poses)
    horizontal = d - (d @ up) * up
    direction = horizontal / np.linalg.norm(horizontal) + 0.5 * up if np.linalg.norm(horizontal) > 1e-9 else None
    return Orbit.around(scene.bundle.center, scene.bundle.radius, up, view_camera(size), direction)


def view_camera(size) -> Camera:
    w, h = int(size[0]), int(size[1])
    f = 0.5 * h / np.tan(np.radians(VERTICAL_FOV_DEG) / 2)
    return Camera.pinhole(f, f, w / 2, h / 2, w, h)


def fitted(camera: Camera, size) -> tuple[Camera, tuple[int, int]]:
    """`camera` scaled to fit inside `size` (w, h), and its offset there (letterboxing)."""
    s = min(size[0] / camera.width, size[1] / camera.height)
    c = camera.scaled(s) if abs(s - 1) > 1e-9 else camera
    return c, ((size[0] - c.width) // 2, (size[1] - c.height) // 2)


@dataclass
class ViewState:
    orbit: Orbit
    method: str = "perpixel"
    proxy_faces: int | None = None      # None = the one tuned for the method, else the largest
    auto_lod: bool = False
    k: int = 3
    lit: bool = False
    light: tuple[float, float] = (np.radians(45.0), np.radians(40.0))  # azimuth, elevation in the orbit frame
    shadows: bool = True
    source_colors: bool = False
    frusta: bool = False
    wireframe: bool = False
    compare: str = "off"
    pinned: Shot | None = None          # at a reference or held-out camera until the view moves
    reference_index: int = -1
    held_out_index: int = -1
    overlay: bool = True
    help: bool = False
    keyframes: list[Pose] = field(default_factory=list)
    playing: float | None = None        # the path fraction being played ...
    path: CameraPath | None = None      # ... along the keyframes' path, built once when play starts
    draw_ms: deque = field(default_factory=lambda: deque(maxlen=30))   # the renderer's, per frame
    frame_ms: deque = field(default_factory=lambda: deque(maxlen=30))  # frame to frame, in the window
    frame_cost: dict = field(default_factory=dict)  # by (method, scale): its last frame's render and read-back, ms


def initial_state(scene: Scene, size, method: str | None = None) -> ViewState:
    methods = methods_of(scene)
    if method is not None and method not in methods:
        raise ValueError(f"method must be one of {', '.join(methods)} for {scene.source}, got {method!r}")
    tuned = scene.bundle.method  # the renderer tuning chose for this bundle
    return ViewState(home_orbit(scene, size), method or (tuned if tuned in methods else "perpixel"))


def light_direction(state: ViewState) -> tuple[float, float, float]:
    az, el = state.light
    o = state.orbit
    side = np.cross(o.up, o.forward)
    d = np.cos(el) * (np.cos(az) * o.forward + np.sin(az) * side) + np.sin(el) * o.up
    return tuple(float(x) for x in d)


def proxy_faces(scene: Scene, state: ViewState, camera: Camera, pose: Pose) -> int:
    """The LOD to draw: the chosen one (none chosen: the one tuned for the method, else the largest), or
    (auto) the coarsest whose mean error is under AUTO_LOD_PIXELS on screen at this distance."""
    if not state.auto_lod:
        return chosen_lod(scene, state)
    return coarsest_lod(scene.bundle, camera, pose, AUTO_LOD_PIXELS)


def chosen_lod(scene: Scene, state: ViewState) -> int:
    """The LOD chosen by the keys, or, none chosen, the one tuned for the method, else the largest."""
    if state.proxy_faces in {p.faces for p in scene.bundle.proxies}:
        return state.proxy_faces
    return scene.bundle.proxy(resolved(scene.bundle, RenderOptions(), state.method).proxy_faces).faces  # as render()


def render_options(scene: Scene, state: ViewState, camera: Camera, pose: Pose) -> RenderOptions:
    k = min(state.k, len(scene.bundle.views), MAX_CANDIDATES)
    light = light_direction(state) if state.lit and relightable(scene) else None
    return RenderOptions(proxy_faces=proxy_faces(scene, state, camera, pose), candidates=k, light=light,
                         shadows=state.shadows, refine=RefineOptions(candidates=k))


def camera_and_pose(scene: Scene, state: ViewState, size) -> tuple[Camera, Pose, tuple[int, int]]:
    if state.pinned is not None:
        camera, offset = fitted(state.pinned.camera, size)
        return camera, state.pinned.pose, offset
    if state.playing is not None and state.path is not None:
        return view_camera(size), state.path.pose(state.playing), (0, 0)
    return view_camera(size), state.orbit.pose, (0, 0)


@dataclass
class Frame:
    image: np.ndarray        # (H, W, 3) uint8, what the window shows
    camera: Camera           # the camera of the image's view (inside the image at `offset`)
    pose: Pose
    offset: tuple[int, int]
    options: RenderOptions
    draw_ms: float           # the renderer's own time (`bench impostor` reports the same figure)
    triangles: int
    method: str              # the one drawn: the state's, or while moving, its preview's
    scale: float = 1.0       # the render's size against `camera`'s: below 1, a preview drawn while moving


def preview(state: ViewState, camera: Camera, budget_ms: float = PREVIEW_MS) -> tuple[str, float]:
    """What to draw while the camera moves: (method, scale). The state's method at full size when its last
    full frame fits `budget_ms` (or no budget: 0), else PREVIEW_METHODS' cheaper one if it has one, at the
    largest of PREVIEW_SCALES whose last frame fits, or, not drawn at that scale yet, whose estimate does
    (the cost per pixel of the nearest scale drawn, else of the state's method at full size, which bounds
    it); the smallest scale where none fits. Each scale by its own cost, not one cost per pixel for all: a
    small frame's is mostly what does not shrink with it (perpixel at 1/8 of 960x720: 14 ms, not 230 / 64),
    and one figure for all would swing the scale from frame to frame."""
    pixels = camera.width * camera.height
    full = state.frame_cost.get((state.method, 1.0))
    if budget_ms <= 0 or full is None or full <= budget_ms:
        return state.method, 1.0
    method = PREVIEW_METHODS.get(state.method, state.method)
    drawn = {s: state.frame_cost[(method, s)] for s in PREVIEW_SCALES if (method, s) in state.frame_cost}
    for scale in PREVIEW_SCALES:
        if scale in drawn:
            cost = drawn[scale]
        elif drawn:
            nearest = min(drawn, key=lambda s: abs(np.log(s / scale)))
            cost = drawn[nearest] * (scale / nearest) ** 2
        else:
            cost = full * scale * scale
        if cost <= budget_ms:
            return method, scale
    return method, PREVIEW_SCALES[-1]


def draw(scene: Scene, state: ViewState, size, backend: str = "gl", pose: Pose | None = None,
         moving: tuple[str, float] | None = None) -> Frame:
    """The frame at window `size` (w, h): render, then the overlays the state asks for; `pose`, when
    given, replaces the state's camera (turntables, `render --path`). `moving`: the (method, scale) of
    `preview`, drawn instead of the state's method, `scale` times smaller and enlarged (bilinear)."""
    camera, pose, offset = camera_and_pose(scene, state, size) if pose is None else (view_camera(size), pose, (0, 0))
    method, scale = moving or (state.method, 1.0)
    drawn = camera.scaled(scale) if scale != 1.0 else camera
    options = render_options(scene, state, camera, pose)  # the LOD of the full frame: a preview only blurs it
    result = render(scene.bundle, drawn, pose, method, options, backend)
    proxy = scene.bundle.proxy(options.proxy_faces).mesh
    key = "total" if options.light is not None else "draw"
    draw_ms = result.timings_ms.get(key, result.timings_ms.get("total", 0.0))
    state.frame_cost[(method, scale)] = result.timings_ms.get("total", draw_ms)
    if state.source_colors and method not in BASELINES:
        rgb = (np.where(result.mask[..., None], source_palette(len(scene.bundle.views))[result.source], 0) * 255
               + 0.5).astype(np.uint8)
    else:
        rgb = (np.clip(result.color, 0, 1) * 255 + 0.5).astype(np.uint8)
    if drawn is not camera:
        import cv2

        rgb = cv2.resize(rgb, (camera.width, camera.height), interpolation=cv2.INTER_LINEAR)
    image = np.zeros((size[1], size[0], 3), np.uint8)
    image[offset[1]:offset[1] + camera.height, offset[0]:offset[0] + camera.width] = rgb
    if state.compare != "off" and state.pinned is not None:
        image = _compared(image, state, offset, camera)
    view = image[offset[1]:offset[1] + camera.height, offset[0]:offset[0] + camera.width]
    if state.wireframe:
        from .overlays import draw_wireframe

        draw_wireframe(view, proxy, camera, pose)
    if state.frusta:
        from .overlays import draw_frusta

        draw_frusta(view, scene.bundle, camera, pose)
    state.draw_ms.append(draw_ms)
    frame = Frame(image, camera, pose, offset, options, draw_ms, len(proxy.faces), method, drawn.width / camera.width)
    if state.overlay or state.help:
        from .overlays import draw_text

        draw_text(image, overlay_lines(scene, state, frame) if state.overlay else [], state.help)
    return frame


def _compared(image: np.ndarray, state: ViewState, offset, camera: Camera) -> np.ndarray:
    import cv2

    photo = (np.clip(state.pinned.image, 0, 1) * 255 + 0.5).astype(np.uint8)
    if photo.shape[:2] != (camera.height, camera.width):
        photo = cv2.resize(photo, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    region = image[offset[1]:offset[1] + camera.height, offset[0]:offset[0] + camera.width]
    if state.compare == "split":
        region[:, camera.width // 2:] = photo[:, camera.width // 2:]
        region[:, camera.width // 2] = (255, 255, 0)
    elif state.compare == "blend":
        region[:] = ((region.astype(np.uint16) + photo) // 2).astype(np.uint8)
    else:
        region[:] = photo
    return image


def source_palette(count: int) -> np.ndarray:
    """(count + 1, 3) distinct colours per reference view; the last row (index -1) is black."""
    hues = (np.arange(count) * 0.618034) % 1.0
    import colorsys

    colors = [colorsys.hsv_to_rgb(h, 0.75, 0.95) for h in hues]
    return np.array(colors + [(0.0, 0.0, 0.0)], np.float32)


def overlay_lines(scene: Scene, state: ViewState, frame: Frame) -> list[str]:
    b = scene.bundle
    at = ""
    if state.pinned is not None:
        kind = "reference" if state.reference_index >= 0 else "held-out"
        at = f"  at {kind} {state.pinned.name}"
    light = ("light on" + (", shadows" if state.shadows else "")) if frame.options.light is not None else \
        ("baked lighting" if not relightable(scene) else "unlit albedo (l: relight)")
    lod = f"{frame.options.proxy_faces}{' (auto)' if state.auto_lod else ''}"
    drawn = state.method if frame.method == state.method else f"{state.method} (moving: {frame.method})"
    return [f"{drawn}  K={frame.options.candidates}  proxy {lod}: {frame.triangles} triangles",
            f"render {np.mean(state.draw_ms):.1f} ms"
            + (f"  frame {np.mean(state.frame_ms):.1f} ms" if state.frame_ms else "")
            + f"  {frame.camera.width}x{frame.camera.height}"
            + (f" (moving: drawn at {frame.scale:.2g}x)" if frame.scale < 1 else ""),
            f"{len(b.views)} reference views, {len(scene.held_out)} held-out; {light}{at}",
            f"compare: {state.compare}" + ("" if state.pinned is not None or state.compare == "off"
                                            else " (snap to a camera: [ ] b n)") + "   h: keys"]


def keyframe_path(keyframes: list[Pose]) -> CameraPath:
    return CameraPath(tuple(Keyframe.of(p) for p in keyframes))


def with_light_moved(state: ViewState, d_azimuth: float, d_elevation: float) -> ViewState:
    az, el = state.light
    return replace(state, light=(az + d_azimuth, float(np.clip(el + d_elevation, -np.pi / 2, np.pi / 2))))


# keys that flip one setting of the state
_TOGGLES = {"a": "auto_lod", "l": "lit", "s": "shadows", "v": "source_colors", "f": "frusta", "w": "wireframe",
            "o": "overlay", "h": "help"}
_LIGHT_KEYS = {"left": (-LIGHT_STEP, 0.0), "right": (LIGHT_STEP, 0.0), "up": (0.0, LIGHT_STEP), "down": (0.0, -LIGHT_STEP)}


def _stepped(index: int, count: int, forward: bool) -> int:
    """The next (or previous) index of `count` in a cycle; from none (-1), the first (or last)."""
    if index < 0:
        return 0 if forward else count - 1
    return (index + (1 if forward else -1)) % count


def handle_key(scene: Scene, state: ViewState, key: str, size) -> ViewState:
    """The state after `key` (a name: letters, digits, 'left', 'space', ...); unknown keys do nothing."""
    s = state
    faces = sorted(p.faces for p in scene.bundle.proxies)
    current = chosen_lod(scene, s)
    if key == "m":
        methods = methods_of(scene)
        s = replace(s, method=methods[(methods.index(s.method) + 1) % len(methods)])
    elif key in (",", "."):
        i = faces.index(current) + (1 if key == "." else -1)
        s = replace(s, proxy_faces=faces[min(max(i, 0), len(faces) - 1)], auto_lod=False)
    elif key in _TOGGLES:
        s = replace(s, **{_TOGGLES[key]: not getattr(s, _TOGGLES[key])})
    elif key in ("-", "="):
        s = replace(s, k=min(max(s.k + (1 if key == "=" else -1), 1), min(MAX_CANDIDATES, len(scene.bundle.views))))
    elif key == "r":
        s = replace(s, orbit=home_orbit(scene, size), pinned=None, reference_index=-1, held_out_index=-1,
                    playing=None)
    elif key in ("[", "]"):
        i = _stepped(s.reference_index, len(scene.bundle.views), key == "]")
        s = _pinned(s, scene.reference(i), reference_index=i, held_out_index=-1)
    elif key in ("b", "n") and scene.held_out:
        i = _stepped(s.held_out_index, len(scene.held_out), key == "n")
        s = _pinned(s, scene.held_out[i], reference_index=-1, held_out_index=i)
    elif key == "c":
        s = replace(s, compare=COMPARE_MODES[(COMPARE_MODES.index(s.compare) + 1) % len(COMPARE_MODES)])
    elif key in _LIGHT_KEYS:
        s = with_light_moved(s, *_LIGHT_KEYS[key])
    elif key == "space":
        s = replace(s, keyframes=s.keyframes + [camera_and_pose(scene, s, size)[1]])
    elif key == "enter":
        play = s.playing is None and len(s.keyframes) >= 2
        s = replace(s, playing=0.0 if play else None, path=keyframe_path(s.keyframes) if play else None, pinned=None)
    return s


def _pinned(state: ViewState, shot: Shot, **indices) -> ViewState:
    """At `shot`'s camera; the orbit follows, so that moving on starts from there."""
    o = state.orbit
    direction = shot.pose.center - o.target
    orbit = replace(o.looking_from(direction), distance=float(np.linalg.norm(direction)))
    return replace(state, pinned=shot, orbit=orbit, playing=None, **indices)


def moved(state: ViewState, orbit: Orbit) -> ViewState:
    """The state after the user moved the camera: off any pinned camera."""
    return replace(state, orbit=orbit, pinned=None, reference_index=-1, held_out_index=-1, playing=None)
