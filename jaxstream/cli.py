"""The `jaxstream` command line: build, preview, replay and sweep (`sweep_cli.py`)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

__all__ = ["main"]


def _cmd_build(args: argparse.Namespace) -> int:
    from .lod import LodConfig, build_lod
    from .lod.assetio import build_lod_file, save_asset
    from .lod.procedural import demo_mesh

    config = LodConfig(
        cluster_triangles=args.cluster_triangles,
        cluster_vertices=args.cluster_vertices,
        group_clusters=args.group_clusters,
        node_width=args.node_width,
        decimation=args.decimation,
    )
    t0 = time.perf_counter()
    if args.mesh is None:
        print(f"jaxstream build: the built-in procedural mesh (a bumpy torus, {args.triangles} triangles)")
        asset = build_lod(*demo_mesh(args.triangles), config=config, progress=not args.quiet)
        default_out = Path("demo.lod.npz")
    else:
        mesh = Path(args.mesh)
        print(f"jaxstream build: {mesh}")
        asset = build_lod_file(mesh, config=config, progress=not args.quiet, rebuild=args.rebuild)
        cache = asset.build_info.get("cache")
        if cache:
            print(f"cache: {cache} ({asset.build_info.get('cache_path')})")
        default_out = Path(mesh.name + ".lod.npz")
    seconds = time.perf_counter() - t0
    report = asset.report()
    print(report.table())
    out = Path(args.out) if args.out else default_out
    save_asset(asset, out)
    print(f"built in {seconds:.2f} s; saved {out}")
    if args.json:
        Path(args.json).write_text(json.dumps(report.to_dict(), indent=2))
        print(f"report: {args.json}")
    return 0


def _load_scene(source: str | None):
    """The demo scene, a saved asset (.npz), or a mesh / scene file."""
    from .scene import Scene, demo_scene

    if source is None:
        return demo_scene()
    if source.endswith(".npz"):
        from .lod.assetio import load_asset

        return Scene.from_assets([load_asset(source)])
    return Scene.from_file(source)


def _path_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--path", help="camera path file in the sample's format (default: the scene's own path)")
    p.add_argument(
        "--path-index",
        type=int,
        metavar="N",
        help="which path of the --path file to play, counting from 0, as the sample's --runcamerapath "
        "index (a file holds one path per 'smooth' header; default 0)",
    )


def _chosen_path(args: argparse.Namespace):
    """The path that --path and --path-index choose, read and checked before any long work
    (None without --path: the scene's own path, once the scene is loaded)."""
    import warnings

    from .scene import CameraPath, CameraPathError, CameraPathWarning

    if args.path is None:
        if args.path_index is not None:
            raise ValueError("--path-index needs --path (the scene's own camera path is a single path)")
        return None
    index = 0 if args.path_index is None else args.path_index
    if index < 0:
        raise ValueError(f"--path-index must be >= 0, got {index}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CameraPathWarning)
        try:
            paths = CameraPath.load_all(args.path)
        except CameraPathError as error:
            raise ValueError(f"--path {error}") from error
    for w in caught:  # what the sample would skip without a word: one line each
        if issubclass(w.category, CameraPathWarning):
            print(f"jaxstream {args.command}: warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if index >= len(paths):
        raise ValueError(
            f"--path-index {index} is out of range: {args.path} holds {len(paths)} camera path(s) "
            f"(indices 0 to {len(paths) - 1})"
        )
    path = paths[index]
    if path.empty:
        raise ValueError(
            f"--path-index {index}: that path of {args.path} has no keyframes (a header only), "
            "so there is nothing to play"
        )
    return path


def _scene_path(scene):
    from .scene import demo_path

    return scene.default_path if scene.default_path is not None else demo_path(scene)


def _cmd_preview(args: argparse.Namespace) -> int:
    path = _chosen_path(args)  # before JAX and the scene: a bad path or index fails at once

    from .runtime import PreloadedRenderer, RuntimeConfig, readback, view_of

    scene = _load_scene(args.scene)
    path = path if path is not None else _scene_path(scene)
    config = RuntimeConfig(max_traversal_items=args.max_traversal_items, max_render_clusters=args.max_render_clusters)
    renderer = PreloadedRenderer(scene, config)
    print(
        f"jaxstream preview: {scene.num_instances} instances of {scene.num_geometries} geometries, "
        f"{args.frames} frames, pixel error {args.pixel_error}, everything resident"
    )
    print(f"{'frame':>5} {'clusters':>9} {'triangles':>11} {'items':>7} {'groups':>7} {'err max px':>10} {'err mean px':>11}  flags")
    t0 = time.perf_counter()
    for f, cam in enumerate(path.cameras(args.frames, height=args.height, width=args.width)):
        s = readback(renderer.run(view_of(cam, args.pixel_error)))
        flags = ",".join(k for k in ("traversal_overflow", "group_overflow", "render_overflow") if s[k])
        print(
            f"{f:>5} {s['rendered_clusters']:>9} {s['rendered_triangles']:>11} {s['traversal_items']:>7} "
            f"{s['traversed_groups']:>7} {s['delivered_error_max_px']:>10.3f} {s['delivered_error_mean_px']:>11.3f}  {flags}"
        )
    print(f"{args.frames} frames in {time.perf_counter() - t0:.2f} s (the first includes compiling)")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    path = _chosen_path(args)  # before JAX and the scene: a bad path or index fails at once

    import csv

    import numpy as np

    from .host.streamer import replay_chunked
    from .runtime import RuntimeConfig
    from .runtime.streaming import StreamingConfig

    if args.ray_tracing and not (args.clas_mb >= 128 and args.clas_mb % 4 == 0):
        raise ValueError(
            f"--clas-mb must be a multiple of 4 (one allocator sector, MiB) and at least 128 (the CLAS "
            f"buffer's first size), got {args.clas_mb:g}"
        )
    if args.task_model == "slots" and not 1 <= args.latency <= 3:
        raise ValueError(f"--latency {args.latency}: --task-model slots (the sample's 3 request slots) takes 1 to 3 "
                         "frames; --task-model queue takes any latency")  # fmt: skip
    config = StreamingConfig(
        geometry_bytes=int(args.geometry_mb * (1 << 20)),
        transfer_bytes_per_frame=int(args.transfer_mb * (1 << 20)),
        max_loads=args.max_loads,
        age_threshold=args.age_threshold,
        latency_frames=args.latency,
        async_transfer=args.async_transfer,
        adaptive_error=args.adaptive_error,
        task_model=args.task_model,
        request_order=args.request_order,
        runtime=RuntimeConfig(),
        ray_tracing=args.ray_tracing is not None,
        clas_scheme=args.ray_tracing or "allocator",
        clas_max_bytes=int(args.clas_mb * (1 << 20)),
    )
    scene = _load_scene(args.scene)
    path = path if path is not None else _scene_path(scene)
    cams = path.cameras(args.frames, height=args.height, width=args.width)
    print(
        f"jaxstream replay: {scene.num_instances} instances of {scene.num_geometries} geometries "
        f"({scene.total_triangles:,} triangles), {args.frames} frames, pixel error {args.pixel_error}, "
        f"geometry budget {args.geometry_mb:g} MiB"
    )
    t0 = time.perf_counter()
    hist = replay_chunked(scene, config, cams, pixel_error=args.pixel_error, progress=not args.quiet)
    seconds = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = list(hist)
    with open(out / "frames.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(keys)
        for row in zip(*(hist[k].tolist() for k in keys)):
            w.writerow(row)
    summary = replay_summary(hist, scene)
    (out / "frames.json").write_text(json.dumps({k: hist[k].tolist() for k in keys}))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    width = max(len(k) for k in summary)
    for k, v in summary.items():
        print(f"  {k:<{width}}  {v}")
    for line in warning_lines(hist):
        print(line)
    print(f"{args.frames} frames in {seconds:.1f} s (compiling included); per-frame statistics in {out}/frames.csv, .json")
    return 0


def replay_summary(hist: dict, scene) -> dict:
    """The few numbers a person wants first from a replay: what the sample's streaming panel
    shows (uses of budgets at their peak, with ray tracing the CLAS buffer and the fewest CLAS
    groups left), and on how many frames each of the sample's warnings was on."""
    import numpy as np

    from .host.streamer import WARNINGS

    forced = np.asarray(hist["forced_clusters"])
    nz = np.flatnonzero(forced > 0)
    settled = 0 if nz.size == 0 else int(nz[-1]) + 1
    summary = {
        "peak geometry MiB (active groups)": round(float(np.max(hist["geometry_bytes"])) / (1 << 20), 3),
        "peak geometry use of budget": f"{100 * float(np.max(hist['geometry_use'])):.1f} %",
        "peak resident groups": int(np.max(hist["resident_groups"])),
        "peak resident triangles": int(np.max(hist["resident_triangles"])),
        "loads served / requested": f"{int(np.sum(hist['loads_served']))} / {int(np.sum(hist['loads_requested']))}",
        "unloads served / requested": f"{int(np.sum(hist['unloads_served']))} / {int(np.sum(hist['unloads_requested']))}",
        "load failures (transfer, storage, groups, clusters)": ", ".join(
            str(int(np.sum(hist[f"load_fail_{c}"]))) for c in ("transfer", "storage", "groups", "clusters")
        ),
        "frames until the detail settled": settled if settled < forced.size else "never (still missing detail at the end)",
        "worst delivered error px": round(float(np.max(hist["delivered_error_max_px"])), 3),
        "mean rendered triangles": int(np.mean(hist["rendered_triangles"])),
    }
    if "clas_use" in hist:  # ray tracing
        left = np.asarray(hist["clas_max_sized_left"])
        worst = int(np.argmin(hist["clas_groups_left_fraction"]))  # the frame nearest the warning
        summary["peak CLAS MiB (allocated)"] = round(float(np.max(hist["clas_allocated_bytes"])) / (1 << 20), 3)
        summary["peak CLAS use of budget"] = f"{100 * float(np.max(hist['clas_use'])):.1f} %"
        share = 100 * float(hist["clas_groups_left_fraction"][worst])
        summary["fewest CLAS groups left"] = f"{int(left[worst])} ({share:.1f} % of the buffer's)"
        summary["CLAS load failures"] = int(np.sum(hist["load_fail_clas"]))
    for key, message in WARNINGS.items():
        if key in hist:
            summary[f"frames warning: {message}"] = int(np.sum(hist[key]))
    return summary


def warning_lines(hist: dict) -> list[str]:
    """One line per warning of the sample that was on during the replay, as its viewport words
    it, with the frames it was on."""
    import numpy as np

    from .host.streamer import WARNINGS

    lines = []
    for key, message in WARNINGS.items():
        on = np.flatnonzero(np.asarray(hist.get(key, ())))
        if on.size:
            frames = len(hist[key])
            lines.append(f"WARNING: Streaming: {message}: on {on.size} of {frames} frames (first at frame {int(on[0])})")
    return lines


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxstream",
        description="Simulate cluster level-of-detail streaming (vk_lod_clusters) end to end.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    b = sub.add_parser("build", help="build a cluster LoD asset from a mesh and print its per-level report")
    b.add_argument("mesh", nargs="?", help="OBJ, PLY, STL, OFF, GLB or GLTF file (default: the built-in procedural mesh)")
    b.add_argument("--out", help="where to save the asset (default: ./<mesh>.lod.npz, or ./demo.lod.npz)")
    b.add_argument("--triangles", type=int, default=100_000, help="size of the procedural mesh (default 100000)")
    b.add_argument("--cluster-triangles", type=int, default=128)
    b.add_argument("--cluster-vertices", type=int, default=128)
    b.add_argument("--group-clusters", type=int, default=32)
    b.add_argument("--node-width", type=int, default=8)
    b.add_argument("--decimation", type=float, default=0.5)
    b.add_argument("--rebuild", action="store_true", help="ignore a cached build of the mesh file")
    b.add_argument("--json", help="also write the report as JSON to this file")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(run=_cmd_build)

    p = sub.add_parser("preview", help="replay a camera path with everything resident (no streaming) and print each frame")
    p.add_argument("scene", nargs="?", help="mesh or scene file, or a saved .lod.npz asset (default: the demo scene)")
    _path_options(p)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--pixel-error", type=float, default=1.0)
    p.add_argument("--height", type=int, default=1080)
    p.add_argument("--width", type=int, default=1920)
    p.add_argument("--max-traversal-items", type=int, default=1 << 20)
    p.add_argument("--max-render-clusters", type=int, default=1 << 20)
    p.set_defaults(run=_cmd_preview)

    r = sub.add_parser("replay", help="stream a camera path through a scene under budgets (the main job)")
    r.add_argument("scene", nargs="?", help="mesh or scene file, or a saved .lod.npz asset (default: the demo scene)")
    _path_options(r)
    r.add_argument("--frames", type=int, default=240)
    r.add_argument("--out", default="jaxstream_out", help="folder for frames.csv, frames.json, summary.json")
    r.add_argument("--pixel-error", type=float, default=1.0)
    r.add_argument("--geometry-mb", type=float, default=2048.0, help="geometry storage budget (default 2 GiB)")
    r.add_argument("--transfer-mb", type=float, default=32.0, help="upload budget per frame (default 32 MiB)")
    r.add_argument("--max-loads", type=int, default=128)
    r.add_argument("--age-threshold", type=int, default=16)
    r.add_argument("--latency", type=int, default=2, help="frames between a request and the host reading it")
    r.add_argument("--async-transfer", action="store_true")
    r.add_argument("--task-model", choices=("slots", "queue"), default="slots",
                   help="update tasks: the sample's 3 slots per kind and its stalls (default), or a FIFO of 3")  # fmt: skip
    r.add_argument("--request-order", choices=("chunks", "bfs"), default="chunks",
                   help="load list order: the sample's warp chunks, modelled (default), or traversal order")  # fmt: skip
    r.add_argument("--adaptive-error", action="store_true")
    r.add_argument("--ray-tracing", choices=("allocator", "compaction"),
                   help="also simulate the CLAS memory of ray tracing, with this scheme (default: raster only)")  # fmt: skip
    r.add_argument("--clas-mb", type=float, default=2048.0, help="CLAS budget with --ray-tracing (default 2 GiB)")
    r.add_argument("--height", type=int, default=1080)
    r.add_argument("--width", type=int, default=1920)
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(run=_cmd_replay)

    from .sweep_cli import add_parser as add_sweep

    add_sweep(sub, _path_options)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (ValueError, OSError) as error:
        # Bad input gets one clear line, not a traceback (docs/design.md).
        print(f"jaxstream {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
