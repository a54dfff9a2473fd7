"""Simplify one group with fast-simplification, safely (docs/design.md, step 3).

fast-simplification 0.2.0 is used with `preserve_border=True`, which keeps the vertices on
the open edges of the sub-mesh it is given bit-identical. What it does not do, and what is
done here:

* Only open-edge vertices are locked. A vertex the group shares with another group through
  a non-manifold edge or only at a corner could move and open a crack, so every locked vertex
  that is not on an open edge of the sub-mesh gets a throwaway triangle (two extra vertices),
  which puts it on an open edge; the triangle is dropped from the output.
* Surviving interior vertices move, so output points are not input points. The collapse
  list (`return_collapses=True`) is replayed here to map every input vertex to the vertex it
  merged into, and the replay must reproduce the library's output exactly or the group is
  rejected.
* It sometimes leaves two triangles on the same three vertices with opposite winding. Such
  pairs are removed, and the result is checked: its open edges are exactly the input's, and
  no edge is used more than twice (or more than the input used it).
* It does not report its error. Two measures are made here: `quadric_error`, the estimate
  meshoptimizer reports (what the sample streams with), from the replayed collapses, and
  `deviation_bound`, a conservative bound of the surface deviation.
* Its quadric thresholds are absolute, so coordinates are normalised (group centre, mesh
  scale) before the call; locked vertices keep their original global ids and positions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .bounds import point_triangle_distance
from .mesh import edge_counts, sort_rows3, unique_ints

__all__ = [
    "GroupResult",
    "simplify_group",
    "quadric_error",
    "edge_length_limit",
    "edge_length_terms",
    "deviation_bound",
    "remove_doubled_triangles",
]


@dataclass
class GroupResult:
    """What simplifying one group produced, in the group's local vertex numbering."""

    ok: bool  # passed every check and reduced enough
    reason: str  # why not, when not ok
    faces: np.ndarray  # (m, 3) output triangles; ids < n_in are input vertices, >= n_in new ones
    new_points: np.ndarray  # (k, 3) float64 positions (object space) of the new vertices
    new_source: np.ndarray  # (k,) the input vertex each new vertex survived from
    root: np.ndarray  # (n_in,) the output vertex (same numbering as faces) each input vertex merged into
    throwaway: int = 0  # locked vertices that needed a throwaway triangle
    quadric_error: float = 0.0  # `quadric_error` of the collapses, object units (0 when not ok)
    sloppy: "SloppyResult | None" = None  # set when the sloppy fallback made this result


def remove_doubled_triangles(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Drop pairs of triangles on the same three vertices (either winding); returns (faces, removed).

    Opposite-winding pairs are removed both (they form a zero-volume fin that uses each of its
    edges twice more); same-winding repeats keep one copy.
    """
    if faces.shape[0] < 2:
        return faces, 0
    s = sort_rows3(faces.astype(np.int64))
    n = int(s.max()) + 1
    if n < (1 << 21):  # NOTE: a packed int64 key is much faster than np.unique(axis=0)
        key = (s[:, 0] * n + s[:, 1]) * n + s[:, 2]
        if unique_ints(key).size == key.size:
            return faces, 0
        _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    else:
        _, inv, cnt = np.unique(s, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    if cnt.max() == 1:
        return faces, 0
    # Orientation parity of each triangle relative to its sorted form.
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    even = ((a < b) & (b < c)) | ((b < c) & (c < a)) | ((c < a) & (a < b))
    sign = np.where(even, 1, -1)
    net = np.bincount(inv, weights=sign)
    keep = np.ones(faces.shape[0], dtype=bool)
    for g in np.flatnonzero(cnt > 1).tolist():
        rows = np.flatnonzero(inv == g)
        keep[rows] = False
        want = int(np.sign(net[g]))  # one copy of the winning orientation; none for a fin
        if want != 0:
            keep[rows[sign[rows] == want][0]] = True
    return faces[keep], int((~keep).sum())


def simplify_group(
    points: np.ndarray,
    faces: np.ndarray,
    locked: np.ndarray,
    target_triangles: int,
    centre: np.ndarray,
    scale: float,
    aggressiveness: float,
    stuck_ratio: float,
    timings: dict | None = None,
) -> GroupResult:
    """Simplify a group's welded sub-mesh with its locked vertices kept.

    points (n, 3) float64 object space; faces (f, 3) local ids; locked (n,) bool. Where
    `timings` is a dict, the seconds of the library call ("decimate"), of the quadric estimate
    ("error") and of everything else ("replay": setup, replay and checks) are added to it.
    """
    t_begin = time.perf_counter()
    n = points.shape[0]
    f_in = faces.shape[0]
    keys, counts = edge_counts(faces, n)
    open_keys = keys[counts == 1]
    on_open = np.zeros(n, dtype=bool)
    on_open[open_keys // n] = True
    on_open[open_keys % n] = True
    # Throwaway triangles for locked vertices that are not on an open edge.
    need = np.flatnonzero(locked & ~on_open)
    local = (points - centre) / scale
    if need.size:
        d = need.size
        offset = np.array([[1e-3, 0.0, 0.0], [0.0, 1e-3, 0.0]])
        extra_pts = np.concatenate([local[need] + offset[0], local[need] + offset[1]])
        extra_faces = np.stack([need, n + np.arange(d), n + d + np.arange(d)], axis=1)
        sim_pts = np.concatenate([local, extra_pts])
        sim_faces = np.concatenate([faces, extra_faces])
    else:
        sim_pts, sim_faces = local, faces
    n_sim = sim_pts.shape[0]
    target = int(target_triangles) + (sim_faces.shape[0] - f_in)

    import fast_simplification  # here, not at the top: the runtime imports this package without it

    t_call = time.perf_counter()
    out_pts, out_faces, collapses = fast_simplification.simplify(
        sim_pts,
        sim_faces.astype(np.int32),
        target_count=target,
        agg=aggressiveness,
        return_collapses=True,
        preserve_border=True,
    )
    t_done = time.perf_counter()

    def charge(t_err: float = 0.0) -> None:
        if timings is not None:
            for name, seconds in (("decimate", t_done - t_call), ("error", t_err),
                                  ("replay", time.perf_counter() - t_begin - (t_done - t_call) - t_err)):  # fmt: skip
                timings[name] = timings.get(name, 0.0) + seconds

    # Replay the collapses: parent[i1] = i0, then follow chains to the survivor.
    parent = np.arange(n_sim)
    if collapses.size:
        collapses = np.asarray(collapses, dtype=np.int64).reshape(-1, 2)
        parent[collapses[:, 1]] = collapses[:, 0]
    collapse_parent = parent.copy()  # one step: the vertex each removed vertex collapsed into
    while True:
        nxt = parent[parent]
        if np.array_equal(nxt, parent):
            break
        parent = nxt
    mapped = parent[sim_faces]
    alive = (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 2] != mapped[:, 0])
    survivors = unique_ints(mapped[alive])
    # The rank of each survivor among the survivors (searchsorted for members, by lookup).
    rank = np.zeros(n_sim, dtype=np.int64)
    rank[survivors] = np.arange(survivors.size)
    empty = np.zeros((0, 3), dtype=np.int64)

    def fail(reason: str) -> GroupResult:
        charge()
        return GroupResult(False, reason, empty, np.zeros((0, 3)), np.zeros(0, dtype=np.int64), parent[:n], need.size)

    if survivors.size != out_pts.shape[0] or not np.array_equal(
        rank[mapped[alive]], np.asarray(out_faces, dtype=np.int64)
    ):
        return fail("collapse replay does not match the simplifier's output")
    res_faces = mapped[alive]
    # Drop the throwaway triangles (any triangle touching an extra vertex).
    res_faces = res_faces[(res_faces < n).all(axis=1)]
    lock_idx = np.flatnonzero(locked | on_open)
    if np.any(parent[lock_idx] != lock_idx):
        return fail("a locked vertex was collapsed")
    surv_pos = np.asarray(out_pts)[np.searchsorted(survivors, lock_idx)]
    if lock_idx.size and not np.array_equal(surv_pos, local[lock_idx]):
        return fail("a locked vertex moved")
    res_faces, _ = remove_doubled_triangles(res_faces)
    if res_faces.shape[0] == 0:
        return fail("simplified to nothing")
    # Border unchanged, no edge used more than twice (beyond what the input had).
    k_out, c_out = edge_counts(res_faces, n)
    if not np.array_equal(k_out[c_out == 1], open_keys):
        return fail("open edges changed")
    over = c_out > 2
    if over.any():
        pos = np.searchsorted(keys, k_out[over])
        pos = np.clip(pos, 0, keys.size - 1)
        had = np.where(keys[pos] == k_out[over], counts[pos], 0)
        if np.any(c_out[over] > np.maximum(had, 2)):
            return fail("an edge is used more than twice")
    if res_faces.shape[0] > stuck_ratio * f_in:
        return fail("did not reduce")
    # Vertices whose position changed become new vertices; unmoved survivors keep their ids.
    used = unique_ints(res_faces)
    pos_used = np.asarray(out_pts)[rank[used]]  # used vertices are survivors
    moved = ~np.all(pos_used == local[used], axis=1)
    new_src = used[moved]
    new_id = np.arange(n_sim)
    new_id[new_src] = n + np.arange(new_src.size)
    new_points = pos_used[moved] * scale + centre
    # The quadric estimate, with every surviving vertex at the position the library gave it.
    final = sim_pts.copy()
    final[survivors] = np.asarray(out_pts, dtype=np.float64)
    t_err = time.perf_counter()
    q_err = quadric_error(local, faces, final, collapse_parent) * scale
    charge(time.perf_counter() - t_err)
    return GroupResult(True, "", new_id[res_faces], new_points, new_src, new_id[parent[:n]], need.size, q_err)


def quadric_error(points: np.ndarray, faces: np.ndarray, final_points: np.ndarray, collapse_parent: np.ndarray) -> float:
    """The simplification error meshoptimizer reports (absolute units), from a list of collapses.

    Every input triangle contributes its plane quadric, weighted by the square root of its
    (doubled) area, to each of its three corners. A quadric Q with summed weight w measures a
    point p by |Q(p)| / w: the weighted mean of the squared distances from p to the planes it
    carries. A collapse moves the removed vertex, with the quadrics of every vertex that had
    collapsed into it before, onto the vertex it merges into; its error is that quadric at the
    place it ends (the survivor's final position, since the simplifier also moves survivors).
    The reported error is the square root of the largest of these, over every vertex of the
    collapse forest (a survivor counts too: all its merged quadrics at its final position). It
    is an estimate, not a bound: on a flat region it is zero whatever happened to the outline.

    points (n, 3) and faces (f, 3): the input mesh; final_points (m, 3), m >= n: positions
    after simplification, of every vertex id the collapses use (ids >= n carry no triangle);
    collapse_parent (m,): the vertex each removed vertex collapsed into, itself for survivors.
    """
    if faces.shape[0] == 0:
        return 0.0
    m = final_points.shape[0]
    c = points[faces]
    p0 = c[:, 0]
    normal = np.cross(c[:, 1] - p0, c[:, 2] - p0)
    length = np.linalg.norm(normal, axis=1)
    good = length > 0.0
    # NOTE: a zero normal stays zero (0 / 1); the same values as dividing only the good rows.
    unit = normal / np.where(good, length, 1.0)[:, None]
    dist = -np.einsum("ij,ij->i", unit, p0)
    # The coefficients of w (n.p + d)^2: six of n n^T, three of n d (doubled when evaluated),
    # d^2, and the weight w itself; one row per coefficient, each corner's copy side by side.
    nx, ny, nz = unit[:, 0], unit[:, 1], unit[:, 2]
    weight = np.sqrt(length)
    coeff = np.empty((11, faces.shape[0]))
    for k, (u, v) in enumerate(((nx, nx), (ny, ny), (nz, nz), (nx, ny), (nx, nz), (ny, nz), (nx, dist), (ny, dist), (nz, dist), (dist, dist))):
        np.multiply(u, v, out=coeff[k])
    coeff[:10] *= weight
    coeff[10] = weight  # 1 * w
    coeff = np.repeat(coeff, 3, axis=1)
    corner = faces.reshape(-1)
    quadric = np.empty((m, 11))
    for k in range(11):
        quadric[:, k] = np.bincount(corner, weights=coeff[k], minlength=m)
    # Subtree sums of the collapse forest, deepest vertices first; and each vertex's survivor.
    parent = np.asarray(collapse_parent, dtype=np.int64)
    depth = np.zeros(m, dtype=np.int64)
    root = parent.copy()
    while True:
        moving = root != parent[root]
        if not moving.any():
            break
        depth += moving
        root = parent[root]
    depth += root != np.arange(m)
    for d in range(int(depth.max()), 0, -1):
        at = np.flatnonzero(depth == d)
        np.add.at(quadric, parent[at], quadric[at])
    used = quadric[:, 10] > 0.0
    a = quadric[used]
    x, y, z = final_points[root[used]].T
    value = (
        a[:, 0] * x * x + a[:, 1] * y * y + a[:, 2] * z * z
        + 2.0 * (a[:, 3] * x * y + a[:, 4] * x * z + a[:, 5] * y * z)
        + 2.0 * (a[:, 6] * x + a[:, 7] * y + a[:, 8] * z)
        + a[:, 9]
    )
    if value.size == 0:
        return 0.0
    return float(np.sqrt(np.max(np.abs(value) / a[:, 10])))


def edge_length_limit(points: np.ndarray, faces: np.ndarray) -> float:
    """The edge-length cap of meshoptimizer's clusterlod, before its factor: sqrt(m), m the
    largest over the triangles of max(shortest edge^2, longest edge^2 / 4).

    The shortest edge removes triangles thinner than the error; the longest over four is a
    stopgap for long thin triangles such as wires.
    """
    if faces.shape[0] == 0:
        return 0.0
    return float(np.sqrt(np.max(edge_length_terms(points, faces))))


def edge_length_terms(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per triangle, max(shortest edge^2, longest edge^2 / 4): `edge_length_limit` is the root
    of the largest."""
    c = points[faces]
    d = c - c[:, [1, 2, 0]]  # d[:, i] = corner i - corner i + 1
    e = (d**2).sum(axis=2)
    return np.maximum(e.min(axis=1), e.max(axis=1) / 4.0)


# Extra triangles tried per point when bounding the deviation (nearest by centroid).
NEAREST_CANDIDATES = 6


def deviation_bound(
    in_points: np.ndarray,
    in_faces: np.ndarray,
    out_points: np.ndarray,
    out_faces: np.ndarray,
    root: np.ndarray,
    new_source: np.ndarray,
) -> float:
    """An upper bound of the two-sided deviation between a group's input and output surfaces.

    Forward (the part tests check against an exact brute force): for every input vertex v,
    the distance to the output surface is at most the distance to the triangles around the
    output vertex v merged into, a subset of that surface; alone that over-estimated the
    true maximum by 2-6x (2-4x was seen before), so it is tightened with the triangles
    whose centroids are nearest (`tightened_max`), which brought it to the exact maximum on
    the meshes measured. Reverse: every new output vertex is within the distance to the
    input triangles around the vertex it survived from (tightened the same way). All are
    exact point-to-triangle distances to subsets of the surface, so the bound never
    under-estimates.

    in_points (n, 3) and out_points (n + k, 3) share the first n rows (input vertices);
    out_faces index out_points; root (n,) indexes out_points; new_source (k,) indexes in_points.
    """
    n = in_points.shape[0]
    m = out_points.shape[0]

    def fans(faces: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        corner_v = faces.reshape(-1)
        # NOTE: a stable sort of uint16 keys is a radix sort, about 10x faster than of int64.
        keys = corner_v.astype(np.uint16) if size <= 1 << 16 else corner_v
        order = np.argsort(keys, kind="stable")
        tri = order // 3
        cnt = np.bincount(corner_v, minlength=size)
        start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        return tri, cnt, start

    def nearest(query: np.ndarray, anchor: np.ndarray, faces: np.ndarray, pts: np.ndarray, size: int) -> np.ndarray:
        tri, cnt, start = fans(faces, size)
        c = cnt[anchor]
        res = np.full(query.shape[0], np.inf)
        has = np.flatnonzero(c > 0)
        if has.size:
            ch = c[has]
            first = np.repeat(start[anchor[has]] - (np.cumsum(ch) - ch), ch) + np.arange(ch.sum())
            corners = pts[faces[tri[first]]]
            d = point_triangle_distance(np.repeat(query[has], ch, axis=0), corners[:, 0], corners[:, 1], corners[:, 2])
            # NOTE: pairs come grouped by query, so a reduceat replaces a slow minimum.at.
            res[has] = np.minimum.reduceat(d, np.cumsum(ch) - ch)
        lost = np.flatnonzero(c == 0)
        if lost.size:
            # Anchor without triangles (its component vanished): the nearest vertex of the
            # other surface lies on it, so its distance is an upper bound.
            from scipy.spatial import cKDTree

            used = unique_ints(faces)
            d, _ = cKDTree(pts[used]).query(query[lost])
            res[lost] = d
        return res

    def tightened_max(query: np.ndarray, fan: np.ndarray, faces: np.ndarray, pts: np.ndarray) -> float:
        """max over queries of min(fan distance, distance to the nearest-centroid triangles).

        Any subset of the surface bounds a point's distance from above, and the triangles
        with the nearest centroids are usually the nearest ones (measured: the bound then
        equals the exact maximum). Queries are refined in decreasing order of their fan
        distance and the loop stops once no unrefined query can raise the maximum, so the
        result is that of refining all of them at a fraction of the cost.
        """
        if query.shape[0] == 0:
            return 0.0
        if not NEAREST_CANDIDATES or faces.shape[0] < 2:
            return float(fan.max())
        from scipy.spatial import cKDTree

        k = min(NEAREST_CANDIDATES, faces.shape[0])
        corners = pts[faces]
        tree = cKDTree(corners.mean(axis=1))
        order = np.argsort(-fan, kind="stable")
        best = 0.0
        step = 64
        for s0 in range(0, order.size, step):
            if fan[order[s0]] <= best:
                break
            rows = order[s0 : s0 + step]
            _, idx = tree.query(query[rows], k=k)
            c3 = corners[idx.reshape(-1)]
            d = point_triangle_distance(np.repeat(query[rows], k, axis=0), c3[:, 0], c3[:, 1], c3[:, 2])
            best = max(best, float(np.minimum(fan[rows], d.reshape(-1, k).min(axis=1)).max()))
            step *= 2
        return best

    # Input vertices that kept their id are output vertices: distance 0.
    changed = np.flatnonzero(root != np.arange(n))
    fwd = nearest(in_points[changed], root[changed], out_faces, out_points, m)
    bound = tightened_max(in_points[changed], fwd, out_faces, out_points)
    if new_source.size:
        rev = nearest(out_points[n:], new_source, in_faces, in_points, n)
        bound = max(bound, tightened_max(out_points[n:], rev, in_faces, in_points))
    return bound


# The grid of the sloppy fallback: at most this many cells per axis (10 bits per coordinate).
SLOPPY_MAX_GRID = 1024


@dataclass
class SloppyResult:
    """What the sloppy fallback made of one group (local numbering, no new vertices)."""

    ok: bool
    reason: str
    faces: np.ndarray  # (m, 3) input vertex ids
    root: np.ndarray  # (n,) the input vertex each input vertex was merged into (its cell's representative)
    grid: int  # cells per axis of the grid used
    error: float  # the cell error, object units (before the caller's factor)
    overused_edges: int  # edges of the result used by more than two triangles


def _cell_ids(unit: np.ndarray, locked: np.ndarray, grid: int) -> np.ndarray:
    q = np.floor(unit * (grid - 1) + 0.5).astype(np.int64)
    ids = (q[:, 0] << 20) | (q[:, 1] << 10) | q[:, 2]
    # A locked vertex is a cell of its own, so it is kept exactly where it is.
    return np.where(locked, (1 << 30) + np.arange(unit.shape[0]), ids)


def _surviving(cells: np.ndarray, faces: np.ndarray) -> np.ndarray:
    c = cells[faces]
    return (c[:, 0] != c[:, 1]) & (c[:, 1] != c[:, 2]) & (c[:, 0] != c[:, 2])


def sloppy_group(points: np.ndarray, faces: np.ndarray, locked: np.ndarray, target_triangles: int, stuck_ratio: float) -> SloppyResult:
    """Vertex clustering on a grid, for groups the edge-collapse simplifier could not halve.

    This is the idea of meshoptimizer's `simplifySloppy`, which the sample's builder falls back
    to (clusterlod's `simplify_fallback_sloppy`): the group is scaled into the unit cube, every
    unlocked vertex falls into a cell of a g x g x g grid, and each cell keeps one of its
    vertices, the one its quadric places best (the cell's quadric sums the plane quadrics of
    the triangles touching it: three times for a triangle inside one cell). Triangles whose
    corners land in fewer than three cells vanish. Locked vertices are cells of their own, so
    the group's border with other groups stays exactly as it was; open mesh borders do not,
    which is how a mesh with open borders still ends in one cluster. The grid is the largest
    whose surviving triangles are at most the target, found by bisection (the count grows
    with g; meshoptimizer interpolates, so its g can differ by a little).

    The error is sqrt of the largest cell error (the chosen vertex under its cell's quadric),
    in object units; the sample doubles it for appearance (the caller applies the factor).
    The result ignores topology: an edge may end up in more than two triangles (counted).
    points (n, 3) float64; faces (f, 3) local ids; locked (n,) bool.
    """
    n, f_in = points.shape[0], faces.shape[0]
    lo = points.min(axis=0)
    extent = float((points.max(axis=0) - lo).max()) or 1.0
    unit = (points - lo) / extent
    empty = np.zeros((0, 3), dtype=np.int64)

    def fail(reason: str, grid: int = 0) -> SloppyResult:
        return SloppyResult(False, reason, empty, np.arange(n), grid, 0.0, 0)

    def count(grid: int) -> int:
        return int(_surviving(_cell_ids(unit, locked, grid), faces).sum())

    low, high = 1, SLOPPY_MAX_GRID
    if count(low) > target_triangles:
        grid = low  # the coarsest grid is the best it can do; accepted below only if it reduced enough
    else:
        while high - low > 1:  # invariant: count(low) <= target < count(high), or high is the cap
            mid = (low + high) // 2
            if count(mid) <= target_triangles:
                low = mid
            else:
                high = mid
        grid = high if count(high) <= target_triangles else low
    cells = _cell_ids(unit, locked, grid)
    _, cell = np.unique(cells, return_inverse=True)
    cell = cell.reshape(-1)
    m = int(cell.max()) + 1
    # Cell quadrics (in unit-cube coordinates), the same plane quadrics as `quadric_error`.
    p0, p1, p2 = unit[faces[:, 0]], unit[faces[:, 1]], unit[faces[:, 2]]
    normal = np.cross(p1 - p0, p2 - p0)
    length = np.linalg.norm(normal, axis=1)
    nrm = np.divide(normal, length[:, None], out=np.zeros_like(normal), where=length[:, None] > 0)
    d = -np.einsum("ij,ij->i", nrm, p0)
    coeff = np.einsum("ti,tj->tij", np.concatenate([nrm, d[:, None]], axis=1), np.concatenate([nrm, d[:, None]], axis=1))
    coeff = coeff.reshape(-1, 16) * np.sqrt(length)[:, None]
    weight = np.sqrt(length)
    tc = cell[faces]
    inside = (tc[:, 0] == tc[:, 1]) & (tc[:, 1] == tc[:, 2])
    quadric = np.zeros((m, 16))
    wsum = np.zeros(m)
    for k in range(3):
        scale = np.where(inside, 3.0 if k == 0 else 0.0, 1.0)
        np.add.at(quadric, tc[:, k], coeff * scale[:, None])
        np.add.at(wsum, tc[:, k], weight * scale)
    h = np.concatenate([unit, np.ones((n, 1))], axis=1)
    q = quadric[cell].reshape(n, 4, 4)
    vertex_error = np.abs(np.einsum("vi,vij,vj->v", h, q, h)) / np.maximum(wsum[cell], 1e-300)
    used = np.zeros(n, dtype=bool)
    used[faces.reshape(-1)] = True
    vertex_error = np.where(used, vertex_error, np.inf)
    # Per cell the vertex of least error (ties: the lowest id).
    order = np.lexsort((np.arange(n), vertex_error, cell))
    first = np.ones(n, dtype=bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    rep_of_cell = np.empty(m, dtype=np.int64)
    rep_of_cell[cell[order][first]] = order[first]
    best = np.zeros(m)
    best[cell[order][first]] = vertex_error[order][first]
    root = rep_of_cell[cell]
    out = root[faces]
    out = out[_surviving(root, faces)]
    out, _ = remove_doubled_triangles(out)
    if out.shape[0] == 0:
        return fail("sloppy: simplified to nothing", grid)
    if out.shape[0] > stuck_ratio * f_in:
        return fail("sloppy: did not reduce", grid)
    # The border with other groups: every open edge between two locked vertices survives once.
    keys, counts = edge_counts(faces, n)
    k_out, c_out = edge_counts(out, n)
    a, b = keys // n, keys % n
    border = keys[(counts == 1) & locked[a] & locked[b]]
    pos = np.searchsorted(k_out, border).clip(max=max(k_out.size - 1, 0))
    if border.size and not (np.array_equal(k_out[pos], border) and np.all(c_out[pos] == 1)):
        return fail("sloppy: a group border edge changed", grid)
    finite = best[np.isfinite(best)]
    error = float(np.sqrt(finite.max())) * extent if finite.size else 0.0
    return SloppyResult(True, "", out, root, grid, error, int((c_out > 2).sum()))
