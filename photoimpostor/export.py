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
WEB_SHADERS = ("references", "proxy_forward", "proxy_vertex", "perpixel_fragment", "vdtm_fragment")


@dataclass(frozen=True)
class ExportOptions:
    """format: one of FORMATS; frames, size, layout: the octahedral atlas's frames per side, texels per
    frame and 'full' sphere or 'hemi' (upper hemisphere) grid; max_bytes: a size budget (fitting_bundle)."""

    format: str = "glb"
    frames: int = 12
    size: int = 256
    layout: str = "full"
    max_bytes: int | None = None  # glb, web: fewer reference views and smaller ones until the export fits

    def __post_init__(self):
        if self.max_bytes is not None and (self.max_bytes <= 0 or self.format == "octa-atlas"):
            raise ValueError(f"--max-bytes must be positive and applies to glb and web exports, got {self.max_bytes} "
                             f"for {self.format}")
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
    from impostor.gltf import write_glb
    from viewer.camera import world_up

    bundle = read_bundle(bundle_folder(source))
    up = world_up([v.pose for v in bundle.views])
    if options.format == "octa-atlas":
        return write_octa_atlas(bundle, Path(out), up, options, progress)
    write = write_glb if options.format == "glb" else write_web
    summary = write(bundle, Path(out), up)
    if options.max_bytes is None or summary["bytes"] <= options.max_bytes:
        return summary
    import tempfile

    with tempfile.TemporaryDirectory(prefix="photoimpostor-export-") as tmp:
        smaller, trade = fitting_bundle(bundle, summary["bytes"], summary["view_image_bytes"], options.max_bytes,
                                        Path(tmp) / "bundle", progress)
        summary = write(smaller, Path(out), up)
    if summary["bytes"] > options.max_bytes:
        raise CaptureError(f"--max-bytes {options.max_bytes}: the export came to {summary['bytes']} bytes with "
                           f"{trade['chosen']['views']} views at {trade['chosen']['scale']} of their size (the "
                           f"estimate was {trade['chosen']['estimated_bytes']}); allow a little more")
    return {**summary, "max_bytes": trade}


SCALES = (1.0, 0.75, 0.5)  # of the reference views' size, tried by fitting_bundle


def fitting_bundle(bundle, exported: int, view_bytes: int, max_bytes: int, root: Path, progress: bool):
    """The bundle baked again with the fewest reference views (a prefix of the spread order, as tuning
    keeps them) and the scale of SCALES whose export should fit `max_bytes` (estimated from the full
    export's `exported` bytes, `view_bytes` of them the views' images, which scale with count and area),
    the one whose leave-one-out
    union PSNR (tuning's folds, the bundle's renderer) is best; (that bundle at `root`, what was measured)."""
    import shutil

    import numpy as np

    from capture import read_capture
    from capture.files import write_json
    from impostor.bake import bake
    from impostor.bundle import TEXMESH, TUNED, manifest_digest, read_bundle
    from impostor.methods import RenderOptions, with_options

    from .heldout import TooFewViews, _reference_photos, leave_one_out_cases, spread_order
    from .tune import FIRST_FOLD, FOLDS, MIN_REFERENCE_VIEWS, view_counts

    work = Path(bundle.provenance.get("source", ""))
    if not (work / "sparse").is_dir():
        raise CaptureError(f"--max-bytes bakes the bundle again from the folder it was baked from, {work}, which is "
                           "not there")
    names = {v.name for v in bundle.views}
    order = [n for n in spread_order(work) if n in names]
    per_view = view_bytes / len(bundle.views)
    fixed = exported - per_view * len(bundle.views)
    counts = [len(order)] + [c for c in view_counts(len(order)) if c >= MIN_REFERENCE_VIEWS]
    fits = []
    for scale in SCALES:  # per scale, the most views that fit
        for count in counts:
            estimate = int(fixed + count * per_view * scale ** 2)
            if estimate <= 0.97 * max_bytes:
                fits.append({"views": count, "scale": scale, "estimated_bytes": estimate})
                break
    if not fits:
        smallest = int(fixed + min(counts) * per_view * SCALES[-1] ** 2)
        raise CaptureError(f"--max-bytes {max_bytes}: even {min(counts)} reference views at {SCALES[-1]} of their size "
                           f"come to about {smallest} bytes (the textured mesh and proxies alone {int(fixed)})")
    method = bundle.method or "perpixel"
    rows = [(method, with_options(RenderOptions(), bundle.tuned.get(method, {})))]
    full = {"views": len(order), "scale": 1.0, "estimated_bytes": exported}  # what the budget is judged against
    for fit in [full, *fits]:
        try:
            _, results, _ = leave_one_out_cases(work, FOLDS, rows, progress, first=FIRST_FOLD,
                                                views=order[:fit["views"]], reference_scale=fit["scale"])
            fit.update({k: results[0][k] for k in ("psnr_interior", "psnr_union", "iou")})
        except TooFewViews as e:
            fit["psnr_union"], fit["skipped"] = -np.inf, str(e)
    chosen = max(fits, key=lambda f: f["psnr_union"])
    kept = set(order[:chosen["views"]])
    others = tuple(v.name for v in _reference_photos(read_capture(work)) if v.name not in kept)
    bake(work, root, tuple(p.faces for p in bundle.proxies), exclude=others, reference_scale=chosen["scale"],
         progress=progress)
    if bundle.texmesh_entry() is not None:  # the same baseline: it does not depend on the references
        shutil.copytree(bundle.root / "texmesh", root / "texmesh")
        shutil.copy2(bundle.root / TEXMESH, root / TEXMESH)
    if bundle.tuned:
        write_json(root / TUNED, {"manifest_sha256": manifest_digest(root), "render_options": bundle.tuned,
                                  "method": bundle.method})
    return read_bundle(root), {"max_bytes": max_bytes, "full_bytes": exported, "method": method, "full": full,
                               "tried": fits, "chosen": chosen,
                               "union_loss_db": full["psnr_union"] - chosen["psnr_union"]}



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
