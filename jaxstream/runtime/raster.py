"""A z-buffer rasteriser in JAX: triangles in, the nearest triangle of every pixel out.

No OpenGL and no display: the whole pass is array work (prefix sums, a gather, two
scatter-reductions), so it runs on the CPU and on a GPU alike. It draws what a frame renders:
the real triangles of the rendered clusters (`jaxstream.render` gathers them from the assets).

The rules (the NumPy oracle `jaxstream.reference.raster` follows them too, its own way):

- Screen space: x to the right, y down, in pixels; pixel (column i, row j) covers
  [i, i + 1) x [j, j + 1) and is sampled once, at its centre (i + 1/2, j + 1/2).
- Vertices are snapped to a fixed-point grid of 1 / 2^b pixel (round half to even), with
  b = `subpixel_bits(width, height)` (4 up to 1023 pixels, one less for each doubling), and
  every edge function is evaluated in exact int32 arithmetic: coverage has no rounding.
- Coverage: a pixel centre strictly inside a triangle is covered; one exactly on an edge is
  covered when that edge is a top or a left edge (the top-left fill rule, as Direct3D and
  Vulkan rasterise): a left edge has the inside to its right, a top edge is horizontal with
  the inside below it. So a pixel centre on an edge shared by two triangles is drawn by
  exactly one of them, and a centre on a vertex by one of the triangles around it.
- Dropped triangles (no clipping): zero area after snapping; a vertex nearer than the near
  distance (w < near: behind the eye or at it); a vertex outside the guard band, the screen
  grown by half its larger side on every side (or not finite). Dropped triangles are
  counted; those that could have shown (crossing the near distance, or reaching past the
  guard band while touching the screen) apart from those that could not. With `cull_backfaces`, triangles wound clockwise on screen (seen from behind,
  for meshes wound counter-clockwise seen from outside) are dropped too; otherwise both
  faces are drawn.
- Depth: 1/w (w the distance along the view direction) interpolated linearly in screen
  space, (e0 * iw0 + e1 * iw1 + e2 * iw2) * (1 / area) in float32, each product rounded on
  its own (e_k the edge function opposite vertex k, iw_k = 1/w_k). The largest 1/w (the
  nearest) wins; at equal depth the triangle with the smaller index.

The work is proportional to the pixels of the triangles' bounding boxes (after clipping to the
screen), not to the triangle count times a fixed window: each triangle owns a run of that many
samples (an exclusive prefix sum of the box areas), and a `lax.while_loop` takes the samples
`chunk` at a time; each sample finds its triangle by a binary search of the prefix sums. A
first sweep scatter-maxes the depth into the z-buffer, a second scatter-mins the triangle
index among the samples at the buffer's depth.
"""

from __future__ import annotations

from functools import partial
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from .metric import exact_product

__all__ = ["camera_rows", "rasterize", "subpixel_bits", "guard_band", "project", "RASTER_DROP_REASONS", "MAX_RASTER_SIDE"]

# The largest image side the int32 edge functions allow (subpixel_bits >= 1).
MAX_RASTER_SIDE = 8191
# Why a triangle was not drawn, counted by `rasterize`.
RASTER_DROP_REASONS = ("near", "guard_band", "degenerate", "backface")
# A box-area prefix sum stops growing past this many samples (the rest of the triangles are
# dropped and counted as "overflow"), so it never wraps int32.
_MAX_SAMPLES = 1 << 30


def guard_band(width: int, height: int) -> int:
    """How far (pixels) outside the screen a vertex may lie: half the larger side."""
    return max(int(width), int(height)) // 2


def subpixel_bits(width: int, height: int) -> int:
    """Fractional bits of the snapped vertex coordinates: the most (up to 4) that keep every
    edge function of a guard-band triangle in int32. A coordinate difference spans at most
    D = (max side + 2 x guard band) x 2^b units; an edge function is a difference of two
    products of such spans, so 2 D^2 < 2^31 needs D < 2^15."""
    side = max(int(width), int(height))
    if not 1 <= min(int(width), int(height)) or side > MAX_RASTER_SIDE:
        raise ValueError(f"rasterize: image sides must lie in [1, {MAX_RASTER_SIDE}] pixels, got {width} x {height}")
    span = side + 2 * guard_band(width, height)
    bits = 4
    while bits > 1 and span << bits >= 1 << 15:
        bits -= 1
    return bits


def camera_rows(camera) -> np.ndarray:
    """(5, 3) float32: eye, right, up, forward, and (k, 0, 0) with k = height / (2 tan(fov/2))."""
    k = camera.height / (2.0 * camera.tan_half_fov_y)
    return np.array(
        [camera.position, camera.right, camera.true_up, camera.forward, (k, 0.0, 0.0)], np.float32
    )


def project(world: jax.Array, eye, right, up, forward, k, width: int, height: int, zero):
    """World points (..., 3) float32 to screen (x, y) pixels and w (distance along `forward`).

    x = width / 2 + k * xc / w, y = height / 2 - k * yc / w with camera coordinates
    xc = right . (p - eye), yc = up . (p - eye), w = forward . (p - eye), and
    k = height / (2 tan(fov_y / 2)): the pinhole of `Camera.projection_matrix`, in pixels."""
    m = lambda a, b: exact_product(a, b, zero)  # noqa: E731
    d = world - eye
    dot = lambda v: (m(d[..., 0], v[0]) + m(d[..., 1], v[1])) + m(d[..., 2], v[2])  # noqa: E731
    xc, yc, w = dot(right), dot(up), dot(forward)
    safe = jnp.where(w > 0, w, jnp.float32(1.0))
    x = jnp.float32(width / 2) + m(k, xc) / safe
    y = jnp.float32(height / 2) - m(k, yc) / safe
    return jnp.stack([x, y], axis=-1), w


def _at_least(v: jax.Array, bound: int) -> jax.Array:
    """`v >= bound` for float32 `v` and an integer `bound`, as IEEE compares them. XLA's
    compiled comparisons read subnormal floats as zero, so a negative subnormal would pass
    `v >= 0`; an integer bound other than 0 has no subnormal neighbours, so only 0 (the guard
    band of a 1 x 1 image) needs the sign bit: +0, -0 and the positive values pass (a NaN
    with its sign bit clear too, and fails the upper test)."""
    if bound != 0:
        return v >= bound
    bits = jax.lax.bitcast_convert_type(v, jnp.int32)
    return (bits >= 0) | (bits == jnp.int32(-(1 << 31)))


def _edge(ax, ay, bx, by, px, py):
    """(p - a) x (b - a) in int32: positive inside for triangles of positive area."""
    return (px - ax) * (by - ay) - (py - ay) * (bx - ax)


def _top_left(ax, ay, bx, by):
    """Edge a -> b is a top or a left edge (see the module docstring)."""
    a_, b_ = by - ay, -(bx - ax)
    return (a_ > 0) | ((a_ == 0) & (b_ > 0))


def _triangles(xy, w, valid, near, W: int, H: int, cull_backfaces: bool, M: int) -> SimpleNamespace:
    """The per-triangle setup of `rasterize`: snapped coordinates, what is drawn and why not,
    each drawn triangle's pixel box and its first sample, and the packed table of the triangles
    that own samples (one row each, gathered once per sample)."""
    T = xy.shape[0]
    b = subpixel_bits(W, H)
    S = 1 << b
    half = S // 2
    G = guard_band(W, H)
    i32, f32 = jnp.int32, jnp.float32
    x, y = xy[..., 0], xy[..., 1]

    # Structure of arrays: one (T,) column per coordinate.
    xs = [x[:, k] for k in range(3)]
    ys = [y[:, k] for k in range(3)]
    ws = [w[:, k] for k in range(3)]
    near_ok = (ws[0] >= near) & (ws[1] >= near) & (ws[2] >= near)
    behind = (ws[0] < near) & (ws[1] < near) & (ws[2] < near)
    in_band = jnp.ones(T, bool)
    for k in range(3):
        in_band &= _at_least(xs[k], -G) & (xs[k] <= W + G) & _at_least(ys[k], -G) & (ys[k] <= H + G)  # NaN fails
    xmin, xmax = jnp.minimum(jnp.minimum(xs[0], xs[1]), xs[2]), jnp.maximum(jnp.maximum(xs[0], xs[1]), xs[2])
    ymin, ymax = jnp.minimum(jnp.minimum(ys[0], ys[1]), ys[2]), jnp.maximum(jnp.maximum(ys[0], ys[1]), ys[2])
    off_screen = (xmax < 0) | (xmin > W) | (ymax < 0) | (ymin > H)
    live = valid & near_ok & in_band
    X = [jnp.where(live, jnp.round(v * f32(S)), 0.0).astype(i32) for v in xs]
    Y = [jnp.where(live, jnp.round(v * f32(S)), 0.0).astype(i32) for v in ys]
    area = _edge(X[0], Y[0], X[1], Y[1], X[2], Y[2])
    back = area < 0
    # Both faces: a clockwise triangle is drawn as (v0, v2, v1).
    flip = back & (not cull_backfaces)
    X[1], X[2] = jnp.where(flip, X[2], X[1]), jnp.where(flip, X[1], X[2])
    Y[1], Y[2] = jnp.where(flip, Y[2], Y[1]), jnp.where(flip, Y[1], Y[2])
    ws[1], ws[2] = jnp.where(flip, ws[2], ws[1]), jnp.where(flip, ws[1], ws[2])
    area = jnp.abs(area)
    degenerate = live & (area == 0)
    culled = live & back & cull_backfaces
    draw = live & ~degenerate & ~culled

    # Pixel boxes: the centres (i S + S/2) within [min, max] of the snapped coordinates.
    def lo(v):
        return jnp.clip(-((half - v) // S), 0, None)  # ceil((v - S/2) / S), at least 0

    def hi(v, n):
        return jnp.clip((v - half) // S, None, n - 1)  # floor((v - S/2) / S), at most n - 1

    x0 = lo(jnp.minimum(jnp.minimum(X[0], X[1]), X[2]))
    x1 = hi(jnp.maximum(jnp.maximum(X[0], X[1]), X[2]), W)
    y0 = lo(jnp.minimum(jnp.minimum(Y[0], Y[1]), Y[2]))
    y1 = hi(jnp.maximum(jnp.maximum(Y[0], Y[1]), Y[2]), H)
    bw = jnp.maximum(x1 - x0 + 1, 0)
    bh = jnp.maximum(y1 - y0 + 1, 0)
    n = jnp.where(draw, bw * bh, 0)
    # NOTE: `lax.cumsum`, not `associative_scan`, for the per-triangle prefix sums: XLA:CPU
    # fused the whole triangle setup into every level of the associative scan and recomputed
    # it there (measured: the setup took 6x longer).
    room = jax.lax.cumsum(n.astype(f32)) <= f32(_MAX_SAMPLES)  # never wraps int32
    overflow = draw & ~room
    n = jnp.where(room, n, 0)
    start = jax.lax.cumsum(n) - n
    total = jnp.sum(n, dtype=i32)

    lane = jnp.arange(M, dtype=i32)  # (made here: the traced order stays the one the oracle checks)
    # The triangles that own samples, compacted in order (each owns at least one, so at most M
    # of them start inside a chunk of M samples), then a chunk of empty rows. One packed row
    # per owner (coordinates fit 16 bits: |X|, |Y| < 2^15), gathered once per sample.
    own = n > 0
    own_count = jnp.sum(own, dtype=i32)
    slot = jnp.where(own, jax.lax.cumsum(own.astype(i32)) - 1, T + M)
    tl = _top_left(X[1], Y[1], X[2], Y[2]) | (_top_left(X[2], Y[2], X[0], Y[0]) << 1) | (_top_left(X[0], Y[0], X[1], Y[1]) << 2)
    inv_w = [f32(1.0) / jnp.where(draw, v, f32(1.0)) for v in ws]
    inv_area = f32(1.0) / jnp.maximum(area, 1).astype(f32)
    bits = lambda v: jax.lax.bitcast_convert_type(v, i32)  # noqa: E731
    pack = lambda lo16, hi16: (lo16 & 0xFFFF) | (hi16 << 16)  # noqa: E731
    cols = [pack(X[k], Y[k]) for k in range(3)] + [
        pack(x0, y0), pack(jnp.maximum(bw, 1), tl.astype(i32)), start, *[bits(v) for v in inv_w], bits(inv_area),
        jnp.arange(T, dtype=i32),
    ]  # fmt: skip
    table = jnp.zeros((T + M, len(cols)), i32).at[slot].set(jnp.stack(cols, 1), mode="drop")
    # Rows past the owners start beyond every sample (the binary search never stops there).
    own_start = jnp.where(jnp.arange(T + M, dtype=i32) < own_count, table[:, 5], _MAX_SAMPLES + M)
    return SimpleNamespace(T=T, S=S, half=half, lane=lane, draw=draw, room=room, overflow=overflow, total=total,
                           own_count=own_count, table=table, own_start=own_start, near_ok=near_ok, behind=behind,
                           in_band=in_band, off_screen=off_screen, degenerate=degenerate, culled=culled)


@partial(jax.jit, static_argnames=("width", "height", "cull_backfaces", "chunk"))
def rasterize(
    xy: jax.Array,
    w: jax.Array,
    valid: jax.Array,
    near: jax.Array,
    zero: jax.Array,
    width: int,
    height: int,
    cull_backfaces: bool = False,
    chunk: int = 1 << 16,
):
    """Rasterise T triangles: xy (T, 3, 2) float32 screen positions (pixels), w (T, 3) float32
    view distances, valid (T,) bool (padding and what the caller drops); near () float32;
    zero () int32, a traced 0 (keeps float products unfused, see `metric.exact_product`).

    Returns (ids (height, width) int32, the index of the triangle each pixel shows or -1;
    depth (height, width) float32, its interpolated 1/w or 0; stats: a dict of int32 counts:
    `drawn` triangles that reached the sampling, `samples` box samples taken, `outside`
    triangles that could not show (behind the eye, or beyond the guard band and off the
    screen), and `dropped_<reason>` for `RASTER_DROP_REASONS` and "overflow": triangles that
    might have shown; "near" counts those crossing the near distance, "guard_band" those
    reaching past it while touching the screen).
    """
    W, H, M = int(width), int(height), int(chunk)
    t = _triangles(xy, w, valid, near, W, H, cull_backfaces, M)
    T, S, half, total, own_count, table, own_start = t.T, t.S, t.half, t.total, t.own_count, t.table, t.own_start
    i32, f32, lane = jnp.int32, jnp.float32, t.lane
    pixels = W * H
    bits = lambda v: jax.lax.bitcast_convert_type(v, i32)  # noqa: E731

    def samples(base):
        """The chunk of samples [base, base + M): pixel index (or `pixels`), depth bits and
        triangle. Each sample's owner: the one holding `base` (one binary search), then a
        count of the owners starting between it and the sample (a scatter of the next M
        owners' starts and a prefix sum), not a search per sample."""
        j = base + lane
        first = jnp.maximum(jnp.searchsorted(own_start, base, side="right").astype(i32) - 1, 0)
        first = jnp.minimum(first, jnp.maximum(own_count - 1, 0))
        nxt = jax.lax.dynamic_slice(own_start, (first + 1,), (M,)) - base
        marks = jnp.zeros(M, i32).at[jnp.where((nxt > 0) & (nxt < M), nxt, M)].add(1, mode="drop")
        r = table[jnp.minimum(first + jax.lax.associative_scan(jnp.add, marks), T + M - 1)]
        local = j - r[:, 5]
        bw_ = r[:, 4] & 0xFFFF
        px = (r[:, 3] << 16 >> 16) + local % bw_
        py = (r[:, 3] >> 16) + local // bw_
        cx, cy = px * S + half, py * S + half
        X0, X1, X2 = (r[:, k] << 16 >> 16 for k in range(3))
        Y0, Y1, Y2 = (r[:, k] >> 16 for k in range(3))
        e0 = _edge(X1, Y1, X2, Y2, cx, cy)
        e1 = _edge(X2, Y2, X0, Y0, cx, cy)
        e2 = _edge(X0, Y0, X1, Y1, cx, cy)
        tlb = r[:, 4] >> 16

        def cov(e, k):
            return (e > 0) | ((e == 0) & (((tlb >> k) & 1) == 1))

        inside = (j < total) & cov(e0, 0) & cov(e1, 1) & cov(e2, 2)
        fl = lambda v: jax.lax.bitcast_convert_type(v, f32)  # noqa: E731
        m = lambda a, c: exact_product(a, c, zero)  # noqa: E731
        iw0, iw1, iw2, ia = fl(r[:, 6]), fl(r[:, 7]), fl(r[:, 8]), fl(r[:, 9])
        depth = m((m(e0.astype(f32), iw0) + m(e1.astype(f32), iw1)) + m(e2.astype(f32), iw2), ia)
        pix = jnp.where(inside, py * W + px, pixels)
        return pix, bits(depth), r[:, 10]

    def sweep(body, init):
        def step(c):
            base, buf = c
            return base + M, body(base, buf)

        return jax.lax.while_loop(lambda c: c[0] < total, step, (i32(0), init))[1]

    def depth_body(base, zbuf):
        pix, key, _ = samples(base)
        return zbuf.at[pix].max(key, mode="drop")

    zbuf = sweep(depth_body, jnp.full(pixels, -1, i32))

    def id_body(base, ids):
        pix, key, t = samples(base)
        near_most = key == zbuf[jnp.minimum(pix, pixels - 1)]
        return ids.at[jnp.where(near_most, pix, pixels)].min(t, mode="drop")

    ids = sweep(id_body, jnp.full(pixels, T, i32))
    ids = jnp.where(ids < T, ids, -1).reshape(H, W)
    depth = jnp.where(zbuf >= 0, jax.lax.bitcast_convert_type(jnp.maximum(zbuf, 0), f32), 0.0).reshape(H, W)
    count = lambda mask: jnp.sum(mask, dtype=i32)  # noqa: E731
    stats = {
        "drawn": count(t.draw & t.room),
        "samples": total,
        "outside": count(valid & (t.behind | (t.near_ok & ~t.in_band & t.off_screen))),
        "dropped_near": count(valid & ~t.near_ok & ~t.behind),
        "dropped_guard_band": count(valid & t.near_ok & ~t.in_band & ~t.off_screen),
        "dropped_degenerate": count(t.degenerate),
        "dropped_backface": count(t.culled),
        "dropped_overflow": count(t.overflow),
    }
    return ids, depth, stats
