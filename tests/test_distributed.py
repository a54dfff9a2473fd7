"""Sweeps and builds on Ray (jaxstream.distributed) against their local runs, exactly.

One local Ray instance of 2 CPUs serves the module. Its worker processes inherit the suite's
compile settings and persistent compilation cache, so the one sweep program (batches of 4)
is compiled once by the local reference sweep and read back by each worker; a worker process
still costs its imports and the trace (about 15 s here), so the module starts as few as it can.
"""

from __future__ import annotations

import functools
import socket
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

import jaxstream as js  # noqa: E402
import ray_faults  # noqa: E402
from jaxstream.distributed import ray_build, ray_scene, ray_sweep  # noqa: E402
from jaxstream.lod import LodConfig  # noqa: E402
from jaxstream.lod.asset import ARRAY_FIELDS  # noqa: E402
from jaxstream.lod.assetio import build_lod_file, cache_paths, load_asset  # noqa: E402
from streaming_paths import moving_cameras, policy_config, policy_scene  # noqa: E402

BATCH = 4
# Seven settings that stream differently, and one whose loads exceed the load list's capacity.
GOOD = [dict(loads_per_frame=lpf, geometry_bytes=gb) for lpf in (1, 2, 4, 8) for gb in (1 << 14, 1 << 16)][:7]
BAD = dict(loads_per_frame=999)


@pytest.fixture(scope="module")
def cluster():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # "os.fork() was called" (Ray starts its processes)
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=256 << 20)
    # The fault wrappers travel by value: the workers cannot import tests/ modules.
    ray.cloudpickle.register_pickle_by_value(ray_faults)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def case():
    """The scene, cameras, config and each good setting's row from `jaxstream.sweep` run here:
    settings 0-3 in one batch, 4-6 beside setting 3 (a batch of 4 real settings, so that
    every reference row comes from the one compiled program the tasks use, and the padded
    last task is checked against rows computed without padding)."""
    scene, cams = policy_scene(), moving_cameras(8)
    config = policy_config(dict(max_groups=256))
    ref = js.sweep(scene, GOOD[:4], cams, config) + js.sweep(scene, GOOD[3:7], cams, config)[1:]
    assert len({int(r["loads_served"].sum()) for r in ref}) > 2  # the settings matter
    return scene, cams, config, ref


def assert_rows_equal(got, want):
    assert len(got) == len(want)
    for i, (g, w) in enumerate(zip(got, want)):
        assert g is not None, i
        assert set(g) == set(w), i
        for k in w:
            assert g[k].dtype == w[k].dtype and np.array_equal(g[k], w[k]), (i, k)


def test_missing_ray_names_the_extra(monkeypatch, case):
    scene, cams, config, _ = case
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r"jaxstream\[ray\]"):
        ray_sweep(scene, GOOD, cams, config)
    with pytest.raises(ImportError, match=r"jaxstream\[ray\]"):
        ray_build([__file__])


def test_bad_arguments_fail_before_work(tmp_path, case):
    scene, cams, config, _ = case
    with pytest.raises(ValueError, match="batch_size"):
        ray_sweep(scene, GOOD, cams, config, batch_size=0)
    with pytest.raises(ValueError, match="pixel_error"):
        ray_sweep(scene, GOOD, cams, config, pixel_error=-1.0)
    with pytest.raises(FileNotFoundError, match="nothere.obj"):
        ray_build([tmp_path / "nothere.obj"])
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="not a folder"):
        ray_sweep(scene, GOOD, cams, config, resume_dir=tmp_path / "file")


def test_tasks_ask_for_whole_gpu_nodes_where_there_are_gpus():
    from jaxstream.distributed import task_resources

    node = lambda cpus, gpus=0, alive=True: {"Alive": alive, "Resources": {"CPU": cpus, **({"GPU": gpus} if gpus else {})}}  # noqa: E731
    options, slots = task_resources([node(16, 8), node(16, 8), node(64, 0), node(8, 8, alive=False)], 1, None, 3)
    assert (options["num_gpus"], slots, options["max_calls"], options["max_retries"]) == (8, 2, 0, 3)
    options, slots = task_resources([node(16, 8), node(16, 4)], 1, None, 3)  # the smallest GPU node's count
    assert (options["num_gpus"], slots) == (4, 3) and "max_calls" not in options  # mixed nodes: Ray's default
    options, slots = task_resources([node(16, 8)], 1, 1, 0)  # asked for one GPU a task
    assert (options["num_gpus"], slots, options["max_retries"]) == (1, 8, 0) and "max_calls" not in options
    options, slots = task_resources([node(2), node(6)], 2, None, 3)  # no GPUs: CPUs only
    assert (options["num_gpus"], options["num_cpus"], slots) == (0, 2, 4)
    with pytest.raises(ValueError, match="no node of the cluster fits a task of 1 CPUs and 16 GPUs"):
        task_resources([node(16, 8)], 1, 16, 3)


def test_sweep_equals_local_sweep(cluster, case, capsys, monkeypatch):
    scene, cams, config, ref = case
    puts = []
    real_put = ray.put
    monkeypatch.setattr(ray, "put", lambda x, **kw: (puts.append(type(x).__name__), real_put(x, **kw))[1])
    r = ray_sweep(scene, GOOD + [BAD], cams, config, batch_size=BATCH, progress=True)
    assert_rows_equal(r.runs[:7], ref)  # row for row, bit for bit, in order; the padding dropped
    assert r.runs[7] is None and list(r.failures) == [7]
    assert "setting 7" in r.failures[7] and "loads_per_frame 999" in r.failures[7] and "max_loads" in r.failures[7]
    assert (r.tasks, r.batch_size, r.computed, r.resumed) == (2, BATCH, 7, 0)
    assert sum(r.workers.values()) == 7
    assert puts.count("Scene") == 1  # the scene travels once, whatever the number of tasks
    bar = capsys.readouterr().err
    assert "ray sweep" in bar and "7/7" in bar and socket.gethostname() in bar  # the bar names the host


def test_killed_worker_is_retried_without_losing_or_repeating_a_row(cluster, case, tmp_path):
    scene, cams, config, ref = case
    marker = tmp_path / "deaths"
    runner = functools.partial(ray_faults.sweep_dies, at=GOOD[5], marker=str(marker))
    r = ray_sweep(scene, GOOD, cams, config, batch_size=BATCH, progress=False, runner=runner,
                  resume_dir=tmp_path / "done")  # fmt: skip
    assert len(marker.read_text().split()) == 1  # the second batch's worker died once
    assert r.failures == {} and r.computed == 7
    assert_rows_equal(r.runs, ref)
    keys = []  # every setting written exactly once
    for f in (tmp_path / "done").glob("batch-*.npz"):
        with np.load(f) as npz:
            keys += list(npz["__keys__"])
    assert len(keys) == len(set(keys)) == 7
    assert not list((tmp_path / "done").glob(".*"))  # no temporary file left


def test_dead_batch_is_reported_and_the_sweep_resumes(cluster, case, tmp_path):
    scene, cams, config, ref = case
    marker, folder = tmp_path / "deaths", tmp_path / "done"
    runner = functools.partial(ray_faults.sweep_dies, at=GOOD[5], marker=str(marker), always=True)
    first = ray_sweep(scene, GOOD + [BAD], cams, config, batch_size=BATCH, progress=False, runner=runner,
                      max_retries=0, resume_dir=folder)  # fmt: skip
    assert sorted(first.failures) == [4, 5, 6, 7]  # the dead batch, setting by setting, and the bad one
    assert all("worker died" in first.failures[i] and f"setting {i}" in first.failures[i] for i in (4, 5, 6))
    assert_rows_equal(first.runs[:4], ref[:4])  # the other batch finished
    assert len(list(folder.glob("batch-*.npz"))) == 1
    # Resumed (another batch size, and a setting repeated): only the missing settings run.
    again = ray_sweep(scene, GOOD + [GOOD[0]], cams, config, batch_size=BATCH, progress=False, resume_dir=folder)
    assert (again.resumed, again.computed, again.tasks, again.failures) == (5, 3, 1, {})
    assert_rows_equal(again.runs, ref + ref[:1])  # the resumed table is the uninterrupted one
    # A folder of another sweep is refused before any work.
    with pytest.raises(ValueError, match="another sweep"):
        ray_sweep(scene, GOOD, cams[:-1], config, resume_dir=folder)


# ---------------------------------------------------------------- builds


def write_meshes(folder: Path) -> list[Path]:
    import trimesh

    from jaxstream.lod import procedural as P

    folder.mkdir(parents=True, exist_ok=True)
    torus = trimesh.Trimesh(*P.demo_mesh(600), process=False)
    paths = [folder / "torus.obj", folder / "ball.ply", folder / "box.glb"]
    torus.export(paths[0])
    trimesh.creation.icosphere(subdivisions=3).export(paths[1])
    trimesh.creation.box().export(paths[2])
    return paths


def test_build_equals_local_build(cluster, tmp_path):
    config = LodConfig(cluster_triangles=32, group_clusters=8)
    local = [build_lod_file(p, config) for p in write_meshes(tmp_path / "local")]  # caches next to them
    paths = write_meshes(tmp_path / "ray")
    bad = tmp_path / "ray" / "broken.obj"
    bad.write_text("v 0 0 0\nf 1 2 3 nonsense\n")
    marker = tmp_path / "deaths"
    runner = functools.partial(ray_faults.build_dies, at="ball.ply", marker=str(marker))
    out = ray_build(paths + [bad, paths[0]], config, progress=False, runner=runner)
    assert [o.path for o in out] == [str(p) for p in paths + [bad, paths[0]]]
    assert len(marker.read_text().split()) == 1  # the ball's worker died once and was retried
    assert not out[3].ok and "broken.obj" in out[3].error and all(o.ok for o in out[:3])
    assert out[4].cache_path == out[0].cache_path  # a path given twice is built once
    for p, o, want in zip(paths, out, local):
        assert o.cache == "miss" and o.cache_path == str(cache_paths(p, None, config)[0])  # a local build's key
        saved = load_asset(o.cache_path, expect_mesh_hash=want.mesh_hash, expect_config=config)
        for asset in (o.asset, saved):
            for name in ARRAY_FIELDS:
                a, b = getattr(asset, name), getattr(want, name)
                assert a.dtype == b.dtype and np.array_equal(a, b), (p.name, name)
    assert not list((tmp_path / "ray").glob(".*"))  # nothing half-written
    # Built again: every cache is used, as a local build would use it.
    again = ray_build(paths, config, progress=False, return_assets=False)
    assert [o.cache for o in again] == ["hit"] * 3 and all(o.asset is None for o in again)


def test_a_build_task_never_imports_jax(tmp_path):
    """A cluster that only builds needs no JAX: the task a build worker runs imports none."""
    import subprocess

    path = write_meshes(tmp_path)[2]
    code = ("import sys; from jaxstream.distributed.build import _task, build_file; "
            f"out = _task(build_file, False, {str(path)!r}); assert 'error' not in out, out; "
            "assert 'jax' not in sys.modules, sorted(m for m in sys.modules if m.startswith('jax'))")  # fmt: skip
    subprocess.run([sys.executable, "-c", code], check=True)


def test_scene_file_equals_from_file(cluster, tmp_path):
    from test_scene import write_two_mesh_glb

    path = tmp_path / "two.glb"
    write_two_mesh_glb(path)
    want = js.Scene.from_file(path, cache_dir=tmp_path / "local")
    got = ray_scene(path, cache_dir=tmp_path / "ray", progress=False)
    assert (got.name, got.num_geometries, got.num_instances) == (want.name, 2, 3)
    assert np.array_equal(got.instance_geometry, want.instance_geometry)
    assert np.array_equal(got.instance_transforms, want.instance_transforms)
    for a, b in zip(got.assets, want.assets):
        assert all(np.array_equal(getattr(a, n), getattr(b, n)) for n in ARRAY_FIELDS)
    names = lambda folder: sorted(p.name for p in folder.iterdir())  # noqa: E731
    assert names(tmp_path / "ray") == names(tmp_path / "local")  # the same cache files, the same keys


# ------------------------------------------------------------------ the command line (--ray)


def test_cli_sweep_and_build_on_ray_equal_their_local_runs(cluster, tmp_path, capsys):
    """`jaxstream sweep ... --ray` writes the rows of the local sweep, bit for bit and in
    order; `--resume` skips what is done; `jaxstream build a b --ray` writes the caches a
    local build writes."""
    import json

    from jaxstream.cli import main
    from jaxstream.lod import build_lod
    from jaxstream.lod.assetio import save_asset
    from jaxstream.lod.procedural import demo_mesh

    asset = tmp_path / "a.lod.npz"
    save_asset(build_lod(*demo_mesh(2_000)), asset)
    common = [str(asset), "--frames", "8", "--pixel-error", "1,4", "--geometry-mb", "0.05,8", "--quiet"]
    assert main(["sweep", *common, "--no-timing", "--out", str(tmp_path / "local")]) == 0
    assert main(["sweep", *common, "--ray", "--ray-batch", "4", "--out", str(tmp_path / "ray"),
                 "--resume", str(tmp_path / "done")]) == 0  # fmt: skip
    capsys.readouterr()
    local = json.loads((tmp_path / "local" / "sweep.json").read_text())
    on_ray = json.loads((tmp_path / "ray" / "sweep.json").read_text())
    assert on_ray["rows"] == local["rows"] and len(local["rows"]) == 4
    assert on_ray["info"]["ray"]["computed"] == 4 and on_ray["info"]["failed_settings"] == {}
    assert main(["sweep", *common, "--ray", "--ray-batch", "4", "--out", str(tmp_path / "ray"),
                 "--resume", str(tmp_path / "done")]) == 0  # fmt: skip
    again = json.loads((tmp_path / "ray" / "sweep.json").read_text())
    assert again["rows"] == local["rows"] and again["info"]["ray"]["resumed"] == 4 and again["info"]["ray"]["computed"] == 0
    capsys.readouterr()

    paths = [str(p) for p in write_meshes(tmp_path / "meshes")[:2]]
    assert main(["build", *paths, "--ray", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "2 of 2 built" in text
    local_dir = tmp_path / "local_meshes"
    for p in write_meshes(local_dir)[:2]:
        assert main(["build", str(p), "--quiet"]) == 0
    capsys.readouterr()
    for p in paths:
        a, b = load_asset(cache_paths(p)[0]), load_asset(cache_paths(local_dir / Path(p).name)[0])
        assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ARRAY_FIELDS)
    # A mesh that fails for a reason of its own is named, and the others still finish.
    bad = tmp_path / "meshes" / "broken.obj"
    bad.write_text("v 0 0 0\nf 1 2 3\n")
    assert main(["build", paths[0], str(bad), "--ray", "--quiet"]) == 1
    captured = capsys.readouterr()
    assert "broken.obj: failed:" in captured.err and "1 of 2 built" in captured.out
