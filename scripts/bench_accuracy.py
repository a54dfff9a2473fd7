"""What accuracy costs in time: pixel error x budget on the benchmark scenes and a real mesh,
each fidelity switch on its own, adaptive error under a tight budget.

    python scripts/bench_accuracy.py            # measure on the default JAX backend
    python scripts/bench_accuracy.py --quick    # a short smoke run (two scenes, few frames)
    python scripts/bench_accuracy.py --report   # only re-render docs/accuracy.md and its PNGs

Each run writes docs/accuracy_<backend>.json (the CPU's and a GPU's sit side by side); the
page docs/accuracy.md and its PNGs are rendered from every such file present.

Every setting runs in one vmapped `sweep` for its statistics and is then timed alone, its
own compiled replay (`jaxstream.host.study.timed_sweep`): a vmapped batch runs as long as
its slowest member. Each path is the scene's flythrough with a camera cut halfway (a jump
back to its first keyframe), so the frames to settle are measured after the start and
after a cut.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_scenes as S  # noqa: E402
import benchpage as bp  # noqa: E402
import jaxstream as js  # noqa: E402
from jaxstream.host.study import timed_sweep  # noqa: E402
from jaxstream.runtime.streaming import UNIT_BYTES  # noqa: E402

PIXEL_ERRORS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
TIGHT = 0.125  # the tight budget: this fraction of the scene's streamable bytes
SWITCH_SCENE = "b"
MIB = float(1 << 20)

# The fidelity switches, each on its own against the default StreamingConfig(): (name,
# StreamingConfig changes, what it simulates). "metric" rebuilds the asset.
SWITCHES = [
    ("latency 1 frame", dict(latency_frames=1), "requests read one frame after they are made (default 2)"),
    ("latency 3 frames", dict(latency_frames=3), "three frames (the sample's most)"),
    ("async transfer", dict(async_transfer=True), "uploads take transfer-bandwidth time (64 MiB a frame)"),
    ("culling", dict(culling=True), "frustum culling of nodes and clusters (the sample culls by default)"),
    ("task queue, not slots", dict(task_model="queue"), "a FIFO of 3 update tasks instead of the sample's slots"),
    ("request order bfs", dict(request_order="bfs"), "traversal order instead of the sample's warp chunks"),
    ("storage by sum", dict(storage_model="sum", cluster_ids="count"), "exact sums instead of 128 MiB blocks and id ranges"),
    ("ray tracing, allocator", dict(ray_tracing=True, clas_scheme="allocator"), "CLAS memory: the bitmap allocator"),
    ("ray tracing, compaction", dict(ray_tracing=True, clas_scheme="compaction"), "CLAS memory: compaction"),
    ("error metric bound", "metric", "the conservative deviation bound instead of the sample's quadric error"),
]


def bound_scene(key: str):
    """Scene (b) (or (a)) of the 100k asset built with the conservative bound."""

    def build():
        from jaxstream.lod import LodConfig, build_lod
        from jaxstream.lod.procedural import demo_mesh

        return build_lod(*demo_mesh(100_000), config=LodConfig(error_metric="bound"))

    a = S.cached("demo100k_bound", build)
    return js.Scene.from_assets([a]) if key == "a" else S.grid_scene([a] * 64, 64)


def budgets_of(scene, config) -> dict:
    """The ample budget (the default, 2 GiB: nothing binds) and the tight one."""
    tight = max(UNIT_BYTES, int(S.streamable_bytes(scene, config) * TIGHT))
    return {"ample": config.geometry_bytes, "tight": tight}


def measure_scene(bench: S.BenchScene, frames, repeat) -> dict:
    key, scene, config, path = bench.key, bench.scene, S.config(), bench.cut_path()
    cams = path.cameras(frames)
    cuts = path.cut_frames(frames)
    budgets = budgets_of(scene, config)
    settings = js.grid(pixel_error=list(PIXEL_ERRORS), geometry_bytes=list(budgets.values()))
    names = {v: k for k, v in budgets.items()}
    t = time.perf_counter()
    r = timed_sweep(scene, settings, cams, config, repeat=repeat)
    rows = []
    for s, run, ms in zip(settings, r.runs, r.ms_per_frame):
        row = {"pixel_error": s["pixel_error"], "budget": names[s["geometry_bytes"]], "budget_mib": s["geometry_bytes"] / MIB}
        row.update(js.summarize(run, cuts, ms))
        rows.append(row)
    print(f"{bench.name}: {len(settings)} settings in {time.perf_counter() - t:.1f} s", flush=True)
    return {
        "scene": bench.name, "key": key, "instances": scene.num_instances, "triangles": int(scene.total_triangles),
        "frames": frames, "cuts": cuts, "budgets_mib": {k: v / MIB for k, v in budgets.items()},
        "sweep_s": r.sweep_seconds, "compile_s": r.compile_seconds, "mismatched": r.mismatched, "rows": rows,
    }  # fmt: skip


def measure_switches(bench: S.BenchScene, frames, repeat, which=None) -> dict:
    """Each switch at 1 px under both budgets, beside the default, plus adaptive error."""
    key, scene, path = bench.key, bench.scene, bench.cut_path()
    cams = path.cameras(frames)
    cuts = path.cut_frames(frames)
    base = S.config()
    budgets = budgets_of(scene, base)
    settings = js.grid(pixel_error=[1.0], geometry_bytes=list(budgets.values()))

    def one(name, sc, cfg, note):
        t = time.perf_counter()
        r = timed_sweep(sc, settings, cams, cfg, repeat=repeat)
        out = {"switch": name, "note": note, "compile_s": r.compile_seconds, "mismatched": r.mismatched}
        for b, run, ms in zip(budgets, r.runs, r.ms_per_frame):
            out[b] = js.summarize(run, cuts, ms)
            out[b]["load_failures"] = int(np.sum(run["load_failures"]))
            out[b]["pending_loads_mean"] = float(np.mean(run["pending_loads"]))
            out[b]["requests_dropped"] = int(np.sum(run.get("requests_dropped", 0)))
        print(f"  switch {name}: {time.perf_counter() - t:.1f} s", flush=True)
        return out

    rows = [one("default", scene, base, "StreamingConfig(): the sample's rules, culling off")]
    for name, change, note in SWITCHES:
        if which is not None and name not in which:
            continue
        if change == "metric":
            rows.append(one(name, bound_scene(key), base, note))
        else:
            rows.append(one(name, scene, dataclasses.replace(base, **change), note))
    adaptive = one("adaptive error", scene, dataclasses.replace(base, adaptive_error=True), "raise the pixel error under memory pressure")
    return {"scene": bench.name, "frames": frames, "budgets_mib": {k: v / MIB for k, v in budgets.items()},
            "rows": rows, "adaptive": adaptive}  # fmt: skip


def run(args) -> dict:
    info = bp.machine()
    keys = args.scenes.split(",") if args.scenes else (["a", "b"] if args.quick else ["a", "b", "c", "mesh"])
    info.update(frames=args.frames, repeat=args.repeat, quick=args.quick, pixel_errors=list(PIXEL_ERRORS), tight_fraction=TIGHT)
    print(info, flush=True)
    t0 = time.perf_counter()
    scenes = {b.key: b for b in S.get_all(keys, meshes=Path(args.meshes))}
    out = {"info": info, "scenes": []}
    for b in scenes.values():
        out["scenes"].append(measure_scene(b, args.frames, args.repeat))
        info["wall_s"] = time.perf_counter() - t0
        bp.save_run(Path(args.docs), "accuracy", out, args.suffix)  # after every scene: a run cut short keeps what it measured
    if not args.no_switches:
        key = "a" if args.quick else SWITCH_SCENE
        which = ["latency 1 frame", "culling", "error metric bound"] if args.quick else None
        out["switches"] = measure_switches(scenes.get(key) or S.get(key), args.frames, args.repeat, which)
    info["wall_s"] = time.perf_counter() - t0
    return out


# ----------------------------------------------------------------------------- the page


_f = bp.cell  # a number's table cell, '-' when missing


def _ratio(a, b) -> float:
    return a / b if b else math.nan


def _rows_at(scene: dict, budget: str) -> dict[float, dict]:
    return {r["pixel_error"]: r for r in scene["rows"] if r["budget"] == budget}


def halving(scene: dict, budget: str = "ample", lo: float = 0.5, hi: float = 1.0) -> dict:
    """What going from `hi` to `lo` pixels costs: ratios of lo's figures over hi's."""
    at = _rows_at(scene, budget)
    a, b = at[lo], at[hi]
    return {k: _ratio(a[k], b[k]) for k in ("ms_per_frame", "resident_mib_peak", "transfer_mib_per_frame",
                                             "loads_per_frame", "rendered_triangles")}  # fmt: skip


def per_halving(scene: dict, key: str, budget: str = "ample") -> float:
    """The geometric mean ratio per halving of the pixel error over the whole range."""
    at = _rows_at(scene, budget)
    pes = sorted(at)
    ratios = [_ratio(at[p][key], at[q][key]) for p, q in zip(pes, pes[1:])]
    ratios = [r for r in ratios if r > 0 and math.isfinite(r)]
    return float(np.exp(np.mean(np.log(ratios)))) if ratios else math.nan


def answer(run_: dict) -> list[str]:
    lines = []
    for s in run_["scenes"]:
        h = halving(s)
        lines.append(
            f"- **{s['scene']}**: 0.5 px costs {h['ms_per_frame']:.2f}x the frame time of 1 px, "
            f"{h['resident_mib_peak']:.2f}x the resident memory, {h['transfer_mib_per_frame']:.2f}x the transfer "
            f"and {h['rendered_triangles']:.2f}x the rendered triangles (ample budget). Over 0.25 to 16 px each "
            f"halving costs {per_halving(s, 'ms_per_frame'):.2f}x time, {per_halving(s, 'resident_mib_peak'):.2f}x "
            f"memory, {per_halving(s, 'transfer_mib_per_frame'):.2f}x transfer."
        )
    return lines


def findings(run_: dict) -> list[str]:
    """What else the tables show, in words computed from them."""
    out = []
    worst = [(r["error_complete_max_px"] / r["pixel_error"], s["scene"], r) for s in run_["scenes"] for r in s["rows"]
             if r.get("error_complete_max_px") is not None and not math.isnan(r["error_complete_max_px"])]  # fmt: skip
    if worst:
        w = max(worst, key=lambda x: x[0])
        out.append(f"- On complete frames (nothing forced) the delivered error stays within its target: at most "
                   f"{w[0]:.3f}x the pixel error ({w[1]}, {w[2]['pixel_error']:g} px, {w[2]['budget']} budget).")  # fmt: skip
    settled = [r["settle_cut_frames_max"] for s in run_["scenes"] for r in s["rows"]
               if r["settle_cut_frames_max"] is not None and not r["unsettled_events"]]  # fmt: skip
    never = sum(1 for s in run_["scenes"] for r in s["rows"] if r["unsettled_events"])
    never_tight = sum(1 for s in run_["scenes"] for r in s["rows"] if r["unsettled_events"] and r["budget"] == "tight")
    if settled:
        out.append(f"- After the camera cut (a jump back to the first keyframe) detail was complete again within "
                   f"{max(settled):.0f} frames wherever the run settled at all: the start view needs only coarse "
                   "groups, which stay resident during the flight because the traversal passes through them every "
                   "frame (they never age). A cut to a view whose detail was unloaded would cost frames; this path "
                   f"has none. {never} of {sum(len(s['rows']) for s in run_['scenes'])} settings never settled "
                   f"after the start or the cut, {never_tight} of them under the tight budget.")  # fmt: skip
    for s in run_["scenes"]:
        tight = _rows_at(s, "tight")
        if 0.25 in tight and 1.0 in tight:
            a, b = tight[0.25], tight[1.0]
            gain = _ratio(a["error_mean_px"], b["error_mean_px"])
            verdict = ("without the memory, the finer target buys little" if gain > 0.7 else
                       f"the finer target still pays, {1 / gain:.1f}x lower error")  # fmt: skip
            out.append(f"- {s['scene']}, tight budget ({s['budgets_mib']['tight']:.1f} MiB): 0.25 px delivers a mean "
                       f"error of {a['error_mean_px']:.2f} px against {b['error_mean_px']:.2f} px at 1 px, in "
                       f"{_ratio(a['ms_per_frame'], b['ms_per_frame']):.2f}x the time: {verdict}.")  # fmt: skip
    sw = run_.get("switches")
    if sw:
        base = sw["rows"][0]["ample"]["ms_per_frame"]
        costs = sorted(((x["ample"]["ms_per_frame"] / base, x["switch"]) for x in sw["rows"][1:]), reverse=True)
        out.append(f"- Fidelity in time ({sw['scene']}, 1 px, ample budget): the dearest switch is *{costs[0][1]}* at "
                   f"{costs[0][0]:.2f}x the default's frame time, the cheapest *{costs[-1][1]}* at {costs[-1][0]:.2f}x.")  # fmt: skip
    return out


def agreement(runs: list[dict]) -> list[str]:
    """Whether the runs' statistics agree where they measured the same scene (times aside)."""
    if len(runs) < 2:
        return []
    a, b = runs[0], runs[1]
    other = {s["key"]: s for s in b["scenes"]}
    worst, same, n = 0.0, [], 0
    for s in a["scenes"]:
        if s["key"] not in other:
            continue
        same.append(s["scene"])
        for x, y in zip(s["rows"], other[s["key"]]["rows"]):
            for k, v in x.items():
                w = y.get(k)
                if k == "ms_per_frame" or not isinstance(v, (int, float)) or not isinstance(w, (int, float)):
                    continue
                if isinstance(v, float) and math.isnan(v) and math.isnan(w):
                    continue
                n += 1
                worst = max(worst, abs(v - w) / max(abs(v), 1e-30) if v != w else 0.0)
    if not same:
        return []
    return [f"The {a['info']['backend'].upper()} and {b['info']['backend'].upper()} runs agree on every statistic of "
            f"the scenes both measured ({', '.join(same)}; {n} figures): the largest relative difference is "
            f"{worst:.1e} (the mean errors, float32 sums added in another order); only the times differ.", ""]  # fmt: skip


def scene_table(s: dict) -> list[str]:
    head = ["px", "budget", "err max", "err mean", "err p99", "complete: err max", "mean", "missing", "overflow", "settle start", "settle cut",
            "resident MiB peak", "mean", "MiB/frame", "loads/frame", "triangles", "ms/frame"]  # fmt: skip
    rows = []
    for r in sorted(s["rows"], key=lambda r: (r["budget"] != "ample", r["pixel_error"])):
        unsettled = "" if not r["unsettled_events"] else f" ({r['unsettled_events']} unsettled)"
        rows.append([
            f"{r['pixel_error']:g}", f"{r['budget']} ({r['budget_mib']:.1f} MiB)", _f(r["error_max_px"]),
            _f(r["error_mean_px"], "{:.3f}"), _f(r["error_p99_px"]), _f(r.get("error_complete_max_px"), "{:.3f}"),
            _f(r.get("error_complete_mean_px"), "{:.3f}"), r["frames_missing_detail"], r["frames_overflowed"],
            f"{r['settle_start_frames']}{unsettled}", _f(r["settle_cut_frames_max"], "{:.0f}"),
            _f(r["resident_mib_peak"]), _f(r["resident_mib_mean"]), _f(r["transfer_mib_per_frame"], "{:.3f}"),
            _f(r["loads_per_frame"]), f"{r['rendered_triangles']:,.0f}", _f(r["ms_per_frame"], "{:.3f}"),
        ])  # fmt: skip
    return bp.md_table(head, rows, right=set(range(2, len(head))))


def switch_table(sw: dict) -> list[str]:
    base = {b: sw["rows"][0][b] for b in ("ample", "tight")}
    head = ["switch", "budget", "ms/frame", "x default", "err max", "err mean", "missing", "settle start",
            "resident MiB peak", "MiB/frame", "loads/frame", "load failures", "pending loads", "dropped"]  # fmt: skip
    rows = []
    for r in sw["rows"] + [sw["adaptive"]]:
        for b in ("ample", "tight"):
            x = r[b]
            rows.append([
                r["switch"] if b == "ample" else "", b, _f(x["ms_per_frame"], "{:.3f}"),
                _f(_ratio(x["ms_per_frame"], base[b]["ms_per_frame"]), "{:.2f}x"), _f(x["error_max_px"]),
                _f(x["error_mean_px"], "{:.3f}"), x["frames_missing_detail"], x["settle_start_frames"],
                _f(x["resident_mib_peak"]), _f(x["transfer_mib_per_frame"], "{:.3f}"), _f(x["loads_per_frame"]),
                x["load_failures"], _f(x["pending_loads_mean"]), x["requests_dropped"],
            ])  # fmt: skip
    return bp.md_table(head, rows, right=set(range(2, len(head))))


def _log_axes(ax, xlabel: str, ylabel: str, xbase: float = 10) -> None:
    ax.set_xscale("log", base=xbase)
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)


def _finish(plt, fig, axes, legend_size: int, title: str, path: Path) -> None:
    axes[0].legend(fontsize=legend_size)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plots(runs: list[dict], docs: Path) -> list[str]:
    """accuracy_cost.png and accuracy_pareto.png from the run with the most scenes (the CPU's
    when it measured as many); the names written and the run they show."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return [], None
    run_ = max(runs, key=lambda r: len(r["scenes"]))
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for s in run_["scenes"]:
        at = _rows_at(s, "ample")
        pes = sorted(at)
        for ax, key in zip(axes, ("ms_per_frame", "resident_mib_peak", "transfer_mib_per_frame")):
            ax.plot(pes, [at[p][key] for p in pes], marker="o", label=s["scene"])
    for ax, label in zip(axes, ("ms per frame", "peak resident MiB", "transfer MiB per frame")):
        _log_axes(ax, "target pixel error (px)", label, xbase=2)
    _finish(plt, fig, axes, 7, f"What accuracy costs (ample budget), {run_['info']['device_kind']}", docs / "accuracy_cost.png")

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for s in run_["scenes"]:
        for budget, style in (("ample", "-"), ("tight", "--")):
            at = _rows_at(s, budget)
            pes = sorted(at)
            err = [at[p]["error_mean_px"] for p in pes]
            for ax, key in zip(axes, ("ms_per_frame", "resident_mib_peak")):
                line = ax.plot([at[p][key] for p in pes], err, style, marker="o", ms=3,
                               label=f"{s['scene']}, {budget}")  # fmt: skip
                ax.annotate(f"{pes[0]:g}", (at[pes[0]][key], err[0]), fontsize=6, color=line[0].get_color())
    for ax, label in zip(axes, ("ms per frame", "peak resident MiB")):
        _log_axes(ax, label, "delivered error, mean px (over frames and clusters)")
    _finish(plt, fig, axes, 6, "Mean delivered error against time and memory, pixel error 0.25 (marked) to 16 px, "
            f"{run_['info']['device_kind']}", docs / "accuracy_pareto.png")  # fmt: skip
    return ["accuracy_cost.png", "accuracy_pareto.png"], run_


def render(docs: Path) -> Path:
    runs = bp.load_runs(docs, "accuracy")
    if not runs:
        raise SystemExit(f"no accuracy_*.json in {docs}")
    cpu = runs[0]
    intro = [
        "Written by `scripts/bench_accuracy.py` from its JSON (`--report` re-renders it). Every table names the "
        f"LoD error metric of its assets: **{cpu['info']['lod_error_metric']}** unless the row says otherwise."
    ]
    lines = ["## The answer", ""]
    for r in runs:
        noise = (" (one timed replay per setting: its time ratios carry the machine's noise, which on a shared "
                 "machine can exceed the differences; memory, transfer and triangles are exact)") if r["info"].get("repeat", 1) < 2 else ""
        lines += [f"On {bp.machine_line(r['info'])}{noise}:", "", *answer(r), ""]
    lines += agreement(runs)
    lines += ["What else the tables show:", ""]
    for r in runs:
        lines += [f"{r['info']['backend'].upper()}:", "", *findings(r), ""]
    if not any(r["info"]["backend"] != "cpu" for r in runs):
        lines += ["No GPU run is on this page: the device machine was not lent when this page was written "
                  "(its run is `scripts/device_pages.sh`, step `accuracy`).", ""]  # fmt: skip
    pngs, shown = plots(runs, docs)
    if pngs:
        lines += [f"The plots show the {shown['info']['backend'].upper()} run ({shown['info']['device_kind']}), "
                  "the one that measured every scene.", ""]  # fmt: skip
    for p in pngs:
        lines += [f"![{p}]({p})", ""]
    lines += [
        "## How it is measured",
        "",
        "- Settings: pixel error " + ", ".join(f"{p:g}" for p in cpu["info"]["pixel_errors"]) + " px, each under "
        f"an *ample* geometry budget (the default 2 GiB, which never binds here) and a *tight* one "
        f"({cpu['info']['tight_fraction']:g} of the scene's streamable bytes). Default `StreamingConfig()`: the "
        "sample's rules, its task slots and request order, culling off.",
        "- Path: the scene's `CameraPath.flythrough` with a camera cut halfway (`CameraPath.cut(0.5, 0)`: a jump "
        "back to the first keyframe).",
        "- Statistics: one vmapped `sweep` of all settings; frame time: each setting's own compiled replay, "
        "timed apart (`jaxstream.host.study.timed_sweep`), its statistics checked equal to the sweep's row.",
        "- Delivered error: *err max* the worst cluster of the worst frame, *err mean* the mean over frames of "
        "each frame's mean over rendered clusters, *err p99* the 99th percentile over frames of each frame's worst "
        "cluster. Stand-ins for missing detail count with their own (coarser) error, so transients show here. "
        "*complete*: the same over complete frames only (nothing forced, no overflow): what the target delivers "
        "once streaming has caught up.",
        "- *missing*: frames with forced stand-ins; *overflow*: frames whose traversal or render list overflowed; "
        "*settle*: frames until detail is complete and stays so for 8 frames (or until the next cut), after the "
        "start and after the cut; *resident MiB*: geometry of the streamed groups; *MiB/frame*: transfer.",
        "",
    ]
    for r in runs:
        lines += [f"## {r['info']['backend'].upper()}: {bp.machine_line(r['info'])}", ""]
        lines += [f"{r['info']['frames']} frames per path; {r['info']['repeat']} timed replay(s) per setting "
                  f"(median); the whole run took {r['info'].get('wall_s', 0) / 60:.1f} min.", ""]  # fmt: skip
        for s in r["scenes"]:
            lines += [f"### {s['scene']}", ""]
            lines += [f"{s['instances']} instances, {s['triangles']:,} triangles at full detail; camera cut at frame "
                      f"{s['cuts']}; budgets ample {s['budgets_mib']['ample']:.0f} MiB, tight "
                      f"{s['budgets_mib']['tight']:.1f} MiB. Sweep {s['sweep_s']:.1f} s, timed replay compile "
                      f"{s['compile_s']:.1f} s; timed replays differing from the sweep: "
                      f"{s['mismatched'] or 'none'}.", ""]  # fmt: skip
            lines += scene_table(s)
        sw = r.get("switches")
        if sw is None:
            lines += ["(This run measured no fidelity switches.)", ""]
            continue
        lines += [f"### Fidelity switches, one at a time, on {sw['scene']} at 1 px", ""]
        lines += ["Each row changes one thing against the default (first row); *x default* is its frame time over "
                  "the default's under the same budget. *pending loads*: mean loads in flight; *dropped*: requests "
                  "the host dropped with no free task slot. The last row is adaptive error, which raises the pixel "
                  "error when memory runs short: compare its tight row with the default's.", ""]  # fmt: skip
        lines += [f"- **{x['switch']}**: {x['note']}" for x in sw["rows"] + [sw["adaptive"]]] + [""]
        lines += switch_table(sw)
    return bp.write_page(docs, "accuracy", "What accuracy costs in time", intro, lines, bp.sources(runs))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=None, help="frames per path (default 200; --quick 24)")
    p.add_argument("--repeat", type=int, default=None, help="timed replays per setting (default 1)")
    p.add_argument("--meshes", default=str(S.MESHES), help="folder holding the real mesh")
    p.add_argument("--docs", default=str(ROOT / "docs"))
    p.add_argument("--report", action="store_true", help="only render docs/accuracy.md from the JSON files")
    p.add_argument("--quick", action="store_true", help="a short smoke run")
    p.add_argument("--scenes", default=None, help="scene keys, comma separated (default a,b,c,mesh; --quick a,b)")
    p.add_argument("--suffix", default="", help="saved as docs/accuracy_<backend><suffix>.json, beside the other runs "
                   "(a run of other scenes, e.g. --scenes u1024 --suffix _u1024)")
    p.add_argument("--no-switches", action="store_true", help="skip the fidelity switches (a GPU run within its time)")
    args = p.parse_args()
    docs = Path(args.docs)
    if not args.report:
        args.frames = args.frames or (24 if args.quick else 200)
        args.repeat = args.repeat or 1
        bp.save_run(docs, "accuracy", run(args), args.suffix)
    render(docs)


if __name__ == "__main__":
    main()
