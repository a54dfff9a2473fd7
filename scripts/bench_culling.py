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
culling off, with spheres (`culling_bounds="spheres"`), with boxes (the default), with boxes
and the sample's HiZ occlusion (one pass) and with its two passes. Per setting: rendered
triangles (median over the frames), resident geometry (the end and the peak), loads served,
bytes transferred (totals), and the replay's time per frame (a compiled `jaxstream.replay`
timed after one call that compiles; median of `--repeat`). Per scene also the occlusion's own
cost: drawing one street (or flythrough) camera's cut into the depth image and reducing it to
the pyramid, timed alone. On the city's street (all resident, no streaming) the holes one pass
leaves after a fast walk, and those two passes leave (`--no-holes` skips them).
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

import bench_scenes as S  # noqa: E402
import benchpage as bp  # noqa: E402  (the page writer every benchmark shares)
import jaxstream as js  # noqa: E402
from jaxstream.scene import Keyframe  # noqa: E402

SETTINGS = {  # label -> StreamingConfig changes
    "off": {},
    "spheres": {"culling": True, "culling_bounds": "spheres"},
    "boxes": {"culling": True, "culling_bounds": "boxes"},
    "occlusion": {"culling": True, "occlusion": True},
    "two-pass": {"culling": True, "occlusion": True, "two_pass": True},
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


SCENE_KEYS = ("b", "c", "city")


def scenes(big, n_city: int, keys=SCENE_KEYS):
    """(name, scene, path) of each scene key: "b", "c" (`bench_scenes`) and "city"."""
    out = []
    for key in keys:
        if key == "city":
            sc = city(big, n_city)
            out.append((f"city: {n_city} unique copies, street level", sc, street_path(sc)))
        else:
            b = S.get(key, big)
            out.append((b.name, b.scene, b.path))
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


HOLE_PACES = (24, 60)  # frames over the street path: a fast walk (and its turn), and one 2.5x slower
KEPT, HIDDEN, OUTSIDE, HOLE = (170, 176, 188), (230, 60, 50), (70, 120, 230), (250, 40, 200)


def depth_cost(scene, cam, repeat: int) -> dict:
    """The occlusion's work of one frame, timed alone at `cam` (everything resident): drawing
    the frame's cut (the render list of a still camera's second frame with occlusion) into the
    depth image, and reducing a depth image to the pyramid; medians of `repeat` calls each."""
    import jax
    import jax.numpy as jnp

    from jaxstream.runtime.frame import PreloadedRenderer
    from jaxstream.runtime.occlusion import OcclusionStatic, depth_map, draw_depth, hiz_pyramid
    from jaxstream.runtime.raster import camera_rows

    r = PreloadedRenderer(scene, culling=True, occlusion=True)
    r.render(cam)
    count = r.render(cam).stats["rendered_clusters"]
    occ = OcclusionStatic(cam.width, cam.height, r.occlusion_triangles)
    near, zero = jnp.float32(cam.near), jnp.int32(0)

    @jax.jit
    def draw(work, n, rows, dmap, zero):
        depth, _, drawn = draw_depth(r.occluders, r.arrays, work.render_instance, work.render_cluster, n, rows, dmap,
                                     near, occ, zero)  # fmt: skip
        return depth, drawn

    pyramid = jax.jit(hiz_pyramid)
    args = (r.work, jnp.int32(count), jnp.asarray(camera_rows(cam)), jnp.asarray(depth_map(cam)), zero)
    depth, drawn = jax.block_until_ready(draw(*args))
    jax.block_until_ready(pyramid(depth))

    def timed(f, *a):
        times = []
        for _ in range(repeat):
            t = time.perf_counter()
            jax.block_until_ready(f(*a))
            times.append(time.perf_counter() - t)
        return float(np.median(times) * 1e3)

    return {"depth_ms": timed(draw, *args), "pyramid_ms": timed(pyramid, depth), "drawn_triangles": int(drawn),
            "rendered_clusters": int(count), "viewport": [cam.width, cam.height]}  # fmt: skip


def _keys(render_list, stride: int) -> np.ndarray:
    return np.asarray(render_list.instance_ids, np.int64) * stride + np.asarray(render_list.cluster_ids, np.int64)


def _recolour(picture, colours: np.ndarray) -> np.ndarray:
    """A picture drawn in the "residency" mode (every cluster resident, so one grey, shaded)
    with each render-list entry's colour `colours[item]` instead, keeping the shading."""
    from jaxstream.render import BACKGROUND, RESIDENCY_COLOURS

    shade = picture.image.astype(np.float32).mean(axis=-1) / np.mean(RESIDENCY_COLOURS["resident"])
    out = np.empty(picture.image.shape, np.float32)
    out[:] = BACKGROUND
    hit = picture.item >= 0
    out[hit] = colours[picture.item[hit]] * shade[hit, None]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def disocclusion(scene, path, pictures: Path | None) -> dict:
    """The holes on the all-resident cut (no streaming): per frame of the street path, the
    pixels that frustum culling with the frame's own view draws from clusters occlusion
    culling dropped, with one pass (the previous frame's depth and view) and with two (a
    second pass with this frame's view against the first pass's depth); at each pace of
    `HOLE_PACES`. With `pictures`, two PNGs there: a bird's-eye view of one street camera's
    cut coloured by what culling did to each cluster, and the worst frame of the fast walk
    with one pass, its holes marked."""
    from jaxstream.render import draw_legend, render_picture, save_png
    from jaxstream.runtime.frame import PreloadedRenderer, render_preloaded

    stride = int(max(a.num_clusters for a in scene.assets)) + 1
    out = {}
    worst = None
    for n in HOLE_PACES:
        cams = path.cameras(n)
        renderers = {"one pass": PreloadedRenderer(scene, culling=True, occlusion=True),
                     "two passes": PreloadedRenderer(scene, culling=True, occlusion=True, two_pass=True)}  # fmt: skip
        holes = {k: [] for k in renderers}
        dropped = {k: [] for k in renderers}
        for f, cam in enumerate(cams):
            want = render_preloaded(scene, cam, culling=True)
            # counted at half the pane's resolution (a quarter of the rasterising), as a fraction of it
            pic = render_picture(scene, cam, want, mode="residency", legend=False, width=cam.width // 2,
                                 height=cam.height // 2)  # fmt: skip
            for k, renderer in renderers.items():
                missing = ~np.isin(_keys(want, stride), _keys(renderer.render(cam), stride))
                hole = (pic.item >= 0) & (missing[np.maximum(pic.item, 0)] if missing.size else False)
                holes[k].append(float(hole.mean()))
                dropped[k].append(int(missing.sum()))
                if k == "one pass" and n == HOLE_PACES[0] and (worst is None or holes[k][-1] > worst[0]):
                    worst = (holes[k][-1], f, cam, want, missing)
        for k in renderers:
            h = np.array(holes[k])
            key = str(n) if k == "one pass" else f"{n} two passes"
            out[key] = {"frames": n, "passes": k, "frames_with_holes": int(np.sum(h > 0)),
                        "hole_fraction_median": float(np.median(h)), "hole_fraction_max": float(h.max()),
                        "worst_frame": int(np.argmax(h)), "dropped_clusters_median": float(np.median(dropped[k])),
                        "hole_fraction_per_frame": holes[k]}  # fmt: skip
    if pictures is not None and worst is not None:
        pictures.mkdir(parents=True, exist_ok=True)
        _, f, cam, want, missing = worst
        pic = render_picture(scene, cam, want, mode="residency", legend=False)
        hole = (pic.item >= 0) & (missing[np.maximum(pic.item, 0)] if missing.size else False)
        image = _recolour(pic, np.full((missing.size, 3), KEPT, np.float32))
        image[hole] = HOLE
        image = draw_legend(image, [f"frame {f} of {HOLE_PACES[0]} along the street, one pass of occlusion",
                                    f"holes: {hole.mean():.1%} of the picture"],
                            [("drawn", KEPT), ("hole: hidden last frame, in view now", HOLE)])  # fmt: skip
        save_png(pictures / "culling_holes.png", image)
        # What culling does to one street camera's cut, seen from above.
        cam = path.cameras(HOLE_PACES[1])[HOLE_PACES[1] // 3]
        every = render_preloaded(scene, cam)  # no culling: the whole cut
        framed = render_preloaded(scene, cam, culling=True)
        kept = render_preloaded(scene, cam, culling=True, occlusion=True)  # a still camera's second frame
        keys = _keys(every, stride)
        colours = np.full((keys.size, 3), OUTSIDE, np.float32)
        colours[np.isin(keys, _keys(framed, stride))] = HIDDEN
        colours[np.isin(keys, _keys(kept, stride))] = KEPT
        lo, hi = scene.bounds()
        eye = np.asarray(cam.position, np.float64)
        size = float(np.max(hi - lo))
        above = cam.replace(eye=tuple(eye + np.array([0.0, 0.9 * size, -0.35 * size])),
                            target=tuple(eye + 0.25 * (np.asarray(cam.target, np.float64) - eye)), far=float("inf"))
        pic = render_picture(scene, above, every, mode="residency", legend=False)
        counts = {name: int(np.sum(np.all(colours == np.array(c, np.float32), axis=1))) for name, c in
                  (("drawn", KEPT), ("hidden (occlusion)", HIDDEN), ("outside the view", OUTSIDE))}  # fmt: skip
        image = draw_legend(_recolour(pic, colours), ["one street camera's cut, seen from above",
                                                      f"{keys.size:,} clusters at 1 px without culling"],
                            [(f"{k}: {v:,} clusters", c) for (k, v), c in zip(counts.items(), (KEPT, HIDDEN, OUTSIDE))])
        save_png(pictures / "culling_above.png", image)
        out["above"] = counts
    return out


def run(args, save=None) -> dict:
    """Every scene and setting chosen; `save(data)` after each scene (a run cut short keeps
    the scenes it finished: `info["complete"]` says whether it got through)."""
    big = S.demo()
    keys = tuple(args.scenes.split(","))
    info = {**bp.machine(), "frames": args.frames, "repeat": args.repeat, "city": args.city, "complete": False}
    if args.settings:
        info["settings"] = args.settings
    data = {"info": info, "scenes": []}
    for name, scene, path in scenes(big, args.city, keys):
        cams = path.cameras(args.frames)
        rows = {}
        for label, changes in SETTINGS.items():
            if args.settings and label not in args.settings.split(","):
                continue
            rows[label] = measure(scene, cams, changes, args.repeat)
            r = rows[label]
            print(f"{name} / {label}: {r['rendered_triangles_median']:,.0f} triangles, {r['resident_peak_mib']:.1f} MiB peak, "
                  f"{r['loads']} loads, {r['ms_per_frame']:.2f} ms/frame", flush=True)  # fmt: skip
        cost = None
        if "occlusion" in rows:
            cost = depth_cost(scene, cams[len(cams) // 3], 5 * args.repeat)
            print(f"{name}: depth image {cost['depth_ms']:.2f} ms ({cost['drawn_triangles']:,} triangles), "
                  f"pyramid {cost['pyramid_ms']:.2f} ms", flush=True)  # fmt: skip
        data["scenes"].append({"name": name, "instances": scene.num_instances, "geometries": scene.num_geometries,
                               "settings": rows, "depth_cost": cost})  # fmt: skip
        if save is not None:
            save(data)
    if not args.settings and args.holes and "city" in keys:  # the city's street: the holes, and the pictures
        scene = city(big, args.city)
        path, name = street_path(scene), f"city: {args.city} unique copies, street level"
        t = time.perf_counter()
        pictures = Path(args.docs) / "images" if args.pictures else None
        data["disocclusion"] = {"scene": name, **disocclusion(scene, path, pictures)}
        print(f"disocclusion: {time.perf_counter() - t:.1f} s", flush=True)
    data["info"]["complete"] = True
    if save is not None:
        save(data)
    return data


def _section(r: dict) -> list[str]:
    i = r["info"]
    out = [f"## {i['backend'].upper()}: {bp.machine_line(i)}", "",
           f"{i['frames']} frames a scene; time per frame: median of {i['repeat']} compiled replays."
           + (f" Settings run: {i['settings']} (ratios against the first)." if i.get("settings") else "")
           + ("" if i.get("complete", True) else " The run was cut short: the scenes below are those it finished."),
           ""]  # fmt: skip
    for s in r["scenes"]:
        rows = []
        first = next(iter(s["settings"]))
        off = s["settings"][first]
        for label, x in s["settings"].items():
            ratio = lambda k: "" if label == first or not off[k] else f" ({x[k] / off[k]:.2f}x)"  # noqa: E731
            rows.append([label, f"{x['rendered_triangles_median']:,.0f}{ratio('rendered_triangles_median')}",
                         f"{x['resident_end_mib']:.1f} / {x['resident_peak_mib']:.1f}{ratio('resident_peak_mib')}",
                         f"{x['loads']:,}{ratio('loads')}", f"{x['transfer_mib']:.1f}{ratio('transfer_mib')}",
                         f"{x['ms_per_frame']:.2f}{ratio('ms_per_frame')}"])  # fmt: skip
        out += [f"**{s['name']}** ({s['instances']:,} instances of {s['geometries']:,} geometries)", ""]
        out += bp.md_table(["culling", "rendered triangles (median)", "resident MiB (end / peak)", "loads",
                            "transfer MiB", "ms per frame"], rows, right={1, 2, 3, 4, 5})  # fmt: skip
    return out


def _occlusion_lines(runs, label: str = "occlusion") -> list[str]:
    """Per run and scene: boxes + occlusion (`label`: one pass or two) against boxes alone,
    from the tables' figures, and (one pass) the depth image's and pyramid's own times."""
    out = []
    for r in runs:
        for sc in r["scenes"]:
            x, b = sc["settings"].get(label), sc["settings"].get("boxes")
            if x is None or b is None:
                continue
            q = lambda k: x[k] / b[k] if b[k] else float("nan")  # noqa: E731
            line = (f"- {r['info']['backend'].upper()}, {sc['name']}: {b['ms_per_frame']:.1f} against "
                    f"{x['ms_per_frame']:.1f} ms per frame ({q('ms_per_frame'):.1f}x); rendered triangles "
                    f"{q('rendered_triangles_median'):.2f}x, peak resident memory {q('resident_peak_mib'):.2f}x, "
                    f"loads {q('loads'):.2f}x, transfer {q('transfer_mib'):.2f}x.")  # fmt: skip
            c = sc.get("depth_cost")
            if c and label == "occlusion":
                line += (f" Alone, drawing one camera's cut ({c['drawn_triangles']:,} triangles at "
                         f"{c['viewport'][0]} x {c['viewport'][1]}) takes {c['depth_ms']:.2f} ms and its pyramid "
                         f"{c['pyramid_ms']:.2f} ms.")  # fmt: skip
            out.append(line)
    return out or [f"- (no run on this page has the {label} setting yet)"]


def _disocclusion_lines(runs) -> list[str]:
    """The single pass's holes on the street path, from each run that measured them."""
    out = []
    for r in runs:
        d = r.get("disocclusion")
        if not d:
            continue
        if not out:
            out += ["### What one pass misses, and two: holes after a fast walk", "",
                    "The single pass tests a frame against the previous frame's depth and view, so what that "
                    "depth hid and this frame reveals (round a corner, past a nearer copy) is culled for a "
                    "frame: a hole. Measured on the all-resident cut (no streaming) along the city's street "
                    "path, walked in few frames (fast, and its turn at the crossing) and in more: per frame, "
                    "the share of the picture that frustum culling with the frame's own view draws from "
                    "clusters occlusion culling dropped (counted at half the pane's resolution), with one pass "
                    "and with two.", ""]  # fmt: skip
        rows = [[f"{v['frames']} frames", v.get("passes", "one pass"), f"{v['frames_with_holes']} of {v['frames']}",
                 f"{v['hole_fraction_median']:.2%}", f"{v['hole_fraction_max']:.2%} (frame {v['worst_frame']})",
                 f"{v['dropped_clusters_median']:,.0f}"]
                for v in d.values() if isinstance(v, dict) and "frames" in v]  # fmt: skip
        out += [f"{r['info']['backend'].upper()} run, {d['scene']}:", ""]
        out += bp.md_table(["the walk in", "occlusion", "frames with holes", "hole (median)", "hole (worst)",
                            "clusters dropped per frame (median)"], rows, right={2, 3, 4, 5})  # fmt: skip
        out.append("")
        if "above" in d:
            a = d["above"]
            out += [f"One street camera's cut from above: {a['drawn']:,} clusters drawn, {a['hidden (occlusion)']:,} "
                    f"hidden by occlusion, {a['outside the view']:,} outside the view (frustum). "
                    "![one street camera's cut seen from above, coloured by what culling did to each cluster]"
                    "(images/culling_above.png)", "",
                    "The worst frame of the fast walk, its holes marked: "
                    "![the worst frame of the fast walk with its holes](images/culling_holes.png)", ""]  # fmt: skip
    return out


def render(docs: Path):
    runs = bp.load_runs(docs, "culling")
    OCCLUSION_LINES, DISOCCLUSION_LINES = _occlusion_lines(runs), _disocclusion_lines(runs)  # noqa: N806
    TWO_PASS_LINES = _occlusion_lines(runs, "two-pass")  # noqa: N806
    intro = [
        "Written by `scripts/bench_culling.py` (`--report` re-renders it from the `docs/culling_*.json` present). "
        "Culling while streaming, side by side in one run: off, bounding spheres against the frustum's "
        "six planes (`StreamingConfig(culling=True, culling_bounds=\"spheres\")`, jaxstream's earlier test), "
        "the sample's test of axis-aligned boxes by their 8 projected corners (`culling_bounds=\"boxes\"`, the "
        "default when culling), boxes with the sample's HiZ occlusion culling in one pass and in two (below), "
        "every frame culled with the previous frame's view-projection as the sample does "
        "([streaming_model.md](streaming_model.md#culling) states the rules). The scenes: (b) 64 unique copies "
        "and (c) 4,096 instances of 16 copies of the 100k-triangle demo asset along their flythroughs, and a "
        "city-like grid of unique copies seen from street level (down the middle street, a turn, along the "
        "cross street), all in the sample's view (fov 60, its 1152 x 562 pane, its clip planes) under the "
        "benchmarks' streaming configuration at 1 pixel. Ratios are against a table's first row (culling off, "
        "in a run of every setting). Culling lowers the "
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
        "state. What it saves and costs, against boxes alone, in each run below:",
        "",
        *OCCLUSION_LINES,
        "",
        "To switch it on: `StreamingConfig(culling=True, occlusion=True, occlusion_viewport=(width, height))` "
        "(the cameras must have that viewport; raster and `culling_bounds=\"boxes\"` only), on the command "
        "line `--culling --occlusion` (replay, sweep, render), and for the all-resident cut "
        "`render_preloaded(scene, camera, culling=True, occlusion=True)` (the camera rendered twice, the "
        "second time against the first's depth) or `PreloadedRenderer(scene, culling=True, occlusion=True)` "
        "(each `render` against the previous one's depth and camera).",
        "",
        "## Two passes",
        "",
        "`StreamingConfig(culling=True, occlusion=True, two_pass=True)` (`--two-pass`; "
        "`render_preloaded(..., two_pass=True)`) is the sample's two-pass culling, off there by default. The "
        "first pass is the single pass; its rendered clusters are drawn and reduced to a pyramid; a second "
        "pass walks the hierarchy again with this frame's view-projection against that pyramid: an instance the "
        "first pass found visible whose rectangle is at most 8 x 8 pixels is not walked again, a cluster the "
        "first pass's test passes counts as drawn, and what the first pass culled and this frame sees is "
        "rendered and requested. Requests and age resets are the union of both passes (the second pass's "
        "requests after the first's); the second pass's clusters are drawn onto the first pass's depth, and "
        "that depth's pyramid is the next frame's. Each pass draws at most `occlusion_triangles` triangles; "
        "`occlusion_second_pass_clusters` counts what the second pass rendered. The second pass culls with "
        "this frame's view-projection, so what enters the view is drawn in the frame it enters, where boxes "
        "alone (and one pass) cull with the last frame's: two passes can render more than boxes alone. What two "
        "passes save and cost, against boxes alone:",
        "",
        *TWO_PASS_LINES,
        "",
        *DISOCCLUSION_LINES,
        "",
        "A settled frame's picture with two passes equals frustum culling's pixel for pixel, and on the frame "
        "of a jump from behind a wall to beside it as well, where one pass leaves out what the wall hid "
        "(`tests/test_occlusion.py`). Two passes are not exact after every move: as in the sample, a small "
        "instance the first pass found visible is not walked again, and a cluster the first pass's test passes "
        "is taken as drawn even where an ancestor of it was culled.",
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
    p.add_argument("--no-pictures", dest="pictures", action="store_false",
                   help="do not draw docs/images/culling_holes.png and culling_above.png")
    p.add_argument("--no-holes", dest="holes", action="store_false",
                   help="skip the holes on the street path (and the pictures): they are the same on every backend")
    p.add_argument("--settings", default="", help="comma-separated labels to run (default: all); the page "
                   "gives a subset's ratios against its first")  # fmt: skip
    p.add_argument("--scenes", default=",".join(SCENE_KEYS), help="comma-separated scenes: b, c, city (default all)")
    args = p.parse_args()
    if args.frames < 2 or args.repeat < 1 or args.city < 4:
        raise SystemExit("bench_culling: --frames >= 2, --repeat >= 1 and --city >= 4")
    unknown = [k for k in args.settings.split(",") if k and k not in SETTINGS]
    unknown += [k for k in args.scenes.split(",") if k not in SCENE_KEYS]
    if unknown:
        raise SystemExit(f"bench_culling: unknown --settings or --scenes {unknown} (settings: {list(SETTINGS)}; "
                         f"scenes: {list(SCENE_KEYS)})")  # fmt: skip
    docs = Path(args.docs)
    if not args.report:
        run(args, save=lambda data: bp.save_run(docs, "culling", data))
    render(docs)


if __name__ == "__main__":
    main()
