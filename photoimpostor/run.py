"""`photoimpostor run`: photos (or a capture) -> impostor, in one resumable command.

reconstruct (OUT keeps its WORK layout: OUT/sparse/ is the final COLMAP model) -> bake (OUT/bundle/)
-> renders of held-out views -> OUT/report/ (report.md, report.json, comparison_<n>.png,
held_out_psnr.png). Held-out views: for a synthetic capture, new cameras between its views with the
scene re-rendered there (and the same figures from a bundle of the same reference views baked from
their exact depth, for the gap);
for photographs, leave-one-out folds (photoimpostor.heldout).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capture import CaptureError, digest, read_capture
from capture.files import folder_lock, read_json, write_image, write_json, write_text
from reconstruct.failure import CaptureFailure

from .heldout import (Case, TooFewViews, fold_seconds, leave_one_out_cases, proxy_label, score, synthetic_cases,
                      synthetic_truth, write_cases)
from .tune import VIEWS_TOLERANCE_DB

RUN_STAMP = "run_key.json"  # in OUT/bundle: the keys of the bake and of the tuning it holds
DEFAULT_HELD_OUT = 8
DEFAULT_FOLDS = 2


@dataclass
class RunOptions:
    reconstruct: object = None          # reconstruct.pipeline.ReconstructOptions (None: defaults)
    held_out: int = DEFAULT_HELD_OUT    # new cameras of a synthetic capture
    folds: int = DEFAULT_FOLDS          # leave-one-out folds for photographs (0: none)
    methods: tuple[str, ...] = ("vdtm", "perpixel", "refine", "mesh", "texmesh")
    tune: bool = True                   # measure the render options for the bundle (photoimpostor.tune)
    views_tolerance_db: float | None = VIEWS_TOLERANCE_DB  # and keep the fewest reference views within it
                                                           # (photoimpostor.tune; None: every view)

    def __post_init__(self):
        if self.views_tolerance_db is not None and not self.views_tolerance_db >= 0:
            raise ValueError(f"--views-tolerance must be a non-negative dB figure, got {self.views_tolerance_db}")


def render_rows(bundle, methods) -> list[tuple[str, object]]:
    """(method, RenderOptions) to judge a bundle by: the options tuned for the bundle, its LOD among them
    (the largest where untuned), stated (so that leave-one-out bundles, baked without them, use them)."""
    from impostor.methods import RenderOptions, with_options

    return [(m, with_options(RenderOptions(), bundle.tuned.get(m, {}))) for m in methods]


def _bake_if_stale(out: Path, progress: bool, with_texmesh: bool, tune_key: str | None):
    """OUT/bundle baked from OUT (with the texmesh baseline if asked), or the one there if it was baked
    from these reconstruct stages by this code with these settings (`tune_key`: the tuning it is to
    get, None for none: a bundle tuned with other settings, or tuned at all when no tuning is asked
    for, is baked again). Returns (bundle, why it was baked or "up to date")."""
    from impostor.bundle import MANIFEST, read_bundle
    from impostor.texmesh import ATLAS_CACHE, TexmeshOptions

    from .tune import bake_in_place

    stages = read_json(out / "report.json")["stages"]
    key = digest.of({"stages": {k: v.get("key") for k, v in stages.items()}, "texmesh": with_texmesh,
                     "code": digest.code_version("impostor")})
    stamp_path = out / "bundle" / RUN_STAMP
    stamp = read_json(stamp_path) if stamp_path.is_file() else {}
    if stamp.get("bake") == key and stamp.get("tune") in (tune_key, None) and (out / "bundle" / MANIFEST).is_file():
        bundle = read_bundle(out / "bundle")
        # tuned as asked, or as baked (tuning to come); a tuned.json without the stamp's word is not trusted
        if (tune_key is not None and stamp.get("tune") == tune_key) or not bundle.tuned:
            return bundle, "up to date"
    why = ("not baked before" if not stamp else "the reconstruction or the bake's code changed"
           if stamp.get("bake") != key else "tuned with other settings")
    bake_in_place(out, out / "bundle", progress=progress, texmesh=TexmeshOptions() if with_texmesh else None,
                  texmesh_cache=out / ATLAS_CACHE)
    write_json(stamp_path, {"bake": key, "tune": None})
    return read_bundle(out / "bundle"), why


def _tune_if_stale(out: Path, bundle, progress: bool, executor, views_tolerance_db: float | None, tune_key: str):
    """OUT/bundle with the render options measured for it (photoimpostor.tune), unless measured on it
    already with these settings, and what was measured."""
    from impostor.bundle import TUNED, read_bundle

    from .tune import tune

    stamp_path = out / "bundle" / RUN_STAMP
    stamp = read_json(stamp_path)
    if stamp.get("tune") == tune_key and bundle.tuned:  # read_bundle keeps a TUNED file only for this manifest
        return bundle, {"reused": True, **{k: v for k, v in read_json(out / "bundle" / TUNED).items()
                                           if k != "manifest_sha256"}}
    tuning = tune(out, bundle, progress, executor, views_tolerance_db)
    write_json(stamp_path, {**stamp, "tune": tune_key})
    return read_bundle(out / "bundle"), tuning


def run(source, out, options: RunOptions | None = None, progress: bool = True, executor=None) -> dict:
    """Reconstruct `source` into `out`, bake, render held-out views, write out/report/ (also for a
    capture that cannot become an impostor: CaptureFailure). The per-view depth and the leave-one-out
    folds run on `executor` (capture.runtime.executor; in process by default)."""
    options = options or RunOptions()
    source, out = Path(source), Path(out)
    t0 = time.perf_counter()
    with folder_lock(out, f"photoimpostor run {source}"):
        try:
            return _run(source, out, options, progress, executor, t0)
        except CaptureFailure as failure:  # said in OUT/report/ too, with what was finished
            failure.report = write_failure_report(out / "report", source, failure, time.perf_counter() - t0)
            raise


def _run(source: Path, out: Path, options: RunOptions, progress: bool, executor, t0: float) -> dict:
    from impostor.bake import bake
    from impostor.texmesh import ATLAS_CACHE, prefetch_atlas, prefetched
    from reconstruct.pipeline import ReconstructOptions, reconstruct

    if (source / "gt" / "mesh.ply").is_file():
        synthetic_truth(source)  # its held-out views need the scene re-rendered: refused now, not after the work
    with_texmesh = "texmesh" in options.methods
    prefetch = []

    def after_stage(name: str, ran: bool) -> None:  # the texmesh's UV atlas made beside fusion and the proxies
        if name == "reference" and ran and with_texmesh:
            prefetch.append(prefetch_atlas(out, out / ATLAS_CACHE))

    try:
        recon = reconstruct(source, out, options.reconstruct or ReconstructOptions(), progress, executor, after_stage)
        t_bake = time.perf_counter()
        # the bake reads its atlas, or makes it where the process failed
        atlas = prefetched(prefetch[0], out / ATLAS_CACHE) if prefetch else {"skipped": "no new surface, or no texmesh"}
        atlas["waited_s"] = round(time.perf_counter() - t_bake, 3)
        tune_key = (digest.of({"views_tolerance_db": options.views_tolerance_db,
                               "code": digest.code_version("photoimpostor.tune", "photoimpostor.heldout")})
                    if options.tune else None)
        try:
            bundle, baked = _bake_if_stale(out, progress, with_texmesh, tune_key)
        except CaptureFailure:
            raise
        except CaptureError as e:
            raise CaptureFailure("bake", str(e), next_steps=["add photos that see the object from every side you "
                                                             "want to show"]) from e
    finally:
        for process in prefetch:  # stopped with the run
            if process.poll() is None:
                process.kill()
                process.wait()
    bake_s = time.perf_counter() - t_bake
    t_tune = time.perf_counter()
    if options.tune:
        bundle, tuning = _tune_if_stale(out, bundle, progress, executor, options.views_tolerance_db, tune_key)
    else:
        tuning = {"skipped": "not asked for (--no-tune)"}
    tune_s = time.perf_counter() - t_tune
    t_held = time.perf_counter()
    synthetic = (source / "gt" / "mesh.ply").is_file()
    rows = render_rows(bundle, options.methods)
    sections = []
    if synthetic:
        references = [v.name for v in bundle.views]  # held-out cameras midway between these
        cases = synthetic_cases(source, out, out / "held_out", options.held_out, references)
        results, images = score(bundle, cases, rows)
        sections.append(("reconstruction", results, images, cases))
        others = tuple(v.name for v in read_capture(source) if v.name not in set(references))  # same references
        truth_bundle = bake(source, out / "held_out" / "bundle_from_gt_depth", exclude=others, progress=False)
        truth_cases = synthetic_cases(source, None, out / "held_out", options.held_out, references)  # its frame
        exact = [m for m in options.methods if m != "texmesh"]  # the textured mesh is judged on the reconstruction
        gt_results, gt_images = score(truth_bundle, truth_cases, render_rows(truth_bundle, exact))
        sections.append(("exact depth (the synthetic capture's own)", gt_results, gt_images, truth_cases))
    elif options.folds > 0:
        try:
            cases, results, images = leave_one_out_cases(out, options.folds, rows, progress, executor=executor,
                                                         views=[v.name for v in bundle.views])
        except TooFewViews as e:
            registered, photos = recon.get("registered") or 0, recon.get("images") or 0
            if len(bundle.views) >= 3 and registered * 2 >= photos:
                raise  # the folds asked for do not fit a capture that did register: an option error
            # an impostor of a few of the photos is no impostor of the capture
            raise CaptureFailure("held-out", f"{e} ({registered} of {photos} photos registered)",
                                 recon.get("unregistered"), ["registered_few", "overlap", "calibration"]) from e
        sections.append(("leave-one-out", results, images, cases))
    if sections:
        write_cases(sections[0][3], out / "held_out" / "in_bundle_frame")  # `photoimpostor view OUT` steps through these
    held_s = time.perf_counter() - t_held
    summary = {"source": str(source.resolve()), "synthetic": synthetic, "registered": recon.get("registered"),
               "images": recon.get("images"), "unregistered": recon.get("unregistered"),
               "bundle": {"views": len(bundle.views), "proxies": [p.faces for p in bundle.proxies],
                          "reused": baked == "up to date", "why": baked, "exposure_gains": bundle.provenance.get("exposure_gains"),
                          "left_out_for_image_size": bundle.provenance.get("left_out_for_image_size", []),
                          "texmesh": {k: v for k, v in (bundle.texmesh_entry() or {}).items() if k != "photos"},
                          "timings_s": bundle.provenance.get("timings_s", {}) if baked != "up to date" else {}},
               "stages_s": {k: v.get("wall_s") for k, v in recon["stages"].items()},
               "bake_s": round(bake_s, 3), "atlas_prefetch": atlas, "tune_s": round(tune_s, 3), "tuning": tuning,
               "held_out_s": round(held_s, 3),
               "wall_s": round(time.perf_counter() - t0, 3),
               "held_out": {name: results for name, results, _, _ in sections}}
    summary["time"] = where_the_time_goes(summary, recon)
    write_report(out / "report", summary, recon, sections)
    return summary


def write_failure_report(folder: Path, source: Path, failure: CaptureFailure, wall_s: float) -> Path:
    """OUT/report/ for a capture that did not become an impostor: the stage that stopped and why, each
    photo concerned, what to try, and what was finished (from OUT/report.json). Returns report.md."""
    import shutil

    recon_path = folder.parent / "report.json"
    recon = read_json(recon_path) if recon_path.is_file() else {}
    shutil.rmtree(folder, ignore_errors=True)  # a report of an earlier, successful run no longer holds
    folder.mkdir(parents=True)
    summary = {"source": str(source.resolve()), "failure": failure.to_dict(), "registered": recon.get("registered"),
               "images": recon.get("images"), "unregistered": recon.get("unregistered"),
               "wall_s": round(wall_s, 3)}
    write_json(folder / "report.json", {**summary, "reconstruct": recon})
    lines = [f"# photoimpostor run: {source.name}: no impostor", "",
             f"- source: `{summary['source']}`",
             f"- stopped at the **{failure.stage}** stage: {failure.reason}"]
    lines += _calibration_line(recon)
    if summary["registered"] is not None:
        lines.append(f"- registered: {summary['registered']}/{summary['images']} photos")
    done = [f"{name} {entry.get('wall_s', 0):.1f} s" for name, entry in recon.get("stages", {}).items()
            if entry.get("status") == "done"]
    lines.append(f"- finished (kept; a re-run resumes after them): {', '.join(done) or 'nothing'}")
    if failure.photos:
        lines += ["", "## The photos", ""] + [f"- {name}: {why}" for name, why in sorted(failure.photos.items())]
    if failure.next_steps:
        lines += ["", "## What to try", ""] + [f"{i}. {step}" for i, step in enumerate(failure.next_steps, start=1)]
    write_text(folder / "report.md", "\n".join(lines) + "\n")
    return folder / "report.md"


def _calibration_line(recon: dict) -> list[str]:
    """The report's line on a calibration brought in (`--calibration`), if one was."""
    from capture.calibration import summarize

    return [f"- calibration: {summarize(recon['calibration'])}"] if recon.get("calibration") else []


def where_the_time_goes(summary: dict, recon: dict) -> list[dict]:
    """This run's seconds per step, with what took them inside the slow ones: {"step", "seconds",
    "inside": {part: seconds}}, in run order (a stage found up to date: 0 s)."""
    def rounded(parts):
        return {k: round(v, 3) for k, v in parts.items() if v}

    rows = []
    for name, entry in recon["stages"].items():
        stats, inside = entry.get("statistics") or {}, {}
        if name == "depth":
            swept = [v["seconds"] for v in stats.get("views", {}).values() if "seconds" in v]
            inside = {f"sweep ({len(swept)} views)": sum(swept)} if swept else {}
        elif name == "reference":
            for i, snap in enumerate(stats.get("snaps", [])):
                inside.update({f"pass {i + 1} sweep": snap.get("sweep_s", 0), f"pass {i + 1} snap": snap.get("snap_s", 0)})
        rows.append({"step": name, "seconds": 0.0 if entry.get("skipped") else entry.get("wall_s") or 0.0,
                     "inside": rounded(inside) if not entry.get("skipped") else {}})
    baked = summary["bundle"].get("timings_s") or {}
    rows.append({"step": "bake", "seconds": summary["bake_s"],
                 "inside": rounded({"texmesh atlas, waited for": summary.get("atlas_prefetch", {}).get("waited_s", 0),
                                    **{k: v for k, v in baked.items() if k != "total"}})})
    tuned = (summary.get("tuning") or {}).get("seconds", {})
    inside = {f"{what}: {k}": v for what, parts in tuned.items() for k, v in parts.items()}
    rows.append({"step": "tuning", "seconds": summary["tune_s"], "inside": rounded(inside)})
    folds = (summary.get("held_out") or {}).get("leave-one-out")
    rows.append({"step": "held-out renders", "seconds": summary["held_out_s"],
                 "inside": rounded({f"{len(folds[0]['per_view'])} folds: {k}": v for k, v in fold_seconds(folds).items()})
                 if folds else {}})
    return rows


def _time_table(rows: list[dict], wall_s: float) -> list[str]:
    """report.md's table of where_the_time_goes: each step's seconds and share, and its three largest parts."""
    lines = ["", f"## Where the time goes ({wall_s:.1f} s this run)", "",
             "| step | seconds | share | the most inside it |", "|---|---|---|---|"]
    for r in rows:
        most = sorted(r["inside"].items(), key=lambda kv: -kv[1])[:3]
        lines.append(f"| {r['step']} | {r['seconds']:.1f} | {100 * r['seconds'] / max(wall_s, 1e-9):.0f} % | "
                     + (", ".join(f"{k} {v:.1f} s" for k, v in most) or "-") + " |")
    return lines


def _tuning_table(tuning: dict) -> list[str]:
    """report.md's table of what tuning measured (photoimpostor.tune): a row per method and setting,
    the kept ones marked."""
    rows = ["", f"## Render options tuned ({len(tuning['folds'])} folds)", "",
            "| method | setting | proxy | union PSNR | interior PSNR | IoU | ms/frame | kept |", "|---|---|---|---|---|---|---|---|"]
    for m in tuning["measured"]:
        setting = {k: v for k, v in m["setting"].items() if k != "proxy_faces"}
        kept = tuning["render_options"].get(m["method"]) == m["setting"]
        chosen = " (drawn by default)" if kept and tuning.get("method") == m["method"] else ""
        rows.append(f"| {m['method']} | {', '.join(f'{k} {v}' for k, v in setting.items()) or '-'} "
                    f"| {m['setting'].get('proxy_faces', '-')} | {m['psnr_union']:.2f} dB | {m['psnr_interior']:.2f} dB "
                    f"| {m['iou']:.3f} | {m.get('ms_per_frame', float('nan')):.0f} | {'yes' + chosen if kept else ''} |")
    return rows


def _sheet(cases: list[Case], images: dict, rows: list[tuple[str, int]], width: int = 240) -> np.ndarray:
    """Rows: the truth, then each (method, proxy faces); columns: the cases, scaled to `width`."""
    import cv2

    def fit(img):
        h, w = img.shape[:2]
        return cv2.resize(img, (width, int(round(h * width / w))), interpolation=cv2.INTER_AREA)

    strips = [np.hstack([fit((np.clip(c.image, 0, 1) * 255 + 0.5).astype(np.uint8)) for c in cases])]
    for method, faces in rows:
        strips.append(np.hstack([fit(images[(method, faces, c.name)]) for c in cases]))
    return np.vstack(strips)


def write_report(folder: Path, summary: dict, recon: dict, sections) -> None:
    """report.json (everything), report.md (the tables), comparison sheets and a PSNR plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / "report.json", {**summary, "reconstruct": recon})
    lines = [f"# photoimpostor run: {Path(summary['source']).name}", "",
             f"- source: `{summary['source']}`",
             f"- registered: {summary['registered']}/{summary['images']} images"]
    lines[-1:-1] = _calibration_line(recon)
    for name, why in (summary.get("unregistered") or {}).items():
        lines.append(f"  - not registered: {name} ({why})")
    depth = recon["stages"].get("depth", {}).get("statistics", {})
    planes = [v["planes"] for v in depth.get("views", {}).values() if "planes" in v]
    if planes:
        most = depth["options"]["planes"]
        fewer = sorted(p for p in planes if p < most)
        swept = f"every one with {most} planes"
        if fewer:
            counts = f"{fewer[0]}" if fewer[0] == fewer[-1] else f"{fewer[0]}-{fewer[-1]}"
            swept = (f"{len(fewer)} with fewer than {most} planes ({counts}), their sparse points' depth range "
                     f"spanning under {2 * most * depth['options']['plane_pixels']:g} px along the epipolar lines")
        lines.append(f"- depth: {len(planes)} views swept; {swept} (`--all-planes` sweeps every view with `--planes`)")
    closure = recon["stages"].get("closure", {}).get("statistics", {})
    lines.append(f"- masks: {closure.get('masks')}; closed surface {closure.get('triangles')} triangles, "
                 f"watertight {closure.get('watertight')}")
    for i, snap in enumerate(recon["stages"].get("reference", {}).get("statistics", {}).get("snaps", [])):
        lines.append(f"- surface snapped onto the reference depth (pass {i + 1}): median offset "
                     f"{snap['median_offset']:.4g}, max {snap['max_offset']:.4g}, vertices seen {snap['vertices_seen']:.3f}")
    proxy = recon["stages"].get("proxy", {}).get("statistics", {})
    for name, level in proxy.get("levels", {}).items():
        lines.append(f"- proxy {name}: {level['triangles']} triangles, watertight {level['watertight']}, "
                     f"Chamfer to the snapped surface {100 * level['chamfer']:.3f} % of its diagonal")
    for name, reasons in proxy.get("rejected", {}).items():
        lines.append(f"- proxy {name} rejected: {'; '.join(reasons)}")
    if summary["bundle"]["left_out_for_image_size"]:
        lines.append("- not reference views (another image size than the others): "
                     + ", ".join(summary["bundle"]["left_out_for_image_size"]))
    texmesh = summary["bundle"].get("texmesh")
    if texmesh:
        lines.append(f"- textured mesh (the `texmesh` baseline): {texmesh['faces']} faces, {texmesh['texture_size']}² "
                     f"texture ({texmesh['mode']}), {texmesh['bytes'] / 1e6:.1f} MB as OBJ + PNG, "
                     f"{texmesh['seconds']:.0f} s to make")
    gains = summary["bundle"].get("exposure_gains")
    if gains:
        g = np.array(list(gains.values()))
        lines.append(f"- exposure gains (per view, per channel): {g.min():.3f} .. {g.max():.3f}")
    from .tune import METHOD_TOLERANCE_DB

    tuning = summary.get("tuning") or {}
    tuning_table = []
    if "skipped" in tuning:
        lines.append(f"- render options: the defaults (not tuned: {tuning['skipped']})")
    elif tuning:
        lines.append(f"- render options tuned by leave-one-out of {', '.join(tuning['folds'])} (photoimpostor.tune"
                     + (", measured by an earlier run on this bundle" if tuning.get("reused") else "")
                     + "): the table below")
        tuning_table = _tuning_table(tuning)
        views = tuning.get("reference_views")
        if views:
            tried = "; ".join(f"{r['views']} views {r['method']} {r['union_change_db']:+.2f} dB"
                              for r in views["measured"]) or "none (too few views to try fewer)"
            lines.append(f"- reference views kept: {views['kept']} of {views['offered']}, the fewest whose union PSNR "
                         f"in those folds is within {views['tolerance_db']} dB of all views for every renderer "
                         f"(tried: {tried}; `photoimpostor run --views-tolerance DB` sets the target, "
                         f"`--all-views` keeps every one)")
        if tuning.get("method"):
            lines.append(f"- renderer chosen for this bundle (render, view and turntable draw with it unless told "
                         f"otherwise): {tuning['method']}, the fastest within {METHOD_TOLERANCE_DB} dB of the best "
                         f"union PSNR in those folds")
    lines.append("- stages: " + ", ".join(f"{name} {entry.get('why', 'up to date')}" for name, entry in
                                          recon["stages"].items())
                 + f", bake {summary['bundle']['why']}")
    lines += tuning_table
    lines += _time_table(summary["time"], summary["wall_s"])
    fig, ax = plt.subplots(figsize=(7, 4))
    order = list(dict.fromkeys(r["method"] for _, results, _, _ in sections for r in results))
    for index, (name, results, images, cases) in enumerate(sections):
        lines += ["", f"## Held-out views: {name} ({len(cases)} views)", "",
                  "| method | proxy | interior PSNR | union PSNR | interior SSIM | IoU | ms/frame |",
                  "|---|---|---|---|---|---|---|"]
        for r in results:
            lines.append(f"| {r['method']} | {proxy_label(r)} | {r['psnr_interior']:.2f} dB | {r['psnr_union']:.2f} dB "
                         f"| {r['ssim_interior']:.3f} | {r['iou']:.3f} | {r['ms_per_frame']:.0f} |")
        if results and "ceiling_psnr_interior" in results[0]:
            lines += ["", f"Selection ceiling: {results[0]['ceiling_psnr_interior']:.2f} dB interior, what the best "
                      "reference colour per pixel (chosen by looking at the photo) reaches through the photo's own "
                      "reference depth (photoimpostor.heldout.selection_ceiling): the part of the gap that geometry "
                      "and lighting between photos cost."]
        sheet = f"comparison_{index}.png"
        write_image(folder / sheet, _sheet(cases, images, [(r["method"], r["proxy_faces"]) for r in results]))
        lines += ["", f"![{name}: the truth (top row), then " + ", ".join(r["method"] for r in results)
                  + f"]({sheet})"]
        x = np.array([order.index(r["method"]) for r in results]) + 0.4 * index
        ax.bar(x, [r["psnr_interior"] for r in results], width=0.4, label=name)
        ax.set_xticks(np.arange(len(order)) + 0.2 * (len(sections) - 1))
        ax.set_xticklabels(order)
    if sections:
        ax.set_ylabel("interior PSNR, dB")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3, axis="y")
        fig.tight_layout()
        fig.savefig(folder / "held_out_psnr.png", dpi=110)
        lines += ["", "![interior PSNR per method](held_out_psnr.png)"]
    plt.close(fig)
    write_text(folder / "report.md", "\n".join(lines) + "\n")
