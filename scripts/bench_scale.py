"""How a frame's cost grows with the scene: the sample's memory rules against exact sums.

    python scripts/bench_scale.py                  # measure on the default JAX backend
    python scripts/bench_scale.py --quick          # 16, 64 and 256 geometries, 60 frames
    python scripts/bench_scale.py --report         # only re-render docs/scale.md

Scenes: `Scene.grid(asset, n, unique=True)` of the cached 100k-triangle demo asset
(`.bench_cache/`, as the other benchmarks) for n = 16, 64, 256, 1024 and 4096 unique
geometries (the sample's default scene is 1024), each flown through along
`CameraPath.flythrough` of its bounds under the default `StreamingConfig()` (2 GiB of
geometry); and the benchmark scenes (b) 64 unique copies and (c) 4,096 instances of 16.
Two configurations each: the default (the sample's storage blocks and cluster-id ranges)
and the exact-sum accounting (`storage_model="sum", cluster_ids="count"`), which serve the
same loads whenever memory does not bind.

Per scene and configuration, in one process: the first call of a replay (set-up of the tables,
compile and run, as `jaxstream.replay` does it), the compiled replay timed in rounds that alternate the
two configurations (medians), the state's memory (every leaf of the device and host state),
and the frame's work (traversal items, loads). At 1024 and 4096 geometries the stepped frame
is split into stages (the host's plan, the device's traversal, the rest of the device frame)
to show which part grows with what. Each run writes docs/scale_<backend>.json; the page and
its log-log plot (docs/scale.png) are rendered from every such file present.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import jax  # noqa: E402

import bench_scenes as S  # noqa: E402
import bench_streaming as bs  # noqa: E402  (compile_replay: the compiled replay, timed apart)
import benchpage as bp  # noqa: E402
import jaxstream as js  # noqa: E402

SIZES = (16, 64, 256, 1024, 4096)
QUICK_SIZES = (16, 64, 256)
VARIANTS = {"default": {}, "exact sums": {"storage_model": "sum", "cluster_ids": "count"}}
# --cmdbuf (a GPU): both again, compiled with XLA's command buffers (CUDA graphs) for kernels,
# loops and conditionals, so a loop's steps run without a readback by the host.
CMDBUF = {"xla_gpu_enable_command_buffer": "FUSION,CUSTOM_CALL,WHILE,CONDITIONAL", "xla_gpu_graph_min_graph_size": 1}
# Targets (the issue's): default over exact sums at most this, per scene; the default at 1024
# geometries at least this fast (the code of 2026-12-15 on this CPU) and its first call at most
# this long.
RATIO_TARGET = {"grid": 1.15, "bench": 1.10}
FPS_TARGET_1024 = 77.0
FIRST_CALL_TARGET_S = 10.0


def tree_bytes(tree) -> int:
    return int(sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(tree)))


def scenes(big, sizes, with_bench: bool):
    """(name, scene, flythrough, kind, unique geometries): the u<n> series, then (b) and (c)."""
    out = [(f"{n} unique geometries", b.scene, b.path, "grid", n) for n, b in
           ((n, S.get(f"u{n}", big)) for n in sizes)]  # fmt: skip
    if with_bench:
        out += [(b.name, b.scene, b.path, "bench", len(b.scene.assets)) for b in S.get_all(["b", "c"], big)]
    return out


def stages(scene, cams, cfg, frames: range) -> dict:
    """Milliseconds per stepped frame of each stage (medians over `frames`): the host's plan
    (`host.plan.host_begin`), the whole frame (`host.step.frame`) and the traversal alone;
    the device's share is the frame less the plan."""
    from jaxstream.host.plan import host_begin
    from jaxstream.host.step import camera_inputs, frame
    from jaxstream.runtime.traversal import traversal_run
    from jaxstream.runtime.types import View

    st = js.Streamer(scene, cfg)
    host = jax.jit(host_begin, static_argnames=("static",))
    whole = jax.jit(frame)

    def trav(arrays, view, work, static, shape):
        return traversal_run(arrays, view, work, static.runtime, shape, None, static.culling)[0]

    trav_j = jax.jit(trav, static_argnames=("static", "shape"))
    times = {"host plan": [], "frame": [], "traversal": []}
    last = None
    for f, cam in enumerate(cams):
        if f > frames.stop:
            break
        inp = camera_inputs(cam, 1.0, st.config, last or cam)
        last = cam
        if f in frames:
            for _ in range(2):  # the second call of each is timed (the first may compile)
                t = time.perf_counter()
                jax.block_until_ready(host(st.host, st.tables, st.budgets, st.state.frame, inp.pixel_error,
                                           static=st.static, zero=inp.zero))  # fmt: skip
                th = time.perf_counter() - t
                t = time.perf_counter()
                jax.block_until_ready(whole(st.model, st.carry, inp, st.budgets))
                tf = time.perf_counter() - t
                view = View(eye=inp.eye, threshold=np.float32(inp.pixel_scale), near=inp.near, pixel_scale=inp.pixel_scale,
                            error_scale=np.float32(1.0), zero=inp.zero)  # fmt: skip
                t = time.perf_counter()
                jax.block_until_ready(trav_j(st.arrays, view, st.carry.work, static=st.static, shape=st.shape))
                tt = time.perf_counter() - t
            times["host plan"].append(th)
            times["frame"].append(tf)
            times["traversal"].append(tt)
        st.step(cam)
    out = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    out["device frame without traversal"] = out["frame"] - out["host plan"] - out["traversal"]
    return out


def variants(args) -> dict:
    """name -> (StreamingConfig keywords, XLA compile options)."""
    out = {v: (kw, {}) for v, kw in VARIANTS.items()}
    if args.cmdbuf:
        out.update({f"{v}+cmdbuf": (kw, dict(CMDBUF)) for v, kw in VARIANTS.items()})
    return out


def measure(args) -> dict:
    big = S.demo()
    sizes = args.sizes or (QUICK_SIZES if args.quick else SIZES)
    frames = args.frames or (60 if args.quick else 200)
    rows = []
    for name, scene, path, kind, n in scenes(big, sizes, not args.quick):
        cams = path.cameras(frames)
        row = {"scene": name, "kind": kind, "geometries": n, "instances": scene.num_instances, "frames": frames,
               "groups": int(sum(a.num_groups for a in scene.assets)), "variants": {}}  # fmt: skip
        runs = {}
        for v, (kw, options) in variants(args).items():
            cfg = js.StreamingConfig(**kw)
            t = time.perf_counter()  # a first call as a user meets it: set-up, compile, run
            run, compile_s = bs.compile_replay(scene, cams, cfg, options)
            _, stats = run()
            first_s = time.perf_counter() - t
            runs[v] = run
            s = js.Streamer(scene, cfg)
            row["variants"][v] = {
                "first_call_s": first_s,
                "compile_s": compile_s,
                "state_bytes": tree_bytes(s.carry.state),
                "host_bytes": tree_bytes(s.carry.host),
                "loads": int(np.sum(stats["loads_served"])),
                "traversal_items_per_frame": float(np.mean(stats["traversal_items"])),
                "loads_per_frame": float(np.mean(stats["loads_served"])),
                "runs_s": [],
            }
            print(f"{name} {v}: first call {first_s:.1f} s, compile {compile_s:.1f} s", flush=True)
        for rnd in range(args.rounds):
            order = list(runs) if rnd % 2 == 0 else list(runs)[::-1]
            for v in order:
                seconds, stats = runs[v]()
                row["variants"][v]["runs_s"].append(seconds)
        for v in runs:
            r = row["variants"][v]
            r["ms_per_frame"] = 1e3 * float(np.median(r["runs_s"])) / frames
            r["fps"] = 1e3 / r["ms_per_frame"]
        row["ratio"] = row["variants"]["default"]["ms_per_frame"] / row["variants"]["exact sums"]["ms_per_frame"]
        if args.cmdbuf:
            row["ratio_cmdbuf"] = (row["variants"]["default+cmdbuf"]["ms_per_frame"]
                                   / row["variants"]["exact sums+cmdbuf"]["ms_per_frame"])  # fmt: skip
        print(f"{name}: " + ", ".join(f"{v} {r['fps']:.1f} fps" for v, r in row["variants"].items())
              + f"; ratio {row['ratio']:.3f}" + (f", with command buffers {row['ratio_cmdbuf']:.3f}" if args.cmdbuf else ""),
              flush=True)  # fmt: skip
        if kind == "grid" and n >= 1024 and not args.quick and not args.no_stages:
            row["stages_ms"] = {v: stages(scene, cams, js.StreamingConfig(**kw), range(40, 60))
                                for v, kw in VARIANTS.items()}  # fmt: skip
            print(f"  stages {row['stages_ms']}", flush=True)
        rows.append(row)
        del runs
    return {"info": bp.machine() | {"rounds": args.rounds, "quick": args.quick, "cmdbuf": CMDBUF if args.cmdbuf else None},
            "rows": rows}  # fmt: skip


# ----------------------------------------------------------------------------- page


def fit(xs, ys) -> float:
    """The exponent k of y ~ x^k (least squares in log-log)."""
    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


def plot(runs: list[dict], path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for run in runs:
        grid = [r for r in run["rows"] if r["kind"] == "grid"]
        if len(grid) < 2:
            continue
        n = np.array([r["geometries"] for r in grid], float)
        be = run["info"]["backend"]
        for v, style in (("default", "-o"), ("exact sums", "--s")):
            ms = np.array([r["variants"][v]["ms_per_frame"] for r in grid])
            axes[0].loglog(n, ms, style, label=f"{be}: {v} (slope {fit(n, ms):.2f})")
        work = np.array([r["variants"]["default"]["traversal_items_per_frame"] for r in grid])
        axes[1].loglog(n, work, "-o", label=f"{be}: traversal items per frame (slope {fit(n, work):.2f})")
        mem = np.array([r["variants"]["default"]["state_bytes"] + r["variants"]["default"]["host_bytes"] for r in grid])
        axes[1].loglog(n, mem / 1e3, "-^", label=f"{be}: state memory, kB (slope {fit(n, mem):.2f})")
    axes[0].set(xlabel="unique geometries", ylabel="ms per frame (compiled replay)", title="Frame time")
    axes[1].set(xlabel="unique geometries", title="What grows with the scene")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def render(docs: Path) -> Path:
    runs = bp.load_runs(docs, "scale")
    intro = [
        "Written by `scripts/bench_scale.py` (`--report` re-renders it from the JSON beside it).",
        "",
        "The sample's default scene is 1024 unique copies of its 100k-triangle demo asset, streamed under a",
        "2 GiB budget. Its memory rules, storage blocks of offset allocators and a contiguous range of cluster",
        "ids per group, are modelled as the sample's own data structures (bin bit masks and free lists per",
        "block, boundary tags and a max-tree over the id space), so each load's placement costs the same",
        "whatever the scene's size. This page measures that: frame time, first-call time and state memory",
        "against the number of unique geometries, for the default (every rule of the sample) and for the",
        "exact-sum accounting (`storage_model=\"sum\", cluster_ids=\"count\"`), which serves the same loads",
        "here (memory does not bind: the loads columns are equal).",
        "",
    ]
    lines = []
    if plot(runs, docs / "scale.png"):
        lines += ["![frame time and what grows with the scene, log-log](scale.png)", ""]
    for run in runs:
        info = run["info"]
        lines += [f"## {bp.machine_line(info)}", ""]
        if info.get("quick"):
            lines += ["A quick run (`--quick`): the smaller scenes and fewer frames only.", ""]
        head = ["scene", "frames", "loads", "default fps", "exact fps", "default / exact", "target",
                "first call s (default)", "first call s (exact)", "state MiB (default)", "state MiB (exact)",
                "traversal items / frame"]  # fmt: skip
        body = []
        for r in run["rows"]:
            d, e = r["variants"]["default"], r["variants"]["exact sums"]
            target = RATIO_TARGET[r["kind"]]
            verdict = "met" if r["ratio"] <= target else "missed"
            body.append([
                r["scene"], r["frames"], d["loads"] if d["loads"] == e["loads"] else f"{d['loads']} / {e['loads']}",
                bp.cell(d["fps"], "{:.1f}"), bp.cell(e["fps"], "{:.1f}"), bp.cell(r["ratio"], "{:.3f}"),
                f"<= {target} ({verdict})", bp.cell(d["first_call_s"], "{:.1f}"), bp.cell(e["first_call_s"], "{:.1f}"),
                bp.cell((d["state_bytes"] + d["host_bytes"]) / 2**20, "{:.1f}"),
                bp.cell((e["state_bytes"] + e["host_bytes"]) / 2**20, "{:.1f}"),
                bp.cell(d["traversal_items_per_frame"], "{:.0f}"),
            ])  # fmt: skip
        lines += bp.md_table(head, body, right=set(range(1, len(head))) - {6})
        grid = [r for r in run["rows"] if r["kind"] == "grid"]
        if len(grid) >= 2:
            n = np.array([r["geometries"] for r in grid], float)
            fits = {v: fit(n, [r["variants"][v]["ms_per_frame"] for r in grid]) for v in VARIANTS}
            work = fit(n, [r["variants"]["default"]["traversal_items_per_frame"] for r in grid])
            lines += [f"Fitted exponents (time ~ geometries^k): default {fits['default']:.2f}, exact sums "
                      f"{fits['exact sums']:.2f}; the frame's traversal work grows with exponent {work:.2f}.", ""]  # fmt: skip
        g1024 = [r for r in grid if r["geometries"] == 1024]
        if g1024:
            d = g1024[0]["variants"]["default"]
            fps_verdict = ((f"target >= {FPS_TARGET_1024:g} on this CPU: " + ("met" if d["fps"] >= FPS_TARGET_1024 else "missed"))
                           if info["backend"] == "cpu" else f"the {FPS_TARGET_1024:g} fps target is the CPU's, not judged here")
            lines += [f"The default at 1024 geometries: {d['fps']:.1f} fps ({fps_verdict}), first call "
                      f"{d['first_call_s']:.1f} s (target <= {FIRST_CALL_TARGET_S:g} s: "
                      f"{'met' if d['first_call_s'] <= FIRST_CALL_TARGET_S else 'missed'}).", ""]  # fmt: skip
        staged = [r for r in run["rows"] if "stages_ms" in r]
        if staged:
            lines += ["Stages of a stepped frame (ms, medians over frames 40-59; each stage jitted on its own, so",
                      "their sum exceeds the compiled replay's frame):", ""]  # fmt: skip
            keys = ["host plan", "traversal", "device frame without traversal"]
            body = [[f"{r['scene']}, {v}"] + [bp.cell(r["stages_ms"][v][k], "{:.2f}") for k in keys]
                    for r in staged for v in VARIANTS]  # fmt: skip
            lines += bp.md_table(["scene, configuration"] + keys, body)
    return bp.write_page(docs, "scale", "How a frame's cost grows with the scene", intro, lines, bp.sources(runs))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="16, 64 and 256 geometries, 60 frames")
    p.add_argument("--frames", type=int, default=0, help="frames per replay (default 200; --quick 60)")
    p.add_argument("--rounds", type=int, default=3, help="timed rounds per configuration (alternated)")
    p.add_argument("--sizes", type=lambda t: tuple(int(x) for x in t.split(",")), default=None,
                   help="comma-separated numbers of unique geometries (default 16,64,256,1024,4096)")
    p.add_argument("--no-stages", action="store_true", help="skip the stepped frame's stages")
    p.add_argument("--cmdbuf", action="store_true", help="also both compiled with XLA's command buffers (a GPU)")
    p.add_argument("--report", action="store_true", help="only re-render the page from the JSON")
    p.add_argument("--docs", type=Path, default=ROOT / "docs", help="where the JSON and page go")
    args = p.parse_args()
    if not args.report:
        bp.save_run(args.docs, "scale", measure(args))
    print(render(args.docs))


if __name__ == "__main__":
    main()
