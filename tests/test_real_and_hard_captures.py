"""Closed proxies and estimated masks where the capture makes them hard: a textured background
behind a synthetic object (masks estimated, judged against the exact ones), and real photographs
(Middlebury templeSparseRing on its black backdrop)."""
import json

import numpy as np
import pytest

from capture.mesh import read_mesh
from reconstruct.closure import manifold_check
from reconstruct.evaluate import evaluate_reconstruction
from reconstruct.pipeline import ReconstructOptions, reconstruct
from sample_synthetic.synth import SynthSettings, synthesize

pytestmark = pytest.mark.slow  # end-to-end work: outside the fast tier (-m "not slow")


def _assert_every_level_closed(work):
    levels = json.loads((work / "report.json").read_text())["stages"]["proxy"]["statistics"]["levels"]
    assert levels
    for name in levels:
        check = manifold_check(read_mesh(work / "proxy" / name), self_intersection=True)
        assert check["watertight"] and not check["self_intersecting"], (name, check)
    return levels


@pytest.mark.xfail(strict=True, reason="known gap (issue 8): with a textured room behind the object the estimated "
                   "masks reach IoU 0.17 (192x144; 160x120 and 128 closure voxels here) - carving by depth alone does not cut the room out of the "
                   "object region; strict, so a fix shows up as XPASS")
def test_room_background_masks_are_estimated_and_proxies_closed(tmp_path):
    capture = tmp_path / "room"
    synthesize(capture, SynthSettings(scene="torus", layout="octa:1", size=(160, 120), background="room"),
               progress=False)
    work = tmp_path / "work"
    options = ReconstructOptions(proxy_faces=(400, 1600), masks="estimate")
    options.closure.voxels = 128  # the object region is the whole room here: its surface is 1.2M triangles at 200
    report = reconstruct(capture, work, options, progress=False)
    assert report["stages"]["closure"]["statistics"]["masks"] == "estimate"
    _assert_every_level_closed(work)
    masks = evaluate_reconstruction(work, capture)["masks"]
    print(f"room background, estimated masks against GT: IoU min {masks['iou_min']:.3f}, mean {masks['iou_mean']:.3f}")
    assert masks["iou_min"] > 0.9


def test_temple_photographs_give_closed_proxies_and_masks(shared_data, tmp_path):
    temple = shared_data / "middlebury" / "templeSparseRing"
    work = tmp_path / "temple"
    report = reconstruct(temple, work, ReconstructOptions(depth_views=6, proxy_faces=(500, 2000), dense_max_size=480),
                       progress=False)
    assert report["registered"] == 16
    closure = report["stages"]["closure"]["statistics"]
    assert closure["masks"] == "estimate" and closure["backdrop_views"] == 6  # the black sheet is found
    # and the dark cloth the temple stands on, carved away (it was closed with the temple, and its
    # inflated, noisy surface decimated into self-intersections)
    assert closure["support_plane"]["found"]
    _assert_every_level_closed(work)
    from capture import read_capture

    object_fraction = np.mean([v.mask.mean() for v in read_capture(work)])
    assert 0.05 < object_fraction < 0.5  # the temple, not the frame: it fills about a sixth of each photo
