"""Options and results shared by both backends, and the math both must agree on: constants (injected
into the shaders as #defines, see `glsl_defines`), the march step, the ULR weight rule and the texels
that can anchor a Catmull-Rom lookup."""
from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass, replace

import numpy as np

METHODS = ("vdtm", "perpixel", "refine", "mesh", "texmesh")
BASELINES = ("mesh", "texmesh")  # what an impostor is judged against: meshes, no reference views
MAX_CANDIDATES = 8      # reference views a frame may interpolate (the shaders' uniform arrays)
MAX_BAND_CROSSINGS = 8  # refine: an oblique ray may march this many band thicknesses before giving up
ULR_THRESHOLD = 1.2     # per pixel, the ULR threshold angle is this times the largest candidate's
_ANGLE_FLOOR = 1e-6     # radians: below it a candidate's ULR weight stops growing (it sits on the ray)
# perpixel: a candidate faces away from the proxy face when the cosine between the face's normal and
# the direction to it is under this (30 deg past grazing: a coarse proxy's facets tilt; at 0 the demo
# torus lost 0.17 dB, at -0.5 nothing; `bench skips`)
FACING_AWAY_COS = -0.5
# perpixel's early outs: the selection stops at a candidate this close (pixels) to the ideal; a slide
# stops when its next lookup would land this close (reference texels) to its last. 0.25 cost the
# demo's exact-depth bundle 0.5 dB, 0.05 nothing measurable (`bench skips`)
EARLY_OUT_PIXELS = 0.05
# What RenderOptions left None takes (option paths, as `option` and `with_options` read them):
# reconstructed reference depth disagrees between views by a pixel or two, exact depth does not
# (measured on the 66-view torus and templeSparseRing leave-one-out, README)
RECONSTRUCTION_DEFAULTS = {"perpixel.selection": "slid", "perpixel.blend": 0.02, "visibility_eps": 0.02,
                           "refine.candidates": 3, "refine.fallback": True, "refine.agreement": 1.0}
EXACT_DEPTH_DEFAULTS = {"perpixel.selection": "screen", "perpixel.blend": 0.0, "visibility_eps": 0.01,
                        "refine.candidates": 4, "refine.fallback": False, "refine.agreement": 0.02}
# the options photoimpostor.tune may measure per bundle (tuned.json), and their types
TUNABLE = {**{k: type(v) for k, v in RECONSTRUCTION_DEFAULTS.items()}, "proxy_faces": int}
# the flat names an older photoimpostor wrote into tuned.json and provenance render_defaults
LEGACY_PATHS = {"selection": "perpixel.selection", "perpixel_blend": "perpixel.blend",
                "refine_candidates": "refine.candidates", "refine_fallback": "refine.fallback"}


SELECTIONS = ("screen", "3d", "slid")
VDTM_WEIGHTS = ("auto", "barycentric", "ulr")


@dataclass(frozen=True)
class VdtmOptions:
    """vdtm's own settings (RenderOptions.vdtm).

    weights: 'auto' (barycentric on an octahedral view sphere, else angle/ULR), 'barycentric', 'ulr'.
    """

    weights: str = "auto"

    def __post_init__(self):
        if self.weights not in VDTM_WEIGHTS:
            raise ValueError(f"vdtm.weights must be auto, barycentric or ulr, got {self.weights!r}")


@dataclass(frozen=True)
class PerpixelOptions:
    """perpixel's own settings (RenderOptions.perpixel).

    selection: the closest-point rule: 'screen' (distance of P_i's projection to the pixel, in
      the rendered image plane; §4.2.4.3 compares in 2D for precision), '3d' (|P - P_i|) or, beyond the
      thesis, 'slid' (every candidate's P_i slid along the pixel's ray first, `iterations` times,
      then compared in the image plane: the thesis's rule judges by the proxy point, which a proxy
      dilated to the masks' outline holds off the surface; leave-one-out of 4, interior / union PSNR:
      templeSparseRing 26.48 / 21.37 -> 26.69 / 21.44 dB, dinoSparseRing 25.20 / 20.76 -> 25.83 / 20.97).
      Default: 'slid' for reconstructions, where blending slides every candidate anyway, 'screen' for
      exact depth.
    iterations: beyond the thesis, slide P along the view ray to the chosen P_i's depth and
      look it up again in the chosen view, this many times (0 = the thesis's rule as is).
    blend: beyond the thesis, blend by ULR weight every candidate whose surface on the pixel's
      ray (after its own slides) lies within this fraction of the bounding radius of the chosen one's
      (0 = the chosen view alone). Reconstructed depth maps disagree by a pixel or two, so the hard
      choice flips between views in a speckle of seams (66-view torus: 60 % of the error); blending the
      views that agree removes them (+1.0 dB there). Exact depth: 0, as blending only adds resampling
      blur (-1.4 dB).
    early_out: stop looking up once a lookup cannot move the result by more than
      methods.EARLY_OUT_PIXELS: a slide stops when its next lookup would land that close to its last
      (reference texels), and without blending the search over candidates stops at the first that
      close to the ideal (its point's distance to the pixel, or to P in 3D, in pixels).
    skip_facing_away: do not look up the candidates that see the proxy face from behind
      (methods.FACING_AWAY_COS); their depth there is another side of the object.
    """

    selection: str | None = None
    iterations: int = 2
    blend: float | None = None
    early_out: bool = True
    skip_facing_away: bool = True

    def __post_init__(self):
        if self.selection is not None and self.selection not in SELECTIONS:
            raise ValueError(f"perpixel.selection must be one of {', '.join(SELECTIONS)}, got {self.selection!r}")
        if self.blend is not None and not 0 <= self.blend < 1:
            raise ValueError(f"perpixel.blend must be in [0, 1), got {self.blend}")
        if not 0 <= self.iterations <= 8:
            raise ValueError(f"perpixel.iterations must be in 0..8, got {self.iterations}")


@dataclass(frozen=True)
class RefineOptions:
    """refine's own settings (RenderOptions.refine).

    candidates: K reference views refine considers per frame (RenderOptions.candidates is the others').
    slides: each candidate that sees the marched surface point is looked up where the pixel's ray meets
      its own depth (the point slid onto it this many times, as perpixel slides) rather than at the
      marched point, which lies up to surface_eps, and a bisection step, off the surface (0 = at the
      marched point). The slides run in full: stopping them at EARLY_OUT_PIXELS, as perpixel does, cost
      0.4 dB on the character below.
    agreement: the candidates are blended by their ULR weight times exp(-(r / agreement)^2), r the
      distance (pixels) from a candidate's slid point to the pixel beyond the closest candidate's: the
      views whose surface agrees best with the ray colour it (0 = the ULR weight alone; very small, the
      closest view alone, perpixel's slid rule). Default: 1 for reconstructions, whose depth maps
      disagree by a pixel or two, 0.02 for exact depth, where two slides leave hundredths of a pixel.
      Interior / union dB, exact depth of the rock-and-ring character of docs/MEASUREMENTS.md (references
      at 320x240, 8 held-out views at 320x320): slides 0 and agreement 0 (as at 6c31ec4) 31.56 / 29.86,
      slides 2: 32.01 / 30.16, agreement 0.02: 32.96 / 30.71 (perpixel 32.30 / 30.35); the temple's
      reconstruction, leave-one-out of 4: agreement 0: 23.69 / 20.15, 0.03: 23.43 / 20.05, 1: 23.74 / 20.18.
      A view whose slid point leaves visibility_eps of the marched point is not blended; where no view is
      left, the disocclusion fallback colours the pixel. Pixels are those drawn (supersample s: 1/s of an
      output pixel).
    fallback: refine's pixels where the march finds no surface (reconstructed references that
      disagree, or surface no reference sees) take perpixel's pixel, so that noisy depth leaves no holes.
      Exact depth: off, the pixels refine leaves empty are empty (filling them costs 1.7 dB union PSNR
      on the bench torus).
    surface_eps: the inside/outside slack (fraction of the bounding radius); the surface is found
      this far in front of the reference depth at most.
    march_steps / bisection_steps: the ray march: steps per band thickness (the band below the
      shell that holds the surface), then bisection steps on the crossing.
    """

    candidates: int | None = None
    slides: int = 2
    agreement: float | None = None
    fallback: bool | None = None
    surface_eps: float = 0.001
    march_steps: int = 8
    bisection_steps: int = 6

    def __post_init__(self):
        if self.candidates is not None and not 1 <= self.candidates <= MAX_CANDIDATES:
            raise ValueError(f"refine.candidates must be in 1..{MAX_CANDIDATES}, got {self.candidates}")
        if self.agreement is not None and not (self.agreement == 0 or 1e-6 <= self.agreement <= 1e3):
            raise ValueError(f"refine.agreement must be 0 or a distance in pixels in [1e-6, 1000], got {self.agreement}")
        if not 0 <= self.slides <= 8:
            raise ValueError(f"refine.slides must be in 0..8, got {self.slides}")
        if self.march_steps < 1 or self.bisection_steps < 0:
            raise ValueError("refine.march_steps must be >= 1 and refine.bisection_steps >= 0")


@dataclass(frozen=True)
class RenderOptions:
    """How to render a bundle: the settings every method shares, and each method's own (vdtm,
    perpixel, refine: VdtmOptions, PerpixelOptions, RefineOptions). Read and set them by path
    ('perpixel.blend') with `option` and `with_options`.

    proxy_faces: which proxy LOD; None: the one tuned for the bundle (the fewest faces its
      leave-one-out measured within photoimpostor.tune.LOD_TOLERANCE_DB of the best), else the largest.
    candidates: K reference views considered per frame (vdtm barycentric uses 3; refine: refine.candidates).
    visibility_eps: depth slack (fraction of the bounding radius) of the visibility test against
      reference depth (vdtm, refine); reconstructions: 0.02 (refine +0.8 dB on the 66-view torus).
    Options left None (proxy_faces, perpixel.selection, perpixel.blend, visibility_eps, refine.candidates,
    refine.agreement, refine.fallback) take those tuned for the bundle, else RECONSTRUCTION_DEFAULTS for bundles baked from a
    reconstruction, EXACT_DEPTH_DEFAULTS otherwise (proxy_faces: the largest LOD;
    impostor.render.resolved).
    supersample: render s x s samples per pixel and box-filter color (anti-aliased silhouettes,
      like the references); depth, source and weights come from one sample per pixel.
    bicubic: resample reference colors (and normals) with Catmull-Rom over 4x4 texels where all of
      them have depth, bilinearly elsewhere; bilinear everywhere when False.
    light: relight with a directional light (world direction towards it): Lambert from the blended
      reference normal maps, `ambient` + (1 - ambient) max(n.l, 0), times the shadow term. Needs a
      bundle of albedo (baked from an unlit capture). None: the references' own colors, and no
      normal fetches and no shadow pass at all.
    shadows: self-shadowing by a shadow map of the reconstructed relief (§4.3.3.1): the impostor
      itself rendered from the light at `shadow_size`^2; `shadow_bias` as a fraction of the radius.
    """

    proxy_faces: int | None = None
    candidates: int = 3
    visibility_eps: float | None = None
    supersample: int = 1
    bicubic: bool = True
    light: tuple[float, float, float] | None = None
    ambient: float = 0.35
    shadows: bool = True
    shadow_size: int = 512
    shadow_bias: float = 0.01
    vdtm: VdtmOptions = VdtmOptions()
    perpixel: PerpixelOptions = PerpixelOptions()
    refine: RefineOptions = RefineOptions()

    def __post_init__(self):
        if not 1 <= self.candidates <= MAX_CANDIDATES:
            raise ValueError(f"candidates must be in 1..{MAX_CANDIDATES}, got {self.candidates}")
        if self.light is not None and not np.linalg.norm(self.light) > 0:
            raise ValueError(f"light direction {self.light} has no length")
        if not 1 <= self.supersample <= 4:
            raise ValueError(f"supersample must be in 1..4, got {self.supersample}")
        for name, kind in (("vdtm", VdtmOptions), ("perpixel", PerpixelOptions), ("refine", RefineOptions)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name} must be a {kind.__name__}, got {getattr(self, name)!r}")


def option(options, path: str):
    """The value of the option at `path` ('candidates', 'perpixel.blend') of `options`; ValueError
    naming an unknown path."""
    value = options
    for name in path.split("."):
        if not is_dataclass(value) or name not in {f.name for f in fields(value)}:
            raise ValueError(f"unknown render option {path!r}")
        value = getattr(value, name)
    return value


def with_options(options, values: dict):
    """A copy of `options` with each option path of `values` set ({'perpixel.blend': 0.02, 'proxy_faces':
    300}), each level replaced and validated again; ValueError naming an unknown path."""
    return _with(options, values, "")


def _with(options, values: dict, prefix: str):
    if not values:
        return options
    names = {f.name for f in fields(options)}
    flat, nested = {}, {}
    for path, value in values.items():
        head, dot, rest = path.partition(".")
        if head not in names or (dot and not is_dataclass(getattr(options, head))):
            raise ValueError(f"unknown render option {prefix + path!r}")
        if dot:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[head] = value
    for head, inner in nested.items():
        flat[head] = _with(flat.get(head, getattr(options, head)), inner, f"{prefix}{head}.")
    return replace(options, **flat)


@dataclass
class RenderResult:
    """color (H, W, 3) float32 in [0, 1]; depth (H, W) float32 camera z, 0 = empty;
    source (H, W) int16 bundle view index that gave the pixel (-1 = none/blend-less);
    weights (H, W, K) float32 blend weights of `view_ids` (K candidates)."""

    color: np.ndarray
    depth: np.ndarray
    source: np.ndarray
    weights: np.ndarray
    view_ids: np.ndarray
    timings_ms: dict = field(default_factory=dict)
    normals: np.ndarray | None = None  # (H, W, 3) blended world normals (not unit), when computed
    shadow: np.ndarray | None = None   # (H, W) bool, in the light's shadow, when lit with shadows
    proxy_faces: int | None = None     # the proxy LOD drawn (None: the mesh baseline)

    @property
    def mask(self) -> np.ndarray:
        return self.depth > 0


def glsl_defines() -> str:
    """The constants above as GLSL #defines, prepended to every impostor shader."""
    return (f"#define MAX_CANDIDATES {MAX_CANDIDATES}\n#define MAX_BAND_CROSSINGS {MAX_BAND_CROSSINGS}\n"
            f"#define ULR_THRESHOLD {ULR_THRESHOLD:.6f}\n#define ANGLE_FLOOR {_ANGLE_FLOOR:.1e}\n"
            f"#define FACING_AWAY_COS {FACING_AWAY_COS:.6f}\n#define EARLY_OUT_PIXELS {EARLY_OUT_PIXELS:.6f}\n")


def option_defines(method: str, options: RenderOptions, ulr: bool = False) -> str:
    """The options `method`'s shader compiles in, as GLSL #defines (impostor/gl.py keeps a program per
    set; the web viewer compiles the ones the glb carries). On llvmpipe a branch on a uniform costs both
    sides, so an option that is off has to be compiled out to cost nothing. ulr: vdtm weighs by angle
    (impostor.views.uses_ulr, which needs the bundle)."""
    def define(name, value) -> str:
        return f"#define {name} {str(value).lower() if isinstance(value, bool) else value}\n"

    defines = define("NEED_NORMALS", options.light is not None) + define("BICUBIC", options.bicubic)
    if method == "perpixel":
        p = options.perpixel
        defines += (define("SCREEN_SELECTION", p.selection != "3d") + define("SLID_SELECTION", p.selection == "slid")
                    + define("ITERATIONS", p.iterations) + define("BLEND", p.blend > 0)
                    + define("EARLY_OUT", p.early_out) + define("SKIP_FACING_AWAY", p.skip_facing_away))
    elif method == "vdtm":
        defines += define("ULR", ulr)
    return defines


def ulr_weights(angles: np.ndarray, threshold: np.ndarray | float | None = None) -> np.ndarray:
    """Unstructured-Lumigraph weights (1 - a / a_th)_+ / a of angles (..., K), unnormalized: a_th is
    `threshold`, or ULR_THRESHOLD times the largest of the K (per pixel, where no (K+1)-th view is
    known). The shaders' ulr_weights is this rule."""
    if threshold is None:
        threshold = ULR_THRESHOLD * angles.max(axis=-1, keepdims=True) + 1e-9
    return np.maximum(1 - angles / threshold, 0) / np.maximum(angles, _ANGLE_FLOOR)


def march_step(shell, steps_per_band: int) -> float:
    """World step of refine's march: the band's thickness (offset above the proxy + inner depth below
    it, along its normal) over `steps_per_band`."""
    return (shell.offset + shell.inner) / steps_per_band


def cubic_support(depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: texel p can anchor a Catmull-Rom lookup, i.e. the 4x4 texels p + [-1, 2]^2 all lie
    in the image and have depth (the GL backend stores it in the reference textures' alpha)."""
    import cv2

    valid = (depth > 0).astype(np.uint8)
    # erode with a 4x4 box whose anchor sits at (1, 1): out[p] = min over p + [-1, 2]^2
    return cv2.erode(valid, np.ones((4, 4), np.uint8), anchor=(1, 1), borderType=cv2.BORDER_CONSTANT,
                     borderValue=0) > 0
