"""Frustum culling side by side: off, bounding spheres, and the sample's boxes, while streaming.

    python scripts/bench_culling.py                 # measure on the default JAX backend
    python scripts/bench_culling.py --frames 60     # shorter paths
    python scripts/bench_culling.py --report        # only re-render docs/culling.md

Each run writes docs/culling_<backend>.json; docs/culling.md is rendered from every such file
present, through scripts/benchpage.py as the other benchmark pages are. The asset is the
cached 100k-triangle demo asset (.bench_cache/, shared with the other benchmarks).

Scenes: (b) 64 unique copies and (c) 4,096 instances of 16 copies along their flythroughs
(`bench_scenes`), and a city-like grid of `--city` unique copies (default 144) seen from
street level: a path down the middle street, a turn at the crossing and along the cross
street, so that most of the city is out of view at every frame. Each scene is replayed under
the benchmarks' streaming configuration (the sample's rules, 1 pixel, the sample's view) with
culling off, with spheres (`culling_bounds="spheres"`) and with boxes (the default). Per
setting: rendered triangles (median over the frames), resident geometry (the end and the
peak), loads served, bytes transferred (totals), and the replay's time per frame (a compiled
`jaxstream.replay` timed after one call that compiles; median of `--repeat`).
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
import benchpage as bp  # noqa: E402  (the page writer every benchmark shares)
import jaxstream as js  # noqa: E402
from jaxstream.scene import Keyframe  # noqa: E402

SETTINGS = {  # label -> StreamingConfig changes
    "off": {},
    "spheres": {"culling": True, "culling_bounds": "spheres"},
    "boxes": {"culling": True, "culling_bounds": "boxes"},
    "occlusion": {"culling": True, "occlusion": True},
}
MIB = 1 << 20


def city(big, n: int) -> js.Scene:
    """`n` unique copies of the asset on a square grid (the streets between them)."""
    scene = js.Scene.grid(big, n, unique=True, spacing=S.SPACING)
    return scene


def street_path(scene: js.Scene) -> js.CameraPath:
    """Street level: down the street between the two middle rows, then turning at the middle
    crossing and along the cross street, eyes at a third of a copy's height."""
    lo, hi = scene.bounds()
    c = (lo + hi) / 2
    y = lo[1] + (hi[1] - lo[1]) / 3
    half = S.SPACING / 2
    z = c[2] + (half if round((hi[2] - lo[2]) / S.SPACING) % 2 == 0 else 0.0)  # a street, not a row
    x = c[0] + (half if round((hi[0] - lo[0]) / S.SPACING) % 2 == 0 else 0.0)
    keys = [
        ((lo[0] - S.SPACING, y, z), (lo[0], y, z)),
        ((x - S.SPACING, y, z), (x, y, z)),
        ((x, y, z), (x + S.SPACING, y, z + S.SPACING)),
        ((x, y, z + S.SPACING), (x, y, z + 2 * S.SPACING)),
        ((x, y, hi[2] + S.SPACING), (x, y, hi[2] + 2 * S.SPACING)),
    ]
    frames = tuple(Keyframe(e, t, (0.0, 1.0, 0.0), 60.0) for e, t in keys)
    path = js.CameraPath(frames, smooth=True, loop=False, duration=20.0)
    near, far = S.clip_planes(scene)
    return path.replace(near=near, far=far)


def scenes(big, n_city: int):
    out = []
    for key in ("b", "c"):
        b = S.get(key, big)
        out.append((b.name, b.scene, b.path))
    sc = city(big, n_city)
    out.append((f"city: {n_city} unique copies, street level", sc, street_path(sc)))
    return out


def measure(scene, cams, changes: dict, repeat: int) -> dict:
    config = S.config(**changes)
    t = time.perf_counter()
    h = js.replay(scene, config, cams)
    first = time.perf_counter() - t
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        h = js.replay(scene, config, cams)
        times.append(time.perf_counter() - t)
    n = len(cams)
    return {
        "rendered_triangles_median": float(np.median(h["rendered_triangles"])),
        "resident_end_mib": float(h["geometry_used_bytes"][-1] / MIB),
        "resident_peak_mib": float(h["geometry_used_bytes"].max() / MIB),
        "loads": int(h["loads_served"].sum()),
        "transfer_mib": float(h["transfer_bytes"].sum() / MIB),
        "ms_per_frame": float(np.median(times) / n * 1e3),
        "ms_per_frame_runs": [x / n * 1e3 for x in times],
        "first_call_s": first,
        "error_bits": int(np.bitwise_or.reduce(h["error_bits"])),
    }


def run(args) -> dict:
    big = S.demo()
    data = {"info": {**bp.machine(), "frames": args.frames, "repeat": args.repeat, "city": args.city}, "scenes": []}
    for name, scene, path in scenes(big, args.city):
        cams = path.cameras(args.frames)
        rows = {}
        for label, changes in SETTINGS.items():
            if args.settings and label not in args.settings.split(","):
                continue
            rows[label] = measure(scene, cams, changes, args.repeat)
            r = rows[label]
            print(f"{name} / {label}: {r['rendered_triangles_median']:,.0f} triangles, {r['resident_peak_mib']:.1f} MiB peak, "
                  f"{r['loads']} loads, {r['ms_per_frame']:.2f} ms/frame", flush=True)  # fmt: skip
        data["scenes"].append({"name": name, "instances": scene.num_instances, "geometries": scene.num_geometries,
                               "settings": rows})  # fmt: skip
    return data


def _section(r: dict) -> list[str]:
    i = r["info"]
    out = [f"## {i['backend'].upper()}: {bp.machine_line(i)}", "",
           f"{i['frames']} frames a scene; time per frame: median of {i['repeat']} compiled replays.", ""]  # fmt: skip
    for s in r["scenes"]:
        rows = []
        off = s["settings"]["off"]
        for label, x in s["settings"].items():
            ratio = lambda k: "" if label == "off" or not off[k] else f" ({x[k] / off[k]:.2f}x)"  # noqa: E731
            rows.append([label, f"{x['rendered_triangles_median']:,.0f}{ratio('rendered_triangles_median')}",
                         f"{x['resident_end_mib']:.1f} / {x['resident_peak_mib']:.1f}{ratio('resident_peak_mib')}",
                         f"{x['loads']:,}{ratio('loads')}", f"{x['transfer_mib']:.1f}{ratio('transfer_mib')}",
                         f"{x['ms_per_frame']:.2f}{ratio('ms_per_frame')}"])  # fmt: skip
        out += [f"**{s['name']}** ({s['instances']:,} instances of {s['geometries']:,} geometries)", ""]
        out += bp.md_table(["culling", "rendered triangles (median)", "resident MiB (end / peak)", "loads",
                            "transfer MiB", "ms per frame"], rows, right={1, 2, 3, 4, 5})  # fmt: skip
    return out


def render(docs: Path):
    runs = bp.load_runs(docs, "culling")
    intro = [
        "Written by `scripts/bench_culling.py` (`--report` re-renders it from the `docs/culling_*.json` present). "
        "Frustum culling while streaming, side by side in one run: off, bounding spheres against the frustum's "
        "six planes (`StreamingConfig(culling=True, culling_bounds=\"spheres\")`, jaxstream's earlier test) and "
        "the sample's test of axis-aligned boxes by their 8 projected corners (`culling_bounds=\"boxes\"`, the "
        "default when culling), every frame culled with the previous frame's view-projection as the sample does "
        "([streaming_model.md](streaming_model.md#culling) states the rules). The scenes: (b) 64 unique copies "
        "and (c) 4,096 instances of 16 copies of the 100k-triangle demo asset along their flythroughs, and a "
        "city-like grid of unique copies seen from street level (down the middle street, a turn, along the "
        "cross street), all in the sample's view (fov 60, its 1152 x 562 pane, its clip planes) under the "
        "benchmarks' streaming configuration at 1 pixel. Ratios are against culling off. Culling lowers the "
        "peak of resident memory but can load more: what leaves the view is aged out and loaded again when it "
        "comes back. On a CPU shared with other work the times per frame are noisy (the same setting has "
        "differed by 1.5x between runs); compare them within one table, and the figures of memory and loads, "
        "which are exact, across tables.",
        "",
        "## Occlusion",
        "",
        "`StreamingConfig(culling=True, occlusion=True)` adds the sample's single-pass HiZ occlusion culling to "
        "the box test (the \"occlusion\" rows, in runs made since that setting joined this benchmark). After each frame its rendered "
        "clusters' triangles are drawn on the device into a depth image of the cameras' viewport "
        "(`occlusion_viewport`, by default the sample's 1152 x 562; at most `occlusion_triangles`, 2^18 by "
        "default, whole clusters in render order: the rest are not drawn, which only hides less) and reduced "
        "to a half-resolution min pyramid; the next frame tests every instance, child node and cluster box "
        "against it with that frame's view-projection, as the sample does: a hidden node is neither traversed "
        "nor requested, a hidden cluster not drawn, a box of at most 1 x 1 pixel culled, and a traversed group "
        "stays resident even when all its clusters are hidden. The first frame's pyramid is empty (all far), so "
        "it hides nothing. [streaming_model.md](streaming_model.md#culling) states every rule.",
        "",
        "It is off by default, while the sample has it on (with culling): it costs a rasterisation of up to "
        "`occlusion_triangles` triangles and a pyramid every frame, the scene's triangles on the device (36 "
        "bytes each, in `Model.occluders`) and a pyramid of about a third of the viewport's pixels in the "
        "state. Measured once on this page's CPU (2 shared cores, jax 0.10.2, code 8e9f469, 30 frames, one "
        "timed replay each, the demo asset at 1 pixel in the sample's view), against boxes alone: (b) 9.6 "
        "against 177 ms per frame (18x), rendered triangles 0.90x, loads the same; (c) 30 against 600 ms "
        "(20x), nothing more culled on its flythrough; a street-level grid of 16 unique copies 6.6 against "
        "197 ms (30x), rendered triangles 0.70x, loads 0.99x. A GPU rasterises far faster than this CPU; the "
        "ratio there is not measured yet.",
        "",
        "To switch it on: `StreamingConfig(culling=True, occlusion=True, occlusion_viewport=(width, height))` "
        "(the cameras must have that viewport; raster and `culling_bounds=\"boxes\"` only), on the command "
        "line `--culling --occlusion` (replay, sweep, render), and for the all-resident cut "
        "`render_preloaded(scene, camera, culling=True, occlusion=True)` (the camera rendered twice, the "
        "second time against the first's depth) or `PreloadedRenderer(scene, culling=True, occlusion=True)` "
        "(each `render` against the previous one's depth and camera).",
        "",
        "Not here yet: the sample's two-pass variant, and so a disocclusion's cost; pictures of what was culled.",
    ]
    body = [line for r in runs for line in _section(r)]
    return bp.write_page(docs, "culling", "Culling benchmark", intro, body, bp.sources(runs))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=120, help="frames of each scene's path (default 120)")
    p.add_argument("--repeat", type=int, default=3, help="timed replays after the compiling one (default 3)")
    p.add_argument("--city", type=int, default=144, help="unique copies in the street-level city (default 144)")
    p.add_argument("--docs", default=str(ROOT / "docs"))
    p.add_argument("--report", action="store_true", help="only render docs/culling.md from the JSON files")
    p.add_argument("--settings", default="", help="comma-separated labels to run (default: all); with a subset "
                   "nothing is saved, the figures are only printed")  # fmt: skip
    args = p.parse_args()
    if args.frames < 2 or args.repeat < 1 or args.city < 4:
        raise SystemExit("bench_culling: --frames >= 2, --repeat >= 1 and --city >= 4")
    docs = Path(args.docs)
    if args.settings:
        run(args)
        return
    if not args.report:
        bp.save_run(docs, "culling", run(args))
    render(docs)


if __name__ == "__main__":
    main()
