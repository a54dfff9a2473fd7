"""Group clusters that share many edges (docs/design.md, step 2).

Greedy agglomeration in rounds, like the coarsening of a multilevel graph partitioner: in
each round every group is matched with at most one neighbour, heaviest shared border first
(weighted by size so groups grow evenly), as long as the pair stays within `max_clusters`.
Edges on the border between two previous-level groups count double: those borders were
locked last level, and putting them inside a group lets them be simplified away now.
Groups left without neighbours (separate components) are packed by spatial order.
"""

from __future__ import annotations

import numpy as np

from .mesh import runs

__all__ = ["group_clusters", "cluster_adjacency"]


def cluster_adjacency(
    faces: np.ndarray, cluster_of_triangle: np.ndarray, cluster_gen: np.ndarray, num_vertices: int, edges: dict | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, b, weight) for every pair of clusters a < b that share edges. Where `edges` is a
    dict, `edges["counts"]` gets `mesh.edge_counts(faces, num_vertices)`, a by-product."""
    f = np.asarray(faces, dtype=np.int64)
    e0 = f[:, [0, 1, 2]].reshape(-1)
    e1 = f[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(e0, e1) * num_vertices + np.maximum(e0, e1)
    cl = np.repeat(np.asarray(cluster_of_triangle, dtype=np.int64), 3)
    span = int(cl.max()) + 1 if cl.size else 1
    if key.size and int(key.max()) < (1 << 62) // span:
        # NOTE: one sort of packed (edge, cluster) keys: the same sequence as the lexsort, faster.
        packed = np.sort(key * span + cl)
        key, cl = packed // span, packed % span
    else:
        order = np.lexsort((cl, key))
        key, cl = key[order], cl[order]
    if edges is not None:
        edges["counts"] = runs(key)
    # Consecutive uses of one edge by different clusters are neighbours (non-manifold edges
    # chain their uses, which is enough to connect them).
    same = (key[1:] == key[:-1]) & (cl[1:] != cl[:-1])
    a, b = cl[:-1][same], cl[1:][same]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    if lo.size == 0:
        return lo, hi, np.zeros(0)
    num_clusters = int(cl.max()) + 1
    w = np.where(cluster_gen[lo] != cluster_gen[hi], 2.0, 1.0)
    pair = lo * num_clusters + hi
    up, inv = np.unique(pair, return_inverse=True)
    weight = np.bincount(inv.reshape(-1), weights=w)
    return up // num_clusters, up % num_clusters, weight


def _morton(points: np.ndarray) -> np.ndarray:
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.where(hi > lo, hi - lo, 1.0) * 1023).astype(np.int64)
    code = np.zeros(points.shape[0], dtype=np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


def group_clusters(
    faces: np.ndarray,
    cluster_of_triangle: np.ndarray,
    num_clusters: int,
    cluster_gen: np.ndarray,
    cluster_centre: np.ndarray,
    num_vertices: int,
    max_clusters: int,
    edges: dict | None = None,
) -> tuple[np.ndarray, int]:
    """Returns (group_of_cluster (C,) int64, num_groups); group ids in spatial order. `edges`:
    see `cluster_adjacency` (left empty when there is a single group)."""
    node = np.arange(num_clusters)
    if num_clusters <= max_clusters:
        return np.zeros(num_clusters, dtype=np.int64), 1
    a, b, w = cluster_adjacency(faces, cluster_of_triangle, cluster_gen, num_vertices, edges)
    size = np.ones(num_clusters, dtype=np.int64)
    while True:
        na, nb = node[a], node[b]
        keep = na != nb
        if not keep.any():
            break
        na, nb, ww = na[keep], nb[keep], w[keep]
        n = int(size.shape[0])
        pair = np.minimum(na, nb) * n + np.maximum(na, nb)
        up, inv = np.unique(pair, return_inverse=True)
        pw = np.bincount(inv.reshape(-1), weights=ww)
        pa, pb = up // n, up % n
        fits = size[pa] + size[pb] <= max_clusters
        pa, pb, pw = pa[fits], pb[fits], pw[fits]
        if pa.size == 0:
            break
        score = pw / (size[pa] + size[pb])
        order = np.lexsort((pb, pa, -score))
        # NOTE: the greedy pass over plain Python lists (no NumPy scalar per step), same order.
        matched = bytearray(n)
        partner = list(range(n))
        for x, y in zip(pa[order].tolist(), pb[order].tolist()):
            if matched[x] or matched[y]:
                continue
            matched[x] = matched[y] = 1
            partner[y] = x
        if not any(matched):
            break
        # Relabel: y joins x.
        rep = np.asarray(partner, dtype=np.int64)
        _, new = np.unique(rep, return_inverse=True)
        new = new.reshape(-1)
        size = np.bincount(new, weights=size).astype(np.int64)
        node = new[node]
    # Pack groups that are small and have no room left with neighbours, by spatial order.
    n = int(size.shape[0])
    cent = np.zeros((n, 3))
    np.add.at(cent, node, cluster_centre)
    cent /= size[:, None]
    small = size < max_clusters // 2
    if small.sum() > 1:
        idx = np.flatnonzero(small)
        idx = idx[np.argsort(_morton(cent[idx]), kind="stable")]
        target = np.arange(n)
        current, filled = -1, max_clusters
        for g in idx.tolist():
            if filled + size[g] > max_clusters:
                current, filled = g, 0
            target[g] = current
            filled += int(size[g])
        _, node_new = np.unique(target, return_inverse=True)
        node = node_new.reshape(-1)[node]
        n = int(node.max()) + 1
        size = np.bincount(node, minlength=n)
        cent = np.zeros((n, 3))
        np.add.at(cent, node, cluster_centre)
        cent /= size[:, None]
    # Spatial order of group ids keeps neighbours close in memory.
    order = np.argsort(_morton(cent), kind="stable")
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    return rank[node], n
