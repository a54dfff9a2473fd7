"""Shared checks for LoD assets used by several test files (edges by position, random views)."""

from __future__ import annotations

import numpy as np

from jaxstream.lod import LodAsset, select_clusters
from jaxstream.lod.mesh import edge_counts, weld_positions


class EdgeChecker:
    """Edges of cuts with vertices welded by float32 position, compared with the levels.

    Strict rule (assets whose open borders were never simplified): the cut's open edges are
    exactly level 0's, and no edge is used more than twice unless level 0 did. Assets made
    with the sloppy fallback simplify open mesh borders, so there an edge may be open in the
    cut only where it is open in the mesh of its own level (every level is a whole surface:
    a crack between groups is an inner edge of both levels' meshes), and used more than twice
    only where its level's mesh uses it so.
    """

    def __init__(self, asset: LodAsset):
        self.asset = asset
        _, inv = weld_positions(asset.vertices)
        self.weld = inv
        self.n = int(inv.max()) + 1
        self.ref_keys, self.ref_counts = self.edges(np.flatnonzero(asset.cluster_lod_level == 0))
        repairs = (asset.build_info or {}).get("repairs") or {}
        self.strict = not repairs.get("groups_by_sloppy_fallback", 0)
        self.level_edges = {
            int(level): self.edges(np.flatnonzero(asset.cluster_lod_level == level))
            for level in np.unique(asset.cluster_lod_level)
        }

    def edges(self, clusters: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        faces = self.weld[self.asset.cluster_triangles(clusters)]
        return edge_counts(faces, self.n)

    @staticmethod
    def _count_in(keys: np.ndarray, ref_keys: np.ndarray, ref_counts: np.ndarray) -> np.ndarray:
        if ref_keys.size == 0:
            return np.zeros(keys.size, dtype=np.int64)
        pos = np.searchsorted(ref_keys, keys).clip(max=ref_keys.size - 1)
        return np.where(ref_keys[pos] == keys, ref_counts[pos], 0)

    def problems(self, clusters: np.ndarray) -> list[str]:
        """Empty when watertight (see the class)."""
        keys, counts = self.edges(clusters)
        out = []
        if self.strict:
            cut_open = keys[counts == 1]
            ref_open = self.ref_keys[self.ref_counts == 1]
            if not np.array_equal(cut_open, ref_open):
                out.append(
                    f"open edges differ: {np.setdiff1d(cut_open, ref_open).size} new, "
                    f"{np.setdiff1d(ref_open, cut_open).size} missing"
                )
            had = self._count_in(keys, self.ref_keys, self.ref_counts)
        else:
            # Every edge of the cut with the level of each triangle using it.
            clusters = np.asarray(clusters)
            faces = self.weld[self.asset.cluster_triangles(clusters)].astype(np.int64)
            level = np.repeat(self.asset.cluster_lod_level[clusters], self.asset.cluster_triangle_count[clusters])
            a, b = faces[:, [0, 1, 2]].reshape(-1), faces[:, [1, 2, 0]].reshape(-1)
            ekey = np.minimum(a, b) * self.n + np.maximum(a, b)
            elevel = np.repeat(level, 3)
            had = np.zeros(keys.size, dtype=np.int64)
            bad_open = 0
            idx = np.searchsorted(keys, ekey)
            for lvl in np.unique(elevel):
                lk, lc = self.level_edges[int(lvl)]
                mine = elevel == lvl
                c_here = self._count_in(ekey[mine], lk, lc)
                np.maximum.at(had, idx[mine], c_here)
                open_here = counts[idx[mine]] == 1
                bad_open += int((open_here & (c_here != 1)).sum())
            if bad_open:
                out.append(f"{bad_open} open edges that are inner edges of their level (cracks)")
        over = (counts > 2) & (counts > had)
        if over.any():
            out.append(f"{int(over.sum())} edges used more than twice")
        return out


def random_views(asset: LodAsset, count: int, seed: int):
    """(eye, threshold) pairs: inside the mesh, near, mid, very far; thresholds over 5 decades."""
    rng = np.random.default_rng(seed)
    root = asset.node_sphere[0].astype(np.float64)
    c, r = root[:3], root[3]
    views = []
    for i in range(count):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        if i == 0:
            eye = c  # the centre of the root sphere: inside every nested sphere around it
        elif i == 1:
            eye = c + direction * r * 1e4  # very far away
        elif i == 2:
            eye = asset.vertices[rng.integers(asset.num_vertices)].astype(np.float64)  # on the surface
        else:
            eye = c + direction * r * 10 ** rng.uniform(-1.5, 1.5)
        thr = 10 ** rng.uniform(-5, -0.5)
        views.append((eye, thr))
    return views


def cut_sizes(asset: LodAsset, eye, thresholds) -> list[int]:
    return [int(asset.cluster_triangle_count[select_clusters(asset, eye, t)].sum()) for t in thresholds]
