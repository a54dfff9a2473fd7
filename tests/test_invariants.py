"""`check()` covers every field of the device and host state: one corruption per invariant,
named by the NumPy check and (where the device checks it) by the in-scan bits; `replay` and
`sweep` with `check=True` verify every frame and compile nothing of it when off."""

from __future__ import annotations

import dataclasses
import re

import chex
import jax
import numpy as np
import pytest

import jaxstream as js
from jaxstream.host.invariants import INVARIANT_BITS, INVARIANTS, check_invariants, invariant_bits
from jaxstream.host.streamer import _frame, _replay, _setup, frame_inputs
from stability_scene import CONFIG, FRAMES, moving, scene as make_scene


@pytest.fixture(scope="module")
def run():
    """A Streamer 16 frames into a moving path (active groups, freed and reused ids), checked
    every frame; its carry as NumPy, and the last stats."""
    sc = make_scene()
    st = js.Streamer(sc, CONFIG)
    for cam in moving():
        st.step(cam)
        st.check()
    h = st.history
    assert h["loads_served"].sum() > 10 and h["unloads_served"].sum() > 0
    return st, jax.device_get(st.carry), dict(st._rows[-1])


def _copy(tree):
    return jax.tree_util.tree_map(lambda x: np.array(x, copy=True), tree)


def _with(carry, part: str, **fields):
    """The carry with fields of `state`, `host` or `host.<sub>` replaced."""
    if "." in part:
        top, sub = part.split(".")
        inner = dataclasses.replace(getattr(getattr(carry, top), sub), **fields)
        return dataclasses.replace(carry, **{top: dataclasses.replace(getattr(carry, top), **{sub: inner})})
    return dataclasses.replace(carry, **{part: dataclasses.replace(getattr(carry, part), **fields)})


def _set(a, index, value):
    a = np.array(a, copy=True)
    a[index] = value
    return a


def corruptions(st, c, t):
    """name -> the carry with exactly that invariant's field corrupted."""
    s, h = c.state, c.host
    rg, addr = s.resident_group, s.address
    n = int(s.active_count)
    r_act = int(s.active[0])  # an active resident id
    g_act = int(rg[r_act])
    free_id = int(np.flatnonzero(rg < 0)[0])
    unheld = int(np.flatnonzero(addr < 0)[0])  # a group not resident
    pg = int(np.flatnonzero(t.group_persistent)[0])
    in_t = np.flatnonzero(h.in_table & ~t.group_persistent)
    g1, g2 = int(in_t[0]), int(in_t[1])
    free_slot = int(np.flatnonzero(~h.slots.applied)[0])
    region = int(np.flatnonzero(h.storage.r_block >= 0)[0])
    run_ = int(np.flatnonzero(h.ranges.run_len > 0)[0])
    frame = int(s.frame)
    return {
        "frame": _with(c, "state", frame=np.int32(-5)),
        "address_range": _with(c, "state", address=_set(addr, unheld, -(frame + 10))),
        "address_table": _with(c, "state", address=_set(addr, unheld, r_act)),
        "resident_table": _with(c, "state", resident_group=_set(rg, free_id, unheld)),
        "resident_ids_unique": _with(c, "state", resident_group=_set(rg, free_id, g_act)),
        "active_list": _with(c, "state", resident_active_pos=_set(s.resident_active_pos, r_act, n + 1)),
        "persistent_resident": _with(c, "state", address=_set(addr, pg, -1)),
        "resident_count": _with(c, "state", active_count=np.int32(n - 1)),
        "age_range": _with(c, "state", resident_age=_set(s.resident_age, r_act, 65536)),
        "level": _with(c, "state", resident_level=_set(s.resident_level, r_act, s.resident_level[r_act] + 1)),
        "host_ids": _with(c, "host", host_rid=_set(h.host_rid, g1, h.host_rid[g2])),
        "free_list": _with(c, "host", id_free=_set(h.id_free, h.host_rid[g1], True)),
        "groups_used": _with(c, "host", groups_used=np.int32(h.groups_used + 1)),
        "clusters_used": _with(c, "host", clusters_used=np.int32(h.clusters_used + 1)),
        "storage_used": _with(c, "host", storage_units=np.int32(h.storage_units + 1)),
        "task_queue": _with(c, "host", q_size=np.int32(CONFIG.max_tasks + 1)),
        "task_slots": _with(c, "host.slots", done_units=_set(h.slots.done_units, free_slot, 7)),
        "requests": _with(c, "host.requests", load_count=_set(h.requests.load_count, 0, -1)),
        "device_host": _with(c, "host", host_rid=_set(_set(h.host_rid, g1, h.host_rid[g2]), g2, h.host_rid[g1])),
        "adaptive": _with(c, "host", ema=np.float32(np.nan)),
        "storage_blocks": _with(c, "host.storage", r_size=_set(h.storage.r_size, region, h.storage.r_size[region] + 1)),
        "cluster_ranges": _with(c, "host.ranges", run_len=_set(h.ranges.run_len, run_, h.ranges.run_len[run_] + 1)),
    }


def test_check_names_each_corrupted_field(run):
    st, good, last = run
    t = jax.device_get(st.tables)
    check_invariants(st.scene, good, st.tables, st.static, st.budgets, last)  # the real state holds
    bits_fn = jax.jit(lambda c, stats: invariant_bits(c, st.tables, st.static, st.budgets, stats))
    raw = {k: np.int32(0) for k in ("loads_served", "unloads_served", "transfer_units", "geometry_units")}
    assert int(bits_fn(good, raw)) == 0
    bad_carries = corruptions(st, _copy(good), t)
    # Every invariant has its corruption ("clas": test_clas.py, on a CLAS streamer; "budgets": below).
    assert set(bad_carries) | {"clas", "budgets"} == set(INVARIANTS)
    for name, bad in bad_carries.items():
        with pytest.raises(js.StreamingError, match=rf"invariant broken: (.*; )?{name}: ") as e:
            check_invariants(st.scene, bad, st.tables, st.static, st.budgets, last)
        assert str(e.value).count(":") >= 2, name
        if name in INVARIANT_BITS:  # the device's check names it too
            got = int(bits_fn(bad, raw))
            assert got & INVARIANT_BITS[name], (name, got)


def test_check_names_a_frame_over_its_budgets(run):
    st, good, last = run
    over = dict(last, loads_served=int(st.budgets.loads_per_frame) + 1)
    with pytest.raises(js.StreamingError, match="budgets: "):
        check_invariants(st.scene, good, st.tables, st.static, st.budgets, over)


def test_replay_checks_every_frame(run):
    """(sweep(check=True) runs in tests/test_stability.py, on the capacities one below.)"""
    st, _, _ = run
    sc, cams = st.scene, moving()
    checked = js.replay(sc, CONFIG, cams, check=True)
    assert set(checked) == set(st.history)
    chex.assert_trees_all_equal(checked, st.history)  # replay (checked) == stepping
    # A corruption that persists (the host never recounts its groups) is seen in the scan,
    # from its first frame on, and named.
    s = _setup(sc, CONFIG)
    bad = _with(jax.device_get(s.carry), "host", groups_used=np.int32(int(s.carry.host.groups_used) + 1))
    inputs = frame_inputs(cams, 1.0, CONFIG)
    _, raw = _replay(s.arrays, s.tables, bad, inputs, s.budgets, s.static, s.shape, check=True)
    bits = np.asarray(raw["invariant_bits"])
    assert np.all(bits & INVARIANT_BITS["groups_used"])
    from jaxstream.host.streamer import _verify

    with pytest.raises(js.StreamingError, match=r"frame 0: invariant broken: groups_used .*\(16 frames"):
        _verify(jax.device_get(raw))


def test_check_off_compiles_nothing_of_it():
    """replay(check=False) lowers to exactly the plain scan of `_frame`; check=True adds."""
    sc = make_scene()
    s = _setup(sc, CONFIG)
    inputs = frame_inputs(moving(), 1.0, CONFIG)
    args = (s.arrays, s.tables, s.carry, inputs, s.budgets)

    def plain(arrays, tables, carry, inputs, budgets, static, shape):
        return jax.lax.scan(lambda c, i: _frame(arrays, tables, c, i, budgets, static, shape), carry, inputs)

    def text(fn, **kw):
        t = fn.lower(*args, static=s.static, shape=s.shape, **kw).as_text()
        return re.sub(r"@[\w.]+|jit_\w+|loc\(.*?\)|#loc\d*", "", t)  # names and locations only

    off = text(_replay, check=False)
    want = text(jax.jit(plain, static_argnames=("static", "shape")))
    assert off == want
    on = text(_replay, check=True)
    assert len(on) > len(off)
    assert FRAMES == inputs.eye.shape[0]
