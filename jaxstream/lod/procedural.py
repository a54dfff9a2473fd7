"""Procedural test meshes: NumPy only, deterministic (no global random state).

Closed meshes here are consistently oriented with outward normals: every directed edge
appears exactly once and its reverse exactly once (`is_closed_oriented`). All functions
return (vertices (V, 3) float64, faces (F, 3) int64).

- `demo_mesh`: the default test subject, a bumpy torus with detail at several scales, so
  that each LoD level removes something visible and errors grow level by level.
- `torus`, `terrain`: closed and open grids of any size.
- `bowtie`: two closed components sharing one vertex (non-manifold at that vertex).
- `with_degenerate_and_duplicate_faces`, `unwelded`: valid-but-dirty input for the
  builder's repair paths (docs/design.md).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "demo_mesh",
    "torus",
    "terrain",
    "bowtie",
    "with_degenerate_and_duplicate_faces",
    "unwelded",
    "is_closed_oriented",
]

# The tube of the demo torus is major / minor = 1 / 0.35 times longer around than across;
# splitting the triangle budget in that ratio keeps its quads close to square.
_DEMO_MAJOR, _DEMO_MINOR = 1.0, 0.35


def demo_mesh(n_triangles: int = 100_000) -> tuple[np.ndarray, np.ndarray]:
    """A closed, manifold, watertight torus of about `n_triangles` (within 5% for n >= 2000),
    with bumps, waves, ridges and fine ripples displacing its tube radius."""
    if n_triangles < 18:
        raise ValueError(f"demo_mesh: n_triangles must be at least 18 (a 3 x 3 torus), got {n_triangles}")
    ratio = _DEMO_MAJOR / _DEMO_MINOR
    n_minor = max(3, round(math.sqrt(n_triangles / 2 / ratio)))
    n_major = max(3, round(n_triangles / 2 / n_minor))
    return torus(n_major, n_minor, _DEMO_MAJOR, _DEMO_MINOR, detail=1.0)


def torus(
    n_major: int, n_minor: int, major: float = 1.0, minor: float = 0.35, detail: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """A closed torus grid: n_major x n_minor vertices, 2 * n_major * n_minor triangles.

    `detail` scales the displacement of the tube radius, r = minor * (1 + 0.3 * detail * d)
    with |d| <= 1: detail=1 varies r by +-30%. The surface stays embedded (no
    self-intersection) while minor * (1 + 0.3 * |detail|) < major.
    """
    if n_major < 3 or n_minor < 3:
        raise ValueError(f"torus: n_major and n_minor must be at least 3, got {n_major} x {n_minor}")
    if not 0 < minor * (1 + 0.3 * abs(detail)) < major:
        raise ValueError(f"torus: need 0 < minor * (1 + 0.3 * |detail|) < major, got {minor=}, {major=}, {detail=}")
    u = np.arange(n_major) * (2 * np.pi / n_major)  # around the central axis
    v = np.arange(n_minor) * (2 * np.pi / n_minor)  # around the tube
    uu, vv = np.meshgrid(u, v, indexing="ij")
    r = minor * (1.0 + 0.3 * detail * _torus_detail(uu, vv))
    ring = major + r * np.cos(vv)
    vertices = np.stack([ring * np.cos(uu), ring * np.sin(uu), r * np.sin(vv)], axis=-1).reshape(-1, 3)

    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    i1, j1 = (i + 1) % n_major, (j + 1) % n_minor
    a, b, c, d = i * n_minor + j, i1 * n_minor + j, i1 * n_minor + j1, i * n_minor + j1
    # (d/du x d/dv) points out of the tube, so (a, b, c) with b one step in u and c one step
    # further in v winds counter-clockwise seen from outside.
    faces = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], axis=2).reshape(-1, 3)
    return vertices.astype(np.float64), faces.astype(np.int64)


def _torus_detail(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Displacement in [-1, 1] at four scales. Integer frequencies keep it periodic."""
    broad = np.sin(3 * u) * np.cos(2 * v)  # a few big bulges
    waves = np.sin(9 * u + 5 * v)  # diagonal waves
    ridges = 1.0 - 2.0 * np.abs(np.sin(19 * u) * np.cos(11 * v)) ** 0.5  # sharp creases
    ripples = np.sin(47 * u) * np.sin(17 * v)  # fine texture
    return 0.4 * broad + 0.25 * waves + 0.2 * ridges + 0.15 * ripples


def terrain(n: int, size: float = 1.0, detail: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """An open height field over [-size/2, size/2]^2: (n + 1)^2 vertices, 2 n^2 triangles,
    facing +z, with one open border loop of 4 n edges. Heights reach about `detail * size`."""
    if n < 1:
        raise ValueError(f"terrain: n must be at least 1, got {n}")
    t = np.linspace(-0.5, 0.5, n + 1) * size
    x, y = np.meshgrid(t, t, indexing="ij")
    s, w = x / size * 2 * np.pi, y / size * 2 * np.pi
    height = (
        0.5 * np.sin(s) * np.cos(w)
        + 0.25 * np.sin(3 * s + 2 * w)
        + 0.15 * (1.0 - 2.0 * np.abs(np.sin(7 * s) * np.sin(5 * w)) ** 0.5)
        + 0.1 * np.sin(19 * s) * np.cos(23 * w)
    )
    vertices = np.stack([x, y, detail * size * height], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = i * (n + 1) + j
    b, c, d = a + (n + 1), a + (n + 1) + 1, a + 1  # +x, +x+y, +y: counter-clockwise from +z
    faces = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], axis=2).reshape(-1, 3)
    return vertices.astype(np.float64), faces.astype(np.int64)


def bowtie() -> tuple[np.ndarray, np.ndarray]:
    """Two closed tetrahedra touching at vertex 0 only: 7 vertices, 8 triangles.

    Every edge is used exactly twice, but vertex 0 is non-manifold (its triangles form two
    fans). A builder must keep it welded and must not let simplification move it apart.
    """
    vertices = np.array(
        [
            [0.0, 0.0, 0.0],  # the shared apex
            [1.0, -0.5, -0.5],
            [1.0, 0.5, -0.5],
            [1.0, 0.0, 0.5],
            [-1.0, -0.5, -0.5],
            [-1.0, 0.0, 0.5],
            [-1.0, 0.5, -0.5],
        ]
    )
    # The second tetrahedron mirrors the first through x = 0, so its faces wind the other way.
    faces = np.array(
        [
            [0, 2, 1], [0, 3, 2], [0, 1, 3], [1, 2, 3],
            [0, 4, 6], [0, 6, 5], [0, 5, 4], [4, 5, 6],
        ]
    )  # fmt: skip
    return vertices, faces.astype(np.int64)


def with_degenerate_and_duplicate_faces(
    vertices: np.ndarray, faces: np.ndarray, seed: int = 0, count: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The mesh plus `count` faces of each of four dirty kinds, appended after the original
    faces (which keep their rows), from `np.random.default_rng(seed)`:

    1. repeated index (a, a, b) on an edge of a random face;
    2. zero area with distinct indices (a, b, m): m is a new vertex at the midpoint of edge ab;
    3. exact duplicates of random faces;
    4. rotated duplicates (b, c, a): the same oriented triangle written differently.

    `count` defaults to 1% of the faces (at least 1). New vertices are appended too.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    rng = np.random.default_rng(seed)
    k = max(1, len(faces) // 100) if count is None else int(count)
    pick = faces[rng.integers(0, len(faces), size=(4, k))]  # (4, k, 3): one source face per new face
    a, b, c = pick[..., 0], pick[..., 1], pick[..., 2]
    midpoints = 0.5 * (vertices[a[1]] + vertices[b[1]])
    m = len(vertices) + np.arange(k)
    extra = np.concatenate(
        [
            np.stack([a[0], a[0], b[0]], -1),
            np.stack([a[1], b[1], m], -1),
            pick[2],
            np.stack([b[3], c[3], a[3]], -1),
        ]
    )
    return np.concatenate([vertices, midpoints]), np.concatenate([faces, extra])


def unwelded(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every face corner its own vertex (as STL stores meshes): 3F vertices, faces = arange."""
    faces = np.asarray(faces, dtype=np.int64)
    return np.asarray(vertices, dtype=np.float64)[faces.reshape(-1)], np.arange(faces.size, dtype=np.int64).reshape(-1, 3)


def is_closed_oriented(faces: np.ndarray) -> bool:
    """Every directed edge used exactly once and its reverse exactly once (so every
    undirected edge is used twice, with opposite directions): closed and consistently
    oriented. Faces with a repeated index fail."""
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) == 0:
        return False
    start = faces.reshape(-1)
    end = faces[:, [1, 2, 0]].reshape(-1)
    if np.any(start == end):
        return False
    n = int(faces.max()) + 1
    forward = np.sort(start * n + end)
    backward = np.sort(end * n + start)
    return bool(np.all(forward[1:] != forward[:-1]) and np.array_equal(forward, backward))
