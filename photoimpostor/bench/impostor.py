"""`photoimpostor bench impostor`: quality against time for every renderer, measured side by side.

Setup (the Impostor issue's acceptance): torus and rock, octa:1 reference views (18) with GT
depth, 8 held-out cameras midway between neighbouring reference views (new vertices of the
level-2 sphere), GT = the source mesh rendered there with the same shading. Axes: method,
proxy LOD, K candidates, number of reference views, resolution, source complexity, frame time
against the mesh's at window sizes (frames), the viewer's scripted orbit.
Writes bench_impostor.json and plots next to it.
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from capture import Camera, Points3D, SparseModel, read_capture, write_model
from capture.files import write_json
from capture.layouts import poses_from_directions
from capture.runtime import gl
from impostor.bake import bake
from impostor.bundle import read_bundle
from impostor.methods import PerpixelOptions, RenderOptions, VdtmOptions
from impostor.metrics import compare
from impostor.render import render
from impostor.texmesh import TexmeshOptions
from sample_synthetic.synth import SynthSettings, frame_distance, synthesize

from ..heldout import held_out_directions, held_out_model

FOV_DEG = 50.0
TIMING_REPEATS = 5


def _capture(out: Path, scene: str, layout: str, size: int, progress: bool):
    return synthesize(out, SynthSettings(scene=scene, layout=layout, size=(size, size), fov_deg=FOV_DEG),
                      progress=progress)


def _bundle(capture_dir: Path, out: Path, faces, views=None):
    """The bundle in `out` when it was baked with these settings (a --quick run leaves other LODs and
    sizes behind), else baked afresh."""
    if (out / "manifest.json").exists():
        bundle = read_bundle(out)
        same_views = views is None or len(bundle.views) == views
        same_size = bundle.image_size == read_capture(capture_dir)[0].camera.size
        if sorted(p.faces for p in bundle.proxies) == sorted(faces) and same_views and same_size \
                and bundle.texmesh_entry() is not None:
            return bundle
        shutil.rmtree(out)
    return bake(capture_dir, out, faces, views, progress=False, texmesh=TexmeshOptions())


def interleaved_ms(cases: dict, rounds: int = 2 * TIMING_REPEATS) -> dict:
    """Median draw times of several (bundle, camera, pose, method, options) cases, timed in turn
    round after round so that machine noise hits all of them alike (ratios side by side)."""
    times = {k: [] for k in cases}
    for args in cases.values():
        render(*args)  # warm-up: uploads, shader compilation
    for _ in range(rounds):
        for k, args in cases.items():
            times[k].append(render(*args).timings_ms["draw"])
    return {k: float(np.median(v)) for k, v in times.items()}


def evaluate(bundle, truth, method, options, backend="gl") -> dict:
    rows = []
    for view in truth:
        r = render(bundle, view.camera, view.pose, method, options, backend)
        rows.append(compare(view.image / 255.0, view.depth, r.color, r.depth))
    summary = {k: float(np.mean([row[k] for row in rows])) for k in rows[0]}
    key = "total" if options.light is not None else "draw"  # lit frames: shadow pass + lighting included
    render(bundle, truth[0].camera, truth[0].pose, method, options)
    summary["frame_ms"] = float(np.median([render(bundle, truth[0].camera, truth[0].pose, method, options)
                                           .timings_ms[key] for _ in range(TIMING_REPEATS)]))
    return summary


def _configs(lods, quick: bool):
    for faces in lods:
        yield "vdtm", faces, 3, RenderOptions(proxy_faces=faces, vdtm=VdtmOptions("barycentric"), visibility_eps=1e9), \
            "barycentric (§2.2, no visibility)"
        yield "vdtm", faces, 4, RenderOptions(proxy_faces=faces, vdtm=VdtmOptions("ulr"), candidates=4), "ulr + visibility"
        for k in ((3,) if quick else (3, 4, 6)):
            yield "perpixel", faces, k, RenderOptions(proxy_faces=faces, candidates=k,
                                                      perpixel=PerpixelOptions(iterations=0)), "thesis rule (§4.3)"
        yield "perpixel", faces, 3, RenderOptions(proxy_faces=faces), "+2 depth iterations (default)"
        yield "refine", faces, 4, RenderOptions(proxy_faces=faces), "shell march"


def bench_impostor(out: Path, quick: bool = False, progress: bool = True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    size = 128 if quick else 512
    held = 2 if quick else 8
    lods = (500, 2000) if quick else (500, 2000, 8000)
    scenes = ("torus",) if quick else ("torus", "rock")
    results = {"gl_renderer": gl.renderer_name(), "size": size, "held_out": held, "rows": [], "axes": {}}
    t0 = time.perf_counter()
    for scene in scenes:
        cap = _capture(out / scene / "capture", scene, "octa:1", size, progress)
        bundle = _bundle(cap.root, out / scene / "bundle", lods)
        model = held_out_model(size, bundle.radius, held, bundle.center, FOV_DEG)
        write_model(out / scene / "held_out_cameras", model)
        truth = synthesize(out / scene / "held_out_gt", SynthSettings(scene=scene, cameras=str(out / scene /
                                                                                           "held_out_cameras")),
                           progress=False)
        for method, faces, k, options, note in _configs(lods, quick):
            row = {"scene": scene, "method": method, "proxy_faces": faces, "K": k, "views": len(bundle.views),
                   "note": note, **evaluate(bundle, truth, method, options)}
            results["rows"].append(row)
            _print_row(row)
        row = {"scene": scene, "method": "mesh", "proxy_faces": bundle.provenance["source_triangles"], "K": 0,
               "views": 0, "note": "source mesh, vertex colors", **evaluate(bundle, truth, "mesh", RenderOptions())}
        results["rows"].append(row)
        _print_row(row)
        tm = bundle.texmesh_entry()
        row = {"scene": scene, "method": "texmesh", "proxy_faces": tm["faces"], "K": 0, "views": len(tm["photos"]),
               "note": f"source mesh decimated, {tm['texture_size']}² texture from the photos ({tm['mode']}), "
                       f"{tm['bytes'] / 1e6:.1f} MB", **evaluate(bundle, truth, "texmesh", RenderOptions())}
        results["rows"].append(row)
        _print_row(row)
        results["axes"].setdefault("storage", {})[scene] = _storage(bundle, cap, truth, lods[-1])
    results["axes"]["frames"] = _frames_axis(out / scenes[0], read_bundle(out / scenes[0] / "bundle"), scenes[0],
                                             ((320, 240),) if quick else ((640, 480), (1024, 1024)), held)
    results["axes"]["relighting"] = _relighting(out, size, held, progress)
    results["axes"]["viewer"] = [viewer_orbit(out / scenes[0] / "bundle", out / scenes[0] / f"viewer_{m}", m,
                                              (320, 240) if quick else (960, 720), 6 if quick else 30)
                                 for m in ("perpixel", "refine")]
    if not quick:
        results["axes"]["reference_views"] = _views_axis(out, size, held, lods, progress)
        results["axes"]["source_complexity"] = _complexity_axis(out, lods, progress)
    results["wall_s"] = time.perf_counter() - t0
    write_json(out / "bench_impostor.json", results)
    _plot(results, out)
    print(f"bench impostor: {out / 'bench_impostor.json'}, plots {out / 'time_vs_psnr.png'}")
    return results


def _print_row(row):
    print(f"{row['scene']:>6} {row['method']:>8} faces={row['proxy_faces']:>7} K={row['K']} "
          f"interior {row['psnr_interior']:6.2f} dB / SSIM {row['ssim_interior']:.3f}, union "
          f"{row['psnr_union']:6.2f} dB, IoU {row['iou']:.3f}, {row['frame_ms']:7.1f} ms  ({row['note']})",
          flush=True)


def viewer_orbit(source: Path, out: Path, method: str, size=(960, 720), drags: int = 30,
                 preview_ms: float | None = None) -> dict:
    """`view SOURCE` under Xvfb, driven by a scripted orbit (`drags` drags of 12 pixels, each followed by
    the frame the window draws while moving) and then held still: frames a second while moving (from
    the frame-to-frame times, the first moving frame left out), what the previews drew, and the still
    frame against `render`'s at its camera (mean |difference| /255 over the whole window)."""
    import subprocess
    import sys

    from viewer.scene import load_scene
    from viewer.window import rendered_as_saved

    if drags < 2:
        raise ValueError(f"viewer_orbit: drags must be at least 2 (frame-to-frame times), got {drags}")
    xvfb = shutil.which("xvfb-run")
    if xvfb is None:
        raise RuntimeError("bench impostor's viewer rows need xvfb-run: `bash setup.sh test` installs it")
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    steps = [{"key": "o"}, {"frames": 1}] + [{"drag": [12, 0]}] * drags + [{"save": "still"}]
    write_json(out / "orbit.json", {"size": list(size), "steps": steps})
    command = [xvfb, "-a", "-s", f"-screen 0 {size[0] + 64}x{size[1] + 64}x24", sys.executable, "-m", "photoimpostor",
               "view", str(source), "--method", method, "--script", str(out / "orbit.json"), "--save", str(out), "-q"]
    if preview_ms is not None:
        command += ["--preview-ms", str(preview_ms)]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"view under Xvfb failed ({done.returncode}): {done.stderr[-2000:]}")
    frames = json.loads((out / "frames.json").read_text())["frames"]
    moving = [f for f in frames if f["moving"]]
    between = [f["since_last_ms"] for f in moving[1:]]
    meta = json.loads((out / "still.json").read_text())
    import imageio.v3 as iio

    shot = iio.imread(out / "still.png")[..., :3].astype(np.float64)
    r = rendered_as_saved(load_scene(source, progress=False).bundle, meta)
    expected = (np.clip(r.color, 0, 1) * 255 + 0.5).astype(np.uint8)
    row = {"source": str(source), "method": method, "size": list(size), "moving_frames": len(moving),
           "moving_fps": 1e3 / float(np.median(between)), "moving_frame_ms_p90": float(np.percentile(between, 90)),
           "preview": sorted({f"{f['method']} at {f['scale']:.3g}x" for f in moving}),
           "still_draw_ms": frames[-1]["draw_ms"], "still_vs_render_mad": float(np.abs(shot - expected).mean())}
    print(f"viewer {method} at {size[0]}x{size[1]}: {row['moving_fps']:.1f} frames/s while moving "
          f"({', '.join(row['preview'])}), still frame {row['still_draw_ms']:.0f} ms, "
          f"{row['still_vs_render_mad']:.3f}/255 from render's", flush=True)
    return row


def _storage(bundle, capture, truth, faces: int) -> dict:
    """The bundle's bytes on disk and on the GPU, and what its encodings cost: the same renders from
    the stored (encoded) views and from the capture's raw ones (float32 depth and normals)."""
    from dataclasses import replace

    from impostor.bundle import bundle_bytes
    from impostor.gl import gl_renderer
    from impostor.frame import centred

    raw = replace(bundle, views=[replace(v, color=capture[v.name].image[..., :3], depth=capture[v.name].depth,
                                         normals=None if v.normals is None else capture[v.name].normals)
                                 for v in bundle.views])
    h, w = bundle.image_size
    raw_bytes = sum((capture[v.name].path("image").stat().st_size + 16 * h * w) for v in bundle.views) + sum(
        4 * p.shell.field.size for p in bundle.proxies if p.shell is not None)  # format 1: float32 maps
    res = {"views": len(bundle.views), "size": [w, h], "disk_bytes": bundle_bytes(bundle.root),
           "source_mesh_bytes": bundle_bytes(bundle.root, with_source_mesh=True) - bundle_bytes(bundle.root),
           "format1_view_and_field_bytes": raw_bytes, "methods": {}}
    for method in ("perpixel", "refine"):
        options = RenderOptions(proxy_faces=faces)
        stored, unencoded = (evaluate(b, truth, method, options)["psnr_interior"] for b in (bundle, raw))
        res["methods"][method] = {"psnr_interior": stored, "psnr_interior_unencoded": unencoded,
                                  "encoding_loss_db": unencoded - stored}
    res["gpu_bytes"] = gl_renderer(centred(bundle)).resident_bytes()  # unlit frames upload no normal maps
    losses = ", ".join(f"{m} {r['encoding_loss_db']:+.3f} dB" for m, r in res["methods"].items())
    print(f"  storage: {res['disk_bytes'] / 1e6:.2f} MB on disk ({res['views']} views {w}x{h}; format 1 stored "
          f"{raw_bytes / 1e6:.1f} MB of views and fields; source mesh {res['source_mesh_bytes'] / 1e6:.2f} MB "
          f"beside), {res['gpu_bytes'] / 1e6:.1f} MB on the GPU; encoding loss {losses}", flush=True)
    return res


def _relighting(out: Path, size: int, held: int, progress) -> list[dict]:
    """Rock baked from an unlit (albedo) capture, relit with a new light: against the GT lit with it."""
    from sample_synthetic.render import Shading

    light = (0.3, 0.8, 0.5)
    cap = synthesize(out / "relight" / "albedo", SynthSettings(scene="rock", layout="octa:1", size=(size, size),
                                                               fov_deg=FOV_DEG, shading=Shading(lit=False)),
                     progress=progress)
    bundle = _bundle(cap.root, out / "relight" / "bundle", (2000,))
    write_model(out / "relight" / "held_out_cameras", held_out_model(size, bundle.radius, held, bundle.center, FOV_DEG))
    truth = synthesize(out / "relight" / "held_out_gt", SynthSettings(
        scene="rock", cameras=str(out / "relight" / "held_out_cameras"),
        shading=Shading(lit=True, light_direction=light)), progress=False)
    rows = []
    for method, shadows in (("refine", False), ("refine", True), ("perpixel", True)):
        row = {"method": method, "shadows": shadows,
               **evaluate(bundle, truth, method, RenderOptions(proxy_faces=2000, light=light, shadows=shadows))}
        rows.append(row)
        print(f"  relit rock {method:>8} shadows={shadows!s:>5}: interior {row['psnr_interior']:6.2f} dB, "
              f"{row['frame_ms']:.1f} ms (GT has no shadows)", flush=True)
    return rows


def _views_axis(out: Path, size: int, held: int, lods, progress) -> list[dict]:
    """Unstructured references (Fibonacci sphere), subsets chosen by greedy coverage."""
    cap = _capture(out / "views_axis" / "capture", "torus", "sphere:48", size, progress)
    rows = []
    for n in (12, 18, 24, 48):
        bundle = _bundle(cap.root, out / "views_axis" / f"bundle_{n}", (lods[-1], 2000), n)
        model = held_out_model(size, bundle.radius, held, bundle.center, FOV_DEG)
        write_model(out / "views_axis" / "held_out_cameras", model)
        truth = synthesize(out / "views_axis" / "held_out_gt",
                           SynthSettings(scene="torus", cameras=str(out / "views_axis" / "held_out_cameras")),
                           progress=False)
        for method, options in (("perpixel", RenderOptions(proxy_faces=lods[-1])),
                                ("refine", RenderOptions(proxy_faces=2000))):
            row = {"views": len(bundle.views), "method": method, **evaluate(bundle, truth, method, options)}
            rows.append(row)
            print(f"  views={row['views']:>3} {method:>8} interior {row['psnr_interior']:6.2f} dB, "
                  f"IoU {row['iou']:.3f}, {row['frame_ms']:.1f} ms", flush=True)
    return rows


def _frames_axis(out: Path, bundle, scene: str, sizes, held: int) -> list[dict]:
    """Frame time against the source mesh's at window sizes, every method at its default (perpixel also
    by the thesis's rule, refine on the 2000-face proxy), timed in turn at the first held-out camera;
    PSNR against the GT rendered at the same `held` cameras."""
    methods = {"perpixel": ("perpixel", RenderOptions()),
               "perpixel_thesis": ("perpixel", RenderOptions(perpixel=PerpixelOptions(iterations=0), bicubic=False)),
               "vdtm": ("vdtm", RenderOptions(vdtm=VdtmOptions("ulr"), candidates=4)),
               "refine": ("refine", RenderOptions(proxy_faces=2000)), "mesh": ("mesh", RenderOptions())}
    rows = []
    for w, h in sizes:
        camera = Camera.from_fov(w, h, FOV_DEG)
        poses = poses_from_directions(held_out_directions(held), frame_distance(bundle.radius, camera), bundle.center)
        cameras = out / f"frames_{w}x{h}" / "cameras"
        write_model(cameras, SparseModel({1: camera}, [(i + 1, f"held_{i:02d}.png", 1, p) for i, p in enumerate(poses)],
                                         Points3D()))
        truth = synthesize(out / f"frames_{w}x{h}" / "gt", SynthSettings(scene=scene, cameras=str(cameras)), progress=False)
        ms = interleaved_ms({name: (bundle, camera, poses[0], m, o) for name, (m, o) in methods.items()})
        for name, (method, options) in methods.items():
            quality = [compare(v.image / 255.0, v.depth, r.color, r.depth) for v in truth
                       for r in [render(bundle, v.camera, v.pose, method, options)]]
            row = {"size": [w, h], "method": name, "frame_ms": ms[name], "over_mesh": ms[name] / ms["mesh"],
                   **{k: float(np.mean([q[k] for q in quality])) for k in ("psnr_interior", "psnr_union", "iou")}}
            rows.append(row)
            print(f"  {w}x{h} {name:>15}: {row['frame_ms']:7.1f} ms = {row['over_mesh']:.3f}x the mesh's, "
                  f"interior {row['psnr_interior']:.2f} dB, union {row['psnr_union']:.2f} dB", flush=True)
    return rows


def _complexity_axis(out: Path, lods, progress) -> dict:
    """The same bundle layout from a 262k and a 2.56M triangle torus; frame times at 1024^2 side by side."""
    camera = Camera.from_fov(1024, 1024, FOV_DEG)
    res = {}
    bundles = {}
    for scene in ("torus", "torus-hd"):
        cap = _capture(out / "complexity" / scene, scene, "octa:1", 512, progress)
        bundles[scene] = _bundle(cap.root, out / "complexity" / f"bundle_{scene}", lods)
    pose = poses_from_directions(held_out_directions(1), frame_distance(bundles["torus"].radius, camera),
                                 bundles["torus"].center)[0]
    methods = {"perpixel": RenderOptions(),
               "perpixel_thesis": RenderOptions(perpixel=PerpixelOptions(iterations=0), bicubic=False),
               "refine": RenderOptions(proxy_faces=2000), "mesh": RenderOptions()}
    ms = interleaved_ms({(scene, m): (b, camera, pose, m.split("_")[0], o) for scene, b in bundles.items()
                         for m, o in methods.items()})
    for scene, bundle in bundles.items():
        res[scene] = {"source_triangles": bundle.provenance["source_triangles"],
                      **{f"{m}_ms": ms[(scene, m)] for m in methods}}
    t, hd = res["torus"], res["torus-hd"]
    res["perpixel_ratio_hd_over_base"] = hd["perpixel_ms"] / t["perpixel_ms"]
    res["refine_ratio_hd_over_base"] = hd["refine_ms"] / t["refine_ms"]
    res["mesh_over_perpixel_on_hd"] = hd["mesh_ms"] / hd["perpixel_ms"]
    res["mesh_over_perpixel_thesis_on_hd"] = hd["mesh_ms"] / hd["perpixel_thesis_ms"]
    print(f"  1024^2 GL frame times (ms): {json.dumps(res, indent=None)}", flush=True)
    return res


def _plot(results: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = sorted({r["scene"] for r in results["rows"]})
    fig, axes = plt.subplots(1, len(scenes), figsize=(7 * len(scenes), 5), squeeze=False)
    markers = {"vdtm": "o", "perpixel": "s", "refine": "^", "mesh": "*", "texmesh": "P"}
    colors = {"vdtm": "tab:blue", "perpixel": "tab:green", "refine": "tab:red", "mesh": "black", "texmesh": "tab:gray"}
    for ax, scene in zip(axes[0], scenes):
        for r in (r for r in results["rows"] if r["scene"] == scene):
            label = (f"{r['method']} {r['proxy_faces']}f K{r['K']}" + (" bary" if "bary" in r["note"] else "")
                     + (" +iter" if "iteration" in r["note"] else ""))
            ax.scatter(r["frame_ms"], r["psnr_interior"], marker=markers[r["method"]], s=60,
                       c=colors[r["method"]], alpha=0.5 if "thesis" in r["note"] or "bary" in r["note"] else 1.0)
            ax.annotate(label, (r["frame_ms"], r["psnr_interior"]), fontsize=7, xytext=(3, 3),
                        textcoords="offset points")
        ax.set_xscale("log")
        ax.set_xlabel(f"GL frame time, ms ({results['size']}^2, {results['gl_renderer'][:24]})")
        ax.set_ylabel("interior PSNR, dB")
        ax.set_title(f"{scene}: quality vs time")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "time_vs_psnr.png", dpi=110)
    plt.close(fig)
    frames = results["axes"].get("frames")
    if frames:
        sizes = [tuple(s) for s in dict.fromkeys(tuple(r["size"]) for r in frames)]
        names = list(dict.fromkeys(r["method"] for r in frames))
        fig, ax = plt.subplots(figsize=(7, 4))
        width = 0.8 / len(sizes)
        for j, size in enumerate(sizes):
            ms = [next(r["frame_ms"] for r in frames if r["method"] == n and tuple(r["size"]) == size) for n in names]
            ax.bar(np.arange(len(names)) + j * width, ms, width, label=f"{size[0]}x{size[1]}")
        ax.set_xticks(np.arange(len(names)) + width * (len(sizes) - 1) / 2, names)
        ax.set_yscale("log")
        ax.set_ylabel(f"GL frame time, ms ({results['gl_renderer'][:24]})")
        ax.set_title("frame time at window sizes, the source mesh's beside")
        ax.legend()
        ax.grid(alpha=0.3, axis="y")
        fig.tight_layout()
        fig.savefig(out / "frames_vs_mesh.png", dpi=110)
        plt.close(fig)
    views = results["axes"].get("reference_views")
    if views:
        fig, ax = plt.subplots(figsize=(6, 4))
        for method in ("perpixel", "refine"):
            pts = [(r["views"], r["psnr_interior"]) for r in views if r["method"] == method]
            ax.plot(*zip(*pts), marker="o", label=method)
        ax.set_xlabel("reference views (greedy coverage subsets of sphere:48)")
        ax.set_ylabel("interior PSNR, dB")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "views_vs_psnr.png", dpi=110)
        plt.close(fig)
