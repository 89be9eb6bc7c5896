"""A bundle as one glTF 2.0 binary (.glb): what any glTF viewer shows, and what an impostor renderer needs.

Scene 0 ("textured mesh", the default): the texmesh baseline (impostor.texmesh) with its texture as an
unlit material (KHR_materials_unlit: the photos' light is in the texture), or the source mesh with its
vertex colours where the bundle has no textured mesh, and the reference views' cameras.
Scene 1 ("impostor proxies"): the proxy LODs, named `proxy_<faces>`, and the same cameras.
Both under a root node that turns the bundle's frame into glTF's (+Y up, the bundle's units); positions
are stored in the bundle's centred frame (impostor.frame: world minus the bundle's centre, where
float32 keeps its precision), so the root is a rotation.

The impostor's data rides in the top-level `extras.photoimpostor` (GLTF_EXTRAS below documents it):
per reference view its exact pinhole camera (glTF cameras cannot hold a principal point), its pose in
the bundle's world, its colour and depth (the bundle's 16-bit codes as the red and green bytes of an
8-bit image, which browsers decode exactly) as lossless WebP glTF images (EXT_texture_webp); the render options each method uses on
this bundle (impostor.methods.RenderOptions as an object: the shared options flat, each method's own
nested under vdtm, perpixel, refine) and the GLSL #defines they compile into
(impostor.methods.option_defines), the view sphere and the retakes among the views. A renderer that
knows it can draw `perpixel` and `vdtm` from the file alone (the web export does).
"""
from __future__ import annotations

import io
import json
import struct
from pathlib import Path

import numpy as np

from capture import CaptureError
from capture.files import read_image, read_json, write_bytes

from .bundle import MANIFEST, Bundle
from .frame import source_mesh, texmesh

GLTF_EXTRAS = {
    # 2: render_options nested per method (vdtm, perpixel, refine); 3: shader_defines beside them
    "format": "photoimpostor-gltf", "version": 3,
    "conventions": "world_to_gltf: 4x4 row-major, bundle world -> glTF; views[].K = fx, fy, cx, cy in "
                   "pixels with the image origin at the top-left corner (the first pixel's centre is (0.5, 0.5)); "
                   "views[].cam_from_world: R (3x3 row-major) and t, x_cam = R x + t, camera looking along +z, "
                   "y down; depth images: code = 256 red + green, camera z = near + (code - 1) * step, "
                   "code 0 = none; mesh positions are world minus `center`",
}
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_FLOAT, _UNSIGNED_INT = 5126, 5125
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP_TO_EDGE = 9729, 9987, 33071


def gltf_frame(center: np.ndarray, up: np.ndarray) -> np.ndarray:
    """4x4 world -> glTF: `center` to the origin, `up` to +Y (a proper rotation, float64); the root node
    holds its rotation (positions are stored minus `center`)."""
    y = np.asarray(up, np.float64) / np.linalg.norm(up)
    helper = np.array([1.0, 0, 0]) if abs(y[0]) < 0.9 else np.array([0, 0, 1.0])
    x = np.cross(y, helper)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, y, z])  # rows: the new axes in world coordinates
    M[:3, 3] = -M[:3, :3] @ np.asarray(center, np.float64)
    return M


def _quaternion_xyzw(R: np.ndarray) -> list[float]:
    from capture.pose import rotation_to_quaternion

    w, x, y, z = rotation_to_quaternion(R)
    return [float(x), float(y), float(z), float(w)]


class _Builder:
    """Accumulates buffer views, accessors and images into one binary buffer (4-byte aligned)."""

    def __init__(self):
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []
        self.images: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.views.append({"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data),
                           **({"target": target} if target else {})})
        self.blob += data
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, kind: str, target: int, bounds: bool = False) -> int:
        array = np.ascontiguousarray(array)
        component = _UNSIGNED_INT if array.dtype == np.uint32 else _FLOAT
        entry = {"bufferView": self.view(array.tobytes(), target), "componentType": component,
                 "count": int(array.shape[0]) if kind != "SCALAR" or array.ndim == 1 else int(array.size),
                 "type": kind}
        if bounds:
            entry["min"], entry["max"] = array.min(axis=0).tolist(), array.max(axis=0).tolist()
        self.accessors.append(entry)
        return len(self.accessors) - 1

    def image(self, data: bytes, name: str, mime: str = "image/png") -> int:
        self.images.append({"bufferView": self.view(data), "mimeType": mime, "name": name})
        return len(self.images) - 1


def _encoded(array: np.ndarray, kind: str) -> bytes:
    """PNG, or lossless WebP (the reference views: 25 % smaller than PNG on the demo, and exact: lossy WebP
    at quality 98 cost the demo's perpixel 0.7 dB, its chroma subsampling)."""
    from PIL import Image

    out = io.BytesIO()
    if kind == "webp":
        Image.fromarray(array).save(out, format="WEBP", lossless=True, quality=100, method=4)
    else:
        Image.fromarray(array).save(out, format="PNG", optimize=False)
    return out.getvalue()


def _unit(normals: np.ndarray) -> np.ndarray:
    n = np.asarray(normals, np.float64)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 1e-12, n / np.maximum(length, 1e-300), [0.0, 0.0, 1.0])
    return n.astype(np.float32)


def _split_by_uv(faces: np.ndarray, uvs: np.ndarray):
    """Per-corner uvs -> per-vertex: one glTF vertex per (vertex, uv) pair; (source vertex, uv, faces)."""
    corners = np.column_stack([faces.reshape(-1), uvs.reshape(-1, 2).view(np.int64)])  # exact uv bits
    unique, inverse = np.unique(corners, axis=0, return_inverse=True)
    return unique[:, 0], unique[:, 1:].copy().view(np.float64), inverse.reshape(-1, 3).astype(np.uint32)


def write_glb(bundle: Bundle, path, up: np.ndarray) -> dict:
    """Write `bundle` as a .glb at `path` (atomically; module docstring) with `up` (world) as glTF's +Y;
    returns a summary (bytes, what each scene holds)."""
    if bundle.root is None:
        raise CaptureError("a bundle not read from a folder cannot be exported")
    from dataclasses import asdict

    from .frame import centred
    from .methods import RenderOptions, option_defines
    from .render import resolved
    from .views import _retakes, uses_ulr

    world = bundle
    web_options = {m: resolved(world, RenderOptions(), m) for m in ("vdtm", "perpixel")}
    bundle = centred(bundle)  # positions and poses minus the centre (float32 keeps its precision)
    b = _Builder()
    frame = gltf_frame(np.zeros(3), up)
    meshes, materials, textures, samplers, nodes = [], [], [], [], []

    def add_mesh(name, vertices, faces, normals, extra_attributes=None, material=None) -> int:
        attributes = {"POSITION": b.accessor(vertices.astype(np.float32), "VEC3", _ARRAY_BUFFER, bounds=True),
                      "NORMAL": b.accessor(_unit(normals), "VEC3", _ARRAY_BUFFER), **(extra_attributes or {})}
        primitive = {"attributes": attributes, "mode": 4,
                     "indices": b.accessor(faces.astype(np.uint32).reshape(-1), "SCALAR", _ELEMENT_ARRAY_BUFFER)}
        if material is not None:
            primitive["material"] = material
        meshes.append({"name": name, "primitives": [primitive]})
        return len(meshes) - 1

    # scene 0: the textured mesh (or the vertex-coloured source mesh)
    entry = bundle.texmesh_entry()
    if entry is not None:
        tm = texmesh(bundle)
        source, uv, faces = _split_by_uv(tm.faces, tm.uvs)
        samplers.append({"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR, "wrapS": _CLAMP_TO_EDGE,
                         "wrapT": _CLAMP_TO_EDGE})
        textures.append({"sampler": 0, "source": b.image(_encoded(tm.texture, "png"), "texmesh texture")})
        materials.append({"name": "photos", "pbrMetallicRoughness": {
            "baseColorTexture": {"index": 0}, "metallicFactor": 0.0, "roughnessFactor": 1.0},
            "extensions": {"KHR_materials_unlit": {}}})
        shown = add_mesh("texmesh", tm.vertices[source], faces, tm.normals[source],
                         {"TEXCOORD_0": b.accessor(uv.astype(np.float32), "VEC2", _ARRAY_BUFFER)}, material=0)
        shown_name = "texmesh"
    else:
        mesh = source_mesh(bundle)
        colors = (mesh.colors / 255.0 if mesh.colors is not None else np.full((len(mesh.vertices), 3), 0.7))
        materials.append({"name": "vertex colours", "pbrMetallicRoughness": {"metallicFactor": 0.0,
                                                                            "roughnessFactor": 1.0},
                          "extensions": {"KHR_materials_unlit": {}}})
        shown = add_mesh("source mesh", mesh.vertices, mesh.faces,
                         mesh.normals if mesh.normals is not None else mesh.vertex_normals(),
                         {"COLOR_0": b.accessor(colors.astype(np.float32), "VEC3", _ARRAY_BUFFER)}, material=0)
        shown_name = "source mesh"
    nodes.append({"name": shown_name, "mesh": shown})
    shown_node = len(nodes) - 1

    cameras, camera_nodes, views, view_bytes = [], [], [], 0
    depth_codes = {e["name"]: e["depth_code"] for e in read_json(bundle.root / MANIFEST)["views"]}
    flip = np.diag([1.0, -1.0, -1.0])  # our camera looks along +z with y down; glTF's along -z with y up
    for v in bundle.views:
        (fx, fy), (cx, cy) = v.camera.focal, v.camera.principal_point
        w, h = v.camera.size
        cameras.append({"type": "perspective", "name": v.name, "perspective": {
            "yfov": float(2 * np.arctan(h / 2 / fy)), "aspectRatio": float((w / fx) / (h / fy)),
            "znear": float(bundle.radius * 1e-2)}})
        rotation = frame[:3, :3] @ v.pose.R.T @ flip  # in the root's (centred) frame
        nodes.append({"name": f"camera {v.name}", "camera": len(cameras) - 1, "rotation": _quaternion_xyzw(rotation),
                      "translation": (frame[:3, :3] @ v.pose.center + frame[:3, 3]).tolist()})
        camera_nodes.append(len(nodes) - 1)
        color, depth_rg = view_images(bundle, v)
        view_bytes += len(color) + len(depth_rg)
        world_pose = world.views[len(views)].pose
        views.append({"name": v.name, "width": w, "height": h, "K": [fx, fy, cx, cy],
                      "cam_from_world": {"R": world_pose.R.reshape(-1).tolist(), "t": world_pose.t.tolist()},
                      "cam_from_centred": {"R": v.pose.R.reshape(-1).tolist(), "t": v.pose.t.tolist()},
                      "camera_node": camera_nodes[-1],
                      "color_image": b.image(color, f"{v.name} colour", "image/webp"),
                      "depth_image": b.image(depth_rg, f"{v.name} depth codes", "image/webp"),
                      "depth_code": depth_codes[v.name]})

    proxy_nodes, proxies = [], []
    for p in bundle.proxies:
        nodes.append({"name": f"proxy_{p.faces}", "mesh": add_mesh(f"proxy_{p.faces}", p.mesh.vertices,
                                                                   p.mesh.faces, p.mesh.vertex_normals())})
        proxy_nodes.append(len(nodes) - 1)
        proxies.append({"faces": p.faces, "node": proxy_nodes[-1], "mesh": nodes[-1]["mesh"], "error": p.error})

    matrix = frame.T.reshape(-1).tolist()  # glTF matrices are column-major
    nodes.append({"name": "photoimpostor (textured mesh)", "matrix": matrix, "children": [shown_node, *camera_nodes]})
    root_shown = len(nodes) - 1
    nodes.append({"name": "photoimpostor (impostor proxies)", "matrix": matrix, "children": proxy_nodes})
    root_proxies = len(nodes) - 1

    b.blob += b"\0" * (-len(b.blob) % 4)
    gltf = {
        "asset": {"version": "2.0", "generator": "photoimpostor"},
        "extensionsUsed": ["KHR_materials_unlit", "EXT_texture_webp"],  # webp: the reference views' images
        "scene": 0,
        "scenes": [{"name": "textured mesh", "nodes": [root_shown]},
                   {"name": "impostor proxies", "nodes": [root_proxies]}],
        "nodes": nodes, "meshes": meshes, "materials": materials, "cameras": cameras,
        "accessors": b.accessors, "bufferViews": b.views, "buffers": [{"byteLength": len(b.blob)}],
        "images": b.images,
        **({"textures": textures, "samplers": samplers} if textures else {}),
        "extras": {"photoimpostor": {
            **GLTF_EXTRAS, "world_to_gltf": gltf_frame(world.center, up).reshape(-1).tolist(),
            "center": np.asarray(world.center).tolist(), "radius": bundle.radius,
            "views": views, "proxies": proxies, "shown_node": shown_node,
            "render_options": {m: asdict(o) for m, o in web_options.items()},
            "shader_defines": {m: option_defines(m, o, ulr=uses_ulr(world, o)) for m, o in web_options.items()},
            "method": bundle.method, "relightable": bundle.relightable,
            "view_sphere": None if bundle.view_sphere_level is None else {
                "level": bundle.view_sphere_level, "faces": bundle.view_sphere().faces.tolist(),
                "vertices": bundle.view_sphere().vertices.tolist()},
            "retakes": np.argwhere(_retakes(bundle)).tolist(),
            "constants": shared_constants()}},
    }
    data = _glb(gltf, bytes(b.blob))
    write_bytes(path, data)
    return {"path": str(path), "bytes": len(data), "shown": shown_name, "views": len(views),
            "proxies": [p.faces for p in bundle.proxies], "images": len(b.images), "view_image_bytes": view_bytes}


def view_images(bundle: Bundle, view) -> tuple[bytes, bytes]:
    """A reference view's colour and depth codes (red = high byte, green = low) as lossless WebP."""
    codes = read_image(bundle.root / view.files(bundle.relightable)["depth"], keep_16bit=True).astype(np.uint16)
    return (_encoded(np.ascontiguousarray(view.color[..., :3]), "webp"),
            _encoded(np.dstack([codes >> 8, codes & 255, np.zeros_like(codes)]).astype(np.uint8), "webp"))


def shared_constants() -> dict:
    """What a renderer of the impostor must agree on with this project's (impostor.methods), the GLSL
    #defines among them (glsl_defines)."""
    from . import methods

    return {"MAX_CANDIDATES": methods.MAX_CANDIDATES, "MAX_BAND_CROSSINGS": methods.MAX_BAND_CROSSINGS,
            "ULR_THRESHOLD": methods.ULR_THRESHOLD, "ANGLE_FLOOR": methods._ANGLE_FLOOR,
            "FACING_AWAY_COS": methods.FACING_AWAY_COS, "EARLY_OUT_PIXELS": methods.EARLY_OUT_PIXELS,
            "glsl_defines": methods.glsl_defines()}


def _glb(gltf: dict, blob: bytes) -> bytes:
    text = json.dumps(gltf, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(text), b"JSON") + text
            + struct.pack("<I4s", len(blob), b"BIN\0") + blob)


def read_glb(path) -> tuple[dict, bytes]:
    """The JSON and the binary chunk of a .glb, checked (errors name the file)."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) < 20 or data[:4] != b"glTF":
        raise CaptureError(f"{path}: not a glTF binary (no 'glTF' magic)")
    version, total = struct.unpack_from("<II", data, 4)
    if version != 2 or total != len(data):
        raise CaptureError(f"{path}: glTF version {version}, length {total} for {len(data)} bytes")
    length, kind = struct.unpack_from("<I4s", data, 12)
    if kind != b"JSON":
        raise CaptureError(f"{path}: the first chunk is not JSON")
    gltf = json.loads(data[20:20 + length])
    offset = 20 + length
    blob = b""
    if offset + 8 <= len(data):
        blob_length, kind = struct.unpack_from("<I4s", data, offset)
        if kind != b"BIN\0" or offset + 8 + blob_length > len(data):
            raise CaptureError(f"{path}: a malformed binary chunk")
        blob = data[offset + 8:offset + 8 + blob_length]
    return gltf, blob


def buffer_view_bytes(gltf: dict, blob: bytes, index: int) -> bytes:
    view = gltf["bufferViews"][index]
    start = view.get("byteOffset", 0)
    return blob[start:start + view["byteLength"]]
