"""The oracle of HiZ occlusion culling (`jaxstream.runtime.occlusion`): one texel, one box at a time.

The rules are the runtime module's (its docstring); this module restates them in its own
code, plain loops over NumPy float32 scalars:

- the texture side P: the smallest power of two >= max(W, H) // 2 (at least 1); log2(P) + 1
  levels; level 0's used size (max(1, W // 2), max(1, H // 2)), then halved rounding up;
- level 0 texel (i, j): min over the depth texels at column min(2i, W - 2) + {0, 1} and row
  min(2j, H - 2) + {0, 1}, each also kept inside the image; level k + 1 texel (i, j): min
  over the level k texels 2i + {0, 1}, 2j + {0, 1}, an index past the used size read at the
  last texel;
- per box: the 8 corners h = M (x, y, z, 1) (products rounded one by one, sums left to
  right), outcodes, validity, the clip rectangle, the size test, the level (the smallest L
  with 2^L >= the rectangle's largest side in level-0 texels, less one where the finer
  level's 2 x 2 footprint holds it), the min of the footprint's 4 texels, and the compare;
  and whether the rectangle is at most 8 pixels on each side (two-pass culling's small
  instances).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["texture_side", "pyramid_levels", "occlusion_parts", "occlusion_visible"]

f32 = np.float32
_EPS = f32(1.2e-7)
_NUDGE = f32(2.0) / f32(16777216.0)


def texture_side(width: int, height: int) -> int:
    """P: the smallest power of two at least max(width, height) // 2 (1 at least)."""
    want = max(width, height) // 2
    side = 1
    while side < want:
        side <<= 1
    return side


def pyramid_levels(depth) -> list:
    """The levels (2-D float32 arrays, rows by columns over their used sizes) of a depth image."""
    d = np.asarray(depth, f32)
    H, W = d.shape
    n_levels = int(round(math.log2(texture_side(W, H)))) + 1
    w, h = max(1, W // 2), max(1, H // 2)
    first = np.zeros((h, w), f32)
    for j in range(h):
        ys = [min(max(min(2 * j, H - 2) + k, 0), H - 1) for k in (0, 1)]
        for i in range(w):
            xs = [min(max(min(2 * i, W - 2) + k, 0), W - 1) for k in (0, 1)]
            first[j, i] = min(d[y, x] for y in ys for x in xs)
    levels = [first]
    for _ in range(1, n_levels):
        prev = levels[-1]
        ph, pw = prev.shape
        nh, nw = -(-ph // 2), -(-pw // 2)
        nxt = np.zeros((nh, nw), f32)
        for j in range(nh):
            for i in range(nw):
                nxt[j, i] = min(prev[min(2 * j + a, ph - 1), min(2 * i + b, pw - 1)] for a in (0, 1) for b in (0, 1))
        levels.append(nxt)
    return levels


def _corner(m, box, n):
    x = box[3 if n & 1 else 0]
    y = box[4 if n & 2 else 1]
    z = box[5 if n & 4 else 2]
    return [f32(f32(f32(f32(m[i, 0] * x) + f32(m[i, 1] * y)) + f32(m[i, 2] * z)) + m[i, 3]) for i in range(4)]


def _level_of(extent: float) -> int:
    """The smallest integer L with 2^L >= extent (0 for extent <= 0)."""
    if extent <= 0:
        return 0
    mant, exp = math.frexp(extent)
    return exp - 1 if mant == 0.5 else exp


def _one_box(box, m, levels, viewport):
    W, H = viewport
    P = texture_side(W, H)
    codes = []
    valid = True
    lo = [math.inf] * 3
    hi = [-math.inf] * 3
    for n in range(8):
        x, y, z, w = _corner(m, box, n)
        code = (1 if x < -w else 0) | (2 if x > w else 0) | (4 if y < -w else 0) | (8 if y > w else 0)
        code |= (16 if z < 0 else 0) | (32 if z > w else 0) | (64 if w <= 0 else 0)
        codes.append(code)
        if (-_EPS < w < _EPS) or code & (16 | 64):
            valid = False
        aw = abs(w)
        for a, v in enumerate((x, y, z)):
            q = f32(v / aw) if aw != 0 else f32(math.copysign(math.inf, v) if v != 0 else math.nan)
            lo[a], hi[a] = min(lo[a], q), max(hi[a], q)
    common = 127
    for c in codes:
        common &= c
    in_frustum = common == 0
    if not valid:
        lo, hi = [f32(0.0)] * 3, [f32(0.0)] * 3
    lo_xy = [min(max(v, f32(-1.0)), f32(1.0)) for v in lo[:2]]
    hi_xy = [min(max(v, f32(-1.0)), f32(1.0)) for v in hi[:2]]
    rect = [f32(f32(f32(hi_xy[a] - lo_xy[a]) * f32(0.5)) * f32(viewport[a])) for a in (0, 1)]
    size = rect[0] > 1.0 or rect[1] > 1.0
    small = rect[0] <= 8.0 and rect[1] <= 8.0
    used0 = (max(1, W // 2), max(1, H // 2))
    uv_lo, uv_hi = [], []
    for a in (0, 1):
        factor = f32(used0[a]) / f32(P)
        cap = f32(used0[a] - 2) / f32(P)
        uv_lo.append(min(f32(f32(f32(lo_xy[a] * f32(0.5)) + f32(0.5)) * factor), cap))
        uv_hi.append(min(f32(f32(f32(hi_xy[a] * f32(0.5)) + f32(0.5)) * factor), cap))
    extent = [f32(uv_hi[a] - uv_lo[a]) for a in (0, 1)]
    L = _level_of(float(max(f32(extent[0] * f32(P)), f32(extent[1] * f32(P)))))
    if L >= 1:
        finer = f32(P / 2 ** (L - 1))
        if all(f32(f32(f32(uv_lo[a] * finer) - f32(math.floor(f32(uv_lo[a] * finer)))) + f32(extent[a] * finer)) <= 2.0
               for a in (0, 1)):  # fmt: skip
            L -= 1
    L = min(max(L, 0), len(levels) - 1)
    tex = levels[L]
    side = f32(P >> L)
    texels = []
    for a in (0, 1):
        centre = f32(f32(uv_lo[a] + uv_hi[a]) * f32(0.5))
        first = int(math.floor(f32(f32(centre * side) - f32(0.5))))
        limit = tex.shape[1 - a] - 1
        texels.append([min(max(first + k, 0), limit) for k in (0, 1)])
    depth = min(tex[ty, tx] for ty in texels[1] for tx in texels[0])
    hiz = bool(hi[2] >= f32(depth - _NUDGE))
    return in_frustum, valid, size, hiz, small


def occlusion_parts(box, matrices, levels, viewport) -> tuple:
    """(in_frustum, clip_valid, size, hiz, small) (N,) bool for boxes (N, 6) under matrices
    (N, 4, 4) (or one (4, 4) for all; M = P W, `jaxstream.lod.select.cull_matrices`), against
    the levels of `pyramid_levels` of a viewport (width, height) image."""
    b = np.asarray(box, f32).reshape(-1, 6)
    m = np.asarray(matrices, f32)
    if m.ndim == 2:
        m = np.broadcast_to(m, (b.shape[0], 4, 4))
    out = np.zeros((5, b.shape[0]), bool)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for k in range(b.shape[0]):
            out[:, k] = _one_box(b[k], m[k], levels, tuple(int(v) for v in viewport))
    return tuple(out)


def occlusion_visible(box, matrices, levels, viewport) -> np.ndarray:
    """The gate: in_frustum and (not clip_valid or (size and hiz))."""
    inside, valid, size, hiz, _ = occlusion_parts(box, matrices, levels, viewport)
    return inside & (~valid | (size & hiz))
