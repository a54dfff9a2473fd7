"""The `jaxstream build` command: the procedural mesh, a mesh file and its cache, bad input."""

from __future__ import annotations

import os
from pathlib import Path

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

    # One file: the cache next to the mesh is the build's output.
    assert main(["build", str(mesh_path), "--quiet"]) == 0
    first = capsys.readouterr().out
    cache = tmp_path / "torus.ply.lod.npz"
    assert "cache: miss" in first and "built in" in first and f"saved {cache}" in first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["torus.ply", "torus.ply.lod.npz"]
    assert _table_rows(first)
    assert "note: " in first, "the report's notes are printed"

    second_out = tmp_path / "second.lod.npz"
    assert main(["build", str(mesh_path), "--out", str(second_out), "--quiet"]) == 0
    second = capsys.readouterr().out
    assert "cache: hit" in second and "loaded from cache in" in second and "built in" not in second
    assert _table_rows(second) == _table_rows(first)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["second.lod.npz", "torus.ply", "torus.ply.lod.npz"]

    a, b = load_asset(cache), load_asset(second_out)
    assert a.num_triangles == b.num_triangles
    assert np.array_equal(a.triangles, b.triangles)
    assert a.report().levels[0].triangles == len(faces)

    # Other build options: their own cache beside the first, which stays as it was.
    before = cache.read_bytes()
    assert main(["build", str(mesh_path), "--cluster-triangles", "64", "--quiet"]) == 0
    third = capsys.readouterr().out
    assert "cache: miss" in third
    (other,) = [p for p in tmp_path.glob("torus.ply.cfg-*.lod.npz")]
    assert cache.read_bytes() == before
    assert load_asset(other).config.cluster_triangles == 64
    assert main(["build", str(mesh_path), "--quiet"]) == 0
    assert "cache: hit" in capsys.readouterr().out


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
    assert main(["replay", str(asset), "--frames", "12", "--out", str(out), "--quiet", "--geometry-mb", "0.05",
                 "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert "loads served / requested" in text and "frames until the detail settled" in text
    assert "requests repeat while a load is in flight" in text.lower()
    import csv
    import json

    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert len(rows) == 12 and "geometry_budget_bytes" in rows[0]
    assert max(int(r["geometry_used_bytes"]) for r in rows) <= 0.05 * (1 << 20)
    frames = json.loads((out / "frames.json").read_text())
    assert len(frames["loads_served"]) == 12
    summary = json.loads((out / "summary.json").read_text())
    assert summary["peak resident groups"] >= 1
    # Numbers stay numbers in the JSON (the printed summary formats them).
    for key in ("peak geometry use of budget %", "loads served", "loads requested", "worst delivered error px",
                "frames with missing detail", "frames the geometry budget bound"):  # fmt: skip
        assert isinstance(summary[key], (int, float)) and not isinstance(summary[key], bool), key
    assert summary["loads served"] == sum(frames["loads_served"])
    assert summary["frames with missing detail"] == sum(1 for x in frames["forced_clusters"] if x > 0)
    assert summary["backend"].startswith("cpu") and "backend" in text
    # What the sample's streaming panel shows, and its warnings counted over the frames.
    assert summary["peak resident triangles"] == max(frames["resident_triangles"]) > 0
    assert "peak geometry use of budget" in text
    for key, message in (("warn_resident_groups", "No resident groups left"),
                         ("warn_geometry_memory", "Little geometry memory left")):  # fmt: skip
        on = sum(frames[key])
        assert summary[f"frames warning: {message}"] == on
        assert (f"WARNING: Streaming: {message}: on {on} of 12 frames" in text) == (on > 0)
    assert "warn_clas_groups_left" not in frames  # raster only


TWO_PATHS = """# a file as the sample's Save writes it: two paths, the second empty
smooth 1 loop 0 dur 10 ;
  {0, 2, 5}, {0, 0, 0}, {0, 1, 0}, {60} ;
  {5, 2, 0}, {0, 0, 0}, {0, 1, 0}, {60}

smooth 0 loop 0 dur 10
smooth 0 loop 0 dur 10 ;
  {3, 3, 3}, {0, 0, 0}, {0, 1, 0}, {50} ;
  {0, 1} ;
  {3, 3, -3}, {0, 0, 0}, {0, 1, 0}, {50}
"""


@pytest.mark.parametrize("command", ["preview", "replay"])
def test_path_index_is_checked_before_the_scene_is_loaded(tmp_path, capsys, command):
    from jaxstream.cli import parser as _parser
    from jaxstream.cli.common import chosen_path as _chosen_path
    from jaxstream.scene import CameraPath, CameraPathWarning

    file = tmp_path / "scene.camerapaths.txt"
    file.write_text(TWO_PATHS)
    # The scene file does not exist: each of these must fail on the path first.
    missing_scene = str(tmp_path / "no-such-scene.obj")
    for extra, message in [
        (["--path-index", "3"], "--path-index 3 is out of range: " + str(file) + " holds 3 camera path(s)"),
        (["--path-index", "-1"], "--path-index must be >= 0"),
        (["--path-index", "1"], "--path-index 1: that path of " + str(file) + " has no keyframes"),
    ]:
        assert main([command, missing_scene, "--path", str(file), *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and "no-such-scene" not in err, err
    assert main([command, missing_scene, "--path-index", "1"]) == 2
    assert "--path-index needs --path" in capsys.readouterr().err
    (tmp_path / "junk.txt").write_text("nothing to see\n")
    assert main([command, missing_scene, "--path", str(tmp_path / "junk.txt")]) == 2
    assert "--path " in (err := capsys.readouterr().err) and "line 1, column 1: no camera path found" in err
    # A good index picks that path; what the sample skips is reported, one line each.
    args = _parser().parse_args([command, "--path", str(file), "--path-index", "2"])
    path = _chosen_path(args)
    err = capsys.readouterr().err
    assert f"jaxstream {command}: warning: {file}: line 9, column 3: skipped a keyframe" in err
    with pytest.warns(CameraPathWarning):
        assert path == CameraPath.load(file, 2) and path.num_keyframes == 2 and not path.smooth
        assert _chosen_path(_parser().parse_args([command, "--path", str(file)])) == CameraPath.load(file, 0)


def test_replay_bad_clas_budget_is_one_line_error(capsys):
    code = main(["replay", "--ray-tracing", "allocator", "--clas-mb", "100", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "--clas-mb" in err and err.count("\n") == 1


def test_replay_checks_the_latency_against_the_task_model_first(tmp_path, capsys):
    missing_scene = str(tmp_path / "no-such-scene.obj")  # the check comes before the scene is read
    assert main(["replay", missing_scene, "--latency", "4"]) == 2
    err = capsys.readouterr().err
    assert "--latency 4: --task-model slots" in err and "no-such-scene" not in err, err
    assert main(["replay", missing_scene, "--latency", "4", "--task-model", "queue"]) == 2
    assert "no-such-scene" in capsys.readouterr().err  # accepted: it got as far as the scene


# ------------------------------------------------------------------ bad input, failures (issue 12)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["replay", "--pixel-error", "nan"], "--pixel-error must be a finite number > 0, got nan"),
        (["replay", "--pixel-error", "-1"], "--pixel-error must be a finite number > 0, got -1.0"),
        (["preview", "--pixel-error", "inf"], "--pixel-error must be a finite number > 0, got inf"),
        (["replay", "--geometry-mb", "-5"], "--geometry-mb must be a finite number > 0"),
        (["replay", "--geometry-mb", "0"], "--geometry-mb must be a finite number > 0"),
        (["replay", "--transfer-mb", "0"], "--transfer-mb must be a finite number > 0"),
        (["render", "--transfer-mb", "0"], "--transfer-mb must be a finite number > 0"),
        (["sweep", "--transfer-mb", "0"], "--transfer-mb must be a finite number > 0"),
        (["sweep", "--pixel-error", "nan"], "--pixel-error must be a finite number > 0, got nan"),
        (["replay", "--transfer-mb", "nan"], "--transfer-mb must be a finite number > 0"),
        (["replay", "--clas-mb", "inf"], "--clas-mb must be a finite number >= 0"),
        (["replay", "--max-loads", "0"], "--max-loads must be an integer >= 1, got 0"),
        (["replay", "--age-threshold", "65535"], "--age-threshold must be an integer >= 0 and <= 65534"),
        (["replay", "--pixel-error", "0"], "--pixel-error must be a finite number > 0, got 0.0"),
        (["replay", "--frames", "0"], "--frames must be an integer >= 1, got 0"),
        (["replay", "--latency", "0"], "--latency must be an integer >= 1, got 0"),
        (["replay", "--occlusion"], "--occlusion needs --culling"),
        (["sweep", "--occlusion", "--culling", "--culling-bounds", "spheres"], "--occlusion needs --culling"),
        (["render", "--occlusion", "--culling", "--ray-tracing", "allocator"], "--occlusion needs --culling"),
        (["replay", "--culling", "--two-pass"], "--two-pass needs --occlusion"),
    ],
)
def test_bad_numbers_are_refused_first_naming_the_option(tmp_path, capsys, argv, message):
    missing_scene = str(tmp_path / "no-such-scene.obj")  # checked before the scene is read
    out = tmp_path / "out"
    assert main([argv[0], missing_scene, *argv[1:], *(["--out", str(out)] if argv[0] != "preview" else [])]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "no-such-scene" not in err, err
    assert err.count(message.split()[0]) == 1  # the option named once
    assert not out.exists()


def test_out_is_checked_before_the_replay(tmp_path, capsys, monkeypatch):
    import jaxstream.host.streamer as streamer

    def never(*a, **k):  # the replay must not start
        raise AssertionError("the replay started")

    monkeypatch.setattr(streamer, "replay_chunked", never)
    afile = tmp_path / "a-file"
    afile.write_text("keep me")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        for out, message in [
            (afile, f"--out {afile}: exists and is not a folder"),
            (locked, f"--out {locked}: the folder is not writable"),
            (locked / "sub", f"--out {locked / 'sub'}: cannot be created ({locked} is not a writable folder)"),
        ]:
            if os.access(locked, os.W_OK) and "locked" in str(out):
                continue  # running as root: permissions do not bind
            assert main(["replay", "--frames", "2", "--quiet", "--out", str(out)]) == 2
            err = capsys.readouterr().err
            assert message in err and err.count("\n") == 1, err
    finally:
        locked.chmod(0o700)
    assert afile.read_text() == "keep me"


def test_build_out_checked_first_and_no_temp_names(tmp_path, capsys):
    folder = tmp_path / "x.lod.npz"
    folder.mkdir()
    assert main(["build", "--triangles", "500", "--out", str(folder), "--quiet"]) == 2
    captured = capsys.readouterr()
    assert f"--out {folder}: is a folder, not a file" in captured.err and "level" not in captured.out  # before the build
    # A missing folder is made, as replay's --out is.
    assert main(["build", "--triangles", "500", "--out", str(tmp_path / "no" / "x.lod.npz"), "--quiet"]) == 0
    assert load_asset(tmp_path / "no" / "x.lod.npz").num_triangles > 0
    assert "cache:" not in capsys.readouterr().out  # the procedural mesh has no cache
    # save_asset itself names the target, never its temporary file.
    from jaxstream.lod import build_lod
    from jaxstream.lod.assetio import save_asset

    with pytest.raises(OSError) as info:
        save_asset(build_lod(*demo_mesh(500)), folder)
    assert ".tmp" not in str(info.value) and str(folder) in str(info.value)


def test_obj_index_errors_use_the_files_line_and_1_based_index(tmp_path, capsys):
    mesh = tmp_path / "bad.obj"
    mesh.write_text("# a triangle and a bad face\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\n")
    assert main(["build", str(mesh), "--out", str(tmp_path / "o.npz"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "line 6: face index 9 names no vertex (the file has 3 vertices" in err and err.count("\n") == 1, err
    assert "index 8" not in err and "out of bounds" not in err


@pytest.mark.parametrize(
    "keyframe, message",
    [
        ("{0, +nan, 5}, {0, 0, 0}, {0, 1, 0}, {60}", "line 2, column 7: non-finite value '+nan'"),
        ("{0, 1, 5}, {0, 0, 0}, {0, -inf, 0}, {60}", "line 2, column 29: non-finite value '-inf'"),
        ("{0, 0, 0}, {0, 0, 0}, {0, 1, 0}, {60}", "line 2, column 3: invalid keyframe: eye and center must differ"),
    ],
    ids=["nan", "inf", "zero view vector"],
)
def test_bad_path_cameras_are_refused_before_the_scene(tmp_path, capsys, keyframe, message):
    path = tmp_path / "p.txt"
    path.write_text(f"smooth 0 loop 0 dur 10 ;\n  {keyframe} ;\n  {{5, 2, 0}}, {{0, 0, 0}}, {{0, 1, 0}}, {{60}}\n")
    assert main(["replay", str(tmp_path / "no-such-scene.obj"), "--path", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "no-such-scene" not in err, err


def test_ctrl_c_exits_130_with_one_line_and_keeps_earlier_results(tmp_path, capsys, monkeypatch):
    import jaxstream.host.streamer as streamer

    out = tmp_path / "run"
    out.mkdir()
    (out / ".jaxstream-out").touch()  # an earlier run's folder
    for name in ("frames.csv", "frames.json", "summary.json"):
        (out / name).write_text(f"an earlier run's {name}")

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(streamer, "replay_chunked", interrupted)
    assert main(["replay", "--frames", "2", "--quiet", "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "jaxstream replay: interrupted" and "Traceback" not in err
    for name in ("frames.csv", "frames.json", "summary.json"):  # nothing already written is lost
        assert (out / name).read_text() == f"an earlier run's {name}"
    assert sorted(p.name for p in out.iterdir()) == [".jaxstream-out", "frames.csv", "frames.json", "summary.json"]


def test_a_failed_write_keeps_the_earlier_file(tmp_path, monkeypatch):
    from jaxstream.cli.outputs import write_text_atomic

    target = tmp_path / "summary.json"
    target.write_text("old")

    def broken(self, text):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_text", broken)
    with pytest.raises(OSError, match=r"summary\.json: could not write \(No space left on device\)") as info:
        write_text_atomic(target, "new")
    monkeypatch.undo()
    assert ".part" not in str(info.value) and target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_a_closed_pipe_exits_quietly(tmp_path):
    """`jaxstream build ... | head -1`: the reader goes away; no traceback, no message."""
    import subprocess
    import sys

    code = (
        "import sys, jaxstream.cli as c, jaxstream.cli.build as b\n"
        "def noisy(args):\n"
        "    for i in range(100000):\n"
        "        print('line', i)\n"
        "    return 0\n"
        "b.run = noisy\n"
        "sys.exit(c.main(['build', '--quiet']))\n"
    )
    cmd = f"set -o pipefail; {sys.executable} -c \"{code}\" | head -1"
    r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1], timeout=120)  # fmt: skip
    assert r.stdout == "line 0\n" and r.stderr == "", r.stderr
    assert r.returncode == 141  # the shell's code for SIGPIPE


def test_the_view_options_give_the_sample_view_or_the_earlier_one():
    """By default a frame's camera is the sample's (fov 60, its 1152 x 562 pane, its clip
    planes from the scene); --view hd is jaxstream's earlier one; --fov and the size override."""
    import argparse

    from jaxstream.cli import common, options
    from jaxstream.scene import demo_scene

    def cams(*argv):
        p = argparse.ArgumentParser()
        p.add_argument("--path", default=None)
        options.camera_options(p, 3)
        args = p.parse_args(list(argv))
        options.validate(args)
        return common.cameras(scene.default_path, scene, args)

    scene = demo_scene(copies=4, n_triangles=2000)
    near, far = scene.clip_planes()
    sample = cams()[1]
    assert (sample.fov_y_degrees, sample.width, sample.height, sample.near) == (60.0, 1152, 562, near)
    assert sample.far >= far
    hd = cams("--view", "hd")[1]
    assert (hd.fov_y_degrees, hd.width, hd.height, hd.near, hd.far) == (45.0, 1920, 1080, 0.01, np.inf)
    assert np.array_equal(hd.eye, sample.eye)
    # The sample's pixel is 2.7x coarser than the earlier default's.
    assert sample.threshold(1.0) / hd.threshold(1.0) == pytest.approx((np.tan(np.pi / 6) / 562) / (np.tan(np.pi / 8) / 1080))
    own = cams("--fov", "30", "--height", "100", "--width", "200")[1]
    assert (own.fov_y_degrees, own.width, own.height) == (30.0, 200, 100)
    with pytest.raises(ValueError, match="--fov"):
        cams("--fov", "180")


# ------------------------------------------------------------------ nothing of the user's is lost (issue 25)


def _sums(folder: Path) -> dict:
    import hashlib

    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip


def test_no_input_nor_foreign_file_is_overwritten_and_an_asset_needs_force(tmp_path, capsys):
    import json

    vertices, faces = demo_mesh(1000)
    mesh = tmp_path / "nut.ply"
    trimesh.Trimesh(vertices, faces, process=False).export(mesh)
    (tmp_path / "notes.txt").write_text("my notes")
    (tmp_path / "other.json").write_text('{"mine": 1}')
    assert main(["build", "--triangles", "500", "--out", str(tmp_path / "old.lod.npz"), "--quiet",
                 "--json", str(tmp_path / "report.json")]) == 0  # fmt: skip
    capsys.readouterr()
    run = tmp_path / "run"
    run.mkdir()
    (run / "frames.csv").write_text("my own table")  # a folder jaxstream did not write
    before = _sums(tmp_path)
    refusals = [
        (["build", str(mesh), "--out", str(mesh)], f"--out {mesh}: is an input of this command"),
        (["build", str(mesh), "--out", str(tmp_path / "notes.txt")], "exists and is not a jaxstream asset"),
        (["build", str(mesh), "--out", str(tmp_path / "old.lod.npz")], "a jaxstream asset exists there; pass --force"),
        (["build", "--out", str(tmp_path / "old.lod.npz")], "pass --force"),
        (["build", str(mesh), "--out", str(tmp_path / "n.lod.npz"), "--json", str(tmp_path / "other.json")],
         "--json " + str(tmp_path / "other.json") + ": exists and is not a jaxstream build report"),
        (["build", str(mesh), "--out", str(tmp_path / "n.lod.npz"), "--json", str(tmp_path / "report.json")],
         "a jaxstream build report exists there; pass --force"),
        (["build", str(mesh), "--out", str(tmp_path / "n.lod.npz"), "--json", str(mesh)], "is an input"),
        (["replay", str(mesh), "--out", str(run), "--frames", "2"], f"--out {run}: holds frames.csv, which jaxstream did not write"),
        (["sweep", str(mesh), "--out", str(run), "--frames", "2"], None),
        (["render", str(mesh), "--out", str(tmp_path / "notes.txt"), "--frames", "2", "--frame", "1"],
         f"--out {tmp_path / 'notes.txt'}: exists and is not a folder"),
    ]  # fmt: skip
    (run / "sweep.csv").write_text("my own sweep")
    before = _sums(tmp_path)
    for argv, message in refusals:
        assert main([*argv, "--quiet"]) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert message is None or message in err, (argv, err)
        assert _sums(tmp_path) == before, argv
    # The mesh's cache name held by a file that is not an asset: never replaced.
    (tmp_path / "nut.ply.lod.npz").write_text("not an asset")
    for argv in (["build", str(mesh)], ["replay", str(mesh), "--frames", "2", "--out", str(tmp_path / "r2")],
                 ["render", str(mesh), "--frames", "2", "--frame", "1", "--out", str(tmp_path / "p2")]):
        assert main([*argv, "--quiet"]) == 2, argv  # every command that builds a mesh's cache
        err = capsys.readouterr().err
        assert "its cache file" in err and err.count("\n") == 1, (argv, err)
        assert (tmp_path / "nut.ply.lod.npz").read_text() == "not an asset", argv
        assert not (tmp_path / "r2").exists() and not (tmp_path / "p2").exists(), argv
    assert main(["preview", str(mesh), "--frames", "2"]) == 2 and "its cache file" in capsys.readouterr().err
    (tmp_path / "nut.ply.lod.npz").unlink()
    # --force replaces an asset (and a report), and nothing else changes.
    assert main(["build", str(mesh), "--out", str(tmp_path / "old.lod.npz"), "--force", "--quiet",
                 "--json", str(tmp_path / "report.json")]) == 0  # fmt: skip
    assert "cache: miss (no cache written: --out saves the asset alone)" in capsys.readouterr().out
    after = _sums(tmp_path)
    assert {k for k in after if after[k] != before.get(k)} == {"old.lod.npz", "report.json"}
    assert load_asset(tmp_path / "old.lod.npz").report().levels[0].triangles == len(faces)
    assert json.loads((tmp_path / "report.json").read_text())["jaxstream_build_report"] == 1


def test_a_run_folder_is_reused_by_the_next_run(tmp_path, capsys, monkeypatch):
    """A folder jaxstream made is its own: the next run replaces its files (a marked folder)."""
    from jaxstream.lod import build_lod
    from jaxstream.lod.assetio import save_asset

    asset = tmp_path / "small.lod.npz"
    save_asset(build_lod(*demo_mesh(1_000)), asset)
    out = tmp_path / "run"
    for _ in range(2):
        assert main(["replay", str(asset), "--frames", "3", "--out", str(out), "--quiet", "--no-plots"]) == 0
    assert (out / ".jaxstream-out").exists() and (out / "frames.csv").exists()
    text = capsys.readouterr().out
    assert "1 instance of 1 geometry" in text  # the grammar of one


def test_replay_bogus_option_shows_the_replay_usage(capsys):
    with pytest.raises(SystemExit) as e:
        main(["replay", "--bogus"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "usage: jaxstream replay" in err and "unrecognized arguments: --bogus" in err


@pytest.mark.parametrize("command", ["replay", "sweep", "render"])
def test_occlusion_flag_reaches_the_config(command):
    """--occlusion (with --culling) switches the sample's occlusion culling on, its depth image
    at the frames' viewport (--width x --height), and --two-pass its second pass; both off by
    default."""
    from jaxstream.cli import common
    from jaxstream.cli.app import parser
    from jaxstream.cli.options import validate

    for extra, on, two in (([], False, False), (["--culling", "--occlusion"], True, False),
                           (["--culling", "--occlusion", "--two-pass"], True, True)):  # fmt: skip
        args = parser().parse_args([command, "--width", "320", "--height", "200", *extra])
        validate(args, lists=command == "sweep")
        if command == "sweep":  # lists: the largest of each, as sweep passes them
            largest = {k: max(getattr(args, k)) for k in ("transfer_mb", "max_loads", "age_threshold")}
            config = common.streaming_config(args, **largest, geometry_mb=64.0)
        else:
            config = common.streaming_config(args)
        assert config.occlusion is on and config.culling is on and config.two_pass is two
        assert config.occlusion_viewport == (320, 200)
