"""`photoimpostor SUBCOMMAND ...`: each subcommand parses its options and calls one stage function."""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

DESCRIPTION = """\
Turn photographs of an object (or a synthetic capture) into a real-time impostor.

Stages: synth (ground-truth synthetic captures), bake (capture -> impostor bundle),
render (bundle -> images at COLMAP cameras), reconstruct (photos -> depth, mesh, proxies),
evaluate (a reconstruction against ground truth),
bench (benchmarks), demo (the built-in default run).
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
    from sample_synthetic.scenes import SCENES

    p.add_argument("--scene", default="torus",
                   help=f"built-in scene ({', '.join(SCENES)}) or a mesh file (OBJ/PLY, y-up, any scale) "
                        "(default: %(default)s)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--layout", default="octa:1",
                       help="camera layout: octa:K (subdivided octahedron: 6, 18, 66, 258 views for K=0..3), "
                            "ring:N@E1,E2 (N views per ring at elevations in degrees), hemi:N, sphere:N, handheld:N "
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
        photographic=Photographic(args.distortion, args.noise, args.blur, args.exposure))


def cmd_synth(args) -> int:
    from sample_synthetic.synth import synthesize

    t = time.perf_counter()
    capture = synthesize(args.out, _synth_settings(args), progress=not args.quiet)
    print(f"synth: wrote {len(capture)} views to {args.out} in {time.perf_counter() - t:.1f} s")
    return 0


def cmd_bake(args) -> int:
    from impostor.bake import bake

    t = time.perf_counter()
    if args.coverage is not None and not 0 < args.coverage <= 1:
        raise ValueError(f"--coverage must be in (0, 1], got {args.coverage}")
    if args.views is not None and args.views < 1:
        raise ValueError(f"--views must be >= 1, got {args.views}")
    bundle = bake(args.source, args.out, tuple(args.proxy_faces), args.views, args.coverage,
                  progress=not args.quiet)
    lods = ", ".join(f"{p.faces} faces (Chamfer {100 * p.error['chamfer']:.3f}% of the diagonal)"
                     for p in bundle.proxies)
    print(f"bake: {len(bundle.views)} reference views (surface coverage "
          f"{100 * bundle.provenance['surface_coverage']:.1f}%), proxies {lods}; "
          f"{args.out} in {time.perf_counter() - t:.1f} s")
    return 0


def _render_options(args):
    from impostor.methods import RenderOptions

    return RenderOptions(proxy_faces=args.proxy_faces, candidates=args.candidates, selection=args.selection,
                         vdtm_weights=args.vdtm_weights)


def cmd_render(args) -> int:
    from impostor.render_cameras import render_cameras

    report = render_cameras(args.bundle, args.cameras, args.out, args.method, _render_options(args),
                            args.backend, args.gt, args.debug, progress=not args.quiet)
    ms = [v["ms"] for v in report["views"].values()]
    line = f"render: {len(ms)} views with {args.method} ({args.backend}) to {args.out}, median {np.median(ms):.1f} ms/view"
    if args.gt:
        line += ", interior PSNR {:.2f} dB, IoU {:.3f}".format(
            np.mean([v["psnr_interior"] for v in report["views"].values()]),
            np.mean([v["iou"] for v in report["views"].values()]))
    print(line)
    return 0


def cmd_reconstruct(args) -> int:
    from reconstruct.fusion import FusionOptions
    from reconstruct.mvs import MvsOptions
    from reconstruct.pipeline import ReconstructOptions, reconstruct
    from reconstruct.sfm import SfmOptions

    options = ReconstructOptions(
        poses=args.poses, depth_views=args.depth_views, proxy_faces=tuple(args.proxy_faces),
        proxy_error=args.proxy_error,
        sfm=SfmOptions(matcher=args.matcher, mapper=args.mapper, camera_model=args.camera_model,
                       fix_intrinsics=args.fix_intrinsics, max_features=args.max_features,
                       vocab_tree=args.vocab_tree),
        mvs=MvsOptions(neighbours=args.neighbours, planes=args.planes, best_of=min(3, args.neighbours)),
        fusion=FusionOptions(voxels=args.voxels))
    report = reconstruct(args.capture, args.out, options, progress=not args.quiet)
    stages = report["stages"]
    times = ", ".join(f"{name} {s['wall_s']:.1f} s" + (" (up to date)" if s.get("skipped") else "")
                      for name, s in stages.items())
    print(f"reconstruct: {report['registered']}/{report['images']} images registered ({report['poses']} poses); "
          f"depth for {len(report['depth_views'])} views; {times}")
    for name, why in (report["unregistered"] or {}).items():
        print(f"reconstruct: not registered: {name}: {why}")
    levels = stages["proxy"]["statistics"]["levels"]
    print("reconstruct: proxies " + ", ".join(f"{v['triangles']} triangles (Chamfer {100 * v['error_to_dense']['chamfer']:.3f}% "
                                             "of the diagonal to the dense mesh)" for v in levels.values()))
    print(f"reconstruct: wrote {Path(args.out) / 'report.json'}; bake it with `photoimpostor bake {args.out} --out BUNDLE`")
    return 0


def cmd_evaluate(args) -> int:
    import json

    from capture import read_model
    from capture.files import write_json
    from reconstruct.evaluate import evaluate_reconstruction, pose_errors, read_truth

    estimate = Path(args.estimate)
    if (estimate / "sparse").is_dir():
        report = evaluate_reconstruction(estimate, args.truth)
    else:
        report = {"poses": pose_errors(read_model(estimate), read_truth(args.truth)[0])}
    brief = json.loads(json.dumps(report))
    brief.get("depth", {}).pop("per_view", None)
    print(json.dumps(brief, indent=2))
    if args.json:
        write_json(args.json, report)
    return 0


def cmd_bench(args) -> int:
    if args.bench == "impostor":
        from .bench_impostor import bench_impostor as run_bench
    else:
        from .bench_reconstruct import bench_reconstruct as run_bench
    run_bench(Path(args.out), quick=args.quick, progress=not args.quiet)
    return 0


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
    _demo_impostor(out, args, capture)
    return 0


def _demo_renders(bundle, truth, rows, label: str) -> list[np.ndarray]:
    """Render `bundle` at the held-out ground-truth views with each (method, options); print the
    figures; return one image strip per method."""
    from impostor.metrics import compare
    from impostor.render import render

    strips = []
    for method, options in rows:
        figures, images = [], []
        t = time.perf_counter()
        for v in truth:
            r = render(bundle, v.camera, v.pose, method, options)
            figures.append(compare(v.image / 255.0, v.depth, r.color, r.depth))
            images.append((np.clip(r.color, 0, 1) * 255 + 0.5).astype(np.uint8))
        ms = (time.perf_counter() - t) * 1e3 / len(truth)
        strips.append(np.hstack(images))
        print(f"demo: {label} {method:>8} ({options.proxy_faces}-face proxy) on {len(truth)} held-out views: interior "
              f"PSNR {np.mean([f['psnr_interior'] for f in figures]):.2f} dB, "
              f"IoU {np.mean([f['iou'] for f in figures]):.3f}, {ms:.0f} ms/frame")
    return strips


def _demo_impostor(out: Path, args, capture) -> None:
    """Bake the capture (GT depth) and a reconstruction of it (MVS depth, fused mesh, proxies from
    the reconstruct stage), render held-out cameras with each method, compare with their ground truth."""
    from capture import write_model
    from capture.files import write_image
    from impostor.bake import bake
    from impostor.methods import RenderOptions
    from reconstruct.evaluate import evaluate_reconstruction
    from reconstruct.pipeline import ReconstructOptions, reconstruct
    from sample_synthetic.synth import synthesize

    from .bench_impostor import held_out_model

    t = time.perf_counter()
    bundle = bake(capture.root, out / "bundle", (2000, 8000), progress=not args.quiet)
    print(f"demo: baked {len(bundle.views)} reference views and proxies of 2000/8000 faces into "
          f"{out / 'bundle'} ({time.perf_counter() - t:.1f} s)")
    size = min(capture[0].camera.width, capture[0].camera.height)
    write_model(out / "held_out_cameras", held_out_model(size, bundle.radius, 4, bundle.center))
    truth = synthesize(out / "held_out_gt", replace(_synth_settings(args), cameras=str(out / "held_out_cameras")),
                       progress=False)
    rows = [("vdtm", RenderOptions(proxy_faces=8000)), ("perpixel", RenderOptions(proxy_faces=8000)),
            ("refine", RenderOptions(proxy_faces=2000))]
    strip = [np.hstack([v.image for v in truth])] + _demo_renders(bundle, truth, rows, "GT depth")

    t = time.perf_counter()
    report = reconstruct(capture.root, out / "work", ReconstructOptions(proxy_faces=(2000, 8000)),
                         progress=not args.quiet)
    e = evaluate_reconstruction(out / "work", capture.root)
    print(f"demo: reconstructed {report['registered']} views ({report['poses']} poses) in {out / 'work'} "
          f"({time.perf_counter() - t:.1f} s): depth median error {100 * e['depth']['median_abs_relative']:.2f} %, "
          f"{100 * e['depth']['valid']:.0f} % of object pixels valid; dense mesh Chamfer "
          f"{100 * e['mesh']['chamfer']:.3f} % and 2k proxy {100 * e['proxy']['lod_2000.ply']['chamfer']:.3f} % of the "
          f"GT diagonal")
    rebuilt = bake(out / "work", out / "bundle_reconstructed", progress=not args.quiet)
    rows = [("perpixel", RenderOptions(proxy_faces=rebuilt.proxies[-1].faces)),
            ("refine", RenderOptions(proxy_faces=rebuilt.proxies[0].faces))]
    strip += _demo_renders(rebuilt, truth, rows, "MVS depth")
    path = write_image(out / "held_out_comparison.png", np.vstack(strip))
    print(f"demo: ground truth (top row), vdtm / perpixel / refine from GT depth, then perpixel / refine from "
          f"the reconstruction: {path}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="photoimpostor", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    quiet = argparse.ArgumentParser(add_help=False)
    quiet.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    sub = parser.add_subparsers(dest="command", required=True, metavar="SUBCOMMAND")

    p = sub.add_parser("synth", parents=[quiet], help="render a procedural or given scene with exact ground truth into a capture folder",
                       description="Render a scene at a camera layout (or at the cameras of a COLMAP model) into a "
                                   "capture folder: images/, sparse/ (COLMAP text), depth/, normals/, masks/, gt/. "
                                   "Deterministic for a seed; re-running with the same settings resumes.")
    _add_synth_options(p)
    p.add_argument("--out", required=True, help="output capture folder")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("bake", parents=[quiet], help="bake a capture into an impostor bundle (reference views + proxy LODs)",
                       description="Bake SOURCE (a synthetic capture folder with gt/) into BUNDLE: reference views "
                                   "(all, a count, or a coverage fraction chosen greedily), Open3D-simplified proxy "
                                   "LODs with their measured error, and conservative shells for `refine`.")
    p.add_argument("source", help="capture folder (from `photoimpostor synth`)")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--proxy-faces", type=int, nargs="+", default=[500, 2000, 8000],
                   help="triangle counts of the proxy LODs (default: 500 2000 8000)")
    pick = p.add_mutually_exclusive_group()
    pick.add_argument("--views", type=int, help="number of reference views, chosen by greedy surface coverage")
    pick.add_argument("--coverage", type=float, help="take views until this fraction of the surface is covered")
    p.set_defaults(func=cmd_bake)

    from impostor.methods import METHODS

    p = sub.add_parser("render", parents=[quiet], help="render a bundle at the cameras of a COLMAP model (PNG + depth .npy)",
                       description="Render BUNDLE at every camera of a COLMAP text model; writes a capture folder "
                                   "(images/, depth/, masks/, sparse/) named after the model's images.")
    p.add_argument("bundle", help="bundle folder (from `photoimpostor bake`)")
    p.add_argument("--cameras", required=True, metavar="SPARSE_DIR", help="COLMAP text model with the cameras")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--method", choices=METHODS, default="perpixel", help="renderer (default: %(default)s)")
    p.add_argument("--backend", choices=("gl", "cpu"), default="gl", help="GL shaders or the CPU reference")
    p.add_argument("--proxy-faces", type=int, help="proxy LOD to use (default: the largest)")
    p.add_argument("--candidates", type=int, default=3, help="K reference views per frame (default: 3)")
    p.add_argument("--selection", choices=("screen", "3d"), default="screen",
                   help="perpixel closest-point rule (default: screen)")
    p.add_argument("--vdtm-weights", choices=("auto", "barycentric", "ulr"), default="auto",
                   help="vdtm blending weights (default: barycentric on a view sphere, else ulr)")
    p.add_argument("--gt", metavar="CAPTURE", help="ground-truth capture at the same cameras: adds metrics")
    p.add_argument("--debug", action="store_true", help="also write source-view colorings (and error heatmaps "
                                                        "with --gt) to OUT/debug/")
    p.set_defaults(func=cmd_render)

    from reconstruct.pipeline import DEFAULT_PROXY_FACES, POSES
    from reconstruct.sfm import MAPPERS, MATCHERS

    p = sub.add_parser("reconstruct", parents=[quiet], help="photos or a capture -> calibrated, undistorted views, "
                                                           "depth maps, dense mesh and proxy LODs (a WORK folder)",
                       description="Stages: SfM (pycolmap: SIFT, matching, mapping or triangulation from given "
                                   "poses, refinement), undistortion, plane-sweep MVS depth per view (torch), TSDF "
                                   "fusion (Open3D), quadric-decimated proxies. Writes WORK/sparse, images, depth, "
                                   "mesh/dense.ply, proxy/*.ply and report.json; re-running skips stages that are "
                                   "up to date.")
    p.add_argument("capture", help="capture folder (images/ + sparse/) or a plain folder of images")
    p.add_argument("--out", required=True, metavar="WORK", help="WORK folder to write (or resume)")
    p.add_argument("--poses", choices=POSES, default="auto",
                   help="given: the capture's calibration, triangulate only; estimate: SfM; auto: given when the "
                        "capture has poses (default: %(default)s)")
    p.add_argument("--depth-views", type=int, help="depth maps only for this many views, chosen by coverage of "
                                                   "the sparse points (default: all registered)")
    p.add_argument("--matcher", choices=MATCHERS, default="auto",
                   help="image pairing (default: sequential for hand-held frames, exhaustive up to 300 images)")
    p.add_argument("--mapper", choices=MAPPERS, default="incremental",
                   help="SfM mapper (default: %(default)s, see bench reconstruct)")
    p.add_argument("--camera-model", default="SIMPLE_RADIAL",
                   help="camera model to estimate (default: %(default)s, one camera per image size)")
    p.add_argument("--fix-intrinsics", action="store_true", help="keep a capture's intrinsics fixed in SfM")
    p.add_argument("--max-features", type=int, default=16384, help="SIFT features per image (default: %(default)s)")
    p.add_argument("--vocab-tree", help="vocabulary tree file for --matcher vocabtree")
    p.add_argument("--neighbours", type=int, default=4, help="views compared per depth map (default: %(default)s)")
    p.add_argument("--planes", type=int, default=48, help="depth planes of the half-resolution sweep (default: %(default)s)")
    p.add_argument("--voxels", type=int, default=384, help="TSDF voxels along the scene diagonal (default: %(default)s)")
    p.add_argument("--proxy-faces", type=int, nargs="+", default=list(DEFAULT_PROXY_FACES),
                   help="proxy LOD triangle counts (default: %(default)s)")
    p.add_argument("--proxy-error", type=float, help="also the smallest proxy within this Chamfer distance "
                                                     "(fraction of the bounding-box diagonal)")
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser("evaluate", parents=[quiet], help="a reconstruction (or a COLMAP model) against ground truth",
                       description="Poses: registered count, relative rotation and translation-direction errors over "
                                   "all image pairs (degrees, median and max), ATE after a similarity alignment. "
                                   "For a WORK folder against a synthetic capture also depth (median absolute "
                                   "relative error, valid and within-1%% fractions of object pixels) and dense mesh "
                                   "and proxy accuracy, completeness and Chamfer distance (fractions of the GT "
                                   "bounding-box diagonal). Images are matched by name.")
    p.add_argument("estimate", help="WORK folder from `photoimpostor reconstruct`, or a COLMAP text model folder")
    p.add_argument("--truth", required=True, help="capture folder, COLMAP text model folder, or a Middlebury *_par.txt")
    p.add_argument("--json", help="also write the figures to this JSON file")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("bench", help="benchmarks that print and save their figures (JSON + plots)")
    bench = p.add_subparsers(dest="bench", required=True, metavar="WHAT")
    for what, help_text in (("impostor", "impostor renderers: quality vs time over methods, LODs, K, views"),
                            ("reconstruct", "reconstruction stages: run time against pose, depth and proxy error "
                                            "(COLMAP defaults as baseline)")):
        b = bench.add_parser(what, parents=[quiet], help=help_text)
        b.add_argument("--out", default=f"runs/bench-{what}", help="output folder (default: %(default)s)")
        b.add_argument("--quick", action="store_true", help="small sizes and fewer settings (a smoke run)")
        b.set_defaults(func=cmd_bench)

    p = sub.add_parser("demo", parents=[quiet], help="the built-in default run on a synthetic scene: synth, bake, "
                                                    "reconstruct, render, compare",
                       description="Generate the default synthetic capture (with a ground-truth summary), bake it "
                                   "into an impostor, render held-out cameras with vdtm, perpixel and refine, and "
                                   "compare them with the ground truth there; then reconstruct the capture "
                                   "(calibrated poses: triangulation, MVS depth, fusion, proxies), bake that and "
                                   "compare it too.")
    _add_synth_options(p)
    p.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    from capture import CaptureError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (CaptureError, ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"photoimpostor {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"photoimpostor {args.command}: interrupted; finished outputs are kept, re-run to resume",
              file=sys.stderr)
        return 130
