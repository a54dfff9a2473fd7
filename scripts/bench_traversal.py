"""Benchmark the preloaded traversal: JAX (this backend) beside hand-written vectorised NumPy.

    python scripts/bench_traversal.py               # measure on the default JAX backend
    python scripts/bench_traversal.py --report      # only re-render docs/traversal.md

Each run writes docs/traversal_<backend>.json; the page docs/traversal.md is rendered from
every such file present (so CPU and GPU runs made on different machines sit side by side).
Assets are built once and cached in .bench_cache/ (carry that folder to a GPU machine).

Scenes (the issue's): (a) one instance of a 100k-triangle asset, (b) 64 unique copies,
(c) 4,096 instances of 16 unique copies; plus scaling series (far and near instances added
to (c)), a far instance of a big versus a small asset, and the flat rule (every group of
every instance tested, no hierarchy) at 45,000 instances.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import bench_scenes as S  # noqa: E402
import benchpage as bp  # noqa: E402
import jaxstream as js  # noqa: E402
from jaxstream.reference import traverse_vectorized  # noqa: E402
from jaxstream.runtime import (  # noqa: E402
    RuntimeConfig,
    make_workspace,
    preloaded_frame,
    readback,
    scene_arrays,
    scene_shape,
    view_of,
)
from jaxstream.runtime.metric import coarse_enough  # noqa: E402


def timed(fn, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


NUMPY = True  # run the NumPy yardstick beside JAX
CHUNKS = None  # (node_chunk, node_chunk_small, group_chunk, group_chunk_small), set from --chunks


def runtime_config() -> RuntimeConfig:
    if CHUNKS is None:
        return RuntimeConfig()
    a, b, c, d = CHUNKS
    return RuntimeConfig(node_chunk=a, node_chunk_small=b, group_chunk=c, group_chunk_small=d)


def bench_scene(name: str, scene: js.Scene, cam: js.Camera, repeat: int, numpy: bool = True) -> dict:
    config = runtime_config()
    arrays = scene_arrays(scene)
    shape = scene_shape(scene)
    view = view_of(cam)
    work = make_workspace(arrays, config)
    t = time.perf_counter()
    compiled = preloaded_frame.lower(arrays, view, work, config, shape).compile()
    compile_s = time.perf_counter() - t
    state = {"work": work}

    def frame():
        result, state["work"] = compiled(arrays, view, state["work"])
        jax.block_until_ready(result)
        return result

    stats = readback(frame())
    frame()
    jax_s = timed(frame, repeat)
    row = {
        "scene": name,
        "instances": scene.num_instances,
        "geometries": scene.num_geometries,
        "compile_s": compile_s,
        "jax_ms": jax_s * 1e3,
        "rendered_clusters": stats["rendered_clusters"],
        "traversal_items": stats["traversal_items"],
        "traversed_groups": stats["traversed_groups"],
        "overflow": stats["error_bits"] != 0,
    }
    if numpy and NUMPY:
        arrays_np = scene_arrays(scene, to_device=False)
        eye, thr = cam.position, cam.threshold(1.0)
        inst, _ = traverse_vectorized(arrays_np, eye, thr, cam.near)
        row["numpy_ms"] = timed(lambda: traverse_vectorized(arrays_np, eye, thr, cam.near), max(2, repeat // 3)) * 1e3
        row["numpy_matches"] = bool(inst.size == stats["rendered_clusters"]) or row["overflow"]
    return row


def flat_rule_ms(scene: js.Scene, cam: js.Camera, repeat: int) -> tuple[float, int]:
    """Every group and cluster of every instance tested directly (no hierarchy), in JAX."""
    arrays = scene_arrays(scene)
    view = view_of(cam)
    offsets = np.asarray(arrays.geometry_group_offset)
    sizes = np.diff(np.concatenate([offsets, [arrays.num_groups]]))
    assert np.all(sizes == sizes[0]), "flat rule bench assumes equal geometries"
    g_per = int(sizes[0])
    c_off = np.asarray(arrays.geometry_cluster_offset)
    c_per = int(np.diff(np.concatenate([c_off, [arrays.num_clusters]]))[0])

    @jax.jit
    def flat(arrays, view):
        def one(i):
            geo = arrays.instance_geometry[i]
            groups = arrays.geometry_group_offset[geo] + jnp.arange(g_per)
            clusters = arrays.geometry_cluster_offset[geo] + jnp.arange(c_per)
            t, s = arrays.instance_transform[i], arrays.instance_scale[i]
            gm = arrays.group_metric[groups]
            ok = coarse_enough(gm[:, :4], gm[:, 4], view.eye, t, s, view.threshold, view.near, view.error_scale, view.zero)
            link = arrays.cluster_link[clusters]
            cl_group = jnp.searchsorted(arrays.group_link[groups, 0], clusters, side="right") - 1
            gen = link[:, 0]
            gmm = arrays.group_metric[jnp.maximum(gen, 0)]
            gen_ok = coarse_enough(gmm[:, :4], gmm[:, 4], view.eye, t, s, view.threshold, view.near, view.error_scale, view.zero)
            render = ok[cl_group] & ((gen < 0) | ~gen_ok)
            return jnp.sum(render, dtype=jnp.int32)

        return jnp.sum(jax.lax.map(one, jnp.arange(arrays.instance_geometry.shape[0]), batch_size=64))

    count = int(flat(arrays, view))
    return timed(lambda: jax.block_until_ready(flat(arrays, view)), repeat) * 1e3, count


def run(args) -> dict:
    c = runtime_config().resolved()
    info = bp.machine()
    info["chunks"] = [c.node_chunk, c.node_chunk_small, c.group_chunk, c.group_chunk_small]
    print(info)
    big = S.demo()
    small = S.asset("demo10k", 10_000)
    huge = S.asset("demo10m", 10_000_000, build=False)
    rows = []
    base = S.get_all("abc", big)
    for b in base:
        rows.append(bench_scene(b.name, b.scene, b.view, args.repeat))
        print(rows[-1])
    scene_c, cam_c = base[2].scene, base[2].view

    # Scaling: instances added far away (a grid 25 scene diagonals out) versus near ones
    # (the grid extended at the same density around the camera's view).
    scaling = []
    series = [("far", S.far_series(4096 * k, big)) for k in args.far_steps]
    series += [("near", S.near_series(4096 * k, big)) for k in args.near_steps if k]
    for kind, b in series:
        row = bench_scene(b.name, b.scene, b.view, args.repeat, numpy=not args.quick)
        row["added"], row["kind"] = b.scene.num_instances - 4096, kind
        scaling.append(row)
        print(row)

    # A far instance of a big asset versus a small one: 4096 far instances of each.
    per_far = {}
    for label, a in (("10k", small), ("100k", big), ("10M", huge)):
        if a is None:
            continue
        far = S.far_grid([a], 4096, scene_c, S.SPACING)
        one = S.far_grid([a], 1, scene_c, S.SPACING)
        t_many = bench_scene("far " + label, far, cam_c, args.repeat, numpy=False)["jax_ms"]
        t_one = bench_scene("far1 " + label, one, cam_c, args.repeat, numpy=False)["jax_ms"]
        per_far[label] = {
            "triangles": a.num_triangles,
            "levels": a.num_levels,
            "nodes": a.num_nodes,
            "us_per_far_instance": (t_many - t_one) / 4095 * 1e3,
        }
        print(label, per_far[label])

    flat = {}
    if not args.quick:
        scene_45k = S.grid_scene([big] * 16, 45_000)
        flat = {"instances": 45_000, "views": []}
        # A view from inside the grid (heavy: millions of clusters) and one from outside it.
        for label, scale in (("inside the grid", 0.6), ("outside the grid", 2.0)):
            cam45 = S.camera_for(scene_45k, scale)
            hier = bench_scene("45k hierarchical", scene_45k, cam45, args.repeat, numpy=False)
            flat_ms, flat_count = flat_rule_ms(scene_45k, cam45, max(2, args.repeat // 3))
            flat["views"].append(
                {
                    "view": label,
                    "hierarchical_ms": hier["jax_ms"],
                    "flat_ms": flat_ms,
                    "speedup": flat_ms / hier["jax_ms"],
                    "same_count": flat_count == hier["rendered_clusters"] or hier["overflow"],
                    "rendered_clusters": hier["rendered_clusters"],
                    "overflow": hier["overflow"],
                }
            )
            print(flat["views"][-1])
    return {"info": info, "scenes": rows, "scaling": scaling, "far_instance": per_far, "flat_rule": flat,
            "radius": float(big.node_sphere[0, 3])}  # fmt: skip


def _targets(cpu: dict, gpus: list[dict]) -> list[str]:
    """The issue's targets, pass or fail, from the measured numbers."""
    by = {r["scene"]: r for r in cpu["scenes"] + cpu["scaling"]}
    rows = []

    def add(name, value, limit, ok):
        rows.append([name, value, limit, bp.verdict(ok)])

    a, b, c = by["(a) 1 instance"], by["(b) 64 unique copies"], by["(c) 4096 instances of 16"]
    add("one-instance frame on this CPU", f"{a['jax_ms']:.2f} ms", "< 2 ms", a["jax_ms"] < 2)
    for r in (b, c):
        ratio = r["jax_ms"] / r["numpy_ms"]
        add(f"JAX / NumPy, {r['scene']}", f"{ratio:.2f}x", "<= 1.3x", ratio <= 1.3)
    far = next((r for r in cpu["scaling"] if r["added"] == 40960), None)
    base = next((r for r in cpu["scaling"] if r["added"] == 0), None)
    if far and base:
        add("(c) + 10x far instances vs (c), time", f"{far['jax_ms'] / base['jax_ms']:.2f}x", "<= 6x", far["jax_ms"] / base["jax_ms"] <= 6)
    fi = cpu.get("far_instance", {})
    if "10M" in fi and "10k" in fi:
        q = fi["10M"]["us_per_far_instance"] / fi["10k"]["us_per_far_instance"]
        add("far instance of 10M vs 10k triangles", f"{q:.2f}x", "<= 2x", q <= 2)
    for v in cpu.get("flat_rule", {}).get("views", []):
        add(f"flat rule / hierarchical at 45,000 instances ({v['view']})", f"{v['speedup']:.1f}x", ">= 8x", v["speedup"] >= 8)
    comp = max(r["compile_s"] for r in cpu["scenes"])
    add("first-frame compile on this CPU", f"{comp:.1f} s", "< 10 s", comp < 10)
    default = [g for g in gpus if g["info"].get("chunks") == [65536, 4096, 16384, 1024]]
    if default:  # the newest run at the GPU's default chunks
        newest = max(default, key=lambda g: str(g["info"].get("date", "")))
        g = {r["scene"]: r for r in newest["scenes"] + newest["scaling"]}
        gc = g["(c) 4096 instances of 16"]
        add(f"GPU frame of (c), {newest['info']['device_kind']} ({newest['info'].get('code', 'code unrecorded')})",
            f"{gc['jax_ms']:.2f} ms", "< 1 ms", gc["jax_ms"] < 1)  # fmt: skip
        add("GPU vs this CPU, (c)", f"{c['jax_ms'] / gc['jax_ms']:.0f}x", ">= 8x", c["jax_ms"] / gc["jax_ms"] >= 8)
        gf = g.get("(c) + 40960 far")
        if gf and far:
            add("GPU vs this CPU, (c) + 10x far", f"{far['jax_ms'] / gf['jax_ms']:.0f}x", ">= 25x", far["jax_ms"] / gf["jax_ms"] >= 25)
    views = {v["view"]: v["speedup"] for v in cpu.get("flat_rule", {}).get("views", [])}
    note = [
        f"In this CPU run scene (c)'s view renders {c.get('rendered_clusters', 0):,} clusters at one pixel of "
        "error (the benchmarks' view, the sample's: fov 60 at its 1152 x 562 pane). "
        + ("The flat rule (every cluster of every instance tested) against the hierarchy: "
           + ", ".join(f"{x:.1f}x {k}" for k, x in views.items()) + "." if views else ""),
        "",
    ]  # fmt: skip
    return ["## Targets", ""] + bp.md_table(["target", "measured", "limit", "verdict"], rows, right=set()) + note


def render(docs: Path):
    runs = bp.load_runs(docs, "traversal")
    intro = [
        "Written by `scripts/bench_traversal.py` (`--report` re-renders it from the `docs/traversal_*.json` present). "
        "Frame time is the median after warm-up of the jitted "
        "preloaded frame (`preloaded_frame`, default capacities 2^20 items and 2^20 render clusters); "
        "compile time is measured apart (`lower().compile()`). NumPy is the hand-written hierarchical "
        "vectorised traversal (`jaxstream.reference.traverse_vectorized`) on the same machine in the "
        "same run. Assets: the procedural demo mesh at 10k, 100k and 10M triangles; the scenes are "
        "`scripts/bench_scenes.py`'s."
    ]
    out = []
    cpu = next((r for r in runs if r["info"]["backend"] == "cpu" and not r.get("tag")), None)
    gpu = [r for r in runs if r["info"]["backend"] == "gpu"]
    if cpu is not None:
        out += _targets(cpu, gpu)
    for run_ in runs:
        i = run_["info"]
        out += [f"## {i['backend'].upper()}: {bp.machine_line(i)}, chunks {i.get('chunks')}", ""]
        rows = [[r["scene"], r["instances"], f"{r['rendered_clusters']}{' (overflow)' if r['overflow'] else ''}",
                 r["traversal_items"], r["traversed_groups"], f"{r['compile_s']:.2f}", f"{r['jax_ms']:.2f}",
                 "" if r.get("numpy_ms") is None else f"{r['numpy_ms']:.2f}",
                 "" if r.get("numpy_ms") is None else f"{r['numpy_ms'] / r['jax_ms']:.2f}x"]
                for r in run_["scenes"] + run_["scaling"]]  # fmt: skip
        out += bp.md_table(["scene", "instances", "rendered clusters", "node items", "groups", "compile s", "JAX ms",
                            "NumPy ms", "NumPy / JAX"], rows)  # fmt: skip
        sc = run_["scaling"]
        base = next((r for r in sc if r["added"] == 0), None)
        if base:
            out += ["Scaling against (c) alone:", ""]
            out += [f"- {r['scene']}: {r['jax_ms'] / base['jax_ms']:.2f}x the time, "
                    f"{r['traversal_items'] / base['traversal_items']:.2f}x the node items" for r in sc if r["added"]]
            out.append("")
        if run_["far_instance"]:
            out += bp.md_table(["far instance of", "triangles", "levels", "nodes", "us per far instance"],
                               [[k, v["triangles"], v["levels"], v["nodes"], f"{v['us_per_far_instance']:.3f}"]
                                for k, v in run_["far_instance"].items()])  # fmt: skip
        if run_["flat_rule"]:
            f = run_["flat_rule"]
            for v in f.get("views", [f]):
                out.append(
                    f"- Flat rule at {f['instances']} instances, view {v.get('view', '')}: {v['flat_ms']:.1f} ms versus "
                    f"{v['hierarchical_ms']:.1f} ms hierarchical ({v['speedup']:.1f}x faster), "
                    f"{v['rendered_clusters']} clusters{' (overflow)' if v.get('overflow') else ''}, "
                    f"same cut: {v['same_count']}."
                )
            out.append("")
        if cpu is not None and run_ is not cpu:
            out += [f"Against JAX on the CPU run ({cpu['info']['cpu']}):", ""]
            out += [f"- {r['scene']}: {c['jax_ms'] / r['jax_ms']:.1f}x faster"
                    for r, c in zip(run_["scenes"] + run_["scaling"], cpu["scenes"] + cpu["scaling"]) if r["scene"] == c["scene"]]
            out.append("")
    return bp.write_page(docs, "traversal", "Traversal benchmark", intro, out, bp.sources(runs))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeat", type=int, default=9)
    p.add_argument("--report", action="store_true", help="only render docs/traversal.md from the JSON files")
    p.add_argument("--quick", action="store_true", help="skip NumPy in the scaling series and the flat rule")
    p.add_argument("--far-steps", type=int, nargs="*", default=[0, 1, 2, 5, 10])
    p.add_argument("--near-steps", type=int, nargs="*", default=[1, 2])
    p.add_argument("--docs", default=str(ROOT / "docs"))
    p.add_argument("--json", help="where to write this run's JSON (default docs/traversal_<backend><tag>.json)")
    p.add_argument("--chunks", help="node_chunk,node_chunk_small,group_chunk,group_chunk_small (default: RuntimeConfig's)")
    p.add_argument("--tag", default="", help="suffix of the JSON file name (for variants)")
    p.add_argument("--no-numpy", action="store_true", help="skip the NumPy yardstick (for GPU runs)")
    args = p.parse_args()
    global CHUNKS, NUMPY
    if args.chunks:
        CHUNKS = tuple(int(x) for x in args.chunks.split(","))
    NUMPY = not args.no_numpy
    docs = Path(args.docs)
    if not args.report:
        result = run(args)
        result["tag"] = args.tag
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=1))
        else:
            bp.save_run(docs, "traversal", result, args.tag)
    render(docs)


if __name__ == "__main__":
    main()
