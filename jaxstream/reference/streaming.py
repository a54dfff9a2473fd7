"""The streaming frame as a sequential NumPy oracle (docs/streaming_model.md).

`ReferenceStreamer` runs one frame at a time, exactly in the order of docs/streaming_model.md:
host begin (completed updates, the request of frame f - L, apply, adaptive error), the
device update, the traversal with residency, the age filter, and the end of the frame (the
request is stored for the host, `frame += 1`). Everything is written as plain Python loops
over lists so that it can be read against the model line by line; it is the oracle the JAX
passes and the host plan are tested against, not a fast implementation.

Numbers: every integer decision is made on Python ints (no overflow; the model's values all
fit int32), stored in int32 arrays. Byte quantities are int32 units of 16 bytes: a group's
size is ceil(bytes / 16), a budget given in bytes is floor(bytes / 16). Floats are float32:
the traversal test is `jaxstream.lod.select.coarse_enough` (its float32 order), the delivered
error, the load factor EMA and the pixel error are float32 scalars, each operation rounded on
its own.

Readings of the model where its text leaves a choice (the simplest one was taken):

- Traversal. A passing group leaf that is resident is appended to the group list (and counts
  for its overflow); its age is reset to 0 when the leaf passes, even if the group list is full.
  A passing leaf that is not resident is *not* put on the group list (it is not traversed); its
  request is made when the leaf passes, independently of the group list's capacity. Persistent
  groups get their age reset too (harmless: they are never aged).
- The traversal's `resident` is `address >= 0` as left by this frame's update; requests change
  only non-resident entries, so it is the same before and after the traversal.
- Delivered error: for a rendered cluster, `px = (min(e * s, FLT_MAX) / distance) * (1 /
  pixel_scale)` with e and the distance of its generating group and instance (0 for a cluster
  without one), float32, the reciprocal rounded once (XLA rewrites a division by a broadcast
  scalar into that product, so the model states it so); the max starts at 0, the sum is accumulated one cluster at a time in
  render order (clusters past the render list's capacity included, as their counter is), and
  the mean is `sum / float32(rendered_clusters)` in float32 (0 when nothing is rendered).
  A chunked reduction (the JAX pass) may differ from this sum in the last bits.
- `error_bits` (one meaning on both sides, docs/streaming_model.md): the stat `error_bits` of
  frame f is this frame's own bits, those of the request frame f makes (the traversal's: 1
  node list, 2 group list, 4 render list; with ray tracing 32, a CLAS that found no place);
  the attribute `error_bits` holds the same after `step`. `request_error_bits` is the bits of
  the request the host read in frame f (the request of frame f - L, 0 while f < L, or while
  no request is read), ORed with those of requests skipped unread, as step b says. Request
  lists past their capacity are not errors (the counters tell the true demand):
  `load_list_overflow` / `unload_list_overflow` say so for this frame's request.
- `requests_dropped` is 1 in a frame whose request was dropped: with `task_model="queue"`
  because the task queue was full at the start of step b (before step c applies a task); with
  `"slots"` because no storage or update slot was free for a request with work. All stats are
  per frame; the sample's failure counters are 0 in a frame that handled no request.
- `task_model="slots"` is a literal transcription of the sample's three `StreamingTaskQueue`s
  (`TaskQueue`: slot bits, a FIFO with completion times, `can_pop` blocking when no slot is
  free) on the host's `Clock` (Python ints, absolute ticks). The request of frame f is pushed
  at the end of the frame and completes `L * tick` after the frame's host step; a transfer of
  `u` units ends `u` ticks after the later of its handling and the previous transfer's end;
  an applied update completes `L * tick` after its frame's host step. Skipped requests' error
  bits are ORed into `request_error_bits`. `host_wait_frames` is waited ticks / tick as a Python float.
- `unloads_per_frame` / `loads_per_frame` limit *served* entries; skipped entries do not count,
  and reaching the limit is not a failure cause.
- `"queue"`: a task's unloaded storage is freed at the start of frame `apply + L`, where `apply` is its
  apply frame. (Tasks are applied exactly at their apply frame: apply frames strictly increase
  and one task is applied per frame.) The pending free is recorded when the task is queued.
- "The previous queued task" is the last task ever queued (applied or not); before the first,
  there is no lower bound.
- `host_rid[g]` is -1 once `g` is unloaded (it is meaningful only where `in_table`).
- Budgets above their capacity are clamped: `max_resident_groups` to R, `max_resident_clusters` to CS.
  The budgets are plain attributes (in bytes where the name says bytes) and may be changed
  between frames.
- Adaptive error: `load = float32(storage_units) / float32(max(geometry units, 1))`, read
  ("before_host", the default) at the start of the frame, before step a, or ("after_host")
  after step c; the EMA and the pixel error start at 0; the configured value is the
  `pixel_error` argument of each `step`; "before_host": `current = max(configured,
  max(configured, current) * factor)`, "after_host": `current = max(configured, current *
  factor)` (the factor is 1 between 0.70 and 0.85 inclusive). Off: the current pixel error is
  the argument.
- The sample's panel: `resident_triangles` (after the update, like `resident_groups`),
  `host_resident_groups` (`groups_used` after step b: the host's count, as the sample's),
  `resident_groups_budget` (clamped to R), `geometry_budget_bytes` (floor units x 16; with
  the blocks, rounded down to whole blocks) against `geometry_bytes` (with the blocks,
  `geometry_requested_bytes`);
  `geometry_use` and, with ray tracing, `clas_use` and `clas_groups_left_fraction` are
  Python float quotients (a zero divisor read as 1); the warnings compare the sample's
  truncated percentages `(100 * used) // max(budget, 1)` with 100 (resident groups, at
  least), 1 (CLAS groups left, at most) and 99 (geometry, at least).
- Storage and cluster ids (`storage_model`, `cluster_ids`; `reference.offset_allocator`):
  with "blocks" every load the host looks at is offered to the block storage (its sum
  check on the requested counter, then the blocks), whatever the other checks say, and an
  allocation whose load another check refuses is freed at once; the block size is fixed by
  `geometry_bytes` at construction; a task's unloads keep their allocations until the task
  completes, then free them in unload order. With "ranges" a load needs a free run of `n`
  cluster ids below `max_resident_clusters` (the first such run by address gives its first `n`),
  and a task's unloads give their ranges back after its loads. `storage_units` stays the
  exact sum in both models; "sum" and "count" are the exact checks. The counters of loads
  the exact accounting would have served count refused loads that pass every exact check,
  the CLAS one as it stands (without growth) when an earlier check failed.
- Persistent groups (`persistent`): "root" keeps the highest level's group of an asset when
  that level is one group of one cluster, else (and with "terminal") every terminal group.
- `latency_frames` must be at least 1 (a request is made at the end of its frame) and at most
  3 with `"slots"`, `max_tasks` at least 1, and with `async_transfer` the bandwidth at least
  one 16-byte unit per frame.
- Load policies (`load_order`, docs/streaming_model.md "Load policies"): "error" keeps each
  candidate's projected error (`min(e * s, FLT_MAX) / distance` of the leaf test, float32,
  the distance in `coarse_enough`'s order) and sorts the candidates by it, descending, with
  Python's stable sort; "coarse_to_fine" sorts them by level, descending, and the host skips
  (`loads_waiting_parents`) a load whose DAG parents (found cluster by cluster from the
  generating groups) are not all in its table; "prefetch" walks the nodes again at the view
  ahead after the frame's traversal (`_prefetch`, requests and age resets only).
  `transients`: pops from the sets of clusters rendered in the last frames, the ideal cut from
  `reference.traversal.traverse_vectorized`.
- Unload orders (`unload_order`, docs/streaming_model.md "Unload orders"): "age" keeps the
  old-enough groups in active-list order; "oldest" and "finest" collect every old-enough
  entry as (place, age, group), sort the whole list with Python's `sorted` on the key
  (-age, place) or (level, -age, place), and keep the first `max_unloads`.
- `request_order="chunks"`: the first `max_request_candidates` requests (in traversal order,
  each with its item's FIFO position and the depth of the item's node below its root,
  `tables.node_depth`) are sorted by (depth, chunk hash) with Python's stable sort, and the
  first `max_loads` kept.

Ray tracing (`ray_tracing=True`, docs/design.md): the CLAS memory of either scheme ("allocator" or
"compaction"), device passes and host guarantee, lives in `jaxstream.reference.clas`, whose
docstring lists its readings. In the frame: the CLAS work before the traversal runs right
after the update (with the task applied this frame), the work after it right after the age
filter; the request carries the CLAS status. In the host's step b the CLAS guarantee is the
last load check (cause `load_fail_clas`, after the clusters), preceded ("ahead" growth, the
allocator) by the buffer's growth for the request read, or ("on_demand") growing the buffer by
one step where that lets a load in; the adaptive load factor is the larger of the storage and
the CLAS one. Ray tracing adds `CLAS_STATS_KEYS` to the stats (CLAS quantities in bytes, like
the geometry) and bit `CLAS_ERROR_BIT` (a new CLAS found no place) to the error bits; a
raster-only streamer has none of it, and its behaviour does not depend on the CLAS code.

Culling (`culling=True`, docs/streaming_model.md "Culling"): each `step` is given its
camera's frustum, the culling view-projection (4, 4) (`culling_bounds="boxes"`, the sample's
box test, `jaxstream.lod.select.box_in_frustum`) or its planes (6, 4) (`"spheres"`,
`sphere_in_frustum`), and culls with the previous step's (the first step: its own). An
instance is in view when its root node's box (sphere) is.
Raster: an out-of-view instance's root is not put on the node list; a child node or group leaf
whose sphere is out of view is skipped before anything else (not appended, not aged, not
requested); a cluster whose sphere is out of view is not rendered (and so not forced).
Ray tracing: nothing is culled; every test of an out-of-view instance takes
`culled_error_scale` as its error scale, every other test 1.
Occlusion (`occlusion=True`, raster boxes only): every box test of the traversal (instances,
child nodes, clusters; not those of "prefetch") is the sample's gate against the pyramid of
the depth the previous step drew (`jaxstream.reference.occlusion`; before the first step all
far: nothing hidden); after the traversal, the frame's rendered clusters are drawn
(`_draw_depth`) into the pyramid the next step tests against. Two passes (`two_pass=True`):
`_walk` runs twice into one set of lists; the second pass culls with this step's own frustum
against the pyramid of the depth of the first pass's clusters, skips each instance the first
pass found visible whose rectangle is at most 8 pixels a side (its clip valid), and each
cluster the first pass's test passes; the next step's pyramid is that of the nearer of the
two passes' depths, pixel by pixel, each pass drawing at most `occlusion_triangles`.

The scene's global tables (`tables`: the traversal's arrays and the per-group facts) and the
CLAS sizes are the oracle's own, built from the assets with NumPy by
`jaxstream.reference.scene_tables.reference_tables` and `jaxstream.reference.clas.clas_sizes`;
nothing of `jaxstream.reference` imports JAX, `jaxstream.runtime` or `jaxstream.host`
(`tests/test_oracle_independence.py`).
"""

from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..lod.select import FLT_MAX, coarse_enough, cull_matrices, in_frustum
from .occlusion import occlusion_parts, occlusion_visible, pyramid_levels
from .raster import rasterize_reference
from .clas import CLAS_ERROR_BIT, CLAS_STATS_KEYS, ClasDevice, ClasHost, ClasStatus, clas_settings
from .offset_allocator import SAMPLE_BLOCK_UNITS, BlockStorage, IdRanges
from .scene_tables import UNIT_BYTES, reference_tables
from .traversal import traverse_vectorized

__all__ = [
    "ReferenceStreamer",
    "Request",
    "Task",
    "STREAMING_ERROR_BITS",
    "STATS_KEYS",
    "CLAS_STATS_KEYS",
    "CLAS_ERROR_BIT",
    "BLOCK_STATS_KEYS",
    "RANGE_STATS_KEYS",
    "UNIT_BYTES",
]

f32 = np.float32
AGE_MAX = 65535
STOP_BELOW_CLUSTERS = 8  # a failing load of a group with fewer clusters stops the request's loads
TASK_SLOTS = 3  # the sample's STREAMING_MAX_ACTIVE_TASKS: slots per task kind (request, storage, update)
CHUNK_ITEMS = 32  # node items a warp of the sample's persistent traversal takes at once
M32 = 0xFFFFFFFF
LOAD_ORDERS = ("traversal", "error", "coarse_to_fine", "prefetch")
UNLOAD_ORDERS = ("age", "oldest", "finest")
TRANSIENT_STATS_KEYS = ("pops", "ideal_rendered_clusters", "cut_missing_clusters", "cut_extra_clusters")

# The traversal's bits (as jaxstream.runtime.types.ERROR_BITS) and the request lists' overflows.
STREAMING_ERROR_BITS = {
    "traversal_overflow": 1 << 0,
    "group_overflow": 1 << 1,
    "render_overflow": 1 << 2,
}

STATS_KEYS = (
    "loads_requested",
    "unloads_requested",
    "loads_served",
    "unloads_served",
    "load_fail_transfer",
    "load_fail_storage",
    "load_fail_groups",
    "load_fail_clusters",
    "could_not_transfer",
    "could_not_store",
    "could_not_allocate_group",
    "uncompleted_load_count",
    "requests_dropped",
    "requests_skipped",
    "host_waits",
    "host_wait_frames",
    "transfer_bytes",
    "geometry_used_bytes",
    "resident_groups",
    "resident_clusters",
    "resident_triangles",
    "host_resident_groups",
    "resident_groups_budget",
    "geometry_budget_bytes",
    "geometry_use",
    "warn_resident_groups",
    "warn_geometry_memory",
    "pending_loads",
    "rendered_clusters",
    "rendered_triangles",
    "forced_clusters",
    "delivered_error_max_px",
    "delivered_error_mean_px",
    "load_list_overflow",
    "unload_list_overflow",
    "request_candidates_overflow",
    "pixel_error",
    "error_bits",
    "request_error_bits",
)


# storage_model="blocks" adds these stats; cluster_ids="ranges" the second set (and the last
# key of the first: loads refused that the exact accounting would have served).
BLOCK_STATS_KEYS = (
    "geometry_requested_bytes",
    "geometry_leaked_bytes",
    "geometry_reserved_bytes",
    "storage_refused_ideal_fits",
    "refused_ideal_fits",
)
RANGE_STATS_KEYS = ("clusters_refused_ideal_fits", "refused_ideal_fits")


@dataclass
class _Lists:
    """What the passes of one traversal fill (two-pass culling's second pass goes on from the
    first's): the render list (clamped) and its counters, the requests and their count, the
    node items and traversed groups of every pass."""

    r_inst: list = field(default_factory=list)
    r_cl: list = field(default_factory=list)
    r_count: int = 0
    tris: int = 0
    forced: int = 0
    err_max: np.float32 = f32(0.0)
    err_sum: np.float32 = f32(0.0)
    loads: list = field(default_factory=list)
    load_count: int = 0
    node_items: int = 0
    group_items: int = 0
    instances_out: list = field(default_factory=list)  # the last pass's: culled, per instance


@dataclass
class Request:
    """What the device hands to the host at the end of frame `frame`."""

    frame: int
    loads: list  # group ids, at most max_loads
    unloads: list  # group ids, at most max_unloads
    load_count: int  # unclamped
    unload_count: int  # unclamped
    error_bits: int
    clas: ClasStatus | None = None  # ray tracing: the CLAS buffer at the end of the frame


@dataclass
class Task:
    """An update task: patches (group, resident id), unloads applied before loads."""

    made: int  # frame whose host step made it
    apply: int  # frame in which the device applies it
    unloads: list = field(default_factory=list)
    loads: list = field(default_factory=list)
    transfer_units: int = 0
    free_units: int = 0  # storage of its unloads, freed at apply + L
    free_handles: list = field(default_factory=list)  # storage_model "blocks": their allocations
    clas_worst: int = 0  # ray tracing: worst-case CLAS blocks of its loads
    clas_reserved: int = 0  # ray tracing: the CLAS buffer size (blocks) the host decided with it


class TaskQueue:
    """The sample's `StreamingTaskQueue`: TASK_SLOTS slot bits (the lowest free one is taken)
    and a FIFO of pushed tasks, each with the clock time at which it is complete and an
    optional dependent (an update to apply once a transfer is done)."""

    def __init__(self):
        self.free = [True] * TASK_SLOTS
        self.fifo: deque = deque()  # [slot, complete time, payload, dependent]

    def acquire(self):
        for i in range(TASK_SLOTS):
            if self.free[i]:
                self.free[i] = False
                return i
        return None

    def release(self, i: int) -> None:
        assert not self.free[i], "released a free slot"
        self.free[i] = True

    def held(self) -> int:
        return TASK_SLOTS - sum(self.free)

    def can_pop(self, clock: "Clock", ensure: bool) -> bool:
        """With `ensure` and no free slot, the host blocks until the front is complete."""
        if ensure and not any(self.free) and self.fifo:
            clock.wait_until(self.fifo[0][1])
        return bool(self.fifo) and self.fifo[0][1] <= clock.now

    def push(self, slot, complete, payload=None, dependent=None) -> None:
        self.fifo.append([slot, complete, payload, dependent])

    def pop(self):
        return self.fifo.popleft()


class Clock:
    """The host's time in ticks (16-byte units of transfer bandwidth with asynchronous transfer,
    frames without); waits move it on and are counted."""

    def __init__(self):
        self.now = 0
        self.waits = 0
        self.waited = 0

    def wait_until(self, t: int) -> None:
        if t > self.now:
            self.waits += 1
            self.waited += t - self.now
            self.now = t


def _units_ceil(nbytes: int) -> int:
    return -(-int(nbytes) // UNIT_BYTES)


def _units_floor(nbytes: int) -> int:
    return int(nbytes) // UNIT_BYTES


def _metric_distance(sphere, eye, w, s, near):
    """max(near, |eye - W(c)| - r * s) in `coarse_enough`'s float32 order (readbacks only)."""
    cx, cy, cz, r = sphere[:, 0], sphere[:, 1], sphere[:, 2], sphere[:, 3]
    with np.errstate(over="ignore"):
        wx = ((w[0, 0] * cx + w[0, 1] * cy) + w[0, 2] * cz) + w[0, 3]
        wy = ((w[1, 0] * cx + w[1, 1] * cy) + w[1, 2] * cz) + w[1, 3]
        wz = ((w[2, 0] * cx + w[2, 1] * cy) + w[2, 2] * cz) + w[2, 3]
        dx, dy, dz = eye[0] - wx, eye[1] - wy, eye[2] - wz
        dist_centre = np.sqrt((dx * dx + dy * dy) + dz * dz)
        return np.maximum(near, dist_centre - r * s)


def chunk_hash_of(frame: int, chunk: int) -> int:
    """murmur3's 32-bit finaliser of (frame * 0x9E3779B1) XOR chunk, modulo 2^32."""
    h = ((frame * 0x9E3779B1) & M32) ^ chunk
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & M32
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & M32
    return h ^ (h >> 16)


def _check_int(name, value, low):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"ReferenceStreamer: {name} must be an int >= {low}, got {value!r}")
    return int(value)


class ReferenceStreamer:
    """The whole streaming frame (device passes and host), sequential NumPy. See the module doc.

    The scene's tables: `tables` (`reference.scene_tables.ReferenceTables`, built here from
    the assets; `arrays` is the same object) and, copied from it, `group_units`,
    `group_clusters`, `group_triangles`, `group_level`, `group_persistent`, `node_depth` and
    `parents` (each group's DAG parents, ascending).

    Public state after each `step` (names of docs/streaming_model.md): device `address`,
    `resident_group`, `resident_age`, `resident_level`, `resident_active_pos`, `active` (the
    first `active_count` entries), `frame`; host `in_table`, `host_rid`, `free_ids` (sorted),
    `storage_units`, `clusters_used`, `groups_used`, `pixel_error`, `load_factor_ema`,
    `task_queue`, `pending_frees` [(complete frame, units, allocations)]; this frame's `render_instance`,
    `render_cluster` (clamped), `load_list`, `unload_list` (clamped), `load_count`,
    `unload_count` (unclamped), `error_bits` (this frame's request's), `last_task` (made this frame, or None),
    `applied_task` (applied this frame, or None). Ray tracing: `clas` (the device's CLAS
    buffer, `reference.clas.ClasDevice`: `offset` and `alloc` per resident id in 128-byte
    blocks, `bitmap`, `reserved_blocks`, `used_blocks`, `alloc_blocks`, `max_sized_left`),
    `clas_host` (`ClasHost`: the host's `reserved_blocks`, `seen_alloc`), `clas_settings`;
    None otherwise.
    """

    def __init__(
        self,
        scene,
        *,
        max_groups=65536,
        max_clusters=None,
        max_loads=128,
        max_unloads=1024,
        latency_frames=2,
        async_transfer=False,
        adaptive_error=False,
        adaptive_timing="before_host",
        max_tasks=3,
        task_model="slots",
        request_order="chunks",
        max_request_candidates=4096,
        max_traversal_items=1 << 20,
        max_render_clusters=1 << 20,
        loads_per_frame=128,
        unloads_per_frame=1024,
        transfer_bytes_per_frame=32 << 20,
        geometry_bytes=2 << 30,
        age_threshold=16,
        transfer_bandwidth=64 << 20,
        max_resident_groups=None,
        max_resident_clusters=None,
        ray_tracing=False,
        clas_scheme="allocator",
        clas_unit_shift=0,
        clas_sector_shift=10,
        clas_initial_bytes=128 << 20,
        clas_max_bytes=2 << 30,
        clas_grow_bytes=128 << 20,
        clas_growth="ahead",
        compaction_order="race",
        clas_load="pieces",
        clas_model=None,
        culling=False,
        culled_error_scale=2.0,
        culling_bounds="boxes",
        storage_model="blocks",
        cluster_ids="ranges",
        persistent="root",
        load_order="traversal",
        prefetch_frames=4,
        unload_order="age",
        transients=False,
        occlusion=False,
        occlusion_viewport=(1152, 562),
        occlusion_triangles=1 << 18,
        two_pass=False,
    ):
        if persistent not in ("root", "terminal"):
            raise ValueError(f"ReferenceStreamer: persistent must be 'root' or 'terminal', got {persistent!r}")
        self.tables = t = reference_tables(scene, persistent)
        self.max_groups = _check_int("max_groups", max_groups, 1)
        if max_clusters is None:  # the sample's rule: resident groups x the group size
            max_clusters = self.max_groups * t.group_size
        self.max_clusters = _check_int("max_clusters", max_clusters, 1)
        self.max_loads = _check_int("max_loads", max_loads, 1)
        self.max_unloads = _check_int("max_unloads", max_unloads, 1)
        self.latency_frames = _check_int("latency_frames", latency_frames, 1)
        self.max_tasks = _check_int("max_tasks", max_tasks, 1)
        if task_model not in ("slots", "queue"):
            raise ValueError(f"ReferenceStreamer: task_model must be 'slots' or 'queue', got {task_model!r}")
        if task_model == "slots" and self.latency_frames > TASK_SLOTS:
            raise ValueError(f"ReferenceStreamer: task_model 'slots' allows latency_frames 1..{TASK_SLOTS}")
        if request_order not in ("chunks", "bfs"):
            raise ValueError(f"ReferenceStreamer: request_order must be 'chunks' or 'bfs', got {request_order!r}")
        self.task_model, self.request_order = task_model, request_order
        if load_order not in LOAD_ORDERS:
            raise ValueError(f"ReferenceStreamer: load_order must be one of {LOAD_ORDERS}, got {load_order!r}")
        self.load_order = load_order
        if unload_order not in UNLOAD_ORDERS:
            raise ValueError(f"ReferenceStreamer: unload_order must be one of {UNLOAD_ORDERS}, got {unload_order!r}")
        self.unload_order = unload_order
        self.prefetch_frames = _check_int("prefetch_frames", prefetch_frames, 1)
        self.transients = bool(transients)
        self._last_rendered, self._last_changed, self._frames_seen = set(), set(), 0
        self.max_request_candidates = _check_int("max_request_candidates", max_request_candidates, self.max_loads)
        self.max_traversal_items = _check_int("max_traversal_items", max_traversal_items, 1)
        self.max_render_clusters = _check_int("max_render_clusters", max_render_clusters, 1)
        self.async_transfer = bool(async_transfer)
        self.adaptive_error = bool(adaptive_error)
        self.culling = bool(culling)
        self.culled_error_scale = f32(culled_error_scale)
        if not (np.isfinite(self.culled_error_scale) and self.culled_error_scale >= 1):
            raise ValueError(
                f"ReferenceStreamer: culled_error_scale must be a finite number >= 1, got {culled_error_scale!r}"
            )
        if culling_bounds not in ("boxes", "spheres"):
            raise ValueError(f"ReferenceStreamer: culling_bounds must be 'boxes' or 'spheres', got {culling_bounds!r}")
        self.culling_bounds = culling_bounds
        self._cull_planes = None  # the frustum of the previous step (culling)
        self.occlusion = bool(occlusion)
        if self.occlusion and (not self.culling or culling_bounds != "boxes" or ray_tracing):
            raise ValueError("ReferenceStreamer: occlusion needs culling=True, culling_bounds='boxes' and raster")
        if self.occlusion:
            self.occlusion_viewport = (int(occlusion_viewport[0]), int(occlusion_viewport[1]))
            self.occlusion_triangles = _check_int("occlusion_triangles", occlusion_triangles, 1)
            self._scene_assets = list(scene.assets)
            # Every pyramid texel 0 (the far plane) before the first frame: nothing is hidden.
            self.hiz_levels = pyramid_levels(np.zeros(self.occlusion_viewport[::-1], f32))
        self.two_pass = bool(two_pass)
        if self.two_pass and not self.occlusion:
            raise ValueError("ReferenceStreamer: two_pass needs occlusion=True")
        if adaptive_timing not in ("before_host", "after_host"):
            raise ValueError(f"ReferenceStreamer: adaptive_timing must be 'before_host' or 'after_host', got {adaptive_timing!r}")
        self.adaptive_timing = adaptive_timing
        # Dynamic budgets (may be changed between frames).
        self.loads_per_frame = _check_int("loads_per_frame", loads_per_frame, 0)
        self.unloads_per_frame = _check_int("unloads_per_frame", unloads_per_frame, 0)
        self.transfer_bytes_per_frame = _check_int("transfer_bytes_per_frame", transfer_bytes_per_frame, 0)
        self.geometry_bytes = _check_int("geometry_bytes", geometry_bytes, 0)
        self.age_threshold = _check_int("age_threshold", age_threshold, 0)
        self.transfer_bandwidth = _check_int("transfer_bandwidth", transfer_bandwidth, 0)
        if self.async_transfer and _units_floor(self.transfer_bandwidth) < 1:
            raise ValueError("ReferenceStreamer: transfer_bandwidth must be at least 16 bytes per frame")

        # ---- scene tables (global ids; reference/scene_tables.py)
        self.scene = scene
        self.arrays = t  # the traversal's view of the same tables
        self.cluster_sphere = t.cluster_sphere
        self.num_groups = G = t.num_groups
        self.num_instances = t.num_instances
        if storage_model not in ("blocks", "sum"):
            raise ValueError(f"ReferenceStreamer: storage_model must be 'blocks' or 'sum', got {storage_model!r}")
        if cluster_ids not in ("ranges", "count"):
            raise ValueError(f"ReferenceStreamer: cluster_ids must be 'ranges' or 'count', got {cluster_ids!r}")
        self.storage_model, self.cluster_ids, self.persistent = storage_model, cluster_ids, persistent
        self.group_units = t.group_units
        self.group_level = t.group_level
        self.group_persistent = t.group_persistent
        self.group_clusters = t.group_clusters
        self.group_triangles = t.group_triangles  # the resident-triangles statistic
        self.node_depth = t.node_depth  # request_order "chunks": an item's depth below its root
        # DAG parents (load_order "coarse_to_fine"): the groups holding the clusters each
        # group's simplification produced.
        self.parents = t.group_parents
        self.num_persistent = P = int(self.group_persistent.sum())
        self.persistent_clusters = Pc = int(self.group_clusters[self.group_persistent].sum())
        self.R = R = max(self.max_groups, P)
        self.CS = max(self.max_clusters, Pc)
        self.cluster_stride = int(self.group_clusters.max())  # resident id r owns slots [r*S, r*S+n)
        self.max_resident_groups = R if max_resident_groups is None else _check_int("max_resident_groups", max_resident_groups, 0)
        self.max_resident_clusters = (
            self.CS if max_resident_clusters is None else _check_int("max_resident_clusters", max_resident_clusters, 0)
        )
        # ---- ray tracing: the CLAS buffer (reference/clas.py)
        self.ray_tracing = bool(ray_tracing)
        self.clas = self.clas_host = self.clas_settings = None
        if self.ray_tracing:
            self.clas_settings = clas_settings(
                scene,
                [int(g) for g in np.flatnonzero(self.group_persistent)],
                [int(n) for n in self.group_clusters],
                scheme=clas_scheme,
                unit_shift=_check_int("clas_unit_shift", clas_unit_shift, 0),
                sector_shift=_check_int("clas_sector_shift", clas_sector_shift, 0),
                initial_bytes=_check_int("clas_initial_bytes", clas_initial_bytes, 1),
                max_bytes=_check_int("clas_max_bytes", clas_max_bytes, 1),
                grow_bytes=_check_int("clas_grow_bytes", clas_grow_bytes, 1),
                model=clas_model,  # None: the size model's defaults (reference.clas.CLAS_SIZE_DEFAULTS)
                growth=clas_growth,
                compaction_order=compaction_order,
                load=clas_load,
            )

        # ---- device state
        self.address = np.full(G, -1, dtype=np.int32)
        self.resident_group = np.full(R, -1, dtype=np.int32)
        self.resident_age = np.zeros(R, dtype=np.int32)
        self.resident_level = np.zeros(R, dtype=np.int32)
        self.resident_active_pos = np.full(R, -1, dtype=np.int32)
        self._active = np.zeros(R, dtype=np.int32)
        self.active_count = 0
        self.frame = 0
        # ---- host state
        self.in_table = np.zeros(G, dtype=bool)
        self.host_rid = np.full(G, -1, dtype=np.int32)
        r = 0
        for g in range(G):  # persistent groups: resident ids 0..P-1 in global group order
            if self.group_persistent[g]:
                self.address[g] = r
                self.resident_group[r] = g
                self.resident_level[r] = self.group_level[g]
                self.in_table[g] = True
                self.host_rid[g] = r
                r += 1
        self._free = list(range(P, R))  # a heap (ascending list is a valid heap)
        self.storage_units = 0
        self.clusters_used = Pc
        self.groups_used = P
        # The sample's storage blocks: the block size is fixed by the budget at the start.
        self.storage = None
        self.storage_handles: dict[int, tuple] = {}  # in-table group -> its allocation
        if storage_model == "blocks":
            big = [g for g in range(G) if not self.group_persistent[g] and self.group_units[g] >= SAMPLE_BLOCK_UNITS]
            if big:
                raise ValueError(f"ReferenceStreamer: storage_model='blocks': group {big[0]} needs 128 MiB or more")
            self.storage = BlockStorage(min(SAMPLE_BLOCK_UNITS, max(1, _units_floor(self.geometry_bytes))))
        # The sample's cluster ids: persistent groups first, in group order.
        self.cluster_pool = None
        self.group_first_cluster: dict[int, int] = {}
        if cluster_ids == "ranges":
            self.cluster_pool = IdRanges(self.CS, Pc)
            pos = 0
            for g in np.flatnonzero(self.group_persistent):
                self.group_first_cluster[int(g)] = pos
                pos += int(self.group_clusters[g])
        self.task_queue: list[Task] = []
        self.pending_frees: list[tuple[int, int, list]] = []  # (complete frame, units, allocations)
        self._last_apply = None  # apply frame of the last task queued
        self._requests: dict[int, Request] = {}
        # task_model "slots": the sample's three task queues and the host's clock
        self.clock = Clock()
        self.request_queue, self.storage_queue, self.update_queue = TaskQueue(), TaskQueue(), TaskQueue()
        self._link_end = 0  # when the transfer queue's last transfer ends
        self._request_slot = None  # (slot, frame time) acquired for this frame's request
        self.load_factor_ema = f32(0.0)
        self.pixel_error = f32(0.0)  # the current pixel error (0 at first, as the sample's)
        # ---- this frame's outputs
        self.render_instance = np.zeros(0, dtype=np.int32)
        self.render_cluster = np.zeros(0, dtype=np.int32)
        self.load_list = np.zeros(0, dtype=np.int32)
        self.unload_list = np.zeros(0, dtype=np.int32)
        self.load_count = 0
        self.unload_count = 0
        self.error_bits = 0
        self.last_task: Task | None = None
        self.applied_task: Task | None = None
        if self.ray_tracing:  # persistent groups (ids 0..P-1) get their CLAS now
            persistent_groups = [int(g) for g in np.flatnonzero(self.group_persistent)]
            self.clas = ClasDevice(self.clas_settings, persistent_groups, R)
            self.clas_host = ClasHost(self.clas_settings)

    # ------------------------------------------------------------------ views of the state
    @property
    def active(self) -> np.ndarray:
        return self._active[: self.active_count].copy()

    @property
    def free_ids(self) -> np.ndarray:
        return np.array(sorted(self._free), dtype=np.int32)

    def _budget_groups(self) -> int:
        return min(self.max_resident_groups, self.R)

    def _budget_clusters(self) -> int:
        return min(self.max_resident_clusters, self.CS)

    # ------------------------------------------------------------------ one frame
    def step(self, eye, pixel_scale, pixel_error=1.0, near=0.01, frustum=None, ahead=None, raster=None) -> dict:
        """One frame. `frustum`: this step's camera frustum, required with culling: its
        culling view-projection (4, 4) with `culling_bounds` "boxes", its planes (6, 4) with
        "spheres".
        `raster` (occlusion): (rows (5, 3): the camera's eye, right, up, forward and (k, 0, 0)
        with k = height / (2 tan(fov_y / 2)); (a, b): its reversed depth a / w + b), the camera
        this frame's depth image is drawn with.
        `ahead` (load_order "prefetch"): (eye, pixel_scale, near, frustum) of the camera
        `prefetch_frames` ahead on the path; default this step's own."""
        f = self.frame
        planes = this = None
        if self.culling:
            if frustum is None:
                raise ValueError("ReferenceStreamer.step: culling needs the camera's frustum planes (frustum=)")
            this = self._frustum(frustum)
            planes = this if self._cull_planes is None else self._cull_planes
            self._cull_planes = this
        stats = dict.fromkeys(self._stats_keys(), 0)

        # 1. Host begin.
        self.applied_task = self._host_begin(f, f32(pixel_error), stats)

        # 2. update_scene.
        if self.applied_task is not None:
            self._update_scene(self.applied_task)
        if self.load_order == "coarse_to_fine":  # loads now resident whose parents are not
            loads = self.applied_task.loads if self.applied_task is not None else []
            stats["orphan_loads"] = sum(any(self.address[p] < 0 for p in self.parents[g]) for g, _ in loads)
        stats["resident_groups"] = int(np.count_nonzero(self.resident_group >= 0))
        occupied = self.resident_group[self.resident_group >= 0]
        stats["resident_clusters"] = int(self.group_clusters[occupied].sum())
        stats["resident_triangles"] = int(self.group_triangles[occupied].sum())

        # CLAS work before the traversal (unloads; compaction's packing / the allocator's scan).
        if self.clas is not None:
            ahead = self.clas_settings.growth == "ahead"
            reserved = self.clas_host.reserved_blocks if ahead else None  # a step is effective at once
            self.clas.before_traversal(self.applied_task, reserved=reserved, active=self.active)

        # 3. Traversal with residency.
        pixel = f32(pixel_scale)
        threshold = f32(pixel * self.pixel_error)
        if self.occlusion and raster is None:
            raise ValueError("ReferenceStreamer.step: occlusion needs the camera's raster view (raster=)")
        bits = self._traverse(f, np.asarray(eye, dtype=f32).reshape(3), threshold, pixel, f32(near), stats, planes,
                              this if self.two_pass else None, raster)  # fmt: skip
        if self.occlusion and not self.two_pass:
            self._draw_depth(raster, f32(near), stats)
        if self.load_order == "prefetch":
            a_eye, a_pixel, a_near, a_planes = ahead if ahead is not None else (eye, pixel_scale, near, frustum)
            a_planes = self._frustum(a_planes) if self.culling else None
            self._prefetch(f, np.asarray(a_eye, dtype=f32).reshape(3), f32(f32(a_pixel) * self.pixel_error),
                           f32(near if a_near is None else a_near), a_planes)  # fmt: skip
        if self.transients:
            self._transients(np.asarray(eye, dtype=f32).reshape(3), threshold, f32(near), planes, stats)

        # 4. agefilter_groups.
        unloads, unload_count = [], 0
        old = []  # (active-list place, age, group) of each group old enough
        for k in range(self.active_count):
            r = int(self._active[k])
            age = min(int(self.resident_age[r]) + 1, AGE_MAX)
            self.resident_age[r] = age
            if age > self.age_threshold:
                old.append((k, age, int(self.resident_group[r])))
                if unload_count < self.max_unloads:
                    unloads.append(int(self.resident_group[r]))
                unload_count += 1
        if self.unload_order != "age":  # the whole old-enough list ordered, then clamped
            if self.unload_order == "oldest":
                ranked = sorted(old, key=lambda e: (-e[1], e[0]))
            else:  # "finest": finest level first, then the oldest, then list order
                ranked = sorted(old, key=lambda e: (int(self.group_level[e[2]]), -e[1], e[0]))
            unloads = [g for _, _, g in ranked[: self.max_unloads]]

        # CLAS work after the traversal (the new groups' CLAS placed; the status).
        clas_status = None
        if self.clas is not None:
            self.clas.after_traversal(self.applied_task)
            clas_status = self.clas.status()
            stats.update(self.clas.stats())
            if clas_status.failed:
                bits |= CLAS_ERROR_BIT

        # 5. End: the request of frame f.
        stats["load_list_overflow"] = int(self.load_count > self.max_loads)
        if self.request_order == "chunks" or self.load_order in ("error", "coarse_to_fine"):
            stats["request_candidates_overflow"] = int(self.load_count > self.max_request_candidates)
        stats["unload_list_overflow"] = int(unload_count > self.max_unloads)
        self.unload_list = np.array(unloads, dtype=np.int32)
        self.unload_count = unload_count
        self.error_bits = bits
        stats["error_bits"] = bits
        self._end_frame(
            Request(f, [int(g) for g in self.load_list], unloads, self.load_count, unload_count, bits, clas_status)
        )
        stats["loads_requested"] = self.load_count
        stats["unloads_requested"] = unload_count
        self._sample_warnings(stats)
        return stats

    def _stats_keys(self) -> tuple:
        keys = STATS_KEYS + (CLAS_STATS_KEYS if self.ray_tracing else ())
        if self.load_order == "coarse_to_fine":
            keys = keys + ("orphan_loads", "loads_waiting_parents")
        if self.transients:
            keys = keys + TRANSIENT_STATS_KEYS
        if self.occlusion:
            keys = keys + ("occlusion_undrawn_clusters", "occlusion_drawn_triangles")
        if self.two_pass:
            keys = keys + ("occlusion_second_pass_clusters",)
        return keys + (BLOCK_STATS_KEYS if self.storage is not None else ()) + (
            RANGE_STATS_KEYS if self.cluster_pool else ())

    def _end_frame(self, request: Request) -> None:
        """5. The frame's request is handed to the host (read once complete); `frame += 1`."""
        self._requests[request.frame] = request
        if self.task_model == "slots":  # complete once this frame's device work is
            slot, complete = self._request_slot
            self.request_queue.push(slot, complete, request.frame)
        self.frame = request.frame + 1

    def step_host(self, loads=(), unloads=(), pixel_error=1.0) -> dict:
        """A frame of the host alone (raster; no device work, for tests of the host's rules):
        host begin, then the frame ends with a request of the given load and unload lists.
        Returns the host's stats; `applied_task` is the task the device would have applied."""
        f = self.frame
        stats = dict.fromkeys(self._stats_keys(), 0)
        self.applied_task = self._host_begin(f, f32(pixel_error), stats)
        loads, unloads = [int(g) for g in loads], [int(g) for g in unloads]
        self._end_frame(Request(f, loads, unloads, len(loads), len(unloads), 0))
        return stats

    @staticmethod
    def _sample_warnings(stats: dict) -> None:
        """The sample's whole-number percentages (truncated, a budget of 0 read as 1) and its
        three warnings: resident groups at 100%, CLAS groups left at most 1%, geometry at 99%."""

        def pct(used, budget):
            return (100 * used) // max(budget, 1)

        used = stats.get("geometry_requested_bytes", stats["geometry_used_bytes"])  # blocks: the requested bytes
        stats["geometry_use"] = used / max(stats["geometry_budget_bytes"], 1)
        stats["warn_geometry_memory"] = int(pct(used, stats["geometry_budget_bytes"]) >= 99)
        stats["warn_resident_groups"] = int(pct(stats["host_resident_groups"], stats["resident_groups_budget"]) >= 100)
        if "clas_budget_bytes" in stats:
            left, pieces = stats["clas_max_sized_left"], stats["clas_max_sized_reserved"]
            stats["clas_use"] = stats["clas_allocated_bytes"] / max(stats["clas_budget_bytes"], 1)
            stats["clas_groups_left_fraction"] = left / max(pieces, 1)
            stats["warn_clas_groups_left"] = int(pct(left, pieces) <= 1)

    # ------------------------------------------------------------------ host
    def _host_begin(self, f: int, configured: np.float32, stats: dict) -> Task | None:
        # 0. Adaptive error at the sample's time: from the state the previous host steps left.
        if self.adaptive_error and self.adaptive_timing == "before_host":
            self._adapt(configured, max(configured, self.pixel_error))
        self.last_task = None
        clas = self.clas_host
        if clas is not None:
            clas.grew = 0
        if self.task_model == "slots":
            applied = self._host_slots(f, stats)
        else:
            applied = self._host_queue(f, stats)
        stats["geometry_used_bytes"] = self.storage_units * UNIT_BYTES
        if clas is not None:
            stats["clas_grow_events"] = clas.grew
        budget = _units_floor(self.geometry_bytes)
        if self.storage is not None:  # the sample's maxDataBytes: the whole blocks of the budget
            budget = budget // self.storage.block_units * self.storage.block_units
        stats["geometry_budget_bytes"] = budget * UNIT_BYTES
        stats["host_resident_groups"] = self.groups_used
        stats["resident_groups_budget"] = self._budget_groups()
        if self.storage is not None:
            stats["geometry_requested_bytes"] = self.storage.requested * UNIT_BYTES
            stats["geometry_leaked_bytes"] = (self.storage.requested - self.storage_units) * UNIT_BYTES
            stats["geometry_reserved_bytes"] = len(self.storage.active) * self.storage.block_units * UNIT_BYTES
        stats["pending_loads"] = sum(len(t.loads) for t in self.task_queue)

        # d. Adaptive error at the "after_host" time: from this frame's host state.
        if self.adaptive_error and self.adaptive_timing == "after_host":
            self._adapt(configured, self.pixel_error)
        elif not self.adaptive_error:
            self.pixel_error = configured
        stats["pixel_error"] = float(self.pixel_error)
        return applied

    def _read_request(self, request: Request, f: int, stats: dict) -> None:
        """The host reads a completed request: its error bits, its CLAS status, and (allocator,
        "ahead") the buffer's growth ahead of need, whether or not the request is then served."""
        stats["request_error_bits"] = request.error_bits
        clas = self.clas_host
        if clas is not None:
            clas.seen_alloc = request.clas.alloc_blocks
            clas.seen_max_sized_left = request.clas.max_sized_left
            if clas.s.growth == "ahead" and clas.s.scheme == "allocator":
                clas.grow_ahead(request, self.task_queue, f, self.max_loads)

    def _host_queue(self, f: int, stats: dict) -> Task | None:
        """Steps a-c with task_model "queue": a FIFO of at most `max_tasks` tasks with apply frames."""
        L = self.latency_frames
        # a. Completed updates free their unloaded storage.
        still = []
        for complete, units, handles in self.pending_frees:
            if complete <= f:
                self.storage_units -= units
                for handle in handles:
                    self.storage.free(handle)
            else:
                still.append((complete, units, handles))
        self.pending_frees = still

        # b. The request of frame f - L.
        if f >= L:
            request = self._requests.pop(f - L)
            self._read_request(request, f, stats)
            if len(self.task_queue) >= self.max_tasks:
                stats["requests_dropped"] = 1
            else:
                task, counts = self.plan(request, f)
                stats.update(counts)
                stats["transfer_bytes"] = task.transfer_units * UNIT_BYTES
                if task.unloads or task.loads:
                    if self.async_transfer:
                        bw = _units_floor(self.transfer_bandwidth)
                        delay = max(1, -(-task.transfer_units // bw))
                        task.apply = f + delay
                    else:
                        task.apply = f
                    if self._last_apply is not None:
                        task.apply = max(task.apply, self._last_apply + 1)
                    self._last_apply = task.apply
                    self.task_queue.append(task)
                    if task.free_units:
                        self.pending_frees.append((task.apply + L, task.free_units, task.free_handles))
                    self.last_task = task

        # c. Apply the head of the queue when due.
        applied = None
        if self.task_queue and self.task_queue[0].apply <= f:
            applied = self.task_queue.pop(0)
            if self.clas_host is not None:
                self.clas_host.applied.append((f, len(applied.loads), applied.clas_worst))
        return applied

    def _host_slots(self, f: int, stats: dict) -> Task | None:
        """Steps a-c with task_model "slots": the sample's `cmdBeginFrame` with its three task
        queues (request, storage, update) of TASK_SLOTS slots each, on the host's clock."""
        L, clock = self.latency_frames, self.clock
        tick = _units_floor(self.transfer_bandwidth) if self.async_transfer else 1
        if f > 0:
            clock.now += tick  # one frame of time
        waits, waited = clock.waits, clock.waited
        # 1. Every completed update (waiting for the oldest applied one if no slot is free)
        # gives its slot back and frees the storage of its unloads.
        while self.update_queue.can_pop(clock, True):
            slot, _, task, _ = self.update_queue.pop()
            self.storage_units -= task.free_units
            for handle in task.free_handles:
                self.storage.free(handle)
            self.update_queue.release(slot)
        # 2. At most one completed transfer (waiting for the front one if no slot is free);
        # with asynchronous transfer its update is this frame's.
        apply = None
        if self.storage_queue.can_pop(clock, True):
            slot, _, _, dependent = self.storage_queue.pop()
            self.storage_queue.release(slot)
            if dependent is not None:
                apply = dependent
        # 3. The latest completed request; older completed ones are released unread.
        if self.request_queue.can_pop(clock, True):
            slot, _, frame, _ = self.request_queue.pop()
            request = self._requests.pop(frame)
            bits = 0
            while self.request_queue.can_pop(clock, False):
                self.request_queue.release(slot)
                stats["requests_skipped"] += 1
                bits |= request.error_bits
                slot, _, frame, _ = self.request_queue.pop()
                request = self._requests.pop(frame)
            self._read_request(request, f, stats)
            stats["request_error_bits"] |= bits
            apply = self._handle_slots(request, slot, f, apply, stats) or apply
        # 4. Apply the update (a popped transfer's, or the one just made on the main queue).
        if apply is not None:
            slot, task = apply
            task.apply = f
            self.task_queue.remove(task)
            self.update_queue.push(slot, clock.now + L * tick, task)
            if self.clas_host is not None:
                self.clas_host.applied.append((f, len(task.loads), task.clas_worst))
        # 5. This frame's request takes a slot (there always is one: latency_frames <= 3).
        slot = self.request_queue.acquire()
        assert slot is not None, "no request slot"
        self._request_slot = (slot, clock.now + L * tick)
        stats["host_waits"] = clock.waits - waits
        stats["host_wait_frames"] = (clock.waited - waited) / tick
        return None if apply is None else apply[1]

    def _handle_slots(self, request: Request, request_slot: int, f: int, popped, stats: dict):
        """`handleCompletedRequest`: returns (update slot, task) to apply now (main queue), or None."""
        L, clock = self.latency_frames, self.clock
        tick = _units_floor(self.transfer_bandwidth) if self.async_transfer else 1
        rq, sq, uq = self.request_queue, self.storage_queue, self.update_queue
        if min(request.load_count, self.max_loads) == 0 and min(request.unload_count, self.max_unloads) == 0:
            rq.release(request_slot)  # nothing to do: not a drop
            return None
        s_slot, u_slot = sq.acquire(), uq.acquire()
        if s_slot is None or u_slot is None:
            for q, i in ((sq, s_slot), (uq, u_slot)):
                if i is not None:
                    q.release(i)
            rq.release(request_slot)
            stats["requests_dropped"] = 1
            return None
        task, counts = self.plan(request, f)
        stats.update(counts)
        stats["transfer_bytes"] = task.transfer_units * UNIT_BYTES
        if not (task.unloads or task.loads):
            rq.release(request_slot)
            uq.release(u_slot)
            sq.release(s_slot)
            return None
        self.task_queue.append(task)
        self.last_task = task
        rq.release(request_slot)
        if self.async_transfer:  # the transfer queue runs one transfer after the other
            end = max(clock.now, self._link_end) + task.transfer_units
            self._link_end = end
            sq.push(s_slot, end, task, dependent=(u_slot, task))
            return None
        sq.push(s_slot, clock.now + L * tick, task)  # complete with this frame's device work
        return (u_slot, task)

    def _adapt(self, configured: np.float32, current: np.float32) -> None:
        """One step of the adaptive error from the host state as it is now, `current` the
        value the factor applies to."""
        used, top = self.storage_units, _units_floor(self.geometry_bytes)
        if self.storage is not None:  # the sample's: requested units (refusals included) over whole blocks
            bu = self.storage.block_units
            used, top = self.storage.requested, top // bu * bu
        load = f32(f32(used) / f32(max(top, 1)))
        if self.clas_host is not None:  # CLAS use counts too
            load = max(load, self.clas_host.load_factor())
        self.load_factor_ema = f32(f32(f32(0.95) * self.load_factor_ema) + f32(f32(0.05) * load))
        if self.load_factor_ema > f32(0.85):
            current = f32(current * f32(1.02))
        elif self.load_factor_ema < f32(0.70):
            current = f32(current * f32(0.995))
        self.pixel_error = max(configured, current)

    def plan(self, request: Request, f: int) -> tuple[Task, dict]:
        """Step b for one request (the task queue aside): serve its unloads and loads, update the
        host state, return the task (apply frame not set yet) and this request's counters."""
        counts = dict(
            unloads_served=0,
            loads_served=0,
            load_fail_transfer=0,
            load_fail_storage=0,
            load_fail_groups=0,
            load_fail_clusters=0,
            could_not_transfer=0,
            could_not_store=0,
            could_not_allocate_group=0,
            uncompleted_load_count=0,
        )
        clas = self.clas_host
        if clas is not None:
            counts["load_fail_clas"] = 0
            counts["could_not_allocate_clas"] = 0
        task = Task(made=f, apply=f)

        # Unloads first.
        for g in request.unloads[: min(request.unload_count, self.max_unloads)]:
            if len(task.unloads) >= self.unloads_per_frame:
                break
            if not self.in_table[g]:
                continue
            self.in_table[g] = False
            task.unloads.append((int(g), int(self.host_rid[g])))
            self.host_rid[g] = -1
            task.free_units += int(self.group_units[g])
            if self.storage is not None:
                task.free_handles.append(self.storage_handles.pop(int(g)))

        # Loads in list order.
        transfer_budget = _units_floor(self.transfer_bytes_per_frame)
        storage_budget = _units_floor(self.geometry_bytes)
        if clas is not None:
            clas.begin_loads(request, self.task_queue)
        storage, pool = self.storage, self.cluster_pool
        if storage is not None:
            counts["storage_refused_ideal_fits"] = counts["refused_ideal_fits"] = 0
        if pool is not None:
            counts["clusters_refused_ideal_fits"] = counts["refused_ideal_fits"] = 0
        entries = request.loads[: min(request.load_count, self.max_loads)]
        if self.load_order == "coarse_to_fine":
            counts["loads_waiting_parents"] = 0
        for k, g in enumerate(entries):
            if len(task.loads) >= self.loads_per_frame:
                break
            if self.in_table[g]:
                continue
            if self.load_order == "coarse_to_fine" and not all(self.in_table[p] for p in self.parents[g]):
                counts["loads_waiting_parents"] += 1  # waits until its parents are loaded or loading
                continue
            g = int(g)
            units, n = int(self.group_units[g]), int(self.group_clusters[g])
            # Every check is evaluated (the blocks' allocation is real: it raises the
            # requested count even when it fails, and is given back when another check fails).
            ok_t = task.transfer_units + units <= transfer_budget
            sum_s = self.storage_units + units <= storage_budget
            handle = None
            if storage is not None:
                handle = storage.allocate(units, storage_budget)
                ok_s = handle is not None
            else:
                ok_s = sum_s
            ok_g = bool(self._free) and self.groups_used < self._budget_groups()
            count_c = self.clusters_used + n <= self._budget_clusters()
            ok_c = pool.find(n, self._budget_clusters()) is not None if pool is not None else count_c
            ok_x = True
            if clas is not None and ok_t and ok_s and ok_g and ok_c:
                ok_x = clas.admit(g, len(task.loads), task.clas_worst)
            elif clas is not None:  # as it stands (no growth for a load refused before it)
                ok_x = clas.holds(g, len(task.loads), task.clas_worst)
            cause = None
            for name, ok in (("transfer", ok_t), ("storage", ok_s), ("groups", ok_g), ("clusters", ok_c),
                             ("clas", ok_x)):  # fmt: skip
                if not ok:
                    cause = "load_fail_" + name
                    break
            if cause is not None:
                counts[cause] += 1  # the first failing check, in the order above
                # The sample's counters: each failed check.
                counts["could_not_transfer"] += not ok_t
                counts["could_not_store"] += not ok_s
                counts["could_not_allocate_group"] += not (ok_g and ok_c)
                if clas is not None:
                    counts["could_not_allocate_clas"] += not ok_x
                others = ok_t and ok_g and ok_x
                if storage is not None:
                    counts["storage_refused_ideal_fits"] += int(not ok_s and sum_s and ok_c and others)
                    if handle is not None:
                        storage.free(handle)
                if pool is not None:
                    counts["clusters_refused_ideal_fits"] += int(not ok_c and count_c and ok_s and others)
                if storage is not None or pool is not None:
                    counts["refused_ideal_fits"] += int(sum_s and count_c and others)
                if n < STOP_BELOW_CLUSTERS:  # the rest of the list stays undone, this entry included
                    counts["uncompleted_load_count"] += len(entries) - k
                    break
                counts["uncompleted_load_count"] += 1
                continue
            r = heapq.heappop(self._free)
            self.in_table[g] = True
            self.host_rid[g] = r
            task.loads.append((g, int(r)))
            task.transfer_units += units
            self.storage_units += units
            self.groups_used += 1
            self.clusters_used += n
            if storage is not None:
                self.storage_handles[g] = handle
            if pool is not None:
                self.group_first_cluster[g] = pool.create_range(n, self._budget_clusters())
            if clas is not None:
                task.clas_worst += self.clas_settings.group_worst[g]

        # The unloads' ids and clusters are released after the loads were placed.
        for g, r in task.unloads:
            heapq.heappush(self._free, r)
            self.clusters_used -= int(self.group_clusters[g])
            self.groups_used -= 1
            if pool is not None:
                pool.destroy_range(self.group_first_cluster.pop(g), int(self.group_clusters[g]))
        counts["unloads_served"] = len(task.unloads)
        counts["loads_served"] = len(task.loads)
        if clas is not None:
            task.clas_reserved = clas.reserved_blocks
        return task, counts

    # ------------------------------------------------------------------ device passes
    def _update_scene(self, task: Task) -> None:
        for g, r in task.unloads:
            self.address[g] = -1
            self.resident_group[r] = -1
            p = int(self.resident_active_pos[r])
            last = int(self._active[self.active_count - 1])
            self._active[p] = last
            self.resident_active_pos[last] = p
            self.resident_active_pos[r] = -1
            self.active_count -= 1
        for g, r in task.loads:
            self.address[g] = r
            self.resident_group[r] = g
            self.resident_age[r] = 0
            self.resident_level[r] = self.group_level[g]
            self._active[self.active_count] = r
            self.resident_active_pos[r] = self.active_count
            self.active_count += 1

    def _frustum(self, frustum) -> np.ndarray:
        shape = (4, 4) if self.culling_bounds == "boxes" else (6, 4)
        value = np.asarray(frustum, dtype=f32)
        if value.shape != shape:
            what = "view-projection (Camera.cull_matrix())" if shape == (4, 4) else "planes (Camera.frustum_planes())"
            raise ValueError(f"ReferenceStreamer.step: culling_bounds {self.culling_bounds!r} culls with the camera's "
                             f"{what}, shape {shape}; got shape {value.shape}")  # fmt: skip
        return value

    def _out_of_view(self, planes, nodes=None, clusters=None, levels=None):
        """out_of_view(i, first, count): True per node (or cluster) first .. first + count - 1
        of instance i that lies outside the frustum `planes` (boxes or spheres, by its shape);
        with the pyramid `levels` (occlusion), also those it hides (`reference.occlusion`)."""
        a = self.arrays
        if levels is not None:
            box = a.node_box if nodes is not None else a.cluster_box

            def hidden(i, first, count):
                m = cull_matrices(a.instance_transform[i], planes)
                return ~occlusion_visible(box[first : first + count], m, levels, self.occlusion_viewport)

            return hidden
        boxes = planes.shape == (4, 4)
        if nodes is not None:
            spheres, box = a.node_metric[:, :4], a.node_box
        else:
            spheres, box = self.cluster_sphere, a.cluster_box

        def out_of_view(i, first, count):
            w, s = a.instance_transform[i], a.instance_scale[i]
            rows = slice(first, first + count)
            return ~in_frustum(None if boxes else spheres[rows], box[rows] if boxes else None, w, s, planes)

        return out_of_view

    def _traverse(self, f, eye, threshold, pixel, near, stats, planes=None, now=None, raster=None) -> int:
        """The traversal: one pass, or with two-pass culling (`now`: this step's own frustum;
        `raster`: its camera for the depth drawn between the passes) two, the second
        appending to the first's render list and requests (`_walk`)."""
        lists = _Lists()
        levels = self.hiz_levels if self.occlusion else None
        bits = self._walk(f, eye, threshold, pixel, near, planes, levels, lists)
        if now is not None:
            first_pass = len(lists.r_cl), lists.r_count
            z0, undrawn, drawn = self._depth_image(raster, near, lists.r_inst, lists.r_cl, lists.r_count)
            bits |= self._walk(f, eye, threshold, pixel, near, now, pyramid_levels(z0), lists,
                               earlier=(planes, levels, lists.instances_out))  # fmt: skip
            z1, more_undrawn, more_drawn = self._depth_image(raster, near, lists.r_inst[first_pass[0]:],
                                                             lists.r_cl[first_pass[0]:], lists.r_count - first_pass[1])  # fmt: skip
            self.hiz_levels = pyramid_levels(np.maximum(z0, z1))
            stats["occlusion_undrawn_clusters"] = undrawn + more_undrawn
            stats["occlusion_drawn_triangles"] = drawn + more_drawn
            stats["occlusion_second_pass_clusters"] = lists.r_count - first_pass[1]
        loads = lists.loads
        if self.request_order == "chunks" and self.load_order not in ("error", "coarse_to_fine"):
            loads = [g for g, _, _ in loads[: self.max_loads]]  # each pass's already in its order
        elif self.load_order == "error":  # largest projected error first, ties in traversal order
            loads = [g for g, _ in sorted(loads, key=lambda c: -c[1])[: self.max_loads]]
        elif self.load_order == "coarse_to_fine":  # coarsest level first, ties in traversal order
            loads = [g for g, _ in sorted(loads, key=lambda c: -int(self.group_level[c[0]]))[: self.max_loads]]
        self.render_instance = np.array(lists.r_inst, dtype=np.int32)
        self.render_cluster = np.array(lists.r_cl, dtype=np.int32)
        self.load_list = np.array(loads, dtype=np.int32)
        self.load_count = lists.load_count
        stats["rendered_clusters"] = lists.r_count
        stats["rendered_triangles"] = lists.tris
        stats["forced_clusters"] = lists.forced
        stats["delivered_error_max_px"] = float(lists.err_max)
        stats["delivered_error_mean_px"] = float(f32(lists.err_sum / f32(lists.r_count))) if lists.r_count else 0.0
        self.node_items, self.group_items = lists.node_items, lists.group_items
        if lists.r_count > self.max_render_clusters:
            bits |= STREAMING_ERROR_BITS["render_overflow"]
        return bits

    def _walk(self, f, eye, threshold, pixel, near, planes, levels, lists: "_Lists", earlier=None) -> int:
        """One pass of the traversal, into `lists`: node items from the instances' roots, then
        the traversed groups' clusters. `planes`: the frustum it culls with (None: no
        culling); `levels`: the pyramid it tests against (occlusion; else None). `earlier`
        (two-pass culling's second pass): the first pass's (frustum, pyramid, instances culled,
        `lists.instances_out`): an instance that pass found visible, whose rectangle here is at most 8 pixels a side (clip valid),
        is not walked again, and a cluster whose box that pass's test passes counts as drawn.
        Returns the node and group lists' overflow bits."""
        a = self.arrays
        cap, rcap = self.max_traversal_items, self.max_render_clusters
        nm, nl = a.node_metric, a.node_link
        requested = -(f + 2)
        inv_pixel = f32(f32(1.0) / pixel)
        drop = planes is not None and not self.ray_tracing  # raster culling drops what is out of view

        if planes is not None:
            node_out = self._out_of_view(planes, nodes=True, levels=levels)
            cluster_out = self._out_of_view(planes, clusters=True, levels=levels)
        if earlier is not None:
            drawn_before = self._out_of_view(earlier[0], clusters=True, levels=earlier[1])

        # Per instance: in view (its root's box or sphere), and the error scale of its tests.
        inst_es = [f32(1.0)] * self.num_instances
        inst_out = [False] * self.num_instances
        if planes is not None:
            for i in range(self.num_instances):
                root = int(a.geometry_root[a.instance_geometry[i]])
                if earlier is None:
                    inst_out[i] = bool(node_out(i, root, 1)[0])
                else:  # the gate's parts: small instances the first pass saw are not walked again
                    inside, valid, size, hiz, small = (bool(p[0]) for p in occlusion_parts(
                        a.node_box[root : root + 1], cull_matrices(a.instance_transform[i], planes), levels,
                        self.occlusion_viewport))  # fmt: skip
                    visible = inside and (not valid or (size and hiz))
                    inst_out[i] = not visible or (valid and small and not earlier[2][i])
                if inst_out[i] and self.ray_tracing:
                    inst_es[i] = self.culled_error_scale
        lists.instances_out = inst_out

        # Node items: a FIFO seeded with every instance's root, in instance order.
        node_items, n_write = [], 0
        for i in range(self.num_instances):
            if drop and inst_out[i]:
                continue
            if n_write < cap:
                node_items.append((i, int(a.geometry_root[a.instance_geometry[i]])))
            n_write += 1
        group_items, g_count = [], 0
        sorted_order = self.load_order in ("error", "coarse_to_fine")
        chunks = self.request_order == "chunks" and not sorted_order
        loads = []  # this pass's requests; "chunks": (group, item depth, item position)
        list_cap = self.max_request_candidates if chunks or sorted_order else self.max_loads
        read = 0
        while read < min(n_write, cap):
            i, n = node_items[read]
            q = read
            read += 1
            first, count = int(nl[n, 0]), int(nl[n, 1])
            w, s = a.instance_transform[i], a.instance_scale[i]
            m = nm[first : first + count]
            passes = coarse_enough(m[:, :4], m[:, 4], eye, w, s, threshold, near, inst_es[i])
            culled = node_out(i, first, count) if drop else np.zeros(count, dtype=bool)
            for j in range(count):
                if culled[j] or not passes[j]:
                    continue
                child = first + j
                g = int(nl[child, 2])
                if g < 0:  # inner node
                    if n_write < cap:
                        node_items.append((i, child))
                    n_write += 1
                elif self.address[g] >= 0:  # resident group leaf: traversed
                    self.resident_age[self.address[g]] = 0
                    if g_count < cap:
                        group_items.append((i, g))
                    g_count += 1
                elif self.address[g] != requested:  # not resident: requested once per frame
                    self.address[g] = requested
                    if lists.load_count < list_cap:
                        if sorted_order:  # the leaf test's projected error, in float32
                            with np.errstate(over="ignore"):
                                err = min(f32(m[j, 4] * s), FLT_MAX)
                            dist = _metric_distance(m[j : j + 1, :4], eye, w, s, near)[0]
                            loads.append((g, f32(err / dist)))
                        else:
                            loads.append((g, int(self.node_depth[n]), q) if chunks else g)  # item's depth
                    lists.load_count += 1
        if chunks:
            # The sample's warps take 32-item chunks of the FIFO in an order of their own: here
            # shallower items first, then the chunks in this frame's hashed order, then
            # traversal order (a stable sort); a second pass's after the first's.
            loads.sort(key=lambda c: (c[1], chunk_hash_of(f, c[2] // CHUNK_ITEMS)))
        lists.loads += loads

        # Traversed groups: their clusters, in group-list order then cluster order.
        gm, gl, cl = a.group_metric, a.group_link, a.cluster_link
        for i, g in group_items:
            first, count = int(gl[g, 0]), int(gl[g, 1])
            gen = cl[first : first + count, 0]
            has = gen >= 0
            w, s = a.instance_transform[i], a.instance_scale[i]
            metric = gm[np.where(has, gen, 0)]
            gen_pass = coarse_enough(metric[:, :4], metric[:, 4], eye, w, s, threshold, near, inst_es[i])
            culled = cluster_out(i, first, count) if drop else np.zeros(count, bool)
            if earlier is not None:
                culled = culled | ~drawn_before(i, first, count)
            with np.errstate(over="ignore"):
                err_world = np.minimum(metric[:, 4] * s, FLT_MAX)
            distance = _metric_distance(metric[:, :4], eye, w, s, near)
            for j in range(count):
                c = first + j
                k = int(gen[j])
                if culled[j]:
                    render = False
                elif k < 0:
                    render = True
                elif not gen_pass[j]:
                    render = True
                elif self.address[k] < 0:
                    render = True
                    lists.forced += 1
                else:
                    render = False
                if not render:
                    continue
                if lists.r_count < rcap:
                    lists.r_inst.append(i)
                    lists.r_cl.append(c)
                lists.r_count += 1
                lists.tris += int(cl[c, 1])
                px = f32(f32(err_world[j] / distance[j]) * inv_pixel) if k >= 0 else f32(0.0)
                lists.err_max = max(lists.err_max, px)
                lists.err_sum = f32(lists.err_sum + px)
        lists.node_items += n_write
        lists.group_items += g_count
        bits = 0
        if n_write > cap:
            bits |= STREAMING_ERROR_BITS["traversal_overflow"]
        if g_count > cap:
            bits |= STREAMING_ERROR_BITS["group_overflow"]
        return bits

    def _draw_depth(self, raster, near, stats) -> None:
        """Occlusion (one pass): this frame's rendered clusters drawn (`_depth_image`) into the
        pyramid the next frame tests against."""
        z, undrawn, drawn = self._depth_image(raster, near, self.render_instance, self.render_cluster,
                                              stats["rendered_clusters"])  # fmt: skip
        self.hiz_levels = pyramid_levels(z)
        stats["occlusion_undrawn_clusters"] = undrawn
        stats["occlusion_drawn_triangles"] = drawn

    def _depth_image(self, raster, near, instances, clusters, rendered: int):
        """The reversed-Z depth image of rendered clusters (instance and global cluster ids, in
        render order; `rendered` of them were rendered, the rest past the render list), whole
        while their triangles fit `occlusion_triangles` (the first that does not fit ends the
        drawing), drawn one triangle at a time (`reference.raster`) at the camera `raster`.
        Returns (depth (H, W), clusters not drawn, triangles drawn)."""
        rows, (a_, b_) = np.asarray(raster[0], f32), (f32(raster[1][0]), f32(raster[1][1]))
        W, H = self.occlusion_viewport
        base = np.cumsum([0] + [x.num_clusters for x in self._scene_assets])
        corners, drawn, undrawn = [], 0, 0
        for k, (i, c) in enumerate(zip(instances, clusters)):
            g = int(np.searchsorted(base, c, side="right")) - 1
            asset, local = self._scene_assets[g], int(c - base[g])
            n = int(asset.cluster_triangle_count[local])
            if drawn + n > self.occlusion_triangles:
                undrawn = len(clusters) - k
                break
            first = int(asset.cluster_triangle_offset[local])
            p = np.asarray(asset.vertices, f32)[np.asarray(asset.triangles[first : first + n])]
            t = self.arrays.instance_transform[i]
            corners.append(np.stack([((t[r, 0] * p[..., 0] + t[r, 1] * p[..., 1]) + t[r, 2] * p[..., 2]) + t[r, 3]
                                     for r in range(3)], axis=-1))  # fmt: skip
            drawn += n
        undrawn += max(rendered - len(clusters), 0)
        world = np.concatenate(corners) if corners else np.zeros((0, 3, 3), f32)
        eye, right, up, forward, k = rows[0], rows[1], rows[2], rows[3], rows[4, 0]
        d = world - eye
        xc, yc, w = (((d[..., 0] * v[0] + d[..., 1] * v[1]) + d[..., 2] * v[2]) for v in (right, up, forward))
        safe = np.where(w > 0, w, f32(1.0))
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            xy = np.stack([f32(W / 2) + (k * xc) / safe, f32(H / 2) - (k * yc) / safe], axis=-1)
        _, inv_w = rasterize_reference(xy, w, np.ones(len(world), bool), near, W, H)
        z = np.where(inv_w > 0, np.maximum((a_ * inv_w) + b_, f32(0.0)), f32(0.0)).astype(f32)
        return z, undrawn, drawn

    def _prefetch(self, f, eye, threshold, near, planes) -> None:
        """load_order "prefetch": the node walk of `_traverse` at the view ahead, for its
        requests only: passing resident leaves get their age reset, missing ones not yet
        requested this frame are requested (marked) and appended, in traversal order, after
        the frame's own list (kept to its first max_loads), up to max_loads; the counter adds
        them all."""
        a = self.arrays
        cap = self.max_traversal_items
        nm, nl = a.node_metric, a.node_link
        requested = -(f + 2)
        drop = planes is not None and not self.ray_tracing
        inst_es = [f32(1.0)] * self.num_instances
        inst_out = [False] * self.num_instances
        if planes is not None:
            node_out = self._out_of_view(planes, nodes=True)
            for i in range(self.num_instances):
                root = int(a.geometry_root[a.instance_geometry[i]])
                inst_out[i] = bool(node_out(i, root, 1)[0])
                if inst_out[i] and self.ray_tracing:
                    inst_es[i] = self.culled_error_scale
        items, n_write = [], 0
        for i in range(self.num_instances):
            if drop and inst_out[i]:
                continue
            if n_write < cap:
                items.append((i, int(a.geometry_root[a.instance_geometry[i]])))
            n_write += 1
        loads = [int(g) for g in self.load_list[: self.max_loads]]
        extra, read = 0, 0
        while read < min(n_write, cap):
            i, n = items[read]
            read += 1
            first, count = int(nl[n, 0]), int(nl[n, 1])
            w, s = a.instance_transform[i], a.instance_scale[i]
            m = nm[first : first + count]
            passes = coarse_enough(m[:, :4], m[:, 4], eye, w, s, threshold, near, inst_es[i])
            if drop:
                passes = passes & ~node_out(i, first, count)
            for j in range(count):
                if not passes[j]:
                    continue
                child = first + j
                g = int(nl[child, 2])
                if g < 0:
                    if n_write < cap:
                        items.append((i, child))
                    n_write += 1
                elif self.address[g] >= 0:
                    self.resident_age[self.address[g]] = 0
                elif self.address[g] != requested:
                    self.address[g] = requested
                    if len(loads) < self.max_loads:
                        loads.append(g)
                    extra += 1
        self.load_list = np.array(loads, dtype=np.int32)
        self.load_count += extra

    def _transients(self, eye, threshold, near, planes, stats) -> None:
        """transients: pops (a cluster whose rendering changed in this frame and the one
        before, from the third frame on) and the distance to the ideal cut, the all-resident
        selection at the same view (`reference.traversal.traverse_vectorized`). Clusters are
        global ids, rendered by any instance."""
        shown = {int(c) for c in self.render_cluster}
        changed = shown ^ self._last_rendered
        stats["pops"] = len(changed & self._last_changed) if self._frames_seen >= 2 else 0
        self._last_rendered, self._last_changed = shown, changed
        self._frames_seen += 1
        inst, cl = traverse_vectorized(self.tables, eye, threshold, near, frustum=planes, ray_tracing=self.ray_tracing,
                                       culled_error_scale=self.culled_error_scale)  # fmt: skip
        ideal = {int(c) for c in cl[: self.max_render_clusters]}
        stats["ideal_rendered_clusters"] = int(cl.size)
        stats["cut_missing_clusters"] = len(ideal - shown)
        stats["cut_extra_clusters"] = len(shown - ideal)

    # ------------------------------------------------------------------ invariants
    def check(self) -> None:
        """Raise AssertionError naming the first broken invariant."""
        R, P = self.R, self.num_persistent

        def need(ok, message):
            if not ok:
                raise AssertionError(f"ReferenceStreamer invariant broken (frame {self.frame}): {message}")

        # Address <-> resident table.
        addr = self.address.astype(np.int64)
        need(bool(np.all(addr >= -(self.frame + 1))), "an address names a frame not yet run")
        res = np.flatnonzero(addr >= 0)
        ok = (addr[res] < R) & (self.resident_group[np.minimum(addr[res], R - 1)] == res)
        need(bool(np.all(ok)), f"address[g] >= 0 but resident_group[address[g]] != g for g = {res[~ok][:5]}")
        rid = np.flatnonzero(self.resident_group >= 0)
        ok = self.address[self.resident_group[rid]] == rid
        need(bool(np.all(ok)), f"resident_group[r] = g but address[g] != r for r = {rid[~ok][:5]}")
        # Active list <-> resident_active_pos.
        n = self.active_count
        need(0 <= n <= R - P, f"active_count {n} outside [0, R - P]")
        act = self._active[:n]
        need(bool(np.all((act >= 0) & (act < R))), "active list holds an id outside 0..R-1")
        need(
            bool(np.all(self.resident_active_pos[act] == np.arange(n))), "active[k] = r but resident_active_pos[r] != k"
        )
        g_of = self.resident_group
        is_active = (g_of >= 0) & ~self.group_persistent[np.maximum(g_of, 0)]
        pos = self.resident_active_pos
        need(bool(np.all(pos[~is_active] == -1)), "a persistent or free resident id has an active position")
        ok = (pos[is_active] >= 0) & (pos[is_active] < n)
        need(bool(np.all(ok)), "an active resident id has no position in the active list")
        need(bool(np.all(act[pos[is_active]] == np.flatnonzero(is_active))), "active list and positions disagree")
        need(
            int(np.count_nonzero(g_of >= 0)) == P + n,
            "resident groups != persistent + active",
        )
        need(bool(np.all((self.resident_age >= 0) & (self.resident_age <= AGE_MAX))), "age outside 0..65535")
        # Storage.
        active_units = int(self.group_units[self.in_table & ~self.group_persistent].sum())
        if self.task_model == "slots":  # made tasks, and applied ones until their frame completes
            pending = sum(t.free_units for t in self.task_queue)
            pending += sum(e[2].free_units for e in self.update_queue.fifo)
        else:
            pending = sum(u for _, u, _ in self.pending_frees)
        need(
            self.storage_units == active_units + pending,
            f"storage_units {self.storage_units} != in-table units {active_units} + pending frees {pending}",
        )
        # Persistent groups always resident (device and host), ids 0..P-1.
        for g in np.flatnonzero(self.group_persistent):
            r = int(self.address[g])
            need(0 <= r < P and self.in_table[g] and self.host_rid[g] == r, f"persistent group {g} not resident")
        # Counts within capacities.
        in_table_count = int(self.in_table.sum())
        need(self.groups_used == in_table_count, f"groups_used {self.groups_used} != in-table groups {in_table_count}")
        need(self.groups_used <= R, f"groups_used {self.groups_used} > R {R}")
        used_clusters = int(self.group_clusters[self.in_table].sum())
        need(self.clusters_used == used_clusters, f"clusters_used {self.clusters_used} != {used_clusters}")
        need(self.clusters_used <= self.CS, f"clusters_used {self.clusters_used} > CS {self.CS}")
        if self.task_model == "slots":
            uq, sq, rq = self.update_queue, self.storage_queue, self.request_queue
            need(uq.held() == len(self.task_queue) + len(uq.fifo), "update slots != made + applied updates")
            need(sq.held() == len(sq.fifo) and rq.held() == len(rq.fifo), "a slot is held by no task")
        else:
            need(len(self.task_queue) <= self.max_tasks, "task queue longer than max_tasks")
        need(self.load_list.size <= self.max_loads, "load list longer than max_loads")
        need(self.unload_list.size <= self.max_unloads, "unload list longer than max_unloads")
        need(self.render_cluster.size <= self.max_render_clusters, "render list too long")
        # Free ids.
        free = self.free_ids
        need(np.unique(free).size == free.size, "free_ids has duplicates")
        need(bool(np.all((free >= 0) & (free < R))), "free id outside 0..R-1")
        used = self.host_rid[self.in_table]
        need(np.unique(used).size == used.size, "two in-table groups share a resident id")
        need(np.intersect1d(free, used).size == 0, "free_ids overlaps used ids")
        need(free.size + used.size == R, f"free ids {free.size} + used ids {used.size} != R {R}")
        # The sample's storage blocks: each block is its free regions and live allocations.
        if self.storage is not None:
            st = self.storage
            if self.task_model == "slots":  # made tasks' and applied ones' until their frame completes
                held = [h for t in self.task_queue for h in t.free_handles]
                held += [h for e in self.update_queue.fifo for h in e[2].free_handles]
            else:
                held = [h for _, _, hs in self.pending_frees for h in hs]  # queued tasks' too (recorded when queued)
            need(sorted(self.storage_handles) == [int(g) for g in np.flatnonzero(self.in_table & ~self.group_persistent)],
                 "storage: the groups with an allocation are not the in-table active ones")  # fmt: skip
            held += list(self.storage_handles.values())
            spans = {slot: [] for slot in st.active}
            for slot, node, size in held:
                need(slot in spans and node.used and node.size == size, "storage: an allocation outside a live block")
                spans[slot].append((node.offset, node.offset + size, False))
            for slot in st.active:
                spans[slot] += [(o, o + n, True) for o, n in st.slots[slot].free_regions()]
                pos, prev_free = 0, False
                for o, e, free in sorted(spans[slot]):
                    need(o == pos, f"storage: block {slot} has a gap or an overlap at unit {pos}")
                    need(not (free and prev_free), f"storage: two free regions touch in block {slot}")
                    pos, prev_free = e, free
                need(pos == st.block_units, f"storage: block {slot} is not covered to its end")
            empty = [slot for slot in st.active if st.slots[slot].empty()]
            need(not empty or len(st.active) == 1, "storage: an empty block is live next to another")
            need(st.requested >= sum(h[2] for h in held), "storage: requested units below the live allocations")
        # The sample's cluster ids: in-table groups hold disjoint ranges, the rest is free.
        if self.cluster_pool is not None:
            need(sorted(self.group_first_cluster) == [int(g) for g in np.flatnonzero(self.in_table)],
                 "cluster ids: the groups with a range are not the in-table ones")  # fmt: skip
            used = sorted((c, c + int(self.group_clusters[g])) for g, c in self.group_first_cluster.items())
            spans = sorted(used + [(a, b) for a, b in self.cluster_pool.ranges])
            pos = 0
            for a, b in spans:
                need(a >= pos, "cluster ids: two ranges overlap")
                pos = b
            need(self.cluster_pool.free_count() + sum(b - a for a, b in used) == self.CS, "cluster ids: ids lost")
        # CLAS memory (ray tracing).
        if self.clas is not None:
            self.clas.check(self.resident_group, need)
