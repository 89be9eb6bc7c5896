"""The interactive window (moderngl-window's pyglet backend; tested under Xvfb): the frames of
`frames.draw` shown pixel for pixel, mouse and keys, and a scripted mode that drives the same window
through its own event handlers.

Script (JSON): {"size": [w, h], "steps": [step, ...]}, each step one of
  {"key": "m"}                             a key press (names as in frames.handle_key)
  {"drag": [dx, dy], "button": "left"}     a mouse drag in pixels (left orbits, right pans; "ctrl": true moves the light)
  {"scroll": 1.0}                          zoom
  {"orbit": {"yaw_deg": 30, "pitch_deg": 20, "distance": 3.0}}   set the orbit (any subset)
  {"resize": [w, h]}
  {"frames": n}                            draw n frames
  {"save": "name.png"}                     screenshot of the window (and name.json: its camera, pose, options)
Every step is followed by one frame. The frame after a drag, scroll or orbit step is drawn as the window
draws while the camera moves: smaller when the full frame would cost more than the preview budget
(frames.preview), enlarged; any other step's frame is the full one. With --save, frames.json
logs every frame (moving or not, its scale, the renderer's ms and the ms since the frame before).

Interactive, the window draws previews while the mouse moves the camera (or a path plays), the full
frame once it has been still for STILL_SECONDS, and nothing new while nothing changes."""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from capture import CaptureError
from capture.files import write_image, write_json
from capture.runtime import gl

from . import frames as F
from .scene import Scene

PATH_SECONDS = 8.0           # a camera path plays in this long in the window
SCRIPT_PATH_FRAMES = 60      # ... and in this many frames under a script
ORBIT_RADIANS_PER_PIXEL = 0.01
SCROLL_ZOOM = 0.9
STILL_SECONDS = 0.25         # the camera this long untouched: the full frame replaces the preview
IDLE_SECONDS = 0.01          # nothing to draw: the loop waits this long for events

_KEY_NAMES = {"COMMA": ",", "PERIOD": ".", "MINUS": "-", "EQUAL": "=", "BRACKETLEFT": "[", "BRACKETRIGHT": "]",
              "SPACE": "space", "ENTER": "enter", "RETURN": "enter", "LEFT": "left", "RIGHT": "right",
              "UP": "up", "DOWN": "down", "ESCAPE": "escape"}

_QUAD_VS = """#version 330
in vec2 in_pos;
out vec2 v_uv;
void main() { v_uv = in_pos * 0.5 + 0.5; gl_Position = vec4(in_pos, 0.0, 1.0); }
"""
_QUAD_FS = """#version 330
uniform sampler2D u_image;
in vec2 v_uv;
out vec4 color;
void main() { color = vec4(texelFetch(u_image, ivec2(gl_FragCoord.xy), 0).rgb, 1.0); }
"""


def key_name(symbol: int) -> str:
    from pyglet.window import key

    name = key.symbol_string(symbol)
    return _KEY_NAMES.get(name, name.lower() if len(name) == 1 else name.lower())


def key_symbol(name: str) -> int:
    from pyglet.window import key

    inverse = {v: k for k, v in _KEY_NAMES.items() if k not in ("RETURN", "BRACELEFT", "BRACERIGHT")}
    symbol = getattr(key, inverse.get(name, name.upper()), None)
    if symbol is None:
        raise CaptureError(f"script: unknown key {name!r}")
    return symbol


class Viewer:
    """One window on one scene; `run` loops until the window closes or the script ends."""

    def __init__(self, scene: Scene, size=(960, 720), method: str | None = None, title: str = "photoimpostor",
                 preview_ms: float = F.PREVIEW_MS):
        from moderngl_window.context.pyglet import Window

        self.scene = scene
        self.preview_ms = preview_ms   # the render budget of a frame while moving (0: always full frames)
        self.window = Window(title=title, size=tuple(size), gl_version=(3, 3), vsync=False, resizable=True)
        gl.adopt_context(self.window.ctx)  # the impostor renderer draws in this context: one per process
        self.state = F.initial_state(scene, self.window.buffer_size, method)
        ctx = self.window.ctx
        self.quad_program = ctx.program(vertex_shader=_QUAD_VS, fragment_shader=_QUAD_FS)
        quad = ctx.buffer(np.array([-1, -1, 1, -1, -1, 1, 1, 1], "f4").tobytes())
        self.quad = ctx.vertex_array(self.quad_program, [(quad, "2f", "in_pos")])
        self.texture = None
        self.last_frame: F.Frame | None = None
        self.last_start: float | None = None
        self.path_started: float | None = None
        self.record_to: Path | None = None
        self.moved_at = -np.inf       # when the camera (or light) last moved
        self.changed = True           # something changed since the last frame
        self.log: list[dict] = []     # scripted frames: moving, scale, the renderer's ms, ms since the frame before
        w = self.window
        w.key_event_func = self._on_key
        w.mouse_drag_event_func = self._on_drag
        w.mouse_scroll_event_func = self._on_scroll
        w.resize_func = self._on_resize  # the next frame renders at the new size

    # --- events: the window's handlers, which the script also goes through ---

    def _on_resize(self, width, height):
        self.changed = True

    def _on_key(self, symbol, action, modifiers):
        if action != self.window.keys.ACTION_PRESS:
            return
        self.changed = True
        name = key_name(symbol)
        if name == "escape":
            self.window.close()
            return
        before = len(self.state.keyframes)
        self.state = F.handle_key(self.scene, self.state, name, self.window.buffer_size)
        if name == "enter":
            self.path_started = time.perf_counter() if self.state.playing is not None else None
        if len(self.state.keyframes) > before and self.record_to is not None and len(self.state.keyframes) >= 2:
            F.keyframe_path(self.state.keyframes).write(self.record_to)
            print(f"view: {len(self.state.keyframes)} keyframes saved to {self.record_to}", flush=True)

    def _on_drag(self, x, y, dx, dy):
        self.moved_at, self.changed = time.perf_counter(), True
        buttons, mods = self.window.mouse_states, self.window.modifiers
        s = self.state
        if mods.ctrl:
            self.state = F.with_light_moved(s, ORBIT_RADIANS_PER_PIXEL * dx, -ORBIT_RADIANS_PER_PIXEL * dy)
        elif buttons.right or buttons.middle or mods.shift:
            h = self.window.buffer_size[1]
            scale = 2 * np.tan(np.radians(F.VERTICAL_FOV_DEG) / 2) / h
            self.state = F.moved(s, s.orbit.panned(-dx * scale, -dy * scale))
        else:
            self.state = F.moved(s, s.orbit.rotated(-ORBIT_RADIANS_PER_PIXEL * dx, ORBIT_RADIANS_PER_PIXEL * dy))

    def _on_scroll(self, x_offset, y_offset):
        self.moved_at, self.changed = time.perf_counter(), True
        self.state = F.moved(self.state, self.state.orbit.zoomed(SCROLL_ZOOM ** y_offset))

    # --- frames ---

    def moving(self) -> bool:
        """Interactive: the camera moved under STILL_SECONDS ago, or a path plays."""
        return time.perf_counter() - self.moved_at < STILL_SECONDS or self.state.playing is not None

    def showing_preview(self) -> bool:
        """The frame shown is a preview: the full one is due once still."""
        f = self.last_frame
        return f is not None and (f.method, f.scale) != (self.state.method, 1.0)

    def frame(self, script_time: float | None = None, moving: bool = False) -> F.Frame:
        """Draw and show one frame: while `moving`, a preview within the budget."""
        now = time.perf_counter()
        since = None if self.last_start is None else (now - self.last_start) * 1e3
        if since is not None:
            self.state.frame_ms.append(since)
        self.last_start = now
        s = self.state
        if s.playing is not None:
            if script_time is not None:
                fraction = s.playing + 1.0 / SCRIPT_PATH_FRAMES
            else:
                fraction = (time.perf_counter() - (self.path_started or time.perf_counter())) / PATH_SECONDS
            self.state = replace(s, playing=None) if fraction > 1 else replace(s, playing=fraction)
        size = self.window.buffer_size
        preview = F.preview(self.state, F.camera_and_pose(self.scene, self.state, size)[0],
                            self.preview_ms) if moving else None
        frame = F.draw(self.scene, self.state, size, moving=preview)
        self.changed = False
        if script_time is not None:
            self.log.append({"moving": moving, "method": frame.method, "scale": frame.scale, "draw_ms": frame.draw_ms,
                             "since_last_ms": since})
        self._show(frame)
        return frame

    def _show(self, frame: F.Frame) -> None:
        size = self.window.buffer_size
        ctx = self.window.ctx
        fresh = self.texture is None or self.texture.size != tuple(size)
        if fresh:
            if self.texture is not None:
                self.texture.release()
            self.texture = ctx.texture(tuple(size), 3, dtype="f1")
            self.texture.filter = (ctx.NEAREST, ctx.NEAREST)
        if fresh or frame is not self.last_frame:
            self.texture.write(np.ascontiguousarray(frame.image[::-1]).tobytes())  # GL rows go bottom up
        self.window.use()
        ctx.disable(ctx.DEPTH_TEST | ctx.CULL_FACE)
        ctx.screen.viewport = (0, 0, *size)
        self.texture.use(0)
        self.quad_program["u_image"].value = 0
        self.quad.render(mode=ctx.TRIANGLE_STRIP)
        self.last_frame = frame

    def screenshot(self) -> np.ndarray:
        """(H, W, 3) uint8 of what the window's framebuffer holds now."""
        w, h = self.window.buffer_size
        data = self.window.ctx.screen.read(viewport=(0, 0, w, h), components=3)
        return np.frombuffer(data, np.uint8).reshape(h, w, 3)[::-1].copy()

    def save(self, path: Path) -> None:
        write_image(path, self.screenshot())
        f = self.last_frame
        write_json(path.with_suffix(".json"), {
            "method": f.method, "scale": f.scale, "size": list(self.window.buffer_size), "offset": list(f.offset),
            "camera": {"width": f.camera.width, "height": f.camera.height, "params": f.camera.params.tolist()},
            "pose": {"R": f.pose.R.tolist(), "t": f.pose.t.tolist()},
            "options": {"proxy_faces": f.options.proxy_faces, "candidates": f.options.candidates,
                        "light": None if f.options.light is None else list(f.options.light),
                        "shadows": f.options.shadows},
            "draw_ms": f.draw_ms, "overlay_ms_mean": float(np.mean(self.state.draw_ms))})

    def run(self, script: dict | None = None, frames: int | None = None, save: Path | None = None) -> None:
        """Interactive until closed; with a script (or `frames`), its steps then exit."""
        if script is None and frames is None:
            while not self.window.is_closing:
                moving = self.moving()
                if self.changed or self.state.playing is not None:
                    self.frame(moving=moving)
                elif self.showing_preview() and not moving:
                    self.frame()
                else:  # nothing new: show the same frame again, and wait for events
                    self._show(self.last_frame)
                    self.last_start = None  # frame-to-frame times count drawn frames only
                    time.sleep(IDLE_SECONDS)
                self.window.swap_buffers()
            return
        steps = list((script or {}).get("steps", []))
        saved_any = any("save" in step for step in steps)
        if saved_any and save is None:
            raise CaptureError("the script saves screenshots: give --save DIR")
        drawn = 0
        for i, step in enumerate(steps):
            moving = isinstance(step, dict) and any(k in step for k in ("drag", "scroll", "orbit"))
            for _ in range(self._apply(step, i)):
                self.frame(script_time=drawn, moving=moving)
                drawn += 1
                if "save" in step:
                    self.save(Path(save) / _contained_name(step["save"], i))
                self.window.swap_buffers()
            if self.window.is_closing:
                break
        for n in range(0 if self.window.is_closing else frames or 0):
            self.frame(script_time=drawn)
            drawn += 1
            if not saved_any and save is not None:
                self.save(Path(save) / f"frame_{n:04d}.png")
            self.window.swap_buffers()
        if save is not None:
            write_json(Path(save) / "frames.json", {"preview_ms": self.preview_ms, "size": list(self.window.buffer_size),
                                                    "frames": self.log})

    def _apply(self, step: dict, index: int) -> int:
        """Send one script step through the window's event handlers; the frames to draw after it."""
        win = self.window._window
        if not isinstance(step, dict):
            raise CaptureError(f"script step {index}: expected an object, got {step!r}")
        if "key" in step:
            symbol = key_symbol(str(step["key"]))
            win.dispatch_event("on_key_press", symbol, 0)
            win.dispatch_event("on_key_release", symbol, 0)
        elif "drag" in step:
            from pyglet.window import mouse

            dx, dy = (float(v) for v in step["drag"])
            button = {"left": mouse.LEFT, "right": mouse.RIGHT, "middle": mouse.MIDDLE}[step.get("button", "left")]
            mods = 2 if step.get("ctrl") else 0
            x, y = (v // 2 for v in self.window.size)
            win.dispatch_event("on_mouse_press", x, y, button, mods)
            win.dispatch_event("on_mouse_drag", x + dx, y - dy, dx, -dy, button, mods)  # pyglet's y goes up
            win.dispatch_event("on_mouse_release", x + dx, y - dy, button, mods)
        elif "scroll" in step:
            win.dispatch_event("on_mouse_scroll", 0, 0, 0.0, float(step["scroll"]))
        elif "orbit" in step:
            o, spec = self.state.orbit, step["orbit"]
            self.state = F.moved(self.state, replace(
                o, yaw=np.radians(spec.get("yaw_deg", np.degrees(o.yaw))),
                pitch=np.radians(spec.get("pitch_deg", np.degrees(o.pitch))),
                distance=float(spec.get("distance", o.distance))))
        elif "resize" in step:
            w, h = (int(v) for v in step["resize"])
            self.window._window.set_size(w, h)
            self.window._window.dispatch_events()
        elif "frames" in step:
            return max(int(step["frames"]), 0)
        elif "save" not in step:
            raise CaptureError(f"script step {index}: unknown step {sorted(step)}")
        win.dispatch_pending_events()  # pyglet queues what is dispatched outside its loop: handled before the frame
        return 1


def rendered_as_saved(bundle, meta: dict):
    """What `impostor.render.render` draws for a screenshot's JSON (Viewer.save): its method, camera, pose
    and options; the window showed this, pixel for pixel, when the frame was still."""
    from capture import Camera, Pose
    from impostor.methods import RefineOptions, RenderOptions
    from impostor.render import render

    if meta.get("scale", 1.0) != 1.0:
        raise ValueError("this screenshot is a preview drawn while moving (scale "
                         f"{meta['scale']:.3g}), not a frame `render` draws")
    c, o = meta["camera"], meta["options"]
    camera = Camera("PINHOLE", c["width"], c["height"], np.array(c["params"]))
    options = RenderOptions(proxy_faces=o["proxy_faces"], candidates=o["candidates"],
                            light=None if o["light"] is None else tuple(o["light"]), shadows=o["shadows"],
                            refine=RefineOptions(candidates=o["candidates"]))
    return render(bundle, camera, Pose(np.array(meta["pose"]["R"]), np.array(meta["pose"]["t"])), meta["method"], options)


def _contained_name(name: str, index: int) -> str:
    """A screenshot name from a script stays a plain file name inside the --save folder."""
    base = Path(str(name)).name
    if base in ("", ".", "..") or base != str(name):
        raise CaptureError(f"script step {index}: save needs a plain file name, got {name!r}")
    return base if base.lower().endswith(".png") else base + ".png"


def read_script(path) -> dict:
    path = Path(path)
    try:
        script = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CaptureError(f"{path}: cannot read the script ({e})") from e
    if not isinstance(script, dict) or not isinstance(script.get("steps", []), list):
        raise CaptureError(f"{path}: a script is an object with a \"steps\" list")
    for i, step in enumerate(script.get("steps", [])):
        if isinstance(step, dict) and "save" in step:
            _contained_name(step["save"], i)
    return script
