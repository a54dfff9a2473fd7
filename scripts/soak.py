"""Soak: many frames of random scenes, budgets, effects and paths with every check on.

    python scripts/soak.py                       # 10,000 frames or more (resumes docs/soak.json)
    python scripts/soak.py --seconds 1800        # stop after about 30 minutes (resumable)
    python scripts/soak.py --fresh               # start over
    python scripts/soak.py --report              # only re-render docs/reliability.md

A resumed file must have the same configurations and frames per case (else the run starts
over); each run records its code (`git rev-parse`, '+' for a tree with changes), the machine
(`benchpage.machine()`) and the file every configuration (BASE's options and each one's
changes).

Each case draws (from its own seed, so a case is the same on every run) a placement of a
small scene (scales 1e-4..1e4, offsets to 1e6, mirrors, non-uniform axes), a camera path
(in and out, an orbit, or a random walk), budgets (loads, geometry, transfer, resident groups,
age threshold), a pixel error and one of the configurations of `EFFECTS` (task models,
asynchronous transfer, adaptive error at either time, culling, occlusion culling in one pass
and in two, the sample's memory rules and the ideal ones, each load and unload policy,
transients, ray tracing with each CLAS scheme and its variants). It
runs `replay(..., check=True)` over the path: every frame's invariants inside the scan, every
invariant of `check_invariants` on the last state, and no NaN or inf in any statistic; every
fourth case of each configuration also steps a `Streamer` with `check()` every frame and must equal the replay.

A violation is any broken invariant, non-finite statistic or replay/stepping difference
(list overflows are not: they are reported as data). Results go to docs/soak.json after every
case (so a stopped run resumes where it stopped); docs/reliability.md is rendered from it by
scripts/reliability_report.py.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import benchpage as bp  # noqa: E402
import jaxstream as js  # noqa: E402
from jaxstream.host.invariants import StreamingError  # noqa: E402
from jaxstream.lod import LodConfig, build_lod  # noqa: E402
from jaxstream.lod import procedural as P  # noqa: E402
from jaxstream.process import bound_mappings  # noqa: E402
from jaxstream.runtime import RuntimeConfig  # noqa: E402
from jaxstream.runtime.streaming import StreamingConfig  # noqa: E402

OUT = ROOT / "docs" / "soak.json"
FRAMES_PER_CASE = 160  # a case is compile-bound (20-100 s on 2 cores): longer cases reach 10,000 frames in fewer compiles
INSTANCES = 3
RT = RuntimeConfig(max_traversal_items=1 << 11, max_render_clusters=1 << 11)
BASE = StreamingConfig(max_groups=512, max_clusters=1 << 13, runtime=RT, age_threshold=3, latency_frames=2)
# 512 KiB sectors; a buffer of 2 MiB growing by 1 MiB up to 8 MiB (CLAS pressure on these scenes)
RT_CLAS = dict(ray_tracing=True, clas_sector_shift=7, clas_initial_bytes=4 << 19, clas_grow_bytes=2 << 19,
               clas_max_bytes=16 << 19)  # fmt: skip
PORT = (96, 48)  # the occlusion cases' viewport (their cameras' too): a depth image of 4,608 pixels
# The static configurations (each compiles once per process): between them every option the
# suite knows, each changed from BASE (the sample's rules: task slots, storage blocks, cluster
# id ranges, first-come loads, unloads by age).
EFFECTS = {
    "default": {},
    "queue, async, latency 3": dict(task_model="queue", async_transfer=True, latency_frames=3),
    "slots, async": dict(async_transfer=True),
    "adaptive error": dict(adaptive_error=True),
    "adaptive error after the host, queue": dict(adaptive_error=True, adaptive_timing="after_host", task_model="queue"),
    "culling": dict(culling=True),
    "occlusion": dict(culling=True, occlusion=True, occlusion_viewport=PORT, occlusion_triangles=4096),
    "occlusion, two passes, load order error": dict(culling=True, occlusion=True, two_pass=True, occlusion_viewport=PORT,
                                                    occlusion_triangles=4096, load_order="error"),
    "exact sums, bfs order": dict(storage_model="sum", cluster_ids="count", request_order="bfs"),
    "blocks, counted cluster ids": dict(cluster_ids="count"),
    "exact sum, cluster id ranges": dict(storage_model="sum"),
    "load order error": dict(load_order="error"),
    "load order coarse_to_fine": dict(load_order="coarse_to_fine"),
    "load order prefetch, culling": dict(load_order="prefetch", culling=True),
    "unload order oldest": dict(unload_order="oldest"),
    "unload order finest": dict(unload_order="finest"),
    "transients": dict(transients=True),
    "persistent terminal groups": dict(persistent="terminal"),
    "ray tracing (allocator)": dict(RT_CLAS),
    "ray tracing (allocator, full scan, growth on demand)": dict(RT_CLAS, clas_gaps="full", clas_growth="on_demand"),
    "ray tracing (allocator, allocated load), adaptive": dict(RT_CLAS, clas_load="allocated", adaptive_error=True),
    "ray tracing (allocator), culling": dict(RT_CLAS, culling=True),
    "ray tracing (compaction)": dict(RT_CLAS, clas_scheme="compaction"),
    "ray tracing (compaction, thread order), queue, async": dict(RT_CLAS, clas_scheme="compaction",
                                                                 compaction_order="thread", task_model="queue",
                                                                 async_transfer=True),
    "ray tracing (compaction, address order), growth on demand": dict(RT_CLAS, clas_scheme="compaction",
                                                                      compaction_order="address", clas_growth="on_demand"),
}  # fmt: skip


def configurations() -> dict:
    """What a record names: BASE's every option (JSON values, others as their repr) and each
    configuration's changes."""
    plain = (bool, int, float, str, type(None))
    base = {k: v if isinstance(v, plain) else repr(v) for k, v in BASE.options().items()}
    # as a record reads back (a viewport's tuple as a list), so that a saved record compares equal
    return json.loads(json.dumps(dict(base=base, configurations=EFFECTS)))


_ASSETS = {}


def asset():
    if "a" not in _ASSETS:
        v, f = P.demo_mesh(2000)
        _ASSETS["a"] = build_lod(v, f, LodConfig(cluster_triangles=16, group_clusters=8))
    return _ASSETS["a"]


def draw_case(index: int, frames: int) -> dict:
    """The case `index` (its own seed): everything but the scene's shape is random."""
    rng = np.random.default_rng([20261215, index])
    names = list(EFFECTS)
    scale = float(10.0 ** rng.uniform(-4, 4))
    offset = (rng.uniform(-1, 1, 3) * 10.0 ** rng.uniform(0, 6)).tolist()
    axes = (10.0 ** rng.uniform(-0.5, 0.5, 3) * rng.choice([-1.0, 1.0], 3)).tolist()
    angle = float(rng.uniform(0, 2 * math.pi))
    return dict(
        index=index,
        effects=names[index % len(names)],
        scale=scale,
        offset=offset,
        axes=axes,
        angle=angle,
        path=str(rng.choice(["in_out", "orbit", "walk"])),
        path_seed=int(rng.integers(1 << 30)),
        frames=frames,
        pixel_error=float(rng.choice([1e-4, 0.5, 1.0, 2.0, 8.0])),
        budgets=dict(
            loads_per_frame=int(rng.integers(0, 129)),
            unloads_per_frame=int(rng.integers(0, 1025)),
            transfer_bytes_per_frame=int(rng.choice([1 << 10, 1 << 14, 1 << 18, 32 << 20])),
            geometry_bytes=int(rng.choice([1 << 12, 1 << 15, 1 << 18, 2 << 30])),
            age_threshold=int(rng.choice([0, 1, 3, 16, 65534, 65535])),
            max_resident_groups=None if rng.random() < 0.5 else int(rng.integers(3, 200)),
            transfer_bandwidth=int(rng.choice([1 << 12, 1 << 16, 64 << 20])),
        ),
        stepped=(index // len(names)) % 4 == 0,  # each configuration's every fourth case
    )


def build(case: dict):
    c, s = math.cos(case["angle"]), math.sin(case["angle"])
    linear = case["scale"] * np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]) @ np.diag(case["axes"])
    size = case["scale"] * max(abs(a) for a in case["axes"])
    t = np.zeros((INSTANCES, 3, 4))
    for i in range(INSTANCES):
        t[i, :, :3] = linear
        t[i, :, 3] = np.asarray(case["offset"]) + [3.0 * size * (i - 1), 0.0, 0.0]
    scene = js.Scene([asset()] * INSTANCES, np.arange(INSTANCES, dtype=np.int32), t.astype(np.float32))
    center = np.asarray(case["offset"], np.float64)
    rng = np.random.default_rng(case["path_seed"])
    n = case["frames"]
    eyes = []
    for f in range(n):
        a = 2.0 * math.pi * f / n
        if case["path"] == "in_out":
            d = size * 1.5 * (300.0 / 1.5) ** (0.5 - 0.5 * math.cos(4.0 * math.pi * f / n))
        elif case["path"] == "orbit":
            d = size * 4.0
        else:
            d = None
        if d is None:
            step = rng.normal(size=3) * size * 0.7
            eyes.append((eyes[-1] if eyes else center + [0.0, 0.0, 4.0 * size]) + step)
        else:
            eyes.append(center + [d * math.cos(a), 0.3 * d, d * math.sin(a)])
    config = BASE.replace(**EFFECTS[case["effects"]])
    port = dict(zip(("width", "height"), config.occlusion_viewport)) if config.occlusion else {}
    cams = []
    for e in eyes:
        if np.linalg.norm(e - center) < 1e-3 * size:
            e = e + [size, 0.0, 0.0]
        cams.append(js.Camera(eye=tuple(e), target=tuple(center), near=0.01 * size, **port))
    return scene, cams, config


def run_case(case: dict) -> list[str]:
    """Run one case; the violations found (empty: none)."""
    scene, cams, config = build(case)
    budgets = config.budgets(**case["budgets"])
    problems = []
    try:
        hist = js.replay(scene, config, cams, pixel_error=case["pixel_error"], budgets=budgets, check=True)
    except StreamingError as e:
        return [f"replay: {e}"]
    bad = [k for k, v in hist.items() if not np.all(np.isfinite(np.asarray(v, np.float64)))]
    if bad:
        problems.append(f"non-finite stats: {bad}")
    if case["stepped"]:
        st = js.Streamer(scene, config, budgets)
        k = st.static.prefetch_frames  # load_order "prefetch": the camera k frames ahead, as the replay
        try:
            for f, cam in enumerate(cams):
                try:
                    st.step(cam, case["pixel_error"], cams[min(f + k, len(cams) - 1)] if k else None)
                except StreamingError as e:
                    if "the device reported" not in str(e):  # overflow read back: data, go on
                        raise
                st.check()
        except StreamingError as e:
            problems.append(f"stepping: {e}")
        else:
            h = st.history
            diff = [k for k in hist if not np.array_equal(hist[k], h[k])]
            if diff:
                problems.append(f"replay != stepping: {diff}")
    return problems


def soak(target_frames: int, seconds: float, out: Path | None, fresh: bool = False,
         frames_per_case: int = FRAMES_PER_CASE, effects: list | None = None, log=print) -> dict:  # fmt: skip
    """Run cases until `target_frames` frames (in total, a resumed file's included) or
    `seconds` of this run; write `out` after every case. Returns the record."""
    record = None
    configs = configurations()
    if out is not None and out.exists() and not fresh:
        record = json.loads(out.read_text())
        if record.get("frames_per_case") != frames_per_case or {k: record.get(k) for k in configs} != configs:
            log(f"{out}: other frames per case or configurations; starting over")
            record = None
    if record is None:
        record = dict(frames=0, stepped_frames=0, cases=0, violations=[], seconds=0.0, runs=[],
                      frames_per_case=frames_per_case, by_effects={}, next_case=0, **configs)  # fmt: skip
    run = dict(**bp.run_record(), started=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), frames=0,
               seconds=0.0)  # fmt: skip
    record["runs"].append(run)
    t0 = time.perf_counter()
    index = record["next_case"]
    while record["frames"] < target_frames and time.perf_counter() - t0 < seconds:
        case = draw_case(index, frames_per_case)
        index += 1
        if effects is not None and case["effects"] not in effects:
            record["next_case"] = index
            continue
        c0 = time.perf_counter()
        problems = run_case(case)
        bound_mappings()  # every case compiles programs of its own shapes: drop them before they pile up
        record["frames"] += case["frames"]
        record["stepped_frames"] += case["frames"] if case["stepped"] else 0
        record["cases"] += 1
        e = record["by_effects"].setdefault(case["effects"], dict(cases=0, frames=0, violations=0))
        e["cases"] += 1
        e["frames"] += case["frames"]
        e["violations"] += bool(problems)
        for p in problems:
            record["violations"].append(dict(case=case, problem=p))
        record["next_case"] = index
        run["frames"] += case["frames"]
        run["seconds"] = round(time.perf_counter() - t0, 1)
        record["seconds"] = round(sum(r["seconds"] for r in record["runs"]), 1)
        if out is not None:
            out.write_text(json.dumps(record, indent=1) + "\n")
        log(f"case {case['index']:5d} {case['effects']:<26} {case['path']:<7} scale {case['scale']:9.3g} "
            f"{time.perf_counter() - c0:6.2f} s  frames {record['frames']:6d}  "
            f"{'VIOLATION: ' + problems[0][:200] if problems else 'ok'}")  # fmt: skip
    return record


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=10_000, help="total frames to reach (default 10000)")
    p.add_argument("--seconds", type=float, default=float("inf"), help="stop this run after about this long")
    p.add_argument("--fresh", action="store_true", help="ignore the results so far")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--frames-per-case", type=int, default=FRAMES_PER_CASE, help=f"default {FRAMES_PER_CASE}")
    p.add_argument("--report", action="store_true", help="only render docs/reliability.md")
    args = p.parse_args(argv)
    if not args.report:
        soak(args.frames, args.seconds, args.out, fresh=args.fresh, frames_per_case=args.frames_per_case)
    import reliability_report

    reliability_report.main([])
    return 0


if __name__ == "__main__":
    sys.exit(main())
