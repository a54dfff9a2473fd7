"""Procedural meshes: sizes, closedness, orientation, determinism, dirty-input helpers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxstream.lod.procedural import (
    bowtie,
    demo_mesh,
    is_closed_oriented,
    terrain,
    torus,
    unwelded,
    with_degenerate_and_duplicate_faces,
)


def signed_volume(vertices, faces):
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def undirected_edge_uses(faces):
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return counts


def components(faces, num_vertices):
    """Connected components of triangles through shared edges (not shared vertices)."""
    parent = np.arange(len(faces))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owner = np.repeat(np.arange(len(faces)), 3)
    first = {}
    for (a, b), f in zip(map(tuple, edges), owner):
        if (a, b) in first:
            parent[find(f)] = find(first[(a, b)])
        else:
            first[(a, b)] = f
    return len({find(f) for f in range(len(faces))})


def check_arrays(vertices, faces):
    assert vertices.dtype == np.float64 and vertices.ndim == 2 and vertices.shape[1] == 3
    assert faces.dtype == np.int64 and faces.ndim == 2 and faces.shape[1] == 3
    assert faces.min() >= 0 and faces.max() < len(vertices)
    assert np.isfinite(vertices).all()


# ---------------------------------------------------------------- demo mesh


def test_demo_mesh_default_is_about_100k_closed_and_outward():
    vertices, faces = demo_mesh()
    check_arrays(vertices, faces)
    assert abs(len(faces) - 100_000) <= 5_000
    assert is_closed_oriented(faces)
    assert np.all(undirected_edge_uses(faces) == 2)
    assert signed_volume(vertices, faces) > 0  # outward normals enclose positive volume
    assert len(np.unique(faces)) == len(vertices)  # no unused vertices
    # Torus: Euler characteristic V - E + F = 0, one component (genus 1).
    assert len(vertices) - len(faces) * 3 // 2 + len(faces) == 0


@pytest.mark.parametrize("n", [2_000, 3_000, 10_000, 50_000, 250_000])
def test_demo_mesh_sizes(n):
    vertices, faces = demo_mesh(n)
    assert abs(len(faces) - n) <= 0.05 * n
    assert is_closed_oriented(faces)


def test_demo_mesh_is_deterministic():
    a, b = demo_mesh(5_000), demo_mesh(5_000)
    assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()


def test_demo_mesh_is_watertight_for_trimesh():
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.Trimesh(*demo_mesh(20_000), process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.is_volume


def test_demo_mesh_has_detail_at_several_scales():
    """The tube radius varies, and not only slowly: its spectrum around the ring has weight
    at low, middle and high frequencies."""
    n_major, n_minor = 400, 140
    vertices, _ = torus(n_major, n_minor, detail=1.0)
    grid = vertices.reshape(n_major, n_minor, 3)
    ring = np.hypot(grid[..., 0], grid[..., 1]) - 1.0
    radius = np.hypot(ring, grid[..., 2])  # distance from the tube's centre circle
    assert radius.std() > 0.03 * 0.35
    spectrum = np.abs(np.fft.rfft(radius - radius.mean(), axis=0)).mean(axis=1)
    total = spectrum.sum()
    for band in [(1, 6), (6, 30), (30, 80)]:
        assert spectrum[band[0] : band[1]].sum() > 0.05 * total, band


def test_demo_mesh_rejects_tiny_sizes():
    with pytest.raises(ValueError, match="n_triangles"):
        demo_mesh(5)


# ---------------------------------------------------------------- torus and terrain


@pytest.mark.parametrize("detail", [0.0, 0.5, 1.0])
def test_torus_counts_closed_and_outward(detail):
    vertices, faces = torus(24, 10, detail=detail)
    check_arrays(vertices, faces)
    assert len(vertices) == 240 and len(faces) == 480
    assert is_closed_oriented(faces)
    # Each face normal points away from the tube's centre circle.
    centroid = vertices[faces].mean(axis=1)
    normal = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    axis_point = centroid.copy()
    axis_point[:, 2] = 0
    axis_point[:, :2] /= np.linalg.norm(axis_point[:, :2], axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", normal, centroid - axis_point) > 0)


def test_torus_without_detail_is_exact():
    vertices, _ = torus(16, 8, major=2.0, minor=0.5)
    ring = np.hypot(vertices[:, 0], vertices[:, 1]) - 2.0
    np.testing.assert_allclose(np.hypot(ring, vertices[:, 2]), 0.5, atol=1e-12)


def test_torus_rejects_bad_arguments():
    with pytest.raises(ValueError, match="at least 3"):
        torus(2, 8)
    with pytest.raises(ValueError, match="minor"):
        torus(8, 8, major=1.0, minor=0.9, detail=1.0)


def test_terrain_is_open_with_one_border_loop_and_faces_up():
    n = 12
    vertices, faces = terrain(n, size=2.0, detail=0.2)
    check_arrays(vertices, faces)
    assert len(vertices) == (n + 1) ** 2 and len(faces) == 2 * n * n
    assert not is_closed_oriented(faces)
    counts = undirected_edge_uses(faces)
    assert set(counts.tolist()) == {1, 2} and (counts == 1).sum() == 4 * n
    # Border edges form one loop: every border vertex has two border edges, one component.
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    keys = {tuple(e) for e in directed}
    border = [tuple(e) for e in directed if (e[1], e[0]) not in keys]
    nxt = dict(border)
    assert len(nxt) == len(border) == 4 * n
    start, walk, steps = border[0][0], border[0][1], 1
    while walk != start:
        walk, steps = nxt[walk], steps + 1
    assert steps == 4 * n
    normal = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    assert np.all(normal[:, 2] > 0)
    assert np.ptp(vertices[:, 2]) > 0.05 and np.abs(vertices[:, :2]).max() == pytest.approx(1.0)


# ---------------------------------------------------------------- bowtie


def test_bowtie_two_closed_components_sharing_one_vertex():
    vertices, faces = bowtie()
    check_arrays(vertices, faces)
    assert is_closed_oriented(faces)
    assert components(faces, len(vertices)) == 2
    halves = [set(faces[:4].reshape(-1)), set(faces[4:].reshape(-1))]
    assert halves[0] & halves[1] == {0}
    assert signed_volume(vertices, faces[:4]) > 0 and signed_volume(vertices, faces[4:]) > 0


# ---------------------------------------------------------------- dirty input


def test_degenerate_and_duplicate_faces():
    vertices, faces = torus(20, 10)
    v2, f2 = with_degenerate_and_duplicate_faces(vertices, faces, seed=3, count=5)
    check_arrays(v2, f2)
    assert len(f2) == len(faces) + 20 and len(v2) == len(vertices) + 5
    np.testing.assert_array_equal(f2[: len(faces)], faces)
    np.testing.assert_array_equal(v2[: len(vertices)], vertices)
    extra = f2[len(faces) :]
    repeated = (extra[:, 0] == extra[:, 1]) | (extra[:, 1] == extra[:, 2]) | (extra[:, 0] == extra[:, 2])
    assert repeated.sum() == 5
    a, b, c = (v2[extra[:, k]] for k in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    assert ((area < 1e-12) & ~repeated).sum() == 5  # midpoint triangles: zero area, distinct indices
    canonical = {tuple(np.roll(f, -int(np.argmin(f)))) for f in faces}  # rotation-invariant, winding kept
    dups = [f for f in extra if tuple(np.roll(f, -int(np.argmin(f)))) in canonical]
    assert len(dups) == 10  # exact and rotated duplicates


def test_dirty_helpers_are_deterministic_per_seed():
    mesh = torus(20, 10)
    a = with_degenerate_and_duplicate_faces(*mesh, seed=1)
    b = with_degenerate_and_duplicate_faces(*mesh, seed=1)
    c = with_degenerate_and_duplicate_faces(*mesh, seed=2)
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[0], b[0])
    assert not np.array_equal(a[1], c[1])
    assert len(a[1]) == 400 + 4 * 4  # default count: 1% of the faces


def test_unwelded_keeps_the_geometry():
    vertices, faces = torus(10, 6, detail=1.0)
    v2, f2 = unwelded(vertices, faces)
    check_arrays(v2, f2)
    assert len(v2) == 3 * len(faces)
    np.testing.assert_array_equal(v2[f2], vertices[faces])


def test_is_closed_oriented_catches_flips_holes_and_degenerates():
    _, faces = torus(8, 5)
    assert is_closed_oriented(faces)
    flipped = faces.copy()
    flipped[3] = flipped[3, ::-1]
    assert not is_closed_oriented(flipped)
    assert not is_closed_oriented(faces[1:])
    assert not is_closed_oriented(np.concatenate([faces, faces[:1]]))
    assert not is_closed_oriented(np.array([[0, 0, 1]]))
    assert not is_closed_oriented(np.zeros((0, 3), dtype=np.int64))


def test_modules_do_not_import_jax():
    code = (
        "import sys; import jaxstream.lod.procedural, jaxstream.lod.meshio, jaxstream.lod.assetio, "
        "jaxstream.lod.report; assert 'jax' not in sys.modules, 'jax was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
