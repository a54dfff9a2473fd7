"""Benchmark ray tracing's CLAS memory: the allocator and compaction side by side.

    python scripts/bench_clas.py            # measure on the default JAX backend
    python scripts/bench_clas.py --report   # only re-render docs/clas.md from the JSON files
    python scripts/bench_clas.py --quick    # a short smoke run

Each run writes docs/clas_<backend>.json; docs/clas.md is rendered from every such file
present (CPU and GPU runs side by side). The 100k asset comes from .bench_cache/ as in the
streaming benchmark (carry it to a GPU machine).

In one run, per scene, over the same camera path (a flythrough that loads and unloads a lot):

- four compiled replays (`Setup.compile_replay`, one `lax.scan`, lowered and compiled apart, then the
  compiled call timed, median of `--repeat` runs): raster only, ray tracing with the
  persistent allocator (per-sector gap summaries, and again with the full scan), ray tracing
  with compaction; default `StreamingConfig()` otherwise;
- what each scheme did: bytes moved per frame (compaction's packing; both schemes also copy
  every new CLAS once from scratch, reported as built bytes), waste (allocated minus actual)
  against used bytes, peak CLAS memory, growth, maximum-size pieces left, failures;
- the allocator with `clas_gaps="full"` beside the default "sectors" (same results, the cost
  of the scan of every sector);
- the raster replay of the code before the CLAS work (`--baseline-ref`, a git worktree run in
  a subprocess on the same scene and path), for "raster costs the same with or without it".
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if "--child-raster" not in sys.argv:  # the baseline child imports the old package from PYTHONPATH
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import jax  # noqa: E402

import bench_scenes as S  # noqa: E402
import benchpage as bp  # noqa: E402
from bench_streaming import compile_replay  # noqa: E402
from jaxstream.runtime import RuntimeConfig  # noqa: E402
from jaxstream.runtime.streaming import StreamingConfig, scene_tables  # noqa: E402

WASTE_TARGET = 0.10
RT_COST_TARGET = 1.5
ALLOCATOR_COST_TARGET = 1.25  # the allocator with its per-sector summaries (issue 14)
VARIANTS = {
    "raster": dict(),
    "allocator": dict(ray_tracing=True, clas_scheme="allocator"),  # clas_gaps="sectors", the default
    "allocator (full scan)": dict(ray_tracing=True, clas_scheme="allocator", clas_gaps="full"),
    "compaction": dict(ray_tracing=True, clas_scheme="compaction"),
}
RT_VARIANTS = tuple(v for v in VARIANTS if v != "raster")


def scenes(big, quick) -> list[S.BenchScene]:
    return S.get_all("b" if quick else "bc", big)


def summarize(stats: dict, n: int) -> dict:
    s = {
        "loads_served": int(stats["loads_served"].sum()),
        "unloads_served": int(stats["unloads_served"].sum()),
        "rendered_clusters_sum": int(stats["rendered_clusters"].sum()),
    }
    if "clas_used_bytes" not in stats:
        return s
    used = stats["clas_used_bytes"].astype(np.float64)
    wasted = stats["clas_wasted_bytes"].astype(np.float64)
    moved = stats["clas_moved_bytes"].astype(np.float64)
    built = stats["clas_built_bytes"].astype(np.float64)
    peak = int(np.argmax(stats["clas_allocated_bytes"]))
    s.update(
        used_peak=int(used.max()),
        allocated_peak=int(stats["clas_allocated_bytes"].max()),
        reserved_peak=int(stats["clas_reserved_bytes"].max()),
        reserved_start=int(stats["clas_reserved_bytes"][0]),
        waste_at_peak=float(wasted[peak] / max(used[peak], 1)),
        # the worst frame among those using at least a tenth of the peak (the first frames hold
        # only the small persistent CLAS, where the 32-unit minimum dominates)
        waste_max_ratio=float(np.max((wasted / np.maximum(used, 1))[used >= 0.1 * used.max()])),
        waste_mean_ratio=float(np.mean(wasted / np.maximum(used, 1))),
        moved_total=int(moved.sum()),
        moved_mean=float(moved.mean()),
        moved_max=int(moved.max()),
        moved_frames=int((moved > 0).sum()),
        moved_mean_when_moving=float(moved[moved > 0].mean()) if (moved > 0).any() else 0.0,
        built_total=int(built.sum()),
        built_max=int(built.max()),
        grow_events=int(stats["clas_grow_events"].sum()),
        max_sized_left_min=int(stats["clas_max_sized_left"].min()),
        load_fail_clas=int(stats["load_fail_clas"].sum()),
        alloc_failures=int(stats["clas_alloc_failures"].sum()),
        frames=n,
    )
    return s


def size_model(scene, config) -> dict:
    t = scene_tables(scene, to_device=False, config=config).clas
    per_cluster = t.cluster_blocks.astype(np.float64) * 128
    worst = t.worst_cluster_blocks * 128
    tri = np.concatenate([a.cluster_triangle_count for a in scene.assets]).astype(np.float64)
    return {
        "worst_cluster_bytes": int(worst),
        "mean_cluster_bytes": float(per_cluster.mean()),
        "worst_over_actual_mean": float(np.mean(worst / per_cluster)),
        "bytes_per_triangle": float(per_cluster.sum() / tri.sum()),
        "max_allocation_units": int(config.static(scene_tables(scene, to_device=False, config=config)).clas.max_allocation),
    }


def baseline(ref: str, scene_name: str, frames: int, repeat: int) -> dict | None:
    """The raster replay of the code at `ref`, in a subprocess on a git worktree."""
    if not ref:
        return None
    tmp = Path(tempfile.mkdtemp(prefix="jaxstream_base_"))
    wt = tmp / "wt"
    r = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(wt), ref], capture_output=True, text=True)
    if r.returncode:
        print("baseline: git worktree failed:", r.stderr.strip(), flush=True)
        return None
    try:
        env = dict(os.environ, PYTHONPATH=str(wt))
        cmd = [sys.executable, str(ROOT / "scripts" / "bench_clas.py"), "--child-raster", scene_name,
               "--frames", str(frames), "--repeat", str(repeat)]  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(wt))
        line = [x for x in out.stdout.splitlines() if x.startswith("CHILD ")]
        if not line:
            print("baseline child failed:", out.stderr[-2000:], flush=True)
            return None
        res = json.loads(line[-1][6:])
        res["ref"] = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", ref], capture_output=True, text=True).stdout.strip()
        return res
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(wt)], capture_output=True)


def child_raster(args) -> None:
    """Run by `baseline` with PYTHONPATH at the old checkout: its raster replay, timed. The old
    tree predates `jaxstream.host.setup`, so this drives its private replay as that tree had it."""
    from jaxstream.host import streamer as St
    from jaxstream.runtime import scene_arrays, scene_shape

    b = next(b for b in scenes(S.demo(build=False), quick=False) if b.name == args.child_raster)
    scene, cams = b.scene, b.path.cameras(args.frames)
    cfg = StreamingConfig(runtime=RuntimeConfig())
    static = cfg.static(scene_tables(scene, to_device=False))
    arrays, tables, shape = scene_arrays(scene), scene_tables(scene), scene_shape(scene)
    carry = St.initial_carry(arrays, tables, static)
    inputs = St.frame_inputs(cams)
    budgets = cfg.budgets()
    t = time.perf_counter()
    fn = St._replay.lower(arrays, tables, carry, inputs, budgets, static, shape).compile()
    compile_s = time.perf_counter() - t
    runs = []
    for _ in range(args.repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn(arrays, tables, carry, inputs, budgets))
        runs.append(time.perf_counter() - t)
    print("CHILD " + json.dumps({"compile_s": compile_s, "run_s": float(np.median(runs)), "runs": runs}), flush=True)


def clas_state_bytes(scene, cfg) -> dict:
    """Bytes of the allocator's CLAS state: the bitmap and the per-sector summary."""
    from jaxstream.host import setup

    c = setup(scene, cfg).state.state.clas
    leaves = {k: getattr(c, k) for k in ("bitmap", "gap_offset", "gap_size", "gap_counts", "gap_block_counts", "gap_dirty", "gap_runs")}
    return {k: int(v.size * v.dtype.itemsize) for k, v in leaves.items() if v is not None}


def clas_rules() -> dict:
    """The CLAS rules the default StreamingConfig runs (recorded with each run)."""
    c = StreamingConfig()
    return {"growth": c.clas_growth, "compaction_order": c.compaction_order, "max_bytes": c.clas_max_bytes,
            "grow_bytes": c.clas_grow_bytes, "initial_bytes": c.clas_initial_bytes}  # fmt: skip


def run(args) -> dict:
    info = bp.machine()
    info.update(frames=args.frames, repeat=args.repeat, clas_rules=clas_rules(), load_avg_start=os.getloadavg()[0])
    print(info, flush=True)
    rows = []
    for b in scenes(S.demo(), args.quick):
        name, scene, cams = b.name, b.scene, b.path.cameras(args.frames)
        row = {"scene": name, "instances": scene.num_instances, "variants": {}}
        runs = {}
        for v, kw in VARIANTS.items():
            cfg = StreamingConfig(runtime=RuntimeConfig(), **kw)
            runs[v], c = compile_replay(scene, cams, cfg)
            row["variants"][v] = {"compile_s": c, "runs": []}
            if v == "allocator":
                row["size_model"] = size_model(scene, cfg)
                row["state_bytes"] = clas_state_bytes(scene, cfg)
        # alternate the variants (noisy machine): each round times every variant once
        for _ in range(args.repeat):
            for v in VARIANTS:
                t, stats = runs[v]()
                row["variants"][v]["runs"].append(t)
                row["variants"][v].setdefault("stats", stats)
        base = row["variants"]["raster"]["stats"]
        a, f = row["variants"]["allocator"]["stats"], row["variants"]["allocator (full scan)"]["stats"]
        row["sectors_equal_full"] = bool(set(a) == set(f) and all(np.array_equal(a[k], f[k]) for k in a))
        for v, d in row["variants"].items():
            d["run_s"] = float(np.median(d["runs"]))
            d["fps"] = args.frames / d["run_s"]
            st = d.pop("stats")
            d["summary"] = summarize(st, args.frames)
            d["same_render_as_raster"] = bool(
                np.array_equal(st["rendered_clusters"], base["rendered_clusters"])
                and np.array_equal(st["loads_served"], base["loads_served"])
            )
            if v != "raster":
                d["moved_per_frame"] = st["clas_moved_bytes"].astype(np.int64).tolist()
                d["allocated_per_frame"] = st["clas_allocated_bytes"].astype(np.int64).tolist()
                d["used_per_frame"] = st["clas_used_bytes"].astype(np.int64).tolist()
            print(name, v, {k: x for k, x in d.items() if not k.endswith("_per_frame")}, flush=True)
        for v in RT_VARIANTS:
            row["variants"][v]["over_raster"] = float(
                np.median(np.array(row["variants"][v]["runs"]) / np.array(row["variants"]["raster"]["runs"]))
            )
        row["baseline"] = baseline(args.baseline_ref, name, args.frames, args.repeat) if not args.quick else None
        if row["baseline"]:
            row["baseline"]["raster_now_over_before"] = row["variants"]["raster"]["run_s"] / row["baseline"]["run_s"]
            print(name, "baseline", row["baseline"], flush=True)
        rows.append(row)
    info["load_avg_end"] = os.getloadavg()[0]
    return {"info": info, "scenes": rows}


# ----------------------------------------------------------------------------- the page


def _worst(d) -> float:
    """Worst waste / used over frames using at least a tenth of the peak."""
    if "used_per_frame" not in d:
        return d["summary"]["waste_max_ratio"]
    used = np.array(d["used_per_frame"], np.float64)
    wasted = np.array(d["allocated_per_frame"], np.float64) - used
    keep = used >= 0.1 * used.max()
    return float(np.max(wasted[keep] / used[keep]))


def _mb(x) -> str:
    return f"{x / 2**20:.1f} MiB"


_verdict = bp.verdict


def _rules_text(rules) -> str:
    if not rules:  # runs recorded before the rules were (the earlier defaults)
        return ("CLAS rules: the earlier ones (growth only when a load needs it, up to 1 GiB, for both schemes; "
                "compaction packing in address order, counting only the CLAS above a hole): not yet rerun on the "
                "sample's rules.")  # fmt: skip
    return (f"CLAS rules: growth {rules['growth']!r} ({rules['initial_bytes'] >> 20} MiB at the start, "
            f"{rules['grow_bytes'] >> 20} MiB steps, at most {rules['max_bytes'] >> 20} MiB), compaction order "
            f"{rules['compaction_order']!r}.")  # fmt: skip


def _load_text(m) -> str:
    if "load_avg_start" not in m:
        return ""
    shared = " (a shared, noisy machine: other work ran beside it)" if m["backend"] == "cpu" else ""
    return f" Load average (1 min) {m['load_avg_start']:.1f} at the start, {m['load_avg_end']:.1f} at the end{shared}."


def render(docs: Path):
    runs = bp.load_runs(docs, "clas")
    intro = [
        "Written by `scripts/bench_clas.py` (`--report` re-renders it from the `docs/clas_*.json` present). "
        "Scenes (b) and (c) of `scripts/bench_scenes.py` (the cached 100k-triangle demo asset), flown through with "
        "`CameraPath.flythrough` of their bounds, which loads and unloads a lot. Compiled replays per scene, "
        "default `StreamingConfig()` and budgets: raster only, ray tracing with the persistent "
        "allocator (its default `clas_gaps=\"sectors\"`: only the sectors changed since their last scan are rescanned), "
        "the allocator with `clas_gaps=\"full\"` (every sector scanned on every frame that loads or unloads, as the "
        "sample; the same placements bit for bit), ray tracing with compaction; alternated `repeat` times, medians "
        "(x raster: the median of the rounds' ratios). Runs recorded before the full-scan variant existed show three, "
        "and their allocator is the code of their day. "
        "CLAS sizes come from "
        "`ClasSizeModel` (docs/design.md explains it). Moved bytes: existing CLAS moved by compaction's "
        "packing; both schemes also copy each new CLAS once from its build scratch (built bytes). Each run below "
        "says which CLAS rules it ran (docs/streaming_model.md, last section). Targets: the allocator at most "
        f"{ALLOCATOR_COST_TARGET:g}x the raster replay's time, every other ray-traced variant at most {RT_COST_TARGET:g}x.",
    ]
    tgt = ["## Targets", "", "| target | machine | scene | measured | limit | verdict |", "|---|---|---|---|---|---|"]
    body = []
    for r in runs:
        m = r["info"]
        mname = f"{m['device_kind']} ({m['backend']}, code {m.get('code', 'unrecorded')})"
        body += [
            f"## {m['backend'].upper()}: {bp.machine_line(m)}",
            "",
            f"{m['frames']} frames per replay, {m['repeat']} alternated rounds. {_rules_text(m.get('clas_rules'))}"
            + _load_text(m),
            "",
            "| scene | variant | compile s | replay s | fps | x raster | loads | unloads | peak allocated | peak reserved "
            "| waste at peak | worst waste | moved total | moved / frame (mean, max) | frames moving | built total "
            "| growth | min max-size pieces left | CLAS load failures | alloc failures | same render |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
        ]
        for row in r["scenes"]:
            for v, d in row["variants"].items():
                s = d["summary"]
                cells = [row["scene"], v, f"{d['compile_s']:.1f}", f"{d['run_s']:.2f}", f"{d['fps']:.1f}",
                         "1.00x" if v == "raster" else f"{d['over_raster']:.2f}x", str(s["loads_served"]),
                         str(s["unloads_served"])]  # fmt: skip
                if v == "raster":
                    cells += [""] * 12
                else:
                    cells += [
                        _mb(s["allocated_peak"]), _mb(s["reserved_peak"]), f"{100 * s['waste_at_peak']:.1f}%",
                        f"{100 * _worst(d):.1f}%", _mb(s["moved_total"]),
                        f"{s['moved_mean'] / 2**10:.0f} KiB, {_mb(s['moved_max'])}", str(s["moved_frames"]),
                        _mb(s["built_total"]), str(s["grow_events"]), str(s["max_sized_left_min"]),
                        str(s["load_fail_clas"]), str(s["alloc_failures"]),
                    ]  # fmt: skip
                cells.append("yes" if d["same_render_as_raster"] else "**no**")
                body.append("| " + " | ".join(cells) + " |")
            body.append("")
            sm = row.get("size_model")
            if sm:
                body.append(
                    f"- {row['scene']}: size model: {sm['mean_cluster_bytes']:.0f} B per cluster CLAS on average, "
                    f"{sm['bytes_per_triangle']:.1f} B per triangle; the host's worst case {sm['worst_cluster_bytes']} B "
                    f"per cluster, {sm['worst_over_actual_mean']:.2f}x the actual on average; maximum allocation "
                    f"{sm['max_allocation_units']} units."
                )
            if "sectors_equal_full" in row:
                body.append(
                    f"- {row['scene']}: the allocator's every per-frame statistic with per-sector summaries equals the "
                    f"full scan's: {'yes' if row['sectors_equal_full'] else '**no**'}."
                )
            sb = row.get("state_bytes")
            if sb:
                body.append(
                    f"- {row['scene']}: the allocator's CLAS state beyond the per-id offsets: "
                    + ", ".join(f"{k} {_mb(v)}" for k, v in sb.items()) + "."
                )
            b = row.get("baseline")
            if b:
                body.append(
                    f"- {row['scene']}: raster replay of the code before the CLAS work (commit {b['ref']}, same scene and "
                    f"path, run in a subprocess right after): {b['run_s']:.2f} s; now {row['variants']['raster']['run_s']:.2f} s "
                    f"({b['raster_now_over_before']:.2f}x)."
                )
            body.append("")
            al, co = row["variants"]["allocator"], row["variants"]["compaction"]
            w = al["summary"]["waste_at_peak"]
            tgt.append(
                f"| allocator waste at most 10% of used CLAS bytes (at peak use) | {mname} | {row['scene']} | "
                f"{100 * w:.1f}% (worst frame {100 * _worst(al):.1f}%); compaction moves "
                f"{co['summary']['moved_mean'] / 2**10:.0f} KiB a frame on average, {_mb(co['summary']['moved_max'])} at most | "
                f"<= 10% | {_verdict(w <= WASTE_TARGET)} |"
            )
            for v in (x for x in RT_VARIANTS if x in row["variants"]):
                q = row["variants"][v]["over_raster"]
                lim = ALLOCATOR_COST_TARGET if v == "allocator" else RT_COST_TARGET
                tgt.append(
                    f"| ray-traced replay ({v}) vs raster-only | {mname} | {row['scene']} | {q:.2f}x | <= {lim:g}x | "
                    f"{_verdict(q <= lim)} |"
                )
            if b:
                q = b["raster_now_over_before"]
                tgt.append(
                    f"| raster-only replay with vs without the CLAS code | {mname} | {row['scene']} | {q:.2f}x | ~1x "
                    f"(noise) | {_verdict(q <= 1.1)} |"
                )
    return bp.write_page(docs, "clas", "CLAS memory benchmark", intro, tgt + [""] + body, bp.sources(runs))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=None, help="frames per replay (default 1000; --quick 100)")
    p.add_argument("--repeat", type=int, default=None, help="alternated rounds (default 3; --quick 1)")
    p.add_argument("--baseline-ref", default="6bf4ada", help="git ref of the code before the CLAS work ('' to skip)")
    p.add_argument("--docs", default=str(ROOT / "docs"))
    p.add_argument("--report", action="store_true")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--child-raster", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    args.frames = args.frames or (100 if args.quick else 1000)
    args.repeat = args.repeat or (1 if args.quick else 3)
    if args.child_raster:
        child_raster(args)
        return
    docs = Path(args.docs)
    docs.mkdir(parents=True, exist_ok=True)
    if not args.report:
        t = time.perf_counter()
        bp.save_run(docs, "clas", run(args))
        print(f"measured in {time.perf_counter() - t:.0f} s", flush=True)
    render(docs)


if __name__ == "__main__":
    main()
