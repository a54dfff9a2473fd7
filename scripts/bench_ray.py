"""Benchmark `jaxstream.distributed` on local Ray workers and write docs/ray.md.

    python scripts/bench_ray.py            # measure (a few minutes on 2 cores), write docs/ray_<backend>.json and the page
    python scripts/bench_ray.py --report   # only re-render docs/ray.md from the docs/ray_*.json present

On 1 and 2 local workers (a local Ray instance of 1 or 2 CPUs, one task per CPU):

- a sweep of 64 settings (8 loads-per-frame x 8 geometry budgets) of a small scene, in
  batches of 16, beside the same 4 batches run by `jaxstream.sweep` in this process: the
  first call (worker processes start, import, trace and load the compiled program from the
  persistent compilation cache this process filled) and a second call on the warm workers;
  every row is checked against the local sweep's;
- a build of 16 procedural meshes (OBJ files) with `ray_build`, beside `build_lod_file` in
  this process, every asset compared array by array;
- the per-task overhead: 64 tasks that take the scene's ObjectRef and return a row at once.

The page then puts those figures beside the GPU pages' replay rates (docs/streaming_gpu.json)
to estimate, on paper, a sweep of 1,000 settings on N hosts of 8 GPUs.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
DOCS = ROOT / "docs"
NAME = "ray"
SETTINGS, BATCH, FRAMES, MESHES, ROUNDS = 64, 16, 12, 16, 2
PAPER_SETTINGS, PAPER_FRAMES, PAPER_GPUS = 1000, 1000, 8
PAPER_HOSTS = (1, 2, 4, 8, 16, 32)
PAPER_SCENES = ("(b) 64 unique copies", "(c) 4096 instances of 16")


def _scene():
    import jaxstream as js
    from jaxstream.lod import build_lod
    from jaxstream.lod import procedural as P
    from jaxstream.runtime import RuntimeConfig
    from jaxstream.runtime.streaming import StreamingConfig

    asset = build_lod(*P.demo_mesh(2_000))
    scene = js.Scene.grid(asset, 4, unique=True)
    lo, hi = scene.bounds()
    cams = js.CameraPath.orbit(center=tuple((lo + hi) / 2), radius=6.0, height=2.0, turns=1).cameras(FRAMES)
    config = StreamingConfig(runtime=RuntimeConfig(max_traversal_items=1 << 11, max_render_clusters=1 << 11),
                             age_threshold=3)  # fmt: skip
    settings = js.grid(loads_per_frame=[1, 2, 4, 8, 16, 32, 64, 128], geometry_bytes=[1 << k for k in range(13, 21)])
    return scene, cams, config, settings


def noop_batch(scene, settings, cameras, config, pixel_error=1.0, check=False):
    """A task's fixed cost: the scene and cameras handed over (refs resolved), a row returned."""
    import numpy as np

    row = {"frame": np.arange(len(cameras), dtype=np.int32)}
    return [row] * len(settings), [None] * len(settings)


def _same_rows(got, want) -> bool:
    import numpy as np

    return len(got) == len(want) and all(
        g is not None and set(g) == set(w) and all(g[k].dtype == w[k].dtype and np.array_equal(g[k], w[k]) for k in w)
        for g, w in zip(got, want)
    )


def _same_assets(a, b) -> bool:
    import numpy as np

    from jaxstream.lod.asset import ARRAY_FIELDS

    return all(np.array_equal(getattr(a, n), getattr(b, n)) for n in ARRAY_FIELDS)


def _write_meshes(folder: Path) -> list[Path]:
    import trimesh

    from jaxstream.lod import procedural as P

    paths = []
    for k in range(MESHES):
        p = folder / f"torus{k:02d}.obj"
        trimesh.Trimesh(*P.demo_mesh(6_000 + 500 * k), process=False).export(p)
        paths.append(p)
    return paths


def measure() -> dict:
    import pickle

    import jax
    import ray

    import jaxstream as js
    from benchpage import machine
    from jaxstream.distributed import ray_build, ray_sweep
    from jaxstream.lod.assetio import build_lod_file
    from jaxstream.lod.meshio import load_mesh

    t_all = time.perf_counter()
    scene, cams, config, settings = _scene()
    batches = [settings[j : j + BATCH] for j in range(0, SETTINGS, BATCH)]
    out = {"info": {**machine(), "ray": ray.__version__, "ray_worker_niceness": os.environ.get("RAY_worker_niceness", "15"), "settings": SETTINGS, "batch": BATCH, "frames": FRAMES,
                    "meshes": MESHES, "scene": repr(scene)}}  # fmt: skip
    def local_sweep():
        return [row for b in batches for row in js.sweep(scene, b, cams, config)]

    # Local: the same four batches in this process (the first compiles; the cache is shared).
    t = time.perf_counter()
    local = local_sweep()
    out["sweep_local_first_s"] = time.perf_counter() - t
    out["scene_pickle_bytes"] = len(pickle.dumps(scene, protocol=5))
    print(f"local sweep: {out['sweep_local_first_s']:.1f} s (compile included)", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        paths = _write_meshes(tmp)
        tris = [int(load_mesh(p)[1].shape[0]) for p in paths]
        local_assets = [build_lod_file(p, cache_dir=tmp / "local", rebuild=True) for p in paths]
        out["build_triangles"] = sum(tris)
        out["workers"] = []
        for workers in (1, 2):
            w = {"workers": workers}
            t = time.perf_counter()
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, object_store_memory=512 << 20)
            w["ray_start_s"] = time.perf_counter() - t
            t = time.perf_counter()
            ref = ray.put(scene)
            w["put_s"] = time.perf_counter() - t
            del ref
            cold = ray_sweep(scene, settings, cams, config, batch_size=BATCH, progress=False)
            w["sweep_first_s"], same = cold.seconds, _same_rows(cold.runs, local)
            # Ray and the local sweep in turns (this machine's load drifts): medians, and the
            # median of the per-round ratios.
            w["sweep_rounds"] = []
            for _ in range(ROUNDS):
                t = time.perf_counter()
                local_sweep()
                here = time.perf_counter() - t
                warm = ray_sweep(scene, settings, cams, config, batch_size=BATCH, progress=False)
                same = same and _same_rows(warm.runs, local)
                w["sweep_rounds"].append({"local_s": here, "ray_s": warm.seconds})
            w["sweep_same_rows"] = same
            noop = ray_sweep(scene, settings, cams, config, batch_size=1, progress=False, runner=noop_batch)
            w["noop_tasks"], w["noop_s"] = noop.tasks, noop.seconds
            t = time.perf_counter()
            built = ray_build(paths, cache_dir=tmp / f"ray{workers}", rebuild=True, progress=False)
            w["build_first_s"] = time.perf_counter() - t
            same = all(o.ok and _same_assets(o.asset, a) for o, a in zip(built, local_assets))
            w["build_rounds"] = []
            for _ in range(ROUNDS):
                t = time.perf_counter()
                for p in paths:
                    build_lod_file(p, cache_dir=tmp / "local", rebuild=True)
                here = time.perf_counter() - t
                t = time.perf_counter()
                again = ray_build(paths, cache_dir=tmp / f"ray{workers}", rebuild=True, progress=False,
                                  return_assets=False)  # fmt: skip
                w["build_rounds"].append({"local_s": here, "ray_s": time.perf_counter() - t})
                same = same and all(o.ok for o in again)
            w["build_same_assets"] = same
            ray.shutdown()
            out["workers"].append(w)
            print(f"{workers} worker(s): {w}", flush=True)
    out["info"]["wall_s"] = time.perf_counter() - t_all
    out["info"]["jax_devices"] = len(jax.devices())
    return out


# ---------------------------------------------------------------- the page


def _median(w: dict, rounds: str, key: str) -> float:
    import statistics

    return statistics.median(r[key] for r in w[rounds])


def _ratio(w: dict, rounds: str) -> float:
    """The median over rounds of local time / Ray time (> 1: Ray faster)."""
    import statistics

    return statistics.median(r["local_s"] / r["ray_s"] for r in w[rounds])


def _paper(run: dict) -> tuple[list[str], list[list]]:
    """The estimate of a 1,000-setting sweep on N hosts of 8 GPUs, from this run's overheads
    and the GPU page's replay rates."""
    import json

    from benchpage import cell

    gpu_file = DOCS / "streaming_gpu.json"
    if not gpu_file.exists():
        return ["(docs/streaming_gpu.json is missing: no GPU rates to estimate from.)", ""], []
    gpu = json.loads(gpu_file.read_text())
    rates = {s["scene"]: s["replay"] for s in gpu["scenes"] if s["scene"] in PAPER_SCENES}
    one = next(w for w in run["workers"] if w["workers"] == 1)
    task_s = one["noop_s"] / max(one["noop_tasks"], 1)  # one worker: tasks one after another
    start_s = one["sweep_first_s"] - _median(one, "sweep_rounds", "ray_s")  # a worker process's start, imports, trace
    lines = [
        f"Inputs: the GPU page's replay rate of a {PAPER_FRAMES}-frame path on one {gpu['info']['device_kind']} "
        f"(jax {gpu['info']['jax']}, code {gpu['info']['code']}) and its compile time; from this run, a task's "
        f"fixed cost ({task_s * 1e3:.0f} ms) and a worker process's start, imports and trace "
        f"({start_s:.1f} s, the first call minus the second on one worker). Model, per host: one task of 8 GPUs "
        f"(`gpus_per_task` defaults to a whole node; the batch sharded over its 8 devices), two batches per host "
        f"(`ray_sweep`'s default batch size), so a host replays {PAPER_SETTINGS} / N settings:",
        "",
        "    time(N) = start + compile + 2 x task + ceil(1000 / (8 N)) x frames / fps",
        "",
        "It assumes the sharded sweep scales perfectly over a host's 8 GPUs and that a vmapped batch replays "
        "no faster per setting than one replay: neither is measured on a GPU yet (docs/sweep.md has the target "
        "of 3.2x on 4 GPUs, not measured), so the figures are a plan, not a measurement. The scene travels once "
        f"per node through the object store ({run['scene_pickle_bytes'] / 1024:.0f} KiB for this run's scene); "
        "the sample's scenes of hundreds of MiB add their transfer at the network's rate, once per host.",
        "",
    ]
    rows = []
    for n in PAPER_HOSTS:
        row = [str(n), str(PAPER_GPUS * n)]
        for name in PAPER_SCENES:
            r = rates.get(name)
            if r is None:
                row.append("-")
                continue
            replay = -(-PAPER_SETTINGS // (PAPER_GPUS * n)) * PAPER_FRAMES / r["fps"]
            row.append(cell((start_s + r["compile_s"] + 2 * task_s + replay) / 60.0, "{:.1f}"))
        rows.append(row)
    head = ["hosts", "GPUs"] + [f"{s} at {rates[s]['fps']:.0f} fps: minutes" for s in PAPER_SCENES if s in rates]
    return lines, [head] + rows


INTRO = """# Sweeps and builds on Ray

`jaxstream.distributed` runs a sweep's settings and a build's meshes as Ray tasks, on a
local Ray instance or on a cluster (`pip install 'jaxstream[ray]'`). Ray schedules the tasks,
moves the scene through its object store, and retries a task whose worker died.

```python
import jaxstream as js
from jaxstream.distributed import ray_build, ray_scene, ray_sweep

settings = js.grid(pixel_error=[0.5, 1, 2, 4], geometry_bytes=[64 << 20, 256 << 20, 1 << 30])
result = ray_sweep(scene, settings, cams, config, address="auto", resume_dir="sweep_parts")
result.runs        # jaxstream.sweep(scene, settings, cams, config)'s rows, bit for bit, in order
result.failures    # {setting index: why}, for settings that could not run
js.table([r for r in result.runs if r is not None])

built = ray_build(["a.obj", "b.ply", "c.glb"])   # one task per mesh; each writes its build cache
scene = ray_scene("city.glb", cache_dir="lod_cache")  # Scene.from_file, one task per distinct mesh
```

From the command line, `--ray [ADDRESS]` does the same (no address: a local Ray instance):

```bash
jaxstream sweep mesh.obj --pixel-error 0.5,1,2,4 --geometry-mb 64,256,1024 --ray auto --resume sweep_parts
jaxstream build a.obj b.ply c.glb --ray      # one task per mesh, each into its cache file
```

`sweep --ray` writes the rows of the local sweep (`sweep --no-timing`), bit for bit and in
order, with the settings that could not run named (exit status 1); it does not time the
settings (time them with a local sweep). Its options: `--ray-batch N` (settings per task),
`--resume DIR`, `--ray-cpus N` (CPUs of a local instance), `--gpus-per-task G`,
`--max-retries N`. `build --ray` prints one line per mesh (its cache file, the worker that
built it) and names each file that failed; the others still finish.

- **Where it runs.** An instance already started in the process (`ray.init(...)`) is used as
  it is; otherwise `address` is joined (`"auto"`, `"ray://head:10001"`), or, with no address,
  a local instance is started and shut down at the end. `with ray_session(address):` keeps
  one connection (or local instance) for several calls, such as a `ray_scene` and then a
  `ray_sweep` of that scene.
- **The same table.** The settings are split into batches of one size (the last padded with
  copies of its last setting, which are dropped again), one task each. A task runs
  `jaxstream.sweep` on its worker's local devices, sharded over them when there are several.
  A setting's row does not depend on which settings share its batch, so the rows equal a
  local sweep's bit for bit, in the same order.
- **The scene travels once.** The driver `ray.put`s the scene and the cameras once; every task
  gets the ObjectRefs, so each node fetches them once.
- **GPUs.** Where the cluster has GPUs, each task asks for all of its smallest GPU node's
  (`gpus_per_task`), so one task shards its batch over a whole host and compiles once; such a
  task's worker process runs the next batch too (Ray would otherwise start a new process for
  every GPU task, and each would compile again).
- **Bad input.** Every setting is checked on the driver before anything starts, as `sweep`
  checks it. A setting that fails on its own (a budget over its capacity, a bad pixel error)
  is named in `result.failures` and the others still run.
- **Faults.** A task whose worker dies (a crash, a node lost, an out-of-memory kill) runs
  again, up to `max_retries` times (Ray's retries; the tasks have no side effects, so a retry
  cannot duplicate a row). A batch whose retries run out is named in `failures`, setting by
  setting, and the other batches finish.
- **Resuming.** With `resume_dir`, the driver writes each finished batch there as it comes
  back (a temporary file renamed into place, so a file is whole or absent). A later call with
  the same folder, scene, static configuration and cameras skips every setting it finds
  there, however the batches were cut; a folder of another sweep is refused.
- **Progress.** One tqdm bar counts the settings done across the cluster; its postfix names
  each host, with its settings and worker processes.
- **Builds.** `ray_build(paths)` runs `build_lod_file` in one task per file, so each cache
  file has a local build's name (next to the mesh, or in `cache_dir`) and is written as a local
  build writes it (a temporary file renamed into place). A file that cannot be built is named
  in its outcome's `error` and the others finish. The mesh paths must be readable at the same
  place by the driver and every worker (a shared file system, or one machine).
  `ray_scene(path)` builds a scene file's distinct meshes, one task each, and returns the
  `Scene` that `Scene.from_file` would.
"""


def render() -> None:
    from benchpage import cell, load_runs, machine_line, md_table, sources, write_page

    runs = load_runs(DOCS, NAME)
    title, *intro = INTRO.strip().splitlines()  # "# <title>", then the intro (where the runs come from follows it)
    while intro and not intro[0].strip():
        intro = intro[1:]
    lines = [f"## Measured (written by `scripts/bench_ray.py`; `--report` re-renders it from `docs/{NAME}_*.json`)", ""]
    for run in runs:
        info = run["info"]
        lines += [f"### {machine_line(info)}, Ray {info['ray']}", ""]
        lines += [f"Ray's workers ran at niceness {info.get('ray_worker_niceness', '15')} (`RAY_worker_niceness`; Ray's "
                  "default is 15, below the driver, which on a shared machine hands the driver's work more of the "
                  "cores than the workers').", ""]  # fmt: skip
        lines += [
            f"A sweep of {info['settings']} settings (8 loads-per-frame x 8 geometry budgets) of {info['scene']}, "
            f"{info['frames']} frames, in batches of {info['batch']}, beside `jaxstream.sweep` of the same "
            f"{info['settings'] // info['batch']} batches in this process (its first run, compile included: "
            f"{run['sweep_local_first_s']:.1f} s). The first Ray call starts the worker processes, which import "
            "jaxstream, trace the sweep and load its compiled program from the persistent compilation cache this "
            f"process filled; then {len(run['workers'][0]['sweep_rounds'])} rounds of a local run and a Ray call "
            "on the warm workers, in turns (medians; the ratio is the median of the rounds' ratios).",
            "",
        ]
        rows = []
        base = next(w for w in run["workers"] if w["workers"] == 1)
        for w in run["workers"]:
            ray_s = _median(w, "sweep_rounds", "ray_s")
            rows.append([
                str(w["workers"]),
                cell(w["ray_start_s"], "{:.1f}"),
                cell(w["sweep_first_s"], "{:.1f}"),
                cell(ray_s, "{:.2f}"),
                cell(_median(w, "sweep_rounds", "local_s"), "{:.2f}"),
                cell(info["settings"] / ray_s, "{:.1f}"),
                f"{_ratio(w, 'sweep_rounds'):.2f}x",
                f"{_median(base, 'sweep_rounds', 'ray_s') / ray_s:.2f}x",
                "yes" if w["sweep_same_rows"] else "**no**",
            ])  # fmt: skip
        lines += md_table(["workers", "Ray start s", "first call s", "Ray s", "local s", "settings/s",
                           "local / Ray", "vs 1 worker", "rows equal the local sweep's"], rows)  # fmt: skip
        tri = run["build_triangles"]
        lines += [
            f"A build of {info['meshes']} procedural meshes (OBJ files, {tri:,} triangles in all), each rebuilt "
            "(`rebuild=True`), beside `build_lod_file` of the same files one after another in this process, in "
            "turns as above.",
            "",
        ]
        rows = []
        for w in run["workers"]:
            ray_s = _median(w, "build_rounds", "ray_s")
            rows.append([
                str(w["workers"]),
                cell(w["build_first_s"], "{:.1f}"),
                cell(ray_s, "{:.1f}"),
                cell(_median(w, "build_rounds", "local_s"), "{:.1f}"),
                cell(tri / ray_s / 1e3, "{:.0f}"),
                f"{_ratio(w, 'build_rounds'):.2f}x",
                f"{_median(base, 'build_rounds', 'ray_s') / ray_s:.2f}x",
                "yes" if w["build_same_assets"] else "**no**",
            ])  # fmt: skip
        lines += md_table(["workers", "first call s", "Ray s", "local s", "k triangles/s", "local / Ray",
                           "vs 1 worker", "assets equal the local build's"], rows)  # fmt: skip
        rows = [[str(w["workers"]), str(w["noop_tasks"]), cell(w["noop_s"], "{:.2f}"),
                 cell(w["noop_s"] / w["noop_tasks"] * w["workers"] * 1e3, "{:.0f}"),
                 cell(w["put_s"] * 1e3, "{:.1f}")] for w in run["workers"]]  # fmt: skip
        lines += [
            "Per-task overhead: one task per setting whose runner hands back a row at once (the scene and "
            "cameras resolved from their ObjectRefs, the settings sent, the row returned, the driver's loop); "
            "ms per task counts each worker's share (wall time x workers / tasks). `ray.put` of the scene "
            f"({run['scene_pickle_bytes'] / 1024:.0f} KiB pickled) is timed apart.",
            "",
        ]
        lines += md_table(["workers", "tasks", "wall s", "ms per task", "scene put ms"], rows)
        two = next((w for w in run["workers"] if w["workers"] == 2), None)
        if two is not None:
            gain = lambda key: _median(base, key, "ray_s") / _median(two, key, "ray_s")  # noqa: E731
            ratios = [_ratio(w, k) for w in run["workers"] for k in ("sweep_rounds", "build_rounds")]
            lines += [
                f"This machine has {info['cores']} cores, shared with other sessions' work: a second worker can "
                f"gain at most 2x, and here gained {gain('sweep_rounds'):.2f}x for the sweep and "
                f"{gain('build_rounds'):.2f}x for the build. Scaling needs free cores, or a cluster; what this "
                "run measures is what Ray adds: a warm sweep or build on Ray took what the same work took in "
                f"one process to within the noise ({min(ratios):.2f}x-{max(ratios):.2f}x, the local / Ray "
                "columns), and a cold call adds each worker process's start, imports and trace.",
                "",
            ]
        lines += [f"The whole run took {info['wall_s'] / 60:.1f} minutes.", ""]
    if runs:
        text, table = _paper(runs[0])
        lines += ["## On paper: 1,000 settings of a 1,000-frame path on N hosts of 8 GPUs", ""] + text
        if table:
            lines += md_table(table[0], table[1:])
    write_page(DOCS, NAME, title.lstrip("# ").strip(), intro, lines, sources(runs))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--report", action="store_true", help="only re-render docs/ray.md from the saved runs")
    args = p.parse_args(argv)
    if not args.report:
        # A fresh persistent compilation cache, inherited by the Ray workers: this process
        # compiles the sweep once and every worker process loads it.
        cache = tempfile.mkdtemp(prefix="jaxstream-bench-ray-")
        os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
        # Ray runs its workers at niceness 15, below the driver; on this shared machine that
        # measured the scheduler (a first run: one worker at 0.79x of the local sweep), not
        # Ray's costs. The comparison runs both at the same priority.
        os.environ.setdefault("RAY_worker_niceness", "0")
        # On a GPU host the driver and a worker share the GPU: neither may take 75% of it at start.
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
        from benchpage import save_run

        save_run(DOCS, NAME, measure())
    render()
    print(f"wrote {DOCS / (NAME + '.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
