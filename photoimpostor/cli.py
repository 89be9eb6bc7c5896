"""`photoimpostor SUBCOMMAND ...`: each subcommand's parser (`add_<name>`, defaults taken from the
modules' option classes) sits beside its handler (`cmd_<name>`), which calls one stage function."""
from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import numpy as np

DESCRIPTION = """\
Turn photographs of an object (or a synthetic capture) into a real-time impostor.

Stages: synth (ground-truth synthetic captures), bake (capture -> impostor bundle),
render (bundle -> images at COLMAP cameras), reconstruct (photos -> depth, mesh, proxies),
evaluate (a reconstruction against ground truth, or leave-one-out on photos),
run (photos -> impostor + report in one command), batch (run per capture folder, on Ray if asked),
bench (benchmarks), demo (run on the built-in scene),
view (the interactive window on any of these folders), turntable (an orbit or camera path to video).
Run `photoimpostor SUBCOMMAND --help` for each one's options."""


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 640x480, got {text!r}") from None
    if w <= 0 or h <= 0 or w > 16384 or h > 16384:
        raise argparse.ArgumentTypeError(f"size {text!r} out of range (1..16384 per side)")
    return w, h


def _floats(count: int):
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(x) for x in text.split(","))
        except ValueError:
            values = ()
        if len(values) != count:
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated numbers, got {text!r}")
        return values
    return parse


def _add_synth_options(p: argparse.ArgumentParser) -> None:
    from sample_synthetic.background import BACKGROUNDS
    from sample_synthetic.scenes import SCENES

    p.add_argument("--scene", default="torus",
                   help=f"built-in scene ({', '.join(SCENES)}) or a mesh file (OBJ/PLY, y-up, any scale) "
                        "(default: %(default)s)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--layout", default="octa:1",
                       help="camera layout: octa:K (subdivided octahedron: 6, 18, 66, 258 views for K=0..3), "
                            "ring:N@E1,E2 (N views per ring at elevations in degrees), hemi:N, sphere:N, handheld:N, "
                            "close:N (around and above, every other view close up: the object leaves its frame) "
                            "(default: %(default)s)")
    where.add_argument("--cameras", metavar="SPARSE_DIR",
                       help="render at the cameras of a COLMAP text model instead (ground truth for novel views)")
    p.add_argument("--size", type=_size, default=(640, 480), help="image size WxH (default: 640x480)")
    p.add_argument("--fov", type=float, default=50.0, help="horizontal field of view, degrees (default: 50)")
    p.add_argument("--distance", type=float, help="camera distance from the scene center (default: frame it)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene, texture and effects (default: 0)")
    p.add_argument("--unlit", action="store_true", help="albedo only, no Lambert shading")
    p.add_argument("--light", type=_floats(3), default=(0.45, -0.35, 0.82), metavar="X,Y,Z",
                   help="direction towards the light, world space (default: 0.45,-0.35,0.82)")
    p.add_argument("--supersample", type=int, default=2, help="color anti-aliasing factor per axis (default: 2)")
    p.add_argument("--distortion", type=_floats(2), default=(0.0, 0.0), metavar="K1,K2",
                   help="radial lens distortion, written as an OPENCV camera (default: none)")
    p.add_argument("--noise", type=float, default=0.0, help="sensor noise std in 8-bit levels (default: 0)")
    p.add_argument("--blur", type=float, default=0.0, help="Gaussian blur sigma in pixels (default: 0)")
    p.add_argument("--exposure", type=float, default=0.0, help="per-view exposure spread, log-gain std (default: 0)")
    p.add_argument("--background", choices=BACKGROUNDS, default="none",
                   help="what images/ show behind the object (ground truth stays the object's): none = black; "
                        "room = a textured sphere around the object, static in the world (SfM can use it, MVS "
                        "must mask it); turntable = a textured backdrop fixed to the camera, the same in every "
                        "view (it matches across views with the wrong geometry: SfM needs it masked); table = "
                        "the room with a textured table top the object rests on (cameras must be above it) "
                        "(default: %(default)s)")


def _synth_settings(args):
    from sample_synthetic.render import Shading
    from sample_synthetic.synth import Photographic, SynthSettings

    if args.supersample < 1 or args.supersample > 8:
        raise ValueError(f"--supersample must be in 1..8, got {args.supersample}")
    for name in ("noise", "blur", "exposure"):
        if getattr(args, name) < 0:
            raise ValueError(f"--{name} must be >= 0, got {getattr(args, name)}")
    if not 1 <= args.fov <= 170:
        raise ValueError(f"--fov must be in 1..170 degrees, got {args.fov}")
    return SynthSettings(
        scene=args.scene, layout=args.layout, cameras=args.cameras, size=args.size, fov_deg=args.fov,
        distance=args.distance, seed=args.seed, supersample=args.supersample,
        shading=Shading(lit=not args.unlit, light_direction=args.light, texture_seed=args.seed),
        photographic=Photographic(args.distortion, args.noise, args.blur, args.exposure),
        background=args.background)


def add_synth(p: argparse.ArgumentParser) -> None:
    """render a procedural or given scene with exact ground truth into a capture folder

    Render a scene at a camera layout (or at the cameras of a COLMAP model) into a capture
    folder: images/, sparse/ (COLMAP text), depth/, normals/, masks/, gt/. Deterministic for a
    seed; re-running with the same settings resumes.
    """
    _add_synth_options(p)
    p.add_argument("--out", required=True, help="output capture folder")


def cmd_synth(args) -> int:
    from sample_synthetic.synth import synthesize

    t = time.perf_counter()
    capture = synthesize(args.out, _synth_settings(args), progress=not args.quiet)
    print(f"synth: wrote {len(capture)} views to {args.out} in {time.perf_counter() - t:.1f} s")
    return 0


def add_bake(p: argparse.ArgumentParser) -> None:
    """bake a capture into an impostor bundle (reference views + proxy LODs)

    Bake SOURCE (a synthetic capture folder with gt/, or a reconstruct WORK folder) into BUNDLE: reference views (all, a
    count, or a coverage fraction chosen greedily), Open3D-simplified proxy LODs with their
    measured error, and conservative shells for `refine`.
    """
    from impostor.bake import DEFAULT_PROXY_FACES

    p.add_argument("source", help="capture folder (from `photoimpostor synth`) or WORK folder (from `reconstruct`)")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--proxy-faces", type=int, nargs="+", default=list(DEFAULT_PROXY_FACES),
                   help="triangle counts of the proxy LODs (default: %(default)s)")
    pick = p.add_mutually_exclusive_group()
    pick.add_argument("--views", type=int, help="number of reference views, chosen by greedy surface coverage")
    pick.add_argument("--coverage", type=float, help="take views until this fraction of the surface is covered")
    p.add_argument("--no-source-mesh", action="store_true",
                   help="leave the source mesh out (it is only the `mesh` baseline's; the impostor never reads it)")
    from impostor.texmesh import TEXMESH_MODES, TexmeshOptions

    p.add_argument("--texmesh", action="store_true",
                   help="also make the `texmesh` baseline: the surface decimated and textured from the photos "
                        "(impostor.texmesh; OBJ + MTL + PNG under BUNDLE/texmesh/)")
    p.add_argument("--texmesh-faces", type=int, default=TexmeshOptions.faces,
                   help="its face budget (default: %(default)s)")
    p.add_argument("--texmesh-mode", choices=TEXMESH_MODES, default=TexmeshOptions.mode,
                   help="how texels are coloured from the photos (default: %(default)s)")
    p.add_argument("--texmesh-atlas-partitions", type=int, default=TexmeshOptions.atlas_partitions,
                   help="pieces the UV atlas is charted in, in parallel: 4 is about 7x faster on a 50k-face "
                        "reconstructed surface, and scored 0.2 dB under (default: %(default)s)")


def cmd_bake(args) -> int:
    from impostor.bake import bake
    from impostor.bundle import bundle_bytes

    t = time.perf_counter()
    if args.coverage is not None and not 0 < args.coverage <= 1:
        raise ValueError(f"--coverage must be in (0, 1], got {args.coverage}")
    if args.views is not None and args.views < 1:
        raise ValueError(f"--views must be >= 1, got {args.views}")
    from impostor.texmesh import TexmeshOptions

    texmesh = TexmeshOptions(args.texmesh_faces, mode=args.texmesh_mode,
                             atlas_partitions=args.texmesh_atlas_partitions) if args.texmesh else None
    bundle = bake(args.source, args.out, tuple(args.proxy_faces), args.views, args.coverage,
                  keep_source_mesh=not args.no_source_mesh, texmesh=texmesh, progress=not args.quiet)
    lods = ", ".join(f"{p.faces} faces (Chamfer {100 * p.error['chamfer']:.3f}% of the diagonal)"
                     for p in bundle.proxies)
    print(f"bake: {len(bundle.views)} reference views (surface coverage "
          f"{100 * bundle.provenance['surface_coverage']:.1f}%), proxies {lods}; "
          f"{args.out} ({bundle_bytes(bundle.root) / 1e6:.1f} MB) in {time.perf_counter() - t:.1f} s")
    if texmesh is not None:
        tm = bundle.texmesh_entry()
        print(f"bake: textured mesh {tm['faces']} faces, {tm['texture_size']}² texture ({tm['mode']}), "
              f"{tm['bytes'] / 1e6:.1f} MB")
    return 0


def _render_options(args):
    from impostor.methods import PerpixelOptions, RenderOptions, VdtmOptions

    return RenderOptions(proxy_faces=args.proxy_faces, candidates=args.candidates,
                         vdtm=VdtmOptions(weights=args.vdtm_weights),
                         perpixel=PerpixelOptions(selection=args.selection))


def add_render(p: argparse.ArgumentParser) -> None:
    """render a bundle at the cameras of a COLMAP model (PNG + depth .npy)

    Render BUNDLE at every camera of a COLMAP text model; writes a capture folder (images/,
    depth/, masks/, sparse/) named after the model's images.
    """
    from impostor.methods import METHODS, SELECTIONS, VDTM_WEIGHTS, RenderOptions

    defaults = RenderOptions()
    p.add_argument("bundle", help="bundle folder (from `photoimpostor bake`)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--cameras", metavar="SPARSE_DIR", help="COLMAP text model with the cameras")
    where.add_argument("--path", metavar="FILE", help="a camera path (JSON, recorded in `view`) instead: --frames "
                                                      "cameras along it at --size")
    p.add_argument("--frames", type=int, default=60, help="with --path: cameras along it (default: %(default)s)")
    p.add_argument("--size", type=_size, default=(640, 480), help="with --path: image size (default: 640x480)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--method", choices=METHODS,
                   help="renderer (default: the one tuning chose for the bundle, else perpixel)")
    p.add_argument("--backend", choices=("gl", "cpu"), default="gl", help="GL shaders or the CPU reference")
    p.add_argument("--proxy-faces", type=int, help="proxy LOD to use (default: the one tuned for the bundle, else the largest)")
    p.add_argument("--candidates", type=int, default=defaults.candidates,
                   help="K reference views per frame (default: %(default)s)")
    p.add_argument("--selection", choices=SELECTIONS, default=defaults.perpixel.selection,
                   help="perpixel closest-point rule (default: slid for reconstructions, screen for exact depth)")
    p.add_argument("--vdtm-weights", choices=VDTM_WEIGHTS, default=defaults.vdtm.weights,
                   help="vdtm blending weights (default: %(default)s: barycentric on a view sphere, else ulr)")
    p.add_argument("--gt", metavar="CAPTURE", help="ground-truth capture at the same cameras: adds metrics")
    p.add_argument("--debug", action="store_true", help="also write source-view colorings (and error heatmaps "
                                                        "with --gt) to OUT/debug/")
    _add_executor_option(p)


def cmd_render(args) -> int:
    import tempfile

    from impostor.render_cameras import render_cameras

    from impostor.bundle import read_tuned

    args.method = args.method or read_tuned(args.bundle)[1] or "perpixel"
    with tempfile.TemporaryDirectory(prefix="photoimpostor-path-") as tmp, _executor(args) as executor:
        cameras = args.cameras if args.path is None else _path_cameras(args.path, args.frames, args.size, Path(tmp))
        report = render_cameras(args.bundle, cameras, args.out, args.method, _render_options(args),
                                args.backend, args.gt, args.debug, progress=not args.quiet, executor=executor)
    ms = [v["ms"] for v in report["views"].values()]
    line = f"render: {len(ms)} views with {args.method} ({args.backend}) to {args.out}, median {np.median(ms):.1f} ms/view"
    if args.gt:
        line += ", interior PSNR {:.2f} dB, IoU {:.3f}".format(
            np.mean([v["psnr_interior"] for v in report["views"].values()]),
            np.mean([v["iou"] for v in report["views"].values()]))
    print(line)
    return 0


def _path_cameras(path, frames: int, size, folder: Path) -> Path:
    """A COLMAP model of `frames` cameras along a camera path file, for `render --path`."""
    from capture import write_model
    from capture.colmap import Points3D, SparseModel
    from viewer.camera import CameraPath
    from viewer.frames import view_camera

    poses = CameraPath.read(path).poses(frames)
    model = SparseModel({1: view_camera(size)}, [(i + 1, f"path_{i:04d}.png", 1, p) for i, p in enumerate(poses)],
                        Points3D())
    write_model(folder, model)
    return folder


def _load_scene(source, quiet: bool):
    from viewer.scene import load_scene

    return load_scene(source, progress=not quiet)


def add_export(p: argparse.ArgumentParser) -> None:
    """export a bundle for other tools: glTF 2.0 binary (.glb), a web page, an octahedral impostor atlas

    Export BUNDLE (or a `run` OUT folder's bundle) to --out: 'glb' writes the textured mesh (shown by any
    glTF viewer), the proxy LODs (a second scene), the reference cameras, and the impostor's data
    (reference colour and depth images, exact cameras, tuned options) under extras.photoimpostor; 'web'
    writes a folder any static host serves (e.g. `python3 -m http.server` in it): the impostor drawn in
    WebGL2 by the project's own shaders, orbit controls, a method switch and the textured mesh;
    'octa-atlas' writes albedo.png, normal_depth.png and atlas.json (the layout engines' octahedral
    impostor shaders read) into a folder, and says what drawing the atlas loses against the renderers.
    """
    from .export import FORMATS, ExportOptions

    p.add_argument("bundle", help="bundle folder, or a `run` output folder")
    p.add_argument("--format", choices=FORMATS, default=ExportOptions.format, help="(default: %(default)s)")
    p.add_argument("--out", required=True, help="file (glb) or folder (web, octa-atlas) to write")
    p.add_argument("--frames", type=int, default=ExportOptions.frames,
                   help="octa-atlas: frames per side (default: %(default)s)")
    p.add_argument("--size", type=int, default=ExportOptions.size,
                   help="octa-atlas: texels per frame side (default: %(default)s)")
    p.add_argument("--max-bytes", type=int, help="glb, web: at most this many bytes: fewer and smaller reference "
                                                 "views, chosen by leave-one-out (bakes again from the bundle's source)")
    p.add_argument("--layout", choices=("full", "hemi"), default=ExportOptions.layout,
                   help="octa-atlas: the whole sphere of directions or the upper hemisphere (default: %(default)s)")


def cmd_export(args) -> int:
    from .export import ExportOptions, export

    t = time.perf_counter()
    summary = export(args.bundle, args.out, ExportOptions(args.format, args.frames, args.size, args.layout,
                                                          args.max_bytes), progress=not args.quiet)
    print(f"export: {args.format} {summary['path']} ({summary['bytes'] / 1e6:.2f} MB: {summary['shown']}, "
          f"{summary['views']} reference views, proxies {summary['proxies']}) in {time.perf_counter() - t:.1f} s")
    trade = summary.get("max_bytes")
    if trade:
        tried = "; ".join(f"{t['views']} views at {t['scale']}: union {t['psnr_union']:.2f} dB" for t in trade["tried"])
        print(f"export: {trade['full_bytes'] / 1e6:.2f} MB with every view is over --max-bytes: kept "
              f"{trade['chosen']['views']} views at {trade['chosen']['scale']} of their size, the best {trade['method']} "
              f"leave-one-out union PSNR that fits, {trade['union_loss_db']:.2f} dB under every view at full size "
              f"(tried: {tried})")
    for method, f in summary.get("against", {}).items():
        print(f"export: the atlas drawn by the reference octahedral-impostor shader against {method}: interior PSNR "
              f"{f['psnr_interior']:.2f} dB, union {f['psnr_union']:.2f} dB, IoU {f['iou']:.3f}")
    return 0


def add_view(p: argparse.ArgumentParser) -> None:
    """the interactive window on a bundle, run output, WORK folder or capture

    Open a window on SOURCE, a bundle, a `run` output, a reconstruct WORK folder or a capture
    (the last two baked in memory with the defaults). Orbit, pan and zoom with the mouse; switch
    method, LOD and K, snap to reference and held-out cameras, compare with their images,
    relight, record and play camera paths: press h in the window for the keys. --script drives
    the window without a person.
    """
    from impostor.methods import METHODS

    p.add_argument("source", help="folder to look at")
    p.add_argument("--size", type=_size, default=(960, 720), help="window size (default: 960x720)")
    p.add_argument("--method", choices=METHODS,
                   help="renderer to start with (default: the one tuning chose for the bundle, else perpixel)")
    p.add_argument("--script", metavar="FILE", help="JSON steps (keys, drags, orbits, screenshots; see viewer/window.py), "
                                                   "then exit")
    p.add_argument("--frames", type=int, help="draw this many frames (after the script), then exit")
    p.add_argument("--save", metavar="DIR", help="screenshots of the script's save steps (or of every --frames frame) "
                                                "go here, each with its camera as JSON")
    p.add_argument("--held-out", metavar="CAPTURE", help="step through these cameras (a capture folder: images/, "
                                                         "sparse/, in the bundle's frame) with b / n")
    p.add_argument("--record", metavar="FILE", help="keyframes added with space are saved to this camera path file")
    p.add_argument("--path", metavar="FILE", help="a camera path to play with enter")
    p.add_argument("--preview-ms", type=float, default=None, metavar="MS",
                   help="while the camera moves, draw smaller (then enlarged) when a full frame's render would "
                        "cost more than this; 0: full frames always (default: 60, 10 frames a second with the rest)")


def cmd_view(args) -> int:
    from viewer import frames as F
    from viewer.window import Viewer, read_script

    if args.preview_ms is not None and not 0 <= args.preview_ms <= 1e6:
        raise ValueError(f"--preview-ms must be 0 or a time in ms up to 1e6, got {args.preview_ms}")
    script = read_script(args.script) if args.script else None
    scene = _load_scene(args.source, args.quiet)  # a folder that fails to load fails here, before any window
    if args.held_out:
        from viewer.scene import held_out_shots

        scene.held_out = held_out_shots(Path(args.held_out))
    size = tuple((script or {}).get("size") or args.size)
    viewer = Viewer(scene, size, args.method, title=f"photoimpostor: {Path(args.source).resolve().name}",
                    preview_ms=F.PREVIEW_MS if args.preview_ms is None else args.preview_ms)
    viewer.record_to = Path(args.record) if args.record else None
    if args.path:
        from dataclasses import replace

        from viewer.camera import CameraPath

        viewer.state = replace(viewer.state, keyframes=[k.pose for k in CameraPath.read(args.path).keyframes])
    viewer.run(script, args.frames, Path(args.save) if args.save else None)
    return 0


def add_turntable(p: argparse.ArgumentParser) -> None:
    """an orbit (or a camera path) rendered headless to MP4, GIF or PNG frames

    Render SOURCE, a bundle, a `run` output, a reconstruct WORK folder or a capture (the last
    two baked in memory with the defaults), along a closed orbit around its up axis (or a camera
    path recorded in `view`) with a progress bar.
    """
    from impostor.methods import METHODS

    p.add_argument("source", help="folder to render")
    p.add_argument("--out", required=True, help="FILE.mp4, FILE.gif or a folder for frame_NNNN.png")
    p.add_argument("--frames", type=int, default=60, help="frames (default: %(default)s)")
    p.add_argument("--size", type=_size, default=(480, 360), help="frame size (default: 480x360)")
    p.add_argument("--method", choices=METHODS,
                   help="renderer (default: the one tuning chose for the bundle, else perpixel)")
    p.add_argument("--path", metavar="FILE", help="camera path file instead of the orbit")


def cmd_turntable(args) -> int:
    from viewer import frames as F
    from viewer.camera import CameraPath
    from viewer.turntable import render_turntable

    path = CameraPath.read(args.path) if args.path else None
    scene = _load_scene(args.source, args.quiet)
    out = render_turntable(scene, args.out, args.frames, args.size, args.method, path, progress=not args.quiet)
    method = args.method or F.initial_state(scene, args.size).method
    print(f"turntable: {args.frames} frames of {method} at {args.size[0]}x{args.size[1]} to {out}")
    return 0


def _reconstruct_options(args):
    from reconstruct.closure import ClosureOptions
    from reconstruct.fusion import FusionOptions
    from reconstruct.mvs import MvsOptions
    from reconstruct.pipeline import ReconstructOptions
    from reconstruct.reference import ReferenceOptions
    from reconstruct.sfm import SfmOptions

    return ReconstructOptions(
        poses=args.poses, calibration=args.calibration, depth_views=args.depth_views, proxy_faces=tuple(args.proxy_faces),
        proxy_error=args.proxy_error, masks=args.masks, dense_max_size=args.dense_max_size,
        min_registered=args.min_registered,
        sfm=SfmOptions(matcher=args.matcher, mapper=args.mapper, hierarchical_piece_images=args.piece_images,
                       mapper_threads=args.mapper_threads,
                       wide_baseline=args.wide_baseline,
                       camera_model=args.camera_model,
                       fix_intrinsics=args.fix_intrinsics, max_features=args.max_features,
                       vocab_tree=args.vocab_tree, max_image_size=args.max_image_size, strict=args.strict,
                       screen_photos=not args.keep_all_photos),
        mvs=MvsOptions(neighbours=args.neighbours, planes=args.planes, best_of=min(3, args.neighbours),
                       plane_pixels=None if args.all_planes else MvsOptions.plane_pixels),
        closure=ClosureOptions(voxels=args.closure_voxels), reference=ReferenceOptions(passes=args.reference_passes),
        fusion=FusionOptions(voxels=args.voxels))


def _add_reconstruct_options(p: argparse.ArgumentParser) -> None:
    """The options of reconstruct and run, their defaults those of reconstruct.pipeline.ReconstructOptions."""
    from capture import CAMERA_MODELS
    from reconstruct.closure import MASK_MODES
    from reconstruct.pipeline import POSES, ReconstructOptions
    from reconstruct.sfm import MAPPERS, MATCHERS, WIDE_BASELINE

    defaults = ReconstructOptions()
    p.add_argument("--calibration", metavar="FILE|DIR",
                   help="the photos' calibration: a COLMAP model (text or binary; cameras.txt/.bin alone: "
                        "intrinsics only), a Middlebury *_par.txt, a nerfstudio / instant-ngp transforms.json, an "
                        "OpenCV .yml/.xml (intrinsics only); its intrinsics are held fixed, its poses used with "
                        "--poses given")
    p.add_argument("--poses", choices=POSES, default=defaults.poses,
                   help="given: the capture's or --calibration's poses, triangulate only; estimate: SfM; auto: "
                        "given when there are poses (default: %(default)s)")
    p.add_argument("--depth-views", type=int, help="depth maps only for this many views, chosen by coverage of "
                                                   "the sparse points (default: all registered)")
    p.add_argument("--matcher", choices=MATCHERS, default=defaults.sfm.matcher,
                   help="image pairing (default: sequential for hand-held frames, exhaustive up to 300 images)")
    p.add_argument("--mapper", choices=MAPPERS, default=defaults.sfm.mapper,
                   help="SfM mapper: hierarchical maps overlapping pieces of a large capture apart and merges "
                        "them (default: %(default)s, see bench reconstruct)")
    p.add_argument("--piece-images", type=int, default=defaults.sfm.hierarchical_piece_images,
                   help="images per piece of --mapper hierarchical (default: %(default)s)")
    p.add_argument("--mapper-threads", type=int, default=defaults.sfm.mapper_threads,
                   help="threads of COLMAP's mappers and bundle adjustment; -1 every core, faster on large "
                        "captures but not the same model to the bit from run to run (default: %(default)s)")
    p.add_argument("--wide-baseline", choices=WIDE_BASELINE, default=defaults.sfm.wide_baseline,
                   help="SfM again with affine-adapted SIFT for views far apart: auto = when the first try "
                        "leaves photos unregistered (twice if the first registers no more), kept if it registers "
                        "more (default: %(default)s)")
    p.add_argument("--camera-model", choices=tuple(CAMERA_MODELS), default=defaults.sfm.camera_model,
                   help="camera model to estimate (default: %(default)s, one camera per EXIF device, image size and focal length)")
    p.add_argument("--fix-intrinsics", action="store_true", help="keep a capture's intrinsics fixed in SfM")
    p.add_argument("--max-features", type=int, help="SIFT features per image (default: 16384 up to 1000 px, "
                                                    "8192 beyond)")
    p.add_argument("--max-image-size", type=int, default=defaults.sfm.max_image_size,
                   help="longest side of the photos SfM works on (EXIF-rotated, downscaled; default: %(default)s)")
    p.add_argument("--dense-max-size", type=int, default=defaults.dense_max_size,
                   help="longest side of the undistorted images for depth and reference views (default: %(default)s)")
    p.add_argument("--strict", action="store_true",
                   help="an unreadable or corrupt photo is an error (default: skipped and named in the report)")
    p.add_argument("--keep-all-photos", action="store_true",
                   help="give SfM blurry, badly exposed and near-duplicate photos too (default: set aside, "
                        "each named in the report with its reason)")
    p.add_argument("--vocab-tree", help="vocabulary tree file for --matcher vocabtree")
    p.add_argument("--neighbours", type=int, default=defaults.mvs.neighbours, help="views compared per depth map (default: %(default)s)")
    p.add_argument("--planes", type=int, default=defaults.mvs.planes,
                   help="depth planes of the half-resolution sweep, at most (default: %(default)s)")
    p.add_argument("--all-planes", action="store_true",
                   help="sweep --planes planes in every view (default: fewer where the sparse points bound the "
                        f"depth tightly, one plane per {defaults.mvs.plane_pixels:g} half-resolution pixels "
                        "along the epipolar lines, each view's count in the report)")
    p.add_argument("--voxels", type=int, default=defaults.fusion.voxels, help="TSDF voxels along the scene diagonal (default: %(default)s)")
    p.add_argument("--proxy-faces", type=int, nargs="+", default=list(defaults.proxy_faces),
                   help="proxy LOD triangle counts (default: %(default)s)")
    p.add_argument("--proxy-error", type=float, help="also the smallest proxy within this Chamfer distance "
                                                     "(fraction of the bounding-box diagonal)")
    p.add_argument("--min-registered", type=float, default=defaults.min_registered,
                   help="fewer registered photos than this fraction of those given stops the reconstruction "
                        "at SfM with what to try (default: %(default)s; 0 goes on with any two)")
    p.add_argument("--masks", choices=MASK_MODES, default=defaults.masks,
                   help="object masks: given (the capture's masks/), estimate (carved from depth and a uniform "
                        "backdrop), auto: given when the capture has them (default: %(default)s)")
    p.add_argument("--closure-voxels", type=int, default=defaults.closure.voxels,
                   help="voxels along the longest side of the closed surface's grid (default: %(default)s)")
    p.add_argument("--reference-passes", type=int, default=defaults.reference.passes,
                   help="reference depth sweeps, each followed by snapping the closed surface onto the swept "
                        "depth (default: %(default)s; 1 is fastest)")


def _add_executor_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                   help="run the independent items (depth per view, leave-one-out folds, renders per camera, "
                        "batch's captures) as Ray tasks: on a local cluster started here, or on the existing "
                        "one at ADDRESS (HOST:6379, auto)")


@contextlib.contextmanager
def _executor(args):
    from capture.runtime.executor import executor_for

    executor = executor_for(args.ray)
    try:
        yield executor
    finally:
        executor.close()


def add_reconstruct(p: argparse.ArgumentParser) -> None:
    """photos or a capture -> calibrated, undistorted views, depth maps, dense mesh and proxy LODs (a WORK folder)

    Stages: SfM (pycolmap: SIFT, matching, mapping or triangulation from given poses,
    refinement), undistortion, plane-sweep MVS depth per view (torch), a closed surface carved
    from the depth maps and masks (given or estimated), reference depth refined around it and
    the surface snapped onto that depth, TSDF fusion (Open3D), watertight proxy LODs of the
    snapped surface. Writes WORK/sparse, images, masks, depth, normals, mesh/closed.ply,
    mesh/surface.ply, mesh/dense.ply, proxy/*.ply and report.json; re-running skips stages that
    are up to date.
    """
    p.add_argument("capture", help="capture folder (images/ + sparse/) or a plain folder of images")
    p.add_argument("--out", required=True, metavar="WORK", help="WORK folder to write (or resume)")
    _add_reconstruct_options(p)
    _add_executor_option(p)


def _stage_why(entry: dict) -> str:
    """" (up to date)" or why a stage ran, for a summary line (nothing for a first run)."""
    why = entry.get("why", "up to date" if entry.get("skipped") else "not run before")
    return "" if why == "not run before" else f" ({why})"


def cmd_reconstruct(args) -> int:
    from reconstruct.pipeline import reconstruct

    options = _reconstruct_options(args)
    with _executor(args) as executor:
        report = reconstruct(args.capture, args.out, options, progress=not args.quiet, executor=executor)
    stages = report["stages"]
    times = ", ".join(f"{name} {s['wall_s']:.1f} s" + _stage_why(s) for name, s in stages.items())
    print(f"reconstruct: {report['registered']}/{report['images']} images registered ({report['poses']} poses); "
          f"depth for {len(report['depth_views'])} views; {times}")
    if report.get("calibration"):
        from capture.calibration import summarize

        print(f"reconstruct: calibration {summarize(report['calibration'])}")
    for name, why in (report["unregistered"] or {}).items():
        print(f"reconstruct: not registered: {name}: {why}")
    levels = stages["proxy"]["statistics"]["levels"]
    print("reconstruct: closed proxies " + ", ".join(f"{v['triangles']} triangles (Chamfer {100 * v['chamfer']:.3f}% "
                                                    "of the diagonal to the closed surface)" for v in levels.values()))
    for name, reasons in stages["proxy"]["statistics"].get("rejected", {}).items():
        print(f"reconstruct: proxy {name} rejected (no decimation stayed watertight): {'; '.join(reasons)}")
    print(f"reconstruct: wrote {Path(args.out) / 'report.json'}; bake it with `photoimpostor bake {args.out} --out BUNDLE`")
    return 0


def add_evaluate(p: argparse.ArgumentParser) -> None:
    """a reconstruction (or a COLMAP model) against ground truth

    Poses: registered count, relative rotation and translation-direction errors over all image
    pairs (degrees, median and max), ATE after a similarity alignment. For a WORK folder against
    a synthetic capture also depth (median absolute relative error, valid and within-1%
    fractions of object pixels) and dense mesh and proxy accuracy, completeness and Chamfer
    distance (fractions of the GT bounding-box diagonal). Images are matched by name.
    """
    p.add_argument("estimate", help="WORK folder from `photoimpostor reconstruct`, or a COLMAP text model folder")
    truth = p.add_mutually_exclusive_group(required=True)
    truth.add_argument("--truth", help="capture folder, or a calibration with poses: COLMAP model folder (text or "
                                       "binary), Middlebury *_par.txt, transforms.json")
    truth.add_argument("--leave-one-out", type=int, metavar="K",
                       help="virtual rephotography: bake without each of K photos spread over the capture, render "
                            "at its pose, compare with it inside its mask (PSNR, SSIM, IoU per method)")
    p.add_argument("--json", help="also write the figures to this JSON file")


def cmd_evaluate(args) -> int:
    import json

    if args.leave_one_out is not None:
        return _leave_one_out(args)

    from capture import read_model
    from capture.files import write_json
    from reconstruct.evaluate import evaluate_reconstruction, pose_errors, read_truth

    estimate = Path(args.estimate)
    if (estimate / "sparse").is_dir():
        report = evaluate_reconstruction(estimate, args.truth)
    else:
        model = read_model(estimate)
        report = {"poses": pose_errors(model, read_truth(args.truth, [name for _, name, _, _ in model.images])[0])}
    brief = json.loads(json.dumps(report))
    for section in ("depth", "masks"):
        brief.get(section, {}).pop("per_view", None)
    print(json.dumps(brief, indent=2))
    if args.json:
        write_json(args.json, report)
    return 0


def _print_held_out(label: str, results: list[dict]) -> None:
    from .heldout import proxy_label

    for r in results:
        print(f"{label}: {r['method']:>8} ({proxy_label(r)}): interior PSNR {r['psnr_interior']:.2f} dB, "
              f"union {r['psnr_union']:.2f} dB, SSIM {r['ssim_interior']:.3f}, IoU {r['iou']:.3f}, "
              f"{r['ms_per_frame']:.0f} ms/frame")


def _leave_one_out(args) -> int:
    from capture.files import read_json, write_json
    from impostor.bundle import TEXMESH, read_bundle

    from .heldout import METHODS as HELD_OUT_METHODS
    from .heldout import fold_folder, leave_one_out_cases
    from .run import render_rows

    work = Path(args.estimate)
    bundle_dir = work / "bundle"
    if not (bundle_dir / "manifest.json").is_file():
        raise FileNotFoundError(f"{bundle_dir}: no bundle; run `photoimpostor run` first (or bake WORK --out WORK/bundle)")
    bundle = read_bundle(bundle_dir)
    rows = render_rows(bundle, HELD_OUT_METHODS)
    cases, results, _ = leave_one_out_cases(work, args.leave_one_out, rows, progress=not args.quiet,
                                            views=[v.name for v in bundle.views])  # the bundle's, when tuning cut them
    _print_held_out(f"leave-one-out ({', '.join(c.name for c in cases)})", results)
    print(f"selection ceiling (the best reference colour per pixel through each photo's own reference depth, an "
          f"oracle): interior PSNR {results[0]['ceiling_psnr_interior']:.2f} dB")
    made = [read_json(fold_folder(work, c.name) / TEXMESH) for c in cases
            if (fold_folder(work, c.name) / TEXMESH).is_file()]
    if made:
        print(f"texmesh: {made[0]['faces']} faces, {made[0]['texture_size']}² texture ({made[0]['mode']}), "
              f"{np.mean([m['bytes'] for m in made]) / 1e6:.1f} MB as OBJ + PNG (mean of the folds' own)")
    if args.json:
        write_json(args.json, {"views": [c.name for c in cases], "results": results,
                               "texmesh": [{k: v for k, v in m.items() if k != "photos"} for m in made]})
    return 0


def add_run(p: argparse.ArgumentParser) -> None:
    """photos or a capture -> impostor, in one resumable command: reconstruct, bake, held-out renders, report

    reconstruct SOURCE into OUT (its WORK layout: OUT/sparse is the final COLMAP model), bake
    OUT/bundle, render held-out views with every method (new cameras of a synthetic capture,
    against its re-rendered ground truth; or leave-one-out photos), and write OUT/report/
    (report.md, report.json, images, plots).
    """
    p.add_argument("capture", help="capture folder (images/ + sparse/) or a plain folder of photos")
    p.add_argument("--out", required=True, help="output folder (created, or resumed)")
    _add_run_options(p)


def _add_run_options(p: argparse.ArgumentParser) -> None:
    """The options of run and batch: what is judged after baking, and how the reconstruction runs."""
    from .run import DEFAULT_FOLDS, DEFAULT_HELD_OUT
    from .tune import VIEWS_TOLERANCE_DB

    p.add_argument("--held-out", type=int, default=DEFAULT_HELD_OUT,
                   help="new cameras rendered for a synthetic capture (default: %(default)s)")
    p.add_argument("--folds", type=int, default=DEFAULT_FOLDS,
                   help="leave-one-out photos rendered for a real capture (default: %(default)s; 0: none)")
    p.add_argument("--no-tune", dest="tune", action="store_false",
                   help="keep the default render options (no leave-one-out tuning of the bundle)")
    p.add_argument("--views-tolerance", type=float, default=VIEWS_TOLERANCE_DB, metavar="DB",
                   help="tuning keeps the fewest reference views whose leave-one-out union PSNR is within this of "
                        "all views', for every renderer (default: %(default)s, no measured loss; more: a smaller "
                        "bundle)")
    p.add_argument("--all-views", dest="views_tolerance", action="store_const", const=None,
                   help="keep every reference view in the bundle")
    p.add_argument("--no-texmesh", dest="texmesh", action="store_false",
                   help="do not make and judge the textured-mesh baseline (20-50 s per bundle and per fold)")
    _add_reconstruct_options(p)
    _add_executor_option(p)


def _run_options(args):
    from .run import RunOptions

    methods = tuple(m for m in RunOptions.methods if args.texmesh or m != "texmesh")
    return RunOptions(_reconstruct_options(args), args.held_out, args.folds, methods=methods, tune=args.tune,
                      views_tolerance_db=args.views_tolerance)


def cmd_run(args) -> int:
    from .run import run

    with _executor(args) as executor:
        summary = run(args.capture, args.out, _run_options(args), progress=not args.quiet, executor=executor)
    print(f"run: {summary['registered']}/{summary['images']} images registered, bundle of "
          f"{summary['bundle']['views']} views and proxies {summary['bundle']['proxies']}, {summary['wall_s']:.0f} s")
    for name, results in summary["held_out"].items():
        _print_held_out(f"run: held-out, {name}", results)
    print(f"run: report in {Path(args.out) / 'report' / 'report.md'}")
    return 0


def add_batch(p: argparse.ArgumentParser) -> None:
    """one `run` per capture folder, on this machine or a Ray cluster, and a summary table of them all

    Every sub-folder of CAPTURES_DIR is a capture (a capture folder, or a folder of photos);
    OUT/<name>/ is its `run` output, bundle included. OUT/summary.md and OUT/summary.json
    tabulate every object (poses, depth, proxy, held-out PSNR, time); a capture that fails is
    listed with its reason while the others go on. Resumes like `run`.
    """
    p.add_argument("captures", metavar="CAPTURES_DIR", help="folder with one sub-folder per capture")
    p.add_argument("--out", required=True, help="output folder (created, or resumed)")
    _add_run_options(p)


def cmd_batch(args) -> int:
    from .batch import batch

    with _executor(args) as executor:
        summary = batch(args.captures, args.out, _run_options(args), executor, progress=not args.quiet)
    done = len(summary["objects"]) - len(summary["failed"])
    print(f"batch: {done}/{len(summary['objects'])} captures turned into impostors in {summary['wall_s']:.0f} s "
          f"({summary['executor']['executor']})")
    for row in summary["objects"]:
        if row["status"] != "done":
            print(f"batch: {row['name']} failed: {row['reason']}")
    print(f"batch: summary in {Path(args.out) / 'summary.md'}")
    return 0 if done else 1


def add_bench(p: argparse.ArgumentParser) -> None:
    """benchmarks of every stage: time against error, baselines side by side (bench.json, bench.md, Pareto plots)

    Run the benchmarks named (default: all): reconstruct (SfM with COLMAP's defaults beside
    ours, MVS with the naive sweep yardstick, fusion, proxies), impostor (every renderer over
    LODs, K and views; bundle storage), end-to-end (photos -> impostor PSNR over the number
    of depth views), skips (each skip decision of the reconstruction with and without: photos
    screened before SfM, sequential matching) and scale (a local Ray cluster against in
    process: depth of 18 views, a small capture's run) and captures (every shared real capture
    through `run`, leave-one-out of 4 per method, one row each: temple, dino, the dino with its
    intrinsics, monstree; OUT/captures/captures.md). Writes OUT/bench.json, OUT/bench.md,
    OUT/pareto_<stage>.png and OUT/<name>/.
    """
    from .bench import BENCHMARKS, QUICK_SKIPS

    p.add_argument("what", nargs="*", metavar="WHAT",
                   help=f"any of {', '.join(BENCHMARKS)} (default: all; with --quick all but "
                        f"{', '.join(QUICK_SKIPS)})")
    p.add_argument("--out", default="runs/bench", help="output folder (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="small sizes and fewer settings (4 to 7 minutes on 2 cores)")


def cmd_bench(args) -> int:
    from .bench import bench

    bench(Path(args.out), args.what, quick=args.quick, progress=not args.quiet)
    return 0


def add_demo(p: argparse.ArgumentParser) -> None:
    """the built-in default run on a synthetic scene: synth, bake, reconstruct, render, compare

    Generate the default synthetic capture (with a ground-truth summary), then `photoimpostor
    run` on it: reconstruct (calibrated poses), bake, render 8 held-out cameras with every
    method and compare them with the ground truth there, beside a bundle baked from the
    capture's exact depth; report in OUT/run/report/.
    """
    _add_synth_options(p)
    p.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")


def cmd_demo(args) -> int:
    from sample_synthetic.summary import consistency_summary, contact_sheet
    from sample_synthetic.synth import synthesize

    out = Path(args.out)
    t = time.perf_counter()
    capture = synthesize(out / "capture", _synth_settings(args), progress=not args.quiet)
    elapsed = time.perf_counter() - t
    print(f"demo: synthetic capture of {args.scene!r}, {len(capture)} views, "
          f"{capture[0].camera.width}x{capture[0].camera.height}, in {out / 'capture'} ({elapsed:.1f} s)")
    print(consistency_summary(capture))
    print(f"demo: views and depth maps at a glance: {contact_sheet(capture, out / 'capture_preview.png')}")
    from .run import run

    summary = run(capture.root, out / "run", progress=not args.quiet)
    for name, results in summary["held_out"].items():
        _print_held_out(f"demo: held-out, {name}", results)
    print(f"demo: reconstructed, baked and judged in {summary['wall_s']:.0f} s; report (tables, the held-out views "
          f"side by side, plots) in {out / 'run' / 'report' / 'report.md'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="photoimpostor", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    sub = parser.add_subparsers(dest="command", required=True, metavar="SUBCOMMAND")
    for add, handler in ((add_synth, cmd_synth), (add_bake, cmd_bake), (add_render, cmd_render),
                         (add_reconstruct, cmd_reconstruct), (add_run, cmd_run), (add_batch, cmd_batch),
                         (add_evaluate, cmd_evaluate), (add_export, cmd_export),
                         (add_bench, cmd_bench), (add_view, cmd_view), (add_turntable, cmd_turntable),
                         (add_demo, cmd_demo)):
        # each add_<name>'s docstring is its subcommand's help (first line) and description (the rest)
        summary, _, description = add.__doc__.partition("\n\n")
        p = sub.add_parser(add.__name__.removeprefix("add_"), parents=[common], help=summary.strip(),
                           description=" ".join(description.split()))
        add(p)
        p.set_defaults(func=handler)
    return parser


def main(argv: list[str] | None = None) -> int:
    from capture import CaptureError

    from reconstruct.failure import CaptureFailure

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except CaptureFailure as e:  # the capture, not the tool: what to try, and the report last
        print(f"photoimpostor {args.command}: no impostor from this capture: stopped at {e}", file=sys.stderr)
        for step in e.next_steps:
            print(f"  - try: {step}", file=sys.stderr)
        if e.report is not None:
            print(f"photoimpostor {args.command}: report in {e.report}", file=sys.stderr)
        return 2
    except (CaptureError, ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"photoimpostor {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"photoimpostor {args.command}: interrupted; finished outputs are kept, re-run to resume",
              file=sys.stderr)
        return 130
