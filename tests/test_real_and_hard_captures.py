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


def test_room_background_masks_are_estimated_and_proxies_closed(tmp_path):
    capture = tmp_path / "room"
    # 320x240: at 160x120 MVS finds too little of the object for its empty pixels to tell (the closure
    # falls back to a majority of them, IoU 0.76 min)
    synthesize(capture, SynthSettings(scene="torus", layout="octa:1", size=(320, 240), background="room"),
               progress=False)
    work = tmp_path / "work"
    options = ReconstructOptions(proxy_faces=(400, 1600), masks="estimate")
    report = reconstruct(capture, work, options, progress=False)
    closure = report["stages"]["closure"]["statistics"]
    assert closure["masks"] == "estimate" and closure["carving"]["empty_share"] == 0.3
    _assert_every_level_closed(work)
    masks = evaluate_reconstruction(work, capture)["masks"]
    print(f"room background, estimated masks against GT: IoU min {masks['iou_min']:.3f}, mean {masks['iou_mean']:.3f}")
    # the target; 0.72 min when the torus's hole, seen through by 4 of the 12 views that see
    # into it, stayed closed by a majority rule, 0.90 before the silhouettes were snapped to the image
    assert masks["iou_min"] >= 0.95


def test_temple_photographs_give_closed_proxies_and_masks(temple_work):
    work, report = temple_work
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
