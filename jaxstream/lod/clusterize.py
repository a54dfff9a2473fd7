"""Clusterize triangles: split them into compact, well-filled clusters (docs/design.md, step 1).

A vectorised k-d bisection of triangle centroids. Every segment (the triangles one group of
the previous level produced) is split on its own, so no cluster crosses a previous group's
border. A segment of n triangles is planned as k = ceil(n / max_triangles) clusters, and each
cut puts floor(k/2)/k of its triangles on the left, so all k leaves end up nearly full.
Leaves with too many unique vertices are split again.
"""

from __future__ import annotations

import numpy as np

from .mesh import stable_argsort, unique_ints

__all__ = ["clusterize", "segment_vertex_counts", "segment_vertices"]


def segment_vertex_counts(faces: np.ndarray, seg: np.ndarray, num_segments: int, num_vertices: int) -> np.ndarray:
    """Distinct vertices of each segment's faces; `seg` (per face) must be sorted."""
    return segment_vertices(faces, seg, num_segments, num_vertices)[0]


def segment_vertices(
    faces: np.ndarray, seg: np.ndarray, num_segments: int, num_vertices: int
) -> tuple[np.ndarray, np.ndarray]:
    """(distinct vertex count of each segment, those vertices: ascending per segment, segment
    after segment); `seg` (per face) must be sorted."""
    seg = np.asarray(seg, dtype=np.int64)
    if faces.shape[0] == 0:
        return np.zeros(num_segments, dtype=np.int64), np.zeros(0, dtype=np.int64)
    cnt = np.bincount(seg, minlength=num_segments)
    width = int(cnt.max())
    if width * num_segments <= 2 * faces.shape[0] + 64:
        # NOTE: segments of similar size (clusters): one row per segment, padded with -1 and
        # sorted along the row, is several times faster than sorting all (segment, vertex) keys.
        start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        # NOTE: int32 rows (vertex ids fit) sort several times faster than int64 ones.
        rows = np.full((num_segments, width, 3), -1, dtype=np.int32 if num_vertices < 1 << 31 else np.int64)
        rows[seg, np.arange(seg.size) - start[seg]] = faces
        rows = np.sort(rows.reshape(num_segments, 3 * width), axis=1)
        first = np.empty(rows.shape, dtype=bool)  # the first copy of each value; pads (-1) never
        first[:, 0] = rows[:, 0] >= 0
        np.not_equal(rows[:, 1:], rows[:, :-1], out=first[:, 1:])
        return first.sum(axis=1), rows[first].astype(np.int64)
    keys = unique_ints(np.repeat(seg, 3) * num_vertices + faces.reshape(-1))
    return np.bincount(keys // num_vertices, minlength=num_segments), keys % num_vertices


def clusterize(
    positions: np.ndarray,
    faces: np.ndarray,
    segment: np.ndarray,
    max_triangles: int,
    max_vertices: int,
    centroids: np.ndarray | None = None,
    return_vertex_counts: bool = False,
):
    """Assign every triangle to a cluster.

    Returns (cluster_of_triangle (T,) int64, num_clusters), and with `return_vertex_counts`
    also the distinct vertex count of each cluster and those vertices (ascending per cluster,
    cluster after cluster). Cluster ids follow the segments' order
    (segments sorted by id) and, inside a segment, the bisection's left-to-right order, so
    nearby clusters get nearby ids. `centroids`: the triangles' vertex means, where the caller
    has them already.
    """
    faces = np.asarray(faces, dtype=np.int64)
    t = faces.shape[0]
    cent = positions[faces].mean(axis=1) if centroids is None else centroids
    _, seg = np.unique(segment, return_inverse=True)
    seg = seg.reshape(-1).astype(np.int64)
    num = int(seg.max()) + 1
    cnt = np.bincount(seg, minlength=num)
    # Keep triangles sorted by segment: every round's permutation keeps that true, so
    # per-segment boxes are reduceat calls and the result maps back through `perm`.
    perm = stable_argsort(seg)
    seg = seg[perm]
    # NOTE: the centroid axes as three contiguous arrays, and per-segment values spread with
    # np.repeat (segments are sorted): fewer and cheaper passes than gathers over (t, 3).
    axes = [np.ascontiguousarray(cent[perm, i]) for i in range(3)]
    # Plan enough clusters for both limits (a soup of separate triangles is vertex-bound).
    verts = segment_vertex_counts(faces[perm], seg, num, positions.shape[0])
    k = np.maximum(-(-cnt // max_triangles), -(-verts // max_vertices))
    while True:
        split = k > 1
        if not split.any():
            vc, cluster_verts = segment_vertices(faces[perm], seg, num, positions.shape[0])
            bad = vc > max_vertices
            if not bad.any():
                break
            k = np.where(bad, 2, k)
            continue
        start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        lo = np.stack([np.minimum.reduceat(c, start) for c in axes], axis=1)
        hi = np.stack([np.maximum.reduceat(c, start) for c in axes], axis=1)
        axis = np.argmax(hi - lo, axis=1)
        ext = (hi - lo)[np.arange(num), axis]
        # The centroid along each segment's axis (np.choose measured several times slower).
        axis_of = np.repeat(axis, cnt)
        value = axes[2].copy()
        for i in (0, 1):
            np.copyto(value, axes[i], where=axis_of == i)
        key = (value - np.repeat(lo[np.arange(num), axis], cnt)) / np.repeat(np.where(ext > 0, ext, 1.0), cnt)
        # NOTE: one stable sort of a packed int64 key (segment, quantised position) instead
        # of a lexsort or a float argsort: several times faster here.
        packed = np.repeat(np.arange(num, dtype=np.int64) << 31, cnt) + np.clip(key * ((1 << 31) - 1), 0, (1 << 31) - 1).astype(np.int64)
        order = np.argsort(packed, kind="stable")
        # seg is sorted and the key is segment-major, so seg[order] == seg: only these move.
        axes = [c[order] for c in axes]
        perm = perm[order]
        rank = np.arange(t) - np.repeat(start, cnt)
        k_left = k // 2
        n_left = np.where(split, np.clip(np.rint(cnt * k_left / np.maximum(k, 1)), 1, np.maximum(cnt - 1, 1)), cnt)
        right = np.repeat(split, cnt) & (rank >= np.repeat(n_left, cnt))
        base = np.concatenate([[0], np.cumsum(1 + split)[:-1]])
        seg = np.repeat(base, cnt) + right
        new_num = int(base[-1] + 1 + split[-1])
        new_k = np.zeros(new_num, dtype=np.int64)
        new_k[base] = np.where(split, k_left, k)
        new_k[base[split] + 1] = (k - k_left)[split]
        k = new_k
        num = new_num
        cnt = np.bincount(seg, minlength=num)
    out = np.empty(t, dtype=np.int64)
    out[perm] = seg
    return (out, num, vc, cluster_verts) if return_vertex_counts else (out, num)
