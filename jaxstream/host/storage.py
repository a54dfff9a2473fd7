"""The sample's geometry storage and cluster ids in the host plan (docs/streaming_model.md).

Two optional sub-trees of `HostState`, each present only when its model is configured
(`StreamingConfig.storage_model="blocks"`, `cluster_ids="ranges"`); with the exact-sum
accounting ("sum", "count") they are None and nothing of this module is traced.

`BlockStorage` is the sample's sub-allocator of group storage: blocks of `block_units`
(128 MiB, or the whole budget when it is smaller), each an offset allocator with
size classes of 3 mantissa bits, a counter of requested units that refused requests raise
too. It is written here over fixed-size tables, vectorised:

- free regions in a table of F slots (block, offset, size, stamp; block -1 = empty slot);
  `stamp` orders insertions into a bin (a bin's list is LIFO: its head is the region of
  that bin with the largest stamp);
- blocks in a table of `MAX_BLOCKS` slots: `created` (-1 = not live; the block list is the
  live blocks by `created`, largest first) and `freed` (when the slot was last destroyed:
  a new block takes the most recently destroyed slot, else the lowest never used);
- a load's search: among regions whose size rounded down to a bin is at least the request
  rounded up, the live block first in the list, in it the lowest bin, in it the largest
  stamp (one pass of masked reductions over F);
- the frees of a frame in one batch: the free regions and the freed allocations sorted by
  address and coalesced into maximal runs; a run touched by frees gets the stamp of its last
  free (what freeing one at a time gives: each merge re-inserts at its bin's head), others
  keep theirs; blocks emptied by the batch are destroyed, except the one emptied last when
  that would leave no live block.

`ClusterRanges` is the sample's pool of cluster ids: free runs (start, length) in a table of
K slots; a group of n clusters takes the first n ids of the lowest run that has n below the
cluster budget; the unloads of a task give their ranges back after its loads, coalescing.

jaxstream/reference/offset_allocator.py is the oracle: the same rules as linked lists, bit
masks and sorted lists, one operation at a time.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..runtime.streaming import MAX_BLOCKS, SAMPLE_BLOCK_UNITS
from ..runtime.types import pytree_dataclass

__all__ = [
    "MAX_BLOCKS",
    "SAMPLE_BLOCK_UNITS",
    "BlockStorage",
    "ClusterRanges",
    "bin_round_down",
    "bin_round_up",
    "init_block_storage",
    "init_cluster_ranges",
    "storage_begin",
    "storage_free_batch",
    "storage_find",
    "storage_commit",
    "storage_max_units",
    "ranges_find",
    "ranges_take",
    "ranges_release",
    "check_storage",
]

_BIG = np.int32(np.iinfo(np.int32).max)


@pytree_dataclass
class BlockStorage:
    """The sub-allocator's state (F region slots, B = MAX_BLOCKS, R resident ids, Q queued
    tasks, L + 1 free slots, U = max_unloads).

      r_block, r_off, r_size, r_stamp (F,) int32  free regions (r_block -1: empty slot)
      b_created, b_freed (B,) int32  block slots (see the module doc)
      block_units ()  int32  block size, fixed by the first frame's budget (0 before it)
      requested   ()  int32  the sample's allocated size: refused requests raise it too
      stamp       ()  int32  the last stamp given
      a_block, a_off (R,) int32  the allocation of the group holding each resident id
      q_block, q_off (Q, U) int32  the allocations of each queued task's unloads
      f_block, f_off, f_size (L + 1, U) int32  those of applied tasks, freed on completion
    """

    r_block: jax.Array
    r_off: jax.Array
    r_size: jax.Array
    r_stamp: jax.Array
    b_created: jax.Array
    b_freed: jax.Array
    block_units: jax.Array
    requested: jax.Array
    stamp: jax.Array
    a_block: jax.Array
    a_off: jax.Array
    q_block: jax.Array
    q_off: jax.Array
    f_block: jax.Array
    f_off: jax.Array
    f_size: jax.Array


@pytree_dataclass
class ClusterRanges:
    """Free cluster ids as runs (K slots; length 0: empty slot), and the first cluster id of
    the group holding each resident id (persistent groups, ids 0..P-1, hold the first ids)."""

    run_start: jax.Array
    run_len: jax.Array
    a_first: jax.Array


def init_block_storage(F: int, R: int, Q: int, L: int, U: int) -> BlockStorage:
    zi = lambda *s: jnp.zeros(s, jnp.int32)  # noqa: E731
    return BlockStorage(
        r_block=jnp.full(F, -1, jnp.int32),
        r_off=zi(F),
        r_size=zi(F),
        r_stamp=zi(F),
        b_created=jnp.full(MAX_BLOCKS, -1, jnp.int32),
        b_freed=jnp.full(MAX_BLOCKS, -1, jnp.int32),
        block_units=jnp.int32(0),
        requested=jnp.int32(0),
        stamp=jnp.int32(0),
        a_block=zi(R),
        a_off=zi(R),
        q_block=zi(Q, U),
        q_off=zi(Q, U),
        f_block=zi(L + 1, U),
        f_off=zi(L + 1, U),
        f_size=zi(L + 1, U),
    )


def init_cluster_ranges(K: int, R: int, capacity: int, persistent_clusters: np.ndarray):
    """The persistent groups (resident ids 0..P-1, their cluster counts given in that order)
    take the first ids; one free run after them."""
    counts = np.asarray(persistent_clusters, np.int64)
    first = np.zeros(R, np.int32)
    first[: counts.size] = np.cumsum(counts) - counts
    taken = int(counts.sum())
    start = np.zeros(K, np.int32)
    length = np.zeros(K, np.int32)
    start[0], length[0] = taken, max(0, capacity - taken)
    return ClusterRanges(run_start=jnp.asarray(start), run_len=jnp.asarray(length), a_first=jnp.asarray(first))


# ----------------------------------------------------------------------------- size classes


def bin_round_down(size):
    """The bin of a free region of `size` units: the largest bin size at or below it."""
    s = jnp.maximum(jnp.asarray(size, jnp.int32), 1)
    shift = jnp.maximum(31 - jax.lax.clz(s) - 3, 0)
    normal = ((shift + 1) << 3) | ((s >> shift) & 7)
    return jnp.where(s < 8, s, normal)


def bin_round_up(size):
    """The first bin a request of `size` units searches: the smallest bin size at or above it."""
    s = jnp.maximum(jnp.asarray(size, jnp.int32), 1)
    shift = jnp.maximum(31 - jax.lax.clz(s) - 3, 0)
    inexact = (s & ((1 << shift) - 1)) != 0
    return bin_round_down(s) + jnp.where((s >= 8) & inexact, 1, 0)


# ----------------------------------------------------------------------------- block storage


def storage_max_units(st: BlockStorage, budget) -> jax.Array:
    """Block bytes the budget allows, in units: whole blocks (the sample's `maxDataBytes`)."""
    bu = jnp.maximum(st.block_units, 1)
    return (budget // bu) * bu


def _max_blocks(st: BlockStorage, budget):
    bu = jnp.maximum(st.block_units, 1)
    return jnp.minimum(MAX_BLOCKS, (budget + bu - 1) // bu)


def storage_begin(st: BlockStorage, budget) -> BlockStorage:
    """The first frame fixes the block size and makes block 0 (the sample keeps one block
    from its start); later frames change nothing."""
    first = st.block_units == 0
    bu = jnp.where(first, jnp.clip(budget, 1, SAMPLE_BLOCK_UNITS), st.block_units)
    return dataclasses.replace(
        st,
        block_units=bu,
        b_created=st.b_created.at[0].set(jnp.where(first, 0, st.b_created[0])),
        r_block=st.r_block.at[0].set(jnp.where(first, 0, st.r_block[0])),
        r_off=st.r_off.at[0].set(jnp.where(first, 0, st.r_off[0])),
        r_size=st.r_size.at[0].set(jnp.where(first, bu, st.r_size[0])),
        r_stamp=st.r_stamp.at[0].set(jnp.where(first, 0, st.r_stamp[0])),
    )


def storage_free_batch(st: BlockStorage, blk, off, size, valid) -> BlockStorage:
    """Free the valid allocations (block, offset, size), in their order (see the module doc)."""
    F = st.r_block.shape[0]
    E = blk.shape[0]
    N = F + E
    B = MAX_BLOCKS
    valid = valid & (size > 0)
    rank = jnp.cumsum(valid.astype(jnp.int32)) - 1
    n_free = jnp.sum(valid, dtype=jnp.int32)
    has = st.r_block >= 0
    key_b = jnp.concatenate([jnp.where(has, st.r_block, B), jnp.where(valid, blk, B)])
    start = jnp.concatenate([st.r_off, off])
    end = start + jnp.concatenate([st.r_size, size])
    freed = jnp.concatenate([jnp.zeros(F, jnp.int32), valid.astype(jnp.int32)])
    order_k = jnp.concatenate([jnp.full(F, -1, jnp.int32), jnp.where(valid, rank, -1)])
    stamp_in = jnp.concatenate([st.r_stamp, jnp.full(E, -1, jnp.int32)])
    sb, ss, si = jax.lax.sort((key_b, start, jnp.arange(N, dtype=jnp.int32)), num_keys=2)
    se, sf, sk, sst = end[si], freed[si], order_k[si], stamp_in[si]
    ok = sb < B
    i = jnp.arange(N)
    joins = (i > 0) & (jnp.roll(sb, 1) == sb) & (jnp.roll(se, 1) == ss)
    new = ok & ~joins
    run = jnp.cumsum(new.astype(jnp.int32)) - 1
    head = jnp.where(new, run, N)
    member = jnp.where(ok, run, N)
    run_block = jnp.full(N, -1, jnp.int32).at[head].set(sb, mode="drop")
    run_start = jnp.zeros(N, jnp.int32).at[head].set(ss, mode="drop")
    run_end = jnp.zeros(N, jnp.int32).at[member].max(se, mode="drop")
    touched = jnp.zeros(N, jnp.int32).at[member].max(sf, mode="drop") > 0
    last_k = jnp.full(N, -1, jnp.int32).at[member].max(sk, mode="drop")
    old_stamp = jnp.full(N, -1, jnp.int32).at[member].max(sst, mode="drop")
    run_stamp = jnp.where(touched, st.stamp + 1 + last_k, old_stamp)
    # Blocks the batch emptied: destroyed, unless that leaves none (then the last one stays).
    whole = (run_block >= 0) & touched & (run_start == 0) & (run_end == st.block_units)
    live = jnp.sum(st.b_created >= 0, dtype=jnp.int32)
    last_whole = jnp.max(jnp.where(whole, last_k, -1))
    keep = (jnp.sum(whole, dtype=jnp.int32) == live) & (last_k == last_whole)
    destroy = whole & ~keep
    gone = jnp.where(destroy, run_block, B)
    run_block = jnp.where(destroy, -1, run_block)
    return dataclasses.replace(
        st,
        r_block=run_block[:F],
        r_off=run_start[:F],
        r_size=(run_end - run_start)[:F],
        r_stamp=run_stamp[:F],
        b_created=st.b_created.at[gone].set(-1, mode="drop"),
        b_freed=st.b_freed.at[gone].set(st.stamp + 1 + last_k, mode="drop"),
        requested=st.requested - jnp.sum(jnp.where(valid, size, 0), dtype=jnp.int32),
        stamp=st.stamp + n_free,
    )


def storage_find(st: BlockStorage, units, budget):
    """The sample's checks for a request of `units` (read only).

    Returns (ok, found, region, sum_ok): `ok` the request would be stored; `found` a free
    region of a live block takes it (`region` its slot), else a new block would; `sum_ok`
    it passes the sum check (and so raises `requested` whether or not the blocks take it)."""
    sum_ok = st.requested + units <= budget
    has = st.r_block >= 0
    bins = bin_round_down(st.r_size)
    fits = has & (bins >= bin_round_up(units))
    created = st.b_created[jnp.maximum(st.r_block, 0)]
    first_block = jnp.max(jnp.where(fits, created, -1))
    in_block = fits & (created == first_block)
    low = jnp.min(jnp.where(in_block, bins, _BIG))
    pick = in_block & (bins == low)
    region = jnp.argmax(jnp.where(pick, st.r_stamp, -1)).astype(jnp.int32)
    found = jnp.any(fits)
    live = jnp.sum(st.b_created >= 0, dtype=jnp.int32)
    room = found | (live < _max_blocks(st, budget))
    ok = sum_ok & (units < st.block_units) & room
    return ok, found, region, sum_ok


def storage_commit(st: BlockStorage, rid, units, found, region, ok, sum_ok, serve) -> BlockStorage:
    """What a request does, given `storage_find`'s answer and whether the load is served
    (with resident id `rid`).

    Served: the region shrinks from its front (a new stamp; gone when used up), or a new
    block is made with the rest of it as a region, and the resident id records the allocation.
    Stored but not served (another check refused the load): the sample allocates and frees
    at once, which puts the region back whole at its bin's head (a new stamp); a block made
    for it would be destroyed again at once (no change). Refused by the blocks: `requested`
    keeps the units (the sample's counter does)."""
    t = st.stamp + 1
    take = serve & found
    make = serve & ~found
    refresh = ok & ~serve & found
    i = region
    rest = st.r_size[i] - units
    r_block = st.r_block.at[i].set(jnp.where(take & (rest == 0), -1, st.r_block[i]))
    r_off = st.r_off.at[i].set(jnp.where(take, st.r_off[i] + units, st.r_off[i]))
    r_size = st.r_size.at[i].set(jnp.where(take, rest, st.r_size[i]))
    r_stamp = st.r_stamp.at[i].set(jnp.where(take | refresh, t, st.r_stamp[i]))
    # a new block: the most recently destroyed slot, else the lowest never used
    idle = st.b_created < 0
    reuse = idle & (st.b_freed >= 0)
    slot = jnp.where(
        jnp.any(reuse), jnp.argmax(jnp.where(reuse, st.b_freed, -1)), jnp.argmax(idle & (st.b_freed < 0))
    ).astype(jnp.int32)
    k = jnp.argmax(r_block < 0)
    r_block = r_block.at[k].set(jnp.where(make, slot, r_block[k]))
    r_off = r_off.at[k].set(jnp.where(make, units, r_off[k]))
    r_size = r_size.at[k].set(jnp.where(make, st.block_units - units, r_size[k]))
    r_stamp = r_stamp.at[k].set(jnp.where(make, t, r_stamp[k]))
    b_created = st.b_created.at[slot].set(jnp.where(make, t, st.b_created[slot]))
    at = jnp.where(serve, rid, st.a_block.shape[0])  # dropped unless served
    a_block = st.a_block.at[at].set(jnp.where(found, st.r_block[i], slot), mode="drop")
    a_off = st.a_off.at[at].set(jnp.where(found, st.r_off[i], 0), mode="drop")
    keeps = sum_ok & ~(ok & ~serve)
    return dataclasses.replace(
        st,
        r_block=r_block,
        r_off=r_off,
        r_size=r_size,
        r_stamp=r_stamp,
        b_created=b_created,
        a_block=a_block,
        a_off=a_off,
        requested=st.requested + jnp.where(keeps, units, 0),
        stamp=t,
    )


# ----------------------------------------------------------------------------- cluster ranges


def ranges_find(rs: ClusterRanges, n, limit):
    """Whether some free run holds n ids below `limit`, and the lowest such run's slot."""
    usable = jnp.minimum(rs.run_start + rs.run_len, limit) - rs.run_start
    fits = (rs.run_len > 0) & (usable >= n)
    slot = jnp.argmin(jnp.where(fits, rs.run_start, _BIG)).astype(jnp.int32)
    return jnp.any(fits), slot


def ranges_take(rs: ClusterRanges, rid, slot, n, serve) -> ClusterRanges:
    """A served load (resident id `rid`) takes the first n ids of run `slot`."""
    s = jnp.where(serve, n, 0)
    at = jnp.where(serve, rid, rs.a_first.shape[0])
    return dataclasses.replace(
        rs,
        run_start=rs.run_start.at[slot].add(s),
        run_len=rs.run_len.at[slot].add(-s),
        a_first=rs.a_first.at[at].set(rs.run_start[slot], mode="drop"),
    )


def ranges_release(rs: ClusterRanges, first, n, valid) -> ClusterRanges:
    """Give the valid ranges back (they are used, so disjoint from the free runs) and
    coalesce: all runs sorted by start, touching ones merged."""
    K = rs.run_start.shape[0]
    N = K + first.shape[0]
    live = jnp.concatenate([rs.run_len > 0, valid & (n > 0)])
    start = jnp.concatenate([rs.run_start, first])
    end = start + jnp.concatenate([rs.run_len, n])
    key = jnp.where(live, start, _BIG)
    ks, se = jax.lax.sort((key, end), num_keys=1)
    ok = ks < _BIG
    i = jnp.arange(N)
    new = ok & ~((i > 0) & (jnp.roll(se, 1) == ks))
    run = jnp.cumsum(new.astype(jnp.int32)) - 1
    run_start = jnp.zeros(N, jnp.int32).at[jnp.where(new, run, N)].set(ks, mode="drop")
    run_end = jnp.zeros(N, jnp.int32).at[jnp.where(ok, run, N)].max(se, mode="drop")
    return dataclasses.replace(rs, run_start=run_start[:K], run_len=(run_end - run_start)[:K])


# ----------------------------------------------------------------------------- invariants


def check_storage(st, in_table, host_rid, persistent, units, queued_unloads, pending_frees, fail) -> None:
    """NumPy checks on host copies: free regions and live allocations tile every live block
    exactly, no two free regions touch, each allocation lies in a live block; `requested`
    is at least the live allocations. `queued_unloads` / `pending_frees`: lists of
    (block, offset, size) still held by tasks."""
    bu = int(st.block_units)
    if bu == 0:
        return
    live = np.flatnonzero(np.asarray(st.b_created) >= 0)
    if live.size == 0:
        fail("storage: no live block")
    spans = {int(b): [] for b in live}
    has = np.asarray(st.r_block) >= 0
    for b, o, s in zip(np.asarray(st.r_block)[has], np.asarray(st.r_off)[has], np.asarray(st.r_size)[has]):
        if int(b) not in spans or s <= 0:
            fail("storage: a free region outside a live block, or empty")
        spans[int(b)].append((int(o), int(o) + int(s), True))
    g = np.flatnonzero(np.asarray(in_table) & ~np.asarray(persistent))
    allocs = [(int(st.a_block[host_rid[x]]), int(st.a_off[host_rid[x]]), int(units[x])) for x in g]
    allocs += list(queued_unloads) + list(pending_frees)
    for b, o, s in allocs:
        if b not in spans:
            fail("storage: an allocation lies in a block that is not live")
        spans[b].append((o, o + s, False))
    for b, items in spans.items():
        items.sort()
        pos, prev_free = 0, False
        for o, e, is_free in items:
            if o != pos:
                fail(f"storage: block {b} has a gap or an overlap at unit {pos}")
            if is_free and prev_free:
                fail(f"storage: two free regions touch in block {b}")
            pos, prev_free = e, is_free
        if pos != bu:
            fail(f"storage: block {b} is not covered to its end")
    if int(st.requested) < sum(s for _, _, s in allocs):
        fail("storage: requested units below the live allocations")
