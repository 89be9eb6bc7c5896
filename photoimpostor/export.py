"""Impostors taken out of the tool: `photoimpostor export BUNDLE|OUT --format F --out PATH`.

Formats: 'glb' (impostor.gltf: the textured mesh any glTF viewer shows, the proxies, the reference
cameras, the impostor's data in extras) and 'web' (a static folder: viewer/web/src's page, the
project's own shaders, three.js vendored from viewer/web/node_modules, and the glb; it draws perpixel
and vdtm in WebGL2 and the textured mesh with three.js) and 'octa-atlas' (impostor.octa_atlas: the
impostor rendered at an N x N octahedral grid of directions into albedo and normal + depth atlases for
engines' impostor shaders, with what drawing it costs against the bundle's own renderers, measured).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from capture import CaptureError

FORMATS = ("glb", "web", "octa-atlas")
WEB = Path(__file__).resolve().parents[1] / "viewer" / "web"
# what the page imports of three.js (viewer/web/node_modules, installed by setup.sh from the lock file)
THREE_FILES = {"build/three.module.js": "three.module.js", "build/three.core.js": "three.core.js",
               "LICENSE": "three.LICENSE",
               **{f"examples/jsm/{p}": f"addons/{p}" for p in (
                   "controls/OrbitControls.js", "loaders/GLTFLoader.js", "utils/BufferGeometryUtils.js",
                   "utils/SkeletonUtils.js")}}
WEB_SHADERS = ("references", "proxy_vertex", "perpixel_fragment", "vdtm_fragment")


@dataclass(frozen=True)
class ExportOptions:
    """format: one of FORMATS; frames, size, layout: the octahedral atlas's frames per side, texels per
    frame and 'full' sphere or 'hemi' (upper hemisphere) grid."""

    format: str = "glb"
    frames: int = 12
    size: int = 256
    layout: str = "full"

    def __post_init__(self):
        if self.format not in FORMATS:
            raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {self.format!r}")
        if not 2 <= self.frames <= 64:
            raise ValueError(f"--frames must be in [2, 64], got {self.frames}")
        if not 16 <= self.size <= 2048:
            raise ValueError(f"--size must be in [16, 2048], got {self.size}")


def bundle_folder(source) -> Path:
    """A bundle folder, or a `run` OUT folder's bundle/."""
    source = Path(source)
    for folder in (source, source / "bundle"):
        if (folder / "manifest.json").is_file():
            return folder
    raise CaptureError(f"{source}: neither a bundle (manifest.json) nor a `run` output with bundle/")


def export(source, out, options: ExportOptions = ExportOptions(), progress: bool = True) -> dict:
    """Export the bundle at `source` (a bundle or a `run` OUT) to `out`; a summary of what was written."""
    from impostor.bundle import read_bundle
    from viewer.camera import world_up

    bundle = read_bundle(bundle_folder(source))
    up = world_up([v.pose for v in bundle.views])
    from impostor.gltf import write_glb

    if options.format == "glb":
        return write_glb(bundle, Path(out), up)
    if options.format == "web":
        return write_web(bundle, Path(out), up)
    return write_octa_atlas(bundle, Path(out), up, options, progress)


ATLAS_HELD_OUT = 6  # cameras the atlas is judged at (world directions between an octa:1 capture's views)


def write_octa_atlas(bundle, out: Path, up, options: ExportOptions, progress: bool) -> dict:
    """albedo.png, normal_depth.png and atlas.json (layout, convention, and what the atlas loses against
    the bundle's renderers at held-out cameras, measured) in the folder `out`."""
    import numpy as np

    from capture import Camera, Pose
    from capture.files import write_image, write_json
    from capture.layouts import poses_from_directions
    from impostor.gltf import gltf_frame
    from impostor.metrics import compare
    from impostor.octa_atlas import AtlasOptions, bake_atlas, draw_atlas
    from impostor.render import render
    from sample_synthetic.synth import frame_distance

    from .heldout import held_out_directions

    method = bundle.method or "perpixel"
    to_gltf = gltf_frame(bundle.center, up)
    albedo, normal_depth, meta = bake_atlas(bundle, to_gltf, method,
                                            AtlasOptions(options.frames, options.size, options.layout), progress)
    camera = Camera.from_fov(options.size, options.size, 50)
    rotation = to_gltf[:3, :3]
    poses = poses_from_directions(held_out_directions(ATLAS_HELD_OUT), frame_distance(bundle.radius, camera),
                                  bundle.center)
    against = {}
    for reference in dict.fromkeys((method, "perpixel", "refine")):
        rows = []
        for pose in poses:
            drawn, shown = draw_atlas(albedo, normal_depth, meta, camera,
                                      Pose(pose.R @ rotation.T, pose.t + pose.R @ np.asarray(bundle.center)))
            r = render(bundle, camera, pose, reference)
            f = compare(np.clip(r.color, 0, 1), r.mask.astype(float), drawn, shown.astype(float))
            rows.append({k: f[k] for k in ("psnr_interior", "psnr_union", "iou")})
        against[reference] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    write_image(out / "albedo.png", albedo)
    write_image(out / "normal_depth.png", normal_depth)
    sizes = {name: (out / name).stat().st_size for name in ("albedo.png", "normal_depth.png")}
    write_json(out / "atlas.json", {**meta, "files": {"albedo": "albedo.png", "normal_depth": "normal_depth.png"},
                                    "bytes": sizes, "held_out_cameras": len(poses),
                                    "drawn_by_the_reference_shader_against": against})
    return {"path": str(out), "bytes": sum(sizes.values()), "shown": f"{options.frames}x{options.frames} frames of "
            f"{options.size}² ({options.layout}, {method})", "views": len(bundle.views),
            "proxies": [p.faces for p in bundle.proxies], "against": against}


def write_web(bundle, out: Path, up) -> dict:
    """The web viewer folder at `out` (module docstring); every file written atomically, the glb last."""
    from capture.files import write_bytes
    from impostor.gltf import write_glb

    modules = WEB / "node_modules" / "three"
    if not (modules / "package.json").is_file():
        raise CaptureError(f"{modules}: three.js is not installed; run `bash setup.sh demo` (or `npm ci` in {WEB})")
    for name in ("index.html", "app.js", "impostor.js"):
        write_bytes(out / name, (WEB / "src" / name).read_bytes())
    shaders = Path(__file__).resolve().parents[1] / "impostor" / "shaders"
    for name in WEB_SHADERS:
        write_bytes(out / "shaders" / f"{name}.glsl", (shaders / f"{name}.glsl").read_bytes())
    for source, target in THREE_FILES.items():
        write_bytes(out / "vendor" / target, (modules / source).read_bytes())
    glb = write_glb(bundle, out / "impostor.glb", up)
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {**glb, "path": str(out), "bytes": total, "glb_bytes": glb["bytes"]}
