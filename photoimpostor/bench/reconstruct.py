"""`photoimpostor bench reconstruct`: run time against error for each reconstruction stage.

- SfM (poses estimated): synthetic torus octa:2 (66 views), octa:1 (18), and the real
  templeSparseRing and weakly textured dinoSparseRing photographs (16 each, against their measured
  calibration; the dino also with its intrinsics given, and without the weak-texture retry and the
  global fallback); COLMAP's defaults as a
  baseline row in the same run, then our settings and variations (mapper, features, refinement,
  image size); the monstree phone photos (23 x 12 Mpx, no calibration: registered count and the
  time ratio to COLMAP's defaults).
- MVS: depth for 6 views of the torus (octa:2, --quick octa:1) spread by direction, at the true poses
  (so that only the stereo is judged), over planes, refinement steps, neighbours, window and colour; fewer planes where
  the sparse points bound the depth (mvs.sweep_planes) against the most planes in every view, timed
  in alternation; COLMAP's PatchMatch on the same views where pycolmap has CUDA (its time per image
  of the whole capture, which it computes depth for).
- Fusion and proxy: from the default depth of 18 views, TSDF voxel counts; then proxy method x LOD
  (the closed surface with given or, in the full run, estimated masks, screened Poisson on the fused points, and the
  fused mesh decimated as before): watertight, Chamfer against the GT mesh, conservative fraction (GT
  surface inside the proxy), and held-out PSNR of the impostor baked with each; the GT mesh decimated
  to the same counts is the floor.
Writes bench_reconstruct.json and time_vs_pose_error.png, time_vs_depth_error.png,
triangles_vs_proxy_error.png, proxy_method_vs_held_out_psnr.png next to it.
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from capture import read_capture, read_model
from capture.calibration import read_calibration
from capture.files import read_npy, write_json
from capture.mesh import Mesh, read_mesh, simplify_lods
from reconstruct.evaluate import depth_errors, mesh_errors, pose_errors, similarity_to_truth
from reconstruct.fusion import FusionOptions, fuse
from reconstruct.mvs import MvsOptions, default_device, dense_depth, spread_views
from reconstruct.patch_match import patch_match_depth
from reconstruct.pipeline import read_source
from reconstruct.closure import close, manifold_check
from reconstruct.mvs import filtered_depth_path
from reconstruct.proxy import proxy_lods
from reconstruct.reference import SURFACE, reference_depth
from reconstruct.sfm import SfmOptions, quiet_colmap, run_sfm
from reconstruct.undistort import undistort
from sample_synthetic.synth import SynthSettings, synthesize

SHARED_DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
TEMPLE = SHARED_DATA / "middlebury" / "templeSparseRing"
DINO = SHARED_DATA / "middlebury" / "dinoSparseRing"
MONSTREE = SHARED_DATA / "monstree"


def colmap_defaults(images_dir: Path, names: list[str], out: Path):
    """pycolmap as it comes: default SIFT and matching, incremental mapping, one SIMPLE_RADIAL camera."""
    import pycolmap

    quiet_colmap()
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    pycolmap.extract_features(out / "database.db", images_dir, image_names=names,
                              camera_mode=pycolmap.CameraMode.SINGLE)
    pycolmap.match_exhaustive(out / "database.db")
    models = pycolmap.incremental_mapping(out / "database.db", images_dir, out / "mapping")
    if not models:
        return None
    best = max(models.values(), key=lambda m: m.num_reg_images())
    best.write_text(out)
    return read_model(out)


def _sfm_row(dataset: str, setting: str, images_dir: Path, names, truth, out: Path, options: SfmOptions | None,
             prior=None) -> dict:
    t = time.perf_counter()
    if options is None:
        model = colmap_defaults(images_dir, names, out)
    else:
        try:
            stats = run_sfm(images_dir, names, out, prior, "estimate", options=options, progress=False)
            model = read_model(out / "model")
        except Exception as e:  # a failed setting is a result too
            print(f"  {dataset} {setting}: failed: {e}")
            model = None
    seconds = time.perf_counter() - t
    row = {"dataset": dataset, "setting": setting, "seconds": seconds, "images": len(names)}
    if options is not None and model is not None:
        row.update({key: stats[key] for key in ("narrow_view", "wide_baseline", "weak_texture", "mapper")})
    if model is not None and truth is None:  # photos without calibration: registration alone
        row["registered"] = len(model.images)
    elif model is not None:
        e = pose_errors(model, truth)
        row.update({"registered": e["registered"], "rotation_median_deg": e["relative_rotation_deg"]["median"],
                    "rotation_max_deg": e["relative_rotation_deg"]["max"],
                    "translation_direction_median_deg": e["relative_translation_direction_deg"]["median"],
                    "ate_fraction": e["ate"]["rmse_fraction_of_extent"]})
    else:
        row["registered"] = 0
    print(f"  {dataset:>12} {setting:<26} {row['registered']:>3}/{len(names)} registered, median rotation "
          f"{row.get('rotation_median_deg', float('nan')):.4f} deg (max {row.get('rotation_max_deg', float('nan')):.3f}), "
          f"{seconds:.1f} s", flush=True)
    return row


def _sfm_axis(out: Path, captures: dict, quick: bool) -> list[dict]:
    rows = []
    ours = SfmOptions()
    for dataset, cap in captures.items():
        src = read_source(cap)
        truth = read_model(cap / "sparse")
        settings = [("COLMAP defaults", None), ("ours", ours)]
        if dataset == "torus octa:1":  # the wide-baseline retry, needed here: without it (and from the start)
            settings += [("ours, no wide-baseline retry", replace(ours, wide_baseline="never"))]
            if not quick:
                settings += [("ours, wide baseline from the start", replace(ours, wide_baseline="always"))]
        if not quick:
            settings += [("ours, global mapper", replace(ours, mapper="global"))]
        if dataset == "torus octa:2" and not quick:
            settings += [("ours, no refinement", replace(ours, refine_rounds=0, refine_principal_point="no")),
                         ("ours, 8192 feat. octave 0", replace(ours, max_features=8192, first_octave=0,
                                                                peak_threshold=0.0067))]
        for setting, options in settings:
            rows.append(_sfm_row(dataset, setting, src.images_dir, src.names, truth,
                                 out / "sfm" / dataset.replace(" ", "_").replace(":", "") / setting.replace(" ", "_")
                                 .replace(",", "").replace(".", ""), options))
    if not TEMPLE.is_dir():
        print(f"  temple: skipped, {TEMPLE} not found")
    elif not quick:
        names = sorted(p.name for p in TEMPLE.glob("*.png"))
        truth = read_calibration(TEMPLE / "templeSR_par.txt").model()
        for setting, options in (("COLMAP defaults", None), ("ours", ours),
                                 ("ours, principal point fixed", replace(ours, refine_principal_point="no")),
                                 ("ours, wide baseline from the start", replace(ours, wide_baseline="always"))):
            rows.append(_sfm_row("temple", setting, TEMPLE, names, truth, out / "sfm" / "temple" /
                                 setting.replace(" ", "_").replace(",", ""), options))
    if not DINO.is_dir():
        print(f"  dino: skipped, {DINO} not found")
    elif not quick:  # weak texture on black: registration by plain SIFT is the question here
        names = sorted(p.name for p in DINO.glob("*.png"))
        calibration = read_calibration(DINO / "dinoSR_par.txt")
        intrinsics = calibration.prior(names)[0]  # its cameras; the poses are SfM's
        given = replace(ours, fix_intrinsics=True)
        for setting, options, prior in (
                ("COLMAP defaults", None, None), ("ours", ours, None), ("ours, its intrinsics", given, intrinsics),
                ("ours, its intrinsics, no weak-texture retry",
                 replace(given, weak_texture_peak_threshold=ours.peak_threshold), intrinsics),
                ("ours, its intrinsics, no global fallback", replace(given, global_fallback=False), intrinsics)):
            rows.append(_sfm_row("dino", setting, DINO, names, calibration.model(), out / "sfm" / "dino" /
                                 _slug(setting), options, prior))
    if not MONSTREE.is_dir():
        print(f"  monstree: skipped, {MONSTREE} not found")
    elif not quick:  # 23 hand-held 12 Mpx phone photos: the time ratio to COLMAP's defaults is the figure
        names = sorted(p.name for p in MONSTREE.glob("*.JPG"))
        for setting, options in (("COLMAP defaults", None), ("ours", ours)):
            rows.append(_sfm_row("monstree", setting, MONSTREE, names, None, out / "sfm" / "monstree" /
                                 setting.replace(" ", "_"), options))
    for row in rows:
        baseline = next(r for r in rows if r["dataset"] == row["dataset"] and r["setting"] == "COLMAP defaults")
        row["time_ratio_to_colmap_defaults"] = row["seconds"] / baseline["seconds"]
    return rows


PATCH_MATCH = "COLMAP PatchMatch (CUDA)"  # the baseline, where pycolmap has CUDA (reconstruct.patch_match)
ALL_PLANES = f"{MvsOptions.planes} planes in every view"  # the sweep without mvs.sweep_planes' skip
PAIR_ROUNDS = 2  # alternations of the skip pair before the rows' own runs: the fastest of three each


def _true_pose_work(capture: Path, work: Path) -> Path:
    """A WORK folder with the capture's own poses (triangulated tracks), for judging the stereo alone."""
    if not (work / "sparse" / "images.txt").is_file():
        src = read_source(capture)
        run_sfm(src.images_dir, src.names, work / "sfm", read_model(capture / "sparse"), "given", progress=False)
        undistort(work / "sfm" / "images", work / "sfm" / "model", work, progress=False)
    return work


def yardstick_plane_sweep(size=(640, 480), planes: int = 96, views: int = 4, window: int = 7) -> float:
    """Seconds of a naive torch plane sweep on 2 threads, the MVS speed yardstick (issue 10): grey
    ZNCC over window x window by avg_pool2d, `planes` fronto-parallel planes x `views` source views,
    winner-take-all; random images (the arithmetic is what is timed)."""
    import torch
    import torch.nn.functional as F

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    w, h = size
    g = torch.Generator().manual_seed(0)
    ref, src = torch.rand(1, 1, h, w, generator=g), torch.rand(views, 1, h, w, generator=g)
    pool = lambda x: F.avg_pool2d(x, window, stride=1, padding=window // 2, count_include_pad=False)
    mu_r = pool(ref)
    var_r = pool(ref * ref) - mu_r ** 2
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    best = torch.full((1, 1, h, w), -2.0)
    t = time.perf_counter()
    for p in range(planes):
        grid = torch.stack([xs + 0.02 * p / planes, ys], -1)[None].expand(views, -1, -1, -1)
        warped = F.grid_sample(src, grid, align_corners=False)
        mu = pool(warped)
        ncc = (pool(warped * ref) - mu * mu_r) / torch.sqrt((pool(warped * warped) - mu ** 2) * var_r + 1e-6)
        best = torch.maximum(best, ncc.mean(0, keepdim=True))
    seconds = time.perf_counter() - t
    torch.set_num_threads(threads)
    return seconds


def _mvs_axis(out: Path, capture: Path, views: int, quick: bool) -> list[dict]:
    work = _true_pose_work(capture, out / "mvs_work")
    names = spread_views(read_model(work / "sparse"), views)  # not the run-to-run sparse points
    truth = read_capture(capture)
    base = MvsOptions()
    # the skip pair first, timed in alternation (its views' time differs by less than the machine drifts)
    settings = {"ours": base, ALL_PLANES: replace(base, plane_pixels=None), "gray": replace(base, color=False)}
    if not quick:
        settings.update({
            "at most 96 planes": replace(base, planes=96), "5 refine steps": replace(base, refine_steps=5),
            "13 refine steps": replace(base, refine_steps=13),
            "2 neighbours": replace(base, neighbours=2, best_of=2), "6 neighbours": replace(base, neighbours=6, best_of=4),
            "window 7": replace(base, window=7), "window 11": replace(base, window=11),
            "no consistency filter": replace(base, consistency=1.0),
        })
    size = read_capture(work)[names[0]].camera.size
    # the yardstick per VGA view; --quick times it at the bench's own size and scales by pixels (its
    # arithmetic is linear in them), which compares like with like and saves a quarter minute
    yardstick_size = size if quick else (640, 480)
    yardstick = yardstick_plane_sweep(yardstick_size) * 640 * 480 / (yardstick_size[0] * yardstick_size[1])

    def depth_of(options) -> tuple[float, dict]:
        shutil.rmtree(work / "mvs", ignore_errors=True)
        shutil.rmtree(work / "depth", ignore_errors=True)
        t = time.perf_counter()
        result = dense_depth(work, names, options, progress=False)
        return (time.perf_counter() - t) / len(names), result

    paired = {}
    for _ in range(PAIR_ROUNDS):
        for setting in ("ours", ALL_PLANES):
            seconds, _ = depth_of(settings[setting])
            paired[setting] = min(paired.get(setting, np.inf), seconds)

    def judged(setting: str, seconds: float, planes) -> dict:
        e = depth_errors(work, truth, 1.0, stereo_only=True)
        row = {"setting": setting, "seconds_per_view": seconds, "views": len(names), "size": list(size),
               "planes": planes, "yardstick_s": yardstick,
               "vga_ratio_to_yardstick": seconds * 640 * 480 / (size[0] * size[1]) / yardstick,
               "median_abs_relative": e["median_abs_relative"], "valid": e["valid"],
               "within_1_percent": e["within_tolerance"], "worst_view_valid": e["worst_view_valid"]}
        print(f"  mvs {setting:<22} median {100 * row['median_abs_relative']:.3f} %, valid {row['valid']:.3f}, "
              f"within 1 % {row['within_1_percent']:.3f}, {seconds:.2f} s/view "
              f"({row['vga_ratio_to_yardstick']:.2f}x the yardstick per VGA view)", flush=True)
        return row

    rows = []
    for setting, options in settings.items():
        seconds, result = depth_of(options)
        rows.append(judged(setting, min(seconds, paired.get(setting, np.inf)),
                           [v.get("planes") for v in result["views"].values()]))
    if patch_match_not_run() is None:
        shutil.rmtree(work / "mvs", ignore_errors=True)
        result = patch_match_depth(work, names)
        rows.append(judged(PATCH_MATCH, result["seconds_per_image"], None))
    else:
        print(f"  mvs {PATCH_MATCH}: not run ({patch_match_not_run()})", flush=True)
    return rows


def patch_match_not_run() -> str | None:
    """Why the PatchMatch baseline cannot run here, or None."""
    import pycolmap

    return None if pycolmap.has_cuda else "pycolmap was built without CUDA"


def _fusion_axis(out: Path, capture: Path, views: int, quick: bool) -> tuple[list[dict], list[dict]]:
    """TSDF voxel counts, then proxy constructions, from the default MVS depth of `views`
    coverage-chosen views at the true poses."""
    work = out / "mvs_work"
    names = spread_views(read_model(work / "sparse"), views)  # not the run-to-run sparse points
    shutil.rmtree(work / "mvs", ignore_errors=True)
    dense_depth(work, names, MvsOptions(), progress=False)
    t0 = time.perf_counter()
    close(work, names, capture, "given", progress=False)
    closure_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    reference_depth(work, names, progress=False)
    reference_s = time.perf_counter() - t0
    gt = read_mesh(capture / "gt" / "mesh.ply")
    aligned = aligned_to_truth(work, capture)
    fusion_rows, dense = [], {}
    for voxels in ((192, 384) if quick else (192, 384, 768)):
        t0 = time.perf_counter()
        mesh, stats = fuse(work, names, FusionOptions(voxels=voxels), progress=False)
        seconds = time.perf_counter() - t0
        e = mesh_errors(aligned(mesh), gt)
        fusion_rows.append({"voxels": voxels, "seconds": seconds, "triangles": len(mesh.faces), **e})
        dense[voxels] = mesh
        print(f"  fusion {voxels} voxels: {len(mesh.faces)} triangles, Chamfer {100 * e['chamfer']:.3f} % "
              f"(accuracy {100 * e['accuracy_mean']:.3f}, completeness {100 * e['completeness_mean']:.3f}), "
              f"{seconds:.1f} s", flush=True)
    dense[FusionOptions().voxels].write_ply(work / "mesh" / "dense.ply")
    return fusion_rows, _proxy_axis(out, work, capture, names, dense[FusionOptions().voxels], closure_s,
                                    reference_s, quick)


def _poisson(dense: Mesh, depth: int = 8) -> Mesh:
    """Screened Poisson (Kazhdan & Hoppe 2013, Open3D) on the fused mesh's oriented vertices: closed
    by construction, but it closes holes with smooth guesses, not with what the views carved."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dense.vertices))
    cloud.normals = o3d.utility.Vector3dVector(dense.with_normals().normals)
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=depth)
    return Mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles))


def _conservative_fraction(proxy: Mesh, points: np.ndarray, tolerance: float) -> float | None:
    """Fraction of the truth's surface samples inside the proxy (or within `tolerance` outside it);
    None for a proxy that is not closed, where inside has no meaning."""
    if not manifold_check(proxy)["watertight"]:
        return None
    signed = proxy.raycasting_scene().compute_signed_distance(points.astype(np.float32)).numpy()
    return float((signed <= tolerance).mean())


def _proxy_axis(out: Path, work: Path, capture: Path, names: list[str], dense: Mesh, closure_s: float,
                reference_s: float, quick: bool) -> list[dict]:
    """Proxy method x LOD against the GT mesh: watertight, Chamfer, conservative fraction, and the
    held-out PSNR of the impostor baked with it (perpixel on the largest level, refine on the next).
    --quick leaves out the closure before snapping and judges ours against the fused-mesh baseline only."""
    from capture.mesh import surface_samples
    from impostor.bake import bake
    from reconstruct.closure import ClosureOptions, close_surface, estimated_view

    from ..heldout import score, synthetic_cases
    from ..run import render_rows

    targets = (500, 2000, 8000)
    gt = read_mesh(capture / "gt" / "mesh.ply")
    gt_points, _ = surface_samples(gt, 50_000, seed=4)
    cases = synthetic_cases(capture, work, out / "proxy_held_out", 4 if quick else 8)
    closed, snapped = read_mesh(work / "mesh" / "closed.ply"), read_mesh(work / SURFACE)
    builders = {"closed, snapped onto the reference depth (ours)": (lambda: snapped, closure_s + reference_s)}
    if not quick:  # the closure before snapping, and with masks estimated (a minute more)
        builders["closed: carving + TSDF grid, given masks"] = (lambda: closed, closure_s)
        views = read_capture(work)
        estimated = [estimated_view(v, read_npy(filtered_depth_path(work, v.name), v.depth.shape))
                     for v in views if v.has("depth")]
        t0 = time.perf_counter()
        closed_estimated, _ = close_surface(estimated, ClosureOptions())
        builders["closed: carving + TSDF grid, estimated masks"] = (lambda: closed_estimated,
                                                                    time.perf_counter() - t0)
    builders["screened Poisson on the fused points"] = (lambda: _poisson(dense), 0.0)
    aligned = aligned_to_truth(work, capture)
    rows, meshes = [], {}
    for variant, (build, base_s) in builders.items():
        t0 = time.perf_counter()
        lods, failures = proxy_lods(build(), targets)
        meshes[variant] = [m for m, _ in lods.values()]
        rows += _proxy_rows(variant, meshes[variant], base_s + time.perf_counter() - t0, failures, gt, gt_points,
                            aligned)
    t0 = time.perf_counter()
    variant = "fused TSDF mesh, quadric (before)"  # the previous proxies: the fused surface decimated, holes and all
    judged_quick = (next(iter(builders)), variant)  # --quick judges ours against before only
    meshes[variant] = simplify_lods(dense, targets)
    rows += _proxy_rows(variant, meshes[variant], time.perf_counter() - t0, {}, gt, gt_points, aligned)
    for n, lod in zip(targets, simplify_lods(gt, targets)):
        rows.append({"variant": "GT mesh decimated (floor)", "target": n, "triangles": len(lod.faces),
                     **mesh_errors(lod, gt, samples=50_000), **manifold_check(lod, self_intersection=True),
                     "conservative": _conservative_fraction(lod, gt_points, 0.002 * gt.diagonal)})
    for variant, lods in meshes.items():
        if not lods or (quick and variant not in judged_quick):
            continue
        # the two largest levels, what the held-out renders read: perpixel the largest, refine the coarsest of
        # them within a pixel (run.render_rows)
        judged = sorted(lods, key=lambda m: len(m.faces))[-2:]
        bundle = bake(work, out / "proxy_bundles" / _slug(variant), proxies=judged, progress=False)
        results, _ = score(bundle, cases, render_rows(bundle, ("perpixel", "refine")))
        held = {x["method"]: {k: x[k] for k in ("proxy_faces", "lods", "psnr_interior", "psnr_union", "iou")} for x in results}
        for r in rows:
            if r["variant"] == variant:
                r["held_out"] = held
    for r in rows:
        held = r.get("held_out", {})
        conservative = "-" if r.get("conservative") is None else format(r["conservative"], ".3f")
        print(f"  proxy {r['variant']:<48} {r['target']:>5} -> {r['triangles']:>5} triangles, watertight "
              f"{r['watertight']!s:>5}, Chamfer {100 * r['chamfer']:.3f} %, conservative {conservative}"
              + "".join(f", {m} {h['psnr_interior']:.2f} dB (IoU {h['iou']:.3f})" for m, h in held.items()), flush=True)
    return rows


def aligned_to_truth(work: Path, capture: Path):
    s, R, t = similarity_to_truth(read_model(work / "sparse"), read_model(capture / "sparse"))
    return lambda m: Mesh(s * m.vertices @ R.T + t, m.faces)


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text).strip("_")[:48]


def _proxy_rows(variant: str, lods: list[Mesh], seconds: float, failures: dict, gt: Mesh, gt_points, aligned
                ) -> list[dict]:
    """One row per level: topology, error against the GT mesh and the conservative fraction."""
    rows = []
    for lod in lods:
        moved = aligned(lod)
        rows.append({"variant": variant, "target": _nearest_target(len(lod.faces)), "triangles": len(lod.faces),
                     "seconds_all_levels": seconds, **mesh_errors(moved, gt, samples=50_000),
                     **manifold_check(lod, self_intersection=True),
                     "conservative": _conservative_fraction(moved, gt_points, 0.002 * gt.diagonal)})
    for name, reasons in failures.items():
        if reasons and not any(r["target"] == int(name[4:-4]) for r in rows):
            rows.append({"variant": variant, "target": int(name[4:-4]), "triangles": 0, "watertight": False,
                         "chamfer": float("nan"), "rejected": reasons})
    return rows


def _nearest_target(triangles: int, targets=(500, 2000, 8000)) -> int:
    return min(targets, key=lambda n: abs(np.log(triangles / n)))


def bench_reconstruct(out: Path, quick: bool = False, progress: bool = True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    size = (320, 240) if quick else (640, 480)
    # SfM on 640x480 captures in both runs: at 320x240 octa:1 registers 5/18 with any of our settings
    captures = {}
    for layout in (("octa:1",) if quick else ("octa:2", "octa:1")):
        folder = out / f"torus_{layout.replace(':', '')}_640x480"
        synthesize(folder, SynthSettings(scene="torus", layout=layout, size=(640, 480)), progress=progress)
        captures[f"torus {layout}"] = folder
    if quick:  # depth, fusion and proxies at 320x240
        dense_capture = out / "torus_octa1_320x240"
        synthesize(dense_capture, SynthSettings(scene="torus", layout="octa:1", size=size), progress=progress)
    else:
        dense_capture = captures["torus octa:2"]
    if not quick:
        folder = out / "torus_octa2_320x240"
        synthesize(folder, SynthSettings(scene="torus", layout="octa:2", size=(320, 240)), progress=progress)
    t0 = time.perf_counter()
    print("SfM, poses estimated:", flush=True)
    sfm_rows = _sfm_axis(out, captures, quick)
    if not quick:
        src = read_source(folder)
        sfm_rows.append(_sfm_row("torus octa:2", "ours, 320x240", src.images_dir, src.names,
                                 read_model(folder / "sparse"), out / "sfm" / "torus_octa2_320", SfmOptions()))
    print("MVS at the true poses:", flush=True)
    mvs_rows = _mvs_axis(out, dense_capture, 6, quick)  # 6 spread views: the torus seen from above among them
    print("Fusion and proxies:", flush=True)
    fusion_rows, proxy_rows = _fusion_axis(out, dense_capture, 6 if quick else 18, quick)
    results = {"quick": quick, "size": list(size), "sfm": sfm_rows, "mvs": mvs_rows, "mvs_device": str(default_device()),
               "patch_match_not_run": patch_match_not_run(), "fusion": fusion_rows,
               "proxy": proxy_rows, "wall_s": time.perf_counter() - t0}
    write_json(out / "bench_reconstruct.json", results)
    _plot(results, out)
    print(f"bench reconstruct: wrote {out / 'bench_reconstruct.json'} and plots in {out} "
          f"({results['wall_s']:.0f} s)")
    return results


def _plot(results: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    for dataset, marker in zip(sorted({r["dataset"] for r in results["sfm"]}), "osD^v"):
        rows = [r for r in results["sfm"] if r["dataset"] == dataset and "rotation_median_deg" in r]
        ax.scatter([r["seconds"] for r in rows], [r["rotation_median_deg"] for r in rows], marker=marker, label=dataset)
        for r in rows:
            ax.annotate(f"{r['setting']} ({r['registered']}/{r['images']})", (r["seconds"], r["rotation_median_deg"]),
                        fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_yscale("log")
    ax.set_xlabel("SfM wall time, s")
    ax.set_ylabel("median relative rotation error, deg")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "time_vs_pose_error.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 5))
    for r in results["mvs"]:
        ax.scatter(r["seconds_per_view"], 100 * r["median_abs_relative"], s=30 + 200 * r["valid"] ** 4)
        ax.annotate(f"{r['setting']} (valid {r['valid']:.2f})", (r["seconds_per_view"], 100 * r["median_abs_relative"]),
                    fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("MVS seconds per view")
    ax.set_ylabel("median absolute relative depth error, %")
    ax.set_title("depth against GT (marker size: valid fraction of object pixels)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "time_vs_depth_error.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 5))
    for variant in dict.fromkeys(r["variant"] for r in results["proxy"]):
        rows = sorted((r for r in results["proxy"] if r["variant"] == variant and r["triangles"] > 0),
                      key=lambda r: r["triangles"])
        ax.plot([r["triangles"] for r in rows], [100 * r["chamfer"] for r in rows], marker="o", label=variant)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("proxy triangles")
    ax.set_ylabel("Chamfer distance to the GT mesh, % of its diagonal")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(out / "triangles_vs_proxy_error.png", dpi=110)
    plt.close(fig)

    held = {r["variant"]: r["held_out"] for r in results["proxy"] if r.get("held_out")}
    if held:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        methods = sorted({m for h in held.values() for m in h})
        for j, method in enumerate(methods):
            ax.barh(np.arange(len(held)) + 0.4 * j, [h[method]["psnr_interior"] for h in held.values()], height=0.4,
                    label=f"{method} (largest level)" if method != "refine" else "refine (next level)")
        ax.set_yticks(np.arange(len(held)) + 0.2)
        ax.set_yticklabels(list(held), fontsize=8)
        ax.set_xlabel("held-out interior PSNR of the impostor baked with these proxies, dB")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3, axis="x")
        fig.tight_layout()
        fig.savefig(out / "proxy_method_vs_held_out_psnr.png", dpi=110)
        plt.close(fig)
    print(json.dumps({"plots": ["time_vs_pose_error.png", "time_vs_depth_error.png", "triangles_vs_proxy_error.png",
                                "proxy_method_vs_held_out_psnr.png"]}))
