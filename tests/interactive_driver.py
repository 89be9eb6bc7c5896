"""Drives the viewer's interactive loop (Viewer.run without a script) under Xvfb: the mouse drags
for ten loop turns, then the loop runs on until its 80th turn closes the window. Prints, as JSON,
the frames drawn: (turn, moving, method drawn, scale). Used by tests/test_viewer.py."""
import json
import sys

from viewer.scene import load_scene
from viewer.window import Viewer

viewer = Viewer(load_scene(sys.argv[1], progress=False), (160, 120), "refine", preview_ms=1e-6)
turn, drawn = [0], []
draw, swap = viewer.frame, viewer.window.swap_buffers


def frame(script_time=None, moving=False):
    f = draw(script_time, moving)
    drawn.append((turn[0], moving, f.method, f.scale))
    return f


def swap_and_move():
    swap()
    turn[0] += 1
    if 5 <= turn[0] < 15:
        viewer._on_drag(0, 0, 5, 0)
    if turn[0] == 80:
        viewer.window.close()


viewer.frame, viewer.window.swap_buffers = frame, swap_and_move
viewer.run()
print(json.dumps(drawn))
