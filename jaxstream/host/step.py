"""One streaming frame as one pure function: `step(model, state, inputs, budgets)`.

The frame reads top to bottom as the sample runs it: the host's begin (completed tasks and
requests, frees, unloads, budgets, loads, storage: `host.plan.host_begin`), then on the
device the update (`update_scene`), the CLAS work before the traversal, the traversal with
residency, the load policy's order, the age filter, the CLAS work after it, the request, and
the statistics. Every driver runs this one function: `Streamer.step` (one frame at a time),
`replay` (a `lax.scan` over the frames), `replay_chunked` (scans of chunks) and `sweep`
(`vmap` over settings, sharded over devices).

The data model:

  Model     the scene's device tables and the static settings (a jit argument whose static
            part is hashable: one compile per scene shape and settings)
  State     the device's streaming state, the traversal's workspace and the host's state
  FrameInputs  per frame: the camera (eye, pixel scale, near), the configured pixel error,
            the culling frustum, the prefetch camera, a run-time zero
  StreamingBudgets  per setting (traced: a sweep changes them without recompiling)
  FrameStats  what the frame did (host/stats.py)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..runtime.clas import ClasRequest, clas_after_traversal, clas_before_traversal
from ..runtime.metric import exact_product
from ..runtime.policies import SORTED_ORDERS, load_policy_pass, transient_pass
from ..runtime.streaming import (
    CLAS_ERROR_BIT,
    Request,
    SceneTables,
    StreamingBudgets,
    StreamingState,
    agefilter_groups,
    update_scene,
)
from ..runtime.traversal import RequestOrder, Residency, SceneShape, Workspace, traversal_run
from ..runtime.culling import cull_frustum
from ..runtime.occluded import occluded_traversal
from ..runtime.occlusion import Occluders, depth_map
from ..runtime.raster import camera_rows
from ..runtime.types import SceneArrays, View, culling_kind, pytree_dataclass
from ..scene.camera import Camera
from .plan import HostState, host_begin
from .stats import ClasFrameStats, FrameStats, OcclusionStats, TransientStats

__all__ = [
    "Model",
    "ModelParts",
    "State",
    "FrameInputs",
    "camera_inputs",
    "frame_inputs",
    "check_pixel_error",
    "step",
    "frame",
]


@pytree_dataclass
class Model:
    """What a frame reads and never writes: the traversal's scene arrays, the streaming
    tables, and (static, hashable: changing them recompiles) the settings and scene shape."""

    arrays: SceneArrays
    tables: SceneTables
    static: object = dataclasses.field(default=None, metadata={"static": True})  # StreamingStatic
    shape: SceneShape = dataclasses.field(default=None, metadata={"static": True})
    occluders: "Occluders | None" = None  # occlusion culling only: the triangles of the depth image


class ModelParts:
    """`static`, `shape`, `arrays` and `tables` read through a holder's `model` (a Model): the
    drivers' Setup and the stepping Streamer hold one."""

    model: Model

    @property
    def static(self):
        return self.model.static

    @property
    def shape(self) -> SceneShape:
        return self.model.shape

    @property
    def arrays(self) -> SceneArrays:
        return self.model.arrays

    @property
    def tables(self) -> SceneTables:
        return self.model.tables


@pytree_dataclass
class State:
    """What a frame reads and writes: the device's streaming state, the traversal's
    workspace (its lists' buffers) and the host's state; with occlusion culling, `hiz`, the
    flat pyramid of the depth the last frame drew (`runtime.occlusion.hiz_pyramid`; before
    the first frame all 0, the far plane: nothing is hidden)."""

    state: StreamingState
    work: Workspace
    host: HostState
    hiz: "jax.Array | None" = None


# Any camera: an empty replay takes the shapes and dtypes of its inputs from it.
_PROBE_CAMERA = Camera(eye=(0.0, 0.0, 1.0), target=(0.0, 0.0, 0.0))


@pytree_dataclass
class FrameInputs:
    """Per-frame inputs (batched over frames for a replay): eye (3,), pixel_scale
    (tan(fov/2) / height), near, the configured pixel error, and `zero`, an int32 0 that
    arrives at run time so that the compiler cannot fold the XOR of `exact_product` away
    (a constant 0 would let it fuse multiply-adds the oracle does not make).

    With culling on (else None): `frustum` (6, 4), the planes to cull against, those of the
    previous frame's camera (the first frame: its own), as the sample culls with last frame's
    view-projection; and, when ray tracing, `culled_error_scale` (), the error scale of
    out-of-view instances.

    With occlusion culling (else None): `raster_view` (5, 3), the camera's eye, right, up,
    forward and (k, 0, 0) (`raster.camera_rows`: the depth image is drawn with this frame's
    camera), and `depth_map` (2,) (`runtime.occlusion.depth_map`: its reversed depth). With
    two-pass culling (else None): `now_frustum` (4, 4), this frame's own view-projection, which
    the second pass culls with.

    With load_order "prefetch" (else None): `ahead_eye`, `ahead_pixel_scale`, `ahead_near` and,
    with culling, `ahead_frustum`: the camera `prefetch_frames` ahead on the path (the last
    camera near the path's end), culled against its own frustum."""

    eye: jax.Array
    pixel_scale: jax.Array
    near: jax.Array
    pixel_error: jax.Array
    zero: jax.Array
    frustum: "jax.Array | None" = None
    culled_error_scale: "jax.Array | None" = None
    ahead_eye: "jax.Array | None" = None
    ahead_pixel_scale: "jax.Array | None" = None
    ahead_near: "jax.Array | None" = None
    ahead_frustum: "jax.Array | None" = None
    raster_view: "jax.Array | None" = None
    depth_map: "jax.Array | None" = None
    now_frustum: "jax.Array | None" = None


def camera_inputs(camera, pixel_error=1.0, config=None, cull_camera=None,
                  ahead=None) -> FrameInputs:  # fmt: skip
    """One camera's FrameInputs with NumPy leaves (a jitted call takes them without extra
    dispatches). With a culling `config`, the frustum of `cull_camera` (default `camera`).
    With a prefetching `config`, the view of the camera `ahead` (default `camera`)."""
    mode = "off" if config is None else config.culling_mode
    prefetch = config is not None and config.load_order == "prefetch"
    occlusion = config is not None and config.occlusion
    if occlusion and (camera.width, camera.height) != tuple(config.occlusion_viewport):
        raise ValueError(f"occlusion culling draws a {config.occlusion_viewport[0]} x {config.occlusion_viewport[1]} "
                         f"depth image (StreamingConfig.occlusion_viewport), but the camera's viewport is "
                         f"{camera.width} x {camera.height}")  # fmt: skip
    ahead = ahead or camera
    return FrameInputs(
        eye=np.asarray(camera.position, np.float32),
        pixel_scale=np.float32(camera.threshold(1.0)),
        near=np.float32(camera.near),
        pixel_error=np.float32(pixel_error),
        zero=np.int32(0),
        frustum=cull_frustum(cull_camera or camera, mode),
        culled_error_scale=np.float32(config.culled_error_scale) if culling_kind(mode) == "error_scale" else None,
        ahead_eye=np.asarray(ahead.position, np.float32) if prefetch else None,
        ahead_pixel_scale=np.float32(ahead.threshold(1.0)) if prefetch else None,
        ahead_near=np.float32(ahead.near) if prefetch else None,
        ahead_frustum=cull_frustum(ahead, mode) if prefetch else None,
        raster_view=camera_rows(camera) if occlusion else None,
        depth_map=depth_map(camera) if occlusion else None,
        now_frustum=cull_frustum(camera, mode) if occlusion and config.two_pass else None,
    )


def check_pixel_error(pixel_error, owner: str = "pixel_error") -> None:
    """A pixel error (one value or an array of them) must be finite and > 0 (as `sweep`'s:
    a threshold of 0 or less, or NaN, selects nothing meaningful). Raises ValueError naming
    `owner`."""
    try:
        v = np.asarray(pixel_error, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{owner} must be a number > 0, got {pixel_error!r}") from None
    ok = np.isfinite(v) & (v > 0) if v.dtype.kind in "fiu" else np.zeros(v.shape, bool)
    if isinstance(pixel_error, bool) or not np.all(ok):
        got = pixel_error if isinstance(pixel_error, bool) or not v.ndim or v.dtype.kind not in "fiu" else float(v[~ok][0])
        raise ValueError(f"{owner} must be a finite number > 0, got {got!r}")


def frame_inputs(cameras, pixel_error=1.0, config=None) -> FrameInputs:
    """Stack cameras (a list, or one camera) into FrameInputs with a leading frame axis;
    `pixel_error` is one value or one per camera (finite, > 0). With a culling `config`,
    frame f culls against the frustum of camera f - 1 (frame 0: its own)."""
    check_pixel_error(pixel_error)
    cams = list(cameras) if isinstance(cameras, (list, tuple)) else [cameras]
    pe = np.broadcast_to(np.asarray(pixel_error, np.float32), (len(cams),))
    if not cams:  # an empty replay: empty leaves of the right shapes
        probe_camera = _PROBE_CAMERA
        if config is not None and config.occlusion:
            w, h = config.occlusion_viewport
            probe_camera = dataclasses.replace(_PROBE_CAMERA, width=w, height=h)
        probe = camera_inputs(probe_camera, 1.0, config)
        return jax.tree_util.tree_map(lambda x: jnp.zeros((0,) + np.shape(x), np.asarray(x).dtype), probe)
    k = config.prefetch_frames if config is not None and config.load_order == "prefetch" else 0
    rows = [camera_inputs(c, p, config, cams[max(f - 1, 0)], cams[min(f + k, len(cams) - 1)])
            for f, (c, p) in enumerate(zip(cams, pe))]  # fmt: skip
    return jax.tree_util.tree_map(lambda *x: jnp.asarray(np.stack(x)), *rows)




def _views(model: Model, state: State, inp: FrameInputs):
    """The frame's view (its threshold from the host's pixel error) and, with load_order
    "prefetch", the view of the camera ahead."""
    zero = inp.zero
    view = View(
        eye=inp.eye,
        threshold=exact_product(inp.pixel_scale, state.host.pixel_error, zero),
        near=inp.near,
        pixel_scale=inp.pixel_scale,
        error_scale=jnp.float32(1.0),
        zero=zero,
        frustum=inp.frustum,
        culled_error_scale=inp.culled_error_scale,
    )
    ahead = None
    if model.static.load_order == "prefetch":
        ahead = dataclasses.replace(
            view,
            eye=inp.ahead_eye,
            threshold=exact_product(inp.ahead_pixel_scale, state.host.pixel_error, zero),
            near=inp.ahead_near,
            pixel_scale=inp.ahead_pixel_scale,
            frustum=inp.ahead_frustum,
        )
    return view, ahead


def _residency(state: StreamingState, tables: SceneTables, static) -> Residency:
    """What the traversal reads and marks of the streaming state, and the candidate list the
    request order ranks (None: traversal order)."""
    order = None
    if static.max_request_candidates:
        Q = static.max_request_candidates
        order = RequestOrder(
            node_depth=tables.node_depth,
            group=jnp.zeros(Q, jnp.int32),
            item=jnp.zeros(Q, jnp.int32),
            key=jnp.zeros(Q, jnp.float32) if static.load_order in SORTED_ORDERS else None,
        )
    return Residency(address=state.address, age=state.resident_age, scratch=state.request_scratch,
                     load_list=jnp.zeros(static.max_loads, jnp.int32), load_count=jnp.int32(0), frame=state.frame,
                     order=order)  # fmt: skip


def frame(model: Model, state: State, inputs: FrameInputs, budgets: StreamingBudgets):
    """One frame, as the sample runs it (the module doc). Returns (state, the update task
    applied this frame, FrameStats)."""
    arrays, tables, static, shape = model.arrays, model.tables, model.static, model.shape
    # The host's begin: completed work, frees, unloads, budgets, loads, storage, the task.
    host, task, host_stats = host_begin(state.host, tables, budgets, state.state.frame, inputs.pixel_error, static,
                                        inputs.zero)  # fmt: skip
    state = dataclasses.replace(state, host=host)
    view, ahead = _views(model, state, inputs)
    s, work = state.state, state.work
    # The device: update, CLAS before the traversal, traversal with residency.
    resident_group_before = s.resident_group
    s = update_scene(s, task, tables)
    clas_carry = clas_stats = None
    if static.clas is not None:
        clas, clas_carry, clas_stats = clas_before_traversal(s.clas, task, tables, resident_group_before, static.clas,
                                                             s.active, s.active_count, s.resident_active_pos)  # fmt: skip
        s = dataclasses.replace(s, clas=clas)
    occ = static.occlusion
    hiz, occlusion_stats = state.hiz, None
    if occ is None:
        result, work, residency = traversal_run(arrays, view, work, static.runtime, shape,
                                                _residency(s, tables, static), static.culling)  # fmt: skip
    else:  # tested against the last frame's pyramid; this frame's depth, for the next frame's tests
        (result, work, residency), hiz, counts = occluded_traversal(
            arrays, dataclasses.replace(view, hiz=state.hiz), work, static.runtime, shape,
            _residency(s, tables, static), model.occluders, inputs.raster_view, inputs.depth_map, occ,
            inputs.now_frustum,
        )  # fmt: skip
        occlusion_stats = OcclusionStats(occlusion_undrawn_clusters=counts.undrawn_clusters,
                                         occlusion_drawn_triangles=counts.drawn_triangles,
                                         occlusion_second_pass_clusters=counts.second_pass_clusters)  # fmt: skip
    # The load policy's order, and what it watches.
    residency, orphans = load_policy_pass(static.load_order, residency, task, s.address, tables, arrays, ahead, work,
                                          static.runtime, shape, static.culling, static.max_loads)  # fmt: skip
    s = dataclasses.replace(s, address=residency.address, resident_age=residency.age, request_scratch=residency.scratch)
    # The age filter, then CLAS after the traversal.
    s, unloads, n_unloads = agefilter_groups(s, budgets, static.max_unloads, static.unload_order)
    clas_request, clas_frame = None, None
    error_bits = result.error_bits
    if static.clas is not None:
        clas, after = clas_after_traversal(s.clas, clas_carry, task, tables, static.clas)
        s = dataclasses.replace(s, clas=clas)
        clas_request = ClasRequest(
            alloc_blocks=clas.alloc_blocks,
            used_blocks=clas.used_blocks,
            reserved_blocks=clas.reserved_blocks,
            max_sized_left=clas.max_sized_left if clas.max_sized_left is not None else jnp.int32(0),
            failed=after["failed"],
        )
        error_bits = error_bits | jnp.where(after["failed"] > 0, CLAS_ERROR_BIT, 0)
        clas_frame = _clas_stats(clas, dict(clas_stats, **after), static.clas)
    # The request, into the host's ring.
    request = Request(load_list=residency.load_list, load_count=residency.load_count, unload_list=unloads,
                      unload_count=n_unloads, error_bits=error_bits, frame=s.frame, clas=clas_request)  # fmt: skip
    s = dataclasses.replace(s, frame=s.frame + 1)
    transients = None
    if static.transients:
        transient, t_stats = transient_pass(arrays, view, work, result, s.transient, static.runtime, shape,
                                            static.culling)  # fmt: skip
        s = dataclasses.replace(s, transient=transient)
        transients = TransientStats(**t_stats)
    slot = request.frame % static.request_ring
    requests = jax.tree_util.tree_map(lambda ring, x: ring.at[slot].set(x), host.requests, request)
    state = State(state=s, work=work, host=dataclasses.replace(host, requests=requests), hiz=hiz)
    # The statistics.
    rg = s.resident_group
    held = jnp.maximum(rg, 0)
    stats = FrameStats(
        host=host_stats,
        frame=request.frame,
        loads_requested=request.load_count,
        unloads_requested=request.unload_count,
        error_bits=request.error_bits,
        load_list_overflow=(request.load_count > static.max_loads).astype(jnp.int32),
        request_candidates_overflow=(request.load_count > static.max_request_candidates).astype(jnp.int32)
        if static.max_request_candidates
        else jnp.int32(0),
        unload_list_overflow=(request.unload_count > static.max_unloads).astype(jnp.int32),
        resident_groups=jnp.sum(rg >= 0, dtype=jnp.int32),
        active_groups=s.active_count,
        resident_clusters=jnp.sum(jnp.where(rg >= 0, tables.group_clusters[held], 0), dtype=jnp.int32),
        resident_triangles=jnp.sum(jnp.where(rg >= 0, tables.group_triangles[held], 0), dtype=jnp.int32),
        rendered_clusters=result.render_count,
        rendered_triangles=result.render_triangles,
        forced_clusters=result.forced_clusters,
        traversal_items=result.node_items,
        traversed_groups=result.group_items,
        delivered_error_max_px=result.error_max_px,
        delivered_error_sum_px=result.error_sum_px,
        orphan_loads=orphans,
        clas=clas_frame,
        transients=transients,
        occlusion=occlusion_stats,
    )
    return state, task, stats


def step(model: Model, state: State, inputs: FrameInputs, budgets: StreamingBudgets) -> tuple[State, FrameStats]:
    """One frame (`frame`, without the task it applied): (state, FrameStats)."""
    state, _, stats = frame(model, state, inputs, budgets)
    return state, stats


def _clas_stats(c, frame_stats, cs) -> ClasFrameStats:
    """The CLAS statistics of a frame, in 16-byte units."""
    b = jnp.int32(128 // 16)
    if cs.scheme == "allocator":
        left = c.max_sized_left
        reserved = (c.reserved_blocks // cs.sector_blocks) * cs.pieces_per_sector  # of an empty buffer
    else:  # worst-case groups that still fit the buffer, and that an empty one would hold
        left = (c.reserved_blocks - c.alloc_blocks) // (cs.max_allocation * cs.unit_blocks)
        reserved = c.reserved_blocks // (cs.max_allocation * cs.unit_blocks)
    return ClasFrameStats(
        clas_used_units=c.used_blocks * b,
        clas_allocated_units=c.alloc_blocks * b,
        clas_wasted_units=(c.alloc_blocks - c.used_blocks) * b,
        clas_free_units=(c.reserved_blocks - c.alloc_blocks) * b,
        clas_reserved_units=c.reserved_blocks * b,
        clas_moved_units=frame_stats["moved"] * b,
        clas_built_units=frame_stats["built"] * b,
        clas_max_sized_left=left,
        clas_max_sized_reserved=reserved,
        clas_budget_units=jnp.int32(cs.max_blocks) * b,
        clas_alloc_failures=frame_stats["failed"],
        clas_persistent_units=jnp.int32(cs.persistent_blocks) * b,
    )
