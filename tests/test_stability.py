"""Hard cases of the whole streaming loop stay numerically stable, and `check()` covers every
field of the state (docs/reliability.md).

Every case runs a `Streamer` with `check()` every frame and `replay(..., check=True)` (the
in-scan invariant bits), and asserts: no NaN or inf in any statistic, every invariant, replay
equal to stepping, and with unlimited budgets convergence to the all-resident cut of the
NumPy traversal (`select_clusters`). One scene shape and one configuration throughout
(`stability_scene`): transforms, cameras and budgets are traced, so nothing recompiles.

The invariants (last part): one corruption per invariant, named by the NumPy check and (where
the device checks it) by the in-scan bits; `replay` with `check=True` verifies every frame
and compiles nothing of it when off. (In this file so that every test shares its compiles.)
"""

from __future__ import annotations

import dataclasses
import math
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

import jaxstream as js
from jaxstream.host import storage as S
from jaxstream.host.invariants import (FRAME_LIMIT, INVARIANT_BITS, INVARIANTS, COVERAGE, check_invariants,
                                       coverage_of, invariant_bits)
from jaxstream.host.drivers import raise_on_invariant_bits, replay_jit, setup
from jaxstream.host.step import frame_inputs, step
from jaxstream.lod import LodConfig, build_lod, select_clusters
from jaxstream.lod import procedural as P
from jaxstream.runtime.streaming import AGE_MAX
from stability_scene import CONFIG, FRAMES, INSTANCES, RT, moving, placements, scene as make_scene

f32 = np.float32


def finite_stats(h: dict) -> None:
    chex.assert_tree_all_finite({k: np.asarray(v, np.float64) for k, v in h.items()})


def stream(sc, cams, budgets=None, pixel_error=1.0, **kw) -> js.Streamer:
    """Step `cams` with check() every frame; replay(check=True) must equal the stepping."""
    st = js.Streamer(sc, CONFIG, budgets, **kw)
    for cam in cams:
        st.step(cam, pixel_error)
        st.check()
    finite_stats(st.history)
    if kw.get("start_frame", 0) == 0 and len(cams) == FRAMES:
        replayed = js.replay(sc, CONFIG, cams, pixel_error=pixel_error, budgets=budgets, check=True)
        chex.assert_trees_all_equal(replayed, st.history)
    return st


def cut_of(sc, cam, pixel_error=1.0) -> list:
    """The all-resident cut of each instance (NumPy), with the streaming's float32 threshold."""
    thr = f32(f32(cam.threshold(1.0)) * f32(pixel_error))
    return [select_clusters(sc.assets[int(sc.instance_geometry[i])], cam.position, thr,
                            sc.instance_transforms[i], cam.near) for i in range(sc.num_instances)]  # fmt: skip


def converges(sc, cam, st=None, pixel_error=1.0) -> int:
    """Unlimited budgets, a still camera: the streamed cut reaches the all-resident one within
    (latency + 1) x levels frames (each frame reveals one more level) and stays. Returns the
    frames it took."""
    st = st or js.Streamer(sc, CONFIG)
    want = cut_of(sc, cam, pixel_error)
    levels = max(a.num_levels for a in sc.assets)
    bound = (CONFIG.latency_frames + 1) * levels + 2
    for f in range(bound + 3):
        st.step(cam, pixel_error)
        st.check()
        got = st.rendered()
        same = all(np.array_equal(got.for_instance(i), want[i]) for i in range(sc.num_instances))
        if same and f >= 1 and st.history["forced_clusters"][-1] == 0:
            for _ in range(2):  # it stays
                st.step(cam, pixel_error)
                assert all(np.array_equal(st.rendered().for_instance(i), want[i]) for i in range(sc.num_instances))
            finite_stats(st.history)
            return f
    raise AssertionError(f"no convergence to the all-resident cut in {bound} frames")


def still_camera(center, scale, dist=4.0, **kw):
    c = np.asarray(center, np.float64)
    kw.setdefault("near", 0.01 * scale)
    return js.Camera(eye=tuple(c + scale * np.array([0.3 * dist, 0.4 * dist, dist])), target=tuple(c), **kw)


# ------------------------------------------------------------------ geometry and placement

ROT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
PLACEMENTS = {
    "scale 1e-6": (1e-6, (0.0, 0.0, 0.0), None),
    "scale 1e6": (1e6, (0.0, 0.0, 0.0), None),
    "offset 1e7": (1.0, (1e7, -1e7, 1e7), None),
    "offset 1e7, scale 1e3": (1e3, (1e7, 1e7, -1e7), None),
    "offset 1e4, scale 1e-3": (1e-3, (1e4, 0.0, 0.0), None),
    "non-uniform 1e3 : 1 : 1e-3": (1.0, (0.0, 0.0, 0.0), np.diag([1e3, 1.0, 1e-3])),
    "mirrored (x)": (1.0, (0.0, 0.0, 0.0), np.diag([-1.0, 1.0, 1.0])),
    "mirrored and rotated": (2.0, (5.0, 0.0, 0.0), 2.0 * ROT @ np.diag([1.0, -1.0, 1.0])),
    "nearly flat (one axis 1e-5)": (1.0, (0.0, 0.0, 0.0), np.diag([1.0, 1.0, 1e-5])),
}


def test_a_flattened_transform_is_refused():
    """One axis 0: the scene refuses the singular transform with a clear error."""
    with pytest.raises(ValueError, match="instance 0's transform has a singular 3x3 part"):
        make_scene(placements(1.0, linear=np.diag([1.0, 1.0, 0.0])))


@pytest.mark.parametrize("name", list(PLACEMENTS))
def test_placements(name):
    scale, offset, linear = PLACEMENTS[name]
    sc = make_scene(placements(scale, offset, linear))
    h = stream(sc, moving(center=offset, scale=scale)).history
    assert h["loads_served"].sum() > 0
    converges(sc, still_camera(offset, scale))


@pytest.mark.parametrize("object_scale", [1e-6, 1e6])
def test_object_scales(object_scale):
    """The asset itself built at 1e-6 and 1e6 (errors and spheres scale with it)."""
    sc = make_scene(placements(object_scale, linear=np.eye(3)), object_scale=object_scale)
    h = stream(sc, moving(scale=object_scale)).history
    assert h["loads_served"].sum() > 0
    converges(sc, still_camera((0, 0, 0), object_scale))


def sliver_mesh():
    """The demo mesh with slivers: every 7th triangle squashed to a needle (two corners a
    1e-7 apart), every 11th degenerate (a repeated index), and a zero-area fan on top."""
    v, f = P.demo_mesh(1200)
    v, f = v.copy(), f.copy()
    for k in range(0, len(f), 7):
        v[f[k, 1]] = v[f[k, 0]] + 1e-7
    f[::11, 2] = f[::11, 0]
    base = len(v)
    v = np.concatenate([v, [[0.0, 3.0, 0.0], [1.0, 3.0, 0.0], [2.0, 3.0, 0.0], [3.0, 3.0, 0.0]]])
    f = np.concatenate([f, [[base, base + 1, base + 2], [base, base + 2, base + 3]]])
    return v, f


def test_slivers_and_degenerate_triangles():
    a = build_lod(*sliver_mesh(), LodConfig(cluster_triangles=16, group_clusters=8))
    sc = js.Scene([a], np.zeros(1, np.int32), placements(1.0)[:1].astype(np.float32))
    st = js.Streamer(sc, CONFIG)
    for cam in moving():
        st.step(cam)
        st.check()
    finite_stats(st.history)
    converges(sc, still_camera((0, 0, 0), 1.0))


def tie_pixel_error(sc, cam):
    """A pixel error whose float32 threshold lies exactly at one group's value e * s / d
    (lhs == threshold * distance in the traversal's float32 order), with the group: found by
    stepping ulps around the quotient."""
    a, t = sc.assets[0], sc.instance_transforms[0]
    s = f32(np.max(np.linalg.norm(t[:, :3].astype(f32), axis=0)))
    ps = f32(cam.threshold(1.0))
    for g in np.argsort(-a.group_error)[1:]:
        sph, e = a.group_sphere[g].astype(f32), f32(a.group_error[g])
        c = ((t[:, 0] * sph[0] + t[:, 1] * sph[1]) + t[:, 2] * sph[2]) + t[:, 3]
        d = cam.position.astype(f32) - c.astype(f32)
        dist = np.maximum(f32(cam.near), np.sqrt((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2]) - sph[3] * s)
        lhs = np.minimum(e * s, f32(3.4e38))
        for k in range(-8, 9):
            thr = np.nextafter(f32(lhs / dist), f32(np.inf * np.sign(k)), dtype=f32) if k else f32(lhs / dist)
            for _ in range(abs(k) - 1):
                thr = np.nextafter(thr, f32(np.inf * np.sign(k)), dtype=f32)
            if f32(thr * dist) != lhs:
                continue
            pe = f32(thr / ps)
            for j in range(-8, 9):
                cand = f32(pe + f32(j) * np.spacing(pe))
                if f32(ps * cand) == thr:
                    return float(cand), int(g)
    return None, None


def test_ties_a_threshold_exactly_at_a_groups_value():
    sc = make_scene()
    cam = still_camera((0, 0, 0), 1.0, dist=2.0)
    pe, g = tie_pixel_error(sc, cam)
    assert pe is not None, "no exact tie found"
    up = float(np.nextafter(f32(pe), f32(np.inf), dtype=f32))
    for p in (pe, up):  # at the tie (the group passes: >=), and one ulp above
        stream(sc, [cam] * FRAMES, pixel_error=p)
        converges(sc, cam, pixel_error=p)


# ------------------------------------------------------------------ the camera


def test_camera_inside_on_a_sphere_and_at_the_near_plane():
    sc = make_scene()
    a = sc.assets[0]
    root = a.node_sphere[0].astype(np.float64)
    world = placements()[1, :, 3] + root[:3]  # the middle instance (identity rotation)
    inside = js.Camera(eye=tuple(world + [0.01, 0.02, 0.0]), target=tuple(world + [1.0, 0.0, 0.0]))
    on_sphere = js.Camera(eye=tuple(world + [0.0, 0.0, root[3]]), target=tuple(world))
    # The near plane exactly at the root sphere's distance: the metric's clamp and the
    # distance coincide.
    eye = world + [0.0, 0.0, 2.0 * root[3]]
    at_near = js.Camera(eye=tuple(eye), target=tuple(world), near=float(f32(2.0 * root[3] - root[3])))
    for cam in (inside, on_sphere, at_near):
        st = stream(sc, [cam] * FRAMES)
        assert st.history["rendered_clusters"].min() > 0
        converges(sc, cam)


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(eye=(np.nan, 0, 1)), "eye must be finite"),
        (dict(eye=(0, np.inf, 1)), "eye must be finite"),
        (dict(target=(0, 0, -np.inf)), "target must be finite"),
        (dict(up=(np.nan, 1, 0)), "up must be finite"),
        (dict(up=(0, 0, 0)), "up must not be the zero vector"),
        (dict(eye=(1, 2, 3), target=(1, 2, 3)), "eye and target must differ"),
        (dict(near=0.0), "near must be a positive"),
        (dict(near=np.nan), "near must be a positive"),
        (dict(fov_y_degrees=np.nan), "fov_y_degrees"),
    ],
)
def test_bad_camera_vectors_are_refused_before_any_work(kw, message):
    base = dict(eye=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=message):
        js.Camera(**dict(base, **kw))


def test_bad_pixel_errors_are_refused_before_any_work():
    sc = make_scene()
    cam = still_camera((0, 0, 0), 1.0)
    st = js.Streamer(sc, CONFIG)
    for bad in (np.nan, -1.0, np.inf, 0.0):
        with pytest.raises(ValueError, match="pixel_error must be a finite number > 0"):
            st.step(cam, bad)
        with pytest.raises(ValueError, match="pixel_error"):
            js.replay(sc, CONFIG, [cam], pixel_error=bad)
    assert st.history == {} and int(st.state.frame) == 0  # nothing ran
    st.step(cam, 1e-6)  # a tiny one is fine: nearly the finest detail everywhere
    finite_stats(st.history)


# ------------------------------------------------------------------ counters and capacities


def test_start_frame_near_the_int32_limit():
    sc = make_scene()
    cams = moving()
    last = FRAME_LIMIT - CONFIG.latency_frames - 2
    st = stream(sc, cams, start_frame=last - FRAMES + 1)
    base = stream(sc, cams)
    h, b = st.history, base.history
    assert h["frame"][-1] == last
    # The frame number changes nothing but itself (every load list fits, so the chunk order's
    # frame hash decides nothing here).
    for k in b:
        if k != "frame":
            assert np.array_equal(h[k], b[k]), k
    with pytest.raises(js.StreamingError, match="int32 frame counter"):
        st.step(cams[0])
    with pytest.raises(js.StreamingError, match="int32 frame counter"):
        js.Streamer(sc, CONFIG, start_frame=last + 1)


def test_ages_saturate_at_65535():
    sc = make_scene()
    near, far = still_camera((0, 0, 0), 1.0, dist=2.0), still_camera((0, 0, 0), 1.0, dist=400.0)
    for threshold, unloads in ((AGE_MAX, False), (AGE_MAX - 1, True)):
        st = js.Streamer(sc, CONFIG, CONFIG.budgets(age_threshold=threshold))
        for _ in range(8):
            st.step(near)
        active = int(st.state.active_count)
        assert active > 0
        s = st.carry.state
        st.carry = dataclasses.replace(st.carry, state=dataclasses.replace(s, resident_age=jnp.where(
            s.resident_group >= 0, jnp.int32(AGE_MAX - 4), s.resident_age)))  # fmt: skip
        st.check()
        for _ in range(10):  # far away: the fine groups are not used and age
            st.step(far)
            st.check()
            age = np.asarray(st.state.resident_age)
            assert age.max() <= AGE_MAX
        assert age.max() == AGE_MAX
        assert (st.history["unloads_served"].sum() > 0) == unloads


def test_capacities_exactly_full_and_one_over():
    """Each list capacity exactly at the path's peak demand: nothing overflows and every frame
    equals the run with room to spare; one below: the overflow is reported on exactly the
    frames at the peak, as data (the replay goes on), and every invariant holds."""
    sc = make_scene()
    cams = moving()
    probe = stream(sc, cams).history
    peak = {k: int(probe[k].max()) for k in ("loads_requested", "unloads_requested", "rendered_clusters",
                                            "traversal_items", "traversed_groups", "host_resident_groups")}  # fmt: skip
    assert all(v > 0 for v in peak.values()), peak

    def config(d):
        return dataclasses.replace(
            CONFIG,
            max_loads=peak["loads_requested"] - d,
            max_unloads=peak["unloads_requested"] - d,
            max_request_candidates=max(peak["loads_requested"] - d, 1),
            max_groups=peak["host_resident_groups"] - d,
            runtime=dataclasses.replace(RT, max_render_clusters=peak["rendered_clusters"] - d,
                                        max_traversal_items=max(peak["traversal_items"], peak["traversed_groups"]) - d),
        )  # fmt: skip

    full = js.replay(sc, config(0), cams, check=True)
    for k in probe:
        if k not in ("resident_groups_budget", "warn_resident_groups"):  # the table's size itself
            assert np.array_equal(full[k], probe[k]), k
    assert not full["error_bits"].any() and not full["load_list_overflow"].any()
    # One below, through sweep(check=True) (every invariant of every setting, every frame, in
    # the scan): the capacities' setting and a tighter budget beside it.
    over, tight = js.sweep(sc, [{}, dict(loads_per_frame=3, age_threshold=1)], cams, config=config(1), check=True)
    finite_stats(over)
    finite_stats(tight)
    assert tight["loads_served"].max() <= 3
    first = int(np.flatnonzero(probe["rendered_clusters"] == peak["rendered_clusters"])[0])
    assert over["error_bits"][first] & 4  # the render list, one short, overflowed there
    assert np.flatnonzero(over["error_bits"])[0] <= first
    lo = int(np.flatnonzero(probe["loads_requested"] == peak["loads_requested"])[0])
    assert over["load_list_overflow"][lo] == 1 and over["load_list_overflow"][:lo].sum() == 0
    assert (over["load_fail_groups"].sum() > 0) or (over["host_resident_groups"].max() < peak["host_resident_groups"])


# ------------------------------------------------------------------ hypothesis


@hs.composite
def placement(draw):
    scale = 10.0 ** draw(hs.floats(-6, 6))
    offset = tuple(draw(hs.floats(-1e7, 1e7)) for _ in range(3))
    axes = np.array([10.0 ** draw(hs.floats(-1, 1)) * draw(hs.sampled_from([-1.0, 1.0])) for _ in range(3)])
    angle = draw(hs.floats(0, 2 * math.pi))
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return scale, offset, scale * rot @ np.diag(axes)


@settings(max_examples=12, deadline=None, derandomize=True)
@given(placement(), hs.floats(0.25, 4.0), hs.integers(1, 128), hs.integers(0, 6))
def test_random_placements_budgets_and_paths(p, pixel_error, loads, age):
    scale, offset, linear = p
    sc = make_scene(placements(scale, offset, linear))
    budgets = CONFIG.budgets(loads_per_frame=loads, age_threshold=age)
    st = js.Streamer(sc, CONFIG, budgets)
    cams = moving(center=offset, scale=scale * float(np.abs(linear).max() / scale))
    for cam in cams:
        st.step(cam, pixel_error)
        st.check()
    finite_stats(st.history)
    chex.assert_trees_all_equal(
        js.replay(sc, CONFIG, cams, pixel_error=pixel_error, budgets=budgets, check=True), st.history
    )
    # Unlimited budgets from here on converge to the all-resident cut.
    converges(sc, still_camera(offset, float(np.abs(linear).max())), pixel_error=pixel_error)


def test_state_leaves_keep_their_shapes_and_types():
    """chex: the carry's leaves after a frame have the shapes and dtypes of init."""
    sc = make_scene()
    st = js.Streamer(sc, CONFIG)
    before = jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), st.carry)
    G, R = int(st.tables.group_units.shape[0]), st.static.max_groups
    chex.assert_shape([st.state.address, st.host.in_table, st.host.host_rid], (G,))
    chex.assert_shape([st.state.resident_group, st.state.resident_age, st.host.id_free], (R,))
    chex.assert_type([st.state.address, st.state.resident_age, st.host.groups_used], jnp.int32)
    chex.assert_type([st.host.in_table, st.host.id_free], jnp.bool_)
    chex.assert_type([st.host.ema, st.host.pixel_error], jnp.float32)
    st.step(still_camera((0, 0, 0), 1.0))
    after = jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), st.carry)
    assert jax.tree_util.tree_structure(before) == jax.tree_util.tree_structure(after)
    chex.assert_trees_all_equal_shapes_and_dtypes(
        jax.tree_util.tree_map(lambda s: jnp.zeros(s[0], s[1]), before, is_leaf=lambda x: isinstance(x, tuple)),
        st.carry,
    )
    assert INSTANCES == sc.num_instances


def test_soak_short(tmp_path):
    """scripts/soak.py in short: two cases of 16 frames of the default configuration (the
    same scene shape and configuration as this file's, so nothing new compiles), every check
    on; then resumed from its file for one more case; a file of other configurations is not
    resumed."""
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import soak

    assert soak.BASE == CONFIG and soak.INSTANCES == INSTANCES
    out = tmp_path / "soak.json"
    lines = []
    rec = soak.soak(2 * FRAMES, float("inf"), out, frames_per_case=FRAMES, effects=["default"], log=lines.append)
    n = len(soak.EFFECTS)  # "default" is every n-th case; each configuration's every fourth case also steps
    assert (rec["frames"], rec["cases"], rec["violations"]) == (2 * FRAMES, 2, [])
    assert rec["stepped_frames"] == FRAMES and len(lines) == 2  # cases 0 (stepped too) and n
    rec = soak.soak(3 * FRAMES, float("inf"), out, frames_per_case=FRAMES, effects=["default"], log=lines.append)
    saved = json.loads(out.read_text())
    assert saved["frames"] == rec["frames"] == 3 * FRAMES and saved["cases"] == 3 and len(saved["runs"]) == 2
    assert saved["next_case"] == 2 * n + 1 and saved["violations"] == []
    # The record names every configuration, and each run its code and machine.
    assert saved["configurations"] == json.loads(json.dumps(soak.EFFECTS)) and saved["base"]["max_groups"] == CONFIG.max_groups
    assert all(r["commit"] and r["code"] and r["machine"]["cpu"] for r in saved["runs"])
    saved["configurations"] = {}  # other configurations: the next run starts over
    out.write_text(json.dumps(saved))
    rec = soak.soak(FRAMES, float("inf"), out, frames_per_case=FRAMES, effects=["default"], log=lines.append)
    assert rec["cases"] == 1 and len(rec["runs"]) == 1 and "starting over" in lines[-2]


# ------------------------------------------------------------------ the invariants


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
    return st, jax.device_get(st.carry), st.last_stats


def _copy(tree):
    return jax.tree_util.tree_map(lambda x: np.array(x, copy=True), tree)


def _with(carry, part: str, **fields):
    """The carry with fields of the record at `part` ("state", "host.slots", ...) replaced."""
    top, _, rest = part.partition(".")
    inner = getattr(carry, top)
    inner = _with(inner, rest, **fields) if rest else dataclasses.replace(inner, **fields)
    return dataclasses.replace(carry, **{top: inner})


def _set(a, index, value):
    a = np.array(a, copy=True)
    a[index] = value
    return a


def _leaf(carry, path: str):
    for p, x in jax.tree_util.tree_flatten_with_path(carry)[0]:
        if jax.tree_util.keystr(p).lstrip(".") == path:
            return x
    raise KeyError(path)


def _named(e) -> set:
    """The invariants a StreamingError names."""
    return set(re.findall(r"(?:broken: |; )(\w+): ", str(e)))


def broken_names(st, carry, last) -> set:
    try:
        check_invariants(st.scene, carry, st.tables, st.static, st.budgets, last)
    except js.StreamingError as e:
        return _named(e)
    return set()


def corruptions(st, c, t):
    """label -> (the invariants it must name, exactly; the carry with one field corrupted;
    that field's path). A set of more than one name: the field is read by more than one
    invariant (the device's active list has a host copy; the frame counter bounds the ring,
    the slots and the addresses)."""
    s, h, w = c.state, c.host, c.work
    rg, addr = s.resident_group, s.address
    n = int(s.active_count)
    R = st.static.max_groups
    r_act = int(s.active[0])  # an active resident id
    g_act = int(rg[r_act])
    free_id = int(np.flatnonzero(rg < 0)[0])
    unheld = int(np.flatnonzero(addr < 0)[0])  # a group not resident
    pg = int(np.flatnonzero(t.group_persistent)[0])
    in_t = np.flatnonzero(h.in_table & ~t.group_persistent)
    out_t = int(np.flatnonzero(~h.in_table)[0])
    g1, g2 = int(in_t[0]), int(in_t[1])
    sl = h.slots
    free_slot, used_slot = int(np.flatnonzero(~sl.applied)[0]), int(np.flatnonzero(sl.applied)[0])
    region = int(np.flatnonzero(h.storage.n_kind == 1)[0])  # a free region's node
    run_ = int(np.flatnonzero(h.ranges.tag > 0)[0])  # a free run's first id
    frame, L = int(s.frame), st.static.latency_frames
    rt = st.static.runtime
    top = max(rt.node_chunk, rt.node_chunk_small) * st.model.shape.max_children
    rq = h.requests
    k_live = int(np.argmin(np.where(rq.frame >= 0, rq.frame, 1 << 30)))  # the ring's oldest request
    C = int(w.render_cluster.max()) + 1_000_000
    one = lambda name, part, **kw: ({name}, _with(c, part, **kw), f"{part}.{next(iter(kw))}")  # noqa: E731
    act_pair = {"active_list", "active_copy"}
    return {
        "frame": ({"frame", "requests", "task_slots"}, _with(c, "state", frame=np.int32(frame + 1)), "state.frame"),  # the ring's rows
        "address_range": one("address_range", "state", address=_set(addr, unheld, -(frame + 10))),
        "address_table": one("address_table", "state", address=_set(addr, unheld, r_act)),
        # A free id made to hold a group: the count, the active list and the host's table see it too.
        "resident_table": ({"resident_table", "resident_count", "active_list", "device_host"},
                           _with(c, "state", resident_group=_set(rg, free_id, unheld)), "state.resident_group"),
        "resident_ids_unique": ({"resident_ids_unique", "resident_table", "resident_count", "active_list", "level",
                                 "device_host"}, _with(c, "state", resident_group=_set(rg, free_id, g_act)),
                                "state.resident_group"),  # fmt: skip
        "active_list": (act_pair, _with(c, "state", resident_active_pos=_set(s.resident_active_pos, r_act, n + 1)),
                        "state.resident_active_pos"),
        "active_list (past the count)": (act_pair, _with(c, "state", active=_set(s.active, R - 1, R)), "state.active"),
        "persistent_resident": ({"persistent_resident", "resident_table"}, _with(c, "state", address=_set(addr, pg, -1)),
                                "state.address"),
        "resident_count": ({"resident_count"} | act_pair, _with(c, "state", active_count=np.int32(n - 1)),
                           "state.active_count"),
        "age_range": one("age_range", "state", resident_age=_set(s.resident_age, r_act, 65536)),
        "level": one("level", "state", resident_level=_set(s.resident_level, r_act, s.resident_level[r_act] + 1)),
        "request_scratch": one("request_scratch", "state", request_scratch=_set(s.request_scratch, 0, top + 1)),
        "workspace": one("workspace", "work", render_cluster=_set(w.render_cluster, -1, C)),
        # Two groups on one id: the free list, the device's table and the storage keyed by id disagree too.
        "host_ids": ({"host_ids", "free_list", "device_host", "storage_blocks", "cluster_ranges"},
                     _with(c, "host", host_rid=_set(h.host_rid, g1, h.host_rid[g2])), "host.host_rid"),
        "host_ids (out of the table)": one("host_ids", "host", host_rid=_set(h.host_rid, out_t, R)),
        "free_list": ({"free_list", "groups_used"}, _with(c, "host", id_free=_set(h.id_free, h.host_rid[g1], True)),
                      "host.id_free"),
        "groups_used": one("groups_used", "host", groups_used=np.int32(h.groups_used + 1)),
        "clusters_used": one("clusters_used", "host", clusters_used=np.int32(h.clusters_used + 1)),
        "storage_used": one("storage_used", "host", storage_units=np.int32(h.storage_units + 1)),
        "task_queue (head)": one("task_queue", "host", q_head=np.int32(CONFIG.max_tasks)),
        "task_queue (a row's rid)": one("task_queue", "host", q_load_rid=_set(h.q_load_rid, (1, 0), R)),
        "task_queue (a row's units)": one("task_queue", "host", q_unload_units=_set(h.q_unload_units, 2, 5)),
        "task_slots (free slot's storage)": ({"task_slots", "storage_blocks"}, _with(c, "host.slots", done_units=_set(sl.done_units, free_slot, 7)),
                                             "host.slots.done_units"),
        "task_slots (free slot's time)": one("task_slots", "host.slots", done=_set(sl.done, free_slot, 1)),
        "task_slots (completion)": one("task_slots", "host.slots", done=_set(sl.done, used_slot, L + 1)),
        "task_slots (applied frame)": one("task_slots", "host.slots", applied_at=_set(sl.applied_at, used_slot, frame - L - 1)),
        "task_slots (transfer end)": one("task_slots", "host.slots", q_end=_set(sl.q_end, 0, 1)),
        "task_slots (link end)": one("task_slots", "host.slots", link_end=np.int32(1)),
        "task_slots (request due)": one("task_slots", "host.slots", req_due=_set(sl.req_due, 0, L + 1)),
        "task_slots (last read)": one("task_slots", "host.slots", last_read=np.int32(frame - 1)),
        "requests": one("requests", "host.requests", load_count=_set(rq.load_count, 0, -1)),
        "requests (a list entry)": one("requests", "host.requests", unload_list=_set(rq.unload_list, (0, -1), len(addr))),
        "requests (error bits)": one("requests", "host.requests", error_bits=_set(rq.error_bits, 0, 1 << 9)),
        "requests (a stale row)": one("requests", "host.requests", frame=_set(rq.frame, k_live, rq.frame[k_live] - 3)),
        "device_host": ({"device_host", "storage_blocks", "cluster_ranges"},  # (their allocations are keyed by id)
                        _with(c, "host", host_rid=_set(_set(h.host_rid, g1, h.host_rid[g2]), g2, h.host_rid[g1])),
                        "host.host_rid"),
        "active_copy (entries)": one("active_copy", "host", active=_set(h.active, 0, h.active[1])),
        "active_copy (places)": one("active_copy", "host", active_pos=_set(h.active_pos, r_act, 1)),
        "active_copy (count)": one("active_copy", "host", active_count=np.int32(n + 1)),
        "adaptive": one("adaptive", "host", ema=np.float32(np.nan)),
        "adaptive (reported)": one("adaptive", "host", pixel_error=np.float32(2 * h.pixel_error)),
        "storage_blocks": one("storage_blocks", "host.storage", mem=_set(h.storage.mem, region * S.NODE_FIELDS + S.SIZE,
                                                                         h.storage.n_size[region] + 1)),  # fmt: skip
        "storage_blocks (a free id's node)": one("storage_blocks", "host.storage", a_node=_set(h.storage.a_node, free_id, 1 << 20)),
        "storage_blocks (requested)": one("storage_blocks", "host.storage", requested=np.int32(int(st.budgets.geometry_units) + 1)),
        "cluster_ranges": one("cluster_ranges", "host.ranges", mem=_set(h.ranges.mem, run_, h.ranges.tag[run_] + 1)),
    }


def more_corruptions(st, c, t):
    """As `corruptions`, on the MORE configuration's carry (queue, async transfer,
    transients, CLAS allocator)."""
    s, h = c.state, c.host
    frame, L, Q = int(s.frame), st.static.latency_frames, st.static.max_tasks
    one = lambda name, part, **kw: ({name}, _with(c, part, **kw), f"{part}.{next(iter(kw))}")  # noqa: E731
    qs, head = int(h.q_size), int(h.q_head)
    assert qs >= 1, "the MORE run should end with a queued task"
    tail = (head + qs - 1) % Q
    spare = (head + qs) % Q  # a row not queued
    ff = h.free_frame
    hc = h.clas
    dead = int(np.flatnonzero(hc.applied_frame < 0)[0]) if np.any(hc.applied_frame < 0) else None
    live = int(np.flatnonzero(hc.applied_frame >= 0)[0]) if np.any(hc.applied_frame >= 0) else None
    tr = s.transient
    off = int(np.flatnonzero(~tr.rendered)[0])
    out = {
        "apply_frames (order)": one("apply_frames", "host", q_apply_frame=_set(h.q_apply_frame, tail, h.q_apply_frame[tail] + 1)),
        "apply_frames (a left-over row)": one("apply_frames", "host", q_apply_frame=_set(h.q_apply_frame, spare, int(h.last_apply) + 1)),
        "apply_frames (last_apply)": one("apply_frames", "host", last_apply=np.int32(int(h.last_apply) + 1)),
        "storage_used (a free's frame)": one("storage_used", "host", free_frame=_set(ff, int(np.argmax(ff)), frame + L + 3)),
        "transients (rendered)": one("transients", "state.transient", rendered=_set(tr.rendered, off, True)),
        "transients (frames)": one("transients", "state.transient", frames=np.int32(3)),
        "clas (max_sized_left)": one("clas", "state.clas", max_sized_left=np.int32(10_000)),
        "host_clas (buffer)": one("host_clas", "host.clas", reserved_blocks=np.int32(int(hc.reserved_blocks) + 1)),
        "host_clas (a row's worst blocks)": one("host_clas", "host.clas", q_worst=_set(hc.q_worst, spare, int(hc.q_worst[spare]) + 1)),
        "host_clas (a row's size)": one("host_clas", "host.clas", q_reserved=_set(hc.q_reserved, tail, int(hc.reserved_blocks) + 1)),
        "host_clas (seen)": one("host_clas", "host.clas", seen_alloc=np.int32(st.static.clas.max_blocks + 1)),
        "host_clas (growth)": one("host_clas", "host.clas", grow_frame=np.int32(frame + 1)),
        "requests (CLAS figures)": one("requests", "host.requests.clas", used_blocks=_set(h.requests.clas.used_blocks, 0, 1 << 20)),
        "requests (CLAS failure)": one("requests", "host.requests.clas", failed=_set(h.requests.clas.failed, 0, 1)),
    }
    if live is not None:
        out["host_clas (an applied task's loads)"] = one("host_clas", "host.clas", applied_worst=_set(hc.applied_worst, live, -1))
    if dead is not None:
        out["host_clas (an empty row)"] = one("host_clas", "host.clas", applied_loads=_set(hc.applied_loads, dead, 1))
    return out


def _differing_leaves(a, b) -> list:
    la, lb = (jax.tree_util.tree_flatten_with_path(x)[0] for x in (a, b))
    return [jax.tree_util.keystr(p).lstrip(".") for (p, x), (_, y) in zip(la, lb) if not np.array_equal(x, y, equal_nan=False)]


def _assert_exact(st, good, last, bad_carries, bits_fn, raw):
    wrong = []
    for label, (want, bad, path) in bad_carries.items():
        assert _differing_leaves(good, bad) == [path], (label, _differing_leaves(good, bad))
        got = broken_names(st, bad, last)
        bits = int(bits_fn(bad, raw))
        got_bits = {k for k, v in INVARIANT_BITS.items() if bits & v}
        want_bits = {k for k in want if k in INVARIANT_BITS and k not in NUMPY_ONLY.get(label, ())}
        if got != want or got_bits != want_bits:
            wrong.append((label, sorted(got), sorted(got_bits)))
    assert not wrong, "\n".join(map(str, wrong))


# Corruptions the in-scan bits do not see (the rule that catches them is NumPy's only: an
# exact sum over the rows, the CLAS figures of the ring, the last frame's reported error).
NUMPY_ONLY = {
    "adaptive (reported)": {"adaptive"},
    "host_clas (a row's worst blocks)": {"host_clas"},
    "requests (CLAS figures)": {"requests"},
    "requests (CLAS failure)": {"requests"},
}


def _bits_fn(st):
    return jax.jit(lambda c, stats: invariant_bits(c, st.tables, st.static, st.budgets, stats, st.model.arrays, st.model.shape))


def _raw(st):
    raw = {k: np.int32(0) for k in ("loads_served", "unloads_served", "transfer_units", "geometry_used_units")}
    return dict(raw, rendered_clusters=np.int32(st.last_stats["rendered_clusters"]))


def test_check_names_each_corrupted_field(run):
    """One field corrupted at a time: the NumPy check names exactly its invariants, the
    in-scan bits those of them it checks."""
    st, good, last = run
    t = jax.device_get(st.tables)
    check_invariants(st.scene, good, st.tables, st.static, st.budgets, last)  # the real state holds
    bits_fn, raw = _bits_fn(st), _raw(st)
    assert int(bits_fn(good, raw)) == 0
    bad_carries = corruptions(st, _copy(good), t)
    _assert_exact(st, good, last, bad_carries, bits_fn, raw)
    named = set().union(*(w for w, _, _ in bad_carries.values()))
    # The others: below (MORE's parts, "budgets"), test_clas.py ("clas"'s rules), test_policies.py ("coarse_to_fine"),
    # test_the_occlusion_pyramid_is_checked ("hiz").
    others = {"apply_frames", "transients", "host_clas", "clas", "budgets", "coarse_to_fine", "hiz"}
    assert named | others == set(INVARIANTS)


@pytest.fixture(scope="module")
def run_more():
    """As `run`, under MORE (queue, async transfer, transients, culling, adaptive error, the
    CLAS allocator)."""
    sc = make_scene()
    st = js.Streamer(sc, MORE)
    for cam in moving():
        st.step(cam)
        st.check()
    return st, jax.device_get(st.carry), st.last_stats


def test_check_names_each_corrupted_field_of_the_optional_parts(run_more):
    st, good, last = run_more
    check_invariants(st.scene, good, st.tables, st.static, st.budgets, last)
    bits_fn, raw = _bits_fn(st), _raw(st)
    assert int(bits_fn(good, raw)) == 0
    _assert_exact(st, good, last, more_corruptions(st, _copy(good), jax.device_get(st.tables)), bits_fn, raw)


def test_check_names_a_frame_over_its_budgets(run):
    """The budgets, on both sides: the NumPy check from the last stats, the in-scan bit from
    the frame's raw stats (each budget alone)."""
    st, good, last = run
    over = dict(last, loads_served=int(st.budgets.loads_per_frame) + 1)
    with pytest.raises(js.StreamingError, match="budgets: ") as e:
        check_invariants(st.scene, good, st.tables, st.static, st.budgets, over)
    assert _named(e.value) == {"budgets"}
    bits_fn, raw = _bits_fn(st), _raw(st)
    b = st.budgets
    for key, budget in (("loads_served", b.loads_per_frame), ("unloads_served", b.unloads_per_frame),
                        ("transfer_units", b.transfer_units_per_frame), ("geometry_used_units", b.geometry_units)):  # fmt: skip
        assert int(bits_fn(good, dict(raw, **{key: np.int32(int(budget))}))) == 0, key
        assert int(bits_fn(good, dict(raw, **{key: np.int32(int(budget) + 1)}))) == INVARIANT_BITS["budgets"], key


# ------------------------------------------------------------------ coverage: every leaf of the carry

SECTOR = 32 << 7  # 4096 units of 128 B
RT_SMALL = dict(ray_tracing=True, clas_sector_shift=7, clas_initial_bytes=4 * SECTOR * 128,
                clas_grow_bytes=2 * SECTOR * 128, clas_max_bytes=64 * SECTOR * 128)  # fmt: skip
MORE = CONFIG.replace(task_model="queue", max_tasks=4, async_transfer=True, transfer_bandwidth=1 << 16, transients=True,
                      culling=True, adaptive_error=True, **RT_SMALL)  # fmt: skip
# Between them every optional part of the state: the task slots and the queue, asynchronous
# transfer, each CLAS scheme and its variants, storage blocks and cluster ranges and their sums,
# transients, culling, the load policies.
COVERAGE_CONFIGS = {
    "raster": CONFIG,
    "more": MORE,
    "slots async, compaction, coarse_to_fine": CONFIG.replace(async_transfer=True, transfer_bandwidth=1 << 16,
                                                              load_order="coarse_to_fine", clas_scheme="compaction",
                                                              **RT_SMALL),
    "queue, allocator full on_demand, sums": CONFIG.replace(task_model="queue", clas_gaps="full", clas_growth="on_demand",
                                                            storage_model="sum", cluster_ids="count", load_order="error",
                                                            unload_order="finest", **RT_SMALL),
    "prefetch, culling": CONFIG.replace(load_order="prefetch", culling=True, unload_order="oldest"),
    "occlusion": CONFIG.replace(culling=True, occlusion=True, occlusion_viewport=(96, 48)),
}  # fmt: skip
# The occlusion pyramid's leaf is walked by its own run (test_the_occlusion_pyramid_is_checked).
OCCLUSION_LEAVES = {"hiz"}
# A mutation other than the default (element 0 set to 2^30; a bool flipped; a float NaN),
# where the default is a value the field may hold.
MUTATIONS = {
    "host.storage.clock": lambda x: np.zeros_like(x),  # a count of creations: only its floor is known
}
# Leaves whose rule reaches them only in the first frames (mutated on the initial state).
EARLY = {"state.transient.changed"}  # from the second frame on, the XOR of two render lists the state no longer holds
# Leaves whose rule fires only in some states, tested where such a state is made: a dirty flag
# set is always legal (a rescan), and one cleared breaks the rule only over a stale summary,
# which this walk's settled states may lack (tests/test_clas.py breaks its dtype; the rule is in
# invariants.check_clas).
STATE_DEPENDENT = {"state.clas.gap_dirty"}


def mutate(path: str, x):
    x = np.array(x, copy=True)
    if path in MUTATIONS:
        return MUTATIONS[path](x)
    flat = x.reshape(-1)
    if x.dtype == bool:
        flat[0] = not flat[0]
    elif x.dtype.kind == "f":
        flat[0] = np.nan
    else:
        flat[0] = 1 << 30
    return x


def _leaves(carry) -> dict:
    return {jax.tree_util.keystr(p).lstrip("."): x for p, x in jax.tree_util.tree_flatten_with_path(carry)[0]}


def _replace_leaf(carry, path, value):
    leaves, tdef = jax.tree_util.tree_flatten_with_path(carry)
    return jax.tree_util.tree_unflatten(tdef, [value if jax.tree_util.keystr(p).lstrip(".") == path else x for p, x in leaves])


def test_every_leaf_of_the_carry_is_covered():
    """Each leaf of every configuration's carry is in COVERAGE (a new field fails here until
    an invariant checks it), every COVERAGE entry is a leaf of some configuration, and
    docs/reliability.md's invariant table is INVARIANTS'."""
    sc = make_scene()
    seen = set()
    for name, cfg in COVERAGE_CONFIGS.items():
        leaves = _leaves(setup(sc, cfg).state)
        missing = [p for p in leaves if coverage_of(p) is None]
        assert not missing, (name, missing)
        seen |= set(leaves)
    assert seen == set(COVERAGE), sorted(set(COVERAGE) ^ seen)
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "reliability.md").read_text()
    rows = re.findall(r"^\| `(\w+)` \| (.*) \|$", page, re.M)
    assert dict(rows) == {k: v.replace("|", "\\|") for k, v in INVARIANTS.items()}


def _assert_each_leaf_fires(st, carry, last, skip=()):
    for path, x in _leaves(carry).items():
        if path in skip:
            continue
        bad = _replace_leaf(carry, path, mutate(path, x))
        assert _differing_leaves(carry, bad) == [path], path
        assert COVERAGE[path] in broken_names(st, bad, last), (path, broken_names(st, bad, last))


def test_each_covered_leaf_fires_its_invariant(run, run_more):
    """Each leaf, mutated alone (`mutate`), makes its COVERAGE invariant fire: on the two runs
    (every leaf of every configuration is a leaf of one of them) and, for EARLY, on the
    initial state."""
    for st, good, last in (run, run_more):
        _assert_each_leaf_fires(st, good, last, skip=EARLY | STATE_DEPENDENT)
    st = run_more[0]
    init = jax.device_get(setup(st.scene, MORE).state)
    for path in EARLY:
        bad = _replace_leaf(init, path, mutate(path, _leaf(init, path)))
        assert COVERAGE[path] in broken_names(st, bad, None), path
    assert set(_leaves(run[1])) | set(_leaves(run_more[1])) == set(COVERAGE) - OCCLUSION_LEAVES


@pytest.mark.parametrize("name", list(COVERAGE_CONFIGS))
def test_a_fresh_streamer_passes_check(name):
    """Before its first frame a Streamer's state holds every invariant (the task slots'
    last_read of -1 at frame 0 once broke it), under every configuration of the walk."""
    js.Streamer(make_scene(), COVERAGE_CONFIGS[name]).check()


def test_the_occlusion_pyramid_is_checked():
    """With occlusion culling, 16 frames stepped with check(); the pyramid (`hiz`) mutated
    alone fires its invariant (a NaN, a level that is not the min of the one below, depths
    before the first frame), and nothing else does."""
    cfg = COVERAGE_CONFIGS["occlusion"]
    sc = make_scene()
    st = js.Streamer(sc, cfg)
    for cam in moving(width=96, height=48):
        st.step(cam)
        st.check()
    good, last = jax.device_get(st.carry), st.last_stats
    assert good.hiz.any() and broken_names(st, good, last) == set()
    _assert_each_leaf_fires(st, good, last, skip=set(_leaves(good)) - OCCLUSION_LEAVES)
    raised = good.hiz.copy()
    raised[48 * 24 + 3] += 0.25  # a texel of level 1 (level 0 is 48 x 24) no longer the min of its four
    assert broken_names(st, dataclasses.replace(good, hiz=raised), last) == {"hiz"}
    fresh = js.Streamer(sc, cfg)
    init = jax.device_get(fresh.carry)
    assert not init.hiz.any() and broken_names(fresh, init, None) == set()
    early = dataclasses.replace(init, hiz=np.full_like(init.hiz, 0.5))  # a consistent pyramid, but before frame 0
    assert broken_names(fresh, early, None) == {"hiz"}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(COVERAGE_CONFIGS))
def test_each_covered_leaf_fires_under_every_configuration(name):
    """Every configuration, 16 frames stepped with check(): the in-scan bits are 0, and each
    leaf mutated alone fires its invariant."""
    sc = make_scene()
    st = js.Streamer(sc, COVERAGE_CONFIGS[name])
    for cam in moving():
        st.step(cam)
        st.check()
    good = jax.device_get(st.carry)
    assert int(_bits_fn(st)(good, _raw(st))) == 0
    _assert_each_leaf_fires(st, good, st.last_stats, skip=EARLY | STATE_DEPENDENT)


def test_replay_checks_every_frame(run):
    """(sweep(check=True) runs in tests/test_stability.py, on the capacities one below.)"""
    st, _, _ = run
    sc, cams = st.scene, moving()
    checked = js.replay(sc, CONFIG, cams, check=True)
    assert set(checked) == set(st.history)
    chex.assert_trees_all_equal(checked, st.history)  # replay (checked) == stepping
    # A corruption that persists (the host never recounts its groups) is seen in the scan,
    # from its first frame on, and named.
    s = setup(sc, CONFIG)
    bad = _with(jax.device_get(s.state), "host", groups_used=np.int32(int(s.state.host.groups_used) + 1))
    inputs = frame_inputs(cams, 1.0, CONFIG)
    _, stats = replay_jit(s.model, bad, inputs, s.budgets, check=True)
    raw = jax.device_get(stats.to_raw())
    bits = np.asarray(raw["invariant_bits"])
    assert np.all(bits & INVARIANT_BITS["groups_used"])
    with pytest.raises(js.StreamingError, match=r"frame 0: invariant broken: groups_used .*\(16 frames"):
        raise_on_invariant_bits(raw)


def test_replay_chunked_checks_every_frame(run, monkeypatch, capsys):
    """replay_chunked(check=True): equal to stepping (with its progress bar: compiled first,
    under a bar of its own, so that the frames' bar times frames alone); a corruption of the
    initial state that persists is named from inside the scan of the first chunk (the in-scan
    bits, frame 0), and one that only the NumPy check sees is named after the first chunk."""
    import jaxstream.host.drivers as drivers

    st, _, _ = run
    sc, cams = st.scene, moving()
    got = js.replay_chunked(sc, CONFIG, cams, chunk=FRAMES // 2, check=True, progress=True)
    chex.assert_trees_all_equal(got, st.history)
    err = capsys.readouterr().err
    compiling, frames = err.find(f"replay: compiling the frame ({FRAMES // 2}-frame scans)"), err.find(f"{FRAMES}/{FRAMES}")
    assert 0 <= compiling < frames, err
    real = drivers.setup

    def corrupted(field):
        def fake(*args, **kw):
            s = real(*args, **kw)
            value = np.int32(int(getattr(s.state.host, field)) + 1)
            return dataclasses.replace(s, state=_with(jax.device_get(s.state), "host", **{field: value}))

        return fake

    monkeypatch.setattr(drivers, "setup", corrupted("groups_used"))
    with pytest.raises(js.StreamingError, match=rf"^frame 0: invariant broken: groups_used .*\({FRAMES // 2} frames"):
        js.replay_chunked(sc, CONFIG, cams, chunk=FRAMES // 2, check=True)
    monkeypatch.setattr(drivers, "setup", corrupted("storage_units"))  # no in-scan bit: the check after the chunk
    with pytest.raises(js.StreamingError, match=r"^invariant broken: storage_used: ") as e:
        js.replay_chunked(sc, CONFIG, cams, chunk=FRAMES // 2, check=True)
    assert _named(e.value) == {"storage_used"}
    js.replay_chunked(sc, CONFIG, cams, chunk=FRAMES // 2)  # unchecked, the corruption goes unseen


def test_check_off_compiles_nothing_of_it():
    """replay(check=False) lowers to exactly the plain scan of `step`; check=True adds."""
    sc = make_scene()
    s = setup(sc, CONFIG)
    inputs = frame_inputs(moving(), 1.0, CONFIG)
    args = (s.model, s.state, inputs, s.budgets)

    def plain(model, state, inputs, budgets):
        return jax.lax.scan(lambda c, i: step(model, c, i, budgets), state, inputs)

    def text(fn, **kw):
        t = fn.lower(*args, **kw).as_text()
        return re.sub(r"@[\w.]+|jit_\w+|loc\(.*?\)|#loc\d*", "", t)  # names and locations only

    off = text(replay_jit, check=False)
    want = text(jax.jit(plain))
    assert off == want
    on = text(replay_jit, check=True)
    assert len(on) > len(off)
    assert FRAMES == inputs.eye.shape[0]
