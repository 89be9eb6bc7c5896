"""The impostor bundle: reference views (color, depth, normals, camera) + proxy LODs.

Layout (format version 2; the encodings are in impostor.encoding):
  manifest.json                 versioned; everything below is listed in it
  views/<stem>.color.webp       RGB, lossless (JPEG at quality 95 costs 2-3 dB of the impostor's PSNR)
  views/<stem>.depth.png        camera z as 16-bit codes (near + (code - 1) * step, 0 = invalid)
  views/<stem>.normals.webp     world unit normals, octahedral 2 x 8 bits in R, G (lossless); only in
                                a relightable bundle (of albedo): nothing else reads them
  proxy/lod_<faces>.ply         simplified proxy meshes
  proxy/shell_<faces>.ply       conservative proxies (enclose the surface) for `refine`
  proxy/field_<faces>.png       signed distance to the proxy on a grid, 8-bit codes within a clip
                                range, its z slices stacked as rows ([z * y, x]): where the surface
                                band ends below the shell
  source_mesh.ply               the surface baked from (the `mesh` baseline), when kept
  texmesh.json, texmesh/        the textured-mesh baseline (impostor.texmesh: OBJ + MTL + PNG), when
                                made; beside the manifest, not in it, like tuned.json
Loading validates every file and field and fails with a message naming it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from capture import Camera, CaptureError, Pose
from capture.files import contained, read_image, read_json, write_image, write_json
from capture.layouts import ViewSphere
from capture.mesh import Mesh, read_mesh

from .encoding import (decode_depth, decode_field, decode_normals, depth_quantization, encode_depth, encode_field,
                       encode_normals)

FORMAT = "photoimpostor-bundle"
FORMAT_VERSION = 2
MANIFEST = "manifest.json"
TUNED = "tuned.json"
SOURCE_MESH = "source_mesh.ply"  # the surface the bundle was baked from (the `mesh` baseline), in the bundle
TEXMESH = "texmesh.json"         # the textured-mesh baseline's entry (impostor.texmesh), when one was made


@dataclass
class ReferenceView:
    name: str
    camera: Camera
    pose: Pose
    color: np.ndarray    # (H, W, 3) uint8
    depth: np.ndarray    # (H, W) float32, 0 = invalid
    normals: np.ndarray | None  # (H, W, 3) float32 world; None in a bundle that cannot be relit

    def files(self, with_normals: bool) -> dict[str, str]:
        stem = str(PurePosixPath(self.name).with_suffix("")).replace("/", "__")
        kinds = (("color", "webp"), ("depth", "png")) + ((("normals", "webp"),) if with_normals else ())
        return {k: f"views/{stem}.{k}.{ext}" for k, ext in kinds}


@dataclass
class Shell:
    """A conservative proxy for `refine`: the LOD pushed out by `offset` so the surface is inside it,
    and the signed distance to the LOD on a grid; the surface lies where -inner <= distance <= offset.
    For a source or LOD that is not closed (impostor.bake.closed: no inside to sign by), a tube: the
    distance is unsigned and the band holds both sides of the LOD."""

    mesh: Mesh
    offset: float
    inner: float
    field: np.ndarray          # (nz, ny, nx) float32 signed distance to the LOD, negative inside
    field_origin: np.ndarray   # world position of field[0, 0, 0]
    field_spacing: float
    file: str = ""
    field_file: str = ""

    @property
    def field_clip(self) -> float:
        return band_clip(self.inner, self.offset, self.field_spacing)


def band_clip(inner: float, offset: float, spacing: float) -> float:
    """Where a shell's distance field is clipped (computed and stored): past the band's limits
    [-inner, offset + spacing] by more than a cell's diagonal, so clipping changes no band test
    (impostor.encoding.encode_field)."""
    return max(inner, offset + spacing) + 2 * spacing


@dataclass
class Proxy:
    faces: int          # target triangle count (the LOD's key)
    mesh: Mesh
    file: str
    error: dict         # distances to the source surface, as fractions of the bbox diagonal
    shell: Shell | None = None


@dataclass
class Bundle:
    views: list[ReferenceView]
    proxies: list[Proxy]
    view_sphere_level: int | None = None  # views are the vertices of this octahedral sphere, in order
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 1.0
    provenance: dict = field(default_factory=dict)
    root: Path | None = None
    # render options measured best for this bundle, per method, and the renderer chosen for it (TUNED;
    # photoimpostor.tune): what render, view and turntable draw with when no method is asked for
    tuned: dict[str, dict] = field(default_factory=dict)
    method: str | None = None

    def proxy(self, faces: int | None = None) -> Proxy:
        """The LOD with `faces` triangles (default: the largest)."""
        if faces is None:
            return max(self.proxies, key=lambda p: p.faces)
        for p in self.proxies:
            if p.faces == faces:
                return p
        raise KeyError(f"bundle has no proxy with {faces} faces (has {[p.faces for p in self.proxies]})")

    def view_sphere(self) -> ViewSphere | None:
        """The octahedral view sphere and its tree, built once (per-frame lookups descend it)."""
        if self.view_sphere_level is None:
            return None
        if "_view_sphere" not in self.__dict__:
            self.__dict__["_view_sphere"] = ViewSphere.octahedron(self.view_sphere_level)
        return self.__dict__["_view_sphere"]

    @property
    def relightable(self) -> bool:
        return relightable(self.provenance)

    @property
    def image_size(self) -> tuple[int, int]:
        return self.views[0].camera.size

    def view_centers(self) -> np.ndarray:
        if "_view_centers" not in self.__dict__:
            self.__dict__["_view_centers"] = np.array([v.pose.center for v in self.views])
        return self.__dict__["_view_centers"]

    def source_mesh_path(self) -> Path | None:
        p = self.provenance.get("source_mesh")
        if not p:
            return None
        if self.root is None:
            raise CaptureError("a bundle not read from a folder has no source mesh file")
        return contained(self.root, p, f"{self.root / MANIFEST}: provenance.source_mesh (re-bake a bundle older "
                                       "than the copy of its source mesh inside it)")


    def texmesh_entry(self) -> dict | None:
        """The textured-mesh baseline's entry (TEXMESH), None when the bundle has none."""
        if self.root is None or not (self.root / TEXMESH).is_file():
            return None
        return read_json(self.root / TEXMESH)


def relightable(provenance: dict) -> bool:
    """The bundle's colours are albedo (an unlit capture): only then do renders use the normal maps."""
    return not (provenance.get("shading") or {}).get("lit", False)


def bundle_bytes(root, with_source_mesh: bool = False) -> int:
    """Bytes on disk of the bundle at `root`: the impostor (manifest, views, proxies), and the source
    mesh copy (the `mesh` baseline's) only when asked."""
    root = Path(root)
    files = [root / MANIFEST] + [p for d in ("views", "proxy") for p in (root / d).rglob("*") if p.is_file()]
    if with_source_mesh and (root / SOURCE_MESH).is_file():
        files.append(root / SOURCE_MESH)
    return sum(p.stat().st_size for p in files)


def _camera_json(c: Camera) -> dict:
    return {"model": c.model, "width": c.width, "height": c.height, "params": c.params.tolist()}


def write_bundle(bundle: Bundle, root) -> Path:
    """Write every file atomically, the manifest last (a bundle without one is unfinished), then remove
    the files under views/ and proxy/ that it does not name."""
    root = Path(root)
    views = []
    for v in bundle.views:
        f = v.files(bundle.relightable)
        near, step = depth_quantization(v.depth, max(v.camera.focal))
        write_image(root / f["color"], np.dstack([v.color] * 3) if v.color.ndim == 2 else v.color[..., :3])
        write_image(root / f["depth"], encode_depth(v.depth, near, step))
        if "normals" in f:
            codes = encode_normals(v.normals)
            write_image(root / f["normals"], np.concatenate([codes, np.zeros_like(codes[..., :1])], axis=-1))
        views.append({"name": v.name, "camera": _camera_json(v.camera),
                      "pose": {"qvec_wxyz": v.pose.quaternion.tolist(), "t": v.pose.t.tolist()}, "files": f,
                      "depth_code": {"near": near, "step": step}})
    proxies = []
    for p in bundle.proxies:
        p.mesh.write_ply(root / p.file)
        entry = {"faces": p.faces, "triangles": len(p.mesh.faces), "file": p.file, "error": p.error}
        if p.shell is not None:
            sh = p.shell
            sh.mesh.write_ply(root / sh.file)
            nz, ny, nx = sh.field.shape
            write_image(root / sh.field_file, encode_field(sh.field, sh.field_clip).reshape(nz * ny, nx))
            entry["shell"] = {"file": sh.file, "offset": sh.offset, "inner": sh.inner, "field_file": sh.field_file,
                              "field_origin": np.asarray(sh.field_origin).tolist(), "field_clip": sh.field_clip,
                              "field_spacing": sh.field_spacing, "field_shape": list(sh.field.shape)}
        proxies.append(entry)
    write_json(root / MANIFEST, {
        "format": FORMAT, "version": FORMAT_VERSION, "views": views, "proxies": proxies,
        "view_sphere": None if bundle.view_sphere_level is None else {"type": "octahedron",
                                                                        "level": bundle.view_sphere_level},
        "bounding_sphere": {"center": np.asarray(bundle.center).tolist(), "radius": bundle.radius},
        "provenance": bundle.provenance,
    })
    # a bundle baked again in place (fewer views, other LODs) keeps no file its manifest no longer names
    named = {root / f for v in views for f in v["files"].values()} | {
        root / f for p in proxies for f in (p["file"], *((p["shell"]["file"], p["shell"]["field_file"])
                                                         if "shell" in p else ()))}
    for d in ("views", "proxy"):
        for path in (root / d).rglob("*"):
            if path.is_file() and path not in named:
                path.unlink()
    return root


class _Entry:
    """A manifest object read field by field, each typed and checked; errors name the file and field."""

    def __init__(self, value, where: str):
        if not isinstance(value, dict):
            raise CaptureError(f"{where}: expected an object, got {type(value).__name__}")
        self.value, self.where = value, where

    def __contains__(self, key: str) -> bool:
        return self.value.get(key) is not None

    def _raw(self, key: str):
        if key not in self.value:
            raise CaptureError(f"{self.where}: missing field {key!r}")
        return self.value[key]

    def _error(self, key: str, expected: str) -> CaptureError:
        return CaptureError(f"{self.where}: field {key!r} must be {expected}, got {self.value.get(key)!r}")

    def entry(self, key: str) -> "_Entry":
        return _Entry(self._raw(key), f"{self.where}: {key}")

    def entries(self, key: str) -> list["_Entry"]:
        items = self._raw(key)
        if not isinstance(items, list):
            raise self._error(key, "a list")
        return [_Entry(item, f"{self.where}: {key}[{i}]") for i, item in enumerate(items)]

    def text(self, key: str) -> str:
        value = self._raw(key)
        if not isinstance(value, str):
            raise self._error(key, "a string")
        return value

    def integer(self, key: str, minimum: int = 0) -> int:
        value = self._raw(key)
        if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
            raise self._error(key, f"an integer >= {minimum}")
        return value

    def vector(self, key: str, size: int | None = None) -> np.ndarray:
        try:
            value = np.asarray(self._raw(key), dtype=np.float64)
        except (TypeError, ValueError, OverflowError):  # OverflowError: an integer past float64's range
            raise self._error(key, "a list of numbers") from None
        if value.ndim != 1 or (size is not None and len(value) != size) or not np.isfinite(value).all():
            raise self._error(key, f"{size or 'a list of'} finite numbers")
        return value

    def number(self, key: str, minimum: float = -np.inf) -> float:
        value = self._raw(key)
        try:
            number = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else np.nan
        except OverflowError:  # an integer past float64's range
            number = np.nan
        if not np.isfinite(number) or number < minimum:
            raise self._error(key, f"a finite number >= {minimum}")
        return number

    def positive(self, key: str) -> float:
        value = self.number(key)
        if value <= 0:
            raise CaptureError(f"{self.where}: {key}: must be a positive finite number, got {value!r}")
        return value

    def file(self, root: Path, key: str) -> Path:
        """The bundle file this field names: inside the bundle, or an error naming the field."""
        return contained(root, self.text(key), f"{self.where}: field {key!r}")


def _view(root: Path, e: _Entry, with_normals: bool) -> ReferenceView:
    cj, pj, files, code = e.entry("camera"), e.entry("pose"), e.entry("files"), e.entry("depth_code")
    try:
        camera = Camera(cj.text("model"), cj.integer("width", 1), cj.integer("height", 1), cj.vector("params"))
        pose = Pose.from_quaternion(pj.vector("qvec_wxyz", 4), pj.vector("t", 3))
    except ValueError as err:
        raise CaptureError(f"{e.where}: invalid camera or pose ({err})") from None
    h, w = camera.height, camera.width
    maps = {}
    for kind, channels in (("color", 3), ("depth", None)) + ((("normals", 3),) if with_normals else ()):
        path = files.file(root, kind)
        image = read_image(path, keep_16bit=kind == "depth")  # its header is checked before it is decoded
        if image.shape[:2] != (h, w) or (channels and image.shape[2:] != (channels,)):
            raise CaptureError(f"{path}: {image.shape} pixels, its camera is {w}x{h}")
        maps[kind] = image
    if maps["depth"].dtype != np.uint16:
        raise CaptureError(f"{files.file(root, 'depth')}: depth codes must be a 16-bit image")
    depth = decode_depth(maps["depth"], code.number("near", 0.0), code.positive("step"))
    normals = decode_normals(maps["normals"][..., :2]) if with_normals else None
    return ReferenceView(e.text("name"), camera, pose, maps["color"], depth, normals)


def _shell(root: Path, e: _Entry) -> Shell:
    shape = tuple(int(n) for n in e.vector("field_shape", 3))
    if min(shape) < 2:
        raise CaptureError(f"{e.where}: field_shape must be at least 2 nodes along each axis, got {shape}")
    path = e.file(root, "field_file")
    codes = read_image(path)
    if codes.shape != (shape[0] * shape[1], shape[2]):
        raise CaptureError(f"{path}: {codes.shape} pixels, expected {shape[0] * shape[1]}x{shape[2]} for the "
                           f"field shape {list(shape)}")
    field = decode_field(codes.reshape(shape), e.positive("field_clip"))
    return Shell(read_mesh(e.file(root, "file")), e.number("offset", 0.0), e.number("inner", 0.0), field,
                 e.vector("field_origin", 3), e.positive("field_spacing"), e.text("file"), e.text("field_file"))


def _proxy(root: Path, e: _Entry) -> Proxy:
    error = e.value.get("error", {})
    if not isinstance(error, dict):
        raise e._error("error", "an object")
    return Proxy(e.integer("faces", 4), read_mesh(e.file(root, "file")), e.text("file"), error,
                 _shell(root, e.entry("shell")) if "shell" in e else None)


def read_bundle(root) -> Bundle:
    """Load and validate a bundle; any missing/corrupt file, bad field or old format is named in the error."""
    root = Path(root)
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise CaptureError(f"{mpath}: bundle manifest not found (not a bundle, or an unfinished bake)")
    m = _Entry(read_json(mpath), str(mpath))
    if m.value.get("format") != FORMAT:
        raise CaptureError(f"{mpath}: field 'format' is {m.value.get('format')!r}, expected {FORMAT!r}")
    if m.value.get("version") != FORMAT_VERSION:
        raise CaptureError(f"{mpath}: bundle format version {m.value.get('version')!r}; this photoimpostor reads "
                           f"version {FORMAT_VERSION}: re-bake it")
    provenance = m.value.get("provenance", {})
    if not isinstance(provenance, dict) or not isinstance(provenance.get("shading") or {}, dict):
        raise CaptureError(f"{mpath}: field 'provenance' must be an object, its 'shading' too")
    provenance = _render_defaults(provenance, mpath)
    views = [_view(root, e, relightable(provenance)) for e in m.entries("views")]
    if not views:
        raise CaptureError(f"{mpath}: no reference views")
    if len({v.camera.size for v in views}) > 1:
        raise CaptureError(f"{mpath}: reference views differ in image size; one size per bundle")
    proxies = [_proxy(root, e) for e in m.entries("proxies")]
    if not proxies:
        raise CaptureError(f"{mpath}: no proxy meshes")
    level = m.entry("view_sphere").integer("level") if "view_sphere" in m else None
    try:
        sphere_views = None if level is None else len(ViewSphere.octahedron(level).vertices)
    except ValueError as err:  # a level past the octahedron's
        raise CaptureError(f"{mpath}: view_sphere: {err}") from None
    if level is not None and sphere_views != len(views):
        raise CaptureError(f"{mpath}: view_sphere level {level} does not match {len(views)} views")
    sphere = m.entry("bounding_sphere")
    return Bundle(views, proxies, level, sphere.vector("center", 3), sphere.positive("radius"), provenance, root,
                  *read_tuned(root, [p.faces for p in proxies]))


def _render_defaults(provenance: dict, mpath) -> dict:
    """`provenance` with its render_defaults (impostor.bake: option paths per method, which
    impostor.render.resolved reads) checked, the flat names a bundle baked before the options were
    split per method holds (methods.LEGACY_PATHS) read as their paths: the same bundle format."""
    from .methods import LEGACY_PATHS, METHODS, RenderOptions, option

    defaults = provenance.get("render_defaults")
    if defaults is None:
        return provenance
    where = f"{mpath}: provenance.render_defaults"
    if not isinstance(defaults, dict) or not all(m in METHODS and isinstance(v, dict) for m, v in defaults.items()):
        raise CaptureError(f"{where}: expected an object of options for each of some of {', '.join(METHODS)}")
    paths = {m: {LEGACY_PATHS.get(k, k): v for k, v in values.items()} for m, values in defaults.items()}
    for method, values in paths.items():
        for path in values:
            try:
                option(RenderOptions(), path)
            except ValueError as err:
                raise CaptureError(f"{where}.{method}: {err}") from None
    return {**provenance, "render_defaults": paths}


def manifest_digest(root) -> str:
    from capture.digest import file_digest

    return file_digest(Path(root) / MANIFEST)


def read_tuned(root, lods: list[int] | None = None) -> tuple[dict[str, dict], str | None]:
    """The render options of root/TUNED, per method, and the method chosen, if that file was measured
    on this very manifest (a bundle baked again since has other views or proxies: the file no longer
    applies); ({}, None) otherwise. `lods`: the bundle's proxy LODs (faces), which a tuned proxy_faces
    must name (None: not checked, for a caller that reads only the method)."""
    from .methods import LEGACY_PATHS, METHODS, TUNABLE, RenderOptions, with_options

    path = Path(root) / TUNED
    if not path.is_file():
        return {}, None
    e = _Entry(read_json(path), str(path))
    if e.value.get("manifest_sha256") != manifest_digest(root):
        return {}, None
    chosen = e.value.get("method")
    if chosen is not None and chosen not in METHODS:
        raise CaptureError(f"{path}: method must be one of {', '.join(METHODS)}, got {chosen!r}")
    tuned = {}
    for method, values in e.entry("render_options").value.items():
        where = f"{path}: render_options.{method}"
        if method not in METHODS or not isinstance(values, dict):
            raise CaptureError(f"{where}: expected an object of options for one of {', '.join(METHODS)}")
        unknown = sorted(set(values) - set(TUNABLE))
        old = [f"{k} (now {LEGACY_PATHS[k]})" for k in unknown if k in LEGACY_PATHS]
        if old:  # photoimpostor run tunes again: its stamp keys the tuning by the code
            raise CaptureError(f"{where}: {', '.join(old)}: option names of an older photoimpostor; tune the "
                               f"bundle again (photoimpostor run) or delete {path.name}")
        if unknown:
            raise CaptureError(f"{where}: {', '.join(unknown)} cannot be tuned (only {', '.join(TUNABLE)})")
        for key, value in values.items():
            want = TUNABLE[key]
            kinds = (int, float) if want is float else (want,)  # a whole number is a float too
            if not isinstance(value, kinds) or (isinstance(value, bool) and want is not bool):
                raise CaptureError(f"{where}: {key} must be {want.__name__}, got {value!r}")
        if lods is not None and "proxy_faces" in values and values["proxy_faces"] not in lods:
            raise CaptureError(f"{where}: proxy_faces: the bundle has no {values['proxy_faces']}-face proxy "
                               f"(it has {', '.join(map(str, lods))})")
        try:
            with_options(RenderOptions(), values)
        except ValueError as err:
            raise CaptureError(f"{where}: {err}") from None
        tuned[method] = dict(values)
    return tuned, chosen
