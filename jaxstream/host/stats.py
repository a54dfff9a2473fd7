"""A frame's statistics, typed: one field per statistic, a sub-record per optional effect.

`step` (host/step.py) returns a `FrameStats` of device scalars (batched over frames in a
replay, over settings in a sweep). Its fields keep the raw units the frame computes in:
`_units` are 16-byte units, `_px` pixels, `_ticks` the host clock's ticks. `to_raw` gives
the flat dict of those fields (a sub-record's fields beside the frame's own; an effect that is
off adds none), and `finish_stats` turns that into the public per-frame dict users read:
bytes instead of units, the mean delivered error, the failure total, the uses of budgets and
the sample's warnings, computed on the host from the exact integers.

A budget and a statistic never share a name: the budget `geometry_bytes` (StreamingConfig)
is the most the active groups may take; the statistic `geometry_used_bytes` is what they take.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from ..runtime.streaming import UNIT_BYTES
from ..runtime.types import pytree_dataclass

__all__ = [
    "HostStats",
    "HostClasStats",
    "StorageStats",
    "RangesStats",
    "ClasFrameStats",
    "TransientStats",
    "OcclusionStats",
    "FrameStats",
    "FAIL_CAUSES",
    "WARNINGS",
    "finish_stats",
    "packer",
]

FAIL_CAUSES = ("transfer", "storage", "groups", "clusters", "clas")  # "clas": ray tracing only

# The sample's three streaming warnings (the message its viewport shows), each a 0/1 stat per
# frame: resident groups at 100% of the table, CLAS groups left at most 1% (ray tracing only),
# geometry memory at 99% or more of its budget. Percentages are truncated to whole numbers
# first, as the sample does.
WARNINGS = {
    "warn_resident_groups": "No resident groups left",
    "warn_clas_groups_left": "Few CLAS groups left",
    "warn_geometry_memory": "Little geometry memory left",
}


@pytree_dataclass
class HostClasStats:
    """The host's CLAS statistics (ray tracing)."""

    load_fail_clas: jax.Array  # loads refused because the CLAS buffer could not take them
    could_not_allocate_clas: jax.Array  # the sample's counter of that check
    clas_grow_events: jax.Array  # steps the CLAS buffer grew


@pytree_dataclass
class StorageStats:
    """The sample's storage blocks (storage_model "blocks")."""

    geometry_requested_units: jax.Array  # the sample's allocated size (refused requests raise it too)
    geometry_leaked_units: jax.Array  # requested - used: what refusals left counted
    geometry_reserved_units: jax.Array  # live blocks x block size
    storage_refused_ideal_fits: jax.Array  # loads the blocks refused that the exact sum would take


@pytree_dataclass
class RangesStats:
    """The sample's cluster id ranges (cluster_ids "ranges")."""

    clusters_refused_ideal_fits: jax.Array  # loads the ranges refused that the count would take


@pytree_dataclass
class HostStats:
    """What the host's decisions did in a frame (`plan.host_begin`)."""

    loads_served: jax.Array
    unloads_served: jax.Array
    load_fail_transfer: jax.Array
    load_fail_storage: jax.Array
    load_fail_groups: jax.Array
    load_fail_clusters: jax.Array
    could_not_transfer: jax.Array  # the sample's failure counters (every check that failed)
    could_not_store: jax.Array
    could_not_allocate_group: jax.Array
    uncompleted_load_count: jax.Array
    requests_dropped: jax.Array  # a completed request the host had no task slot for
    requests_skipped: jax.Array  # completed requests older than the latest ("slots")
    host_waits: jax.Array  # times the host waited for a task slot
    host_wait_ticks: jax.Array  # ... for how long, in ticks of the host's clock
    clock_ticks_per_frame: jax.Array
    request_error_bits: jax.Array
    transfer_units: jax.Array  # uploaded by the task made this frame
    geometry_used_units: jax.Array  # storage of the active groups, loads on their way included
    geometry_budget_units: jax.Array  # the budget as the sample's panel counts it (whole blocks)
    host_resident_groups: jax.Array  # resident ids the host has given out
    resident_groups_budget: jax.Array
    pending_loads: jax.Array  # loads of tasks made and not yet applied
    pixel_error: jax.Array  # float32: the pixel error this frame traverses with
    loads_waiting_parents: jax.Array | None = None  # load_order "coarse_to_fine"
    refused_ideal_fits: jax.Array | None = None  # blocks or ranges: loads the exact accounting would serve
    clas: HostClasStats | None = None
    storage: StorageStats | None = None
    ranges: RangesStats | None = None

    def to_raw(self) -> dict:
        """The flat dict of every host statistic present, in raw units."""
        return _flat(self)


@pytree_dataclass
class ClasFrameStats:
    """The CLAS memory after a frame (ray tracing; `_units` are 16 bytes)."""

    clas_used_units: jax.Array
    clas_allocated_units: jax.Array
    clas_wasted_units: jax.Array
    clas_free_units: jax.Array
    clas_reserved_units: jax.Array
    clas_moved_units: jax.Array
    clas_built_units: jax.Array
    clas_max_sized_left: jax.Array  # maximum-size CLAS that still fit (allocator: pieces)
    clas_max_sized_reserved: jax.Array  # ... that an empty buffer of this size would hold
    clas_budget_units: jax.Array
    clas_alloc_failures: jax.Array
    clas_persistent_units: jax.Array


@pytree_dataclass
class TransientStats:
    """The frame against the ideal cut (`StreamingConfig.transients`)."""

    pops: jax.Array
    ideal_rendered_clusters: jax.Array
    cut_missing_clusters: jax.Array
    cut_extra_clusters: jax.Array


@pytree_dataclass
class OcclusionStats:
    """The frame's depth image (`StreamingConfig(occlusion=True)`)."""

    occlusion_undrawn_clusters: jax.Array  # rendered clusters past the triangle capacity: not in the depth
    occlusion_drawn_triangles: jax.Array  # triangles drawn into the depth image
    occlusion_second_pass_clusters: jax.Array | None = None  # two_pass: clusters the second pass rendered


@pytree_dataclass
class FrameStats:
    """One frame: the host's record and the device's figures (`_px` float32, else int32)."""

    host: HostStats
    frame: jax.Array
    loads_requested: jax.Array
    unloads_requested: jax.Array
    error_bits: jax.Array
    load_list_overflow: jax.Array
    request_candidates_overflow: jax.Array
    unload_list_overflow: jax.Array
    resident_groups: jax.Array
    active_groups: jax.Array
    resident_clusters: jax.Array
    resident_triangles: jax.Array
    rendered_clusters: jax.Array
    rendered_triangles: jax.Array
    forced_clusters: jax.Array
    traversal_items: jax.Array
    traversed_groups: jax.Array
    delivered_error_max_px: jax.Array
    delivered_error_sum_px: jax.Array
    orphan_loads: jax.Array | None = None  # load_order "coarse_to_fine": loads applied without their parents
    clas: ClasFrameStats | None = None
    transients: TransientStats | None = None
    occlusion: OcclusionStats | None = None
    invariant_bits: jax.Array | None = None  # replay/sweep with check=True

    def to_raw(self) -> dict:
        """The flat dict of every statistic present, in raw units (sub-records flattened)."""
        return _flat(self)


def _flat(record) -> dict:
    out = {}
    for f in dataclasses.fields(record):
        v = getattr(record, f.name)
        if v is None:
            continue
        if dataclasses.is_dataclass(v):
            out.update(_flat(v))
        else:
            out[f.name] = v
    return out


def packer(stats_shape: FrameStats):
    """(pack, unpack) of a FrameStats of scalars into one int32 and one float32 vector and
    back to the raw dict, so that stepping reads a frame back in two transfers. The layout
    comes from the abstract value of the frame's statistics (`jax.eval_shape`), made once on
    the host: nothing is recorded while tracing."""
    raw = stats_shape.to_raw()
    keys = sorted(raw)
    ikeys = tuple(k for k in keys if np.issubdtype(raw[k].dtype, np.integer))
    fkeys = tuple(k for k in keys if k not in ikeys)

    def pack(stats: FrameStats):
        import jax.numpy as jnp

        r = stats.to_raw()
        ints = jnp.stack([r[k].astype(jnp.int32) for k in ikeys])
        floats = jnp.stack([r[k].astype(jnp.float32) for k in fkeys])
        return ints, floats

    def unpack(ints, floats) -> dict:
        out = dict(zip(ikeys, ints))
        out.update(zip(fkeys, floats))
        return out

    return pack, unpack


def finish_stats(raw: dict) -> dict:
    """Raw statistics (scalars, or per-frame arrays) -> the public stats: bytes as int64, the
    mean delivered error, failure total, the uses of budgets as fractions and the sample's
    warnings (`WARNINGS`), all on the host from the exact integers."""
    out = {}
    for k, v in raw.items():
        v = np.asarray(v)
        if k.endswith("_units"):
            out[k[: -len("_units")] + "_bytes"] = v.astype(np.int64) * UNIT_BYTES
        elif k in ("host_wait_ticks", "clock_ticks_per_frame"):
            continue
        elif k == "delivered_error_sum_px":
            n = np.asarray(raw["rendered_clusters"]).astype(np.float32)
            v32 = np.asarray(v, np.float32)
            out["delivered_error_mean_px"] = np.where(n > 0, v32 / np.maximum(n, np.float32(1)), np.float32(0))
        else:
            out[k] = v
    if "host_wait_ticks" in raw:  # the clock's ticks (bandwidth units, or frames) as frames
        ticks = np.asarray(raw["host_wait_ticks"]).astype(np.float64)
        out["host_wait_frames"] = ticks / np.asarray(raw["clock_ticks_per_frame"]).astype(np.float64)
    out["load_failures"] = sum(out[f"load_fail_{c}"] for c in FAIL_CAUSES if f"load_fail_{c}" in out)
    # A budget of 0 counts as 1 (no division by zero), as the sample's percentages do. With the
    # sample's storage blocks, its panel shows the requested bytes (refusals included).
    geo = np.maximum(out["geometry_budget_bytes"], 1)
    used = out.get("geometry_requested_bytes", out["geometry_used_bytes"])
    out["geometry_use"] = used / geo
    out["warn_geometry_memory"] = (100 * used >= 99 * geo).astype(np.int32)
    groups = np.maximum(out["resident_groups_budget"].astype(np.int64), 1)
    out["warn_resident_groups"] = (out["host_resident_groups"] >= groups).astype(np.int32)
    if "clas_budget_bytes" in out:
        out["clas_use"] = out["clas_allocated_bytes"] / np.maximum(out["clas_budget_bytes"], 1)
        pieces = np.maximum(out["clas_max_sized_reserved"].astype(np.int64), 1)
        left = out["clas_max_sized_left"].astype(np.int64)
        out["clas_groups_left_fraction"] = left / pieces
        out["warn_clas_groups_left"] = (100 * left < 2 * pieces).astype(np.int32)
    return out
