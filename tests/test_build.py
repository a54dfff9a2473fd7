"""The LoD builder: limits, monotonic errors, nested spheres, and cuts that never crack."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh

from jaxstream.lod import LodConfig, MeshError, build_lod, select_clusters
from jaxstream.lod import procedural as P
from jaxstream.lod.select import FLT_MAX
from jaxstream.lod.simplify import remove_doubled_triangles, simplify_group

from lodcheck import EdgeChecker, random_views

CFG = LodConfig()


@pytest.fixture(scope="module")
def closed():
    return build_lod(*P.demo_mesh(12_000))


@pytest.fixture(scope="module")
def open_mesh():
    return build_lod(*P.terrain(60, detail=0.2))


BOUND = LodConfig(error_metric="bound")


@pytest.fixture(scope="module")
def closed_bound():
    return build_lod(*P.demo_mesh(12_000), BOUND)


def test_builder_does_not_import_jax():
    code = "import sys, jaxstream.lod, jaxstream.lod.build; assert 'jax' not in sys.modules, sorted(m for m in sys.modules if m.startswith('jax'))"
    subprocess.run([sys.executable, "-c", code], check=True)


# ----------------------------------------------------------------------------- limits
@pytest.mark.parametrize("name", ["closed", "open_mesh"])
def test_limits(name, request):
    a = request.getfixturevalue(name)
    assert a.cluster_triangle_count.max() <= CFG.cluster_triangles
    assert a.cluster_triangle_count.min() >= 1
    assert a.cluster_vertex_count.max() <= CFG.cluster_vertices
    assert a.group_cluster_count.max() <= CFG.group_clusters
    assert a.group_cluster_count.min() >= 1
    assert a.node_child_count.max() <= CFG.node_width
    # Unique vertices per cluster, counted here independently.
    for c in range(0, a.num_clusters, 7):
        assert np.unique(a.cluster_triangles([c])).size == a.cluster_vertex_count[c]
    # Every group's clusters are contiguous and belong to it; every node leaf is one group.
    for g in range(a.num_groups):
        sl = slice(a.group_cluster_offset[g], a.group_cluster_offset[g] + a.group_cluster_count[g])
        assert np.all(a.cluster_group[sl] == g)
    leaves = a.node_group[a.node_group >= 0]
    assert np.array_equal(np.sort(leaves), np.arange(a.num_groups))
    assert np.all(a.node_child_count[a.node_group >= 0] == 0)


def test_level0_is_the_input_and_fill(closed):
    l0 = closed.cluster_lod_level == 0
    assert closed.cluster_triangle_count[l0].sum() == 12_000 or abs(closed.cluster_triangle_count[l0].sum() - 12_000) < 600
    assert closed.cluster_triangle_count[l0].mean() >= 100
    assert np.all(closed.cluster_generating_group[l0] == -1)
    assert np.all(closed.cluster_generating_group[~l0] >= 0)


def test_closed_mesh_ends_in_one_root_cluster(closed):
    top = closed.group_lod_level == closed.num_levels - 1
    assert top.sum() == 1 and closed.group_cluster_count[top][0] == 1
    assert closed.group_terminal.sum() == 1
    assert closed.group_error[top][0] == FLT_MAX
    assert closed.group_stuck.sum() == 0


# ----------------------------------------------------------------------------- metrics
def _contains(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    o, i = outer.astype(np.float64), inner.astype(np.float64)
    return np.linalg.norm(o[:, :3] - i[:, :3], axis=1) + i[:, 3] <= o[:, 3]


@pytest.mark.parametrize("name", ["closed", "open_mesh", "closed_bound"])
def test_monotonic_error_and_nested_spheres(name, request):
    a = request.getfixturevalue(name)
    has = a.cluster_generating_group >= 0
    g = a.cluster_group[has]
    x = a.cluster_generating_group[has]
    assert np.all(a.group_error[g] >= a.group_error[x])
    # Strictly larger wherever the child's error is not zero (a flat region may measure 0).
    strict = ~a.group_terminal[g] & (a.group_error[x] > 0)
    assert strict.sum() > 0
    assert np.all(a.group_error[g][strict] > a.group_error[x][strict])
    assert np.all(a.group_lod_level[g] > a.group_lod_level[x])
    assert np.all(_contains(a.group_sphere[g], a.group_sphere[x]))
    # Spheres hold their own vertices (in float64 from the stored float32 values).
    cl = np.repeat(np.arange(a.num_clusters), a.cluster_triangle_count)
    corners = a.vertices[a.triangles].astype(np.float64)
    for spheres, owner in ((a.cluster_sphere, cl), (a.group_sphere, a.cluster_group[cl])):
        s = spheres[owner].astype(np.float64)
        d = np.linalg.norm(corners - s[:, None, :3], axis=2).max(axis=1)
        assert np.all(d <= s[:, 3])
    # Nodes: children inside parents, parent error the max of its children.
    inner = np.flatnonzero(a.node_child_count > 0)
    parent = np.repeat(inner, a.node_child_count[inner])
    child = np.concatenate([np.arange(a.node_child_offset[i], a.node_child_offset[i] + a.node_child_count[i]) for i in inner])
    assert np.all(child > parent)
    assert np.all(_contains(a.node_sphere[parent], a.node_sphere[child]))
    assert np.all(a.node_error[parent] >= a.node_error[child])
    leaf = a.node_group >= 0
    assert np.array_equal(a.node_sphere[leaf], a.group_sphere[a.node_group[leaf]])
    assert np.array_equal(a.node_error[leaf], a.group_error[a.node_group[leaf]])
    assert a.node_error[0] == FLT_MAX


def _exact_distances(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Brute force: every point against every triangle (trimesh's closest point, exact)."""
    best = np.full(points.shape[0], np.inf)
    step = max(1, 200_000 // triangles.shape[0])
    for s in range(0, points.shape[0], step):
        p = points[s : s + step]
        q = np.repeat(p, triangles.shape[0], axis=0)
        t = np.tile(triangles, (p.shape[0], 1, 1))
        d = np.linalg.norm(trimesh.triangles.closest_point(t, q) - q, axis=1)
        best[s : s + step] = d.reshape(p.shape[0], -1).min(axis=1)
    return best


@pytest.mark.parametrize("mesh", ["torus", "terrain"])
def test_error_bounds_exact_deviation(mesh):
    v, f = P.demo_mesh(3_000) if mesh == "torus" else P.terrain(36, detail=0.3)
    a = build_lod(v, f, BOUND)
    checked = 0
    for g in np.flatnonzero(~a.group_terminal):
        own = np.arange(a.group_cluster_offset[g], a.group_cluster_offset[g] + a.group_cluster_count[g])
        made = np.flatnonzero(a.cluster_generating_group == g)
        if made.size == 0:
            continue
        points = a.vertices[np.unique(a.cluster_triangles(own))].astype(np.float64)
        surface = a.vertices[a.cluster_triangles(made)].astype(np.float64)
        exact = _exact_distances(points, surface).max()
        assert a.group_error[g] >= exact, (g, a.group_error[g], exact)
        checked += 1
    assert checked >= 3


def _brute_force_quadric_error(points, faces, collapses, final):
    """meshoptimizer's error by its definition, one collapse at a time, with no quadric matrices:
    replay the collapses in order, keep the set of input vertices merged into each vertex, and
    measure each removed set (and each survivor's final set) by the sqrt(2 area)-weighted mean
    squared distance from the final position to the planes of the sets' corner triangles."""
    n = points.shape[0]
    members = {v: [v] for v in range(n)}
    survivor = np.arange(n)
    for keep, gone in collapses:
        survivor[survivor == gone] = keep
    corner_tris = [[] for _ in range(n)]
    for t, tri in enumerate(faces):
        for v in tri:
            corner_tris[v].append(t)

    def mean_sq(vertex_set, p):
        num = den = 0.0
        for v in vertex_set:
            for t in corner_tris[v]:
                a, b, c = points[faces[t]]
                nrm = np.cross(b - a, c - a)
                area2 = np.linalg.norm(nrm)
                if area2 == 0.0:
                    continue
                d = np.dot(nrm / area2, p - a)
                num += np.sqrt(area2) * d * d
                den += np.sqrt(area2)
        return num / den if den else 0.0

    worst = 0.0
    for keep, gone in collapses:
        worst = max(worst, mean_sq(members[gone], final[survivor[gone]]))
        members[keep] = members[keep] + members.pop(gone)
    for v, group in members.items():
        worst = max(worst, mean_sq(group, final[v]))
    return float(np.sqrt(worst))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_quadric_error_equals_brute_force_over_the_collapses(seed):
    import fast_simplification

    from jaxstream.lod.simplify import quadric_error

    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(sphere.vertices) * (1.0 + 0.05 * rng.standard_normal((len(sphere.vertices), 1)))
    f = np.asarray(sphere.faces, dtype=np.int64)
    out_v, out_f, collapses = fast_simplification.simplify(v, f.astype(np.int32), target_reduction=0.6, agg=4.0, return_collapses=True)
    collapses = np.asarray(collapses, dtype=np.int64).reshape(-1, 2)
    assert collapses.shape[0] > 50
    parent = np.arange(len(v))
    parent[collapses[:, 1]] = collapses[:, 0]
    root = parent.copy()
    for _ in range(len(v)):
        root = parent[root]
    mapped = root[f]
    alive = (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
    survivors = np.unique(mapped[alive])
    assert np.array_equal(np.searchsorted(survivors, mapped[alive]), out_f)  # the map is the library's
    final = v.copy()
    final[survivors] = out_v
    ours = quadric_error(v, f, final, parent)
    exact = _brute_force_quadric_error(v, f, collapses.tolist(), final)
    assert exact > 1e-4
    assert ours == pytest.approx(exact, rel=1e-9)
    # Nothing collapsed: a vertex measured at its own position is on all its planes.
    assert quadric_error(v, f, v, np.arange(len(v))) < 1e-6  # the square root of rounding noise


def test_edge_length_limit():
    from jaxstream.lod.simplify import edge_length_limit

    equilateral = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, np.sqrt(3.0), 0.0]])
    assert edge_length_limit(equilateral, np.array([[0, 1, 2]])) == pytest.approx(2.0)  # the shortest edge
    wire = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 0.1, 0.0]])
    assert edge_length_limit(wire, np.array([[0, 1, 2]])) == pytest.approx(np.hypot(10.0, 0.1) / 2)  # longest / 2
    both = np.concatenate([equilateral, wire])
    assert edge_length_limit(both, np.array([[0, 1, 2], [3, 4, 5]])) == pytest.approx(np.hypot(10.0, 0.1) / 2)


def _child_error(a):
    child = np.zeros(a.num_groups)
    has = a.cluster_generating_group >= 0
    np.maximum.at(child, a.cluster_group[has], a.group_error[a.cluster_generating_group[has]].astype(np.float64))
    return child


def test_sample_metric_merges_children_and_caps_by_edge_length(closed):
    # merge_previous: a group's error is at least 1.5 times the largest error it was made from.
    child = _child_error(closed)
    inner = ~closed.group_terminal
    assert np.all(closed.group_error[inner] >= 1.5 * child[inner] * (1 - 1e-6))
    # The edge cap, set low enough to bind: level 0 groups get min(quadric error, cap).
    from jaxstream.lod.simplify import edge_length_limit

    limit = 1e-3
    capped = build_lod(*P.demo_mesh(12_000), LodConfig(error_edge_limit=limit))
    level0 = np.flatnonzero((closed.group_lod_level == 0) & inner)
    assert np.array_equal(capped.group_lod_level, closed.group_lod_level)  # the cap changes errors only
    bound_hit = 0
    for g in level0:
        own = np.arange(closed.group_cluster_offset[g], closed.group_cluster_offset[g] + closed.group_cluster_count[g])
        tris = closed.cluster_triangles(own)
        cap = limit * edge_length_limit(closed.vertices.astype(np.float64), tris)
        want = min(float(closed.group_error[g]), cap)
        assert capped.group_error[g] == pytest.approx(want, rel=1e-4)
        bound_hit += cap < closed.group_error[g]
    assert bound_hit > 0


def test_error_metric_names_the_cache_key_and_the_report(closed, closed_bound):
    assert LodConfig().error_metric == "sample"
    assert LodConfig().digest() != BOUND.digest()
    assert "quadric estimate" in str(closed.report()) and "deviation bound" in str(closed_bound.report())
    assert closed.report().totals["error_metric"] == "sample"
    # The conservative bound is the larger measure, level 0 included.
    l0 = (closed.group_lod_level == 0) & ~closed.group_terminal
    assert np.median(closed_bound.group_error[l0]) > np.median(closed.group_error[l0])
    with pytest.raises(ValueError, match="error_metric"):
        LodConfig(error_metric="quadric")
    with pytest.raises(ValueError, match="error_merge_previous"):
        LodConfig(error_merge_previous=0.5)


# ----------------------------------------------------------------------------- the cut
@pytest.mark.parametrize("name", ["closed", "open_mesh", "closed_bound"])
def test_watertight_cut_random_views(name, request):
    a = request.getfixturevalue(name)
    check = EdgeChecker(a)
    levels_seen = set()
    for eye, thr in random_views(a, 60, seed=1):
        cut = select_clusters(a, eye, thr)
        assert cut.size > 0
        assert not check.problems(cut), (eye, thr, check.problems(cut))
        levels_seen.update(np.unique(a.cluster_lod_level[cut]).tolist())
    assert len(levels_seen) >= 3  # the views really mix levels


def test_cut_gets_finer_as_threshold_falls(closed):
    eye = closed.node_sphere[0, :3] + np.array([0.0, 0.0, 3.0], dtype=np.float32)
    thresholds = np.geomspace(1e-1, 1e-5, 12)
    sizes = [int(closed.cluster_triangle_count[select_clusters(closed, eye, t)].sum()) for t in thresholds]
    assert all(b >= a for a, b in zip(sizes, sizes[1:])), sizes
    assert sizes[0] < sizes[-1]
    finest = select_clusters(closed, eye, 0.0)
    assert np.array_equal(finest, np.flatnonzero(closed.cluster_lod_level == 0))
    coarsest = select_clusters(closed, eye, 1e9)
    assert np.array_equal(coarsest, np.flatnonzero(closed.group_terminal[closed.cluster_group]))


@pytest.mark.parametrize(
    "transform",
    [
        lambda v: v * 1e-5,
        lambda v: v * 1e5,
        lambda v: v * 1e3 + np.array([1e6, -1e6, 5e5]),
    ],
    ids=["scale 1e-5", "scale 1e5", "a million units away"],
)
def test_watertight_at_extreme_scales(transform):
    v, f = P.demo_mesh(4_000)
    a = build_lod(transform(v), f)
    check = EdgeChecker(a)
    assert a.group_stuck.sum() == 0
    for eye, thr in random_views(a, 25, seed=2):
        assert not check.problems(select_clusters(a, eye, thr))


def test_unit_mesh_a_million_units_away_is_repaired_not_crashed():
    # At 1e6, float32 spacing is 0.0625: a torus of radius 0.1 collapses onto a coarse grid.
    v, f = P.demo_mesh(2_000)
    a = build_lod(v * 0.1 + 1e6, f)
    rep = a.build_info["repairs"]
    assert rep["vertices_welded"] > 0 and rep["degenerate_triangles_removed"] > 0
    check = EdgeChecker(a)
    for eye, thr in random_views(a, 10, seed=3):
        assert not check.problems(select_clusters(a, eye, thr))


def test_degenerate_and_duplicate_faces():
    v, f = P.with_degenerate_and_duplicate_faces(*P.demo_mesh(4_000), seed=4)
    a = build_lod(v, f)
    rep = a.build_info["repairs"]
    assert rep["degenerate_triangles_removed"] >= 40
    assert rep["duplicate_triangles_removed"] >= 80
    check = EdgeChecker(a)
    for eye, thr in random_views(a, 25, seed=5):
        assert not check.problems(select_clusters(a, eye, thr))


def test_unwelded_soup_is_welded():
    v, f = P.unwelded(*P.demo_mesh(3_000))
    a = build_lod(v, f)
    assert a.build_info["repairs"]["vertices_welded"] > 0
    assert a.group_stuck.sum() == 0
    assert a.group_cluster_count[a.group_terminal].sum() == 1


def test_two_closed_meshes_sharing_one_vertex():
    """A non-manifold vertex shared by two groups is locked by a throwaway triangle."""
    v1, f1 = P.demo_mesh(3_000)
    v2 = v1.copy()
    i1, i2 = int(np.argmax(v1[:, 0])), int(np.argmin(v2[:, 0]))
    v2 = v2 + (v1[i1] - v2[i2])
    v2[i2] = v1[i1]  # exactly the same point: welding makes it one vertex
    v = np.concatenate([v1, v2])
    f = np.concatenate([f1, f2 := f1 + len(v1)])
    del f2
    a = build_lod(v, f)
    assert a.build_info["repairs"]["vertices_welded"] == 1
    # While the two tori are in different groups, the apex is on no open edge of either
    # group's sub-mesh: only a throwaway triangle keeps it from moving.
    assert a.build_info["repairs"]["locked_by_throwaway_triangle"] >= 2
    check = EdgeChecker(a)
    for eye, thr in random_views(a, 25, seed=6):
        assert not check.problems(select_clusters(a, eye, thr))


def test_simplify_group_keeps_a_locked_interior_vertex():
    v, f = P.torus(20, 10)
    locked = np.zeros(len(v), dtype=bool)
    locked[[5, 77]] = True  # interior vertices of a closed mesh: on no open edge
    centre = v.mean(axis=0)
    r = simplify_group(v, f, locked, len(f) // 2, centre, 1.0, 7.0, 0.85)
    assert r.ok, r.reason
    assert 5 in r.faces and 77 in r.faces  # still there, with their ids (so their positions)
    assert r.faces.shape[0] <= 0.85 * len(f)


def test_remove_doubled_triangles():
    base = np.array([[0, 1, 2], [2, 1, 3]])
    fin = np.array([[4, 5, 6], [4, 6, 5]])  # opposite windings: both go
    rep = np.array([[7, 8, 9], [8, 9, 7]])  # the same oriented triangle twice: one stays
    out, removed = remove_doubled_triangles(np.concatenate([base, fin, rep]))
    assert removed == 3
    assert {tuple(sorted(t)) for t in out.tolist()} == {(0, 1, 2), (1, 2, 3), (7, 8, 9)}


def test_open_mesh_ends_in_one_root_cluster_by_the_sloppy_fallback(open_mesh):
    """As the sample's builder: the groups of the open border ring are simplified by vertex
    clustering, which lets the border move, so the mesh still ends in one cluster."""
    a = open_mesh
    assert a.build_info["repairs"]["open_edges"] > 0
    assert a.build_info["repairs"]["groups_by_sloppy_fallback"] > 0
    top = a.group_lod_level == a.num_levels - 1
    assert top.sum() == 1 and a.group_cluster_count[top][0] == 1 and a.group_terminal.sum() == 1
    check = EdgeChecker(a)
    assert not check.strict
    for level in range(a.num_levels):  # every level alone is a whole surface
        assert not check.problems(np.flatnonzero(a.cluster_lod_level == level)), level
    # The level rule still sees a hole: drop one cluster from a full level.
    level0 = np.flatnonzero(a.cluster_lod_level == 0)
    assert any("cracks" in p for p in check.problems(level0[1:]))


def test_without_the_fallback_an_open_mesh_keeps_its_border():
    a = build_lod(*P.terrain(60, detail=0.2), LodConfig(simplify_fallback=None))
    check = EdgeChecker(a)
    assert check.strict
    top = np.flatnonzero(a.group_terminal[a.cluster_group])
    assert not check.problems(top)  # the coarsest cut keeps the whole border ring
    assert a.report().totals["single_root"] is False


def test_sloppy_group_keeps_locked_vertices_and_meets_its_target():
    from jaxstream.lod.mesh import edge_counts
    from jaxstream.lod.simplify import sloppy_group

    rng = np.random.default_rng(3)
    v, f = P.terrain(30, detail=0.3)
    v = np.asarray(v, np.float64)
    f = np.asarray(f, np.int64)
    n = len(v)
    # Lock a band of vertices as if another group began there, and the band's border edges.
    locked = v[:, 0] > np.quantile(v[:, 0], 0.8)
    inside = ~locked[f].all(axis=1)
    f = f[inside]  # this group: the triangles not wholly inside the band
    target = len(f) // 2
    r = sloppy_group(v + 1e-9 * rng.standard_normal(v.shape), f, locked, target, 0.85)
    assert r.ok, r.reason
    assert len(r.faces) <= target and len(r.faces) > 0
    assert np.all(r.root[locked] == np.flatnonzero(locked))  # locked vertices stay themselves
    assert np.all(r.root[r.root] == r.root)  # representatives represent themselves
    assert np.isin(r.faces, np.flatnonzero(np.isin(np.arange(n), r.root))).all()
    c = r.faces
    assert np.all((c[:, 0] != c[:, 1]) & (c[:, 1] != c[:, 2]) & (c[:, 0] != c[:, 2]))  # no degenerate
    assert np.unique(np.sort(c, axis=1), axis=0).shape[0] == len(c)  # no duplicate
    # The border with the locked band survives edge for edge.
    keys, counts = edge_counts(f, n)
    a_, b_ = keys // n, keys % n
    border = keys[(counts == 1) & locked[a_] & locked[b_]]
    k_out, c_out = edge_counts(r.faces, n)
    assert border.size > 0 and np.isin(border, k_out[c_out == 1]).all()
    # A finer target needs a finer grid.
    finer = sloppy_group(v, f, locked, int(len(f) * 0.8), 0.85)
    assert finer.grid >= r.grid and len(finer.faces) >= len(r.faces)


def test_stuck_policies_both_build_valid_assets():
    v, f = P.with_degenerate_and_duplicate_faces(*P.terrain(40, detail=0.3), seed=7)
    for policy in ("carry", "terminal"):
        a = build_lod(v, f, LodConfig(stuck_policy=policy))
        check = EdgeChecker(a)
        for eye, thr in random_views(a, 10, seed=8):
            assert not check.problems(select_clusters(a, eye, thr)), policy


def test_determinism_and_worker_processes():
    """fast-simplification keeps global state, so parallel builds use processes; the result
    does not depend on how many."""
    v, f = P.demo_mesh(3_000)
    a, b = build_lod(v, f), build_lod(v, f)
    c = build_lod(v, f, LodConfig(processes=2))
    for name, arr in a.arrays().items():
        assert np.array_equal(arr, getattr(b, name)), name
        assert np.array_equal(arr, getattr(c, name)), name


def test_public_io_names():
    import jaxstream.lod as lod

    assert callable(lod.load_mesh) and callable(lod.save_asset) and callable(lod.load_asset)
    assert callable(lod.build_lod_file)


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "vertices, faces, message",
    [
        (np.zeros((3, 3)), np.zeros((0, 3), dtype=int), "no triangles"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]), np.array([[0, 1, 2]]), "non-finite"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, np.inf, 0]]), np.array([[0, 1, 2]]), "non-finite"),
        (np.eye(3), np.array([[0, 1, 3]]), "out of range"),
        (np.eye(3), np.array([[0, 1, -1]]), "out of range"),
        (np.eye(4, 3), np.array([[0, 1, 2, 3]]), "triangles"),
        (np.eye(3)[:, :2], np.array([[0, 1, 2]]), "shape"),
        (np.eye(3), np.array([[0, 0, 1]]), "degenerate"),
        (np.eye(3), np.array([[0.5, 1, 2]]), "integers"),
    ],
)
def test_bad_mesh_input(vertices, faces, message):
    with pytest.raises(MeshError, match=message):
        build_lod(vertices, faces)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(cluster_triangles=0),
        dict(cluster_vertices=2),
        dict(group_clusters=0),
        dict(node_width=1),
        dict(decimation=1.0),
        dict(decimation=0.0),
        dict(stuck_policy="ignore"),
        dict(processes=0),
    ],
)
def test_impossible_config(kwargs):
    with pytest.raises(ValueError, match="LodConfig"):
        LodConfig(**kwargs)


def test_small_configs_still_hold_limits():
    cfg = LodConfig(cluster_triangles=32, cluster_vertices=24, group_clusters=4, node_width=2)
    a = build_lod(*P.demo_mesh(2_000), cfg)
    assert a.cluster_triangle_count.max() <= 32 and a.cluster_vertex_count.max() <= 24
    assert a.group_cluster_count.max() <= 4 and a.node_child_count.max() <= 2
    check = EdgeChecker(a)
    for eye, thr in random_views(a, 10, seed=9):
        assert not check.problems(select_clusters(a, eye, thr))
