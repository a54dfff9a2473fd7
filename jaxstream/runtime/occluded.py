"""A frame's traversal under HiZ occlusion culling, one pass or two, and the depth it leaves.

The single pass (the sample's default with culling on): the traversal tests every box against
the last frame's view-projection and the pyramid of the depth the last frame drew
(`View.frustum`, `View.hiz`); then this frame's rendered clusters are drawn at this frame's
camera, and their pyramid is what the next frame tests against.

Two passes (`OcclusionStatic.two_pass`, the sample's "two-pass culling",
`traversal.traversal_two_pass`): the first pass is the single pass; its rendered clusters are
drawn and reduced to a pyramid; the second pass walks again with this frame's view-projection
against that pyramid and renders what the first pass culled and this frame sees. The second
pass's clusters are drawn onto the first pass's depth (the nearer depth wins: the larger
reversed-Z value), and the pyramid of that is the next frame's. Each pass draws at most
`max_triangles` triangles of its own clusters.

Both ways, the frame's `OcclusionCounts`: rendered clusters not drawn into the depth (past
the triangle capacity or the render list's), the triangles drawn, and with two passes the
clusters the second pass rendered.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .occlusion import OcclusionStatic, Occluders, draw_depth, hiz_pyramid
from .traversal import traversal_run, traversal_two_pass

__all__ = ["OcclusionCounts", "occluded_traversal"]


class OcclusionCounts(NamedTuple):
    """What a frame's depth drawing did (int32 scalars; `second_pass_clusters` None with one pass)."""

    undrawn_clusters: jax.Array
    drawn_triangles: jax.Array
    second_pass_clusters: "jax.Array | None" = None


def occluded_traversal(scene, view, work, config, shape, residency, occluders: Occluders, raster_view, dmap,
                       static: OcclusionStatic, now_frustum=None):  # fmt: skip
    """The traversal with occlusion culling and the frame's depth (the module docstring).
    `view`: the frame's view with the last frame's view-projection and pyramid; `raster_view`
    (5, 3) and `dmap` (2,): this frame's camera as the rasteriser and the depth map take it
    (`raster.camera_rows`, `occlusion.depth_map`); `now_frustum` (4, 4), two passes only:
    this frame's view-projection.

    Returns (traversal_run's outputs as a tuple, the next frame's pyramid, OcclusionCounts)."""

    def draw(work, count, first=0):
        return draw_depth(occluders, scene, work.render_instance, work.render_cluster, count, raster_view, dmap,
                          view.near, static, view.zero, first)  # fmt: skip

    if not static.two_pass:
        out = traversal_run(scene, view, work, config, shape, residency, "frustum", static.viewport)
        depth, undrawn, drawn = draw(out[1], out[0].render_count)
        return out, hiz_pyramid(depth), OcclusionCounts(undrawn, drawn)
    if now_frustum is None:
        raise ValueError("occluded_traversal: two-pass culling needs this frame's view-projection (now_frustum)")

    def between(work0, result0):
        depth0, undrawn0, drawn0 = draw(work0, result0.render_count)
        return hiz_pyramid(depth0), (depth0, undrawn0, drawn0)

    out, first_count, (depth0, undrawn0, drawn0) = traversal_two_pass(scene, view, now_frustum, work, config, shape,
                                                                      residency, static.viewport, between)  # fmt: skip
    result = out[0]
    depth1, undrawn1, drawn1 = draw(out[1], result.render_count, first_count)
    counts = OcclusionCounts(undrawn0 + undrawn1, drawn0 + drawn1, result.render_count - first_count)
    return out, hiz_pyramid(jnp.maximum(depth0, depth1)), counts

