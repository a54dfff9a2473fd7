"""The JAX traversal against the NumPy oracle: exact render sets, capacities, hard cases."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest

import jaxstream as js
from jaxstream.lod import LodConfig, build_lod, select_clusters
from jaxstream.lod import procedural as P
from jaxstream.reference import traverse_vectorized
from jaxstream.runtime import (
    PreloadedRenderer,
    RuntimeConfig,
    View,
    make_workspace,
    readback,
    scene_arrays,
    scene_shape,
    traversal_run,
)

SMALL = RuntimeConfig(max_traversal_items=1 << 14, max_render_clusters=1 << 14)


@pytest.fixture(scope="module")
def assets():
    return [
        build_lod(*P.demo_mesh(4_000)),
        build_lod(*P.terrain(30, detail=0.3)),
        build_lod(*P.torus(30, 12, detail=0.5), LodConfig(cluster_triangles=64, group_clusters=8)),
    ]


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def random_scene(assets, rng, n_instances=12, scales=(1e-2, 1e2), mirror=False):
    inst = []
    for i in range(n_instances):
        r = _rotation(rng) * 10 ** rng.uniform(np.log10(scales[0]), np.log10(scales[1]))
        if mirror and i % 2:
            r = r @ np.diag([-1.0, 1.0, 1.0])
        t = rng.normal(size=3) * 20
        inst.append((int(rng.integers(len(assets))), np.concatenate([r, t[:, None]], axis=1)))
    return js.Scene.from_assets(assets, inst)


def oracle(scene, eye, threshold, near):
    """Per instance, the sorted cluster ids of `select_clusters`."""
    return [
        select_clusters(scene.assets[g], eye, threshold, transform=scene.instance_transforms[i], near=near)
        for i, g in enumerate(scene.instance_geometry)
    ]


def check_equal(scene, renderer, eye, threshold, near=0.01):
    view = View.make(eye, threshold, near, threshold)
    result = renderer.run(view)
    stats = readback(result)
    assert stats["error_bits"] == 0, stats
    n = stats["rendered_clusters"]
    inst = np.asarray(renderer.work.render_instance)[:n]
    cl = np.asarray(renderer.work.render_cluster)[:n]
    offsets = np.concatenate([[0], np.cumsum([a.num_clusters for a in scene.assets])])
    expected = oracle(scene, eye, threshold, near)
    for i, want in enumerate(expected):
        got = np.sort(cl[inst == i] - offsets[scene.instance_geometry[i]])
        assert np.array_equal(got, want), (i, got.size, want.size)
    assert stats["rendered_triangles"] == sum(
        int(scene.assets[g].cluster_triangle_count[w].sum()) for g, w in zip(scene.instance_geometry, expected)
    )
    assert np.isfinite(stats["delivered_error_max_px"]) and np.isfinite(stats["delivered_error_mean_px"])
    # The hand-written vectorised NumPy traversal agrees too.
    vi, vc = traverse_vectorized(scene_arrays(scene, to_device=False), eye, threshold, near)
    key = lambda a, b: np.sort(a.astype(np.int64) * 10**9 + b)  # noqa: E731
    assert np.array_equal(key(vi, vc), key(inst, cl))
    return stats


@pytest.mark.parametrize("seed", range(4))
def test_random_scenes_match_oracle(assets, seed):
    rng = np.random.default_rng(seed)
    scene = random_scene(assets, rng, mirror=seed % 2 == 1)
    r = PreloadedRenderer(scene, SMALL)
    lo, hi = scene.bounds()
    centre = (lo + hi) / 2
    eyes = [
        scene.instance_transforms[0][:, 3].astype(np.float64),  # inside an instance
        centre,
        centre + rng.normal(size=3) * 5,
        centre + np.array([0.0, 0.0, 1e4]),  # far
    ]
    levels = set()
    for eye in eyes:
        for px in (0.01, 1.0, 100.0):
            thr = np.tan(np.radians(22.5)) * px / 1080
            stats = check_equal(scene, r, eye, thr)
            levels.add(stats["rendered_clusters"])
    assert len(levels) > 3  # the views really differ


def test_hard_cases(assets):
    rng = np.random.default_rng(7)
    a = assets[0]
    centre = a.node_sphere[0, :3].astype(np.float64)
    transforms = []
    for s in (1e-4, 1e-2, 1.0, 1e2, 1e4):
        transforms.append(np.concatenate([_rotation(rng) * s, rng.normal(size=(3, 1))], axis=1))
    far = np.concatenate([np.eye(3), np.array([[1e6], [-1e6], [3e5]])], axis=1)
    mirror = np.concatenate([np.diag([-1.0, 1.0, 1.0]), np.zeros((3, 1))], axis=1)
    scene = js.Scene.from_assets([a], [(0, t) for t in transforms + [far, mirror]])
    r = PreloadedRenderer(scene, SMALL)
    for eye in (centre, centre + 1e6 * np.array([1.0, -1.0, 0.3]), np.array([1e6, -1e6, 3e5 + 2.0])):
        for px in (0.01, 0.1, 1.0, 10.0, 100.0):
            check_equal(scene, r, eye, np.tan(np.radians(22.5)) * px / 1080)


def test_threshold_exactly_at_a_group_value(assets):
    """Camera inside every sphere with near = 1: the test becomes e * s >= t, a tie when t = e."""
    a = assets[0]
    scene = js.Scene.from_assets([a])
    r = PreloadedRenderer(scene, SMALL)
    eye = a.node_sphere[0, :3]
    for g in np.flatnonzero(~a.group_terminal)[::3]:
        t = float(a.group_error[g])
        stats = check_equal(scene, r, eye, t, near=1.0)
        assert stats["rendered_clusters"] > 0


def test_capacity_exact_and_over(assets):
    scene = js.Scene.from_assets([assets[0]], [(0, np.eye(3, 4)), (0, np.eye(3, 4) + [[0, 0, 0, 5]] * 3)])
    eye, thr = np.array([0.0, 0.5, 3.0]), 1e-3
    big = PreloadedRenderer(scene, SMALL)
    full = readback(big.run(View.make(eye, thr, 0.01, thr)))
    n, items, groups = full["rendered_clusters"], full["traversal_items"], full["traversed_groups"]
    ref_inst = np.asarray(big.work.render_instance)[:n].copy()
    ref_cl = np.asarray(big.work.render_cluster)[:n].copy()
    # Exactly at capacity: nothing lost, no bit.
    exact = PreloadedRenderer(scene, RuntimeConfig(max_traversal_items=max(items, groups), max_render_clusters=n))
    st = readback(exact.run(View.make(eye, thr, 0.01, thr)))
    assert st["error_bits"] == 0 and st["rendered_clusters"] == n
    assert np.array_equal(np.asarray(exact.work.render_cluster)[:n], ref_cl)
    # One below: clamped list (a prefix of the same order), unclamped counter, the bit set.
    over = PreloadedRenderer(scene, RuntimeConfig(max_traversal_items=1 << 14, max_render_clusters=n - 1))
    st = readback(over.run(View.make(eye, thr, 0.01, thr)))
    assert st["render_overflow"] and not st["traversal_overflow"]
    assert st["rendered_clusters"] == n
    assert np.array_equal(np.asarray(over.work.render_cluster), ref_cl[: n - 1])
    assert np.array_equal(np.asarray(over.work.render_instance), ref_inst[: n - 1])
    # Too few traversal items: the node list overflows, nothing is written out of bounds.
    tiny = PreloadedRenderer(scene, RuntimeConfig(max_traversal_items=4, max_render_clusters=1 << 14, node_chunk=8, node_chunk_small=2))
    st = readback(tiny.run(View.make(eye, thr, 0.01, thr)))
    assert st["traversal_overflow"] and st["traversal_items"] > 4
    assert tiny.work.node_node.shape[0] == 4 + 8


def test_render_preloaded_public_api(assets):
    scene = js.Scene.grid(assets[0], 4)
    cam = js.Camera(eye=(0.0, 1.0, 6.0), target=(0.0, 0.0, 0.0))
    rl = js.render_preloaded(scene, cam, pixel_error=1.0)
    for key in (
        "rendered_clusters",
        "rendered_triangles",
        "traversal_overflow",
        "render_overflow",
        "delivered_error_max_px",
        "delivered_error_mean_px",
    ):
        assert key in rl.stats
    assert rl.instance_ids.dtype == np.int32 and rl.cluster_ids.shape == rl.instance_ids.shape
    for i in range(scene.num_instances):
        want = select_clusters(assets[0], cam.position, cam.threshold(1.0), scene.instance_transforms[i], cam.near)
        assert np.array_equal(rl.for_instance(i), want)
    coarse = js.render_preloaded(scene, cam, pixel_error=50.0)
    assert coarse.stats["rendered_triangles"] < rl.stats["rendered_triangles"]
    assert coarse.stats["delivered_error_max_px"] <= 50.0


def test_no_retrace_across_cameras_thresholds_and_transforms(assets):
    scene = js.Scene.grid(assets[0], 4)
    arrays = scene_arrays(scene)
    shape = scene_shape(scene)
    work = make_workspace(arrays, SMALL)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def frame(arrays, view, work):
        return traversal_run(arrays, view, work, SMALL, shape)

    rng = np.random.default_rng(0)
    for i in range(12):
        view = View.make(rng.normal(size=3) * 5, 10 ** rng.uniform(-5, -1), 0.01, 1e-3)
        if i % 3 == 2:
            t = np.asarray(arrays.instance_transform) * np.float32(rng.uniform(0.5, 2))
            arrays = type(arrays)(**{**arrays.__dict__, "instance_transform": jax.numpy.asarray(t)})
        result, work = frame(arrays, view, work)
        jax.block_until_ready(result)


def test_scene_tables_are_arguments_not_constants(assets):
    scene = js.Scene.grid(assets[0], 64, unique=True)
    arrays = scene_arrays(scene)
    work = make_workspace(arrays, SMALL)
    hlo = (
        jax.jit(lambda a, v, w: traversal_run(a, v, w, SMALL, scene_shape(scene)))
        .lower(arrays, View.make([0, 0, 5], 1e-3, 0.01, 1e-3), work)
        .as_text()
    )
    # No constant as large as a scene table (hundreds of groups) is baked in.
    big = [line for line in hlo.splitlines() if "dense<" in line and len(line) > 1000]
    assert not big
    assert arrays.num_groups > 300


LOOP_VARIANTS = [("phases", "scan"), ("levels", "scan"), ("levels", "cumsum"), ("phases", "cumsum")]


def test_loop_schedules_give_the_same_traversal(assets):
    """Every loop schedule and prefix sum renders the same list in the same order, with the
    same counters; only the float sum of the errors may differ in its last bits (its chunks
    follow the schedule). Small chunks, so the lists take many iterations."""
    rng = np.random.default_rng(11)
    scene = random_scene(assets, rng, n_instances=20)
    arrays, shape = scene_arrays(scene), scene_shape(scene)
    lo, hi = scene.bounds()
    eyes = [(lo + hi) / 2, (lo + hi) / 2 + rng.normal(size=3) * 8]
    run = jax.jit(traversal_run, static_argnums=(3, 4))  # one compile per variant, both views
    for eye in eyes:
        view = View.make(eye, 2e-3, 0.01, 2e-3)
        out = []
        for sch, ps in LOOP_VARIANTS:
            cfg = RuntimeConfig(max_traversal_items=1 << 12, max_render_clusters=1 << 14, node_chunk=16,
                                node_chunk_small=4, group_chunk=8, group_chunk_small=2, schedule=sch, prefix_sum=ps)  # fmt: skip
            result, work = run(arrays, view, make_workspace(arrays, cfg), cfg, shape)
            n = int(result.render_count)
            out.append((readback(result), np.asarray(work.render_instance)[:n], np.asarray(work.render_cluster)[:n]))
        s0, i0, c0 = out[0]
        assert s0["rendered_clusters"] > 100
        for (sch, ps), (s, i, c) in zip(LOOP_VARIANTS[1:], out[1:]):
            for k in s0:
                if k == "delivered_error_mean_px":
                    np.testing.assert_allclose(s[k], s0[k], rtol=1e-5, err_msg=f"{sch}/{ps}")
                else:
                    assert s[k] == s0[k], (sch, ps, k)
            assert np.array_equal(i, i0) and np.array_equal(c, c0), (sch, ps)


def test_loop_schedule_and_prefix_sum_are_checked():
    with pytest.raises(ValueError, match="schedule must be one of"):
        RuntimeConfig(schedule="depth")
    with pytest.raises(ValueError, match="prefix_sum must be one of"):
        RuntimeConfig(prefix_sum="fast")
    r = RuntimeConfig().resolved("gpu")
    assert r.schedule in ("levels", "phases") and r.prefix_sum in ("scan", "cumsum")
