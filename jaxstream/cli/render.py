"""`jaxstream render`: a PNG of one frame of a replay (or of the all-resident cut with
--preloaded), drawn through the `Streamer`'s public API (`step`, `render`)."""

from __future__ import annotations

import argparse
import time

from .common import (
    cameras,
    backend,
    check_budgets_bind,
    chosen_path,
    geometry_mb,
    load_scene,
    lod_config,
    scene_path,
    streaming_config,
)
from .options import Help, build_options, camera_options, path_options, streaming_options, validate
from .outputs import claim_out_dir
from .pictures import check_modes, picture_size, step_compiled

__all__ = ["add_parser", "run"]


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "render",
        help="a PNG of one frame of a replay (or of the all-resident cut with --preloaded)",
        description="Replay the camera path up to --frame and draw that frame: the rendered clusters' real "
        "triangles, rasterised in JAX (CPU or GPU), coloured by --mode, with a legend.",
        formatter_class=Help,
    )
    p.add_argument("scene", nargs="?", help="mesh or scene file, or a saved .lod.npz asset (default: the demo scene)")
    p.add_argument("--frame", type=int, default=120, metavar="K", help="which frame of the replay to draw, from 0")
    p.add_argument("--out", default="jaxstream_out", metavar="DIR", help="folder for the PNG files (as replay's)")
    p.add_argument("--mode", default="lod", metavar="MODE",
                   help="colour mode: lod, cluster, group, instance, residency, error; several separated by "
                   "commas, or all")  # fmt: skip
    p.add_argument("--preloaded", action="store_true",
                   help="draw the all-resident cut of that frame's camera (no streaming)")  # fmt: skip
    p.add_argument("--picture-scale", type=float, default=0.5, metavar="F",
                   help="picture size as a fraction of --width x --height (the LoD is chosen for the full size)")  # fmt: skip
    p.add_argument("--cull-backfaces", action="store_true", help="do not draw triangles seen from behind")
    path_options(p)
    camera_options(p, 240)
    streaming_options(p)
    build_options(p, rebuild=False)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    modes = check_modes(args.mode)
    validate(args)  # (fills --width and --height from --view first)
    size = picture_size(args)
    tag = "_preloaded" if args.preloaded else ""
    names = [f"frame_{args.frame:04d}_{mode}{tag}.png" for mode in modes]
    inputs = [args.scene, args.path]
    claim_out_dir("--out", args.out, names, inputs, create=False)
    path = chosen_path(args)

    from ..render import render_frame, save_png

    scene = load_scene(args.scene, lod_config(args), demo_unique=True)
    config = None if args.preloaded else streaming_config(args)
    if config is not None:
        check_budgets_bind(scene, config, [geometry_mb(args)], [args.transfer_mb])
    path = path if path is not None else scene_path(scene)
    cams = cameras(path, scene, args)
    cam = cams[args.frame]
    out = claim_out_dir("--out", args.out, names, inputs)
    t0 = time.perf_counter()
    what = "the all-resident cut" if args.preloaded else "streamed"
    print(f"jaxstream render: frame {args.frame} of {args.frames} ({what}), {size['width']} x {size['height']} "
          f"pixels, backend {backend()}")  # fmt: skip
    if args.preloaded:
        from ..runtime import render_preloaded

        rl = render_preloaded(scene, cam, args.pixel_error, culling=args.culling, culling_bounds=args.culling_bounds,
                              occlusion=args.occlusion, two_pass=args.two_pass)  # fmt: skip
        draw = lambda mode: render_frame(  # noqa: E731
            scene, cam, rl, mode=mode, pixel_error=args.pixel_error, cull_backfaces=args.cull_backfaces,
            title=f"frame {args.frame}, all resident, colour: {mode}", **size,
        )  # fmt: skip
        note = f"{len(rl):,} clusters"
    else:
        from ..host.streamer import Streamer

        st = Streamer(scene, config)
        step_compiled(st, cams[: args.frame + 1], args.pixel_error, args.quiet, "replay")
        stats = st.last_stats
        draw = lambda mode: st.render(mode, cull_backfaces=args.cull_backfaces, **size)  # noqa: E731
        note = (f"{stats['rendered_clusters']:,} clusters, {stats['forced_clusters']:,} forced stand-ins, "
                f"geometry {stats['geometry_used_bytes'] / (1 << 20):.2f} MiB")  # fmt: skip
    for mode, name in zip(modes, names):
        file = save_png(out / name, draw(mode))
        print(f"  {mode:<9}  {file}")
    print(f"frame {args.frame}: {note}; {time.perf_counter() - t0:.1f} s (compiling included)")
    return 0
