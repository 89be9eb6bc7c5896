"""`photoimpostor bench [--quick] [WHAT ...] --out DIR`: every stage's benchmark in one run, one table.

Each benchmark registers here (BENCHMARKS: name -> its entry function and the converter of its
results into records). A record is one measured setting:
  {stage, method, scene, parameters, wall_s, peak_rss_mb, errors: {name: value}}
wall_s is the setting's own time (per view for MVS, per frame for renders); peak_rss_mb is the peak
resident memory of the benchmark section that measured it. Baselines are run beside ours in the
same run and compared as ratios (COLMAP's defaults, the naive MVS yardstick, the `mesh` renderer).

Writes DIR/<name>/ (each benchmark's own outputs), DIR/bench.json (the records, the ratios and each
benchmark's raw results), DIR/bench.md (the headline table) and DIR/pareto_<stage>.png (time against
error, the Pareto front drawn).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from capture.files import write_json, write_text
from capture.runtime.measure import PeakMemory


@dataclass(frozen=True)
class Benchmark:
    run: Callable[[Path, bool, bool], dict]   # (out, quick, progress) -> raw results
    records: Callable[[dict, float], list[dict]]  # (raw results, peak MB) -> records
    ratios: Callable[[dict], dict]            # raw results -> side-by-side ratios worth a headline


def _record(stage, method, scene, wall_s, peak_mb, errors, **parameters) -> dict:
    return {"stage": stage, "method": method, "scene": scene, "parameters": parameters, "wall_s": wall_s,
            "peak_rss_mb": round(peak_mb, 1), "errors": {k: v for k, v in errors.items() if v is not None}}


# --- reconstruct: SfM, MVS, fusion, proxy ---

def _run_reconstruct(out: Path, quick: bool, progress: bool) -> dict:
    from .reconstruct import bench_reconstruct

    return bench_reconstruct(out, quick=quick, progress=progress)


def _reconstruct_records(raw: dict, peak: float) -> list[dict]:
    rows = [_record("sfm", r["setting"], r["dataset"], r["seconds"], peak,
                    {"registered": r.get("registered"), "of": r["images"],
                     "rotation_median_deg": r.get("rotation_median_deg")}) for r in raw["sfm"]]
    rows += [_record("mvs", r["setting"], "torus", r["seconds_per_view"], peak,
                     {"median_abs_relative": r["median_abs_relative"], "valid": r["valid"]}, views=r["views"],
                     size=r.get("size")) for r in raw["mvs"]]
    rows += [_record("fusion", f"TSDF {r['voxels']} voxels", "torus", r["seconds"], peak,
                     {"chamfer": r["chamfer"]}) for r in raw["fusion"]]
    for r in raw["proxy"]:
        held = r.get("held_out") or {}
        rows.append(_record("proxy", r["variant"], "torus", r.get("seconds_all_levels"), peak,
                            {"chamfer": r.get("chamfer"), "watertight": r.get("watertight"),
                             **{f"{m}_psnr_interior": h["psnr_interior"] for m, h in held.items()}},
                            target=r.get("target"), triangles=r.get("triangles")))
    return rows


def _reconstruct_ratios(raw: dict) -> dict:
    from .reconstruct import ALL_PLANES, PATCH_MATCH

    ratios = {}
    for r in raw["sfm"]:
        if r.get("time_ratio_to_colmap_defaults") is not None and r["setting"] == "ours":
            ratios[f"sfm {r['dataset']}: ours / COLMAP defaults, time"] = r["time_ratio_to_colmap_defaults"]
    mvs = {r["setting"]: r for r in raw["mvs"]}
    if "vga_ratio_to_yardstick" in mvs["ours"]:
        ratios["mvs: ours per VGA view / naive torch sweep (yardstick)"] = mvs["ours"]["vga_ratio_to_yardstick"]
    if PATCH_MATCH in mvs:  # where pycolmap has CUDA
        ours, colmap = mvs["ours"], mvs[PATCH_MATCH]
        ratios[f"mvs: ours (torch on {raw.get('mvs_device', 'cpu')}) / {PATCH_MATCH}, time per view"] = \
            ours["seconds_per_view"] / colmap["seconds_per_view"]
        ratios[f"mvs: ours / {PATCH_MATCH}, median error"] = ours["median_abs_relative"] / colmap["median_abs_relative"]
    if ALL_PLANES in mvs:
        ours, every = mvs["ours"], mvs[ALL_PLANES]
        label = f"skip fewer MVS planes where the depth range is tight (ours / {ALL_PLANES})"
        ratios[f"{label}, time"] = ours["seconds_per_view"] / every["seconds_per_view"]
        for figure in ("median_abs_relative", "valid", "within_1_percent"):
            ratios[f"{label}, {figure} change"] = ours[figure] - every[figure]
    return ratios


# --- impostor: renderers ---

def _run_impostor(out: Path, quick: bool, progress: bool) -> dict:
    from .impostor import bench_impostor

    return bench_impostor(out, quick=quick, progress=progress)


def _impostor_records(raw: dict, peak: float) -> list[dict]:
    rows = [_record("render", r["method"], r["scene"], r["frame_ms"] / 1e3, peak,
                    {"psnr_interior": r["psnr_interior"], "psnr_union": r["psnr_union"], "iou": r["iou"]},
                    proxy_faces=r["proxy_faces"], K=r["K"], note=r["note"], size=raw["size"])
            for r in raw["rows"]]
    for scene, s in raw["axes"].get("storage", {}).items():
        for method, m in s["methods"].items():
            rows.append(_record("storage", f"bundle format 2, {method}", scene, None, peak,
                                {"disk_mb": s["disk_bytes"] / 1e6, "gpu_mb": s["gpu_bytes"] / 1e6,
                                 "encoding_loss_db": m["encoding_loss_db"]}, views=s["views"], size=s["size"]))
    for r in raw["axes"].get("viewer", []):
        rows.append(_record("viewer", f"{r['method']}, scripted orbit under Xvfb", Path(r["source"]).parent.name, None,
                            peak, {"moving_fps": r["moving_fps"], "still_vs_render_mad": r["still_vs_render_mad"]},
                            size=r["size"], preview=r["preview"], still_draw_ms=r["still_draw_ms"]))
    return rows


def _impostor_ratios(raw: dict) -> dict:
    ratios = {}
    for scene in sorted({r["scene"] for r in raw["rows"]}):
        rows = [r for r in raw["rows"] if r["scene"] == scene]
        by = {m: max((r for r in rows if r["method"] == m), key=lambda r: r["psnr_interior"]) for m in
              {r["method"] for r in rows}}
        if "mesh" in by:
            for m in ("vdtm", "perpixel", "refine"):
                if m in by:
                    ratios[f"render {scene}: {m} / mesh, frame time"] = by[m]["frame_ms"] / by["mesh"]["frame_ms"]
    return ratios


# --- end to end: photos (a synthetic capture, poses estimated) -> impostor ---

def _run_end_to_end(out: Path, quick: bool, progress: bool) -> dict:
    """`photoimpostor run` on the torus with its poses estimated, over how many views get depth (the
    impostor's reference views) and how many reference passes sweep and snap: the time each choice
    costs against the held-out PSNR it gives."""
    from reconstruct.pipeline import ReconstructOptions
    from reconstruct.reference import ReferenceOptions
    from sample_synthetic.synth import SynthSettings, synthesize

    from ..run import RunOptions, run

    passes = ReferenceOptions().passes
    # octa:2 (66 views): the sparse octa:1 registers only a few views from photos alone (issue 10)
    layout, size, variants = (("octa:2", (320, 240), ((6, passes), (18, 1), (18, passes))) if quick else
                              ("octa:2", (640, 480), ((12, passes), (18, 1), (18, passes), (30, passes))))
    capture = synthesize(out / "capture", SynthSettings(scene="torus", layout=layout, size=size), progress=progress)
    rows = []
    for depth_views, reference_passes in variants:
        name = f"depth_views_{depth_views}" + ("" if reference_passes == passes else f"_passes_{reference_passes}")
        options = RunOptions(reconstruct=ReconstructOptions(poses="estimate", depth_views=depth_views,
                                                            reference=ReferenceOptions(passes=reference_passes)),
                             held_out=4 if quick else 8)
        with PeakMemory() as memory:
            summary = run(capture.root, out / name, options, progress=progress)
        held = summary["held_out"]["reconstruction"]
        rows.append({"variant": name, "layout": layout, "size": list(size), "wall_s": summary["wall_s"],
                     "stages_s": summary["stages_s"], "time": summary["time"], "peak_rss_mb": memory.peak / 2 ** 20,
                     "registered": summary["registered"], "views": len(capture), "depth_views": depth_views,
                     "reference_passes": reference_passes, "tuning": summary.get("tuning"),
                     "held_out": {r["method"]: {k: r[k] for k in ("psnr_interior", "psnr_union", "iou")}
                                  for r in held}})
        print(f"  end to end {layout} {name}: {summary['wall_s']:.0f} s, "
              + ", ".join(f"{m} {h['psnr_interior']:.2f} dB" for m, h in rows[-1]["held_out"].items()), flush=True)
    return {"rows": rows}


def _end_to_end_records(raw: dict, peak: float) -> list[dict]:
    return [_record("end_to_end", r["variant"], f"torus {r['layout']}", r["wall_s"], r["peak_rss_mb"],
                    {"registered": r["registered"], "of": r["views"], **{f"{m}_psnr_interior": h["psnr_interior"]
                                                       for m, h in r["held_out"].items()}},
                    size=r["size"], depth_views=r["depth_views"], reference_passes=r["reference_passes"],
                    stages_s=r["stages_s"]) for r in raw["rows"]]


def _end_to_end_ratios(raw: dict) -> dict:
    """Fewest depth views against the most, and one reference pass against the default, each at the
    same other settings: time ratio and perpixel PSNR difference."""
    from reconstruct.reference import ReferenceOptions

    rows, ratios = raw["rows"], {}
    at_default = [r for r in rows if r["reference_passes"] == ReferenceOptions().passes]
    pairs = [(at_default[0], at_default[-1])] if len(at_default) > 1 else []
    baseline = {r["depth_views"]: r for r in at_default}
    pairs += [(r, baseline[r["depth_views"]]) for r in rows if r not in at_default and r["depth_views"] in baseline]
    for a, b in pairs:
        ratios[f"end to end: {a['variant']} / {b['variant']}, time"] = a["wall_s"] / b["wall_s"]
        ratios[f"end to end: {a['variant']} - {b['variant']}, perpixel dB"] = \
            a["held_out"]["perpixel"]["psnr_interior"] - b["held_out"]["perpixel"]["psnr_interior"]
    tuning = (at_default[-1] if at_default else rows[-1]).get("tuning") or {}
    if tuning.get("method"):  # the renderer tuning chose against the most accurate one, in its folds
        from ..tune import fewest_faces

        measured = tuning["measured"]
        chosen = fewest_faces([m for m in measured if m["method"] == tuning["method"]])  # the row it draws
        top = max(measured, key=lambda m: m["psnr_union"])
        label = f"end to end: renderer chosen ({chosen['method']}) / most accurate ({top['method']})"
        ratios[f"{label}, frame time"] = chosen["ms_per_frame"] / top["ms_per_frame"]
        ratios[f"{label}, union dB"] = chosen["psnr_union"] - top["psnr_union"]
    return ratios


# --- skips: each skip decision with and without ---

def _run_skips(out: Path, quick: bool, progress: bool) -> dict:
    from .skips import bench_skips

    return bench_skips(out, quick=quick, progress=progress)


def _skips_records(raw: dict, peak: float) -> list[dict]:
    return [_record("skip", f"{r['decision']}: {r['setting']}", "torus hand-held walk", r["seconds"], peak,
                    {"registered": r["registered"], "of": r["of"], "rotation_median_deg": r["rotation_median_deg"],
                     "screened": r["screened"], "screening_s": r.get("screening_s")},
                    photos=r["photos"], matcher=r["matcher"], size=raw["size"])
            for r in raw["rows"]] + [
        _record("skip", f"{r['decision']} ({r['method']}): {r['setting']}", f"torus octa:1, {r['bundle']}",
                r["frame_ms"] / 1e3, peak, {k: r[k] for k in ("psnr_interior", "psnr_union", "iou")},
                proxy_faces=r["proxy_faces"], size=raw["size"])
        for r in raw.get("render_rows", [])] + [
        _record("skip", f"fewest reference views: {r['setting']}", f"torus hand-held walk of {raw['views']['frames']} "
                "frames, exact depth", r["load_s"], peak,
                {f"{m}_{k}": f[k] for m, f in r["methods"].items() for k in ("psnr_interior", "psnr_union")},
                views=r["views"], disk_bytes=r["disk_bytes"], gpu_bytes=r["gpu_bytes"], size=raw["size"])
        for r in (raw.get("views") or {}).get("rows", [])] + [
        _record("skip", f"{r['decision']}: {r['setting']}", f"torus octa:1, {r['source']}, tuning's folds", r["seconds"],
                peak, {f"{m}_psnr_union": v for m, v in r["methods"].items()}, size=raw["size"])
        for r in raw.get("fold_rows", [])] + [
        _record("skip", f"{r['decision']} {r['budget']}: {r['setting']}", f"torus octa:1, {r['source']} surface",
                r["seconds"], peak, {"chamfer": r["chamfer"]}, triangles=r["triangles"],
                source_triangles=r["source_triangles"])
        for r in raw.get("proxy_rows", [])] + [
        _record("skip", f"{r['decision']}: {r['setting']}", "torus octa:1, exact depth, perpixel at its held-out cameras",
                r["seconds"], peak, {"ssim_union": r["ssim_union"], "ssim_interior": r["ssim_interior"]},
                size=raw["size"])
        for r in raw.get("scoring_rows", [])] + [
        _record("skip", f"{r['decision']}: {r['setting']}", f"torus octa:1, {r['source']}, tuning's folds", r["seconds"],
                peak, {f"{m}_psnr_union_full_size": v for m, v in r["methods"].items()}, chosen_method=r["method"],
                chosen=r["chosen"], size=r["photo_size"])
        for r in raw.get("tuning_rows", [])] + [
        _record("skip", f"{r['decision']}: {r['setting']}", f"torus octa:1, {r['source']}, its exact depth as the prior",
                r["seconds"], peak, {k: r[k] for k in ("largest_relative_change", "pixels_changed") if k in r},
                views=r["views"], prior_share=round(r["prior_share"], 3), size=raw["size"])
        for r in raw.get("sweep_rows", [])]


def _skips_ratios(raw: dict) -> dict:
    from .skips import skip_pairs

    ratios = {}
    for with_skip, without in skip_pairs(raw["rows"]):
        label = f"skip {with_skip['decision']} ({with_skip['setting']} / {without['setting']})"
        ratios[f"{label}, time"] = with_skip["seconds"] / without["seconds"]
        if with_skip["rotation_median_deg"] is not None and without["rotation_median_deg"] is not None:
            ratios[f"{label}, median rotation error change (deg)"] = \
                with_skip["rotation_median_deg"] - without["rotation_median_deg"]
    for with_skip, without in skip_pairs(raw.get("render_rows", [])):
        label = (f"skip {with_skip['decision']}, {with_skip['method']} on {with_skip['bundle']} "
                 f"({with_skip['setting']} / {without['setting']})")
        ratios[f"{label}, frame time"] = with_skip["frame_ms"] / without["frame_ms"]
        ratios[f"{label}, interior dB change"] = with_skip["psnr_interior"] - without["psnr_interior"]
    for with_skip, without in skip_pairs(raw.get("fold_rows", [])):
        label = f"skip {with_skip['decision']} on {with_skip['source']} ({with_skip['setting']} / {without['setting']})"
        ratios[f"{label}, time"] = with_skip["seconds"] / without["seconds"]
        ratios[f"{label}, largest union dB change"] = max(
            abs(v - without["methods"][m]) for m, v in with_skip["methods"].items())
    for with_skip, without in skip_pairs(raw.get("proxy_rows", [])):
        label = (f"skip {with_skip['decision']} {with_skip['budget']} on {with_skip['source']} "
                 f"({with_skip['setting']} / {without['setting']})")
        ratios[f"{label}, time"] = with_skip["seconds"] / without["seconds"]
        if with_skip["triangles"] and without["triangles"]:
            ratios[f"{label}, triangles"] = with_skip["triangles"] / without["triangles"]
    for with_skip, without in skip_pairs(raw.get("scoring_rows", [])):
        label = f"skip {with_skip['decision']} ({with_skip['setting']} / {without['setting']})"
        ratios[f"{label}, time"] = with_skip["seconds"] / without["seconds"]
        ratios[f"{label}, largest SSIM change"] = max(abs(with_skip[k] - without[k]) for k in ("ssim_union", "ssim_interior"))
    for with_skip, without in skip_pairs(raw.get("sweep_rows", [])):
        label = f"skip {with_skip['decision']} on {with_skip['source']} ({with_skip['setting']} / {without['setting']})"
        ratios[f"{label}, time"] = with_skip["seconds"] / without["seconds"]
        ratios[f"{label}, largest relative depth change"] = with_skip["largest_relative_change"]
        ratios[f"{label}, share of pixels with a depth in one only"] = with_skip["pixels_changed"] / max(with_skip["pixels"], 1)
    for with_skip, without in skip_pairs(raw.get("tuning_rows", [])):
        label = f"skip {with_skip['decision']} on {with_skip['source']} ({with_skip['setting']} / {without['setting']})"
        ratios[f"{label}, time"] = with_skip["seconds"] / without["seconds"]
        ratios[f"{label}, largest union dB change"] = max(
            abs(v - without["methods"][m]) for m, v in with_skip["methods"].items())
    if raw.get("views"):
        every, cut = raw["views"]["rows"]
        label = (f"skip fewest reference views ({cut['views']} / {every['views']}, "
                 f"target {raw['views']['target_db']} dB)")
        for key in ("disk_bytes", "gpu_bytes", "load_s"):
            ratios[f"{label}, {key.replace('_', ' ').replace('load s', 'load time')}"] = cut[key] / every[key]
        for method, f in cut["methods"].items():
            ratios[f"{label}, {method} held-out interior dB change"] = \
                f["psnr_interior"] - every["methods"][method]["psnr_interior"]
    return ratios


# --- scale: Ray against in process ---

def _run_scale(out: Path, quick: bool, progress: bool) -> dict:
    from .scale import bench_scale

    return bench_scale(out, quick=quick, progress=progress)


def _scale_records(raw: dict, peak: float) -> list[dict]:
    rows = [_record("scale", f"depth, {r['executor']}", "torus octa:1", r["wall_s"], peak,
                    {"identical_to_in_process": r.get("identical_to_in_process")}, views=r["views"], size=r["size"])
            for r in raw["mvs"]]
    rows += [_record("scale", f"run, {r['executor']}", "torus octa:1", r["wall_s"], peak,
                     {"perpixel_psnr_interior": r["perpixel_psnr_interior"]}, size=r["size"]) for r in raw["run"]]
    rows.append(_record("scale", "Ray local cluster start", "", raw["cluster_start_s"], peak, {}, cpus=2))
    rows += [_record("scale", f"sfm {r['mapper']}", f"torus {r['dataset']}", r["seconds"], r["peak_rss_mb"],
                     {"registered": r["registered"], "of": r["images"], "rotation_median_deg": r.get("rotation_median_deg")},
                     photos=r["photos"], piece_images=r["piece_images"]) for r in raw.get("large_captures", [])]
    return rows


def _scale_ratios(raw: dict) -> dict:
    depth = {r["executor"]: r["wall_s"] for r in raw["mvs"]}
    runs = {r["executor"]: r["wall_s"] for r in raw["run"]}
    return {f"scale: depth of {raw['mvs'][0]['views']} views, Ray / in process (2 cores), time": depth["ray"] / depth["in-process"],
            "scale: run of one small capture, Ray / in process, time (cluster start aside)": runs["ray"] / runs["in-process"]}


# --- captures: every shared real capture through `run` ---

def _run_captures(out: Path, quick: bool, progress: bool) -> dict:
    from .captures import bench_captures

    return bench_captures(out, quick=quick, progress=progress)


def _captures_records(raw: dict, peak: float) -> list[dict]:
    return [_record("captures", method, row["capture"], row["seconds"], peak,
                    {"psnr_interior": v["psnr_interior"], "psnr_union": v["psnr_union"], "iou": v["iou"],
                     "registered": row["registered"], "of": row["images"]}, folds=raw["folds"])
            for row in raw["rows"] if "methods" in row for method, v in row["methods"].items()]


def _captures_ratios(raw: dict) -> dict:
    ratios = {}
    for row in raw["rows"]:
        methods, best = row.get("methods", {}), row.get("best_impostor")
        if best and "mesh" in methods:
            for kind in ("interior", "union"):
                ratios[f"captures: {row['capture']}, {best} - mesh, {kind} PSNR (dB)"] = (
                    methods[best][f"psnr_{kind}"] - methods["mesh"][f"psnr_{kind}"])
            if row.get("ceiling_psnr_interior") is not None:
                ratios[f"captures: {row['capture']}, selection ceiling - {best}, interior PSNR (dB)"] = (
                    row["ceiling_psnr_interior"] - methods[best]["psnr_interior"])
    return ratios


BENCHMARKS = {
    "reconstruct": Benchmark(_run_reconstruct, _reconstruct_records, _reconstruct_ratios),
    "impostor": Benchmark(_run_impostor, _impostor_records, _impostor_ratios),
    "end-to-end": Benchmark(_run_end_to_end, _end_to_end_records, _end_to_end_ratios),
    "skips": Benchmark(_run_skips, _skips_records, _skips_ratios),
    "scale": Benchmark(_run_scale, _scale_records, _scale_ratios),
    "captures": Benchmark(_run_captures, _captures_records, _captures_ratios),
}
QUICK_SKIPS = ("scale", "captures")  # what --quick leaves out unless named, to keep within its 10 minutes

# the error each stage's Pareto plot puts against time, and whether larger is better
PARETO = {"sfm": ("rotation_median_deg", False), "mvs": ("median_abs_relative", False),
          "fusion": ("chamfer", False), "proxy": ("perpixel_psnr_interior", True),
          "render": ("psnr_interior", True), "end_to_end": ("perpixel_psnr_interior", True)}


def bench(out: Path, what: list[str] | None = None, quick: bool = False, progress: bool = True) -> dict:
    unknown = sorted(set(what or ()) - set(BENCHMARKS))
    if unknown:
        raise ValueError(f"bench: unknown benchmark {', '.join(unknown)}; choose from {', '.join(BENCHMARKS)}")
    out.mkdir(parents=True, exist_ok=True)
    results = {"quick": quick, "benchmarks": {}, "records": [], "ratios": {}}
    t0 = time.perf_counter()
    for name in what or [n for n in BENCHMARKS if not (quick and n in QUICK_SKIPS)]:
        b = BENCHMARKS[name]
        print(f"bench: {name}", flush=True)
        t = time.perf_counter()
        with PeakMemory() as memory:
            raw = b.run(out / name, quick, progress)
        results["benchmarks"][name] = {"wall_s": time.perf_counter() - t, "raw": raw}
        results["records"] += b.records(raw, memory.peak / 2 ** 20)
        results["ratios"].update(b.ratios(raw))
    results["wall_s"] = time.perf_counter() - t0
    write_json(out / "bench.json", results)
    plots = [_pareto(results["records"], stage, *PARETO[stage], out) for stage in PARETO]
    write_text(out / "bench.md", _table(results, [p for p in plots if p]))
    print(f"bench: {results['wall_s']:.0f} s; {out / 'bench.md'}, {out / 'bench.json'}", flush=True)
    return results


def pareto_front(times: np.ndarray, errors: np.ndarray, larger_is_better: bool) -> np.ndarray:
    """Indices of the settings no other one beats in both time and error, fastest first."""
    score = -errors if larger_is_better else errors
    order = np.lexsort((score, times))
    front, best = [], np.inf
    for i in order:
        if score[i] < best:
            front.append(i)
            best = score[i]
    return np.array(front, dtype=int)


def _pareto(records: list[dict], stage: str, error: str, larger_is_better: bool, out: Path) -> str | None:
    rows = [r for r in records if r["stage"] == stage and r["wall_s"] and error in r["errors"]]
    if len(rows) < 2:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times = np.array([r["wall_s"] for r in rows], float)
    errors = np.array([r["errors"][error] for r in rows], float)
    # an SfM row that left images out is not comparable by the error of those it kept: off the front
    whole = np.array([r["errors"].get("registered") == r["errors"].get("of") for r in rows])
    front = np.flatnonzero(whole)[pareto_front(times[whole], errors[whole], larger_is_better)]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.scatter(times[whole], errors[whole], s=25, c="tab:blue")
    if not whole.all():
        ax.scatter(times[~whole], errors[~whole], s=25, c="tab:gray", marker="x", label="images left out")
    ax.plot(times[front], errors[front], "-", c="tab:red", label="Pareto front")
    for r, x, y in zip(rows, times, errors):
        p, e = r["parameters"], r["errors"]
        detail = " ".join(fmt.format(p[k]) for k, fmt in (("proxy_faces", "{}f"), ("K", "K{}"), ("target", "{} tris"))
                          if p.get(k) is not None)
        if "registered" in e and "of" in e:
            detail += f" {e['registered']}/{e['of']}"
        ax.annotate(f"{r['method']} {detail}"[:48], (x, y), fontsize=6, xytext=(3, 2), textcoords="offset points")
    if times.max() > 10 * times.min():  # a log axis within one decade labels its minor ticks on top of each other
        ax.set_xscale("log")
    ax.set_xlabel({"mvs": "seconds per view", "render": "seconds per frame"}.get(stage, "seconds"))
    ax.set_ylabel(error + (" (higher is better)" if larger_is_better else " (lower is better)"))
    ax.set_title(f"{stage}: time against error")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    name = f"pareto_{stage}.png"
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


def _table(results: dict, plots: list[str]) -> str:
    lines = [f"# photoimpostor bench{' --quick' if results['quick'] else ''}", "",
             f"{results['wall_s']:.0f} s in all: " + ", ".join(f"{n} {b['wall_s']:.0f} s"
                                                             for n, b in results["benchmarks"].items()), "",
             "## Side by side (ratios measured in this run)", "", "| comparison | ratio |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in results["ratios"].items()]
    lines += ["", "## Records", "", "| stage | method | scene | parameters | time (s) | peak MB | errors |",
              "|---|---|---|---|---|---|---|"]
    for r in results["records"]:
        errors = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in r["errors"].items())
        parameters = ", ".join(f"{k} {v}" for k, v in r["parameters"].items() if v is not None and k != "stages_s")
        wall = "" if r["wall_s"] is None else f"{r['wall_s']:.4g}"
        lines.append(f"| {r['stage']} | {r['method']} | {r['scene']} | {parameters} | {wall} | {r['peak_rss_mb']:.0f} "
                     f"| {errors} |")
    lines += [""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(lines) + "\n"
