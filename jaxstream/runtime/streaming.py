"""Streaming on the device (docs/streaming_model.md fixes every detail).

The state is an immutable pytree; each pass is a pure function named after the sample's
shader: `stream_update_scene` -> `update_scene`, `traversal_run` (with residency),
`stream_agefilter_groups` -> `agefilter_groups`. The frame that runs them in the sample's
order is `host.step.frame`. Ray tracing's CLAS memory (`clas.py`) is one more optional sub-tree of
`StreamingState`, `Request` and `SceneTables` (None for raster-only scenes, so raster frames
carry and run nothing of it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

from ..lod.config import LodConfig
from .clas import ClasStatic, clas_tables, device_clas_tables, init_clas
from .policies import SORTED_ORDERS, LoadPolicy, group_parents, init_transients, order_unloads
from .traversal import append_where
from .types import ERROR_BITS, RuntimeConfig, check_bytes, check_choice, check_count, pytree_dataclass

__all__ = [
    "TableOptions",
    "RequestOptions",
    "BudgetDefaults",
    "StreamingBudgets",
    "StreamingStatic",
    "StreamingState",
    "Request",
    "UpdateTask",
    "SceneTables",
    "scene_tables",
    "device_tables",
    "group_size",
    "init_state",
    "update_scene",
    "agefilter_groups",
    "AGE_MAX",
    "UNIT_BYTES",
    "REQUEST_BITS",
    "TASK_SLOTS",
    "REQUEST_ORDERS",
    "node_depths",
]

AGE_MAX = 65535  # 16-bit saturating age
UNIT_BYTES = 16  # byte quantities are int32 counts of 16-byte units (2 GiB = 2^27 units)
# Request lists past their capacity are not errors (the unclamped counters tell the host the
# true demand); these bits only say it happened. `Request.error_bits` holds the traversal's
# overflow bits (ERROR_BITS), which are errors: detail was dropped.
REQUEST_BITS = {"load_overflow": 1 << 3, "unload_overflow": 1 << 4}
# Which groups are persistent (resident from the start, never unloaded): "root" (the sample's:
# the last level's single cluster) or "terminal".
PersistentRule = Literal["root", "terminal"]
PERSISTENT_RULES = get_args(PersistentRule)
SAMPLE_BLOCK_UNITS = (128 << 20) // 16  # the sample's storage block, in 16-byte units
MAX_BLOCKS = 256  # storage blocks at most (32 GiB of 128 MiB blocks): the block table's size
# The sample's task slots per kind (request, storage, update): STREAMING_MAX_ACTIVE_TASKS.
TASK_SLOTS = 3
# The load list's order (docs/streaming_model.md, step 3): "chunks" (the sample's warp chunks,
# modelled) or "bfs" (the traversal's order).
RequestOrderRule = Literal["chunks", "bfs"]
REQUEST_ORDERS = get_args(RequestOrderRule)
# A newly loaded group's CLAS found no place: the host's guarantee failed (must never happen).
CLAS_ERROR_BIT = ERROR_BITS["clas_alloc_failed"]


# The sample's budgets by device memory: 2048 MiB of geometry and of CLAS with 8 GiB or more,
# else 1024 MiB of each (`StreamingConfig.sample`). Our defaults are the first pair.
SAMPLE_BUDGET_MIB = {True: 2048, False: 1024}  # keyed by "8 GiB or more"


def allocation_capacity(groups: int, persistent: int, resident: int, tasks: int, latency: int, unloads: int) -> int:
    """Live storage allocations at most: in-table groups, plus the unloads of tasks queued or
    applied but not yet complete (each task's unloads are distinct groups)."""
    active = max(0, min(resident - persistent, groups - persistent))
    pending = tasks + latency + 1
    return max(min(active + pending * unloads, (groups - persistent) * (pending + 1)), 0)


@dataclass(frozen=True)
class TableOptions:
    """The resident tables' capacities (static), grown by `StreamingConfig.static` to hold the
    scene's persistent groups. `max_clusters` None: max_groups x the scene's group size (the
    most clusters a group may have, 32 by default: 2^21), as the sample derives it."""

    max_groups: int = 65536
    max_clusters: int | None = None
    persistent: PersistentRule = "root"

    def __post_init__(self) -> None:
        check_count("max_groups", self.max_groups)
        if self.max_clusters is not None:
            check_count("max_clusters", self.max_clusters)
        check_choice("persistent", self.persistent, PERSISTENT_RULES)


@dataclass(frozen=True)
class RequestOptions:
    """The device's request lists: their capacities (also the most loads and unloads served
    per request) and the load list's order; `max_request_candidates` distinct requests per
    frame take part in an ordered list ("chunks" and the sorting load policies)."""

    max_loads: int = 128
    max_unloads: int = 1024
    request_order: RequestOrderRule = "chunks"
    max_request_candidates: int = 4096

    def __post_init__(self) -> None:
        for name in ("max_loads", "max_unloads", "max_request_candidates"):
            check_count(name, getattr(self, name))
        check_choice("request_order", self.request_order, REQUEST_ORDERS)
        if self.max_request_candidates < self.max_loads:
            raise ValueError(
                f"StreamingConfig: max_request_candidates ({self.max_request_candidates}) must be at least "
                f"max_loads ({self.max_loads})"
            )


@dataclass(frozen=True)
class BudgetDefaults:
    """The default budgets of `StreamingBudgets` (traced: a sweep changes them freely)."""

    transfer_bytes_per_frame: int = 32 << 20  # bytes uploaded per frame
    geometry_bytes: int = 2 << 30  # storage of active (non-persistent) groups
    age_threshold: int = 16  # frames unused before a group is put on the unload list

    def __post_init__(self) -> None:
        check_bytes("transfer_bytes_per_frame", self.transfer_bytes_per_frame, UNIT_BYTES)
        check_bytes("geometry_bytes", self.geometry_bytes, UNIT_BYTES)
        if not isinstance(self.age_threshold, (int, np.integer)) or not 0 <= self.age_threshold < AGE_MAX:
            raise ValueError(f"StreamingConfig: age_threshold must lie in [0, {AGE_MAX}), got {self.age_threshold}")


@dataclass(frozen=True)
class StreamingStatic:
    """The static half of `StreamingConfig` (hashable; a jit static argument). Made only by
    `StreamingConfig.static`, which derives every field: none has a default of its own."""

    max_groups: int
    max_clusters: int
    max_loads: int
    max_unloads: int
    latency_frames: int
    async_transfer: bool
    adaptive_error: bool
    max_tasks: int  # made tasks not yet applied, at most (TASK_SLOTS with "slots")
    runtime: RuntimeConfig
    clas: ClasStatic | None  # ray tracing only
    culling: str  # the traversal's culling mode (types.CULLING_MODES)
    adaptive_timing: str  # host.plan.ADAPTIVE_TIMINGS
    storage_model: str  # host.storage.STORAGE_MODELS
    cluster_ids: str  # host.storage.CLUSTER_IDS
    storage_nodes: int  # "blocks": nodes of the offset allocators (free regions and allocations; a bound)
    task_model: str  # host.plan.TASK_MODELS
    request_order: str  # REQUEST_ORDERS
    max_request_candidates: int  # 0 unless the requests are ordered through candidates
    load_order: str  # runtime.policies.LOAD_ORDERS
    prefetch_frames: int  # 0 unless load_order is "prefetch"
    unload_order: str  # runtime.policies.UNLOAD_ORDERS
    transients: bool
    occlusion: "OcclusionStatic | None"  # occlusion culling (runtime.occlusion), else None

    @property
    def request_ring(self) -> int:
        """Requests the host keeps: one per request slot ("slots"), or the L in flight ("queue")."""
        return TASK_SLOTS if self.task_model == "slots" else self.latency_frames


@pytree_dataclass
class StreamingBudgets:
    """Per-frame budgets, traced (int32 scalars; byte budgets in 16-byte units).

    `max_resident_groups` / `max_resident_clusters` of -1 mean "the table capacity"."""

    loads_per_frame: jax.Array
    unloads_per_frame: jax.Array
    transfer_units_per_frame: jax.Array
    geometry_units: jax.Array
    age_threshold: jax.Array
    bandwidth_units: jax.Array
    max_resident_groups: jax.Array
    max_resident_clusters: jax.Array

    @staticmethod
    def make(
        loads_per_frame=128,
        unloads_per_frame=1024,
        transfer_bytes_per_frame=32 << 20,
        geometry_bytes=2 << 30,
        age_threshold=16,
        transfer_bandwidth=64 << 20,
        max_resident_groups=None,
        max_resident_clusters=None,
    ) -> "StreamingBudgets":
        def i(x):
            return jnp.asarray(np.int32(x))

        return StreamingBudgets(
            loads_per_frame=i(loads_per_frame),
            unloads_per_frame=i(unloads_per_frame),
            transfer_units_per_frame=i(int(transfer_bytes_per_frame) // UNIT_BYTES),
            geometry_units=i(int(geometry_bytes) // UNIT_BYTES),
            age_threshold=i(age_threshold),
            bandwidth_units=i(max(1, int(transfer_bandwidth) // UNIT_BYTES)),
            max_resident_groups=i(-1 if max_resident_groups is None else max_resident_groups),
            max_resident_clusters=i(-1 if max_resident_clusters is None else max_resident_clusters),
        )


@pytree_dataclass
class SceneTables:
    """Per-group facts streaming needs beyond the traversal's (device arrays).

      group_units      (G,) int32  device size in 16-byte units
      group_clusters   (G,) int32  cluster count
      group_triangles  (G,) int32  triangle count (the resident-triangles statistic)
      group_level      (G,) int32  LoD level
      group_persistent (G,) bool   always resident (`LodAsset.persistent_groups`)
      clas             ClasTables (ray tracing) or None
      group_size       int, NumPy tables only (None on the device): the most clusters a group
                       may have (see `group_size`); the default cluster-slot capacity is
                       max_groups times this
      node_depth       (N,) int32  depth of each node below its root (request_order "chunks"), or None
      group_parents    (G, P) int32 each group's DAG parents, -1 padded (load_order
                       "coarse_to_fine", `policies.group_parents`), or None
    """

    group_units: jax.Array
    group_clusters: jax.Array
    group_triangles: jax.Array
    group_level: jax.Array
    group_persistent: jax.Array
    clas: object = None
    group_size: object = None
    node_depth: object = None
    group_parents: object = None


def group_size(tables: "SceneTables | None") -> int:
    """The scene's group size: the largest `LodConfig.group_clusters` of its assets, or its
    largest group if that is larger (the sample's `clusterGroupSize`); `LodConfig`'s default
    without tables."""
    if tables is None:
        return LodConfig().group_clusters
    if tables.group_size is not None:
        return int(tables.group_size)
    return int(np.max(np.asarray(tables.group_clusters), initial=1))


def scene_tables(scene, to_device: bool = True, config=None) -> SceneTables:
    """The scene's streaming tables under `config` (a StreamingConfig; None: the defaults);
    with a ray-tracing `config`, its CLAS sizes too (as
    `ClasTablesNP` when not `to_device`: the static settings read two scalars of it)."""
    rule = config.persistent if config is not None else "root"
    units = np.concatenate([-(-a.group_bytes.astype(np.int64) // UNIT_BYTES) for a in scene.assets]).astype(np.int32)
    arrays = dict(
        group_units=units,
        group_clusters=np.concatenate([a.group_cluster_count for a in scene.assets]).astype(np.int32),
        group_triangles=np.concatenate([a.group_triangle_count for a in scene.assets]).astype(np.int32),
        group_level=np.concatenate([a.group_lod_level for a in scene.assets]).astype(np.int32),
        group_persistent=np.concatenate([a.persistent_groups(rule)[0] for a in scene.assets]).astype(bool),
        group_size=max(max(a.config.group_clusters, int(a.group_cluster_count.max(initial=1))) for a in scene.assets),
    )
    if config is not None and config.ray_tracing:
        arrays["clas"] = clas_tables(scene, config.clas_model, config.clas_unit_shift)
    request_order = config.request_order if config is not None else RequestOptions().request_order
    load_order = config.load_order if config is not None else LoadPolicy().load_order
    if request_order == "chunks" and load_order not in SORTED_ORDERS:
        arrays["node_depth"] = node_depths(scene)
    if load_order == "coarse_to_fine":
        arrays["group_parents"] = group_parents(scene)
    tables = SceneTables(**arrays)
    return device_tables(tables) if to_device else tables


def node_depths(scene) -> np.ndarray:
    """Depth of every global node below its geometry's root (node 0 of each asset), int32."""
    out, cache = [], {}
    for a in scene.assets:
        if id(a) not in cache:
            depth = np.zeros(a.num_nodes, np.int32)
            frontier = np.zeros(1, np.int64)
            d = 0
            while frontier.size:
                inner = frontier[a.node_group[frontier] < 0]
                first, count = a.node_child_offset[inner].astype(np.int64), a.node_child_count[inner].astype(np.int64)
                children = np.repeat(first, count) + (np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count))
                d += 1
                depth[children] = d
                frontier = children
            cache[id(a)] = depth
        out.append(cache[id(a)])
    return np.concatenate(out)


def device_tables(tables: SceneTables) -> SceneTables:
    """The NumPy tables of `scene_tables(..., to_device=False)` as device arrays."""
    return SceneTables(
        group_units=jnp.asarray(tables.group_units),
        group_clusters=jnp.asarray(tables.group_clusters),
        group_triangles=jnp.asarray(tables.group_triangles),
        group_level=jnp.asarray(tables.group_level),
        group_persistent=jnp.asarray(tables.group_persistent),
        clas=None if tables.clas is None else device_clas_tables(tables.clas),
        node_depth=None if tables.node_depth is None else jnp.asarray(tables.node_depth),
        group_parents=None if tables.group_parents is None else jnp.asarray(tables.group_parents),
    )


@pytree_dataclass
class StreamingState:
    """The device's streaming state (docs/streaming_model.md). R = resident table capacity.

      address              (G,) int32  >= 0 resident id; -1 never requested; -(f+2) requested in f
      request_scratch      (G,) int32  scratch of the traversal's request deduplication
      resident_group       (R,) int32  group of each resident id, -1 when free
      resident_age         (R,) int32  0..65535, saturating
      resident_level       (R,) int32
      resident_active_pos  (R,) int32  position in `active`, -1 for persistent or free ids
      active               (R,) int32  compact list of active resident ids
      active_count         ()   int32
      frame                ()   int32
      clas                 ClasState (ray tracing) or None
      transient            policies.TransientState (transients) or None
    Cluster slots are implicit: resident id r owns [r * S, r * S + clusters) with S the most
    clusters of any group, so each group's slots are contiguous and never move.
    """

    address: jax.Array
    request_scratch: jax.Array
    resident_group: jax.Array
    resident_age: jax.Array
    resident_level: jax.Array
    resident_active_pos: jax.Array
    active: jax.Array
    active_count: jax.Array
    frame: jax.Array
    clas: object = None
    transient: object = None


@pytree_dataclass
class Request:
    """What a frame asks of the host (docs/streaming_model.md): lists clamped, counters unclamped."""

    load_list: jax.Array  # (max_loads,) group ids
    load_count: jax.Array
    unload_list: jax.Array  # (max_unloads,) group ids
    unload_count: jax.Array
    error_bits: jax.Array
    frame: jax.Array  # the frame that made it (-1: no request)
    clas: object = None  # ClasRequest (ray tracing)


@pytree_dataclass
class UpdateTask:
    """Patches for `update_scene`: unloads then loads, each (group, resident id)."""

    unload_group: jax.Array  # (max_unloads,)
    unload_rid: jax.Array
    unload_count: jax.Array
    load_group: jax.Array  # (max_loads,)
    load_rid: jax.Array
    load_count: jax.Array
    clas_reserved_blocks: object = None  # ray tracing: the CLAS buffer size from this frame on (a floor)
    # The active list's changes from the unloads, made by the host (as the sample's host does,
    # uploading the changed range): for unload k, the place its swap-remove wrote and what
    # that place holds once every unload of the task is done. (max_unloads,) each.
    active_patch_pos: object = None
    active_patch_rid: object = None


def init_state(tables: SceneTables, static: StreamingStatic) -> StreamingState:
    """Persistent groups resident (ids 0..P-1 by global group id), everything else not; for
    ray tracing their CLAS placed (`init_clas`)."""
    persistent = np.asarray(tables.group_persistent)
    G = persistent.size
    R = static.max_groups
    if int(persistent.sum()) > R:
        raise ValueError(f"init_state: {int(persistent.sum())} persistent groups do not fit {R} resident ids")
    pg = np.flatnonzero(persistent)
    address = np.full(G, -1, np.int32)
    address[pg] = np.arange(pg.size, dtype=np.int32)
    rg = np.full(R, -1, np.int32)
    rg[: pg.size] = pg
    level = np.zeros(R, np.int32)
    level[: pg.size] = np.asarray(tables.group_level)[pg]
    j = jnp.asarray
    return StreamingState(
        address=j(address),
        request_scratch=j(np.zeros(G, np.int32)),
        resident_group=j(rg),
        resident_age=j(np.zeros(R, np.int32)),
        resident_level=j(level),
        resident_active_pos=j(np.full(R, -1, np.int32)),
        active=j(np.zeros(R, np.int32)),
        active_count=j(np.int32(0)),
        frame=j(np.int32(0)),
        clas=None if static.clas is None else init_clas(tables, static.clas, R),
        transient=init_transients(int(np.asarray(tables.group_clusters).sum())) if static.transients else None,
    )


def update_scene(state: StreamingState, task: UpdateTask, tables: SceneTables) -> StreamingState:
    """`stream_update_scene`: apply a task's patches, a thread per patch: scatters, unloads
    before loads.

    The active list's holes were filled on the host, as the sample's host does (its
    `removeGroup` swaps the last entry into the hole and uploads the changed places): the task
    carries each changed place and its final entry (`active_patch_pos`, `active_patch_rid`).
    The loads are appended after the unloads' survivors, load k at place
    `active_count - unload_count + k`."""
    i32 = jnp.int32
    G = state.address.shape[0]
    R = state.resident_group.shape[0]
    U = task.unload_group.shape[0]
    Lc = task.load_group.shape[0]
    ku = jnp.arange(U, dtype=i32) < task.unload_count
    kl = jnp.arange(Lc, dtype=i32) < task.load_count
    ug = jnp.where(ku, task.unload_group, G)
    ur = jnp.where(ku, task.unload_rid, R)
    base = state.active_count - task.unload_count
    pp = jnp.where(ku, task.active_patch_pos, R)
    # Unloads: addresses and table entries cleared, the holes' final entries written, the
    # moved survivors told their places, the unloaded ids taken off the list.
    address = state.address.at[ug].set(-1, mode="drop")
    resident_group = state.resident_group.at[ur].set(-1, mode="drop")
    active = state.active.at[pp].set(task.active_patch_rid, mode="drop")
    moved = jnp.where(ku & (task.active_patch_pos < base), task.active_patch_rid, R)
    pos = state.resident_active_pos.at[moved].set(task.active_patch_pos, mode="drop")
    pos = pos.at[ur].set(-1, mode="drop")
    # Loads: each group's address, table entry, age, level and place at the list's end.
    lg = jnp.where(kl, task.load_group, G)
    lr = jnp.where(kl, task.load_rid, R)
    place = base + jnp.arange(Lc, dtype=i32)
    return dataclasses.replace(
        state,
        address=address.at[lg].set(task.load_rid, mode="drop"),
        resident_group=resident_group.at[lr].set(task.load_group, mode="drop"),
        resident_age=state.resident_age.at[lr].set(0, mode="drop"),
        resident_level=state.resident_level.at[lr].set(tables.group_level[jnp.where(kl, task.load_group, 0)], mode="drop"),
        active=active.at[jnp.where(kl, place, R)].set(task.load_rid, mode="drop"),
        resident_active_pos=pos.at[lr].set(place, mode="drop"),
        active_count=base + task.load_count,
    )


def agefilter_groups(
    state: StreamingState, budgets: StreamingBudgets, max_unloads: int, unload_order: str = "age"
) -> tuple[StreamingState, jax.Array, jax.Array]:
    """`stream_agefilter_groups`: every active group ages by one (saturating at 65535); one
    older than the threshold goes on the unload list, in active-list order ("age", the
    sample's) or in the order of `unload_order` (`policies.order_unloads`).

    Returns (state, unload list (max_unloads,), unclamped unload count)."""
    R = state.active.shape[0]
    k = jnp.arange(R, dtype=jnp.int32)
    live = k < state.active_count
    rid = jnp.where(live, state.active, 0)
    age = jnp.minimum(state.resident_age[rid] + 1, AGE_MAX)
    new_age = state.resident_age.at[jnp.where(live, rid, R)].set(age, mode="drop")
    old = live & (age > budgets.age_threshold)
    if unload_order != "age":
        unloads, n = order_unloads(state.resident_group[rid], age, state.resident_level[rid], old, unload_order,
                                   max_unloads)  # fmt: skip
        return dataclasses.replace(state, resident_age=new_age), unloads, n
    (unloads,), n = append_where(
        (jnp.zeros(max_unloads, jnp.int32),), (state.resident_group[rid],), old, jnp.int32(0), max_unloads
    )
    return dataclasses.replace(state, resident_age=new_age), unloads, n


def __getattr__(name: str):
    # `StreamingConfig` composes the option records of every stage (runtime and host), so it
    # lives above both, in `jaxstream.config`; it stays importable from here.
    if name == "StreamingConfig":
        from ..config import StreamingConfig

        return StreamingConfig
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
