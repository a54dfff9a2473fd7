"""A per-level report of a built asset, for people and for tests.

In the spirit of meshoptimizer's `demo/nanite.cpp` statistics: how full clusters are,
how much each level keeps of the one below, where simplification got stuck, the error
range per level, device bytes, and what the builder repaired or noted on the way.
`LodAsset.report()` returns one; `str(report)` prints it, `report.to_dict()` is JSON-ready.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LevelStats", "LodReport", "build_report"]

_FLOAT32_MAX = float(np.finfo(np.float32).max)
# Entries of build_info["repairs"] that describe the mesh rather than count a repair:
# printed together on one line instead of one "repair:" line each.
_MESH_FACTS = ("input_vertices", "input_triangles", "vertices", "triangles", "open_edges", "non_manifold_edges")


@dataclass(frozen=True)
class LevelStats:
    """One LoD level (0 = the original mesh). `report.levels[i].triangles` and
    `report.levels[i]["triangles"]` both work."""

    level: int
    groups: int
    clusters: int
    triangles: int
    vertices: int  # sum over clusters of their unique vertices (what the device stores)
    tris_per_cluster: float  # mean
    vertices_per_cluster: float  # mean
    fill: float  # tris_per_cluster / config.cluster_triangles: 1.0 is perfectly full clusters
    min_cluster_triangles: int  # the emptiest cluster
    clusters_per_group: float  # mean
    stuck_groups: int  # groups whose simplification did not reduce them (group_stuck)
    stuck_triangles: int  # triangles of those groups
    terminal_groups: int  # groups never simplified further (persistent when streaming)
    terminal_triangles: int
    error_min: float | None  # over finite, non-terminal group errors; None if there are none
    error_max: float | None
    kept: float | None  # triangles / triangles of the level below; None at level 0
    bytes: int  # device bytes of the level's groups

    def __getitem__(self, key: str):
        return getattr(self, key)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class LodReport:
    """What `build_report` found. `levels` finest first; `totals` over all levels;
    `repairs` is `build_info["repairs"]` as the builder filled it; `notes` are short lines
    for people (the builder's own notes and stuck entries, plus what this report noticed)."""

    levels: list[LevelStats]
    totals: dict
    repairs: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    mesh_hash: str = ""
    config: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "levels": [level.to_dict() for level in self.levels],
            "totals": dict(self.totals),
            "repairs": _jsonable(self.repairs),
            "notes": list(self.notes),
            "mesh_hash": self.mesh_hash,
            "config": dict(self.config),
        }

    def table(self) -> str:
        """The per-level table, aligned, with a totals row."""
        columns = [
            ("level", lambda s: str(s.level)),
            ("groups", lambda s: str(s.groups)),
            ("clusters", lambda s: str(s.clusters)),
            ("triangles", lambda s: str(s.triangles)),
            ("tri/cl", lambda s: f"{s.tris_per_cluster:.1f}"),
            ("fill", lambda s: f"{100 * s.fill:.0f}%"),
            ("vtx/cl", lambda s: f"{s.vertices_per_cluster:.1f}"),
            ("kept", lambda s: "-" if s.kept is None else f"{s.kept:.3f}"),
            ("stuck tri", lambda s: str(s.stuck_triangles)),
            ("terminal", lambda s: str(s.terminal_groups)),
            ("err min", lambda s: _short_float(s.error_min)),
            ("err max", lambda s: _short_float(s.error_max)),
            ("KiB", lambda s: f"{s.bytes / 1024:.1f}"),
        ]
        rows = [[name for name, _ in columns]]
        rows += [[cell(stats) for _, cell in columns] for stats in self.levels]
        t = self.totals
        rows.append(
            ["all", str(t["groups"]), str(t["clusters"]), str(t["triangles"]), "", "", "", "",
             str(t["stuck_triangles"]), str(t["terminal_groups"]), "", "", f"{t['bytes'] / 1024:.1f}"]
        )  # fmt: skip
        widths = [max(len(row[i]) for row in rows) for i in range(len(columns))]
        lines = ["  ".join(cell.rjust(width) for cell, width in zip(row, widths)) for row in rows]
        lines.insert(1, "  ".join("-" * width for width in widths))
        lines.insert(len(lines) - 1, lines[1])
        return "\n".join(lines)

    def __str__(self) -> str:
        t = self.totals
        head = (
            f"LoD asset: {t['input_triangles']} triangles in, {t['levels']} levels, {t['groups']} groups, "
            f"{t['clusters']} clusters, {t['nodes']} nodes, {t['bytes'] / 1024:.1f} KiB "
            f"({t['persistent_bytes'] / 1024:.1f} KiB persistent); group errors: {_METRIC_NAMES.get(t['error_metric'], t['error_metric'])}"
        )
        lines = [head, self.table()]
        facts = {k: v for k, v in self.repairs.items() if k in _MESH_FACTS}
        if facts:
            lines.append("mesh: " + ", ".join(f"{k}={v}" for k, v in facts.items()))
        for name, count in self.repairs.items():
            if count and name not in _MESH_FACTS:
                lines.append(f"repair: {name}: {count}")
        lines += [f"note: {note}" for note in self.notes]
        return "\n".join(lines)


# How the report names each `LodConfig.error_metric`.
_METRIC_NAMES = {
    "sample": "the sample's quadric estimate (error_metric='sample')",
    "bound": "a conservative deviation bound (error_metric='bound')",
}


def build_report(asset) -> LodReport:
    """Per-level statistics of a `LodAsset` (see `LevelStats`), totals, repairs and notes."""
    level_of_group = asset.group_lod_level.astype(np.int64)
    num_levels = int(level_of_group.max()) + 1 if level_of_group.size else 0
    level_of_cluster = level_of_group[asset.cluster_group]
    max_triangles = asset.config.cluster_triangles
    error = asset.group_error.astype(np.float64)
    # Terminal groups carry the largest float32 so traversal always enters them: not an error.
    measured = np.isfinite(error) & (error < _FLOAT32_MAX)

    levels: list[LevelStats] = []
    for level in range(num_levels):
        in_level = level_of_group == level
        cluster_tris = asset.cluster_triangle_count[level_of_cluster == level].astype(np.int64)
        cluster_verts = asset.cluster_vertex_count[level_of_cluster == level].astype(np.int64)
        group_tris = asset.group_triangle_count.astype(np.int64)
        groups, clusters, triangles = int(in_level.sum()), int(cluster_tris.size), int(cluster_tris.sum())
        errors = error[in_level & measured]
        below = levels[-1].triangles if levels else 0
        levels.append(
            LevelStats(
                level=level,
                groups=groups,
                clusters=clusters,
                triangles=triangles,
                vertices=int(cluster_verts.sum()),
                tris_per_cluster=triangles / clusters if clusters else 0.0,
                vertices_per_cluster=float(cluster_verts.sum()) / clusters if clusters else 0.0,
                fill=triangles / clusters / max_triangles if clusters else 0.0,
                min_cluster_triangles=int(cluster_tris.min()) if clusters else 0,
                clusters_per_group=clusters / groups if groups else 0.0,
                stuck_groups=int((in_level & asset.group_stuck).sum()),
                stuck_triangles=int(group_tris[in_level & asset.group_stuck].sum()),
                terminal_groups=int((in_level & asset.group_terminal).sum()),
                terminal_triangles=int(group_tris[in_level & asset.group_terminal].sum()),
                error_min=float(errors.min()) if errors.size else None,
                error_max=float(errors.max()) if errors.size else None,
                kept=triangles / below if level > 0 and below else None,
                bytes=int(asset.group_bytes[in_level].astype(np.int64).sum()),
            )
        )

    last = levels[-1] if levels else None
    persistent, persistent_reason = asset.persistent_groups()
    totals = {
        "levels": num_levels,
        "groups": int(asset.num_groups),
        "clusters": int(asset.num_clusters),
        "nodes": int(asset.num_nodes),
        "triangles": sum(s.triangles for s in levels),
        "input_triangles": levels[0].triangles if levels else 0,
        "bytes": sum(s.bytes for s in levels),
        "persistent_bytes": int(asset.group_bytes[persistent].astype(np.int64).sum()),
        # the groups streaming keeps resident (the sample's rule: the last level's one cluster)
        "persistent_groups": [int(g) for g in np.flatnonzero(persistent)],
        "persistent_reason": persistent_reason,
        "terminal_groups": int(asset.group_terminal.sum()),
        "stuck_groups": sum(s.stuck_groups for s in levels),
        "stuck_triangles": sum(s.stuck_triangles for s in levels),
        "level0_fill": levels[0].fill if levels else 0.0,
        "last_level": last.level if last else -1,
        "last_level_groups": last.groups if last else 0,
        "last_level_clusters": last.clusters if last else 0,
        "last_level_triangles": last.triangles if last else 0,
        # docs/design.md: the loop ends with one group holding one cluster, unless nothing
        # simplifies further (open borders, locked vertices).
        "single_root": bool(last is not None and last.groups == 1 and last.clusters == 1),
        "error_metric": asset.config.error_metric,
    }

    info = asset.build_info or {}
    repairs = info.get("repairs") or {}
    if not isinstance(repairs, dict):
        repairs = {"repairs": repairs}
    notes = _builder_notes(info)
    notes.append(_persistent_note(asset, persistent, persistent_reason))
    if last is not None and not totals["single_root"]:
        notes.append(
            f"reduction stopped at level {last.level}: {_count(last.triangles, 'triangle')} in "
            f"{_count(last.clusters, 'cluster')} and {_count(last.groups, 'group')} remain (not a single cluster)"
        )
    if totals["stuck_triangles"]:
        levels_with = [s.level for s in levels if s.stuck_triangles]
        notes.append(
            f"{_count(totals['stuck_triangles'], 'stuck triangle')} in {_count(totals['stuck_groups'], 'group')} "
            f"(levels {', '.join(map(str, levels_with))}; stuck_policy={asset.config.stuck_policy!r})"
        )
    return LodReport(
        levels=levels,
        totals=totals,
        repairs=_jsonable(dict(repairs)),
        notes=notes,
        mesh_hash=str(asset.mesh_hash),
        config=asset.config.to_dict(),
    )


def _builder_notes(info: dict) -> list[str]:
    """The builder's own remarks: `notes` (a string or a list), and `stuck` and
    `stop_reason` entries, whatever their shape, as one line each."""
    notes: list[str] = []
    raw = info.get("notes")
    if isinstance(raw, str):
        notes.append(raw)
    elif isinstance(raw, (list, tuple)):
        notes += [str(note) for note in raw]
    elif raw:
        notes.append(str(raw))
    for key in ("stop_reason", "stuck", "stuck_reasons"):
        value = info.get(key)
        if value is None or value == {} or value == []:
            continue
        if isinstance(value, dict):
            value = ", ".join(f"{k}={_jsonable(v)}" for k, v in value.items())
        notes.append(f"{key}: {value}")
    return notes


def _persistent_note(asset, persistent, reason) -> str:
    """Which groups stay resident when streaming, and why."""
    ids = np.flatnonzero(persistent)
    if ids.size == 1:
        g = int(ids[0])
        return (
            f"persistent: group {g} (level {int(asset.group_lod_level[g])}, "
            f"{_count(int(asset.group_cluster_count[g]), 'cluster')}, "
            f"{_count(int(asset.group_triangle_count[g]), 'triangle')}): {reason}"
        )
    shown = ", ".join(map(str, ids[:8])) + (", ..." if ids.size > 8 else "")
    tris = int(asset.group_triangle_count[ids].astype(np.int64).sum())
    return f"persistent: groups {shown} ({_count(tris, 'triangle')}): {reason}"


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _short_float(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"


def _jsonable(value):
    """NumPy scalars and arrays inside dicts and lists become plain Python values."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
