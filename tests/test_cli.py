"""The `jaxstream build` command: the procedural mesh, a mesh file and its cache, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from jaxstream.cli import main
from jaxstream.lod.assetio import load_asset
from jaxstream.lod.procedural import demo_mesh

TABLE_HEAD = ("level", "groups", "clusters", "triangles", "fill", "kept")


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    # A cache that cannot go next to the mesh falls back to the user's cache folder: keep
    # any such write inside this test.
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg-cache"))


def _table_rows(text: str) -> list[list[str]]:
    """The per-level rows (level number first) of the printed report table."""
    lines = text.splitlines()
    head = next(i for i, line in enumerate(lines) if line.split()[:4] == list(TABLE_HEAD[:4]))
    assert set(lines[head + 1].replace(" ", "")) == {"-"}, "the header is underlined"
    rows = []
    for line in lines[head + 2 :]:
        words = line.split()
        if not words or not words[0].isdigit():
            break
        rows.append(words)
    return rows


def test_build_procedural_mesh_prints_table_and_saves(tmp_path, capsys):
    out = tmp_path / "x.lod.npz"
    code = main(["build", "--triangles", "3000", "--out", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    for word in TABLE_HEAD:
        assert word in captured.out
    rows = _table_rows(captured.out)
    assert [int(r[0]) for r in rows] == list(range(len(rows))) and len(rows) >= 2
    assert any(line.split()[:1] == ["all"] for line in captured.out.splitlines()), "a totals row"
    assert str(out) in captured.out

    asset = load_asset(out)
    # The saved asset is the one whose table was printed.
    assert asset.num_levels == len(rows)
    assert [int(r[3]) for r in rows] == [s.triangles for s in asset.report().levels]
    assert abs(int(rows[0][3]) - 3000) <= 150


def test_build_mesh_file_then_cache_hit(tmp_path, capsys):
    vertices, faces = demo_mesh(2000)
    mesh_path = tmp_path / "torus.ply"
    trimesh.Trimesh(vertices, faces, process=False).export(mesh_path)

    first_out, second_out = tmp_path / "first.lod.npz", tmp_path / "second.lod.npz"
    assert main(["build", str(mesh_path), "--out", str(first_out), "--quiet"]) == 0
    first = capsys.readouterr().out
    assert "cache: miss" in first
    assert _table_rows(first)

    assert main(["build", str(mesh_path), "--out", str(second_out), "--quiet"]) == 0
    second = capsys.readouterr().out
    assert "cache: hit" in second
    assert _table_rows(second) == _table_rows(first)

    a, b = load_asset(first_out), load_asset(second_out)
    assert a.num_triangles == b.num_triangles
    assert np.array_equal(a.triangles, b.triangles)
    assert a.report().levels[0].triangles == len(faces)


def test_missing_mesh_file_is_one_line_error(tmp_path, capsys):
    missing = tmp_path / "no-such-mesh.obj"
    code = main(["build", str(missing), "--out", str(tmp_path / "never.lod.npz"), "--quiet"])
    captured = capsys.readouterr()
    assert code == 2
    error_lines = captured.err.strip().splitlines()
    assert len(error_lines) == 1, captured.err
    assert "no-such-mesh.obj" in error_lines[0]
    assert "Traceback" not in captured.err + captured.out
    assert not (tmp_path / "never.lod.npz").exists()


def test_preview_and_replay_on_a_saved_asset(tmp_path, capsys):
    from jaxstream.lod import build_lod
    from jaxstream.lod.assetio import save_asset
    from jaxstream.lod.procedural import demo_mesh

    asset = tmp_path / "small.lod.npz"
    save_asset(build_lod(*demo_mesh(2_000)), asset)
    assert main(["preview", str(asset), "--frames", "3"]) == 0
    text = capsys.readouterr().out
    assert "clusters" in text and text.count("\n") >= 5
    out = tmp_path / "run"
    assert main(["replay", str(asset), "--frames", "12", "--out", str(out), "--quiet", "--geometry-mb", "0.05"]) == 0
    text = capsys.readouterr().out
    assert "loads served / requested" in text and "frames until the detail settled" in text
    import csv
    import json

    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert len(rows) == 12 and "geometry_bytes" in rows[0]
    assert max(int(r["geometry_bytes"]) for r in rows) <= 0.05 * (1 << 20)
    frames = json.loads((out / "frames.json").read_text())
    assert len(frames["loads_served"]) == 12
    assert json.loads((out / "summary.json").read_text())["peak resident groups"] >= 1
