"""A capture that cannot become an impostor: the stage that found out, why, the photos concerned, and
what a user can do about it, in plain words. `run` writes it into OUT/report/ with what it finished;
the command exits with 2 and prints the report's path last."""
from __future__ import annotations

from capture.files import CaptureError

# what to try, per cause; the pipeline picks those that fit what it measured
NEXT_STEPS = {
    "calibration": "give the camera's calibration if you have one (`--calibration FILE`: a COLMAP model, a "
                   "Middlebury *_par.txt, a transforms.json, an OpenCV .yml); SfM then only has to find the poses",
    "overlap": "add photos that overlap more: each photo should share most of what it sees with the next "
               "(about 10-20 degrees apart around the object, at the same distance)",
    "texture": "weakly textured object: put it on a textured mat or newspaper, or light it from the side so "
               "that its surface shows detail; keep it sharp (no motion blur, enough depth of field)",
    "backdrop": "photograph the object against a plain backdrop that differs from it in colour or "
                "brightness, so that its outline can be found",
    "masks": "give the object's masks: a capture folder with masks/<stem>.png (white: object) and "
             "`--masks given`",
    "registered_few": "too few photos registered; the advice below is for SfM, which left the others out",
    "depth_planes": "if the object is far from the cameras relative to its size, try more depth planes "
                    "(`--planes`, `--all-planes`)",
}


class CaptureFailure(CaptureError):
    """The capture cannot become an impostor at `stage`: `reason`; `photos`, each photo concerned with
    what happened to it; `next_steps`, what to try (keys of NEXT_STEPS or sentences)."""

    def __init__(self, stage: str, reason: str, photos: dict[str, str] | None = None,
                 next_steps: list[str] = ()):
        super().__init__(f"{stage}: {reason}")
        self.stage, self.reason, self.photos = stage, reason, dict(photos or {})
        self.next_steps = [NEXT_STEPS.get(step, step) for step in next_steps]
        self.report = None  # where the report that says it was written, once it is

    def to_dict(self) -> dict:
        return {"stage": self.stage, "reason": self.reason, "photos": self.photos, "next_steps": self.next_steps}
