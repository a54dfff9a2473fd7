"""`jaxstream sweep`: a grid of pixel errors x budgets in one compiled sweep, each setting
also timed on its own; writes sweep.csv, sweep.json and accuracy.png and prints a table that
leads with what accuracy costs: the settled error against the target, the frames to settle,
memory, transfer, and milliseconds per frame with the spread of the timed runs; and says, per
budget, whether it ever bound."""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import threading
import time
from contextlib import contextmanager

from .common import (
    cameras,
    MIB,
    SAMPLE_GEOMETRY_MB,
    check_budgets_bind,
    chosen_path,
    load_scene,
    lod_config,
    plural,
    scene_path,
    streaming_config,
)
from .options import (
    Help,
    build_options,
    camera_options,
    path_options,
    ray_options,
    streaming_options,
    validate,
)
from .outputs import claim_out_dir, write_text_atomic

__all__ = ["add_parser", "run", "settings_of", "OUTPUTS", "DEMO_SWEEP_GEOMETRY_MB"]

OUTPUTS = ["sweep.csv", "sweep.json", "accuracy.png"]
# The demo scene's default geometry budgets: the replay's, which binds (the scene's peak
# need is about 36 MiB), and one that does not.
DEMO_SWEEP_GEOMETRY_MB = [16.0, 64.0]


def add_parser(sub) -> argparse.ArgumentParser:
    s = sub.add_parser(
        "sweep",
        help="stream a camera path under a grid of pixel errors x budgets at once, each setting timed",
        description="Every combination of the list options is one setting. All settings run in one compiled, "
        "vmapped replay (the statistics); then each setting's own compiled replay is timed (ms per frame, the "
        "median and spread of --repeat runs). Writes sweep.csv and sweep.json (one row per setting) and "
        "accuracy.png (settled error, memory and frame time against pixel error, one line per budget) into --out.",
        formatter_class=Help,
    )
    s.add_argument("scene", nargs="?", help="mesh or scene file, or a saved .lod.npz asset (default: the demo scene)")
    path_options(s)
    camera_options(s, 96, lists=True)
    s.add_argument("--out", default="jaxstream_out", metavar="DIR", help="folder for sweep.csv, sweep.json, accuracy.png")
    streaming_options(s, lists=True)
    s.set_defaults(pixel_error="0.5,1,2,4")
    s.add_argument("--cut", default="", metavar="U,...",
                   help="camera cuts: playback positions in (0, 1) where the camera jumps back to the path's first "
                   "keyframe, comma separated; frames to settle after each are measured (default: none)")  # fmt: skip
    s.add_argument("--repeat", type=int, default=3, metavar="N",
                   help="timed replays per setting: the median is ms/frame, the least and most its spread")  # fmt: skip
    s.add_argument("--no-timing", action="store_true",
                   help="no timed replays (ms per frame left empty): the settings run as one vmapped sweep")  # fmt: skip
    s.add_argument("--vmap", action="store_true",
                   help="also run the settings as one vmapped sweep (jaxstream.sweep, the fast path on a GPU) and "
                   "check that each timed replay equals its row bit for bit")  # fmt: skip
    s.add_argument("--quiet", action="store_true", help="no progress")
    ray_options(s, sweep=True)
    build_options(s)
    s.set_defaults(run=run)
    return s


def _cuts(text: str) -> list[float]:
    cuts = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        try:
            cuts.append(float(part))
        except ValueError:
            raise ValueError(f"--cut: {part!r} is not a number") from None
    bad = [c for c in cuts if not 0 < c < 1]
    if bad:
        raise ValueError(f"--cut: positions must lie strictly between 0 and 1, got {bad}")
    return cuts


def settings_of(args) -> tuple[list[dict], list[dict]]:
    """The grid: sweep settings (StreamingBudgets.make's arguments and pixel_error) and the
    same settings in the command line's units (for the table)."""
    from ..analysis import grid

    shown = grid(
        pixel_error=args.pixel_error,
        geometry_mb=args.geometry_mb,
        transfer_mb=args.transfer_mb,
        max_loads=args.max_loads,
        age_threshold=args.age_threshold,
    )
    settings = [
        dict(
            pixel_error=s["pixel_error"],
            geometry_bytes=int(s["geometry_mb"] * MIB),
            transfer_bytes_per_frame=int(s["transfer_mb"] * MIB),
            loads_per_frame=s["max_loads"],
            age_threshold=s["age_threshold"],
        )
        for s in shown
    ]
    return settings, shown


@contextmanager
def _ticking(what: str, quiet: bool):
    """A line that counts the seconds while a blocking call (a compile) runs."""
    if quiet:
        yield
        return
    done = threading.Event()
    t0 = time.perf_counter()

    def tick():
        while not done.wait(1.0):
            print(f"\r{what}: {time.perf_counter() - t0:.0f} s", end="", file=sys.stderr, flush=True)

    print(f"{what} ...", file=sys.stderr, flush=True)
    if not sys.stderr.isatty():  # a log: the start and the end, no ticks
        try:
            yield
        finally:
            print(f"{what}: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
        return
    thread = threading.Thread(target=tick, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        print(f"\r{what}: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)


def _sweep_and_time(scene, settings, cams, config, args):
    """The settings' statistics and times: (runs, ms per frame [(median, least, most)],
    settings whose timed replay differed from the vmapped sweep, seconds).

    Timed (the default): one replay compiled once for every setting (budgets and pixel error
    are its inputs), each setting replayed `--repeat` times alone; its statistics are those
    of its first replay. With `--vmap`, or untimed, the settings also (or instead) run as one
    vmapped sweep (`jaxstream.sweep`, the fast path on a GPU), and with timing each timed
    replay must equal its row of the sweep bit for bit."""
    import jax
    import numpy as np

    from ..host.drivers import batched_call, replay_jit, resolve_settings, setup
    from ..host.stats import finish_stats
    from ..host.step import frame_inputs

    frames = len(cams)
    seconds = {}
    s = setup(scene, config, check=False)
    budgets, errors, default_pe = resolve_settings(s, settings, frames)
    runs = None
    if args.vmap or args.no_timing:
        t = time.perf_counter()
        call = batched_call(s, budgets, errors, cams, default_pe)
        with _ticking(f"compiling the sweep: one vmapped replay of {len(settings)} settings x {frames} frames",
                      args.quiet):  # fmt: skip
            compiled = call.lower().compile()
        with _ticking("running the sweep", args.quiet):
            raw = call.results(compiled(*call.args))
        runs = [finish_stats({k: v[i] for k, v in raw.items()}) for i in range(call.n)]
        seconds["sweep"] = time.perf_counter() - t
    timing, mismatched = [(math.nan, math.nan, math.nan)] * len(settings), []
    if args.no_timing:
        return runs, timing, mismatched, seconds
    t = time.perf_counter()
    first = (s.model, s.state, frame_inputs(cams, errors[0], s.config), budgets[0])
    with _ticking(f"compiling the replay of {frames} frames (once for every setting)", args.quiet):
        jax.block_until_ready(replay_jit(*first))
    seconds["timed_replay_compile"] = time.perf_counter() - t
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(settings) * args.repeat, unit="replay", desc=f"replaying each setting {args.repeat} x")
    timing, own = [], []
    for i, (b, pe) in enumerate(zip(budgets, errors)):
        inputs = (s.model, s.state, frame_inputs(cams, pe, s.config), b)
        times, out = [], None
        for _ in range(args.repeat):
            t = time.perf_counter()
            out = jax.block_until_ready(replay_jit(*inputs)[1])
            times.append(time.perf_counter() - t)
            if bar is not None:
                bar.update(1)
        got = finish_stats(jax.device_get(out.to_raw()))
        own.append(got)
        if runs is not None and (set(got) != set(runs[i]) or any(not np.array_equal(got[k], runs[i][k]) for k in got)):
            mismatched.append(i)
        ms = [1000.0 * x / max(frames, 1) for x in times]
        timing.append((float(np.median(ms)), min(ms), max(ms)))
    if bar is not None:
        bar.close()
    seconds["timed_replays"] = time.perf_counter() - t
    return (runs if runs is not None else own), timing, mismatched, seconds


def run(args: argparse.Namespace) -> int:
    if args.geometry_mb is None:
        args.geometry_mb = ",".join(f"{x:g}" for x in DEMO_SWEEP_GEOMETRY_MB) if args.scene is None else \
            f"{SAMPLE_GEOMETRY_MB:g}"  # fmt: skip
    validate(args, lists=True)
    cut_at = _cuts(args.cut)
    claim_out_dir("--out", args.out, OUTPUTS, [args.scene, args.path], create=False)
    path = chosen_path(args)  # before JAX and the scene: a bad path or index fails at once
    settings, shown = settings_of(args)
    # The static settings: the largest of each list sets its capacity and default.
    config = streaming_config(args, geometry_mb=max(args.geometry_mb), transfer_mb=max(args.transfer_mb),
                              max_loads=max(args.max_loads), age_threshold=max(args.age_threshold))  # fmt: skip

    import numpy as np

    from ..analysis import table
    from .common import backend

    t0 = time.perf_counter()
    scene = load_scene(args.scene, lod_config(args), demo_unique=True)
    check_budgets_bind(scene, config, args.geometry_mb, args.transfer_mb)
    path = path if path is not None else scene_path(scene)
    for at in cut_at:
        path = path.cut(at, 0)
    cams = cameras(path, scene, args)
    cuts = path.cut_frames(args.frames)
    used = backend()
    print(
        f"jaxstream sweep: {plural(scene.num_instances, 'instance')} of "
        f"{plural(scene.num_geometries, 'geometry', 'geometries')} ({scene.total_triangles:,} triangles), "
        f"{args.frames} frames, {plural(len(settings), 'setting')}" + (f", camera cuts at frames {cuts}" if cuts else "")
        + f"; backend {used}", flush=True
    )  # fmt: skip
    failures = {}
    if args.ray is not None:
        runs, failures, seconds = _sweep_on_ray(scene, settings, cams, config, args)
        timing, mismatched = [(math.nan, math.nan, math.nan)] * len(settings), []
        kept = [i for i in range(len(settings)) if i not in failures]
        if not kept:
            raise ValueError(f"no setting could run on Ray: {failures[min(failures)]}")
        runs, shown = [runs[i] for i in kept], [shown[i] for i in kept]
    else:
        runs, timing, mismatched, seconds = _sweep_and_time(scene, settings, cams, config, args)
    cols = table(runs, shown, cuts=cuts, ms_per_frame=[m for m, _, _ in timing][: len(runs)])
    names = list(cols.keys()) if isinstance(cols, dict) else list(cols.columns)
    rows = [{k: _plain(cols[k][i]) for k in names} for i in range(len(runs))]
    for row, run_, (_, low, high) in zip(rows, runs, timing):
        row["ms_per_frame_min"] = _plain(low)
        row["ms_per_frame_max"] = _plain(high)
        row["geometry_bound_frames"] = int(np.sum(np.asarray(run_["load_fail_storage"]) > 0))
        row["transfer_bound_frames"] = int(np.sum(np.asarray(run_["load_fail_transfer"]) > 0))
    out = claim_out_dir("--out", args.out, OUTPUTS, [args.scene, args.path])
    buffer = io.StringIO(newline="")
    w = csv.DictWriter(buffer, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(out / "sweep.csv", buffer.getvalue())
    info = {
        "scene": args.scene or "demo",
        "frames": args.frames,
        "camera_cut_frames": cuts,
        "settings": len(settings),
        "backend": used,
        "lod_error_metric": args.error_metric,
        "effects": {
            "latency_frames": args.latency,
            "task_model": args.task_model,
            "request_order": args.request_order,
            "async_transfer": args.async_transfer,
            "adaptive_error": args.adaptive_error,
            "culling": args.culling,
            "occlusion": args.occlusion,
            "two_pass": args.two_pass,
            "ray_tracing": args.ray_tracing,
        },
        "timed_replays_per_setting": 0 if args.no_timing or args.ray is not None else args.repeat,
        "vmapped_sweep_seconds": seconds.get("sweep"),
        "timed_replay_compile_seconds": seconds.get("timed_replay_compile"),
        "timed_replays_seconds": seconds.get("timed_replays"),
        "timed_replays_differing_from_sweep": mismatched,
        "ray": None if args.ray is None else {"address": args.ray or "local", **seconds.get("ray", {})},
        "failed_settings": {str(i): why for i, why in failures.items()},
        "budgets": bound_report(rows, shown),
    }
    write_text_atomic(out / "sweep.json", json.dumps({"info": info, "rows": rows}, indent=2))
    from .sweep_plot import plot_sweep

    why_not = plot_sweep(rows, shown, out / "accuracy.png")
    for line in table_lines(rows, shown):
        print(line)
    for line in bound_lines(info["budgets"]):
        print(line)
    for i, why in failures.items():
        print(f"jaxstream sweep: setting {i} failed: {why}", file=sys.stderr)
    if args.ray is not None:
        print("not timed on Ray (ms/frame empty): time settings with a local sweep")
    if mismatched:
        print(f"jaxstream sweep: warning: timed replays of settings {mismatched} differ from the sweep", file=sys.stderr)
    print(f"{len(settings)} settings x {args.frames} frames in {time.perf_counter() - t0:.1f} s on {used} "
          "(scene, compiles and timing included)")  # fmt: skip
    print(f"results: {out}/sweep.csv, {out}/sweep.json" + (f", {out}/accuracy.png" if why_not is None else f" (no accuracy.png: {why_not})"))
    return 1 if failures else 0


def _sweep_on_ray(scene, settings, cams, config, args):
    """The settings on Ray (`jaxstream.distributed.ray_sweep`): the rows of a local sweep, bit
    for bit and in order; (runs with None for a failed setting, {setting: why}, seconds)."""
    from ..distributed import ray_sweep

    result = ray_sweep(scene, settings, cams, config, address=args.ray or None, num_cpus=args.ray_cpus,
                       batch_size=args.ray_batch, resume_dir=args.resume, progress=not args.quiet,
                       gpus_per_task=args.gpus_per_task, max_retries=args.max_retries)  # fmt: skip
    info = dict(tasks=result.tasks, batch_size=result.batch_size, resumed=result.resumed, computed=result.computed,
                workers=result.workers, seconds=result.seconds)  # fmt: skip
    if not args.quiet:
        print(f"Ray: {result.computed} settings computed in {result.tasks} tasks of {result.batch_size}, "
              f"{result.resumed} resumed, on {', '.join(f'{w} ({n})' for w, n in result.workers.items()) or 'none'}")  # fmt: skip
    return result.runs, dict(result.failures), {"ray": info}


def _plain(v):
    """A table cell as a JSON/CSV value: ints stay ints, NaN becomes None."""
    if hasattr(v, "item"):
        v = v.item()
    if isinstance(v, float) and math.isnan(v):
        return None
    return v


def budget_columns(shown: list[dict]) -> list[str]:
    """The setting columns that vary, but pixel error (all of them when none does)."""
    return [k for k in shown[0] if k != "pixel_error" and len({s[k] for s in shown}) > 1]


def bound_report(rows: list[dict], shown: list[dict]) -> list[dict]:
    """Per geometry and transfer budget of the grid: in how many of its settings it bound (on
    any frame), and the peak memory or mean transfer those settings reached."""
    report = []
    for key, frames_key, use_key in (("geometry_mb", "geometry_bound_frames", "resident_mib_peak"),
                                     ("transfer_mb", "transfer_bound_frames", "transfer_mib_per_frame")):  # fmt: skip
        for value in sorted({s[key] for s in shown}):
            idx = [i for i, s in enumerate(shown) if s[key] == value]
            bound = [i for i in idx if rows[i][frames_key] > 0]
            report.append(dict(budget=key, value=value, settings=len(idx), bound_settings=len(bound),
                               most_bound_frames=max(rows[i][frames_key] for i in idx),
                               peak_use=max(rows[i][use_key] for i in idx)))  # fmt: skip
    return report


def bound_lines(report: list[dict]) -> list[str]:
    lines = []
    for r in report:
        what = "geometry budget" if r["budget"] == "geometry_mb" else "transfer budget"
        unit = "MiB" if r["budget"] == "geometry_mb" else "MiB per frame"
        use = (f"peak use {r['peak_use']:.2f} MiB" if r["budget"] == "geometry_mb"
               else f"at most {r['peak_use']:.3f} MiB per frame on average")  # fmt: skip
        if r["bound_settings"]:
            lines.append(f"{what} {r['value']:g} {unit}: bound in {r['bound_settings']} of {r['settings']} settings "
                         f"(on up to {r['most_bound_frames']} frames; {use})")  # fmt: skip
        else:
            lines.append(f"{what} {r['value']:g} {unit}: never bound ({use}): a larger one changes nothing")
    return lines


def _ms(row) -> str:
    m, low, high = row.get("ms_per_frame"), row.get("ms_per_frame_min"), row.get("ms_per_frame_max")
    if m is None:
        return "-"
    return f"{m:.3f} [{low:.3f}-{high:.3f}]" if high is not None and high > low else f"{m:.3f}"


def table_lines(rows: list[dict], shown: list[dict]) -> list[str]:
    """The printed table: settings, then settled error against the target, frames to settle,
    memory, transfer, ms per frame (median [least-most]), then the transients' worst error."""

    def fmt(f):
        return lambda r, k: "-" if r.get(k) is None else f.format(r[k])

    heads = [(k, k.replace("_", " "), fmt("{:g}")) for k in ["pixel_error", *budget_columns(shown)]] + [
        ("error_complete_max_px", "settled err px", fmt("{:.3f}")),
        ("settle_start_frames", "settle", fmt("{:d}")),
        ("resident_mib_peak", "peak MiB", fmt("{:.2f}")),
        ("geometry_bound_frames", "geo bound", fmt("{:d}")),
        ("transfer_mib_per_frame", "MiB/frame", fmt("{:.3f}")),
        ("ms_per_frame", "ms/frame [spread]", lambda r, k: _ms(r)),
        ("error_max_px", "transient worst px", fmt("{:.3f}")),
        ("frames_missing_detail", "stand-in frames", fmt("{:d}")),
    ]
    if rows and rows[0].get("settle_cut_frames_max") is not None:
        heads.insert(len(heads) - 6, ("settle_cut_frames_max", "settle cut", fmt("{:.0f}")))
    cells = [[f(r, k) for k, _, f in heads] for r in rows]
    widths = [max(len(h), *(len(c[j]) for c in cells)) for j, (_, h, _) in enumerate(heads)]
    lines = ["  ".join(h.rjust(w) for (_, h, _), w in zip(heads, widths))]
    lines += ["  ".join(x.rjust(w) for x, w in zip(c, widths)) for c in cells]
    lines.append("settled err: the worst error on frames that drew no coarser stand-in (what the target delivers "
                 "once streaming caught up); transient worst: the worst of any frame, the first frames' included")  # fmt: skip
    return lines
