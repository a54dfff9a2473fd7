"""Shared checks for LoD assets used by several test files (edges by position, random views)."""

from __future__ import annotations

import numpy as np

from jaxstream.lod import LodAsset, select_clusters
from jaxstream.lod.mesh import edge_counts, weld_positions


class EdgeChecker:
    """Edges of cuts with vertices welded by float32 position, compared with level 0."""

    def __init__(self, asset: LodAsset):
        self.asset = asset
        _, inv = weld_positions(asset.vertices)
        self.weld = inv
        self.n = int(inv.max()) + 1
        self.ref_keys, self.ref_counts = self.edges(np.flatnonzero(asset.cluster_lod_level == 0))

    def edges(self, clusters: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        faces = self.weld[self.asset.cluster_triangles(clusters)]
        return edge_counts(faces, self.n)

    def problems(self, clusters: np.ndarray) -> list[str]:
        """Empty when watertight: the cut's open edges are exactly level 0's open edges
        (none for a closed mesh), and no edge is used more than twice unless level 0 did."""
        keys, counts = self.edges(clusters)
        out = []
        cut_open = keys[counts == 1]
        ref_open = self.ref_keys[self.ref_counts == 1]
        if not np.array_equal(cut_open, ref_open):
            out.append(
                f"open edges differ: {np.setdiff1d(cut_open, ref_open).size} new, "
                f"{np.setdiff1d(ref_open, cut_open).size} missing"
            )
        pos = np.searchsorted(self.ref_keys, keys).clip(max=self.ref_keys.size - 1)
        had = np.where(self.ref_keys[pos] == keys, self.ref_counts[pos], 0)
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
