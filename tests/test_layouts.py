import numpy as np
import pytest

from capture.layouts import (ViewSphere, hemisphere_directions, layout_poses, ring_directions)


@pytest.mark.parametrize("level,count", [(0, 6), (1, 18), (2, 66), (3, 258)])
def test_octahedral_levels_give_the_thesis_counts_looking_at_the_center(level, count):
    poses = layout_poses(f"octa:{level}", distance=4.0, target=(0.5, -1.0, 2.0))
    assert len(poses) == count
    target = np.array([0.5, -1.0, 2.0])
    for p in poses:
        x = p.apply(target)
        assert x[2] == pytest.approx(4.0)
        np.testing.assert_allclose(x[:2], 0, atol=1e-12)
    centers = np.array([p.center for p in poses])
    assert len(np.unique(np.round(centers, 9), axis=0)) == count


def test_view_sphere_is_nested_unit_and_closed():
    s2, s3 = ViewSphere.octahedron(2), ViewSphere.octahedron(3)
    np.testing.assert_allclose(np.linalg.norm(s3.vertices, axis=1), 1, atol=1e-15)
    np.testing.assert_array_equal(s3.vertices[:66], s2.vertices)
    assert len(s3.faces) == 8 * 4 ** 3
    # a closed triangulated sphere: V - E + F = 2
    edges = {tuple(sorted(e)) for f in s3.faces for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    assert len(s3.vertices) - len(edges) + len(s3.faces) == 2


def _brute_force_face(sphere, d):
    v = sphere.vertices[sphere.faces]
    margins = np.min(np.stack([np.einsum("fi,i->f", np.cross(v[:, 0], v[:, 1]), d),
                               np.einsum("fi,i->f", np.cross(v[:, 1], v[:, 2]), d),
                               np.einsum("fi,i->f", np.cross(v[:, 2], v[:, 0]), d)]), axis=0)
    return int(np.argmax(margins))


def test_tree_descent_finds_the_same_face_as_brute_force_in_log_tests(rng):
    sphere = ViewSphere.octahedron(4)
    for d in rng.normal(size=(300, 3)):
        ids, w, tests = sphere.locate(d)
        expected = sphere.faces[_brute_force_face(sphere, d / np.linalg.norm(d))]
        assert set(ids) == set(expected)
        assert np.all(w >= -1e-12) and w.sum() == pytest.approx(1)
        assert tests <= 8 + 4 * 4  # 8 root faces, then at most 4 per level: O(log n), not n = 2048
        # the weights reproduce the direction on the flat face
        hit = w @ sphere.vertices[ids]
        np.testing.assert_allclose(hit / np.linalg.norm(hit), d / np.linalg.norm(d), atol=1e-12)


def test_view_on_a_vertex_gets_all_its_weight():
    ids, w, _ = ViewSphere.octahedron(2).locate([0.0, 0.0, 1.0])
    assert w[list(ids).index(4)] == pytest.approx(1.0)


def test_rings_and_hemisphere():
    d = ring_directions(12, [10, 40])
    assert d.shape == (24, 3)
    np.testing.assert_allclose(np.degrees(np.arcsin(d[:, 2])), [10] * 12 + [40] * 12)
    h = hemisphere_directions(50, min_elevation_deg=5)
    assert h.shape == (50, 3) and np.all(np.degrees(np.arcsin(h[:, 2])) > 5)
    np.testing.assert_allclose(np.linalg.norm(h, axis=1), 1)


def test_handheld_path_is_deterministic_and_jittered():
    a = layout_poses("handheld:30", 3.0, seed=3)
    b = layout_poses("handheld:30", 3.0, seed=3)
    c = layout_poses("handheld:30", 3.0, seed=4)
    assert len(a) == 30
    np.testing.assert_array_equal(a[5].R, b[5].R)
    assert not np.allclose(a[5].R, c[5].R)
    distances = [np.linalg.norm(p.center) for p in a]
    assert np.std(distances) > 0.01 and 2.0 < np.mean(distances) < 4.0


@pytest.mark.parametrize("spec,message", [("octa:x", "octa:x"), ("spiral:3", "unknown kind"),
                                          ("octa:12", "level must be in 0..8")])
def test_bad_layout_specs_say_what_is_wrong(spec, message):
    with pytest.raises(ValueError, match=message):
        layout_poses(spec, 3.0)
