"""Frustum culling of axis-aligned boxes as the sample does it, in JAX, bit for bit the oracle's.

A box (lo, hi) in object space is projected by its 8 corners with M = P [W; 0 0 0 1], P the
camera's culling view-projection (`Camera.cull_matrix()`: reversed depth, y down) and W the
instance's transform; the box is out of view when every corner lies outside one and the same
clip plane (x < -w, x > w, y < -w, y > w, z < 0 beyond the far plane, z > w before the near
plane, or w <= 0 behind the eye). The float32 operations and their order are those of
`jaxstream.lod.select.box_in_frustum` (its module docstring), every product rounded on its own
(`metric.exact_product`), so a corner exactly on a plane decides the same way. The oracle ANDs
per-corner outcodes; here each plane is tested on all corners at once and the box is out
when some plane holds them all: the same rule.

`instance_matrices` makes M once per instance and frame (the traversal gathers it per item);
`box_visible` tests boxes against it. `cull_frustum` is the host side: what a camera gives a
mode to cull with (its view-projection for boxes, its planes for spheres).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .metric import exact_product
from .types import culling_bounds

__all__ = ["instance_matrices", "box_corners", "corners_in_frustum", "box_visible", "cull_frustum"]


def instance_matrices(matrix: jax.Array, transform: jax.Array, zero: jax.Array) -> jax.Array:
    """M = P [W; 0 0 0 1] for the view-projection P (4, 4) and transforms W (..., 3, 4):
    (..., 4, 4) float32, in the oracle's order (`lod.select.cull_matrices`)."""
    m = lambda a, b: exact_product(a, b, zero)  # noqa: E731
    p, w = matrix, transform
    rows = []
    for i in range(4):
        cols = []
        for j in range(4):
            v = (m(p[i, 0], w[..., 0, j]) + m(p[i, 1], w[..., 1, j])) + m(p[i, 2], w[..., 2, j])
            cols.append(v + p[i, 3] if j == 3 else v)
        rows.append(jnp.stack(cols, axis=-1))
    return jnp.stack(rows, axis=-2)


def box_corners(box: jax.Array, matrices: jax.Array, zero: jax.Array) -> list:
    """The 8 corners of boxes (..., 6) projected by their matrices (..., 4, 4): a list (corner
    n takes the high coordinate of axis a where bit a of n is set) of [x, y, z, w] clip
    coordinates, each (...) float32 in the oracle's order."""
    m = lambda a, b: exact_product(a, b, zero)  # noqa: E731
    lo, hi = box[..., 0:3], box[..., 3:6]
    # Per clip row i and axis a, the products with the low and the high coordinate; a corner
    # picks one of each axis (bit a of the corner number: the high one).
    prod = [[(m(matrices[..., i, a], lo[..., a]), m(matrices[..., i, a], hi[..., a])) for a in range(3)]
            for i in range(4)]  # fmt: skip
    corners = []
    for n in range(8):
        pick = [(n >> a) & 1 for a in range(3)]
        corners.append([((prod[i][0][pick[0]] + prod[i][1][pick[1]]) + prod[i][2][pick[2]]) + matrices[..., i, 3]
                        for i in range(4)])  # fmt: skip
    return corners


def corners_in_frustum(corners: list) -> jax.Array:
    """False where all 8 projected corners (`box_corners`) lie outside one clip plane."""
    planes = (
        lambda x, y, z, w: x < -w,
        lambda x, y, z, w: x > w,
        lambda x, y, z, w: y < -w,
        lambda x, y, z, w: y > w,
        lambda x, y, z, w: z < 0,
        lambda x, y, z, w: z > w,
        lambda x, y, z, w: w <= 0,
    )
    out = None
    for outside in planes:
        every = None
        for h in corners:
            t = outside(*h)
            every = t if every is None else every & t
        out = every if out is None else out | every
    return ~out


def box_visible(box: jax.Array, matrices: jax.Array, zero: jax.Array) -> jax.Array:
    """False only for boxes (..., 6) whose 8 corners all lie outside one clip plane of their
    matrices (..., 4, 4) (`instance_matrices`, broadcast against the boxes)."""
    return corners_in_frustum(box_corners(box, matrices, zero))


def cull_frustum(camera, mode: str) -> np.ndarray | None:
    """What a culling mode (`types.CULLING_MODES`) culls against, for a camera (float32):
    boxes, its view-projection `Camera.cull_matrix()` (4, 4); spheres, its planes
    `Camera.frustum_planes()` (6, 4); off, None."""
    bounds = culling_bounds(mode)
    if bounds is None:
        return None
    return (camera.cull_matrix() if bounds == "boxes" else camera.frustum_planes()).astype(np.float32)
