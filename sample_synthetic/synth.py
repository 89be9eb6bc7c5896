"""The synth stage: a procedural (or given) scene rendered at a camera layout or at the
cameras of a COLMAP model, written as a capture folder with exact ground truth.

Resumable: views whose files exist from a run with the same settings are kept.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from capture import Camera, Capture, CaptureError, View, read_capture, read_model, write_capture
from capture.files import read_json, write_json
from capture.layouts import layout_poses
from capture.model import METADATA_FILE, artifact_path
from capture.runtime import gl

from .background import BackgroundRenderer, fit_background
from .render import SceneRenderer, Shading
from .scenes import load_scene

FORMAT_VERSION = 1
GENERATOR = "photoimpostor synth"
_FRAME_MARGIN = 1.08  # the bounding sphere fits in the narrower field of view with this margin


@dataclass(frozen=True)
class Photographic:
    """Optional effects that make renders look like photographs (all deterministic per seed).

    distortion: (k1, k2) radial lens distortion, written as an OPENCV camera model;
    noise: sensor noise std in 8-bit levels; blur: Gaussian sigma in pixels;
    exposure: per-view exposure gain spread (gain = exp(N(0, exposure))).
    """

    distortion: tuple[float, float] = (0.0, 0.0)
    noise: float = 0.0
    blur: float = 0.0
    exposure: float = 0.0

    def apply(self, color: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        import cv2

        img = color
        if self.exposure > 0:
            img = img * np.exp(rng.normal(0, self.exposure))
        if self.blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur)
        if self.noise > 0:
            img = img + rng.normal(0, self.noise / 255.0, img.shape)
        return img


@dataclass(frozen=True)
class SynthSettings:
    scene: str = "torus"
    layout: str = "octa:1"
    cameras: str | None = None  # COLMAP text model folder: render at its cameras instead of a layout
    size: tuple[int, int] = (640, 480)
    fov_deg: float = 50.0
    distance: float | None = None  # camera distance from the scene center; None = frame the scene
    seed: int = 0
    supersample: int = 2
    shading: Shading = field(default_factory=Shading)
    photographic: Photographic = field(default_factory=Photographic)
    background: str = "none"  # sample_synthetic.background.BACKGROUNDS

    def describe(self) -> dict:
        d = {"scene": self.scene, "seed": self.seed, "shading": self.shading.to_dict(),
             "supersample": self.supersample, "photographic": vars(self.photographic)}
        if self.background != "none":  # absent when none, so earlier captures still resume
            d["background"] = self.background
        if self.cameras is None:
            d.update(layout=self.layout, size=list(self.size), fov_deg=self.fov_deg, distance=self.distance)
        else:
            d["cameras"] = _model_digest(Path(self.cameras))
        return d


def _model_digest(sparse_dir: Path) -> str:
    h = hashlib.sha256()
    for name in ("cameras.txt", "images.txt"):
        p = sparse_dir / name
        if not p.is_file():
            raise CaptureError(f"{p}: file not found (--cameras needs a COLMAP text model folder)")
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def frame_distance(radius: float, camera: Camera, margin: float = _FRAME_MARGIN) -> float:
    """Distance at which a sphere of `radius` fits the camera's narrower field of view."""
    (fx, fy) = camera.focal
    half = min(np.arctan(camera.width / (2 * fx)), np.arctan(camera.height / (2 * fy)))
    return margin * radius / np.sin(half)


def _views_to_render(settings: SynthSettings, radius: float, center: np.ndarray) -> list[tuple[str, Camera, object]]:
    if settings.cameras is not None:
        model = read_model(settings.cameras)
        return [(name, model.cameras[cid], pose) for _, name, cid, pose in model.images]
    w, h = settings.size
    camera = Camera.from_fov(w, h, settings.fov_deg)
    k1, k2 = settings.photographic.distortion
    if k1 or k2:
        (fx, fy), (cx, cy) = camera.focal, camera.principal_point
        camera = Camera("OPENCV", w, h, np.array([fx, fy, cx, cy, k1, k2, 0.0, 0.0]))
    distance = settings.distance or frame_distance(radius, camera)
    poses = layout_poses(settings.layout, distance, center, settings.seed)
    digits = max(3, len(str(len(poses) - 1)))
    return [(f"view_{i:0{digits}d}.png", camera, pose) for i, pose in enumerate(poses)]


def synthesize(out, settings: SynthSettings = SynthSettings(), progress: bool = True) -> Capture:
    """Render `settings.scene` into the capture folder `out` and return the capture (read back)."""
    out = Path(out)
    t0 = time.perf_counter()
    # JSON round trip so tuples compare equal to the lists read back from capture.json
    config = json.loads(json.dumps({"generator": GENERATOR, "format_version": FORMAT_VERSION,
                                    "settings": settings.describe()}))
    meta_path = out / METADATA_FILE
    resume = False
    if meta_path.exists():
        previous = read_json(meta_path)
        if previous.get("generator") != GENERATOR:
            raise CaptureError(f"{out}: exists and is not a '{GENERATOR}' folder; choose another --out")
        resume = previous.get("settings") == config["settings"]
    elif out.exists() and any(out.iterdir()):
        raise CaptureError(f"{out}: exists, is not empty and has no {METADATA_FILE}; choose another --out")

    mesh, scene_info = load_scene(settings.scene, settings.seed)
    renderer = SceneRenderer(mesh, settings.shading)
    todo = _views_to_render(settings, renderer.radius, renderer.center)
    background = fit_background(settings.background, renderer.center, renderer.radius,
                                np.array([pose.center for _, _, pose in todo]), float(mesh.bounds[0][2]))
    write_json(meta_path, {**config, "complete": False})
    timings = {"scene": time.perf_counter() - t0}

    t = time.perf_counter()
    gt_info = {**scene_info, "shading": settings.shading.to_dict(), "triangles": len(mesh.faces),
               "vertices": len(mesh.vertices), "bounding_center": renderer.center.tolist(),
               "bounding_radius": renderer.radius,
               "albedo": "procedural solid texture (sample_synthetic/albedo.glsl) at world position; "
                         "mesh.ply vertex colors are it sampled at the vertices"}
    if background is not None:
        gt_info["background"] = background.to_dict()
    if not (resume and (out / "gt" / "mesh.ply").exists()):
        mesh.colors = renderer.vertex_albedo()
        mesh.write_ply(out / "gt" / "mesh.ply")
        write_json(out / "gt" / "scene.json", gt_info)
    timings["gt_mesh"] = time.perf_counter() - t

    t = time.perf_counter()
    views = []
    backdrop = BackgroundRenderer(background, settings.shading) if background is not None else None
    for index, (name, camera, pose) in enumerate(tqdm(todo, desc="synth: rendering views", unit="view",
                                                       disable=not progress)):
        view = View(name, camera, pose, root=out)
        if resume and all(artifact_path(out, k, name).exists() for k in ("image", "depth", "normals", "mask")):
            views.append(view)
            continue
        r = renderer.render(camera, pose, settings.supersample, backdrop)
        rng = np.random.default_rng([settings.seed, index])
        color = settings.photographic.apply(r["color"], rng)
        image = (np.clip(color, 0, 1) * 255 + 0.5).astype(np.uint8)
        views.append(View(name, camera, pose, image=image, depth=r["depth"], normals=r["normals"],
                          mask=r["mask"]))
        write_capture(Capture([views[-1]]), out, kinds=("image", "depth", "normals", "mask"))
        views[-1] = view  # drop the arrays; they are on disk
    timings["render"] = time.perf_counter() - t
    renderer.release()
    if backdrop is not None:
        backdrop.release()

    capture = Capture(views, metadata={**config, "complete": True, "gl_renderer": gl.renderer_name(),
                                        "timings_s": {k: round(v, 3) for k, v in timings.items()}})
    write_capture(capture, out, kinds=())
    return read_capture(out)
