"""A small `run`, optionally killed (SIGKILL, the process's own) in the middle of one stage: the
resume tests' subprocess. `python resume_driver.py CAPTURE OUT [STAGE[:after=NAME|:renames=N]]`.

The kill comes at the stage's second atomic rename (one output written, the rest not), at the
first rename after one onto a file called NAME, or after N renames; or when the stage returns, if it
renames less. The stages: reconstruct's (reconstruct.pipeline), then bake, tune and held_out
(photoimpostor.run)."""
from __future__ import annotations

import os
import signal
import sys
from pathlib import Path


def options():
    """What the resume tests run: the torus at 128x96, one proxy, one reference pass, two held-out views."""
    from photoimpostor.run import RunOptions
    from reconstruct.pipeline import ReconstructOptions

    reconstruct = ReconstructOptions(proxy_faces=(300,))
    reconstruct.sfm.feature_masks = False  # so that edited masks change the closure, not SfM
    reconstruct.reference.passes = 1
    return RunOptions(reconstruct=reconstruct, held_out=2, methods=("perpixel", "refine"))


def _arm(stage: str, after: str | None, renames: int = 1):
    """Kill this process inside `stage` (see the module's docstring)."""
    import photoimpostor.run
    import photoimpostor.tune
    import impostor.bake
    import reconstruct.pipeline

    armed = {"on": False, "renames": 0, "seen": after is None}
    replace = os.replace

    def die():
        sys.stdout.flush()
        os.kill(os.getpid(), signal.SIGKILL)

    def watched_replace(src, dst, *args, **kwargs):
        if armed["on"]:
            armed["renames"] += 1
            if armed["seen"] and (after is not None or armed["renames"] > renames):
                die()
            armed["seen"] = armed["seen"] or Path(dst).name == after
        return replace(src, dst, *args, **kwargs)

    def killing(fn):
        def wrapped(*args, **kwargs):
            armed["on"] = True
            result = fn(*args, **kwargs)
            die()  # it finished without renaming enough: killed before it is recorded done
            return result
        return wrapped

    os.replace = watched_replace
    if stage in ("bake", "tune", "held_out"):
        module, name = {"bake": (impostor.bake, "bake"), "tune": (photoimpostor.tune, "tune"),
                        "held_out": (photoimpostor.run, "synthetic_cases")}[stage]
        setattr(module, name, killing(getattr(module, name)))
        return
    run_stage = reconstruct.pipeline._Report.run

    def run(self, name, parts, outputs, fn):
        return run_stage(self, name, parts, outputs, killing(fn) if name == stage else fn)

    reconstruct.pipeline._Report.run = run


if __name__ == "__main__":
    capture, out = sys.argv[1:3]
    if len(sys.argv) > 3:
        stage, _, spec = sys.argv[3].partition(":")
        kind, _, value = spec.partition("=")
        _arm(stage, value if kind == "after" else None, int(value) if kind == "renames" else 1)
    from photoimpostor.run import run

    run(capture, out, options(), progress=False)
