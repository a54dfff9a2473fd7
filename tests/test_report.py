"""The per-level report: numbers checked against a hand-made asset, text for people,
JSON for tools, and a real build."""

from __future__ import annotations

import json

import numpy as np
import pytest

from handmade_asset import make_asset
from jaxstream.lod.asset import group_device_bytes
from jaxstream.lod.config import LodConfig
from jaxstream.lod.report import LevelStats, LodReport, build_report

F32_MAX = float(np.finfo(np.float32).max)


@pytest.fixture
def asset():
    # level 0: groups 0, 1 (stuck), 2; level 1: groups 3, 4; level 2: group 5 (terminal)
    info = {
        "repairs": {"input_triangles": 300, "vertices_welded": np.int64(7), "duplicate_triangles_removed": 0},
        "notes": ["level 1: one group kept 90% of its triangles"],
        "stuck": {"groups": 1, "triangles": 12},
    }
    return make_asset(
        [[[100, 80], [12], [128, 128, 5]], [[90, 40], [20]], [[60]]],
        stuck=[1],
        config=LodConfig(cluster_triangles=128),
        build_info=info,
    )


def test_levels_match_the_asset(asset):
    report = build_report(asset)
    assert isinstance(report, LodReport) and [s.level for s in report.levels] == [0, 1, 2]
    l0, l1, l2 = report.levels
    assert (l0.groups, l0.clusters, l0.triangles) == (3, 6, 453)
    assert (l1.groups, l1.clusters, l1.triangles) == (2, 3, 150)
    assert (l2.groups, l2.clusters, l2.triangles) == (1, 1, 60)
    assert l0.tris_per_cluster == pytest.approx(453 / 6) and l0.fill == pytest.approx(453 / 6 / 128)
    assert l0.min_cluster_triangles == 5 and l0.clusters_per_group == pytest.approx(2.0)
    assert l0.vertices == 453 + 2 * 6  # strips: t + 2 vertices per cluster
    assert (l0.stuck_groups, l0.stuck_triangles) == (1, 12) and l1.stuck_triangles == 0
    assert (l2.terminal_groups, l2.terminal_triangles) == (1, 60) and l0.terminal_groups == 0
    assert l0.kept is None and l1.kept == pytest.approx(150 / 453) and l2.kept == pytest.approx(60 / 150)
    errors = asset.group_error
    assert l0.error_min == pytest.approx(float(errors[:3].min())) and l0.error_max == pytest.approx(float(errors[:3].max()))
    assert l2.error_min is None and l2.error_max is None  # terminal: float32 max is not an error
    bytes_per_group = group_device_bytes(
        asset.cluster_vertex_count, asset.cluster_triangle_count, asset.cluster_group, asset.num_groups
    )
    assert [s.bytes for s in report.levels] == [int(bytes_per_group[asset.group_lod_level == k].sum()) for k in range(3)]
    assert l0["triangles"] == l0.triangles  # dict-style access too


def test_totals(asset):
    totals = build_report(asset).totals
    assert totals["levels"] == 3 and totals["groups"] == 6 and totals["clusters"] == 10
    assert totals["triangles"] == 453 + 150 + 60 and totals["input_triangles"] == 453
    assert totals["stuck_triangles"] == 12 and totals["stuck_groups"] == 1 and totals["terminal_groups"] == 1
    assert totals["persistent_bytes"] == int(asset.group_bytes[5]) and totals["bytes"] == int(asset.group_bytes.sum())
    assert totals["level0_fill"] == pytest.approx(453 / 6 / 128)
    assert totals["single_root"] and totals["last_level"] == 2 and totals["last_level_triangles"] == 60


def test_errors_ignore_non_finite_and_terminal(asset):
    error = asset.group_error.copy()
    error[0], error[2] = np.inf, F32_MAX  # level 0 keeps only group 1's error
    stats = build_report(asset.replace(group_error=error)).levels[0]
    assert stats.error_min == stats.error_max == pytest.approx(float(error[1]))


def test_text_table_is_aligned_and_complete(asset):
    report = build_report(asset)
    table = report.table()
    lines = table.splitlines()
    assert len({len(line) for line in lines}) == 1  # aligned
    header = lines[0].split()
    for column in ["level", "groups", "clusters", "triangles", "tri/cl", "fill", "kept", "terminal", "KiB"]:
        assert column in header
    assert lines[2].split()[:4] == ["0", "3", "6", "453"]
    assert f"{100 * 453 / 6 / 128:.0f}%" in lines[2]  # level-0 fill is visible
    assert lines[-1].split()[0] == "all"
    text = str(report)
    assert table in text and text.startswith("LoD asset: 453 triangles in, 3 levels")
    assert "repair: vertices_welded: 7" in text
    assert "duplicate_triangles_removed" not in text  # zero counts stay out of the text
    assert "mesh: input_triangles=300" in text
    assert "note: level 1: one group kept 90% of its triangles" in text
    assert "note: stuck: groups=1, triangles=12" in text
    assert "12 stuck triangles in 1 group " in text
    assert "reduction stopped" not in text  # it ended in one cluster


def test_open_mesh_that_stopped_early_says_so():
    asset = make_asset([[[128, 128], [128, 100]], [[120, 110], [118]]])
    report = build_report(asset)
    assert not report.totals["single_root"]
    assert report.totals["last_level"] == 1 and report.totals["last_level_triangles"] == 348
    assert "reduction stopped at level 1: 348 triangles in 3 clusters and 2 groups remain" in str(report)


def test_to_dict_is_json_ready(asset):
    data = build_report(asset).to_dict()
    again = json.loads(json.dumps(data))
    assert again == data
    assert again["levels"][0]["triangles"] == 453 and again["repairs"]["vertices_welded"] == 7
    assert again["config"]["cluster_triangles"] == 128
    assert set(again["levels"][0]) == {f.name for f in LevelStats.__dataclass_fields__.values()}


def test_asset_report_method_and_empty_build_info():
    asset = make_asset([[[10]]])
    report = asset.report()
    assert report.repairs == {} and report.levels[0].terminal_groups == 1
    assert "repair" not in str(report) and len(report.levels) == 1


def test_report_of_a_real_build():
    from jaxstream.lod.build import build_lod
    from jaxstream.lod.procedural import demo_mesh, terrain

    closed = build_lod(*demo_mesh(4000)).report()
    assert closed.levels[0].triangles == closed.totals["input_triangles"] > 3800
    assert all(0.3 < s.kept < 0.7 for s in closed.levels[1:])
    assert closed.totals["single_root"] and closed.levels[0].fill > 0.8
    for lower, upper in zip(closed.levels[:-2], closed.levels[1:-1]):
        assert upper.error_max >= lower.error_min  # errors grow with the level
    opened = build_lod(*terrain(30)).report()
    assert opened.repairs.get("open_edges", 0) > 0 or "open" in str(opened)
    assert str(opened).count("\n") >= len(opened.levels) + 4


def test_which_groups_are_persistent_and_why():
    # The sample's rule: the last level's only group, when it holds one cluster; other
    # terminal groups (here group 1, stuck and terminal) stream.
    asset = make_asset([[[10, 8], [12]], [[9]]], terminal=[1, 2])
    mask, why = asset.persistent_groups()
    assert list(np.flatnonzero(mask)) == [2] and "last level's only group" in why
    report = build_report(asset)
    assert report.totals["persistent_groups"] == [2]
    assert report.totals["persistent_bytes"] == int(asset.group_bytes[2])
    assert "note: persistent: group 2 (level 1, 1 cluster, 9 triangles): the last level's only group" in str(report)
    # "terminal" keeps today's rule: every terminal group.
    assert list(np.flatnonzero(asset.persistent_groups("terminal")[0])) == [1, 2]
    # An asset that stopped at several clusters keeps its terminal groups, and says so.
    stopped = make_asset([[[128, 128], [128, 100]], [[120, 110], [118]]])
    mask, why = stopped.persistent_groups()
    assert list(np.flatnonzero(mask)) == [2, 3] and "not one cluster" in why
    assert "note: persistent: groups 2, 3 (348 triangles): 2 terminal groups (levels 1)" in str(build_report(stopped))
    with pytest.raises(ValueError, match="rule"):
        asset.persistent_groups("every")
