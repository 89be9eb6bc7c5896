"""The viewer: its camera and paths, its frames without a window, turntables, and the real window
under Xvfb driven by script (and its interactive loop by tests/interactive_driver.py), checked against
the headless renderer."""
import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from capture import CaptureError, Pose
from impostor.bake import bake
from impostor.render import render
from sample_synthetic.render import Shading
from sample_synthetic.synth import SynthSettings, synthesize
from viewer import frames as F
from viewer.camera import CameraPath, Keyframe, Orbit, orbit_path, world_up
from viewer.scene import folder_kind, load_scene
from viewer.turntable import render_turntable
from viewer.window import rendered_as_saved

pytestmark = pytest.mark.slow  # end-to-end work: outside the fast tier (-m "not slow")

SIZE = (160, 120)


@pytest.fixture(scope="module")
def unlit(tmp_path_factory):
    """A relightable bundle (albedo, normals) of the torus and the capture it came from."""
    root = tmp_path_factory.mktemp("viewer")
    synthesize(root / "capture", SynthSettings(scene="torus", layout="octa:1", size=(96, 96), shading=Shading(lit=False)),
               progress=False)
    bake(root / "capture", root / "bundle", (300, 1200), progress=False)
    return root


@pytest.fixture(scope="module")
def scene(unlit):
    return load_scene(unlit / "bundle")


def test_orbit_looks_at_its_target_from_where_it_says():
    orbit = Orbit.around([1.0, 2.0, 3.0], 0.5, [0, 0, 1], F.view_camera(SIZE))
    pose = orbit.pose
    assert np.allclose(pose.center, orbit.target + orbit.distance * orbit.direction)
    assert np.allclose(pose.axis, -orbit.direction)
    back = orbit.looking_from([0.3, -0.4, 0.5])
    assert np.allclose(back.direction, np.array([0.3, -0.4, 0.5]) / np.linalg.norm([0.3, -0.4, 0.5]))
    top = orbit.rotated(0, 10.0)  # pitch is clamped short of the pole, where look_at would flip
    assert np.degrees(top.pitch) <= 89.0 + 1e-9 and np.isfinite(top.pose.R).all()


def test_world_up_follows_the_cameras_not_the_axes():
    tilt = Pose.look_at([0, 0, 0], [1, 0, 0], up=[0, 1, 1]).R  # a capture whose up is (0, 1, 1)
    poses = [Pose(tilt, np.zeros(3))]
    assert np.allclose(world_up(poses), np.array([0, 1, 1]) / np.sqrt(2), atol=1e-9)


def test_camera_paths_pass_through_their_keys_at_constant_speed(tmp_path):
    orbit = Orbit.around([0, 0, 0], 1.0, [0, 0, 1], F.view_camera(SIZE))
    keys = [replace(orbit, yaw=a, distance=d).pose for a, d in ((0, 3), (0.3, 3), (1.5, 4), (2.0, 3))]
    path = CameraPath(tuple(Keyframe.of(p) for p in keys))
    assert np.allclose(path.pose(0).center, keys[0].center) and np.allclose(path.pose(1).center, keys[-1].center)
    centers = np.array([p.center for p in path.poses(200)])
    steps = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    assert steps.max() < 1.5 * steps.mean()  # keys unevenly spaced, motion even
    again = CameraPath.read(path.write(tmp_path / "path.json"))
    assert np.allclose(again.pose(0.37).R, path.pose(0.37).R) and np.allclose(again.pose(0.37).t, path.pose(0.37).t)
    loop = orbit_path(orbit, keys=6)
    first, last = loop.poses(24)[0], loop.pose(1.0)
    assert np.allclose(first.center, last.center)  # a closed path comes back


@pytest.mark.parametrize("text, message", [
    ("not json", "cannot read a camera path"),
    ('{"format": "something else"}', "not a camera path"),
    ('{"format": "photoimpostor camera path", "keyframes": [{"center": [0, 0, 1]}]}', "keyframe 0: needs"),
    ('{"format": "photoimpostor camera path", "keyframes": [{"center": [0, 0, 1], "quaternion_wxyz": [1, 0, 0, 0]}]}',
     "at least 2 keyframes"),
])
def test_bad_camera_paths_fail_naming_the_file(tmp_path, text, message):
    (tmp_path / "p.json").write_text(text)
    with pytest.raises(CaptureError, match=message) as e:
        CameraPath.read(tmp_path / "p.json")
    assert "p.json" in str(e.value)


def test_folders_are_told_apart_and_unknown_ones_refused(unlit, tmp_path):
    assert folder_kind(unlit / "bundle") == "bundle" and folder_kind(unlit / "capture") == "capture"
    with pytest.raises(CaptureError, match="not a bundle"):
        folder_kind(tmp_path)
    with pytest.raises(CaptureError, match="folder not found"):
        folder_kind(tmp_path / "missing")


def test_a_folder_is_baked_in_memory_and_the_views_it_left_out_are_held_out(unlit, torus_work, tmp_path):
    """A synthetic capture bakes every view (each has depth): none held out. A WORK folder bakes its
    depth views: the others are held out, each with its own photograph, camera and pose."""
    from capture import read_capture

    captured = load_scene(unlit / "capture", progress=False)
    assert captured.kind == "capture" and len(captured.bundle.views) == 18 and captured.held_out == []
    work = tmp_path / "work"
    shutil.copytree(torus_work[1], work)
    left_out = ["view_003.png", "view_011.png"]
    for name in left_out:  # as `reconstruct --depth-views 16` leaves them
        (work / "depth" / name.replace(".png", ".npy")).unlink()
    scene = load_scene(work, progress=False)
    assert scene.kind == "work" and len(scene.bundle.views) == 16
    assert sorted(shot.name for shot in scene.held_out) == left_out
    views = read_capture(work)
    for shot in scene.held_out:
        view = views[shot.name]
        np.testing.assert_array_equal(shot.image, view.image[..., :3] / 255.0)
        assert np.array_equal(shot.camera.K, view.camera.K) and np.array_equal(shot.pose.R, view.pose.R)


def test_a_frame_without_overlays_is_the_renderers_image(scene):
    state = replace(F.initial_state(scene, SIZE), overlay=False)
    frame = F.draw(scene, state, SIZE)
    camera, pose, _ = F.camera_and_pose(scene, state, SIZE)
    r = render(scene.bundle, camera, pose, "perpixel", frame.options)
    assert np.array_equal(frame.image, (np.clip(r.color, 0, 1) * 255 + 0.5).astype(np.uint8))
    assert r.mask.mean() > 0.1  # the object fills the default view


def test_while_moving_a_frame_dearer_than_the_budget_is_drawn_smaller_or_cheaper(scene):
    s = replace(F.initial_state(scene, SIZE, "refine"), overlay=False)
    camera = F.view_camera(SIZE)
    assert F.preview(s, camera) == ("refine", 1.0)  # no frame drawn yet: no cost known
    F.draw(scene, s, SIZE)
    cost = s.frame_cost[("refine", 1.0)]
    assert F.preview(s, camera, cost * 1.01) == ("refine", 1.0) and F.preview(s, camera, 0) == ("refine", 1.0)
    method, scale = F.preview(s, camera, cost / 8)  # perpixel not drawn yet: bounded by refine's cost
    assert method == "perpixel" and scale == 1 / 3
    assert F.preview(s, camera, 1e-9) == ("perpixel", F.PREVIEW_SCALES[-1])
    # a scale drawn is judged by its own last cost, one not drawn by the cost per pixel of the nearest drawn
    s.frame_cost.update({("refine", 1.0): 100.0, ("perpixel", 1.0): 40.0, ("perpixel", 1 / 2): 25.0})
    assert F.preview(s, camera, 30.0) == ("perpixel", 1 / 2)      # 25 ms: fits, though 40 / 4 would say 10
    s.frame_cost[("perpixel", 1 / 2)] = 35.0
    assert F.preview(s, camera, 30.0) == ("perpixel", 1 / 3)      # 35 * 4 / 9 = 15.6 ms estimated
    s.frame_cost.clear()
    s.frame_cost.update({("refine", 1.0): 100.0, ("perpixel", 1 / 4): 8.0})
    assert F.preview(s, camera, 20.0) == ("perpixel", 1 / 3)      # 8 * 16 / 9 = 14.2 ms: up from 1/4
    frame = F.draw(scene, s, SIZE, moving=("perpixel", 0.5))
    assert frame.image.shape == (SIZE[1], SIZE[0], 3) and frame.method == "perpixel" and frame.scale == 0.5
    pose = F.camera_and_pose(scene, s, SIZE)[1]
    full = render(scene.bundle, camera, pose, "perpixel", frame.options)
    small = render(scene.bundle, camera.scaled(0.5), pose, "perpixel", frame.options)
    import cv2
    enlarged = cv2.resize((np.clip(small.color, 0, 1) * 255 + 0.5).astype(np.uint8), SIZE, interpolation=cv2.INTER_LINEAR)
    assert np.array_equal(frame.image, enlarged)  # the small render, enlarged
    assert np.abs(frame.image.astype(float) - np.clip(full.color, 0, 1) * 255)[full.mask].mean() < 25  # the same view


def test_keys_change_what_they_name_and_nothing_else(scene):
    s = F.initial_state(scene, SIZE)
    assert F.handle_key(scene, s, "m", SIZE).method == "refine"
    coarser = F.handle_key(scene, s, ",", SIZE)
    assert coarser.proxy_faces == 300 and coarser.method == s.method
    assert F.handle_key(scene, F.handle_key(scene, s, ".", SIZE), ".", SIZE).proxy_faces == 1200  # clamped
    many = s
    for _ in range(12):
        many = F.handle_key(scene, many, "=", SIZE)
    assert many.k == 8
    lit = F.handle_key(scene, s, "l", SIZE)
    moved = F.handle_key(scene, lit, "right", SIZE)
    assert F.light_direction(moved) != F.light_direction(lit) and moved.orbit == lit.orbit
    at = F.handle_key(scene, s, "]", SIZE)
    assert at.pinned.name == scene.bundle.views[0].name
    camera, pose, _ = F.camera_and_pose(scene, at, SIZE)
    assert np.allclose(pose.R, scene.bundle.views[0].pose.R)
    assert F.handle_key(scene, at, "r", SIZE).pinned is None
    assert F.handle_key(scene, s, "unknown", SIZE) == s


def test_at_a_reference_camera_compare_shows_its_photo(scene):
    s = replace(F.handle_key(scene, F.initial_state(scene, SIZE), "]", SIZE), overlay=False, compare="reference")
    frame = F.draw(scene, s, SIZE)
    x, y = frame.offset
    shown = frame.image[y:y + frame.camera.height, x:x + frame.camera.width].astype(float)
    photo = scene.bundle.views[0].color.astype(float)
    if photo.shape[:2] != shown.shape[:2]:
        import cv2
        photo = cv2.resize(photo, shown.shape[1::-1], interpolation=cv2.INTER_AREA)
    assert np.abs(shown - photo).mean() < 1.0
    split = F.draw(scene, replace(s, compare="split"), SIZE).image
    assert not np.array_equal(split, frame.image)


def test_auto_lod_takes_finer_proxies_closer_in(scene):
    s = replace(F.initial_state(scene, SIZE), auto_lod=True)
    camera = F.view_camera((1600, 1200))
    far = F.proxy_faces(scene, s, camera, s.orbit.zoomed(50).pose)
    near = F.proxy_faces(scene, s, camera, s.orbit.zoomed(0.5).pose)
    assert far == 300 and near == 1200


def test_without_a_chosen_lod_the_viewer_draws_the_one_tuned_for_the_method(scene):
    from dataclasses import replace as swap

    s = F.initial_state(scene, SIZE)
    camera, pose = F.view_camera((160, 120)), s.orbit.pose
    assert F.proxy_faces(scene, s, camera, pose) == 1200  # untuned: the largest
    tuned = swap(scene, bundle=swap(scene.bundle, tuned={s.method: {"proxy_faces": 300}}))
    assert F.proxy_faces(tuned, s, camera, pose) == 300
    assert F.proxy_faces(tuned, F.handle_key(tuned, s, ".", SIZE), camera, pose) == 1200  # keys step from it


def test_wireframe_frusta_and_source_colours_draw_over_the_frame(scene):
    base = replace(F.initial_state(scene, SIZE), overlay=False)
    plain = F.draw(scene, base, SIZE).image
    for option in ("wireframe", "frusta", "source_colors"):
        image = F.draw(scene, replace(base, **{option: True}), SIZE).image
        assert (np.abs(image.astype(int) - plain).sum(axis=2) > 30).mean() > 0.01, option


def test_turntables_write_gifs_and_frames(scene, tmp_path):
    gif = render_turntable(scene, tmp_path / "t.gif", frames=6, size=(64, 48), progress=False)
    import imageio.v3 as iio
    frames = iio.imread(gif)
    assert frames.shape[0] == 6 and frames.shape[1:3] == (48, 64)
    assert not np.array_equal(frames[0], frames[3])  # it turns
    folder = render_turntable(scene, tmp_path / "frames", frames=3, size=(64, 48), progress=False)
    assert sorted(p.name for p in folder.iterdir()) == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    with pytest.raises(ValueError, match="even width"):
        render_turntable(scene, tmp_path / "t.mp4", frames=2, size=(65, 48), progress=False)


# --- the real window, under Xvfb, in its own process (one GL context per process) ---

def _xvfb_run():
    found = shutil.which("xvfb-run")
    assert found, "xvfb-run not found: `bash setup.sh test` installs Xvfb (Debian's xvfb and xauth)"
    return found


def view(*args, timeout=300):
    command = [_xvfb_run(), "-a", "-s", "-screen 0 1024x768x24", sys.executable, "-m", "photoimpostor",
               "view", *map(str, args)]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout)


def _script(tmp_path, steps, size=SIZE):
    path = tmp_path / "script.json"
    path.write_text(json.dumps({"size": list(size), "steps": steps}))
    return path


def _shot(folder, name):
    import imageio.v3 as iio

    return iio.imread(folder / f"{name}.png")[..., :3], json.loads((folder / f"{name}.json").read_text())


def test_the_window_shows_what_the_headless_renderer_renders(unlit, scene, tmp_path):
    script = _script(tmp_path, [{"key": "o"}, {"drag": [30, -12]}, {"save": "perpixel"}, {"key": "m"},
                                {"save": "refine"}, {"key": "l"}, {"scroll": 1}, {"save": "lit"},
                                {"resize": [200, 150]}, {"save": "resized"}])
    p = view(unlit / "bundle", "--script", script, "--save", tmp_path / "shots")
    assert p.returncode == 0, p.stderr
    for name in ("perpixel", "refine", "lit", "resized"):
        shot, meta = _shot(tmp_path / "shots", name)
        r = rendered_as_saved(scene.bundle, meta)
        covered = r.mask
        expected = (np.clip(r.color, 0, 1) * 255 + 0.5).astype(np.uint8)
        mad = np.abs(shot.astype(float) - expected)[covered].mean()
        print(f"{name}: window vs headless, mean |difference| {mad:.3f}/255 over {covered.sum()} pixels")
        assert covered.mean() > 0.1 and mad <= 1.0
        assert not shot[~covered].any()  # and nothing where the object is not
    assert _shot(tmp_path / "shots", "resized")[0].shape[:2] == (150, 200)  # it renders at the window's new size


def test_the_window_draws_previews_while_the_camera_moves_and_the_full_frame_once_still(unlit, scene, tmp_path):
    steps = [{"key": "o"}, {"key": "m"}] + [{"drag": [8, 0]}] * 4 + [{"save": "still"}]
    p = view(unlit / "bundle", "--script", _script(tmp_path, steps), "--save", tmp_path / "a", "--preview-ms", "1e-6")
    assert p.returncode == 0, p.stderr
    frames = json.loads((tmp_path / "a" / "frames.json").read_text())["frames"]
    assert [f["moving"] for f in frames] == [False, False, True, True, True, True, False]
    assert all(f["method"] == "perpixel" and f["scale"] == F.PREVIEW_SCALES[-1] for f in frames if f["moving"])
    assert frames[-1]["method"] == "refine" and frames[-1]["scale"] == 1.0
    shot, meta = _shot(tmp_path / "a", "still")
    r = rendered_as_saved(scene.bundle, meta)
    assert meta["method"] == "refine" and r.mask.mean() > 0.1
    assert np.array_equal(shot, (np.clip(r.color, 0, 1) * 255 + 0.5).astype(np.uint8))  # the still frame is render's
    p = view(unlit / "bundle", "--script", _script(tmp_path, steps), "--save", tmp_path / "b", "--preview-ms", "0")
    assert p.returncode == 0, p.stderr
    frames = json.loads((tmp_path / "b" / "frames.json").read_text())["frames"]
    assert all(f["scale"] == 1.0 and f["method"] == "refine" for f in frames[1:])
    assert np.array_equal(_shot(tmp_path / "b", "still")[0], shot)
    p = view(unlit / "bundle", "--preview-ms", "-1")
    assert p.returncode == 2 and "--preview-ms must be 0 or a time in ms" in p.stderr


def test_the_interactive_window_previews_while_dragged_then_draws_one_full_frame_and_rests(unlit):
    driver = Path(__file__).with_name("interactive_driver.py")
    p = subprocess.run([_xvfb_run(), "-a", "-s", "-screen 0 1024x768x24", sys.executable, str(driver), str(unlit / "bundle")],
                       capture_output=True, text=True, timeout=300, cwd=driver.parent.parent)
    assert p.returncode == 0, p.stderr
    frames = json.loads(p.stdout.strip().splitlines()[-1])
    still = [f for f in frames if f[0] < 5]
    dragged = [f for f in frames if 5 <= f[0] <= 14]
    after = [f for f in frames if f[0] > 14]
    assert still and all(f[1:] == [False, "refine", 1.0] for f in still)  # the first frame (and a resize's)
    assert [f[0] for f in dragged] == list(range(5, 15))  # one frame per turn the mouse moved it ...
    assert all(f[1:] == [True, "perpixel", F.PREVIEW_SCALES[-1]] for f in dragged)  # ... each a preview
    assert len(after) == 1 and after[0][1:] == [False, "refine", 1.0]  # once still: the full frame, then rest


def test_keys_in_the_window_switch_method_and_move_the_light(unlit, tmp_path):
    script = _script(tmp_path, [{"key": "o"}, {"key": "l"}, {"save": "lit"}, {"key": "right"}, {"key": "right"},
                                {"key": "up"}, {"save": "moved"}, {"drag": [40, 0], "ctrl": True},
                                {"save": "dragged"}, {"key": "m"}, {"save": "refine"}])
    p = view(unlit / "bundle", "--script", script, "--save", tmp_path / "shots")
    assert p.returncode == 0, p.stderr
    lit, meta_lit = _shot(tmp_path / "shots", "lit")
    moved, meta_moved = _shot(tmp_path / "shots", "moved")
    dragged, meta_dragged = _shot(tmp_path / "shots", "dragged")
    refine, meta_refine = _shot(tmp_path / "shots", "refine")
    assert meta_lit["options"]["light"] != meta_moved["options"]["light"] != meta_dragged["options"]["light"]
    assert meta_moved["pose"] == meta_lit["pose"] and meta_refine["method"] == "refine"
    covered = lit.any(axis=2)
    assert np.array_equal(moved.any(axis=2), covered)  # the light moves the shading, not the object
    shading = np.abs(moved.astype(int) - lit.astype(int)).sum(axis=2)
    assert (shading[covered] > 10).mean() > 0.2
    assert (np.abs(dragged.astype(int) - moved.astype(int)).sum(axis=2)[covered] > 10).mean() > 0.05
    assert not np.array_equal(refine, dragged)


def test_keyframes_recorded_in_the_window_play_back_in_render(unlit, tmp_path):
    script = _script(tmp_path, [{"key": "space"}, {"orbit": {"yaw_deg": 60}}, {"key": "space"},
                                {"orbit": {"yaw_deg": 120, "pitch_deg": 10}}, {"key": "space"}, {"key": "enter"},
                                {"frames": 3}])
    p = view(unlit / "bundle", "--script", script, "--record", tmp_path / "path.json")
    assert p.returncode == 0, p.stderr
    path = CameraPath.read(tmp_path / "path.json")
    assert len(path.keyframes) == 3
    out = subprocess.run([sys.executable, "-m", "photoimpostor", "render", unlit / "bundle", "--path",
                          tmp_path / "path.json", "--frames", "4", "--size", "80x60", "--out", tmp_path / "r", "-q"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert len(list((tmp_path / "r" / "images").glob("path_*.png"))) == 4


def test_a_folder_that_fails_to_load_exits_before_any_window(tmp_path):
    p = subprocess.run([sys.executable, "-m", "photoimpostor", "view", str(tmp_path / "nothing")],
                       capture_output=True, text=True, env={"PATH": "/usr/bin:/bin", "DISPLAY": ""})
    assert p.returncode == 2 and "nothing: folder not found" in p.stderr
    bad = _script(tmp_path, [{"save": "../outside.png"}])
    p = view(tmp_path, "--script", bad, "--save", tmp_path / "shots")
    assert p.returncode == 2 and "plain file name" in p.stderr and not (tmp_path / "outside.png").exists()
