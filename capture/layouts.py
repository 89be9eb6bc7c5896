"""Camera layouts around an object: the thesis's subdivided-octahedron view sphere
(§2.2.2.1) with its subdivision tree for O(log n) lookup (§2.2.2.2), turntable rings,
an upper hemisphere, and a jittered hand-held path. World up is +z."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .pose import Pose

_UP = np.array([0.0, 0.0, 1.0])
_INSIDE_EPS = 1e-12  # tolerance of the spherical-triangle test, for directions on an edge


@dataclass(frozen=True)
class ViewSphere:
    """Unit vertices (V, 3) of a subdivided octahedron and its subdivision tree.

    levels[k] are the faces (F_k, 3) after k subdivisions (8 * 4^k, outward CCW);
    children[k][f] are the 4 faces of level k+1 that face f of level k splits into.
    Vertices are nested: the first vertices of level k are those of level k-1.
    """

    vertices: np.ndarray
    levels: tuple[np.ndarray, ...]
    children: tuple[np.ndarray, ...]

    @classmethod
    def octahedron(cls, level: int) -> "ViewSphere":
        if not 0 <= level <= 8:
            raise ValueError(f"octahedron subdivision level must be in 0..8, got {level}")
        verts = [np.array(v, dtype=np.float64) for v in
                 [(1, 0, 0), (0, 1, 0), (-1, 0, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]]
        faces = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4],
                          [1, 0, 5], [2, 1, 5], [3, 2, 5], [0, 3, 5]])
        levels, children = [faces], []
        for _ in range(level):
            midpoint: dict[tuple[int, int], int] = {}

            def mid(a: int, b: int) -> int:
                key = (min(a, b), max(a, b))
                if key not in midpoint:
                    m = verts[a] + verts[b]
                    verts.append(m / np.linalg.norm(m))
                    midpoint[key] = len(verts) - 1
                return midpoint[key]

            new_faces, kids = [], []
            for a, b, c in levels[-1]:
                ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
                kids.append(range(len(new_faces), len(new_faces) + 4))
                new_faces += [[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]
            levels.append(np.array(new_faces))
            children.append(np.array(kids))
        return cls(np.array(verts), tuple(levels), tuple(children))

    @property
    def faces(self) -> np.ndarray:
        return self.levels[-1]

    def locate(self, direction) -> tuple[np.ndarray, np.ndarray, int]:
        """The leaf face hit by a ray from the center along `direction`, by descending the tree.

        Returns (its 3 vertex ids, barycentric weights of the hit on the flat face, tests made);
        the tests grow as O(log n) in the number of faces.
        """
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        candidates, tests, face = range(8), 0, -1
        for k, faces in enumerate(self.levels):
            best, best_margin = -1, -np.inf
            for f in candidates:
                tests += 1
                margin = self._inside_margin(d, faces[f])
                if margin >= -_INSIDE_EPS:
                    best = f
                    break
                if margin > best_margin:  # keep the nearest face in case rounding misses all
                    best, best_margin = f, margin
            face = best
            if k < len(self.children):
                candidates = self.children[k][face]
        ids = self.faces[face]
        A = self.vertices[ids].T  # columns a, b, c; solve s * d = A w with sum(w) = 1
        w = np.linalg.solve(A, d)
        return ids, w / w.sum(), tests

    def _inside_margin(self, d: np.ndarray, face: np.ndarray) -> float:
        a, b, c = self.vertices[face]
        return min(d @ np.cross(a, b), d @ np.cross(b, c), d @ np.cross(c, a))


def octahedron_directions(level: int) -> np.ndarray:
    return ViewSphere.octahedron(level).vertices


def ring_directions(count: int, elevations_deg) -> np.ndarray:
    """`count` azimuths per ring at each elevation; alternate rings are offset by half a step."""
    dirs = []
    for i, elev in enumerate(np.radians(np.atleast_1d(elevations_deg).astype(float))):
        az = 2 * np.pi * (np.arange(count) + 0.5 * (i % 2)) / count
        dirs.append(np.stack([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az),
                              np.full(count, np.sin(elev))], axis=-1))
    return np.concatenate(dirs)


def hemisphere_directions(count: int, min_elevation_deg: float = 5.0) -> np.ndarray:
    """Fibonacci-spiral directions, evenly spread over the cap above `min_elevation_deg`."""
    z0 = np.sin(np.radians(min_elevation_deg))
    i = np.arange(count) + 0.5
    z = 1 - (1 - z0) * i / count
    az = np.pi * (3 - np.sqrt(5)) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(az), r * np.sin(az), z], axis=-1)


def sphere_directions(count: int) -> np.ndarray:
    """Fibonacci-spiral directions evenly spread over the whole sphere (an unstructured layout)."""
    i = np.arange(count) + 0.5
    z = 1 - 2 * i / count
    az = np.pi * (3 - np.sqrt(5)) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(az), r * np.sin(az), z], axis=-1)


def poses_from_directions(directions: np.ndarray, distance: float, target=(0.0, 0.0, 0.0)) -> list[Pose]:
    target = np.asarray(target, dtype=np.float64)
    return [Pose.look_at(target + distance * d, target, _UP) for d in directions]


CLOSE_FACTOR = 0.6      # of the framing distance: the object's bounding sphere overflows the frame
CLOSE_AIM_OFFSET = 0.25  # of the distance, the aim of a close view wanders off the centre by up to this


def close_poses(count: int, distance: float, target=(0.0, 0.0, 0.0), seed: int = 0) -> list[Pose]:
    """`count` views evenly around the object, elevation alternating between 20-35 and 45-60 degrees;
    the odd ones at CLOSE_FACTOR of `distance`, aimed up to CLOSE_AIM_OFFSET of it off `target`."""
    if count < 2:
        raise ValueError("close:N needs at least 2 views")
    rng = np.random.default_rng(seed)
    target = np.asarray(target, dtype=np.float64)
    poses = []
    for i in range(count):
        azimuth = 2 * np.pi * i / count
        elevation = np.radians(rng.uniform(20, 35) if i % 2 == 0 else rng.uniform(45, 60))
        r = distance * (CLOSE_FACTOR if i % 2 else 1.0)
        center = target + r * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                        np.sin(elevation)])
        aim = target + (rng.uniform(-CLOSE_AIM_OFFSET, CLOSE_AIM_OFFSET, 3) * distance if i % 2 else 0.0)
        poses.append(Pose.look_at(center, aim, _UP))
    return poses


def handheld_poses(count: int, distance: float, target=(0.0, 0.0, 0.0), seed: int = 0,
                   jitter: float = 0.05, roll_deg: float = 4.0) -> list[Pose]:
    """A photographer walking once around the object: smooth azimuth with uneven steps,
    elevation wandering between ~10 and ~50 degrees, jittered distance, aim and roll."""
    rng = np.random.default_rng(seed)
    target = np.asarray(target, dtype=np.float64)
    steps = rng.uniform(0.6, 1.4, count)
    az = 2 * np.pi * np.cumsum(steps) / steps.sum()
    elev = np.radians(30 + 20 * np.sin(2 * az + rng.uniform(0, 2 * np.pi)) + rng.normal(0, 3, count))
    poses = []
    for a, e in zip(az, elev):
        r = distance * (1 + rng.normal(0, jitter))
        center = target + r * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        aim = target + rng.normal(0, jitter * distance * 0.3, 3)
        pose = Pose.look_at(center, aim, _UP)
        roll = np.radians(rng.normal(0, roll_deg))
        c, s = np.cos(roll), np.sin(roll)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        poses.append(Pose(Rz @ pose.R, Rz @ pose.t))
    return poses


def layout_poses(spec: str, distance: float, target=(0.0, 0.0, 0.0), seed: int = 0) -> list[Pose]:
    """Poses from a layout spec:

    octa:K                 subdivided octahedron of level K (6, 18, 66, 258, ... views)
    ring:N@E1,E2,...       N views per turntable ring at elevations E (degrees)
    hemi:N                 N views spread over the upper hemisphere
    sphere:N               N views spread over the whole sphere (Fibonacci spiral)
    handheld:N             N jittered hand-held views around the object
    close:N                N views around and above the object (elevations 20-60 degrees), every other
                           one at CLOSE_FACTOR of the distance, aimed off centre: the object leaves
                           their frame, as in close-ups taken by hand
    """
    kind, _, arg = spec.partition(":")
    try:
        if kind == "octa":
            return poses_from_directions(octahedron_directions(int(arg)), distance, target)
        if kind == "ring":
            count, _, elevs = arg.partition("@")
            elevations = [float(e) for e in elevs.split(",")] if elevs else [20.0]
            return poses_from_directions(ring_directions(int(count), elevations), distance, target)
        if kind == "hemi":
            return poses_from_directions(hemisphere_directions(int(arg)), distance, target)
        if kind == "sphere":
            return poses_from_directions(sphere_directions(int(arg)), distance, target)
        if kind == "handheld":
            return handheld_poses(int(arg), distance, target, seed)
        if kind == "close":
            return close_poses(int(arg), distance, target, seed)
    except ValueError as e:
        raise ValueError(f"layout {spec!r}: {e} (see photoimpostor synth --help)") from None
    raise ValueError(f"layout {spec!r}: unknown kind {kind!r}; use octa:K, ring:N@E1,E2, hemi:N, sphere:N, handheld:N "
                     "or close:N")
