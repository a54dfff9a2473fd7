"""The traversal test `coarse_enough` in JAX, bit for bit the NumPy oracle's.

The float32 operations and their order are those of `jaxstream.lod.select.coarse_enough`
(see its docstring), so ties (a threshold exactly at a group's value) resolve the same way.

NOTE: XLA's CPU backend (and the GPU one) contracts `a * b + c` into one fused multiply-add,
which rounds once instead of twice and so differs from NumPy in the last bit (measured: 23%
of random float32 triples). Neither optimisation barriers nor `reduce_precision` stop it. A
bitwise XOR with a traced zero does: the product then has to be materialised as float32
before the add. `View.zero` carries that zero; it costs two integer ops per product.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["coarse_enough", "exact_product", "metric_distance", "projected_error", "sphere_visible", "FLT_MAX"]

FLT_MAX = jnp.float32(3.4028234663852886e38)


def exact_product(a: jax.Array, b: jax.Array, zero: jax.Array) -> jax.Array:
    """a * b rounded to float32 on its own (never fused into a following add)."""
    p = a * b
    return jax.lax.bitcast_convert_type(jax.lax.bitcast_convert_type(p, jnp.int32) ^ zero, jnp.float32)


def _world_centre(sphere: jax.Array, transform: jax.Array, zero: jax.Array):
    """W(c) of spheres (..., 4) under transforms (..., 3, 4), in the oracle's float32 order."""
    m = lambda a, b: exact_product(a, b, zero)  # noqa: E731
    cx, cy, cz = sphere[..., 0], sphere[..., 1], sphere[..., 2]
    w = transform
    wx = ((m(w[..., 0, 0], cx) + m(w[..., 0, 1], cy)) + m(w[..., 0, 2], cz)) + w[..., 0, 3]
    wy = ((m(w[..., 1, 0], cx) + m(w[..., 1, 1], cy)) + m(w[..., 1, 2], cz)) + w[..., 1, 3]
    wz = ((m(w[..., 2, 0], cx) + m(w[..., 2, 1], cy)) + m(w[..., 2, 2], cz)) + w[..., 2, 3]
    return wx, wy, wz


def metric_distance(
    sphere: jax.Array, eye: jax.Array, transform: jax.Array, scale: jax.Array, near: jax.Array, zero: jax.Array
) -> jax.Array:
    """max(near, |eye - W(c)| - r * s), in the oracle's float32 order."""
    m = lambda a, b: exact_product(a, b, zero)  # noqa: E731
    wx, wy, wz = _world_centre(sphere, transform, zero)
    dx, dy, dz = eye[0] - wx, eye[1] - wy, eye[2] - wz
    dist_centre = jnp.sqrt((m(dx, dx) + m(dy, dy)) + m(dz, dz))
    return jnp.maximum(near, dist_centre - m(sphere[..., 3], scale))


def sphere_visible(
    sphere: jax.Array, transform: jax.Array, scale: jax.Array, planes: jax.Array, zero: jax.Array
) -> jax.Array:
    """Frustum culling's test, bit for bit `jaxstream.lod.select.sphere_in_frustum`: False only
    for a sphere (W(c), r * s) entirely outside one of the planes (P, 4) (inward unit normals;
    a plane's d may be inf). sphere (..., 4), transform (..., 3, 4), scale (...)."""
    m = lambda a, b: exact_product(a, b, zero)  # noqa: E731
    wx, wy, wz = _world_centre(sphere, transform, zero)
    reach = -m(sphere[..., 3], scale)
    inside = None
    for k in range(planes.shape[0]):
        a, b, c, d = planes[k, 0], planes[k, 1], planes[k, 2], planes[k, 3]
        ok = ((m(a, wx) + m(b, wy)) + m(c, wz)) + d >= reach
        inside = ok if inside is None else inside & ok
    return inside


def coarse_enough(
    sphere: jax.Array,
    error: jax.Array,
    eye: jax.Array,
    transform: jax.Array,
    scale: jax.Array,
    threshold: jax.Array,
    near: jax.Array,
    error_scale: jax.Array,
    zero: jax.Array,
) -> jax.Array:
    """The test for many metrics, each with its own instance.

    sphere (..., 4), error (...), transform (..., 3, 4), scale (...); eye (3,) and the
    scalars broadcast. Returns a bool array of shape (...).
    """
    distance = metric_distance(sphere, eye, transform, scale, near, zero)
    lhs = jnp.minimum(error * scale, FLT_MAX)
    rhs = (threshold * error_scale) * distance
    return lhs >= rhs


def projected_error(
    sphere: jax.Array, error: jax.Array, eye: jax.Array, transform: jax.Array, scale: jax.Array, near: jax.Array, zero
) -> jax.Array:
    """e * s / distance, for readbacks only (never for decisions)."""
    return jnp.minimum(error * scale, FLT_MAX) / metric_distance(sphere, eye, transform, scale, near, zero)
