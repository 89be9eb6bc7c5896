"""The impostor bundle: reference views (color, depth, normals, camera) + proxy LODs.

Layout:
  manifest.json                 versioned; everything below is listed in it
  views/<stem>.color.png        RGB uint8
  views/<stem>.depth.npy        float32 camera z, 0 = invalid
  views/<stem>.normals.npy      float32 world unit normals, 0 = invalid
  proxy/lod_<faces>.ply         simplified proxy meshes
  proxy/shell_<faces>.ply       conservative proxies (enclose the surface) for `refine`
  proxy/field_<faces>.npy       signed distance to the proxy on a grid (float32, [z, y, x]): where the
                                surface band ends below the shell
Loading validates every file and fails with a message naming it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from capture import Camera, CaptureError, Pose
from capture.files import contained, read_image, read_json, read_npy, write_json
from capture.layouts import ViewSphere
from capture.mesh import Mesh, read_mesh

FORMAT = "photoimpostor-bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SOURCE_MESH = "source_mesh.ply"  # the surface the bundle was baked from (the `mesh` baseline), in the bundle


@dataclass
class ReferenceView:
    name: str
    camera: Camera
    pose: Pose
    color: np.ndarray    # (H, W, 3) uint8
    depth: np.ndarray    # (H, W) float32, 0 = invalid
    normals: np.ndarray  # (H, W, 3) float32 world

    @property
    def files(self) -> dict[str, str]:
        stem = str(PurePosixPath(self.name).with_suffix("")).replace("/", "__")
        return {k: f"views/{stem}.{k}.{ext}" for k, ext in (("color", "png"), ("depth", "npy"), ("normals", "npy"))}


@dataclass
class Shell:
    """A conservative proxy for `refine`: the LOD pushed out by `offset` so the surface is inside it,
    and the signed distance to the LOD on a grid; the surface lies where -inner <= distance <= offset."""

    mesh: Mesh
    offset: float
    inner: float
    field: np.ndarray          # (nz, ny, nx) float32 signed distance to the LOD, negative inside
    field_origin: np.ndarray   # world position of field[0, 0, 0]
    field_spacing: float
    file: str = ""
    field_file: str = ""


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


def _camera_json(c: Camera) -> dict:
    return {"model": c.model, "width": c.width, "height": c.height, "params": c.params.tolist()}


def write_bundle(bundle: Bundle, root) -> Path:
    """Write every file atomically, the manifest last (a bundle without one is unfinished)."""
    from capture.files import write_image, write_npy

    root = Path(root)
    views = []
    for v in bundle.views:
        f = v.files
        write_image(root / f["color"], v.color)
        write_npy(root / f["depth"], v.depth.astype(np.float32))
        write_npy(root / f["normals"], v.normals.astype(np.float32))
        views.append({"name": v.name, "camera": _camera_json(v.camera),
                      "pose": {"qvec_wxyz": v.pose.quaternion.tolist(), "t": v.pose.t.tolist()}, "files": f})
    proxies = []
    for p in bundle.proxies:
        p.mesh.write_ply(root / p.file)
        entry = {"faces": p.faces, "triangles": len(p.mesh.faces), "file": p.file, "error": p.error}
        if p.shell is not None:
            sh = p.shell
            sh.mesh.write_ply(root / sh.file)
            write_npy(root / sh.field_file, sh.field.astype(np.float32))
            entry["shell"] = {"file": sh.file, "offset": sh.offset, "inner": sh.inner, "field_file": sh.field_file,
                              "field_origin": np.asarray(sh.field_origin).tolist(),
                              "field_spacing": sh.field_spacing, "field_shape": list(sh.field.shape)}
        proxies.append(entry)
    write_json(root / MANIFEST, {
        "format": FORMAT, "version": FORMAT_VERSION, "views": views, "proxies": proxies,
        "view_sphere": None if bundle.view_sphere_level is None else {"type": "octahedron",
                                                                        "level": bundle.view_sphere_level},
        "bounding_sphere": {"center": np.asarray(bundle.center).tolist(), "radius": bundle.radius},
        "provenance": bundle.provenance,
    })
    return root


def _get(d: dict, key: str, where: str):
    if not isinstance(d, dict) or key not in d:
        raise CaptureError(f"{where}: missing field {key!r}")
    return d[key]


def _file(root: Path, d: dict, key: str, where: str) -> Path:
    """The bundle file a manifest field names: inside the bundle, or an error naming the field."""
    return contained(root, _get(d, key, where), f"{where}: field {key!r}")


def _positive(value, where: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if not (np.isfinite(number) and number > 0):
        raise CaptureError(f"{where}: must be a positive finite number, got {value!r}")
    return number


def read_bundle(root) -> Bundle:
    """Load and validate a bundle; any missing/corrupt file or old format is named in the error."""
    root = Path(root)
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise CaptureError(f"{mpath}: bundle manifest not found (not a bundle, or an unfinished bake)")
    m = read_json(mpath)
    if m.get("format") != FORMAT:
        raise CaptureError(f"{mpath}: field 'format' is {m.get('format')!r}, expected {FORMAT!r}")
    if m.get("version") != FORMAT_VERSION:
        raise CaptureError(f"{mpath}: bundle format version {m.get('version')!r}; this photoimpostor reads "
                           f"version {FORMAT_VERSION}: re-bake it")
    views = []
    for i, entry in enumerate(_get(m, "views", str(mpath))):
        where = f"{mpath}: views[{i}]"
        try:
            cj = _get(entry, "camera", where)
            camera = Camera(cj["model"], cj["width"], cj["height"], np.array(cj["params"]))
            pj = _get(entry, "pose", where)
            pose = Pose.from_quaternion(pj["qvec_wxyz"], pj["t"])
        except (KeyError, ValueError, TypeError) as e:
            raise CaptureError(f"{where}: invalid camera or pose ({e})") from None
        files = _get(entry, "files", where)
        h, w = camera.height, camera.width
        color_path = _file(root, files, "color", where)
        color = read_image(color_path)  # its header is checked before it is decoded
        if color.shape[:2] != (h, w):
            raise CaptureError(f"{color_path}: size differs from its camera's {w}x{h}")
        depth = read_npy(_file(root, files, "depth", where), (h, w))
        normals = read_npy(_file(root, files, "normals", where), (h, w, 3))
        views.append(ReferenceView(entry["name"], camera, pose, color, depth, normals))
    if not views:
        raise CaptureError(f"{mpath}: no reference views")
    proxies = []
    for i, entry in enumerate(_get(m, "proxies", str(mpath))):
        where = f"{mpath}: proxies[{i}]"
        mesh = read_mesh(_file(root, entry, "file", where))
        shell = None
        if entry.get("shell"):
            sj = entry["shell"]
            try:
                field = read_npy(_file(root, sj, "field_file", f"{where}: shell"), tuple(sj["field_shape"]))
                shell = Shell(read_mesh(_file(root, sj, "file", f"{where}: shell")), float(sj["offset"]),
                              float(sj["inner"]), field, np.array(sj["field_origin"], dtype=np.float64),
                              _positive(sj["field_spacing"], f"{where}: shell field_spacing"), sj["file"],
                              sj["field_file"])
            except (KeyError, TypeError) as e:
                raise CaptureError(f"{where}: invalid shell entry ({e})") from None
        proxies.append(Proxy(entry["faces"], mesh, entry["file"], entry.get("error", {}), shell))
    if not proxies:
        raise CaptureError(f"{mpath}: no proxy meshes")
    vs = m.get("view_sphere")
    level = vs["level"] if vs else None
    if level is not None and len(ViewSphere.octahedron(level).vertices) != len(views):
        raise CaptureError(f"{mpath}: view_sphere level {level} does not match {len(views)} views")
    bs = _get(m, "bounding_sphere", str(mpath))
    try:
        center = np.array(bs["center"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError):
        raise CaptureError(f"{mpath}: bounding_sphere center must be 3 numbers") from None
    if not np.isfinite(center).all():
        raise CaptureError(f"{mpath}: bounding_sphere center must be finite, got {bs['center']!r}")
    radius = _positive(bs.get("radius"), f"{mpath}: bounding_sphere radius")
    return Bundle(views, proxies, level, center, radius, m.get("provenance", {}), root)
