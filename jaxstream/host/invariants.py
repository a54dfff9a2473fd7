"""The streaming invariants: every field of the device and host state, checked two ways.

`check_invariants` (NumPy, on host copies) checks everything and raises `StreamingError`
naming each broken invariant (`INVARIANTS`: name -> what it says). `invariant_bits` (JAX,
pure) checks the part that whole-list gathers and scatters can check, as a bit per invariant
(`INVARIANT_BITS`); `replay(..., check=True)` and `sweep(..., check=True)` compute it inside
the scan, every frame. The names are the same on both sides.

`COVERAGE` maps every leaf of a streamer's carry (`host.step.State`, as
`jax.tree_util.tree_flatten_with_path` names it, under any configuration) to the invariant
that checks it; tests/test_stability.py walks the carry of configurations that switch every
optional part on, fails on a leaf it does not list, and corrupts each listed leaf to see its
invariant named. `coverage_of(path)` reads it.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..runtime.clas import MIN_ALLOCATION, SUMMARY_BLOCK
from ..runtime.streaming import AGE_MAX, TASK_SLOTS, UNIT_BYTES
from ..runtime.types import ERROR_BITS
from .storage import check_ranges, check_storage

__all__ = [
    "INVARIANTS",
    "INVARIANT_BITS",
    "COVERAGE",
    "coverage_of",
    "FRAME_LIMIT",
    "StreamingError",
    "check_invariants",
    "check_clas",
    "check_gap_summary",
    "invariant_bits",
    "describe_invariant_bits",
]


class StreamingError(RuntimeError):
    """The device reported an error bit, or an invariant is broken."""


# The frame counter is int32 and a request is marked in the address table as -(frame + 2):
# frames run while frame + latency_frames + 2 stays at or below this (the host's apply and
# free frames are frame + latency ahead).
FRAME_LIMIT = (1 << 31) - 1

# name -> what holds. The first group is device state, the second host state, the last the
# frame's statistics against its budgets. (f: the frame counter, the next frame to run; L:
# latency_frames; a tick: one frame, or with "slots" and async_transfer one 16-byte unit of
# transfer bandwidth.)
INVARIANTS = {
    "frame": "the frame counter (the next frame to run) lies in [0, FRAME_LIMIT - latency_frames - 1]; the newest "
             "request of the ring was made in frame f - 1 (none before the first frame)",
    "address_range": "every address is a resident id, -1, or -(f + 2) for a frame f already run",
    "address_table": "a group's address >= 0 names a resident id that holds that group",
    "resident_table": "a resident id's group is a valid group whose address points back to it",
    "resident_ids_unique": "no group is held by two resident ids",
    "active_list": "active_count in [0, R - P]; active[:n] distinct ids with resident_active_pos = their place; "
                   "other ids at -1; the entries past n are ids in [0, R)",
    "persistent_resident": "every persistent group is resident, never in the active list",
    "resident_count": "resident groups = persistent groups + active_count",
    "age_range": "every age lies in [0, 65535]",
    "level": "a resident id's level is its group's LoD level, free ids' levels lie in the scene's levels",
    "request_scratch": "the request scratch holds item indices of a traversal step: every entry in "
                       "[0, widest node chunk x most children]",
    "workspace": "the traversal's lists, left-over entries included, hold valid instance, node, group and "
                 "cluster ids",
    "transients": "transients: rendered is the last frame's render list as a mask; frames in [0, 2] and at most f; "
                  "before the first frame nothing is rendered or changed, before the second changed = rendered",
    "clas": "the CLAS buffer's invariants (docs/design.md); the allocator's max_sized_left in [0, the "
            "maximum-size pieces a scan of its bitmap finds]",
    "host_ids": "in-table groups have distinct resident ids in [0, R); persistent ones 0..P-1; others' in [-1, R)",
    "free_list": "the free ids are exactly the ids no in-table group holds",
    "groups_used": "groups_used = in-table groups = ids not free, at most max_groups",
    "clusters_used": "clusters_used = clusters of the in-table groups, at most max_clusters",
    "storage_used": "storage_units = units of in-table active groups + storage still to be freed; \"queue\": "
                    "row k of the frees frees at a frame in [f, f + L - 1] congruent to k + L mod L + 1, "
                    "or is -1 and holds 0",
    "task_queue": "q_head in [0, Q), q_size in [0, Q]; every FIFO row (queued or left over): counts within the "
                  "list capacities, valid group and resident ids, its unload units the sum of its unloads'",
    "task_slots": "\"slots\": applied + queued tasks fit the slots; a free slot holds no storage and no time; an "
                  "applied one completes in (0, L ticks] and was applied in [f - L, f - 1]; every applied_at in "
                  "[0, f]; storage held at most the scene's active units; transfer ends in [0, link_end], "
                  "link_end the last queued task's (0 with none); request dues in [0, L ticks]; last_read in "
                  "[-1, f - 2]",
    "apply_frames": "\"queue\": the queued tasks' apply frames rise strictly, the last is last_apply; every row's "
                    "in [0, max(last_apply, 0)]; with none queued last_apply in [-1, f - 1]",
    "requests": "request ring (of K rows): row k holds the request of the last frame before f congruent to k mod K "
                "or is empty (-1, zeros); counts in [0, G] and [0, R]; every list entry a valid group id; error "
                "bits only ERROR_BITS; ray tracing: used <= allocated <= reserved <= the maximum, max_sized_left "
                "within the reserved pieces, the failure bit set exactly when a placement failed",
    "device_host": "the device's resident table, with the queued tasks applied, is the host's table",
    "active_copy": "the host's copy of the active list (count, every entry, places) is the device's",
    "adaptive": "the load-factor EMA is finite and >= 0 (0 when off), the pixel error finite and >= 0 and the "
                "one the last frame reported",
    "host_clas": "host CLAS: initial <= the device's buffer <= the host's <= the maximum (equal with \"ahead\"); "
                 "each FIFO row's worst blocks those of its loads, its size at most the host's; applied-task "
                 "row k empty or of a frame congruent to k in [f - L - 1, f - 1] with loads <= worst blocks "
                 "<= loads x the largest; the seen figures and the growth delta within the buffer's pieces, "
                 "the growth frame in [0, f]",
    "storage_blocks": "storage blocks: free regions and allocations tile the live blocks",
    "cluster_ranges": "cluster ids: in-table ranges and free runs tile the id space",
    "budgets": "the frame served, transferred and stored within its budgets",
    "coarse_to_fine": "load_order coarse_to_fine: every group an applied task loads has all its DAG parents resident",
    "hiz": "occlusion: the pyramid holds every texel of its layout, finite depths >= 0, all 0 (the far plane) before "
           "the first frame, and each level above the first the edge-clamped 2x2 min of the level below",
}  # fmt: skip

# The invariants `invariant_bits` checks on the device, one bit each.
INVARIANT_BITS = {
    name: 1 << k
    for k, name in enumerate((
        "frame", "address_range", "address_table", "resident_table", "resident_ids_unique", "active_list",
        "persistent_resident", "resident_count", "age_range", "level", "host_ids", "free_list", "groups_used",
        "clusters_used", "task_queue", "adaptive", "budgets", "active_copy", "coarse_to_fine", "request_scratch",
        "workspace", "transients", "requests", "task_slots", "apply_frames", "host_clas",
    ))
}  # fmt: skip

# Every leaf of the carry -> the invariant that checks it (module docstring).
_STORAGE_LEAVES = ("mem", "pool", "pool_top", "b_top", "b_used", "clock", "block_units", "requested", "a_node",
                   "q_node", "f_node")  # fmt: skip
_CLAS_LEAVES = ("offset", "alloc", "reserved_blocks", "used_blocks", "alloc_blocks", "bitmap", "max_sized_left",
                "gap_offset", "gap_size", "gap_counts", "gap_block_counts", "gap_dirty", "gap_runs")  # fmt: skip
COVERAGE = {
    "state.address": "address_range",
    "state.request_scratch": "request_scratch",
    "state.resident_group": "resident_table",
    "state.resident_age": "age_range",
    "state.resident_level": "level",
    "state.resident_active_pos": "active_list",
    "state.active": "active_list",
    "state.active_count": "active_list",
    "state.frame": "frame",
    **{f"state.clas.{k}": "clas" for k in _CLAS_LEAVES},
    **{f"state.transient.{k}": "transients" for k in ("rendered", "changed", "frames")},
    **{f"work.{k}": "workspace" for k in ("node_instance", "node_node", "group_instance", "group_group",
                                          "render_instance", "render_cluster")},
    "host.in_table": "groups_used",
    "host.host_rid": "host_ids",
    "host.id_free": "free_list",
    "host.storage_units": "storage_used",
    "host.clusters_used": "clusters_used",
    "host.groups_used": "groups_used",
    **{f"host.{k}": "task_queue" for k in ("q_unload_group", "q_unload_rid", "q_unload_count", "q_unload_units",
                                           "q_load_group", "q_load_rid", "q_load_count", "q_head", "q_size")},
    "host.q_apply_frame": "apply_frames",
    "host.last_apply": "apply_frames",
    "host.free_frame": "storage_used",
    "host.free_units": "storage_used",
    **{f"host.requests.{k}": "requests" for k in ("load_list", "load_count", "unload_list", "unload_count",
                                                  "error_bits", "frame")},
    **{f"host.requests.clas.{k}": "requests" for k in ("alloc_blocks", "used_blocks", "reserved_blocks",
                                                       "max_sized_left", "failed")},
    "host.ema": "adaptive",
    "host.pixel_error": "adaptive",
    "host.active": "active_copy",
    "host.active_pos": "active_copy",
    "host.active_count": "active_copy",
    **{f"host.clas.{k}": "host_clas" for k in ("reserved_blocks", "q_worst", "q_reserved", "applied_frame",
                                               "applied_loads", "applied_worst", "seen_alloc", "seen_max_sized_left",
                                               "grow_delta", "grow_frame")},
    **{f"host.storage.{k}": "storage_blocks" for k in _STORAGE_LEAVES},
    "host.ranges.mem": "cluster_ranges",
    "host.ranges.a_first": "cluster_ranges",
    **{f"host.slots.{k}": "task_slots" for k in ("q_end", "link_end", "applied", "done", "applied_at", "req_due",
                                                 "last_read", "done_units")},
    "hiz": "hiz",
}  # fmt: skip


def coverage_of(path) -> str | None:
    """The invariant that checks the carry's leaf at `path` (a key path of
    `tree_flatten_with_path`, or its `keystr`), or None when no invariant does."""
    key = path if isinstance(path, str) else jax.tree_util.keystr(path)
    return COVERAGE.get(key.lstrip("."))


def describe_invariant_bits(bits: int) -> str:
    return ", ".join(f"{k} ({INVARIANTS[k]})" for k, v in INVARIANT_BITS.items() if int(bits) & v)


def _queued(h, static):
    """FIFO positions of the queued tasks, oldest first."""
    Q = static.max_tasks
    size = int(h.q_size)
    head = int(h.q_head)
    if not (0 <= head < Q and 0 <= size <= Q):
        return np.zeros(0, np.int64)
    return (head + np.arange(size)) % Q


def _in(x, lo, hi) -> bool:
    """Every entry of x in [lo, hi)."""
    x = np.asarray(x)
    return bool(np.all((x >= lo) & (x < hi)))


def check_invariants(scene, carry, tables, static, budgets, last: dict | None) -> None:
    """Raise StreamingError naming every broken invariant (host-side, NumPy, every field of
    the device and host state, `COVERAGE`; `last`: the last frame's stats, for the budget and
    statistics checks)."""
    c = _Context.of(scene, carry, tables, static, budgets)
    broken: list[tuple[str, str]] = []

    def need(ok, name, msg):
        if not ok:
            broken.append((name, msg))
        return bool(ok)

    fr = np.asarray(c.h.requests.frame).astype(np.int64)
    newest = int(fr.max(initial=-1))
    need(0 <= c.frame <= FRAME_LIMIT - static.latency_frames - 1 and (newest == c.frame - 1 or newest == -1), "frame",
         f"frame {c.frame}, the ring's newest request of frame {newest}")  # fmt: skip
    for check, name in ((_check_device, "active_list"), (_check_traversal, "workspace"), (_check_host_ids, "host_ids"),
                        (_check_tasks, "task_queue"), (_check_requests, "requests"), (_check_device_host, "device_host"),
                        (_check_host_clas, "host_clas")):  # fmt: skip
        try:
            check(c, need, last)
        except (IndexError, ValueError) as e:  # a corruption past what a rule's reads guard against
            broken.append((name, f"an index out of range: {e}"))
    _check_parts(c, last, broken)
    if last is not None:
        _check_budgets(last, budgets, need)
    if broken:
        raise StreamingError("invariant broken: " + "; ".join(f"{k}: {m}" for k, m in broken))


@dataclasses.dataclass
class _Context:
    """The state on the host (NumPy) and the quantities every check reads."""

    s: object  # StreamingState
    h: object  # HostState
    w: object  # Workspace
    t: object  # SceneTables
    static: object
    budgets: object
    G: int  # groups of the scene
    R: int  # resident ids
    P: int  # persistent groups
    N: int  # nodes, clusters and instances of the scene
    C: int
    I: int
    max_children: int
    persistent: np.ndarray
    frame: int
    addr: np.ndarray  # int64 copies of the address and resident tables
    rg: np.ndarray
    n: int  # the device's active count
    rid: np.ndarray  # the host's resident ids (int64)
    g_in: np.ndarray  # in-table groups
    r_in: np.ndarray  # their resident ids
    queued: np.ndarray  # queued task rows, oldest first
    tick: int  # the host clock's ticks per frame
    hiz: "np.ndarray | None" = None  # the occlusion pyramid (occlusion culling only)

    @classmethod
    def of(cls, scene, carry, tables, static, budgets) -> "_Context":
        s, h, w, t = jax.device_get((carry.state, carry.host, carry.work, tables))
        persistent = t.group_persistent.astype(bool)
        rid = h.host_rid.astype(np.int64)
        g_in = np.flatnonzero(h.in_table.astype(bool))
        N, C = (sum(getattr(a, k) for a in scene.assets) for k in ("num_nodes", "num_clusters"))
        tick = int(budgets.bandwidth_units) if static.task_model == "slots" and static.async_transfer else 1
        return cls(s=s, h=h, w=w, t=t, static=static, budgets=budgets, G=persistent.size, R=static.max_groups,
                   P=int(persistent.sum()), N=int(N), C=int(C), I=int(scene.num_instances),
                   max_children=int(max(a.node_child_count.max() for a in scene.assets)), persistent=persistent,
                   frame=int(s.frame), addr=s.address.astype(np.int64), rg=s.resident_group.astype(np.int64),
                   n=int(s.active_count), rid=rid, g_in=g_in, r_in=rid[np.clip(g_in, 0, None)],
                   queued=_queued(h, static), tick=tick,
                   hiz=None if getattr(carry, "hiz", None) is None else np.asarray(jax.device_get(carry.hiz)))  # fmt: skip


def _check_device(c: _Context, need, last) -> None:
    """The device's address table and resident table, both ways; the active list; ages, levels."""
    s, t, G, R, P, persistent, frame, addr, rg, n = c.s, c.t, c.G, c.R, c.P, c.persistent, c.frame, c.addr, c.rg, c.n
    ok = (addr < R) & ((addr >= -1) | (-(addr + 2) < frame))
    need(np.all(ok) and addr.shape == (G,), "address_range", f"groups {np.flatnonzero(~ok)[:5]}")
    res = np.flatnonzero((addr >= 0) & (addr < R))
    bad = res[rg[addr[res]] != res]
    need(bad.size == 0, "address_table", f"a group's address names a resident id that does not hold it: {bad[:5]}")
    held = np.flatnonzero(rg >= 0)
    valid = rg[held] < G
    back = np.zeros(held.size, bool)
    back[valid] = addr[rg[held][valid]] == held[valid]
    need(np.all(valid & back), "resident_table",
         f"a resident-table entry's group does not point back to it: ids {held[~(valid & back)][:5]}")  # fmt: skip
    need(np.unique(rg[held]).size == held.size, "resident_ids_unique", "a group is held by two resident ids")
    rgc = np.clip(rg, 0, G - 1)
    is_active = (rg >= 0) & (rg < G) & ~persistent[rgc]
    act = s.active[: max(0, min(n, R))].astype(np.int64)
    pos = s.resident_active_pos.astype(np.int64)
    ok = 0 <= n <= R - P and _in(s.active, 0, R) and np.unique(act).size == act.size
    if ok:
        ok = (np.all(pos[act] == np.arange(n)) and np.all(pos[~is_active] == -1)
              and np.array_equal(np.sort(act), np.flatnonzero(is_active)))  # fmt: skip
    need(ok, "active_list", f"the active list ({n} entries) and resident_active_pos disagree")
    pa = addr[persistent]
    ok = np.all((pa >= 0) & (pa < R))
    actc = np.clip(act, 0, R - 1)
    if ok and act.size:
        ok = not np.any(persistent[rgc[actc]] & (rg[actc] >= 0))
    need(ok, "persistent_resident", "a persistent group is not resident, or is in the active list")
    need(int(np.sum(rg >= 0)) - n == P, "resident_count",
         f"resident groups {int(np.sum(rg >= 0))} != persistent {P} + active {n}")  # fmt: skip
    age = s.resident_age
    need(np.all((age >= 0) & (age <= AGE_MAX)), "age_range", f"ages in [{age.min()}, {age.max()}]")
    lv = s.resident_level
    lo, hi = int(t.group_level.min(initial=0)), int(t.group_level.max(initial=0))
    ok = np.all((lv >= min(lo, 0)) & (lv <= hi))
    hv = held[valid]
    ok = ok and np.all(lv[hv] == t.group_level[rg[hv]])
    need(ok, "level", "a resident id's level is not its group's")


def _check_traversal(c: _Context, need, last) -> None:
    """What the traversal leaves in the carry: the request scratch, its lists, the transients."""
    s, w, rt = c.s, c.w, c.static.runtime
    top = max(rt.node_chunk, rt.node_chunk_small) * c.max_children
    need(_in(s.request_scratch, 0, top + 1) and s.request_scratch.shape == (c.G,), "request_scratch",
         f"request scratch in [{s.request_scratch.min(initial=0)}, {s.request_scratch.max(initial=0)}], not [0, {top}]")  # fmt: skip
    ids = {"node_instance": c.I, "node_node": c.N, "group_instance": c.I, "group_group": c.G, "render_instance": c.I,
           "render_cluster": c.C}  # fmt: skip
    bad = [k for k, top in ids.items() if not _in(getattr(w, k), 0, top)]
    need(not bad, "workspace", f"the traversal's lists {bad} hold ids out of range")
    tr = s.transient
    if tr is not None:
        frames = int(tr.frames)
        rendered, changed = tr.rendered.astype(bool), tr.changed.astype(bool)
        ok = 0 <= frames <= min(2, c.frame) and rendered.shape == changed.shape == (c.C,)
        ok = ok and (frames > 0 or not (rendered.any() or changed.any())) and (frames != 1 or np.array_equal(changed, rendered))
        if ok and last is not None and "rendered_clusters" in last:
            k = int(min(int(last["rendered_clusters"]), w.render_cluster.shape[0]))
            want = np.zeros(c.C, bool)
            want[np.clip(w.render_cluster[:k], 0, c.C - 1)] = True
            ok = np.array_equal(want, rendered)
        need(ok, "transients", f"the transients ({frames} frames seen) are not the last frames' render lists")
    occ = getattr(c.static, "occlusion", None)
    if occ is not None or c.hiz is not None:
        problem = _hiz_problem(c.hiz, occ, c.frame)
        need(problem is None, "hiz", f"the occlusion pyramid: {problem}")


def _hiz_problem(hiz, occ, frame: int) -> str | None:
    """What is wrong with an occlusion pyramid (None: nothing): its size is its layout's
    (`runtime.occlusion.HizLayout`: level sizes, stored one after the other, row by row), and
    each level is checked against the one below it here, by index arithmetic."""
    from ..runtime.occlusion import HizLayout

    if occ is None or hiz is None:
        return "the pyramid and the occlusion setting disagree (one without the other)"
    layout = HizLayout(occ.width, occ.height)
    sizes, texels = layout.sizes, layout.texels
    if hiz.shape != (texels,) or hiz.dtype != np.float32:
        return f"shape {hiz.shape} {hiz.dtype}, not ({texels},) float32"
    if not np.all(np.isfinite(hiz)) or hiz.min(initial=0.0) < 0:
        return "a depth that is not finite or < 0"
    if frame == 0 and hiz.any():
        return "depths before the first frame (it must start empty: all 0)"
    at, below = 0, None
    for k, (lw, lh) in enumerate(sizes):
        level = hiz[at : at + lw * lh].reshape(lh, lw)
        at += lw * lh
        if below is not None:
            bh, bw = below.shape
            ys, xs = np.arange(lh), np.arange(lw)
            want = np.full((lh, lw), np.inf, np.float32)
            for dy in (0, 1):
                for dx in (0, 1):
                    want = np.minimum(want, below[np.minimum(2 * ys + dy, bh - 1)][:, np.minimum(2 * xs + dx, bw - 1)])
            if not np.array_equal(level, want):
                return f"level {k} is not the 2x2 min of level {k - 1}"
        below = level
    return None


def _check_host_ids(c: _Context, need, last) -> None:
    """The host's resident ids, its free list and its counts."""
    h, t, R, P, persistent, rid, g_in, r_in = c.h, c.t, c.R, c.P, c.persistent, c.rid, c.g_in, c.r_in
    static = c.static
    in_t = h.in_table.astype(bool)
    ok = np.all((r_in >= 0) & (r_in < R)) and np.unique(r_in).size == r_in.size and _in(rid, -1, R)
    ok = ok and np.array_equal(np.sort(rid[persistent]), np.arange(P)) and np.all(in_t[persistent])
    need(ok, "host_ids", "in-table groups' resident ids are not distinct ids in [0, R) (persistent: 0..P-1), "
         "or another group's is not in [-1, R)")  # fmt: skip
    taken = np.zeros(R, bool)
    taken[np.clip(r_in, 0, R - 1)] = True
    need(np.array_equal(~h.id_free.astype(bool), taken), "free_list",
         "the free ids are not exactly the ids no in-table group holds (a free id is held, or a held one lost)")  # fmt: skip
    gu = int(h.groups_used)
    need(gu == g_in.size == int(np.sum(~h.id_free)) and gu <= R, "groups_used",
         f"groups_used {gu}, in-table groups {g_in.size}, ids not free {int(np.sum(~h.id_free))}, max_groups {R}")  # fmt: skip
    cu = int(h.clusters_used)
    want = int(t.group_clusters[in_t].sum())
    need(cu == want and cu <= static.max_clusters, "clusters_used",
         f"clusters_used {cu}, in-table groups' clusters {want}, max_clusters {static.max_clusters}")  # fmt: skip


def _rows_ok(h, static, G, R, units) -> bool:
    """Every FIFO row (queued or left over): counts within the capacities, valid ids in the
    whole lists (left-over entries were valid ids), unload units the sum of its unloads'."""
    nu, nl = h.q_unload_count.astype(np.int64), h.q_load_count.astype(np.int64)
    ok = _in(nu, 0, static.max_unloads + 1) and _in(nl, 0, static.max_loads + 1)
    ok = ok and _in(h.q_unload_group, 0, G) and _in(h.q_load_group, 0, G)
    ok = ok and _in(h.q_unload_rid, 0, R) and _in(h.q_load_rid, 0, R)
    if ok:
        k = np.arange(static.max_unloads)
        want = np.where(k[None, :] < nu[:, None], units[h.q_unload_group], 0).sum(axis=1)
        ok = np.array_equal(want, h.q_unload_units)
    return bool(ok)


def _check_tasks(c: _Context, need, last) -> None:
    """The task queue, the slots and their clock or the apply frames, and the storage the
    applied tasks will free."""
    h, t, G, R, static, queued, f = c.h, c.t, c.G, c.R, c.static, c.queued, c.frame
    persistent, in_t = c.persistent, c.h.in_table.astype(bool)
    Q, L = static.max_tasks, static.latency_frames
    head, size = int(h.q_head), int(h.q_size)
    ok = 0 <= head < Q and 0 <= size <= Q and _rows_ok(h, static, G, R, t.group_units.astype(np.int64))
    need(ok, "task_queue", f"q_head {head}, q_size {size} (Q {Q}) or a FIFO row's counts, ids or units")

    pending_free = int(h.q_unload_units[queued].sum()) if queued.size else 0
    frees_ok = True
    if h.slots is not None:
        sl = h.slots
        app = sl.applied.astype(bool)
        pending_free += int(sl.done_units[app].sum())
        Lt = L * c.tick
        ok = int(app.sum()) + size <= TASK_SLOTS and not np.any(sl.done_units[~app]) and not np.any(sl.done[~app])
        ok = ok and _in(sl.done[app], 1, Lt + 1) and _in(sl.applied_at[app], f - L, f)
        ok = ok and np.unique(sl.applied_at[app]).size == int(app.sum()) and _in(sl.applied_at, 0, max(f, 1))
        ok = ok and _in(sl.done_units, 0, int(t.group_units[~persistent].sum()) + 1)  # a task's unloads' units
        link = int(sl.link_end)
        ok = ok and _in(sl.q_end, 0, link + 1) and link == (int(sl.q_end[queued[-1]]) if queued.size else 0)
        ok = ok and _in(sl.req_due, 0, Lt + 1) and -1 <= int(sl.last_read) <= max(f - 2, -1)  # -1: none read yet
        need(ok, "task_slots", "the slots or their clock: more tasks than slots, a free slot holding storage or "
             "time, an applied one's completion or frame, a transfer end, a request's due or last_read out of range")  # fmt: skip
    else:
        ff, fu = h.free_frame.astype(np.int64), h.free_units.astype(np.int64)
        k = np.arange(ff.size)
        live = ff >= 0
        frees_ok = bool(np.all(np.where(live, (ff >= f) & (ff <= f + L - 1) & ((ff - L) % (L + 1) == k) & (fu >= 0),
                                        (ff == -1) & (fu == 0))))  # fmt: skip
        pending_free += int(fu[live].sum())
        af = h.q_apply_frame.astype(np.int64)
        la = int(h.last_apply)
        qa = af[queued]
        ok = bool(np.all(np.diff(qa) > 0)) and (qa[-1] == la if queued.size else -1 <= la <= f - 1)
        ok = ok and _in(af, 0, max(la, 0) + 1)
        need(ok, "apply_frames", f"the queued tasks' apply frames {qa.tolist()} (last_apply {la}, frame {f})")
    active_units = int(t.group_units[in_t & ~persistent].sum())
    need(int(h.storage_units) == active_units + pending_free and frees_ok, "storage_used",
         f"storage used {int(h.storage_units)} units is not the sum of resident active groups "
         f"({active_units}) plus storage still to be freed ({pending_free}), or a row of the frees is wrong")  # fmt: skip


_KNOWN_BITS = functools.reduce(lambda a, b: a | b, ERROR_BITS.values())


def _check_requests(c: _Context, need, last) -> None:
    """The request ring."""
    rq, G, R, f, static = c.h.requests, c.G, c.R, c.frame, c.static
    K = rq.frame.shape[0]
    fr = rq.frame.astype(np.int64)
    live = fr >= 0
    known = _KNOWN_BITS if static.clas is not None else _KNOWN_BITS & ~ERROR_BITS["clas_alloc_failed"]
    rows = np.arange(K)
    ok = np.all(fr[live] == (f - 1 - (f - 1 - rows) % K)[live]) and _in(fr, -1, 1 << 31)  # every frame writes its row
    ok = ok and _in(rq.load_count, 0, G + 1) and _in(rq.unload_count, 0, R + 1)
    ok = ok and _in(rq.load_list, 0, G) and _in(rq.unload_list, 0, G)
    bits = rq.error_bits.astype(np.int64)
    ok = ok and not np.any(bits & ~known) and np.all(bits >= 0)
    dead = ~live
    ok = ok and not (np.any(rq.load_count[dead]) or np.any(rq.unload_count[dead]) or np.any(bits[dead]))
    rc = rq.clas
    if rc is not None:
        cs = static.clas
        used, alloc, res = (np.asarray(x).astype(np.int64) for x in (rc.used_blocks, rc.alloc_blocks, rc.reserved_blocks))
        msl, failed = np.asarray(rc.max_sized_left).astype(np.int64), np.asarray(rc.failed).astype(np.int64)
        top = cs.pieces_of(res) if cs.scheme == "allocator" else np.zeros_like(res)
        ok = ok and np.all((0 <= used) & (used <= alloc) & (alloc <= res) & (res <= cs.max_blocks))
        ok = ok and np.all((msl >= 0) & (msl <= top)) and np.all(failed >= 0)
        ok = ok and np.array_equal((bits & ERROR_BITS["clas_alloc_failed"]) != 0, failed > 0)
        ok = ok and not any(np.any(x[dead]) for x in (used, alloc, res, msl, failed))
    need(ok, "requests", "a request of the ring: a frame not yet run, twice or in the wrong row, a count or a "
         "list entry out of range, unknown error bits, CLAS figures out of order, or an empty row not empty")  # fmt: skip


def _check_device_host(c: _Context, need, last) -> None:
    """The device's table with the queued tasks applied in order is the host's; the host's
    copy of the active list is the device's; the adaptive error."""
    h, s, G, rg, rid, g_in, queued, n, static = c.h, c.s, c.G, c.rg, c.rid, c.g_in, c.queued, c.n, c.static
    Q = static.max_tasks
    head, size = int(h.q_head), int(h.q_size)
    dev = {int(g): int(r) for r, g in enumerate(rg) if 0 <= g < G}
    if 0 <= head < Q and 0 <= size <= Q:
        for q in queued:
            for k in range(min(max(int(h.q_unload_count[q]), 0), static.max_unloads)):
                dev.pop(int(h.q_unload_group[q, k]), None)
            for k in range(min(max(int(h.q_load_count[q]), 0), static.max_loads)):
                dev[int(h.q_load_group[q, k])] = int(h.q_load_rid[q, k])
        host_table = {int(g): int(rid[g]) for g in g_in}
        need(dev == host_table, "device_host",
             f"device + queued tasks hold {len(dev)} groups, the host's table {len(host_table)} "
             f"(first differing: {sorted(set(dev.items()) ^ set(host_table.items()))[:3]})")  # fmt: skip

    hn = int(h.active_count)
    ok = hn == n and np.array_equal(h.active, s.active) and np.array_equal(h.active_pos, s.resident_active_pos)
    need(ok, "active_copy", f"the host's active list ({hn} entries) is not the device's ({n})")

    ema, pe = np.float32(h.ema), np.float32(h.pixel_error)
    ok = np.isfinite(ema) and ema >= 0 and (static.adaptive_error or ema == 0) and np.isfinite(pe) and pe >= 0
    if ok and last is not None and "pixel_error" in last:
        ok = np.float32(last["pixel_error"]) == pe
    need(ok, "adaptive", f"ema {float(ema)}, pixel_error {float(pe)}")


def _check_host_clas(c: _Context, need, last) -> None:
    """The host's CLAS bookkeeping (ray tracing)."""
    hc, cs = c.h.clas, c.static.clas
    if hc is None:
        return
    h, f, L = c.h, c.frame, c.static.latency_frames
    res = int(hc.reserved_blocks)
    dev = int(c.s.clas.reserved_blocks)
    ok = cs.initial_blocks <= dev <= res <= cs.max_blocks and (cs.growth != "ahead" or dev == res)
    worst = np.asarray(c.t.clas.worst_blocks).astype(np.int64)
    nl = np.clip(h.q_load_count.astype(np.int64), 0, c.static.max_loads)
    k = np.arange(c.static.max_loads)
    want = np.where(k[None, :] < nl[:, None], worst[np.clip(h.q_load_group, 0, c.G - 1)], 0).sum(axis=1)
    ok = ok and np.array_equal(want, hc.q_worst) and _in(hc.q_reserved, 0, res + 1)
    af, al, aw = (np.asarray(x).astype(np.int64) for x in (hc.applied_frame, hc.applied_loads, hc.applied_worst))
    live = af >= 0
    rows = np.arange(af.size)
    ok = ok and bool(np.all(np.where(live, (af % (L + 1) == rows) & (af >= f - L - 1) & (af <= f - 1)
                                     & (al >= 0) & (al <= c.static.max_loads) & (aw >= al)
                                     & (aw <= al * int(worst.max(initial=0))),
                                     (af == -1) & (al == 0) & (aw == 0))))  # fmt: skip
    ok = ok and 0 <= int(hc.seen_alloc) <= cs.max_blocks and 0 <= int(hc.seen_max_sized_left) <= cs.pieces_of(cs.max_blocks)
    gd, gf = int(hc.grow_delta), int(hc.grow_frame)
    if cs.growth == "ahead" and cs.scheme == "allocator":
        ok = ok and 0 <= gd <= cs.pieces_of(res) - cs.pieces_of(cs.initial_blocks) and 0 <= gf <= max(f - 1, 0)
    else:
        ok = ok and gd == 0 and gf == 0
    need(ok, "host_clas", f"the host's CLAS bookkeeping (buffer {res}, the device's {dev}, maximum {cs.max_blocks})")


def _check_parts(c: _Context, last, broken: list) -> None:
    """The optional parts: storage blocks, cluster-id ranges, CLAS (each stops at its first
    broken rule)."""
    s, h, t, R, static, queued, g_in, r_in = c.s, c.h, c.t, c.R, c.static, c.queued, c.g_in, c.r_in

    def sub(name):
        def fail(msg):
            broken.append((name, msg))
            raise _Stop

        return fail

    if h.storage is not None:
        st = h.storage
        size_of = t.group_units
        try:
            queued_allocs = [(int(st.q_node[q, k]), int(size_of[h.q_unload_group[q, k]]))
                             for q in queued for k in range(int(h.q_unload_count[q]))]  # fmt: skip
            # Applied tasks' unloads, freed on completion: each row holds the storage its row of
            # the frees (done_units with "slots", free_units with "queue") will give back.
            rows = st.f_node
            held = h.slots.done_units if h.slots is not None else h.free_units
            sizes = np.where(rows >= 0, np.asarray(st.n_size)[np.clip(rows, 0, None)], 0).sum(axis=1)
            if not np.array_equal(sizes, held):
                fail_blocks = sub("storage_blocks")
                fail_blocks("storage: the allocations applied tasks still hold are not the storage they will free")
            freeing = [(int(x), int(st.n_size[x])) for x in rows.reshape(-1) if x >= 0]
            check_storage(st, h.in_table, np.clip(h.host_rid, 0, R - 1), t.group_persistent, size_of, queued_allocs,
                          freeing, sub("storage_blocks"))  # fmt: skip
            if int(st.requested) > int(c.budgets.geometry_units):  # it is raised only by loads the sum admits
                sub("storage_blocks")(f"storage: requested units {int(st.requested)} above the geometry budget")
        except _Stop:
            pass
        except IndexError as e:
            broken.append(("storage_blocks", f"an index out of range: {e}"))
    if h.ranges is not None:
        try:
            check_ranges(h.ranges, h.ranges.a_first[np.clip(r_in, 0, R - 1)], t.group_clusters[g_in], static.max_clusters,
                         sub("cluster_ranges"))  # fmt: skip
        except _Stop:
            pass
        except IndexError as e:
            broken.append(("cluster_ranges", f"an index out of range: {e}"))
    if static.clas is not None:
        try:
            check_clas(s, t, static.clas, last, sub("clas"), static.max_loads)
        except _Stop:
            pass
        except IndexError as e:
            broken.append(("clas", f"an index out of range: {e}"))


def _check_budgets(last: dict, budgets, need) -> None:
    """The last frame's served loads, unloads and bytes within its budgets."""
    ok = last["loads_served"] <= int(budgets.loads_per_frame) and last["unloads_served"] <= int(budgets.unloads_per_frame)
    ok = ok and last["transfer_bytes"] <= int(budgets.transfer_units_per_frame) * UNIT_BYTES
    ok = ok and last["geometry_used_bytes"] <= int(budgets.geometry_units) * UNIT_BYTES
    need(ok, "budgets", "more loads or unloads served, bytes transferred or stored than the frame's budgets")
    if "orphan_loads" in last:  # load_order "coarse_to_fine" (runtime.policies.orphan_loads)
        need(last["orphan_loads"] == 0, "coarse_to_fine",
             f"{last['orphan_loads']} groups loaded in the last frame before all their DAG parents were resident")  # fmt: skip


class _Stop(Exception):
    pass


def check_clas(s, t, cs, last, fail, max_loads: int | None = None) -> None:
    """The CLAS invariants (docs/design.md), on host copies of the state and tables."""
    c = s.clas
    rg = s.resident_group
    held = np.flatnonzero((rg >= 0) & ~t.group_persistent[np.maximum(rg, 0)])  # persistent CLAS live apart
    has = np.flatnonzero(c.offset >= 0)
    if not np.array_equal(np.sort(has), held):
        fail("CLAS: the resident ids with a CLAS in the buffer are not exactly the active resident groups")
    if np.any(c.alloc[c.offset < 0]) or np.any(c.offset < -1):
        fail("CLAS: a resident id without a CLAS holds an allocation (or an offset below -1)")
    off = c.offset[held].astype(np.int64)
    size = c.alloc[held].astype(np.int64)
    actual = t.clas.blocks[s.resident_group[held]].astype(np.int64)
    if np.any(size < actual):
        fail("CLAS: an allocation is smaller than its group's CLAS")
    if int(c.used_blocks) != int(actual.sum()) or int(c.alloc_blocks) < int(size.sum()):
        fail("CLAS: used / allocated counters disagree with the resident groups")
    order = np.argsort(off, kind="stable")
    o, e = off[order], (off + size)[order]
    if np.any(o[1:] < e[:-1]):
        fail("CLAS: two allocations overlap")
    if held.size and (o[0] < 0 or e[-1] > int(c.reserved_blocks)):
        fail("CLAS: a CLAS lies outside the reserved buffer")
    if int(c.reserved_blocks) > cs.max_blocks:
        fail("CLAS: the buffer grew past clas_max_bytes")
    if cs.scheme == "compaction":
        if int(c.alloc_blocks) != int(size.sum()) or np.any(size != actual):
            fail("CLAS: compaction's append pointer is not the packed size")
    else:
        ub = cs.unit_blocks
        if np.any(off % ub) or np.any(size % ub) or np.any(size // ub < 32) or np.any(size // ub > cs.max_allocation):
            fail("CLAS: an allocation is not whole units between 32 and max_allocation")
        if np.any((off // ub) // cs.sector_units != ((off + size) // ub - 1) // cs.sector_units):
            fail("CLAS: an allocation crosses a sector")
        bits = np.unpackbits(c.bitmap.astype("<u4").view(np.uint8), bitorder="little").astype(bool)
        if int(bits.sum()) != int(size.sum()) // ub or int(c.alloc_blocks) != int(size.sum()):
            fail("CLAS: the number of set bits is not the sum of the allocation sizes")
        want = np.zeros_like(bits)
        for a_, b_ in zip(off // ub, (off + size) // ub):
            want[a_:b_] = True
        if not np.array_equal(bits, want):
            fail("CLAS: the bitmap's set bits are not exactly the allocations")
    if last is not None and last.get("clas_alloc_failures", 0):
        fail("CLAS: a newly loaded group found no place (the host's guarantee broke)")
    if cs.scheme == "allocator":
        # The status the host plans with never promises more maximum-size pieces than the
        # buffer has (it may promise fewer: it is the count after the last scan, less the
        # pieces taken since).
        free = ~bits[: (int(c.reserved_blocks) // cs.sector_blocks) * cs.sector_units]
        have = sum(sum(1 for _, z in _sector_pieces_np(sec, cs.max_allocation) if z == cs.max_allocation)
                   for sec in free.reshape(-1, cs.sector_units))  # fmt: skip
        if not 0 <= int(c.max_sized_left) <= have:
            fail(f"CLAS: max_sized_left {int(c.max_sized_left)} is not in [0, {have}], the maximum-size pieces of the bitmap")
    elif c.max_sized_left is not None:
        fail("CLAS: compaction keeps no max_sized_left")
    if cs.summary:
        check_gap_summary(c, cs, fail, max_loads)


def _sector_pieces_np(free_units, M):
    """The pieces of one sector from its free units (bool), by a walk of its runs: (offset in
    the sector, size) pairs sorted by size, then offset."""
    d = np.diff(np.concatenate([[0], free_units.astype(np.int8), [0]]))
    out = []
    for a, e in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
        n = int(e - a)
        out += [(int(a) + i * M, M) for i in range(n // M)]
        if n % M >= MIN_ALLOCATION:
            out.append((int(a) + n // M * M, n % M))
    return sorted(out, key=lambda x: (x[1], x[0]))


def check_gap_summary(c, cs, fail, max_loads: int | None = None) -> None:
    """The allocator's per-sector summary (gaps="sectors"): its shapes and dtypes; every clean
    reserved sector's row is exactly the pieces of a scan of its bits (sorted by size, then
    address; the unused slots at size max_allocation + 1, offset 0); sectors past the buffer
    have none; the counts per size and per (size, block) are the rows' tallies."""
    nS, K, NB, M = cs.sectors, cs.sector_piece_capacity, cs.bins, cs.max_allocation
    want = {"gap_offset": ((nS, K), np.int32), "gap_size": ((nS, K), np.int32), "gap_counts": ((NB,), np.int32),
            "gap_block_counts": ((NB, cs.summary_blocks), np.int32), "gap_dirty": ((nS,), np.bool_),
            "gap_runs": ((nS,), np.int32)}  # fmt: skip
    for name, (shape, dtype) in want.items():
        v = np.asarray(getattr(c, name))
        if v.shape != shape or v.dtype != dtype:
            fail(f"CLAS: the summary's {name} is {v.dtype}{list(v.shape)}, not {np.dtype(dtype)}{list(shape)}")
    off, size, dirty, runs = np.asarray(c.gap_offset), np.asarray(c.gap_size), np.asarray(c.gap_dirty), np.asarray(c.gap_runs)
    bits = np.unpackbits(np.asarray(c.bitmap).astype("<u4").view(np.uint8), bitorder="little").astype(bool)
    S = cs.sector_units
    live = int(c.reserved_blocks) // cs.sector_blocks
    for sec in range(nS):
        free = ~bits[sec * S : (sec + 1) * S] if sec < live else np.zeros(S, bool)
        n_runs = int(np.sum(np.diff(np.concatenate([[0], free.astype(np.int8)])) == 1))
        used = size[sec] <= M
        if np.any(used & ((off[sec] < sec * S) | (off[sec] >= (sec + 1) * S))) or np.any(~used & (off[sec] != 0)):
            fail(f"CLAS: the summary of sector {sec} places a piece outside the sector")
        if max_loads is not None and runs[sec] > n_runs + 2 * max_loads:  # a scan of every dirty sector precedes each frame's loads
            fail(f"CLAS: the summary's run count of sector {sec} ({runs[sec]}) is past its {n_runs} free runs and "
                 f"a frame's loads")  # fmt: skip
        if runs[sec] < n_runs or (not dirty[sec] and runs[sec] != n_runs):
            fail(f"CLAS: the summary's run count of sector {sec} ({runs[sec]}) is not {'at least ' * bool(dirty[sec])}"
                 f"its {n_runs} free runs")  # fmt: skip
        if dirty[sec]:
            continue
        pieces = _sector_pieces_np(free, M)
        n = len(pieces)
        got_o, got_s = off[sec], size[sec]
        if n > K or [(int(o) - sec * S, int(z)) for o, z in zip(got_o[:n], got_s[:n])] != pieces or (
            np.any(got_s[n:] != M + 1) or np.any(got_o[n:] != 0)
        ):
            fail(f"CLAS: the summary of sector {sec} is not a scan of its bits")
    valid = size <= M
    b = np.where(valid, size - MIN_ALLOCATION, 0)
    if not np.array_equal(np.bincount(b[valid], minlength=NB), np.asarray(c.gap_counts)):
        fail("CLAS: the summary's counts per size are not its rows' tally")
    blk = np.broadcast_to((np.arange(nS) // SUMMARY_BLOCK)[:, None], size.shape)
    per = np.zeros((NB, cs.summary_blocks), np.int64)
    np.add.at(per, (b[valid], blk[valid]), 1)
    if not np.array_equal(per, np.asarray(c.gap_block_counts)):
        fail("CLAS: the summary's counts per size and block are not its rows' tally")


def invariant_bits(carry, tables, static, budgets, stats, arrays=None, shape=None) -> jax.Array:
    """The device-checkable invariants of a frame's carry as INVARIANT_BITS (int32, 0 when
    all hold): whole-list gathers, scatters and sums, no host work. `stats`: the frame's raw
    stats (for the budget and transient bits); `arrays` and `shape` (the model's scene arrays
    and shape; `replay` passes them): for the workspace and request-scratch bits (off without)."""
    s, h = carry.state, carry.host
    i32 = jnp.int32
    G = s.address.shape[0]
    R = s.resident_group.shape[0]
    persistent = tables.group_persistent
    P = jnp.sum(persistent, dtype=i32)
    bits = {}
    frame = s.frame
    newest = jnp.max(h.requests.frame)
    bits["frame"] = (frame < 0) | (frame > FRAME_LIMIT - static.latency_frames - 1) | ((newest != frame - 1) & (newest != -1))
    addr, rg = s.address, s.resident_group
    bits["address_range"] = jnp.any((addr >= R) | ((addr < -1) & (-(addr + 2) >= frame)))
    a_ok = (addr >= 0) & (addr < R)
    bits["address_table"] = jnp.any(a_ok & (rg[jnp.clip(addr, 0, R - 1)] != jnp.arange(G, dtype=i32)))
    held = rg >= 0
    rgc = jnp.clip(rg, 0, G - 1)
    bits["resident_table"] = jnp.any(held & ((rg >= G) | (addr[rgc] != jnp.arange(R, dtype=i32))))
    holders = jnp.zeros(G, i32).at[jnp.where(held, rgc, G)].add(1, mode="drop")
    bits["resident_ids_unique"] = jnp.any(holders > 1)
    n = s.active_count
    k = jnp.arange(R, dtype=i32)
    live = k < n
    act = jnp.clip(s.active, 0, R - 1)
    is_active = held & (rg < G) & ~persistent[rgc]
    pos = s.resident_active_pos
    seen = jnp.zeros(R, i32).at[jnp.where(live, act, R)].add(1, mode="drop")
    bits["active_list"] = ((n < 0) | (n > R - P) | jnp.any((s.active < 0) | (s.active >= R))
                           | jnp.any(live & (pos[act] != k)) | jnp.any(seen > 1)
                           | jnp.any(~is_active & (pos != -1)) | jnp.any(is_active & (seen != 1)))  # fmt: skip
    pa = jnp.where(persistent, addr, 0)
    bits["persistent_resident"] = jnp.any(persistent & ((pa < 0) | (pa >= R))) | jnp.any(live & held & persistent[rgc[act]])
    bits["resident_count"] = jnp.sum(held, dtype=i32) - n != P
    age = s.resident_age
    bits["age_range"] = jnp.any((age < 0) | (age > 65535))
    lv = s.resident_level
    bits["level"] = jnp.any(held & (rg < G) & (lv != tables.group_level[rgc]))
    in_t = h.in_table
    hr = h.host_rid
    hrc = jnp.clip(hr, 0, R - 1)
    users = jnp.zeros(R, i32).at[jnp.where(in_t, hrc, R)].add(1, mode="drop")
    bits["host_ids"] = (jnp.any(in_t & ((hr < 0) | (hr >= R))) | jnp.any(users > 1) | jnp.any(~in_t & persistent)
                        | jnp.any((hr < -1) | (hr >= R)))  # fmt: skip
    bits["free_list"] = jnp.any(h.id_free == (users > 0))
    gu = h.groups_used
    bits["groups_used"] = (gu != jnp.sum(in_t, dtype=i32)) | (gu != jnp.sum(~h.id_free, dtype=i32)) | (gu > R)
    cu = h.clusters_used
    bits["clusters_used"] = (cu != jnp.sum(jnp.where(in_t, tables.group_clusters, 0), dtype=i32)) | (cu > static.max_clusters)
    Q, L = static.max_tasks, static.latency_frames
    qk = (h.q_head + jnp.arange(Q, dtype=i32)) % Q
    ql = jnp.arange(Q) < h.q_size
    nu, nl = h.q_unload_count, h.q_load_count
    units = jnp.sum(jnp.where(jnp.arange(static.max_unloads) < nu[:, None],
                              tables.group_units[jnp.clip(h.q_unload_group, 0, G - 1)], 0), axis=1, dtype=i32)  # fmt: skip
    bits["task_queue"] = ((h.q_head < 0) | (h.q_head >= Q) | (h.q_size < 0) | (h.q_size > Q)
                          | jnp.any((nu < 0) | (nu > static.max_unloads) | (nl < 0) | (nl > static.max_loads))
                          | _out(h.q_unload_group, 0, G) | _out(h.q_load_group, 0, G) | _out(h.q_unload_rid, 0, R)
                          | _out(h.q_load_rid, 0, R) | jnp.any(units != h.q_unload_units))  # fmt: skip
    bits["active_copy"] = ((h.active_count != n) | jnp.any(h.active != s.active) | jnp.any(h.active_pos != pos))
    ema, pe = h.ema, h.pixel_error
    bits["adaptive"] = ~jnp.isfinite(ema) | ~(ema >= 0) | ~jnp.isfinite(pe) | ~(pe >= 0)
    if not static.adaptive_error:
        bits["adaptive"] = bits["adaptive"] | (ema != 0)
    over = (stats["loads_served"] > budgets.loads_per_frame) | (stats["unloads_served"] > budgets.unloads_per_frame)
    over = over | (stats["transfer_units"] > budgets.transfer_units_per_frame) | (stats["geometry_used_units"] > budgets.geometry_units)
    bits["budgets"] = over
    bits["coarse_to_fine"] = stats["orphan_loads"] != 0 if "orphan_loads" in stats else jnp.bool_(False)
    no = jnp.bool_(False)
    bits.update(_traversal_bits(carry, static, stats, arrays, shape, frame, G))
    # The request ring.
    rq = h.requests
    K = rq.frame.shape[0]
    rlive = rq.frame >= 0
    known = functools.reduce(lambda a, b: a | b, ERROR_BITS.values())
    if static.clas is None:
        known = known & ~ERROR_BITS["clas_alloc_failed"]
    latest = frame - 1 - (frame - 1 - jnp.arange(K, dtype=i32)) % K  # each row's last frame (every frame writes one)
    bits["requests"] = (jnp.any(rlive & (rq.frame != latest)) | jnp.any(rq.frame < -1)
                        | _out(rq.load_count, 0, G + 1) | _out(rq.unload_count, 0, R + 1) | _out(rq.load_list, 0, G)
                        | _out(rq.unload_list, 0, G) | jnp.any((rq.error_bits & ~known) != 0) | jnp.any(rq.error_bits < 0)
                        | jnp.any(~rlive & ((rq.load_count != 0) | (rq.unload_count != 0) | (rq.error_bits != 0))))  # fmt: skip
    # The slots and their clock, or the queue's apply frames.
    bits["task_slots"] = no
    bits["apply_frames"] = no
    if h.slots is not None:
        sl = h.slots
        tick = budgets.bandwidth_units if static.async_transfer else i32(1)
        app = sl.applied
        last_q = (h.q_head + h.q_size - 1) % Q
        link_want = jnp.where(h.q_size > 0, sl.q_end[jnp.clip(last_q, 0, Q - 1)], 0)
        bits["task_slots"] = ((jnp.sum(app, dtype=i32) + h.q_size > TASK_SLOTS) | jnp.any(~app & ((sl.done_units != 0) | (sl.done != 0)))
                              | jnp.any(app & ((sl.done < 1) | (sl.done > L * tick) | (sl.applied_at < frame - L)
                                               | (sl.applied_at > frame - 1)))
                              | _out(sl.applied_at, 0, jnp.maximum(frame, 1))
                              | _out(sl.done_units, 0, jnp.sum(jnp.where(persistent, 0, tables.group_units)) + 1)
                              | jnp.any((sl.q_end < 0) | (sl.q_end > sl.link_end)) | (sl.link_end != link_want)
                              | _out(sl.req_due, 0, L * tick + 1) | (sl.last_read < -1) | (sl.last_read > jnp.maximum(frame - 2, -1)))  # fmt: skip
    else:
        af = h.q_apply_frame
        qa = af[qk]
        rising = jnp.any(ql[1:] & (qa[1:] <= qa[:-1])) if Q > 1 else no
        last_q = qa[jnp.clip(h.q_size - 1, 0, Q - 1)]
        la = h.last_apply
        bits["apply_frames"] = (rising | jnp.where(h.q_size > 0, last_q != la, (la < -1) | (la > frame - 1))
                                | _out(af, 0, jnp.maximum(la, 0) + 1))  # fmt: skip
    bits["host_clas"] = _host_clas_bits(s, h, static, frame, L) if h.clas is not None else no
    return sum(jnp.where(bits[name], i32(v), i32(0)) for name, v in INVARIANT_BITS.items())


def _traversal_bits(carry, static, stats, arrays, shape, frame, G) -> dict:
    """`invariant_bits` of what the traversal leaves: its request scratch and lists (with the
    model's `arrays` and `shape`), the transients."""
    s, no, bits = carry.state, jnp.bool_(False), {}
    bits["request_scratch"] = no
    bits["workspace"] = no
    if shape is not None:
        rt = static.runtime
        top = max(rt.node_chunk, rt.node_chunk_small) * shape.max_children
        bits["request_scratch"] = _out(s.request_scratch, 0, top + 1)
    if arrays is not None:
        w = carry.work
        I, N, C = arrays.instance_geometry.shape[0], arrays.node_link.shape[0], arrays.cluster_link.shape[0]
        bits["workspace"] = (_out(w.node_instance, 0, I) | _out(w.node_node, 0, N) | _out(w.group_instance, 0, I)
                             | _out(w.group_group, 0, G) | _out(w.render_instance, 0, I) | _out(w.render_cluster, 0, C))  # fmt: skip
    bits["transients"] = no
    tr = s.transient
    if tr is not None:
        f_ = tr.frames
        bad = (f_ < 0) | (f_ > jnp.minimum(2, frame)) | ((f_ == 0) & (jnp.any(tr.rendered) | jnp.any(tr.changed)))
        bad = bad | ((f_ == 1) & jnp.any(tr.changed != tr.rendered))
        if "rendered_clusters" in stats:
            C = tr.rendered.shape[0]
            rc = carry.work.render_cluster
            m = jnp.arange(rc.shape[0]) < jnp.minimum(stats["rendered_clusters"], rc.shape[0])
            want = jnp.zeros(C, bool).at[jnp.where(m, rc, C)].set(True, mode="drop")
            bad = bad | jnp.any(want != tr.rendered)
        bits["transients"] = bad
    return bits


def _host_clas_bits(s, h, static, frame, L):
    """`invariant_bits`' host CLAS rule: the host's CLAS bookkeeping within its ranges (the
    exact sums are the NumPy check's)."""
    hc, cs = h.clas, static.clas
    dev = s.clas.reserved_blocks
    bad = (dev < cs.initial_blocks) | (dev > hc.reserved_blocks) | (hc.reserved_blocks > cs.max_blocks)
    if cs.growth == "ahead":
        bad = bad | (dev != hc.reserved_blocks)
    af = hc.applied_frame
    rows = jnp.arange(af.shape[0])
    alive = af >= 0
    bad = bad | _out(hc.q_reserved, 0, hc.reserved_blocks + 1) | jnp.any(~alive & ((af != -1) | (hc.applied_loads != 0) | (hc.applied_worst != 0)))
    bad = bad | jnp.any(alive & ((af % (L + 1) != rows) | (af < frame - L - 1) | (af > frame - 1) | (hc.applied_loads < 0)
                                 | (hc.applied_loads > static.max_loads) | (hc.applied_worst < hc.applied_loads)))
    bad = bad | (hc.seen_alloc < 0) | (hc.seen_alloc > cs.max_blocks) | (hc.seen_max_sized_left < 0)
    bad = bad | (hc.seen_max_sized_left > cs.pieces_of(cs.max_blocks))
    if cs.growth == "ahead" and cs.scheme == "allocator":
        bad = bad | (hc.grow_delta < 0) | (hc.grow_delta > cs.pieces_of(hc.reserved_blocks) - cs.pieces_of(cs.initial_blocks))
        bad = bad | (hc.grow_frame < 0) | (hc.grow_frame > jnp.maximum(frame - 1, 0))
    else:
        bad = bad | (hc.grow_delta != 0) | (hc.grow_frame != 0)
    return bad


def _out(x, lo, hi):
    """Whether any entry of x lies outside [lo, hi)."""
    return jnp.any((x < lo) | (x >= hi))
