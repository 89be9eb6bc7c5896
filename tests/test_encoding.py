"""The bundle's encodings: each round trip within the error its docstring states, invalid pixels kept."""
from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest

from capture.mesh import Mesh, surface_samples
from impostor.bake import conservative_shell
from impostor.cpu import field_distance, in_band
from impostor.encoding import (FIELD_LEVELS, decode_depth, decode_field, decode_normals, depth_quantization,
                               encode_depth, encode_field, encode_normals)


def _unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("near,far,focal", [(1.0, 1.5, 500.0), (1e-3, 2e-3, 800.0), (10.0, 1e4, 200.0),
                                            (1e4, 1e4 + 1, 5000.0)])
def test_depth_codes_resolve_a_sixteenth_of_a_pixel_or_the_range_in_16_bits(rng, near, far, focal):
    depth = rng.uniform(near, far, size=(40, 50))
    depth[1, 1], depth[-2, -2] = near, far
    depth[::7, ::5] = 0
    lo, step = depth_quantization(depth, focal)
    assert lo == near and step == pytest.approx(max((far - near) / 65534, near / focal / 16))
    codes = encode_depth(depth, lo, step)
    assert codes.dtype == np.uint16 and (codes[::7, ::5] == 0).all() and codes[depth > 0].min() >= 1
    back = decode_depth(codes, lo, step)
    assert back.dtype == np.float32 and (back[::7, ::5] == 0).all()
    err = np.abs(back.astype(np.float64) - depth)[depth > 0]
    assert err.max() <= step / 2 + 4e-7 * far  # float32 output adds its own rounding


def test_depth_of_an_empty_view_encodes_to_zeros():
    empty = np.zeros((4, 5))
    codes = encode_depth(empty, *depth_quantization(empty, 100.0))
    assert not codes.any() and not decode_depth(codes, 0.0, 1.0).any()


def test_octahedral_normals_are_within_a_degree_everywhere(rng):
    n = _unit(rng, 20000)
    axes = np.vstack([np.eye(3), -np.eye(3), [[1, 1, 0], [-1, 0, -1], [0, -1, -1]] / np.sqrt(2)])  # folds, poles
    n = np.vstack([n, axes]).reshape(-1, 1, 3)
    back = decode_normals(encode_normals(n))
    assert back.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), 1, atol=1e-6)
    angle = np.degrees(np.arccos(np.clip((back.astype(np.float64) * n).sum(-1), -1, 1)))
    assert angle.max() < 1.0 and angle.mean() < 0.4


def test_invalid_normals_stay_zero():
    n = np.zeros((2, 3, 3))
    n[0, 0] = (0, 0, -1)
    codes = encode_normals(n)
    assert codes.dtype == np.uint8 and (codes[0, 1:] == 0).all() and (codes[0, 0] > 0).all()
    back = decode_normals(codes)
    assert not back[1].any() and np.allclose(back[0, 0], (0, 0, -1))


def test_field_codes_are_within_a_step_and_clip_at_the_range(rng):
    field = rng.uniform(-3, 3, size=(6, 7, 8))
    clip = 1.5
    back = decode_field(encode_field(field, clip), clip)
    assert back.dtype == np.float32
    err = np.abs(back - np.clip(field, -clip, clip))
    assert err.max() <= clip / (FIELD_LEVELS - 1) + 1e-6
    assert back.min() == pytest.approx(-clip) and back.max() == pytest.approx(clip)


def test_the_stored_field_keeps_every_band_decision_of_the_float_field(rng):
    def sphere(resolution):
        m = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution)
        return Mesh(np.asarray(m.vertices), np.asarray(m.triangles))

    source, proxy = sphere(40), sphere(6)
    points, _ = surface_samples(source, 4000)
    shell = conservative_shell(proxy, source, points, 1.0, len(proxy.faces))
    stored = replace(shell, field=decode_field(encode_field(shell.field, shell.field_clip), shell.field_clip))
    X = rng.uniform(-1.3, 1.3, size=(50000, 3))
    exact, kept = in_band(shell, X), in_band(stored, X)
    step = shell.field_clip / (FIELD_LEVELS - 1)
    d = field_distance(shell, X)
    near_a_limit = (np.abs(d + shell.inner) <= step) | (np.abs(d - shell.offset - shell.field_spacing) <= step)
    assert exact.mean() > 0.05 and (exact == kept)[~near_a_limit].all()


@pytest.mark.parametrize("clip_cells", [0.5, 2.0, 6.0])
def test_the_coarse_to_fine_field_is_the_exact_field_clipped(clip_cells):
    from capture.mesh import clipped_signed_distance, grid_nodes

    m = o3d.geometry.TriangleMesh.create_torus(1.0, 0.3, 40, 20)
    torus = Mesh(np.asarray(m.vertices), np.asarray(m.triangles))
    origin, spacing, shape = np.array([-1.5, -1.45, -0.5]), 0.031, (99, 97, 33)
    exact = torus.raycasting_scene().compute_signed_distance(grid_nodes(origin, spacing, shape)).numpy()
    exact = exact.reshape(shape[2], shape[1], shape[0])
    clip = clip_cells * spacing
    fast = clipped_signed_distance(torus, origin, spacing, shape, clip)
    assert fast.shape == exact.shape and fast.dtype == np.float32
    np.testing.assert_array_equal(fast, np.clip(exact, -clip, clip))
