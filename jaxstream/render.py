"""Pictures of a frame: the rendered clusters' real triangles, rasterised in JAX and coloured
as the sample's debug visualisations colour them.

`render_frame(scene, camera)` draws the all-resident cut (or a given render list);
`Streamer.render()` draws the last streamed frame, with its residency. Both return an
(height, width, 3) uint8 image. `save_png` writes one (Pillow when present, else a small
PNG writer of our own). The rasteriser is `jaxstream.runtime.raster` (its rules are in its
docstring and docs/render.md); this module gathers the triangles of the render list from the
assets on the host (NumPy), and colours the pixels from the triangle each one shows.

Colour modes (`COLOUR_MODES`):

- "lod": the LoD level of the cluster (0 = the original triangles), one colour per level;
  the legend counts what is on screen (per level, the triangles that cover a pixel and their
  share of the pixels) and how many more triangles the frame drew off screen or hidden.
- "cluster", "group", "instance": a colour per rendered cluster, per group (the unit that
  streams), per instance, hashed from its id (neighbours differ, ids keep their colour
  from frame to frame).
- "residency": grey for resident clusters drawn as the cut wants them; red for a forced
  stand-in (a cluster drawn because the finer group the cut wants is not resident, so
  coarser detail shows); yellow for a cluster of a group loaded this frame.
- "error": the projected error of the cluster in pixels (the error of the simplification
  that made it, seen from the camera as the traversal sees it), blue at 0 (level 0), green
  at the pixel-error target, red at twice the target and above.

Every picture is shaded by the angle between the face and the view direction (a headlight),
so the shapes read, and carries a legend (its text needs Pillow: `pip install 'jaxstream[plots]'`).
"""

from __future__ import annotations

import struct
import weakref
import zlib
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .runtime.raster import camera_rows, project, rasterize

__all__ = [
    "COLOUR_MODES",
    "FrameResidency",
    "Picture",
    "render_frame",
    "render_picture",
    "render_streamer",
    "save_png",
    "have_pillow",
    "lod_counts",
]

COLOUR_MODES = ("lod", "cluster", "group", "instance", "residency", "error")
BACKGROUND = (28, 30, 36)
# One colour per LoD level (cycled past 12): distinct hues, level 0 blue.
LOD_PALETTE = np.array(
    [
        (66, 133, 244), (52, 168, 83), (251, 188, 5), (234, 67, 53), (171, 71, 188), (0, 172, 193),
        (255, 112, 67), (124, 179, 66), (240, 98, 146), (141, 110, 99), (158, 158, 158), (92, 107, 192),
    ],
    np.float32,
)  # fmt: skip
RESIDENCY_COLOURS = {
    "resident": (170, 176, 188),
    "loaded this frame": (250, 200, 40),
    "forced stand-in": (230, 60, 50),
}
# The error ramp: (fraction of the pixel-error target, colour).
ERROR_RAMP = [(0.0, (45, 70, 170)), (0.5, (40, 165, 175)), (1.0, (110, 200, 70)), (1.5, (250, 200, 40)), (2.0, (225, 50, 40))]


def have_pillow() -> bool:
    try:
        import PIL  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class FrameResidency:
    """What streaming held in a frame, for the "residency" mode: `resident_group` (G,) bool
    over the scene's global group ids, `loaded_groups` the global ids loaded this frame, and
    `threshold` the LoD threshold the traversal used (pixel scale times the pixel error)."""

    resident_group: np.ndarray
    loaded_groups: np.ndarray
    threshold: float


@dataclass
class Picture:
    """A rendered frame: `image` (H, W, 3) uint8, `triangle` (H, W) int32 the index of the
    triangle each pixel shows in this frame's triangle list (-1: background), `item` (H, W)
    int32 its render-list entry (-1: background), `legend` [(label, (r, g, b))], and `stats`."""

    image: np.ndarray
    triangle: np.ndarray
    item: np.ndarray
    legend: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- triangles


class _Tables:
    """A scene's vertices and triangles, once per distinct asset object (unique copies share
    one), with per geometry entry the asset block and the global group offset."""

    def __init__(self, scene):
        from .runtime.scene_arrays import geometry_offsets

        blocks: dict[int, int] = {}
        assets = []
        for a in scene.assets:
            if id(a) not in blocks:
                blocks[id(a)] = len(assets)
                assets.append(a)
        v_base = np.cumsum([0] + [a.num_vertices for a in assets])
        t_base = np.cumsum([0] + [a.triangles.shape[0] for a in assets])
        c_base = np.cumsum([0] + [a.num_clusters for a in assets])
        self.vertices = np.concatenate([a.vertices for a in assets]).astype(np.float32)
        self.triangles = np.concatenate([a.triangles + v for a, v in zip(assets, v_base)]).astype(np.int32)
        self.cluster_tri_offset = np.concatenate([a.cluster_triangle_offset + t for a, t in zip(assets, t_base)])
        self.cluster_tri_count = np.concatenate([a.cluster_triangle_count for a in assets])
        self.block_of_geometry = np.array([blocks[id(a)] for a in scene.assets], np.int64)
        self.cluster_base = c_base[:-1]
        self.group_offset = geometry_offsets(scene)["group"][:-1]
        self.assets = assets
        self.device = None  # the vertices on the device, uploaded on first use

    def gather(self, instance_ids, cluster_ids, scene):
        """Triangles of the render list: (vertex ids (T, 3), render-list entry of each (T,))."""
        inst = np.asarray(instance_ids, np.int64)
        geom = np.asarray(scene.instance_geometry, np.int64)[inst]
        cc = self.cluster_base[self.block_of_geometry[geom]] + np.asarray(cluster_ids, np.int64)
        counts = self.cluster_tri_count[cc].astype(np.int64)
        starts = self.cluster_tri_offset[cc].astype(np.int64)
        total = int(counts.sum())
        first = np.cumsum(counts) - counts
        rows = np.repeat(starts - first, counts) + np.arange(total)
        return self.triangles[rows], np.repeat(np.arange(inst.size), counts)


_TABLES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _tables(scene) -> _Tables:
    t = _TABLES.get(scene)
    if t is None:
        t = _TABLES[scene] = _Tables(scene)
    return t


def _padded(n: int) -> int:
    """Triangle capacity for n triangles: at least 2^14, rounded up to one of 8 steps per
    power of two (at most 12.5% padding, few compiles)."""
    n = max(int(n), 1 << 14)
    step = 1 << max(0, n.bit_length() - 4)
    return -(-n // step) * step


@partial(jax.jit, static_argnames=("width", "height", "cull", "chunk"))
def _raster(vertices, tri_v, tri_inst, valid, transforms, cam, near, zero, width, height, cull, chunk):
    """Triangles (vertex ids, instance) to the id buffer and per-triangle shading, on the device."""
    p = vertices[tri_v]  # (T, 3, 3) object space
    t = transforms[tri_inst][:, None]  # (T, 1, 3, 4)
    # Elementwise, not a batched matrix product (XLA:CPU runs a million 3x3 products slowly).
    world = jnp.stack(
        [((t[..., r, 0] * p[..., 0] + t[..., r, 1] * p[..., 1]) + t[..., r, 2] * p[..., 2]) + t[..., r, 3] for r in range(3)],
        axis=-1,
    )
    eye, right, up, forward, k = cam[0], cam[1], cam[2], cam[3], cam[4, 0]
    xy, w = project(world, eye, right, up, forward, k, width, height, zero)
    ids, depth, stats = rasterize(xy, w, valid, near, zero, width, height, cull, chunk)
    n = jnp.cross(world[:, 1] - world[:, 0], world[:, 2] - world[:, 0])
    view = eye - world.mean(axis=1)
    cos = jnp.abs(jnp.sum(n * view, axis=1)) / jnp.maximum(jnp.linalg.norm(n, axis=1) * jnp.linalg.norm(view, axis=1), 1e-30)
    shade = 0.3 + 0.7 * cos
    return ids, shade, stats


# --------------------------------------------------------------------------- colours


def _hash_colour(ids) -> np.ndarray:
    """A bright colour per integer id (murmur3's finaliser for the hue, saturation, value)."""
    h = np.asarray(ids, np.int64).astype(np.uint32)
    with np.errstate(over="ignore"):
        h = h ^ (h >> np.uint32(16))
        h = h * np.uint32(0x85EBCA6B)
        h = h ^ (h >> np.uint32(13))
        h = h * np.uint32(0xC2B2AE35)
        h = h ^ (h >> np.uint32(16))
    hue = (h & np.uint32(0xFFFF)).astype(np.float32) / 65536.0
    sat = 0.45 + 0.4 * ((h >> np.uint32(16)) & np.uint32(0xFF)).astype(np.float32) / 255.0
    val = 0.7 + 0.3 * ((h >> np.uint32(24)) & np.uint32(0xFF)).astype(np.float32) / 255.0
    return _hsv(hue, sat, val)


def _hsv(h, s, v) -> np.ndarray:
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack([np.stack(x, -1) for x in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))])
    return 255.0 * table[i, np.arange(i.size)]


def error_colour(px, target: float) -> np.ndarray:
    """The "error" ramp: pixels of error (N,) to colours (N, 3) float, clamped at 2 x target."""
    x = np.asarray(px, np.float64) / max(float(target), 1e-30)
    stops = np.array([s for s, _ in ERROR_RAMP])
    cols = np.array([c for _, c in ERROR_RAMP], np.float64)
    return np.stack([np.interp(x, stops, cols[:, k]) for k in range(3)], axis=-1)


def _item_facts(scene, tables: _Tables, inst, cl, camera, residency: FrameResidency | None):
    """Per render-list entry: level, global group, generating group (-1), projected error px,
    and the residency class (0 resident, 1 loaded this frame, 2 forced stand-in)."""
    from .lod.select import FLT_MAX, coarse_enough, instance_scale

    geom = np.asarray(scene.instance_geometry, np.int64)[inst]
    block = tables.block_of_geometry[geom]
    level = np.zeros(inst.size, np.int64)
    group = np.zeros(inst.size, np.int64)
    gen = np.full(inst.size, -1, np.int64)
    px = np.zeros(inst.size, np.float64)
    forced = np.zeros(inst.size, bool)
    transforms = np.asarray(scene.instance_transforms, np.float32)
    for b, asset in enumerate(tables.assets):
        rows = np.flatnonzero(block == b)
        if rows.size == 0:
            continue
        c = cl[rows]
        level[rows] = asset.cluster_lod_level[c]
        off = tables.group_offset[geom[rows]]
        group[rows] = asset.cluster_group[c] + off
        g_local = asset.cluster_generating_group[c]
        has = g_local >= 0
        gen[rows[has]] = g_local[has] + off[has]
        # The projected error of each cluster with a generating group (traversal's metric).
        t = transforms[inst[rows]].astype(np.float64)
        sphere = asset.group_sphere[np.maximum(g_local, 0)].astype(np.float64)
        centre = np.einsum("nij,nj->ni", t[:, :, :3], sphere[:, :3]) + t[:, :, 3]
        scale = np.array([instance_scale(x) for x in transforms[inst[rows]]], np.float64)
        err = np.minimum(asset.group_error[np.maximum(g_local, 0)].astype(np.float64) * scale, float(FLT_MAX))
        dist = camera.lod_distance(centre, sphere[:, 3] * scale)
        px[rows] = np.where(has, camera.pixel_error_of(err, dist), 0.0)
        if residency is not None and has.any():
            missing = has & ~residency.resident_group[np.maximum(g_local + off, 0)]
            for i in np.unique(inst[rows[missing]]):  # the traversal's own test, per instance
                sel = np.flatnonzero(missing & (inst[rows] == i))
                w = transforms[i]
                ok = coarse_enough(
                    asset.group_sphere[g_local[sel]], asset.group_error[g_local[sel]], np.asarray(camera.position, np.float32),
                    w, instance_scale(w), np.float32(residency.threshold), np.float32(camera.near),
                )  # fmt: skip
                forced[rows[sel[ok]]] = True
    state = np.zeros(inst.size, np.int64)
    if residency is not None and len(residency.loaded_groups):
        state[np.isin(group, np.asarray(residency.loaded_groups, np.int64))] = 1
    state[forced] = 2
    return level, group, gen, px, state


def lod_counts(triangle_level: np.ndarray, ids: np.ndarray) -> dict:
    """The "lod" legend's counts from a picture's id buffer `ids` (H, W), the triangle each
    pixel shows (-1: none), and each triangle's level: per level, ("visible", level) the
    triangles covering at least one pixel, ("pixels", level) the pixels, ("unseen", level)
    the triangles of the render list that cover none (off screen, hidden or too small)."""
    triangle_level = np.asarray(triangle_level, np.int64)
    top = int(triangle_level.max()) + 1 if triangle_level.size else 1
    shown = np.asarray(ids)[np.asarray(ids) >= 0]
    visible = np.unique(shown)
    pixels = np.bincount(triangle_level[shown], minlength=top)
    seen = np.bincount(triangle_level[visible], minlength=top)
    total = np.bincount(triangle_level, minlength=top)
    out = {}
    for lv in range(top):
        out[("visible", lv)] = int(seen[lv])
        out[("pixels", lv)] = int(pixels[lv])
        out[("unseen", lv)] = int(total[lv] - seen[lv])
    return out


def _item_colours(mode, inst, cl, level, group, px, state, pixel_error, counts):
    """(N, 3) float colours of the render-list entries, and the legend [(label, colour)]."""
    if mode == "lod":
        # What is on screen: per level, the triangles that cover a pixel and their share of
        # the covered pixels; then what the render list holds off screen or hidden.
        colours = LOD_PALETTE[level % len(LOD_PALETTE)]
        shown = sorted(lv for (kind, lv), n in counts.items() if kind == "pixels" and n > 0)
        covered = sum(n for (kind, _), n in counts.items() if kind == "pixels")
        legend = [(f"level {lv}: {counts[('visible', lv)]:,} triangles on screen, "
                   f"{100.0 * counts[('pixels', lv)] / max(covered, 1):.0f} % of the pixels",
                   tuple(LOD_PALETTE[lv % len(LOD_PALETTE)])) for lv in shown]  # fmt: skip
        hidden = sum(n for (kind, _), n in counts.items() if kind == "unseen")
        if hidden:
            legend.append((f"{hidden:,} more triangles drawn off screen or hidden", None))
    elif mode == "cluster":
        colours = _hash_colour(inst * 1_000_003 + cl)
        legend = [(f"one colour per cluster ({inst.size:,} clusters)", None)]
    elif mode == "group":
        colours = _hash_colour(group)
        legend = [(f"one colour per group ({np.unique(group).size:,} groups)", None)]
    elif mode == "instance":
        colours = _hash_colour(inst)
        legend = [(f"one colour per instance ({np.unique(inst).size:,} instances)", None)]
    elif mode == "residency":
        names = list(RESIDENCY_COLOURS)
        table = np.array([RESIDENCY_COLOURS[n] for n in names], np.float32)
        colours = table[state]
        legend = [(f"{n}: {int(np.sum(state == k)):,} clusters", RESIDENCY_COLOURS[n]) for k, n in enumerate(names)]
    elif mode == "error":
        colours = error_colour(px, pixel_error)
        legend = [(f"{f * pixel_error:g} px" + (" and above" if f == 2.0 else " (target)" if f == 1.0 else ""), c)
                  for f, c in ERROR_RAMP]  # fmt: skip
        legend.append((f"worst drawn: {float(px.max()) if px.size else 0.0:.2f} px", None))
    else:
        raise ValueError(f"render: mode must be one of {', '.join(COLOUR_MODES)}, got {mode!r}")
    return np.asarray(colours, np.float32), legend


MODE_TITLES = {
    "lod": "LoD level",
    "cluster": "cluster",
    "group": "group",
    "instance": "instance",
    "residency": "residency",
    "error": "projected error (pixels)",
}


# --------------------------------------------------------------------------- the picture


def render_picture(
    scene,
    camera,
    render_list=None,
    *,
    mode: str = "lod",
    pixel_error: float = 1.0,
    residency: FrameResidency | None = None,
    width: int | None = None,
    height: int | None = None,
    legend: bool = True,
    title: str | None = None,
    cull_backfaces: bool = False,
    chunk: int = 1 << 16,
) -> Picture:
    """Render one frame (see `render_frame`) and keep what the picture is made of."""
    if mode not in COLOUR_MODES:
        raise ValueError(f"render: mode must be one of {', '.join(COLOUR_MODES)}, got {mode!r}")
    if render_list is None:
        from .runtime.frame import render_preloaded

        render_list = render_preloaded(scene, camera, pixel_error)
    W = int(width or camera.width)
    H = int(height or camera.height)
    view = camera.replace(width=W, height=H)  # same eye and field of view, the picture's size
    tables = _tables(scene)
    inst = np.asarray(render_list.instance_ids, np.int64)
    cl = np.asarray(render_list.cluster_ids, np.int64)
    tri_v, tri_item = tables.gather(inst, cl, scene)
    T = tri_v.shape[0]
    cap = _padded(T)
    tv = np.zeros((cap, 3), np.int32)
    tv[:T] = tri_v
    ti = np.zeros(cap, np.int32)
    ti[:T] = inst[tri_item]
    valid = np.arange(cap) < T
    if tables.device is None:
        tables.device = (jnp.asarray(tables.vertices), jnp.asarray(np.asarray(scene.instance_transforms, np.float32)))
    verts, transforms = tables.device
    ids, shade, stats = _raster(
        verts, tv, ti, valid, transforms, camera_rows(view), np.float32(view.near), np.int32(0),
        width=W, height=H, cull=bool(cull_backfaces), chunk=int(chunk),
    )  # fmt: skip
    ids, shade, stats = jax.device_get((ids, shade, stats))
    level, group, gen, px, state = _item_facts(scene, tables, inst, cl, camera, residency)
    counts = {}
    if mode == "lod":
        counts = lod_counts(level[tri_item], ids)
    colours, entries = _item_colours(mode, inst, cl, level, group, px, state, pixel_error, counts)
    item = np.where(ids >= 0, tri_item[np.clip(ids, 0, max(T - 1, 0))] if T else -1, -1)
    rgb = np.empty((H, W, 3), np.float32)
    rgb[:] = BACKGROUND
    hit = ids >= 0
    if T:
        rgb[hit] = colours[item[hit]] * shade[ids[hit], None]
    image = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
    stats = {k: int(v) for k, v in stats.items()}
    stats.update(triangles=T, clusters=int(inst.size), covered_pixels=int(hit.sum()))
    if legend:
        head = title if title is not None else f"colour: {MODE_TITLES[mode]}"
        lines = [head, f"{inst.size:,} clusters, {T:,} triangles"]
        image = draw_legend(image, lines, entries)
    return Picture(image=image, triangle=ids, item=item.astype(np.int32), legend=entries, stats=stats)


def render_frame(scene, camera, render_list=None, *, mode: str = "lod", pixel_error: float = 1.0, **kwargs) -> np.ndarray:
    """A picture of one frame: (height, width, 3) uint8.

    `render_list` (a `RenderList`, e.g. `Streamer.rendered()`) says which clusters to draw;
    None draws the all-resident cut of `camera` at `pixel_error` (`render_preloaded`).
    `mode` is one of `COLOUR_MODES` (module docstring). Keywords: `residency`
    (`FrameResidency`, for "residency"), `width`/`height` (the picture's size, default the
    camera's; the field of view stays), `legend`, `title`, `cull_backfaces`."""
    return render_picture(scene, camera, render_list, mode=mode, pixel_error=pixel_error, **kwargs).image


def render_streamer(streamer, mode: str = "lod", camera=None, **kwargs) -> np.ndarray:
    """The last frame a `Streamer` stepped, as `render_frame` draws it, with its residency:
    what was resident, the groups loaded this frame, and the threshold the traversal used."""
    if not streamer.frames_run:
        raise ValueError("Streamer.render: step at least one frame first")
    camera = camera or streamer.last_camera
    address, host_error, task = jax.device_get(
        (streamer.state.address, streamer.host.pixel_error, streamer.last_task)
    )
    loaded = np.asarray(task.load_group)[: int(task.load_count)] if task is not None else np.zeros(0, np.int64)
    threshold = np.float32(camera.threshold(1.0)) * np.float32(host_error)
    residency = FrameResidency(np.asarray(address) >= 0, loaded, float(threshold))
    pixel_error = float(host_error)
    frame = int(streamer.last_stats["frame"])
    kwargs.setdefault("title", f"frame {frame}, colour: {MODE_TITLES.get(mode, mode)}")
    return render_frame(
        streamer.scene, camera, streamer.rendered(), mode=mode, pixel_error=pixel_error, residency=residency, **kwargs
    )


# --------------------------------------------------------------------------- legend and files


def draw_legend(image: np.ndarray, lines: list[str], entries: list) -> np.ndarray:
    """A box in the top-left corner: text lines, then a swatch and a label per entry (a None
    colour: text only). Text needs Pillow; without it the swatches are drawn alone."""
    H, W = image.shape[:2]
    size = max(10, min(22, H // 40))
    pad, gap = size // 2, size // 4
    rows = len(lines) + len(entries)
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:
        out = image.copy()
        y = pad + len(lines) * (size + gap)
        for _, colour in entries:
            if colour is not None:
                out[y : y + size, pad : pad + size] = colour
            y += size + gap
        return out
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: a fixed bitmap font
        font = ImageFont.load_default()
    pil = Image.fromarray(image)
    draw = ImageDraw.Draw(pil, "RGBA")
    texts = lines + [label for label, _ in entries]
    width = max(draw.textlength(t, font=font) for t in texts) + 3 * pad + size
    height = rows * (size + gap) + 2 * pad - gap
    draw.rectangle([0, 0, min(width, W - 1), min(height, H - 1)], fill=(0, 0, 0, 150))
    y = pad
    for text in lines:
        draw.text((pad, y), text, fill=(235, 235, 235), font=font)
        y += size + gap
    for label, colour in entries:
        x = pad
        if colour is not None:
            draw.rectangle([pad, y + 1, pad + size - 2, y + size - 1], fill=tuple(int(c) for c in colour))
            x = 2 * pad + size
        draw.text((x, y), label, fill=(235, 235, 235), font=font)
        y += size + gap
    return np.asarray(pil.convert("RGB"))


def save_png(path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 image as PNG (Pillow when present, else zlib on its own)."""
    path = Path(path)
    image = np.ascontiguousarray(image, np.uint8)
    try:
        from PIL import Image

        Image.fromarray(image).save(path, optimize=True)
        return path
    except ImportError:
        pass
    H, W = image.shape[:2]
    raw = b"".join(b"\x00" + image[r].tobytes() for r in range(H))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    path.write_bytes(png)
    return path
