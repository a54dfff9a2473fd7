"""Build configuration of the offline LoD builder (SPEC section 3)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass

__all__ = ["LodConfig"]


@dataclass(frozen=True)
class LodConfig:
    """How a mesh becomes a cluster LoD asset. Frozen and hashable: it keys the cache."""

    cluster_triangles: int = 128  # most triangles in one cluster (the unit that is rendered)
    cluster_vertices: int = 128  # most unique vertices in one cluster
    group_clusters: int = 32  # most clusters in one group (the unit that is streamed)
    node_width: int = 8  # most children of one node of the spatial hierarchy
    decimation: float = 0.5  # each group is simplified to about this fraction of its triangles
    stuck_ratio: float = 0.85  # a group that keeps more than this fraction did not reduce: it is stuck
    stuck_policy: str = "carry"  # stuck groups: "carry" their clusters up a level, or make them "terminal"
    level_progress: float = 0.95  # stop when a level keeps more than this fraction of the previous level
    max_levels: int = 64  # safety stop for the level loop
    error_margin: float = 2.0**-16  # relative margin added to every group error, so float32 ties keep order
    simplify_aggressiveness: float = 7.0  # fast-simplification's `agg` (5..8 are its sane values)
    processes: int = 1  # worker processes for simplification (fast-simplification is not thread-safe)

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
        need(0.0 <= self.error_margin < 0.01, f"error_margin must lie in [0, 0.01), got {self.error_margin}")
        need(isinstance(self.processes, int) and self.processes >= 1, f"processes must be an int >= 1, got {self.processes!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """A hash of every field that changes the built asset (not `processes`)."""
        fields = self.to_dict()
        fields.pop("processes")
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()
