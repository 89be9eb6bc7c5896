"""Undistortion stage: the registered images resampled to the pinhole camera with the same size and K
(what every stage downstream of reconstruct expects), and the model rewritten with those cameras
and undistorted keypoints, so tracks stay valid."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from capture import Camera, CaptureError, artifact_path
from capture.colmap import camera_from_pycolmap
from capture.files import contained, read_image, write_bytes, write_image

from .sfm import write_reconstruction


def undistortion_maps(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps (H, W) float32: for each pixel of the pinhole image, where to sample the
    distorted one (OpenCV's pixel centres are integers, COLMAP's are at +0.5)."""
    pinhole = camera.to_pinhole()
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64) + 0.5
    rays = pinhole.pixel_rays(np.stack([u, v], -1))
    uv, _ = camera.project(rays)
    return (uv[..., 0] - 0.5).astype(np.float32), (uv[..., 1] - 0.5).astype(np.float32)


def dense_camera(camera: Camera, max_size: int | None) -> Camera:
    """The pinhole camera of the undistorted image, its longest side capped at `max_size` pixels."""
    pinhole = camera.to_pinhole()
    longest = max(camera.width, camera.height)
    return pinhole.scaled(max_size / longest) if max_size and longest > max_size else pinhole


def undistort(images_dir, sfm_model_dir, work, progress: bool = True, max_size: int | None = None) -> dict:
    """Write work/images/<name> (undistorted, longest side at most `max_size`: dense stereo and the
    reference views need less than SfM) and work/sparse/ (those pinhole cameras) for every registered
    image of the model in `sfm_model_dir`; keypoints are moved with the pixels, so tracks stay valid."""
    import pycolmap

    images_dir, work = Path(images_dir), Path(work)
    model = pycolmap.Reconstruction(sfm_model_dir)
    cameras = {cid: camera_from_pycolmap(c) for cid, c in model.cameras.items()}
    targets = {cid: dense_camera(c, max_size) for cid, c in cameras.items()}
    maps = {cid: undistortion_maps(c) for cid, c in cameras.items() if not c.is_pinhole}
    resampled = 0
    for image in tqdm(sorted(model.images.values(), key=lambda im: im.name), desc="undistort", unit="image",
                      disable=not progress):
        if not image.has_pose:
            continue
        src, dst = contained(images_dir, image.name, "image name"), artifact_path(work, "image", image.name)
        camera, target = cameras[image.camera_id], targets[image.camera_id]
        if camera.is_pinhole and target.size == camera.size:
            write_bytes(dst, src.read_bytes())
            continue
        pixels = read_image(src)
        if image.camera_id in maps:
            map_x, map_y = maps[image.camera_id]
            pixels = cv2.remap(pixels, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT)
        if target.size != camera.size:
            pixels = cv2.resize(pixels, target.size, interpolation=cv2.INTER_AREA)
        write_image(dst, pixels)
        resampled += 1
        points = image.points2D  # a view into the model: items are copied out and written back
        keypoints = np.array([p.xy for p in points], np.float64).reshape(-1, 2)
        if len(keypoints):
            (fx, fy), (cx, cy) = camera.focal, camera.principal_point
            xy = camera.undistort(np.stack([(keypoints[:, 0] - cx) / fx, (keypoints[:, 1] - cy) / fy], -1))
            (tfx, tfy), (tcx, tcy) = target.focal, target.principal_point
            moved = np.stack([tfx * xy[:, 0] + tcx, tfy * xy[:, 1] + tcy], -1)
            for i, xy_new in enumerate(moved):
                point = points[i]
                point.xy = xy_new
                points[i] = point
    for cid, target in targets.items():
        model.cameras[cid].model = target.model
        model.cameras[cid].width, model.cameras[cid].height = target.width, target.height
        model.cameras[cid].params = list(target.params)
    if model.num_reg_images() == 0:
        raise CaptureError(f"{sfm_model_dir}: the model has no registered images to undistort")
    write_reconstruction(model, work / "sparse")
    return {"images": model.num_reg_images(), "resampled": resampled,
            "cameras": {int(cid): {"model": cameras[cid].model, "size": list(targets[cid].size)} for cid in cameras}}
