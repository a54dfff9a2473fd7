"""The LoD traversal (docs/design.md; the sample's `traversal_run`) as a pure JAX pass.

Two work lists, walked in chunks of fixed width (by `lax.while_loop`s whose trip count follows
the work actually done, or for `RuntimeConfig.schedule` "unrolled" by one step per
breadth-first level of the scene in a loop of static trip count; docs/design.md):

1. Node items (instance, node), seeded with every instance's root. Each item tests its up to
   `max_children` children with `coarse_enough`; passing inner nodes are appended to the node
   list, passing group leaves to the group list.
2. Traversed groups (instance, group). Each tests its clusters: a cluster is rendered when it
   has no generating group, or its generating group does not pass `coarse_enough` (it is fine
   enough), or -- when streaming -- that group is not resident (the finest detail available).

Order (documented, deterministic): lists are filled in item order, and within an item in
child (or cluster) order, by exclusive prefix sums. The render list is therefore the order in
which a breadth-first traversal meets the clusters.

Capacities: items beyond a list's capacity are dropped (scatter with `mode="drop"` to an index
past the end), counters keep counting, and `error_bits` records the overflow.

Culling (static `culling`, `types.CULLING_MODES`; "off" traces none of it). An instance is in
view when its root node's box is (`culling.box_visible`, the sample's 8-corner test with the
view-projection `View.frustum`; the "_spheres" modes: its root's sphere against the frustum's
planes, `metric.sphere_visible`). "frustum" (raster): roots of out-of-view instances are not
seeded, and a child node (inner or group leaf) or a cluster whose own box (sphere) is out of
view is neither visited, requested nor rendered. "error_scale" (ray tracing): nothing is
dropped; every test of an out-of-view instance uses `View.culled_error_scale` in place of
`View.error_scale`. Occlusion culling (static `occlusion`, raster boxes only): every box test
(the instances' roots, child nodes, clusters) is the sample's gate against the pyramid
`View.hiz` as well (`occlusion.boxes_unoccluded`): a hidden child is neither visited,
requested nor aged, a hidden cluster not rendered; a traversed group's age is reset whatever
its clusters' tests say.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .culling import box_visible, instance_matrices
from .occlusion import boxes_unoccluded
from .metric import FLT_MAX, coarse_enough, metric_distance, sphere_visible
from .types import CULLING_MODES, ERROR_BITS, RuntimeConfig, SceneArrays, TraversalResult, View, culling_bounds, culling_kind

__all__ = [
    "Residency",
    "RequestOrder",
    "SceneShape",
    "Workspace",
    "traversal_run",
    "traversal_two_pass",
    "make_workspace",
    "chunk_hash",
    "unrolled_steps",
]

CHUNK_ITEMS = 32  # the sample's persistent traversal: a warp takes 32 consecutive node items at a time


@dataclass(frozen=True)
class SceneShape:
    """Static facts of a scene that shape the traversal (changing them recompiles).

    `level_items[d]` bounds the node items at breadth-first level d (the roots are level 0;
    an item's inner children are level d + 1) and `level_groups[d]` the group leaves that
    level's items can reach, over all instances: what the "unrolled" schedule sizes its
    steps by (`runtime.scene_arrays.scene_shape` computes them; empty: not known)."""

    max_children: int  # widest node of any geometry
    max_group_clusters: int  # most clusters in any group
    level_items: tuple[int, ...] = ()
    level_groups: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if len(self.level_items) != len(self.level_groups):
            raise ValueError("SceneShape: level_items and level_groups must have one entry per level")


def _pin(x: jax.Array, zero: jax.Array) -> jax.Array:
    """x, opaque to XLA's algebraic rewrites (an XOR with a traced zero; see metric.py)."""
    return jax.lax.bitcast_convert_type(jax.lax.bitcast_convert_type(x, jnp.int32) ^ zero, jnp.float32)


def exclusive_cumsum(x: jax.Array, how: str = "scan") -> jax.Array:
    # NOTE: which is faster depends on the backend and the JAX version (docs/schedule.md):
    # `RuntimeConfig.prefix_sum` picks, with a default per backend.
    inc = jax.lax.associative_scan(jnp.add, x) if how == "scan" else jnp.cumsum(x)
    return inc - x


def _words(mask: jax.Array) -> jax.Array:
    """A (K, W <= 32) bool mask as K 32-bit words, column j in bit j."""
    u = jnp.uint32
    bit = jnp.left_shift(u(1), jnp.arange(mask.shape[1], dtype=u))
    return jnp.sum(jnp.where(mask, bit[None, :], u(0)), axis=1, dtype=u)  # distinct bits: the sum is an OR


def _through_words(mask: jax.Array) -> jax.Array:
    """The same (K, W) mask, read back from its words (W <= 32; else the mask itself).

    NOTE: XLA fuses a mask's computation into each of its consumers (the list append's
    offsets, its scatter's indices, the counters), so on XLA:CPU a costly test ran several
    times per chunk; a mask read from its K words is computed once, by the words' reduction
    (`RuntimeConfig.append` "window")."""
    if mask.ndim != 2 or mask.shape[1] > 32:
        return mask
    u = jnp.uint32
    return (_words(mask)[:, None] >> jnp.arange(mask.shape[1], dtype=u)[None, :]) & u(1) != u(0)


def _positions(mask: jax.Array, how: str = "scan") -> tuple[jax.Array, jax.Array]:
    """The exclusive prefix sum of a bool mask in row-major order, and its total.

    A (K, W) mask (the children or clusters of K items, one item a row) with W <= 32 packs
    each row into a 32-bit word; an entry's offset within its row is the population count of
    the bits before it, and the prefix sum runs over the K row totals only. The same
    integers as a prefix sum over all K * W entries.
    NOTE: on XLA:CPU (jax 0.10) the flat prefix sum over K * W entries cost the traversal of
    (c) about a quarter of its time (measured side by side: 63 against 46 ms of CPU time);
    unrolled adds of columns were no better (each became a kernel of its own, recomputing
    the mask)."""
    if mask.ndim != 2:
        flat = mask.reshape(-1).astype(jnp.int32)
        return exclusive_cumsum(flat, how).reshape(mask.shape), jnp.sum(flat, dtype=jnp.int32)
    W = mask.shape[1]
    if W <= 32:
        u = jnp.uint32
        bit = jnp.left_shift(u(1), jnp.arange(W, dtype=u))
        words = _words(mask)
        within = jax.lax.population_count(words[:, None] & (bit - u(1))[None, :]).astype(jnp.int32)
        total = jax.lax.population_count(words).astype(jnp.int32)
    else:
        m = mask.astype(jnp.int32)
        within = jnp.cumsum(m, axis=1) - m
        total = within[:, -1] + m[:, -1]
    start = exclusive_cumsum(total, how)
    return start[:, None] + within, start[-1] + total[-1]


def append_where(buffers, values, mask, count, capacity, how: str = "scan", window: bool = False):
    """Append values[mask] (in row-major order) at position `count` of each buffer; drop past
    capacity. `window`: scatter into the `mask.size` entries of each buffer from `count` (or
    the last ones, where the buffer ends sooner) and write them back, rather than into the
    whole buffer (`RuntimeConfig.append`).

    NOTE: XLA:CPU splits a scatter into a whole list over its threads (the list is large),
    and on a busy machine the join waits for a time slice; a window is small enough to run
    on one thread (docs/schedule.md: "+direct" took 1.08x to 1.13x the window's time).

    Returns (buffers, new unclamped count)."""
    pos, n = _positions(mask, how)
    pos = count + pos.reshape(-1)
    keep = mask.reshape(-1) & (pos < capacity)
    size, width = buffers[0].shape[0], pos.shape[0]
    if window and width < size:
        start = jnp.clip(count, 0, size - width)  # every kept position lies in [start, start + width)
        dst = jnp.where(keep, pos - start, width)
        out = tuple(
            jax.lax.dynamic_update_slice(
                b, jax.lax.dynamic_slice(b, (start,), (width,)).at[dst].set(v.reshape(-1), mode="drop"), (start,)
            )
            for b, v in zip(buffers, values)
        )
        return out, count + n
    # NOTE: a negative index would wrap before mode="drop" applies; rejected writes go to `size`.
    dst = jnp.where(keep, pos, size)
    out = tuple(b.at[dst].set(v.reshape(-1), mode="drop") for b, v in zip(buffers, values))
    return out, count + n


def unrolled_steps(shape: SceneShape, config: RuntimeConfig) -> tuple[tuple[int, int], int, bool]:
    """The "unrolled" schedule: the widths (node items, groups) of its steps, the number of
    steps (the scene's breadth-first levels, `SceneShape.level_items`), and whether the
    steps take every item and group the level bounds allow (then no loop finishes them).

    A step is as wide as the widest level's bound (`level_items`, `level_groups`, clamped to
    the list capacity), or as the chunk (`node_chunk`, `group_chunk`) where that is narrower."""
    if not shape.level_items:
        raise ValueError("traversal_run: schedule 'unrolled' needs the scene's level bounds (SceneShape.level_items, "
                         "from runtime.scene_shape(scene))")  # fmt: skip
    config = config.resolved()
    cap = config.max_traversal_items
    need = (min(max(shape.level_items), cap), min(max(shape.level_groups), cap))
    width = (min(need[0], config.node_chunk), min(need[1], config.group_chunk))
    return width, len(shape.level_items), width == need


def _chunked_loop(make_body, carry, left, big, small, wide=None):
    """Run `make_body(k)` until `left(carry)` is 0, taking `big` items per iteration while at
    least that many are waiting (`wide(carry)`, by default `left(carry) >= big`) and `small`
    ones otherwise, so a short queue does not pay for a wide chunk. `big` and `small` are
    whatever `make_body` takes (a width, or a pair of widths).

    NOTE: choosing the chunk with `lax.cond`/`lax.switch` made XLA copy the big buffers on
    every iteration (STYLE.md); nested while loops over the same carry keep them in place.
    """
    if small == big or (isinstance(small, int) and small >= big):
        return jax.lax.while_loop(lambda c: left(c) > 0, make_body(big), carry)
    wide = wide or (lambda c: left(c) >= big)
    big_body, small_body = make_body(big), make_body(small)

    def outer(c):
        c = jax.lax.while_loop(wide, big_body, c)
        return jax.lax.while_loop(lambda c: (left(c) > 0) & ~wide(c), small_body, c)

    return jax.lax.while_loop(lambda c: left(c) > 0, outer, carry)


def make_workspace(scene: SceneArrays, config: RuntimeConfig) -> "Workspace":
    """Zeroed work lists; reuse (donate) them frame after frame so they are allocated once."""
    config = config.resolved()
    cap, rcap = config.max_traversal_items, config.max_render_clusters
    z = lambda n: jnp.zeros((n,), jnp.int32)  # noqa: E731
    return Workspace(
        node_instance=z(cap + max(config.node_chunk, config.node_chunk_small)),
        node_node=z(cap + max(config.node_chunk, config.node_chunk_small)),
        group_instance=z(cap + max(config.group_chunk, config.group_chunk_small)),
        group_group=z(cap + max(config.group_chunk, config.group_chunk_small)),
        render_instance=z(rcap),
        render_cluster=z(rcap),
    )


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class RequestOrder:
    """The "chunks" load-list order (docs/streaming_model.md, step 3): the frame's distinct
    requests in traversal order, each with the FIFO position of the node item that made it,
    sorted once the traversal is done.

      node_depth  (N,) int32  depth of each node below its root
      group, item (Q,) int32  candidate requests (capacity Q = max_request_candidates)
      key         (Q,) float32 or None: with a key buffer (the load orders of
                  `runtime.policies`), each candidate's projected error is kept beside it and
                  the traversal leaves the candidates unsorted (the caller orders them)
      first       () int32 or None: the leading candidates already in their order (those of
                  two-pass culling's first pass, `traversal_two_pass`): they stay first, in
                  place, and only the later ones are sorted (None: 0)
    """

    node_depth: jax.Array
    group: jax.Array
    item: jax.Array
    key: jax.Array | None = None
    first: jax.Array | None = None


def chunk_hash(frame: jax.Array, chunk: jax.Array) -> jax.Array:
    """The frame's order of 32-item chunks: murmur3's 32-bit finaliser of
    (frame * 0x9E3779B1) XOR chunk, in uint32 arithmetic (wrapping)."""
    u = jnp.uint32
    h = (frame.astype(u) * u(0x9E3779B1)) ^ chunk.astype(u)
    h = h ^ (h >> u(16))
    h = h * u(0x85EBCA6B)
    h = h ^ (h >> u(13))
    h = h * u(0xC2B2AE35)
    return h ^ (h >> u(16))


def chunk_order(order: RequestOrder, count, node_node, frame, load_cap: int | None = None):
    """The first `load_cap` candidates (None: all of them) by (item depth, chunk hash),
    traversal order among equals (one stable sort over the candidate list); the first
    `order.first` stay where they are, ahead of the others."""
    pos = jnp.arange(order.group.shape[0], dtype=jnp.int32)
    live = pos < jnp.minimum(count, order.group.shape[0])
    depth = order.node_depth[node_node[order.item]]
    h = chunk_hash(frame, order.item // CHUNK_ITEMS)
    depth = jnp.where(live, depth, jnp.iinfo(jnp.int32).max)
    h = jnp.where(live, h, jnp.uint32(0xFFFFFFFF))
    if order.first is not None:
        settled = pos < order.first
        depth, h = jnp.where(settled, -1, depth), jnp.where(settled, jnp.uint32(0), h)
    _, _, group = jax.lax.sort((depth, h, order.group), num_keys=2, is_stable=True)
    return group if load_cap is None else group[:load_cap]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Residency:
    """What the streaming traversal reads and writes (a view of the streaming state).

      address    (G,) int32  >= 0 resident id; -1 never requested; -(f + 2) requested in frame f
      age        (R,) int32  resident table ages (reset to 0 when traversed)
      scratch    (G,) int32  per-group scratch for deduplicating requests within an iteration
      load_list  (max_loads,) int32, load_count () int32 (unclamped)
      frame      () int32
      order      RequestOrder ("chunks" order) or None (traversal order)
    """

    address: jax.Array
    age: jax.Array
    scratch: jax.Array
    load_list: jax.Array
    load_count: jax.Array
    frame: jax.Array
    order: RequestOrder | None = None


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Workspace:
    """The traversal's fixed-capacity lists; after a traversal they hold its results:
    `render_instance/render_cluster[:render_count]` (the render list, global cluster ids) and
    `group_instance/group_group[:group_items]` (the traversed groups). Entries past the
    counters are left over from earlier frames."""

    node_instance: jax.Array
    node_node: jax.Array
    group_instance: jax.Array
    group_group: jax.Array
    render_instance: jax.Array
    render_cluster: jax.Array


def traversal_run(
    scene: SceneArrays,
    view: View,
    work: Workspace,
    config: RuntimeConfig,
    shape: SceneShape,
    residency: "Residency | None" = None,
    culling: str = "off",
    occlusion: "tuple | None" = None,
) -> TraversalResult:
    """One traversal. With `residency` None everything is resident (preloaded); otherwise
    groups are resident where `residency.address >= 0`, traversed resident groups get their
    age reset, and missing groups are requested (docs/streaming_model.md, step 3). `culling`
    (static) is one of `CULLING_MODES` (module docstring). `occlusion` (static; raster box
    culling only): the viewport (width, height) of the pyramid `View.hiz`, against which every
    box test (instances, child nodes, clusters) is also made (`occlusion.boxes_unoccluded`,
    the sample's gate); None: frustum culling only.

    The pass (`_Traversal`): the instances' roots seed the node list (`start`); node items
    and traversed groups are taken in chunks under the loop schedule (`run`: `node_step`,
    `group_step`); the overflow bits and the result (`finish`).

    Returns (result, workspace), or (result, workspace, residency) when streaming."""
    config = config.resolved()
    _check_culling(scene, view, culling, occlusion)
    t = _Traversal(scene, view, config, shape, residency, culling, occlusion)
    nc, gc = t.run(*t.start(work, residency))
    return t.finish(nc, gc)


def _check_culling(scene: SceneArrays, view: View, culling: str, occlusion=None) -> None:
    """The inputs a culling mode needs (ValueError naming what is missing)."""
    if culling not in CULLING_MODES:
        raise ValueError(f"traversal_run: culling must be one of {CULLING_MODES}, got {culling!r}")
    if occlusion is not None and (culling != "frustum" or view.hiz is None):
        raise ValueError(f"traversal_run: occlusion culling needs culling 'frustum' (got {culling!r}) and the "
                         "pyramid View.hiz (runtime.occlusion.hiz_pyramid)")  # fmt: skip
    cull, boxes = culling_kind(culling) == "frustum", culling_bounds(culling) == "boxes"
    if culling != "off":
        want = (4, 4) if boxes else (6, 4)
        if view.frustum is None or tuple(view.frustum.shape) != want:
            what = "view-projection, Camera.cull_matrix()" if boxes else "frustum planes, Camera.frustum_planes()"
            got = "None" if view.frustum is None else f"shape {tuple(view.frustum.shape)}"
            raise ValueError(f"traversal_run: culling {culling!r} needs View.frustum {want} (the camera's {what}; "
                             f"runtime.culling.cull_frustum), got {got}")  # fmt: skip
    if culling_kind(culling) == "error_scale" and view.culled_error_scale is None:
        raise ValueError("traversal_run: culling when ray tracing needs View.culled_error_scale")
    if cull and not boxes and scene.cluster_sphere is None:
        raise ValueError(
            "traversal_run: sphere culling needs the clusters' spheres (scene_arrays(..., culling='frustum_spheres'))"
        )
    if boxes and (scene.node_box is None or (cull and scene.cluster_box is None)):
        raise ValueError(f"traversal_run: box culling needs the boxes (scene_arrays(..., culling={culling!r}))")


class EarlierPass(NamedTuple):
    """Two-pass culling's first pass as the second reads it: its view-projection (4, 4), its
    pyramid (`View.hiz`) and which instances it found visible, (I,) bool."""

    frustum: jax.Array
    hiz: jax.Array
    instance_visible: jax.Array


class _Traversal:
    """One call of `traversal_run`: its static settings and the values every step reads
    (a plain object, built and used while tracing; nothing of it outlives the call)."""

    def __init__(self, scene, view, config, shape, residency, culling, occlusion=None, earlier=None):
        self.scene, self.view, self.config, self.shape = scene, view, config, shape
        self.earlier = earlier  # two-pass culling's second pass: the first (`EarlierPass`); else None
        window = config.append == "window"
        self.append = functools.partial(append_where, how=config.prefix_sum, window=window)
        self.words = _through_words if window else (lambda mask: mask)
        self.cap, self.rcap = config.max_traversal_items, config.max_render_clusters
        # NOTE: rows of clusters padded to a multiple of 8 lanes: on XLA:CPU a (K, 31) test ran
        # about 8% slower than a (K, 32) one (the extra lane is masked off like any padding).
        self.W, self.C = shape.max_children, -(-shape.max_group_clusters // 8) * 8
        self.cull = culling_kind(culling) == "frustum"  # drop what is out of view (raster)
        self.scale_out = culling_kind(culling) == "error_scale"  # keep it, coarser (ray tracing)
        self.boxes = culling_bounds(culling) == "boxes"
        self.culling = culling
        self.occlusion = occlusion  # the pyramid's viewport, or None
        self.streaming = residency is not None
        if self.streaming:
            self.G = scene.group_link.shape[0]
            self.R = residency.age.shape[0]
            self.load_cap = residency.load_list.shape[0]

    # ---- the seed, and what the steps share
    def start(self, work: Workspace, residency, render=None):
        """Every instance's root on the node list (frustum culling: only those in view); the
        loops' first carries: (node carry, group carry). `render`: the group carry an earlier
        pass ended with, whose render list and counters this pass goes on from (two-pass)."""
        scene, view, i32 = self.scene, self.view, jnp.int32
        n_inst = scene.instance_geometry.shape[0]
        inst0 = jnp.arange(n_inst, dtype=i32)
        root0 = scene.geometry_root[scene.instance_geometry]
        seed = jnp.ones(n_inst, bool)
        if self.boxes:  # the sample's M = P W of every instance, once per frame
            self.inst_matrix = instance_matrices(view.frustum, scene.instance_transform, view.zero)
        if self.earlier is not None:
            self.inst_matrix0 = instance_matrices(self.earlier.frustum, scene.instance_transform, view.zero)
        if self.culling != "off":
            if self.earlier is not None:  # the second pass skips small instances the first found visible
                t = boxes_unoccluded(scene.node_box[root0], self.inst_matrix, view.hiz, self.occlusion, view.zero)
                in_view = t.visible & ~(t.clip_valid & t.small & self.earlier.instance_visible)
            elif self.boxes:
                in_view = self.box_test(scene.node_box[root0], self.inst_matrix)
            else:
                in_view = sphere_visible(
                    scene.node_metric[root0, :4], scene.instance_transform, scene.instance_scale, view.frustum, view.zero
                )
            if self.cull:
                seed = self.in_view = in_view
            else:
                self.inst_es = jnp.where(in_view, view.error_scale, view.culled_error_scale)
        (node_inst, node_node), n_write = self.append(
            (work.node_instance, work.node_node), (inst0, root0), seed, i32(0), self.cap
        )
        if self.streaming:
            self.marker = -(residency.frame + 2)  # "last requested in this frame"
        self.inv_pixel = jnp.float32(1.0) / view.pixel_scale
        res0 = residency if self.streaming else jnp.int32(0)  # a placeholder leaf when preloaded
        nc = (i32(0), n_write, node_inst, node_node, i32(0), work.group_instance, work.group_group, res0)
        f0 = jnp.float32(0.0)
        gc = (i32(0), i32(0), work.render_instance, work.render_cluster, i32(0), f0, f0, i32(0))
        if render is not None:  # the render list and counters go on; the groups' read position starts over
            gc = (i32(0), render[1], work.render_instance, work.render_cluster) + tuple(render[4:])
        return nc, gc

    def visible(self, items, sphere, box, transform, scale):
        """In view: the boxes (..., 6) or spheres (..., 4) of rows of instances `items` (K,)."""
        if self.boxes:
            return self.box_test(box, self.inst_matrix[items][:, None])
        return sphere_visible(sphere, transform, scale, self.view.frustum, self.view.zero)

    def box_test(self, box, matrices):
        """The box test: in view, and with occlusion culling the sample's gate as well."""
        if self.occlusion is None:
            return box_visible(box, matrices, self.view.zero)
        return boxes_unoccluded(box, matrices, self.view.hiz, self.occlusion, self.view.zero).visible

    def earlier_test(self, box, matrices):
        """The first pass's gate (its view-projection and pyramid) on boxes, in the second pass."""
        return boxes_unoccluded(box, matrices, self.earlier.hiz, self.occlusion, self.view.zero).visible

    def error_scale(self, items):
        """The error scale of each item's tests, shaped to broadcast against its children."""
        return self.inst_es[items][:, None] if self.scale_out else self.view.error_scale

    # ---- 1. node items
    def node_step(self, K, c):
        """Test a chunk of K node items' children: passing inner nodes join the node list,
        passing group leaves the group list (when streaming: resident ones; the others are
        requested, `requests`)."""
        scene, view, cap, W, i32 = self.scene, self.view, self.cap, self.W, jnp.int32
        read, write, q_inst, q_node, g_count, g_inst, g_grp, res = c
        it_inst = jax.lax.dynamic_slice(q_inst, (read,), (K,))
        it_node = jax.lax.dynamic_slice(q_node, (read,), (K,))
        end = jnp.minimum(write, cap)  # items appended now are taken by later iterations
        valid = read + jnp.arange(K, dtype=i32) < end
        link = scene.node_link[it_node]
        j = jnp.arange(W, dtype=i32)
        live = valid[:, None] & (j[None, :] < link[:, 1:2])
        child = jnp.where(live, link[:, 0:1] + j[None, :], 0)
        metric = scene.node_metric[child]
        transform = scene.instance_transform[it_inst][:, None]
        scale = scene.instance_scale[it_inst][:, None]
        es_item = self.error_scale(it_inst)
        ok = coarse_enough(metric[..., :4], metric[..., 4], view.eye, transform, scale, view.threshold, view.near,
                           es_item, view.zero)  # fmt: skip
        passes = live & ok
        if self.cull:
            sphere = metric[..., :4]  # (before the box gather: the traced order is the oracle-checked one)
            passes = passes & self.visible(it_inst, sphere, scene.node_box[child] if self.boxes else None, transform, scale)
        passes = self.words(passes)
        group = scene.node_link[child, 2]
        leaf = group >= 0
        inst = jnp.broadcast_to(it_inst[:, None], (K, W))
        (q_inst, q_node), write = self.append((q_inst, q_node), (inst, child), passes & ~leaf, write, cap)
        hit = passes & leaf
        if self.streaming:
            res, hit = self.requests(res, hit, group, metric, transform, scale, read, K)
        (g_inst, g_grp), g_count = self.append((g_inst, g_grp), (inst, group), hit, g_count, cap)
        return (jnp.minimum(read + K, end), write, q_inst, q_node, g_count, g_inst, g_grp, res)

    def requests(self, res, hit, group, metric, transform, scale, read, K):
        """Of the group leaves `hit` (K, W): reset the resident ones' ages, request the
        missing ones not yet requested this frame (of several requests of one group in this
        step only the first, in item and child order, counts). Returns (residency, the
        resident leaves)."""
        G, R, W, marker, i32, view = self.G, self.R, self.W, self.marker, jnp.int32, self.view
        gsafe = jnp.where(hit, group, 0)
        addr = res.address[gsafe]
        present = addr >= 0
        age = res.age.at[jnp.where(hit & present, addr, R)].set(0, mode="drop")
        want = hit & ~present & (addr != marker)
        flat = jnp.arange(K * W, dtype=i32).reshape(K, W)
        tgt = jnp.where(want, group, G)
        scratch = res.scratch.at[tgt].set(K * W, mode="drop").at[tgt].min(flat, mode="drop")
        first = want & (scratch[gsafe] == flat)
        address = res.address.at[jnp.where(first, group, G)].set(marker, mode="drop")
        o = res.order
        if o is None:  # traversal order: the list fills as requests are met
            (loads,), n_loads = self.append((res.load_list,), (group,), first, res.load_count, self.load_cap)
            res = dataclasses.replace(res, load_list=loads)
        else:  # "chunks": every candidate with its item's FIFO position, ordered afterwards
            item = jnp.broadcast_to((read + jnp.arange(K, dtype=i32))[:, None], (K, W))
            cand = o.group.shape[0]
            if o.key is None:
                (cg, ci), n_loads = self.append((o.group, o.item), (group, item), first, res.load_count, cand)
                o = dataclasses.replace(o, group=cg, item=ci)
            else:  # the load orders' key: the leaf's projected error (runtime.policies)
                key = request_key(metric, view.eye, transform, scale, view.near, view.zero)
                (cg, ci, ck), n_loads = self.append((o.group, o.item, o.key), (group, item, key), first,
                                                    res.load_count, cand)  # fmt: skip
                o = dataclasses.replace(o, group=cg, item=ci, key=ck)
            res = dataclasses.replace(res, order=o)
        res = dataclasses.replace(res, address=address, age=age, scratch=scratch, load_count=n_loads)
        return res, hit & present

    # ---- 2. traversed groups
    def group_step(self, Kg, c, g_inst, g_grp, g_count, address):
        """Test a chunk of Kg traversed groups' clusters. A resident group's address never
        changes during the traversal (requests mark only missing groups), so "missing" reads
        the same whenever the chunk runs."""
        scene, view, cap, C, i32, zero = self.scene, self.view, self.cap, self.C, jnp.int32, self.view.zero
        read, r_count, r_inst, r_cl, tris, err_max, err_sum, forced = c
        g_end = jnp.minimum(g_count, cap)
        gi = jax.lax.dynamic_slice(g_inst, (read,), (Kg,))
        gg = jax.lax.dynamic_slice(g_grp, (read,), (Kg,))
        valid = read + jnp.arange(Kg, dtype=i32) < g_end
        glink = scene.group_link[gg]
        j = jnp.arange(C, dtype=i32)
        live = valid[:, None] & (j[None, :] < glink[:, 1:2])
        cluster = jnp.where(live, glink[:, 0:1] + j[None, :], 0)
        clink = scene.cluster_link[cluster]
        gen = clink[..., 0]
        has_gen = gen >= 0
        gen_safe = jnp.maximum(gen, 0)
        gm = scene.group_metric[gen_safe]
        transform = scene.instance_transform[gi][:, None]
        scale = scene.instance_scale[gi][:, None]
        distance = metric_distance(gm[..., :4], view.eye, transform, scale, view.near, zero)
        err_world = jnp.minimum(gm[..., 4] * scale, FLT_MAX)
        gen_pass = err_world >= (view.threshold * self.error_scale(gi)) * distance  # coarse_enough, sharing `distance`
        fine = ~has_gen | ~gen_pass
        shown = live
        if self.cull:
            box = scene.cluster_box[cluster] if self.boxes else None
            shown = live & self.visible(gi, None if self.boxes else scene.cluster_sphere[cluster], box, transform, scale)
            if self.earlier is not None:  # the second pass: what the first pass's test passed counts as drawn
                shown = shown & ~self.earlier_test(box, self.inst_matrix0[gi][:, None])
        if self.streaming:
            missing = address[gen_safe] < 0
            forced = forced + jnp.sum(shown & has_gen & gen_pass & missing, dtype=i32)
            fine = fine | missing
        render = self.words(shown & fine)
        inst = jnp.broadcast_to(gi[:, None], (Kg, C))
        (r_inst, r_cl), r_count = self.append((r_inst, r_cl), (inst, cluster), render, r_count, self.rcap)
        tris = tris + jnp.sum(jnp.where(render, clink[..., 1], 0), dtype=i32)
        # NOTE: a product with the reciprocal of the pixel scale, as the oracle computes it.
        # (Both factors are pinned to float32, or XLA turns the product back into a division.)
        ratio = jnp.where(render & has_gen, _pin(err_world, zero) / _pin(distance, zero), 0.0)
        px = _pin(ratio, zero) * _pin(self.inv_pixel, zero)
        nxt = jnp.minimum(read + Kg, g_end)
        err_max, err_sum = jnp.maximum(err_max, px.max()), err_sum + _halving_sum(px.reshape(-1))
        return (nxt, r_count, r_inst, r_cl, tris, err_max, err_sum, forced)

    # ---- the loop schedule
    def run(self, nc, gc):
        """Node items and traversed groups under `config.schedule` (module docstring)."""
        config, cap = self.config, self.cap
        node_left = lambda c: jnp.minimum(c[1], cap) - c[0]  # noqa: E731
        group_left = lambda g, n: jnp.minimum(n[4], cap) - g[0]  # noqa: E731

        def address_of(n):
            return n[7].address if self.streaming else None

        def level_body(widths):
            K, Kg = widths

            def body(c):
                n, g = c
                if K:
                    n = self.node_step(K, n)
                if Kg:
                    g = self.group_step(Kg, g, n[5], n[6], n[4], address_of(n))
                return n, g

            return body

        def levels_loop(c):
            # One loop: each iteration a chunk of node items, then a chunk of the traversed groups
            # (those found so far, this iteration's included), until both lists are done.
            big = (config.node_chunk, config.group_chunk)
            small = (config.node_chunk_small, config.group_chunk_small)
            if small[0] >= big[0] and small[1] >= big[1]:
                small = big
            return _chunked_loop(
                level_body, c, lambda c: node_left(c[0]) + group_left(c[1], c[0]), big, small,
                wide=lambda c: (node_left(c[0]) >= big[0]) | (group_left(c[1], c[0]) >= big[1]),
            )  # fmt: skip

        if config.schedule == "phases":
            nc = _chunked_loop(lambda K: lambda c: self.node_step(K, c), nc, node_left, config.node_chunk,
                               config.node_chunk_small)  # fmt: skip
            gc = _chunked_loop(
                lambda Kg: lambda c: self.group_step(Kg, c, nc[5], nc[6], nc[4], address_of(nc)),
                gc, lambda c: group_left(c, nc), config.group_chunk, config.group_chunk_small,
            )  # fmt: skip
        elif config.schedule == "unrolled":
            # The levels' steps in a loop of a static trip count (one iteration per breadth-first
            # level of the scene, each a chunk of node items and then a chunk of the traversed
            # groups found so far), so no loop test waits on the data: on a GPU, XLA runs a loop
            # of known trip count without reading anything back. Work a step could not take (a
            # level wider than its chunk) is finished by the "levels" loop, compiled only when
            # some chunk is narrower than its bound.
            (K, Kg), levels, exact = unrolled_steps(self.shape, config)
            nc, gc = jax.lax.fori_loop(0, levels, lambda _, c: level_body((K, Kg))(c), (nc, gc))
            if not exact:
                nc, gc = levels_loop((nc, gc))
        else:
            nc, gc = levels_loop((nc, gc))
        return nc, gc

    # ---- the result
    def finish(self, nc, gc, settle: bool = False):
        """The request list in its order ("chunks"), the overflow bits, the result. `settle`
        (a first pass of two): the candidates so far are put in their order and kept as the
        leading ones (`RequestOrder.first`), and the load list is left to the last pass."""
        cap, rcap = self.cap, self.rcap
        _, n_write, node_inst, node_node, g_count, g_inst, g_grp, residency = nc
        if self.streaming and residency.order is not None and residency.order.key is None:
            o = residency.order
            if settle:
                o = dataclasses.replace(o, group=chunk_order(o, residency.load_count, node_node, residency.frame),
                                        first=jnp.minimum(residency.load_count, o.group.shape[0]))  # fmt: skip
                residency = dataclasses.replace(residency, order=o)
            else:
                loads = chunk_order(o, residency.load_count, node_node, residency.frame, self.load_cap)
                residency = dataclasses.replace(residency, load_list=loads)
        _, r_count, r_inst, r_cl, tris, err_max, err_sum, forced = gc
        bits = (
            jnp.where(n_write > cap, ERROR_BITS["traversal_overflow"], 0)
            | jnp.where(g_count > cap, ERROR_BITS["group_overflow"], 0)
            | jnp.where(r_count > rcap, ERROR_BITS["render_overflow"], 0)
        ).astype(jnp.int32)
        new_work = Workspace(node_inst, node_node, g_inst, g_grp, r_inst, r_cl)
        result = TraversalResult(render_count=r_count, render_triangles=tris, node_items=n_write, group_items=g_count,
                                 error_bits=bits, error_max_px=err_max, error_sum_px=err_sum,
                                 forced_clusters=forced)  # fmt: skip
        return (result, new_work) + ((residency,) if self.streaming else ())


def traversal_two_pass(scene: SceneArrays, view: View, now_frustum, work: Workspace, config: RuntimeConfig,
                       shape: SceneShape, residency: "Residency | None", occlusion: tuple, between):  # fmt: skip
    """The sample's two-pass culling (raster boxes with occlusion). The first pass is the
    single pass: `view` carries the last frame's view-projection and the pyramid of its depth
    (`View.hiz`). `between(work, result)` then draws the first pass's render list and returns
    (the pyramid of that depth, anything else). The second pass walks the hierarchy again with
    this frame's view-projection `now_frustum` (4, 4) against that pyramid: an instance the
    first pass found visible whose rectangle is at most 8 x 8 pixels (and whose clip is valid)
    is skipped; a cluster the first pass's test passes counts as drawn and is skipped, the
    others are tested against the new pyramid. Both passes request and reset ages (the union);
    the second pass's clusters follow the first's on the render list, its requests follow the
    first pass's (each pass's "chunks" order of its own).

    Returns ((result, workspace[, residency]) as `traversal_run`, whose counters add both
    passes', the first pass's render count, what `between` returned beside the pyramid)."""
    config = config.resolved()
    _check_culling(scene, view, "frustum", occlusion)
    first = _Traversal(scene, view, config, shape, residency, "frustum", occlusion)
    nc, gc = first.run(*first.start(work, residency))
    out0 = first.finish(nc, gc, settle=True)
    result0, work0, res0 = out0[0], out0[1], out0[2] if residency is not None else None
    hiz, extra = between(work0, result0)
    now = dataclasses.replace(view, frustum=now_frustum, hiz=hiz)
    _check_culling(scene, now, "frustum", occlusion)
    second = _Traversal(scene, now, config, shape, res0, "frustum", occlusion,
                        earlier=EarlierPass(view.frustum, view.hiz, first.in_view))  # fmt: skip
    nc, gc = second.run(*second.start(work0, res0, render=gc))
    out1 = second.finish(nc, gc)
    r1 = out1[0]
    result = dataclasses.replace(r1, node_items=result0.node_items + r1.node_items,
                                 group_items=result0.group_items + r1.group_items,
                                 error_bits=result0.error_bits | r1.error_bits)  # fmt: skip
    return (result,) + tuple(out1[1:]), result0.render_count, extra


def request_key(metric, eye, transform, scale, near, zero):
    """The projected error of group-leaf tests (metric (..., 5): sphere and error), the key of
    load_order "error": min(e * s, FLT_MAX) / distance in float32, both operands pinned so that
    the division is the oracle's (docs/streaming_model.md, "Load policies")."""
    err = jnp.minimum(metric[..., 4] * scale, FLT_MAX)
    distance = metric_distance(metric[..., :4], eye, transform, scale, near, zero)
    return _pin(err, zero) / _pin(distance, zero)


def _halving_sum(x):
    """Sum of a 1-D float32 array in a fixed order: pad to a power of two, then add the upper
    half onto the lower one until one element is left. A plain `sum` lets the compiler pick
    the order by shape, so the same frame could sum differently inside a `vmap` of another
    batch size (a sweep sharded over devices would then differ from the unsharded one in the
    last bits); elementwise adds of slices keep one order for every shape."""
    n = x.shape[0]
    p = 1 << max(0, (n - 1).bit_length())
    if p != n:
        x = jnp.concatenate([x, jnp.zeros(p - n, x.dtype)])
    while x.shape[0] > 1:
        h = x.shape[0] // 2
        x = x[:h] + x[h:]
    return x[0]
