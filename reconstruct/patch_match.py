"""COLMAP's PatchMatch stereo (pycolmap.patch_match_stereo, CUDA only): the baseline our plane sweep
(reconstruct.mvs) is measured against where CUDA exists (`photoimpostor bench reconstruct`).

It reads a WORK folder as the depth stage does (images/ undistorted, sparse/ the pinhole model) and
writes its depth where dense_depth writes its filtered depth (mvs.filtered_depth_path), so that the
two are judged by the same code (reconstruct.evaluate.depth_errors(stereo_only=True)).
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from capture import CaptureError
from capture.files import contained, write_npy

from .mvs import filtered_depth_path
from .sfm import quiet_colmap

WORKSPACE = "colmap_mvs"  # COLMAP's dense workspace, under WORK


def prepare_workspace(work) -> Path:
    """COLMAP's dense workspace for `work`, made afresh in work/colmap_mvs: the pictures, the model
    (binary) and stereo/patch-match.cfg, where every registered image is a problem whose sources COLMAP
    picks from the sparse points. Our pictures are already pinhole, so COLMAP's undistorter copies
    them."""
    import pycolmap

    quiet_colmap()
    work = Path(work)
    workspace = work / WORKSPACE
    shutil.rmtree(workspace, ignore_errors=True)
    pycolmap.undistort_images(workspace, work / "sparse", work / "images")
    return workspace


def patch_match_depth(work, names: list[str], options=None) -> dict:
    """COLMAP's depth of `names` (registered images of work/sparse) at `options`
    (pycolmap.PatchMatchOptions; COLMAP's defaults, geometric consistency on), written to
    mvs.filtered_depth_path(work, name), 0 where COLMAP has none. PatchMatch runs on every registered
    image (their depth checks each other's), so the time is given per image of the workspace."""
    import pycolmap

    if not pycolmap.has_cuda:
        raise CaptureError("COLMAP PatchMatch needs CUDA, and this pycolmap was built without it "
                           "(pycolmap.has_cuda is False)")
    options = options or pycolmap.PatchMatchOptions()
    workspace = prepare_workspace(work)
    images = pycolmap.Reconstruction(workspace / "sparse").images
    t = time.perf_counter()
    pycolmap.patch_match_stereo(workspace, options=options)
    seconds = time.perf_counter() - t
    kind = "geometric" if options.geom_consistency else "photometric"
    sizes = {image.name: (image.camera.height, image.camera.width) for image in images.values()}
    for name in names:
        path = contained(workspace / "stereo" / "depth_maps", f"{name}.{kind}.bin", "image name")
        if name not in sizes or not path.is_file():
            raise CaptureError(f"{path}: COLMAP PatchMatch wrote no depth for {name}")
        depth_map = pycolmap.DepthMap()
        depth_map.read(path)
        depth = depth_map.to_array()
        if depth.shape != sizes[name]:  # options.max_image_size shrinks COLMAP's maps, not ours
            raise CaptureError(f"{path}: depth {depth.shape[1]}x{depth.shape[0]}, the image is "
                               f"{sizes[name][1]}x{sizes[name][0]} (leave PatchMatchOptions.max_image_size at -1)")
        write_npy(filtered_depth_path(work, name), np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32))
    return {"seconds": seconds, "images": len(images), "seconds_per_image": seconds / max(len(images), 1),
            "depth": kind, "options": options.todict()}
