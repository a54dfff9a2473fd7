"""The sample's CLAS memory rules, each written from the sample's code (vk_lod_clusters), on
tiny hand-made states: the allocator's growth ahead of need (`tryGrowClas`), compaction's
packing order and moved bytes (`stream_compaction_old_clas`), and the adaptive error's inputs
and timing (`updateLodPixelError`, `getLoadFactor`). Each rule is checked on the JAX host
step or pass and, where it has one, on the NumPy oracle, against numbers worked out by hand."""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxstream.host.plan import host_begin, init_host
from jaxstream.reference.clas import ClasDevice, ClasHost, ClasSettings, ClasStatus
from jaxstream.reference.streaming import Request as RefRequest
from jaxstream.reference.streaming import Task
from jaxstream.runtime import RuntimeConfig
from jaxstream.runtime.clas import (
    ClasState,
    ClasStatic,
    ClasTables,
    compaction_pack,
    compaction_pack_active,
    compaction_unload_groups,
)
from jaxstream.runtime.streaming import SceneTables, StreamingBudgets, StreamingStatic

G = 16  # groups of one cluster, one 16-byte unit and 32 CLAS blocks each; none persistent
SECTOR = 256  # blocks (units of one block), 2 maximum-size pieces of 96 units each
L = 2


def clas_static(scheme="allocator", growth="ahead", load="pieces", initial=4, top=8):
    return ClasStatic(
        scheme=scheme, unit_blocks=1, sector_units=SECTOR, max_allocation=96, max_blocks=top * SECTOR,
        grow_blocks=SECTOR, initial_blocks=initial * SECTOR, worst_blocks=12, growth=growth, load=load,
    )  # fmt: skip


def streaming_static(cs, max_loads=2, adaptive=False, timing="before_host"):
    return StreamingStatic(
        max_groups=32, max_clusters=1024, max_loads=max_loads, max_unloads=4, latency_frames=L, async_transfer=False,
        adaptive_error=adaptive, max_tasks=3, runtime=RuntimeConfig().resolved(), clas=cs, adaptive_timing=timing,
        task_model="queue", request_order="bfs", max_request_candidates=0,  # states below are the queue's
        culling="off", storage_model="sum", cluster_ids="count", storage_nodes=0, load_order="traversal",
        prefetch_frames=0, unload_order="age", transients=False, occlusion=None,
    )  # fmt: skip


def tables():
    one = jnp.ones(G, jnp.int32)
    return SceneTables(
        group_units=one, group_clusters=one, group_triangles=one, group_level=jnp.zeros(G, jnp.int32),
        group_persistent=jnp.zeros(G, bool),
        clas=ClasTables(blocks=32 * one, units=32 * one, worst_blocks=12 * one),
    )  # fmt: skip


def budgets(max_loads=2):
    return StreamingBudgets.make(loads_per_frame=max_loads, unloads_per_frame=4, geometry_bytes=100 * 16)


def with_request(host, f, left, loads=(), alloc=0, reserved=0):
    """The request of frame f - L (read by the host at frame f) with `left` maximum-size
    pieces, `alloc` allocated and `reserved` blocks in its CLAS status and `loads` on its
    load list."""
    lst = np.zeros(host.requests.load_list.shape[1], np.int32)
    lst[: len(loads)] = loads
    req = dict(load_list=lst, load_count=len(loads), frame=f - L)
    slot = f % L
    reqs = host.requests
    reqs = dataclasses.replace(
        reqs,
        load_list=reqs.load_list.at[slot].set(jnp.asarray(req["load_list"])),
        load_count=reqs.load_count.at[slot].set(req["load_count"]),
        frame=reqs.frame.at[slot].set(req["frame"]),
        clas=dataclasses.replace(
            reqs.clas,
            max_sized_left=reqs.clas.max_sized_left.at[slot].set(left),
            alloc_blocks=reqs.clas.alloc_blocks.at[slot].set(alloc),
            reserved_blocks=reqs.clas.reserved_blocks.at[slot].set(reserved),
        ),
    )
    return dataclasses.replace(host, requests=reqs)


def with_pending_task(host, loads):
    """A queued update task of `loads` loads that applies only far in the future (the loads
    of tasks no request has seen yet)."""
    return dataclasses.replace(
        host,
        q_load_count=host.q_load_count.at[0].set(loads),
        q_apply_frame=host.q_apply_frame.at[0].set(1000),
        q_size=jnp.int32(1),
        last_apply=jnp.int32(1000),
    )


@partial(jax.jit, static_argnames=("static",))
def _host_jit(host, tables, budgets, frame, configured, zero, static):
    return host_begin(host, tables, budgets, frame, configured, static, zero)


def _host(host, tables, budgets, frame, configured, static):
    """The host step, jitted, with the run-time zero that keeps float products unfused; its
    statistics as the flat dict of raw values."""
    host, task, stats = _host_jit(host, tables, budgets, frame, configured, jnp.int32(0), static=static)
    return host, task, stats.to_raw()


# Frame by frame (read at frame f, the request of f - 2): its pieces left, its loads; what the
# sample's host does: with 2 loads of a queued task unseen, headroom 3 x 2 = 6 pieces, 2 pieces
# per sector, 4 of 8 sectors reserved at the start. (frame, left, loads) -> (sectors, delta, grew).
GROWTH_TRACE = [
    # 7 + 0 - 2 = 5 < 6: one step, though the request has no loads; +2 pieces
    ((2, 7, ()), (5, 2, 1)),
    # made in frame 0 < 2 (the last step): the delta stays; 7 + 2 - 2 = 7 >= 6: none
    ((3, 7, ()), (5, 2, 0)),
    # made in frame 2 >= 2: the delta is reset; 5 - 2 = 3 < 6: one step (one only)
    ((4, 5, ()), (6, 2, 1)),
    # made in frame 3 < 4: 3 + 2 - 2 = 3: one more step, the delta now 4
    ((5, 3, ()), (7, 4, 1)),
    # made in frame 4, before the last step (frame 5): the delta stays 4, although this request
    # already saw the frame-4 step's pieces (the sample's stale delta): 7 + 4 - 2 = 9; its one
    # load is served (9 pieces)
    ((6, 7, (3,)), (7, 4, 0)),
    # made in frame 5 >= 5: reset; 1 - min(1, 3 unseen loads) = 0: the last step, to the maximum
    ((7, 1, ()), (8, 2, 1)),
    # 0 + 2 - 3 < 6 but at the maximum: no step; its load finds no piece (0 + 2 - 3 < 1)
    ((8, 0, (4,)), (8, 2, 0)),
]


def test_allocator_grows_ahead_of_need_as_the_sample():
    cs = clas_static()
    static = streaming_static(cs)
    t, b = tables(), budgets()
    host = with_pending_task(init_host(t, static), 2)
    served = []
    for (f, left, loads), (sectors, delta, grew) in GROWTH_TRACE:
        host = with_request(host, f, left, loads)
        host, task, stats = _host(host, t, b, jnp.int32(f), jnp.float32(1.0), static=static)
        assert int(host.clas.reserved_blocks) == sectors * SECTOR, f
        assert int(host.clas.grow_delta) == delta, f
        assert int(stats["clas_grow_events"]) == grew, f
        # the device runs this very frame with the grown buffer, an update applied or not
        assert int(task.clas_reserved_blocks) == sectors * SECTOR and int(task.load_count) == 0, f
        served.append((int(stats["loads_served"]), int(stats["load_fail_clas"])))
    assert served[4] == (1, 0) and served[6] == (0, 1)
    assert int(host.clas.grow_frame) == 7

    # the oracle's host, the same requests
    s = ClasSettings(
        scheme="allocator", unit_blocks=1, sector_units=SECTOR, max_allocation=96, max_blocks=8 * SECTOR,
        grow_blocks=SECTOR, initial_blocks=4 * SECTOR, worst_cluster_blocks=12, group_blocks=(32,) * G,
        group_units=(32,) * G, group_worst=(12,) * G,
    )  # fmt: skip
    h = ClasHost(s)
    queue = [Task(made=0, apply=1000, loads=[(0, 0), (1, 1)])]
    for (f, left, loads), (sectors, delta, grew) in GROWTH_TRACE:
        h.grew = 0
        req = RefRequest(f - L, list(loads), [], len(loads), 0, 0, ClasStatus(0, 0, 0, left, 0))
        h.grow_ahead(req, queue, f, max_loads=2)
        assert (h.reserved_blocks, h.delta, h.grew) == (sectors * SECTOR, delta, grew), f
        h.begin_loads(req, queue)
        if loads:  # the guarantee reads the same pieces
            assert h.admit(loads[0], 0, 0) == (f == 6), f
            if f == 6:
                queue.append(Task(made=f, apply=1001, loads=[(loads[0], 9)]))


def test_on_demand_growth_waits_for_a_load_that_does_not_fit():
    """The named option "on_demand": no step for a request without loads; a step inside the
    loads when one would otherwise fail, applied by the device with the task that needs it."""
    cs = clas_static(growth="on_demand")
    static = streaming_static(cs)
    t, b = tables(), budgets()
    host = with_pending_task(init_host(t, static), 2)
    host = with_request(host, 2, 7)
    host, task, stats = _host(host, t, b, jnp.int32(2), jnp.float32(1.0), static=static)
    assert int(host.clas.reserved_blocks) == 4 * SECTOR and int(stats["clas_grow_events"]) == 0
    host = with_request(host, 3, 2, loads=(5,), reserved=4 * SECTOR)  # 2 - 2 = 0 pieces: grows once, then fits
    host, task, stats = _host(host, t, b, jnp.int32(3), jnp.float32(1.0), static=static)
    assert int(host.clas.reserved_blocks) == 5 * SECTOR and int(stats["clas_grow_events"]) == 1
    assert int(stats["loads_served"]) == 1 and int(task.clas_reserved_blocks) == 0  # its task is not applied yet


def test_growth_modes_trace_only_their_own_rule():
    """Ahead growth has its headroom constant (3 x max_loads = 111) in the host step's
    program, on-demand growth does not, nor compaction, which never grows ahead (the lowered
    program: what is not traced is not there to compile)."""

    def text(cs):
        static = streaming_static(cs, max_loads=37)
        args = (init_host(tables(), static), tables(), budgets(37), jnp.int32(0), jnp.float32(1), jnp.int32(0))
        return _host_jit.lower(*args, static=static).as_text()

    assert "dense<111>" in text(clas_static())
    assert "dense<111>" not in text(clas_static(growth="on_demand"))
    assert "dense<111>" not in text(clas_static(scheme="compaction"))


# ----------------------------------------------------------------------------- compaction's order

# Persistent group 0 (6 blocks) keeps its CLAS apart (the sample's low-detail buffer); A, B,
# C, D (groups 1-4: 3, 5, 2, 4 blocks) loaded in this order at 0, 3, 8, 10, active list
# [A, B, C, D].
SIZES = (6, 3, 5, 2, 4)
LOADED = [-1, 0, 3, 8, 10]
# unloaded group -> the active list after the swap-remove, and per order: new offsets of
# groups 0..4 (-1: none in the buffer) and blocks counted as moved
PACKS = {
    2: ([1, 4, 3], {"thread": ([-1, 0, -1, 7, 3], 4 + 2), "address": ([-1, 0, -1, 3, 5], 2 + 4),
                    "race": ([-1, 0, -1, 7, 3], 3 + 4 + 2)}),
    1: ([4, 2, 3], {"thread": ([-1, -1, 4, 9, 0], 4 + 5 + 2), "address": ([-1, -1, 0, 5, 7], 5 + 2 + 4),
                    "race": ([-1, -1, 4, 9, 0], 4 + 5 + 2)}),
}  # fmt: skip


@pytest.mark.parametrize("gone", sorted(PACKS))
@pytest.mark.parametrize("order", ["race", "thread", "address"])
def test_compaction_packs_in_the_configured_order(order, gone):
    """The sample's threads, one per old active group in active-list order, take new
    addresses from an atomic counter: "race" counts every surviving active CLAS as moved,
    "thread" only those whose offset changed in active-list order, "address" packs by address.
    Persistent CLAS are not in the buffer: never packed, moved or counted."""
    active, want = PACKS[gone]
    offsets, moved = want[order]
    left = sum(SIZES[1:]) - SIZES[gone]
    # the oracle
    s = ClasSettings(
        scheme="compaction", unit_blocks=1, sector_units=SECTOR, max_allocation=96, max_blocks=4 * SECTOR,
        grow_blocks=SECTOR, initial_blocks=4 * SECTOR, worst_cluster_blocks=12, group_blocks=SIZES,
        group_units=tuple(max(32, b) for b in SIZES), group_worst=(96,) * 5, compaction_order=order,
    )  # fmt: skip
    dev = ClasDevice(s, [0], 8)
    task = Task(made=0, apply=0, loads=[(g, g) for g in (1, 2, 3, 4)])
    dev.before_traversal(task, active=[1, 2, 3, 4])
    dev.after_traversal(task)
    assert dev.offset[:5].tolist() == LOADED and dev.moved == 0  # loads alone move nothing
    dev.before_traversal(Task(made=1, apply=1, unloads=[(gone, gone)]), active=active)
    assert dev.offset[:5].tolist() == offsets and dev.moved == moved and dev.alloc_blocks == left
    # the JAX pass
    R = 8
    off = np.full(R, -1, np.int32)
    off[:5] = LOADED
    alloc = np.zeros(R, np.int32)
    alloc[1:5] = SIZES[1:]
    j = jnp.asarray
    state = ClasState(offset=j(off), alloc=j(alloc), reserved_blocks=j(np.int32(4 * SECTOR)),
                      used_blocks=j(np.int32(sum(SIZES[1:]))), alloc_blocks=j(np.int32(sum(SIZES[1:]))))  # fmt: skip
    state = compaction_unload_groups(state, j(np.array([gone], np.int32)), j(np.int32(1)), j(np.array([SIZES[gone]])))
    lst = np.zeros(R, np.int32)
    lst[:3] = active
    pos = np.full(R, -1, np.int32)
    pos[active] = np.arange(3)
    if order == "address":
        state, got = compaction_pack(state)
    else:
        state, got = compaction_pack_active(state, j(lst), j(np.int32(3)), j(pos), order == "race")
    assert np.asarray(state.offset)[:5].tolist() == offsets and int(got) == moved
    assert int(state.alloc_blocks) == left


# ----------------------------------------------------------------------------- adaptive error


def adaptive_host(static, ema, pixel_error, storage, freed_now):
    """A host whose storage is `storage` units (of a 100-unit budget), of which `freed_now`
    complete their free at frame 2 (step a of that frame's host step)."""
    host = init_host(tables(), static)
    return dataclasses.replace(
        host,
        ema=jnp.float32(ema),
        pixel_error=jnp.float32(pixel_error),
        storage_units=jnp.int32(storage),
        free_frame=host.free_frame.at[0].set(2),
        free_units=host.free_units.at[0].set(freed_now),
    )


@pytest.mark.parametrize("timing", ["before_host", "after_host"])
def test_adaptive_error_reads_the_load_before_the_host_step(timing):
    """The sample computes the frame's pixel error before its host step, from the load the
    previous frames left (here the full budget, although this frame's step frees it all), and
    applies the configured error first: raised from 1.0 to 2.0 while the adaptive value is
    1.5 under overload, the frame uses 2.0 x 1.02. The named option "after_host" reads the
    load after the frees (0) and applies the factor to the previous value."""
    static = streaming_static(clas_static(load="allocated"), adaptive=True, timing=timing)
    host = adaptive_host(static, ema=0.86, pixel_error=1.5, storage=100, freed_now=100)
    host, _, stats = _host(host, tables(), budgets(), jnp.int32(2), jnp.float32(2.0), static=static)
    f32 = np.float32
    load = f32(1.0) if timing == "before_host" else f32(0.0)  # the CLAS part is 0 (nothing allocated)
    ema = f32(f32(f32(0.95) * f32(0.86)) + f32(f32(0.05) * load))
    assert float(host.ema) == ema
    if timing == "before_host":
        assert ema > f32(0.85) and float(stats["pixel_error"]) == f32(f32(2.0) * f32(1.02))
    else:
        assert ema <= f32(0.85) and float(stats["pixel_error"]) == f32(2.0)


@pytest.mark.parametrize("load", ["pieces", "allocated"])
def test_allocator_load_factor_counts_consumed_pieces(load):
    """With the allocator the sample's CLAS load is (reserved pieces - pieces left) / the
    maximum's pieces: 4 of 8 sectors reserved (8 of 16 pieces), 2 left in the latest request,
    so 6 / 16, though only 100 blocks are allocated ("allocated": 100 / 2048)."""
    static = streaming_static(clas_static(load=load), adaptive=True)
    host = adaptive_host(static, ema=0.0, pixel_error=1.0, storage=0, freed_now=0)
    host = dataclasses.replace(
        host, clas=dataclasses.replace(host.clas, seen_max_sized_left=jnp.int32(2), seen_alloc=jnp.int32(100))
    )
    host, _, _ = _host(host, tables(), budgets(), jnp.int32(2), jnp.float32(1.0), static=static)
    f32 = np.float32
    factor = f32(f32(6) / f32(16)) if load == "pieces" else f32(f32(100) / f32(8 * SECTOR))
    assert float(host.ema) == f32(f32(0.05) * factor)
    # the values the host keeps for the next frame's factor: the request it read in this frame
    host = with_request(host, 3, 5, alloc=40)
    host, _, _ = _host(host, tables(), budgets(), jnp.int32(3), jnp.float32(1.0), static=static)
    assert (int(host.clas.seen_max_sized_left), int(host.clas.seen_alloc)) == (5, 40)

