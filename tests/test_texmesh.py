"""The textured-mesh baseline: uv rasterization, texturing from photos, files, and its two renderers."""
import json

import numpy as np
import pytest

from capture import Camera, CaptureError, read_capture, write_model
from capture.colmap import Points3D, SparseModel
from capture.layouts import ViewSphere, poses_from_directions
from capture.mesh import Mesh
from impostor.bake import bake
from impostor.bundle import read_bundle
from impostor.metrics import compare
from impostor.render import render
from impostor.texmesh import (TexmeshOptions, TexturedMesh, rasterize_uv, read_texmesh, texture_from_views,
                              write_texmesh)
from sample_synthetic.synth import SynthSettings, frame_distance, synthesize

SIZE = 96


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    root = tmp_path_factory.mktemp("texmesh")
    synthesize(root / "capture", SynthSettings(scene="torus", layout="octa:1", size=(SIZE, SIZE)), progress=False)
    bake(root / "capture", root / "bundle", (300,), texmesh=TexmeshOptions(faces=3000), progress=False)
    return root


def _square(size_uv=1.0):
    """A unit square in the z = 0 plane as two triangles, mapped onto [0, size_uv]² of the texture."""
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = vertices[faces][..., :2] * size_uv
    return Mesh(vertices, faces).with_normals(), uvs


def test_every_texel_of_a_chart_is_claimed_once_at_its_surface_point():
    mesh, uvs = _square()
    texels = rasterize_uv(mesh, uvs, 16)
    assert len(texels.face) == 16 * 16  # the whole texture, no texel twice
    assert len(set(zip(texels.rows.tolist(), texels.cols.tolist()))) == 256
    # texel (row, col) centre is uv ((col + .5) / 16, (row + .5) / 16); uv = (x, y) on this square
    np.testing.assert_allclose(texels.points[:, 0], (texels.cols + 0.5) / 16, atol=1e-12)
    np.testing.assert_allclose(texels.points[:, 1], (texels.rows + 0.5) / 16, atol=1e-12)
    np.testing.assert_allclose(texels.bary.sum(axis=1), 1, atol=1e-12)


def test_texels_just_outside_a_chart_belong_to_it_clamped_onto_its_border():
    mesh, uvs = _square(0.5)  # the chart covers the top-left quarter of a 16² texture
    texels = rasterize_uv(mesh, uvs, 16)
    assert texels.rows.max() == 8 and texels.cols.max() == 8  # one conservative ring past the 8 x 8 texels
    border = (texels.rows == 8) | (texels.cols == 8)
    assert np.all(texels.points[border][:, :2] <= 1 + 1e-12)  # clamped onto the face, not extrapolated


class _Photo:
    def __init__(self, camera, pose, color, depth=None):
        self.camera, self.pose, self.color, self.depth = camera, pose, color, depth


def test_a_texture_from_one_frontal_photo_reproduces_the_photo():
    mesh, uvs = _square()
    camera = Camera.from_fov(64, 64, 40)
    pose = poses_from_directions(np.array([[0, 0, 1.0]]), 2.0, np.array([0.5, 0.5, 0]))[0]
    rows, cols = np.mgrid[0:64, 0:64]
    photo = np.dstack([rows * 4, cols * 4, np.full_like(rows, 128)]).astype(np.uint8)
    for mode in ("blend", "best"):
        texture = texture_from_views(mesh, uvs, 32, [_Photo(camera, pose, photo)], radius=0.71, mode=mode)
        # each texel's surface point, projected into the photo, has the photo's colour there
        texels = rasterize_uv(mesh, uvs, 32)
        inside = (texels.rows < 32) & (texels.cols < 32)
        uv, _ = camera.project(pose.apply(texels.points[inside]))
        expected = np.stack([(uv[:, 1] - 0.5) * 4, (uv[:, 0] - 0.5) * 4], axis=1)
        got = texture[texels.rows[inside], texels.cols[inside], :2].astype(float)
        assert np.abs(got - expected).max() <= 1.0, mode


def test_the_bundle_carries_a_textured_mesh_made_from_every_photo(work):
    bundle = read_bundle(work / "bundle")
    entry = bundle.texmesh_entry()
    assert entry["faces"] <= 3000 and entry["texture_size"] >= 256
    assert entry["photos"] == sorted(v.name for v in read_capture(work / "capture"))
    tm = read_texmesh(work / "bundle", entry, "texmesh.json")
    assert tm.uvs.shape == (len(tm.faces), 3, 2) and 0 <= tm.uvs.min() and tm.uvs.max() <= 1
    assert tm.texture.shape == (entry["texture_size"],) * 2 + (3,)


def test_a_fold_without_a_photo_reuses_the_atlas_and_textures_from_the_rest(work):
    """The surface's decimation and UV atlas take no photo: a leave-one-out fold's texmesh reuses them
    (UVAtlas varies from call to call, so the reuse shows as equal uvs), its texture is its photos' own."""
    from capture.mesh import read_mesh
    from impostor.bundle import ReferenceView
    from impostor.texmesh import make_texmesh

    capture = read_capture(work / "capture")
    surface = read_mesh(work / "capture" / "gt" / "mesh.ply")
    views = [ReferenceView(v.name, v.camera, v.pose, v.image, v.depth, v.normals) for v in capture]
    options = TexmeshOptions(faces=3000, texture_size=256)
    every = make_texmesh(surface, views, 1.0, options)
    fewer = make_texmesh(surface, views[1:], 1.0, options)
    np.testing.assert_array_equal(every.uvs, fewer.uvs)
    assert not np.array_equal(every.texture, fewer.texture)  # the first photo's colour is gone from it
    every.uvs[:] = 0
    assert make_texmesh(surface, views, 1.0, options).uvs.max() > 0  # each call gets its own copy


def test_a_process_makes_the_atlas_in_a_cache_that_bakes_read_back_and_a_broken_one_is_made_again(work, tmp_path,
                                                                                                    monkeypatch):
    """prefetch_atlas: another process makes the texmesh's surface and UV atlas of a reconstruction into
    a cache folder; texmesh_atlas in this one (nothing in memory) reads them back to the bit (UVAtlas
    varies from call to call, so the reuse shows as equal uvs). Another surface has a file of its own,
    and a cache file that does not hold together is made again, not trusted."""
    import shutil

    from capture.files import write_bytes
    from capture.mesh import Mesh, read_mesh
    from capture.runtime.memo import forget
    from impostor.bake import reconstruction_source
    from impostor import texmesh as texmesh_module
    from impostor.texmesh import atlas_cache_path, prefetch_atlas, prefetched, texmesh_atlas

    recon = tmp_path / "work"
    shutil.copytree(work / "capture", recon)
    read_mesh(work / "capture" / "gt" / "mesh.ply").write_ply(recon / "mesh" / "surface.ply")
    options, cache = TexmeshOptions(faces=3000), tmp_path / "cache"
    assert prefetched(prefetch_atlas(recon, cache, options), cache) == {"returncode": 0}
    surface, _, views, _ = reconstruction_source(recon, read_capture(recon))
    path = atlas_cache_path(cache, surface, options)
    assert path.is_file()
    written = path.read_bytes()
    forget()

    def no_atlas(*args):
        raise AssertionError("UVAtlas called: the cache was not read")

    monkeypatch.setattr(texmesh_module, "uv_atlas", no_atlas)
    mesh, size, uvs, _ = texmesh_atlas(surface, views, surface.bounding_sphere()[1], options, cache)
    monkeypatch.undo()
    assert path.read_bytes() == written
    with np.load(path) as stored:
        np.testing.assert_array_equal(mesh.faces, stored["faces"])
        np.testing.assert_array_equal(uvs, stored[f"uvs_{size}"])
    assert len(mesh.faces) <= 3000
    moved = Mesh(surface.vertices * 1.01, surface.faces)
    assert atlas_cache_path(cache, moved, options) != path
    write_bytes(path, path.read_bytes()[:1000])  # cut short
    forget()
    failed = prefetch_atlas(tmp_path / "nowhere", tmp_path / "cache_of_nothing", options)
    assert prefetched(failed, tmp_path / "cache_of_nothing")["returncode"] != 0  # said, and the bake goes on
    _, _, again, _ = texmesh_atlas(surface, views, surface.bounding_sphere()[1], options, cache)
    assert again.shape == uvs.shape and again.min() >= 0 and again.max() <= 1
    with np.load(path) as stored:  # made again, and written whole
        np.testing.assert_array_equal(again, stored[f"uvs_{size}"])


def _texel_claims(uvs, size):
    """(size, size) int: the faces whose uv triangle holds each texel's centre (strictly inside)."""
    claims = np.zeros((size, size), np.int64)
    for tri in uvs * size:
        lo, hi = np.floor(tri.min(0)).astype(int), np.ceil(tri.max(0)).astype(int)
        cols, rows = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]))
        p = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], 1)
        (a, b), c = tri[1:] - tri[0], p - tri[0]
        det = a[0] * b[1] - a[1] * b[0]
        u, v = (c[:, 0] * b[1] - c[:, 1] * b[0]) / det, (a[0] * c[:, 1] - a[1] * c[:, 0]) / det
        inside = (u > 0) & (v > 0) & (u + v < 1)
        np.add.at(claims, (rows.ravel()[inside].clip(0, size - 1), cols.ravel()[inside].clip(0, size - 1)), 1)
    return claims


def test_an_atlas_made_in_pieces_is_an_atlas_of_the_whole_surface(work):
    """UVAtlas run on partitions of the surface: every corner in the texture, each face a uv triangle of
    its own that no other face's overlaps, and the texture at least as full as one piece fills it."""
    from capture.mesh import read_mesh, simplify_lods
    from impostor.texmesh import atlas_fill, uv_atlas

    surface = simplify_lods(read_mesh(work / "capture" / "gt" / "mesh.ply"), (3000,))[0]
    whole, pieces = uv_atlas(surface, 512), uv_atlas(surface, 512, partitions=4)
    assert pieces.shape == whole.shape == (len(surface.faces), 3, 2)
    assert pieces.min() >= 0 and pieces.max() <= 1
    claims = _texel_claims(pieces, 512)
    assert (claims > 1).sum() <= 0.001 * (claims > 0).sum()  # charts do not overlap
    assert atlas_fill(pieces) > 0.9 * atlas_fill(whole)


def _held_out(bundle, count=3):
    camera = Camera.from_fov(SIZE, SIZE, 50)
    mids = ViewSphere.octahedron(2).vertices[18:]
    dirs = mids[np.linspace(0, len(mids) - 1, count).round().astype(int)]
    return camera, poses_from_directions(dirs, frame_distance(bundle.radius, camera), bundle.center)


def test_texmesh_gl_matches_its_cpu_twin(work):
    bundle = read_bundle(work / "bundle")
    camera, poses = _held_out(bundle)
    for pose in poses:
        gl, cpu = render(bundle, camera, pose, "texmesh"), render(bundle, camera, pose, "texmesh", backend="cpu")
        assert (gl.mask != cpu.mask).mean() < 0.005
        both = gl.mask & cpu.mask
        assert np.abs(gl.color - cpu.color)[both].mean() <= 1 / 255
        assert np.quantile(np.abs(gl.depth - cpu.depth)[both], 0.99) < 1e-4 * bundle.radius  # edges may differ


def test_texmesh_reproduces_new_views_of_the_torus(work, tmp_path):
    """At cameras between the photos, against the scene rendered there: near the vertex-coloured GT mesh."""
    bundle = read_bundle(work / "bundle")
    camera, poses = _held_out(bundle)
    write_model(tmp_path / "cams", SparseModel({1: camera}, [(i + 1, f"h{i}.png", 1, p) for i, p in enumerate(poses)],
                                               Points3D()))
    truth = synthesize(tmp_path / "gt", SynthSettings(scene="torus", cameras=str(tmp_path / "cams")), progress=False)
    scores = {m: [] for m in ("texmesh", "mesh")}
    for view in truth:
        for method in scores:
            r = render(bundle, view.camera, view.pose, method)
            scores[method].append(compare(view.image[..., :3] / 255, view.depth, r.color, r.depth)["psnr_interior"])
    texmesh, mesh = np.mean(scores["texmesh"]), np.mean(scores["mesh"])
    assert texmesh > 27 and texmesh > mesh - 1.5, (texmesh, mesh)  # measured 29.5 and 29.8 dB


def test_a_texmesh_entry_naming_a_file_outside_the_bundle_is_refused(work, tmp_path):
    import shutil

    root = tmp_path / "b"
    shutil.copytree(work / "bundle", root)
    entry = json.loads((root / "texmesh.json").read_text())
    with pytest.raises(CaptureError, match="texture"):
        read_texmesh(root, {**entry, "texture": "../../etc/passwd"}, "texmesh.json")
    (root / entry["obj"]).write_text("v 0 0 0\nvn 0 0 1\nvt 0 0\nf 1/1/1 2/1/2 3/1/3\n")
    with pytest.raises(CaptureError, match="mesh.obj: faces index vertices"):
        read_texmesh(root, entry, "texmesh.json")


def test_write_and_read_keep_the_textured_mesh(tmp_path):
    mesh, uvs = _square()
    texture = np.random.default_rng(0).integers(0, 255, (16, 16, 3), np.uint8)
    tm = TexturedMesh(mesh.vertices, mesh.faces, uvs, texture, mesh.normals)
    entry = write_texmesh(tm, tmp_path)
    back = read_texmesh(tmp_path, entry, "entry")
    np.testing.assert_allclose(back.vertices, tm.vertices, atol=1e-7)
    np.testing.assert_array_equal(back.faces, tm.faces)
    np.testing.assert_allclose(back.uvs, tm.uvs, atol=1e-7)
    np.testing.assert_array_equal(back.texture, tm.texture)


def test_options_are_checked():
    with pytest.raises(ValueError, match="power of two"):
        TexmeshOptions(texture_size=1000)
    with pytest.raises(ValueError, match="mode"):
        TexmeshOptions(mode="nearest")
    with pytest.raises(ValueError, match="atlas_partitions"):
        TexmeshOptions(atlas_partitions=0)
