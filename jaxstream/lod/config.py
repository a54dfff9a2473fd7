"""Build configuration of the offline LoD builder (docs/design.md)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass

__all__ = ["LodConfig"]


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class LodConfig:
    """How a mesh becomes a cluster LoD asset. Frozen and hashable: it keys the cache.

    `processes` defaults to 1 because 2 did not pay on the 2-core shared machine of
    docs/build.md: turbineblade.ply (199k triangles) built at 0.69x-0.86x the speed of one
    process and koala.obj (100k) at 0.66x-0.86x (two runs). Only the group simplifications run
    in the workers, about 37-44% of a one-process build (the clustering, grouping, spheres and sub-mesh setup of every
    level stay in the main process), so two idle cores could give at most about 1.2x; starting
    the pool, pickling each group's sub-mesh to a worker and its result back, and waiting for
    the last group of a level cost part of that, and a shared machine's second core is often
    busy. The asset is the same either way.
    """

    cluster_triangles: int = 128  # most triangles in one cluster (the unit that is rendered)
    cluster_vertices: int = 128  # most unique vertices in one cluster
    group_clusters: int = 32  # most clusters in one group (the unit that is streamed)
    node_width: int = 8  # most children of one node of the spatial hierarchy
    decimation: float = 0.5  # each group is simplified to about this fraction of its triangles
    stuck_ratio: float = 0.85  # a group that keeps more than this fraction did not reduce: it is stuck
    stuck_policy: str = "carry"  # stuck groups: "carry" their clusters up a level, or make them "terminal"
    level_progress: float = 0.95  # stop when a level keeps more than this fraction of the previous level
    max_levels: int = 64  # safety stop for the level loop
    # How a group's error is measured (see `build_lod`): "sample" is the quadric estimate the
    # sample's builder (meshoptimizer clusterlod) streams with; "bound" a conservative bound of
    # the surface deviation, never below the true one, several times larger.
    error_metric: str = "sample"
    error_merge_previous: float = 1.5  # "sample": E = max(E_children * this, e) + e * additive
    error_merge_additive: float = 0.0  # "sample": see error_merge_previous
    error_edge_limit: float = 1.0  # "sample": e is capped by this times the edge-length limit; 0 turns it off
    # A group the edge-collapse simplifier cannot bring to its target is simplified again by
    # "sloppy" vertex clustering, as the sample's builder does (its error times
    # sloppy_error_factor), so that every mesh, open ones too, ends in one root cluster; None
    # keeps the group stuck instead.
    simplify_fallback: str | None = "sloppy"
    sloppy_error_factor: float = 2.0  # the sample's factor for errors of the sloppy fallback
    error_margin: float = 2.0**-16  # relative margin added to every group error, so float32 ties keep order
    # fast-simplification's `agg`: how fast its collapse threshold grows per pass. Lower collapses
    # closer to error order, as meshoptimizer does; 4.1 matched the sample's errors (docs/build.md).
    simplify_aggressiveness: float = 4.1
    processes: int = 1  # worker processes for simplification (fast-simplification is not thread-safe); see above

    def __post_init__(self) -> None:
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ValueError(f"LodConfig: {message}")

        for name in ("cluster_triangles", "cluster_vertices", "group_clusters", "node_width", "max_levels"):
            value = getattr(self, name)
            need(isinstance(value, int) and not isinstance(value, bool), f"{name} must be an int, got {value!r}")
        need(self.cluster_triangles >= 1, f"cluster_triangles must be at least 1, got {self.cluster_triangles}")
        need(self.cluster_vertices >= 3, f"cluster_vertices must be at least 3 (one triangle), got {self.cluster_vertices}")
        need(self.group_clusters >= 1, f"group_clusters must be at least 1, got {self.group_clusters}")
        need(self.node_width >= 2, f"node_width must be at least 2 (a tree needs branching), got {self.node_width}")
        need(0.0 < self.decimation < 1.0, f"decimation must lie in (0, 1), got {self.decimation}")
        need(0.0 < self.stuck_ratio <= 1.0, f"stuck_ratio must lie in (0, 1], got {self.stuck_ratio}")
        need(self.stuck_policy in ("carry", "terminal"), f"stuck_policy must be 'carry' or 'terminal', got {self.stuck_policy!r}")
        need(0.0 < self.level_progress <= 1.0, f"level_progress must lie in (0, 1], got {self.level_progress}")
        need(self.max_levels >= 1, f"max_levels must be at least 1, got {self.max_levels}")
        need(self.error_metric in ("sample", "bound"), f"error_metric must be 'sample' or 'bound', got {self.error_metric!r}")
        need(
            _finite(self.error_merge_previous) and self.error_merge_previous >= 1.0,
            f"error_merge_previous must be a finite number >= 1 (errors must not shrink up the DAG), got {self.error_merge_previous!r}",
        )
        need(_finite(self.error_merge_additive) and self.error_merge_additive >= 0.0, f"error_merge_additive must be a finite number >= 0, got {self.error_merge_additive!r}")
        need(_finite(self.error_edge_limit) and self.error_edge_limit >= 0.0, f"error_edge_limit must be a finite number >= 0, got {self.error_edge_limit!r}")
        need(self.simplify_fallback in ("sloppy", None), f"simplify_fallback must be 'sloppy' or None, got {self.simplify_fallback!r}")
        need(_finite(self.sloppy_error_factor) and self.sloppy_error_factor >= 1.0, f"sloppy_error_factor must be a finite number >= 1, got {self.sloppy_error_factor!r}")
        need(0.0 <= self.error_margin < 0.01, f"error_margin must lie in [0, 0.01), got {self.error_margin}")
        need(isinstance(self.processes, int) and self.processes >= 1, f"processes must be an int >= 1, got {self.processes!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """A hash of every field that changes the built asset (not `processes`)."""
        fields = self.to_dict()
        fields.pop("processes")
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()
