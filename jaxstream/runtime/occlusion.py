"""HiZ occlusion culling as the sample does it, in JAX: the pyramid and the box test.

The depth is reversed-Z: clip z / w of the culling view-projection (`Camera.cull_matrix()`),
1 at the near plane, 0 at the far plane; 0 is also what an empty pixel holds, so nothing
empty ever occludes.

The pyramid (`hiz_pyramid`) of a W x H depth image lives in a square power-of-two texture of
side P, the smallest power of two >= max(W, H) // 2 (at least 1), with log2(P) + 1 levels.
Level 0 is half resolution: its used size is (W // 2, H // 2) (a side under 1 is taken as 1:
the sample's texture would have no texel there) and its texel (i, j) is the min (the
farthest depth) of the full-resolution texels (min(2i, W - 2) + {0, 1}, min(2j, H - 2) +
{0, 1}), the sample's clamped reads (also clamped into the image, for sides under 2). Each
further level halves the used size, rounding up, and takes the min of each 2 x 2 block of
the level before, an edge texel standing in for the texels past the used area. All levels
are stored flat, level after level, each row-major over its used size (`HizLayout`): about
4/3 of a quarter of the image, instead of a padded P x P texture per level.

The test (`boxes_unoccluded`) projects a box's 8 corners with M = P W (`culling.box_corners`,
the corners of the frustum test, bit for bit) and returns the sample's gate parts:

  in_frustum  the AND of the corners' outcodes is 0 (`culling.box_visible`)
  clip_valid  every corner has |w| >= 1.2e-7, none lies beyond the far plane (z < 0) or
              behind the eye (w <= 0)
  size        the screen rectangle (clipMax.xy - clipMin.xy) / 2 * viewport, of the corners'
              clip (x, y) / |w| clamped to [-1, 1], is wider or taller than 1 pixel
  hiz         clipMax.z (the nearest corner's z / |w|) >= the pyramid's depth - 2 / 2^24,
              the depth read by one bilinear-footprint min fetch:
                uv = (clip * 0.5 + 0.5) * used / P per axis, capped at (used - 2) / P;
                L  = ceil(log2(max over the axes of (uvMax - uvMin) * P)), one less where on
                     both axes fract(uvMin * n) + (uvMax - uvMin) * n <= 2, n = P 2^(1 - L);
                the min of the 2 x 2 texels floor(c * (P >> L) - 0.5) and the next, c the
                centre of the uv rectangle, at level clamp(L, 0, levels - 1), each texel
                index clamped to the level's used size (the sampler's clamp to edge).
              L is the exact ceil(log2(.)) (from the float's exponent; the GPU's log2 is an
              approximation). Where clip_valid is false, size and hiz are computed on a
              rectangle of zeros (the gate never reads them there).

The gate (`OcclusionTest.visible`): in_frustum and (not clip_valid or (size and hiz)). The
NumPy oracle is `jaxstream.reference.occlusion`, which reaches the same bits box by box.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .culling import box_corners, corners_in_frustum
from .metric import exact_product
from .raster import project, rasterize
from .types import pytree_dataclass

__all__ = [
    "HizLayout",
    "OcclusionStatic",
    "OcclusionTest",
    "Occluders",
    "hiz_pyramid",
    "boxes_unoccluded",
    "reversed_depth",
    "scene_occluders",
    "occluder_triangles",
    "draw_depth",
    "depth_map",
    "EPSILON",
    "DEPTH_NUDGE",
    "SMALL_PIXELS",
]

EPSILON = np.float32(1.2e-7)  # |w| below this: the corner is not valid (the sample's c_epsilon)
DEPTH_NUDGE = np.float32(2.0 / (1 << 24))  # the sample's c_depthNudge
SMALL_PIXELS = np.float32(8.0)  # two-pass culling: a small instance's rectangle (pixels per side, at most)


@dataclass(frozen=True)
class HizLayout:
    """Where the levels of the pyramid of a width x height depth image lie (static).

      side     P, the texture's side (a power of two)
      levels   log2(P) + 1
      sizes    (w, h) used per level
      offsets  first flat texel of each level; `texels` in all
      factors  the sample's hizSizeFactors: used / P and (used - 2) / P per axis, float32
    """

    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 1 <= v <= 1 << 14:
                raise ValueError(f"HizLayout: {name} must be an int in [1, 16384] pixels, got {v!r}")

    @property
    def side(self) -> int:
        dim, p = max(self.width, self.height) // 2, 1
        while p < dim:
            p *= 2
        return p

    @property
    def levels(self) -> int:
        return self.side.bit_length()

    @property
    def sizes(self) -> tuple:
        w, h = max(1, self.width // 2), max(1, self.height // 2)
        out = [(w, h)]
        for _ in range(1, self.levels):
            w, h = (w + 1) // 2, (h + 1) // 2
            out.append((w, h))
        return tuple(out)

    @property
    def offsets(self) -> tuple:
        out, at = [], 0
        for w, h in self.sizes:
            out.append(at)
            at += w * h
        return tuple(out)

    @property
    def texels(self) -> int:
        return sum(w * h for w, h in self.sizes)

    @property
    def factors(self) -> tuple:
        (w, h), p = self.sizes[0], np.float32(self.side)
        f = np.float32
        return (f(w) / p, f(h) / p, f(w - 2) / p, f(h - 2) / p)


class OcclusionTest(NamedTuple):
    """The sample's gate parts for a set of boxes (bool arrays of the boxes' shape), and
    `small`: the screen rectangle is at most 8 pixels wide and at most 8 tall (what the
    second pass of two-pass culling skips an instance by, `SMALL_PIXELS`)."""

    in_frustum: jax.Array
    clip_valid: jax.Array
    size: jax.Array
    hiz: jax.Array
    small: jax.Array

    @property
    def visible(self) -> jax.Array:
        """in_frustum and (not clip_valid or (size and hiz)): the culling gate with occlusion on."""
        return self.in_frustum & (~self.clip_valid | (self.size & self.hiz))


def reversed_depth(inv_w: jax.Array, dmap: jax.Array, zero: jax.Array) -> jax.Array:
    """The rasteriser's depth (1 / w, 0 where empty) as the sample's reversed-Z depth
    max(a * (1 / w) + b, 0) (`dmap` (2,) = (a, b), `depth_map`: clip z / w = a / w + b; beyond
    the far plane, where the sample's depth clipping draws nothing, 0; 0 where empty)."""
    z = exact_product(dmap[0], inv_w, zero) + dmap[1]
    return jnp.where(inv_w > 0, jnp.maximum(z, jnp.float32(0.0)), jnp.float32(0.0))


def hiz_pyramid(depth: jax.Array) -> jax.Array:
    """The flat min pyramid (`HizLayout(W, H).texels`,) float32 of a (H, W) reversed-Z depth
    image (the module docstring)."""
    H, W = depth.shape
    layout = HizLayout(int(W), int(H))
    w0, h0 = layout.sizes[0]

    def reads(n, size):
        base = np.minimum(2 * np.arange(n), size - 2)
        return [np.clip(base + d, 0, size - 1) for d in (0, 1)]

    rows, cols = reads(h0, H), reads(w0, W)
    level = None
    for r in rows:
        for c in cols:
            v = depth[r][:, c]
            level = v if level is None else jnp.minimum(level, v)
    flat = [level.reshape(-1)]
    for w, h in layout.sizes[1:]:
        ph, pw = level.shape
        edge = jnp.pad(level, ((0, 2 * h - ph), (0, 2 * w - pw)), mode="edge")
        level = edge.reshape(h, 2, w, 2).min(axis=(1, 3))
        flat.append(level.reshape(-1))
    return jnp.concatenate(flat)


def _ceil_log2(x: jax.Array) -> jax.Array:
    """ceil(log2(x)) exactly, int32, for float32 x > 0 (0 for x <= 0: any level <= 0 reads level 0)."""
    mant, exp = jnp.frexp(x)
    return jnp.where(x > 0, jnp.where(mant == 0.5, exp - 1, exp), 0).astype(jnp.int32)


def boxes_unoccluded(box: jax.Array, matrices: jax.Array, pyramid: jax.Array, viewport: tuple, zero: jax.Array):
    """The sample's gate parts (`OcclusionTest`) for boxes (..., 6) under matrices (..., 4, 4)
    (M = P W, `culling.instance_matrices`) against a flat pyramid (`hiz_pyramid`) of a
    viewport (width, height) depth image (the module docstring)."""
    m = lambda a, b: exact_product(a, b, zero)  # noqa: E731
    f32, i32 = jnp.float32, jnp.int32
    layout = HizLayout(int(viewport[0]), int(viewport[1]))
    corners = box_corners(box, matrices, zero)
    in_frustum = corners_in_frustum(corners)
    valid = None
    lo = hi = None
    for x, y, z, w in corners:
        ok = ~((-EPSILON < w) & (w < EPSILON)) & ~(z < 0) & ~(w <= 0)  # no outcode bit 16 or 64
        valid = ok if valid is None else valid & ok
        aw = jnp.abs(w)
        c = jnp.stack([x / aw, y / aw, z / aw], axis=-1)
        lo = c if lo is None else jnp.minimum(lo, c)
        hi = c if hi is None else jnp.maximum(hi, c)
    lo = jnp.where(valid[..., None], lo, f32(0.0))
    hi = jnp.where(valid[..., None], hi, f32(0.0))
    lo_xy, hi_xy = jnp.clip(lo[..., :2], -1.0, 1.0), jnp.clip(hi[..., :2], -1.0, 1.0)
    port = jnp.asarray(np.array(viewport, np.float32))
    rect = m((hi_xy - lo_xy) * f32(0.5), port)
    size = (rect[..., 0] > 1.0) | (rect[..., 1] > 1.0)
    small = (rect[..., 0] <= SMALL_PIXELS) & (rect[..., 1] <= SMALL_PIXELS)

    fx, fy, cx, cy = layout.factors
    factor, cap = jnp.asarray(np.array([fx, fy], np.float32)), jnp.asarray(np.array([cx, cy], np.float32))
    uv_lo = jnp.minimum(m(lo_xy * f32(0.5) + f32(0.5), factor), cap)
    uv_hi = jnp.minimum(m(hi_xy * f32(0.5) + f32(0.5), factor), cap)
    extent = uv_hi - uv_lo
    P = layout.side
    level = _ceil_log2(jnp.maximum(extent[..., 0] * f32(P), extent[..., 1] * f32(P)))
    n = jnp.ldexp(f32(P), 1 - jnp.maximum(level, 1))[..., None]  # the side of level L - 1
    scaled = uv_lo * n
    fits = jnp.all((scaled - jnp.floor(scaled)) + extent * n <= 2.0, axis=-1)
    level = jnp.clip(level - (fits & (level >= 1)).astype(i32), 0, layout.levels - 1)
    sizes = jnp.asarray(np.array(layout.sizes, np.int32))
    used = sizes[level]  # (..., 2)
    offset = jnp.asarray(np.array(layout.offsets, np.int32))[level]
    side = jnp.right_shift(i32(P), level).astype(f32)[..., None]
    centre = (uv_lo + uv_hi) * f32(0.5)
    t0 = jnp.floor(centre * side - f32(0.5)).astype(i32)
    depth = None
    for dy in (0, 1):
        ty = jnp.clip(t0[..., 1] + dy, 0, used[..., 1] - 1)
        for dx in (0, 1):
            tx = jnp.clip(t0[..., 0] + dx, 0, used[..., 0] - 1)
            v = pyramid[offset + ty * used[..., 0] + tx]
            depth = v if depth is None else jnp.minimum(depth, v)
    hiz = hi[..., 2] >= depth - DEPTH_NUDGE
    return OcclusionTest(in_frustum, valid, size, hiz, small)


# ---------------------------------------------------------------------------- the frame's depth


@dataclass(frozen=True)
class OcclusionStatic:
    """Occlusion culling's static settings (`StreamingConfig(occlusion=True)`): the depth
    image's size (the cameras' viewport), the triangles it draws at most (per pass), and
    whether a second pass runs (`two_pass`, `runtime.occluded`)."""

    width: int
    height: int
    max_triangles: int
    two_pass: bool = False

    @property
    def viewport(self) -> tuple:
        return (self.width, self.height)

    @property
    def layout(self) -> HizLayout:
        return HizLayout(self.width, self.height)


@pytree_dataclass
class Occluders:
    """The triangles the depth image is drawn from (occlusion culling only).

      cluster_first  (C,) int32        first row of each global cluster's triangles in `corners`
                                       (its count: `SceneArrays.cluster_link[:, 1]`)
      corners        (T, 3, 3) float32 object-space corners of every triangle, each distinct
                                       asset once (unique copies of one asset share its rows)
    """

    cluster_first: jax.Array
    corners: jax.Array


def scene_occluders(scene, to_device: bool = True) -> Occluders:
    """The scene's `Occluders` (global cluster ids as `scene_arrays` numbers them)."""
    rows: dict[int, int] = {}
    blocks, first = [], []
    at = 0
    for a in scene.assets:
        if id(a) not in rows:
            rows[id(a)] = at
            blocks.append(np.asarray(a.vertices, np.float32)[np.asarray(a.triangles)])
            at += int(a.triangles.shape[0])
        first.append(rows[id(a)] + np.asarray(a.cluster_triangle_offset, np.int64))
    corners = np.concatenate(blocks) if blocks else np.zeros((0, 3, 3), np.float32)
    if corners.shape[0] >= 1 << 31:
        raise ValueError("scene_occluders: more than 2^31 triangles")
    out = Occluders(cluster_first=np.concatenate(first).astype(np.int32), corners=corners.astype(np.float32))
    return jax.tree_util.tree_map(jnp.asarray, out) if to_device else out


def depth_map(camera) -> np.ndarray:
    """(a, b) float32 of a camera: its culling projection's reversed depth is a / w + b
    (`Camera.cull_matrix()`: n f / (f - n) and -n / (f - n); an infinite far plane: n and 0)."""
    n, f = float(camera.near), float(camera.far)
    if np.isinf(f):
        return np.array([n, 0.0], np.float32)
    return np.array([n * f / (f - n), -n / (f - n)], np.float32)


def occluder_triangles(occ: Occluders, cluster_link, transform, render_instance, render_cluster, render_count,
                       capacity: int, zero, first=0):  # fmt: skip
    """The first rendered clusters from render-list entry `first` on whose triangles fit
    `capacity` (whole clusters, in render order; the first that does not fit ends the
    drawing): (world corners (capacity, 3, 3), valid (capacity,), clusters not drawn (),
    triangles drawn ()). Clusters past the render list's capacity are not drawn either."""
    i32 = jnp.int32
    R = render_cluster.shape[0]
    pos = jnp.arange(R, dtype=i32)
    live = (pos >= first) & (pos < jnp.minimum(render_count, R))
    count = jnp.where(live, cluster_link[render_cluster, 1], 0)
    end = jnp.cumsum(count)
    fits = live & (end <= capacity)
    drawn = jnp.sum(jnp.where(fits, count, 0), dtype=i32)
    undrawn = jnp.sum(live & ~fits, dtype=i32) + jnp.maximum(render_count - jnp.maximum(first, R), 0)
    slot = jnp.arange(capacity, dtype=i32)
    owner = jnp.minimum(jnp.searchsorted(end, slot, side="right").astype(i32), R - 1)
    valid = slot < drawn
    row = occ.cluster_first[render_cluster[owner]] + slot - (end[owner] - count[owner])
    p = occ.corners[jnp.where(valid, row, 0)]  # (capacity, 3, 3)
    t = transform[render_instance[owner]][:, None]  # (capacity, 1, 3, 4)
    m = lambda a, b: exact_product(a, b, zero)  # noqa: E731
    world = jnp.stack([((m(t[..., r, 0], p[..., 0]) + m(t[..., r, 1], p[..., 1])) + m(t[..., r, 2], p[..., 2]))
                       + t[..., r, 3] for r in range(3)], axis=-1)  # fmt: skip
    return world, valid, undrawn, drawn


def draw_depth(occ: Occluders, arrays, render_instance, render_cluster, render_count, raster_view, dmap, near,
               static: OcclusionStatic, zero, first=0):  # fmt: skip
    """The reversed-Z depth image (height, width) of the rendered clusters from render-list
    entry `first` on, and (clusters not drawn, triangles drawn). `raster_view` (5, 3): eye,
    right, up, forward, (k, 0, 0) (`raster.camera_rows`); `dmap` (2,): `depth_map`."""
    world, valid, undrawn, drawn = occluder_triangles(occ, arrays.cluster_link, arrays.instance_transform,
                                                      render_instance, render_cluster, render_count,
                                                      static.max_triangles, zero, first)  # fmt: skip
    W, H = static.viewport
    xy, w = project(world, raster_view[0], raster_view[1], raster_view[2], raster_view[3], raster_view[4, 0], W, H,
                    zero)  # fmt: skip
    _, inv_w, _ = rasterize(xy, w, valid, near, zero, W, H)
    return reversed_depth(inv_w, dmap, zero), undrawn, drawn
