"""Culling as an effect: frustum culling (raster) and the error scale of out-of-view instances
(ray tracing), of boxes (the sample's 8-corner test, the default) or spheres, in the preloaded
and the streaming traversal, against the NumPy oracles, exactly; off, none of it is compiled."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

import jaxstream as js
from jaxstream.lod import LodConfig, build_lod, select_clusters
from jaxstream.lod import procedural as P
from jaxstream.lod.select import box_in_frustum, in_frustum, sphere_in_frustum
from jaxstream.reference import traverse_vectorized
from jaxstream.reference.streaming import ReferenceStreamer
from jaxstream.runtime import PreloadedRenderer, RuntimeConfig, readback, scene_arrays
from jaxstream.runtime.culling import box_visible, cull_frustum, instance_matrices
from jaxstream.runtime.occlusion import depth_map
from jaxstream.runtime.raster import camera_rows
from jaxstream.runtime.streaming import StreamingConfig
from jaxstream.runtime.types import culling_mode
from streaming_paths import assert_same_frame

SMALL = RuntimeConfig(max_traversal_items=1 << 12, max_render_clusters=1 << 12)
CAPS = dict(max_groups=1024, max_clusters=1 << 14)
RT = dict(max_traversal_items=1 << 12, max_render_clusters=1 << 12)
# Ray tracing with a small CLAS buffer of 128 KiB sectors (a small bitmap: fast frames).
_SECTOR = (32 << 5) * 128
CLAS = dict(ray_tracing=True, clas_sector_shift=5, clas_initial_bytes=4 * _SECTOR, clas_grow_bytes=4 * _SECTOR,
            clas_max_bytes=64 * _SECTOR)  # fmt: skip


@pytest.fixture(scope="module")
def assets():
    return [
        build_lod(*P.demo_mesh(3000), LodConfig(cluster_triangles=16, group_clusters=8)),
        build_lod(*P.terrain(16, detail=0.3), LodConfig(cluster_triangles=32, group_clusters=8)),
    ]


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def random_scene(assets, rng, n=10):
    inst = []
    for _ in range(n):
        r = _rotation(rng) * 10 ** rng.uniform(-0.5, 0.5)
        t = rng.normal(size=3) * 6
        inst.append((int(rng.integers(len(assets))), np.concatenate([r, t[:, None]], axis=1)))
    return js.Scene.from_assets(assets, inst)


def random_cameras(rng, n, fovs=(30.0, 60.0, 90.0)):
    """Eyes among the instances looking every way (instances in view, cut by a plane, behind)."""
    out = []
    for k in range(n):
        eye = rng.normal(size=3) * 4
        target = eye + rng.normal(size=3)
        far = math.inf if k % 2 == 0 else float(rng.uniform(5.0, 15.0))
        size = dict(width=int(rng.integers(200, 2000)), height=int(rng.integers(200, 1200)))
        near = float(rng.uniform(0.01, 0.5))
        cam = js.Camera(tuple(eye), tuple(target), fov_y_degrees=fovs[k % len(fovs)], near=near, far=far, **size)
        out.append(cam)
    return out


def test_sphere_rule_agrees_with_the_camera_away_from_the_planes():
    """The float32 rule says what `Camera.spheres_visible` (float64) says, where the margin is
    larger than float32 rounding."""
    rng = np.random.default_rng(0)
    for cam in random_cameras(rng, 6):
        c = rng.normal(size=(2000, 3)) * 6
        r = rng.uniform(0.0, 2.0, size=2000)
        planes = cam.frustum_planes()
        with np.errstate(invalid="ignore"):
            margin = np.min(np.abs(c @ planes[:, :3].T + planes[:, 3] + r[:, None]), axis=1)
        keep = margin > 1e-3
        sphere = np.concatenate([c, r[:, None]], axis=1)[keep]
        got = sphere_in_frustum(sphere, np.eye(3, 4), np.float32(1.0), planes)
        want = cam.spheres_visible(c[keep], r[keep])
        assert np.array_equal(got, want)
        assert 0 < got.sum() < got.size


def _per_instance(scene, cam, thr, **cull):
    return [
        select_clusters(scene.assets[g], cam.position, thr, scene.instance_transforms[i], cam.near, **cull)
        for i, g in enumerate(scene.instance_geometry)
    ]


def _rendered(renderer, view):
    stats = readback(renderer.run(view))
    assert stats["error_bits"] == 0
    n = stats["rendered_clusters"]
    return np.asarray(renderer.work.render_instance)[:n], np.asarray(renderer.work.render_cluster)[:n], stats


@pytest.mark.parametrize("seed, bounds", [(0, "boxes"), (1, "boxes"), (2, "spheres")])
def test_preloaded_culling_matches_both_oracles(assets, seed, bounds):
    rng = np.random.default_rng(seed)
    scene = random_scene(assets, rng)
    offsets = np.concatenate([[0], np.cumsum([a.num_clusters for a in scene.assets])])
    mode = culling_mode(True, False, bounds)
    arrays_np = scene_arrays(scene, to_device=False, culling=mode)
    root = arrays_np.geometry_root[arrays_np.instance_geometry]
    roots = arrays_np.node_metric[root, :4]
    root_boxes = np.concatenate([a.node_box[:1] for a in scene.assets])[scene.instance_geometry]
    renderers = {rt: PreloadedRenderer(scene, SMALL, culling=True, ray_tracing=rt, culling_bounds=bounds) for rt in (False, True)}
    plain = PreloadedRenderer(scene, SMALL)
    seen = {"out": 0, "cut": 0, "in": 0, "dropped": 0, "coarser": 0}
    for cam in random_cameras(rng, 6):
        frustum = cull_frustum(cam, mode)
        in_view = in_frustum(roots, root_boxes, arrays_np.instance_transform, arrays_np.instance_scale, frustum)
        for px in (0.5, 4.0):
            thr = cam.threshold(px)
            pi, pc, _ = _rendered(plain, plain.view(cam, px))
            for rt, r in renderers.items():
                inst, cl, stats = _rendered(r, r.view(cam, px))
                want = _per_instance(scene, cam, thr, frustum=frustum, ray_tracing=rt)
                for i, w in enumerate(want):
                    got = np.sort(cl[inst == i] - offsets[scene.instance_geometry[i]])
                    assert np.array_equal(got, w), (rt, i)
                    full = np.sort(pc[pi == i] - offsets[scene.instance_geometry[i]])
                    if rt:
                        # Out of view: the test with threshold * 2 and no culling; in view: unchanged.
                        scaled = _per_instance(scene, cam, thr, error_scale=1.0 if in_view[i] else 2.0)[i]
                        assert np.array_equal(w, scaled if not in_view[i] else full)
                        seen["coarser"] += int(not in_view[i] and w.size < full.size)
                    else:
                        assert np.isin(w, full).all()  # culling only removes clusters
                        seen["out"] += int(not in_view[i])
                        seen["in"] += int(in_view[i] and w.size == full.size)
                        seen["cut"] += int(in_view[i] and 0 < w.size < full.size)
                        seen["dropped"] += full.size - w.size
                        if not in_view[i]:
                            assert w.size == 0
                vi, vc = traverse_vectorized(arrays_np, cam.position, thr, cam.near, frustum=frustum, ray_tracing=rt)
                key = lambda a, b: np.sort(a.astype(np.int64) * 10**9 + b)  # noqa: E731
                assert np.array_equal(key(vi, vc), key(inst, cl)), rt
                assert stats["rendered_triangles"] == int(arrays_np.cluster_link[cl, 1].sum())
    # The views really exercised every case: instances out of view, cut by a plane, whole.
    assert seen["out"] > 0 and seen["cut"] > 0 and seen["in"] > 0 and seen["coarser"] > 0


def _corners(box):
    """(N, 8, 3) float64 corners of boxes (N, 6), corner n taking hi on axis a where bit a of n is set."""
    lo, hi = box[:, None, :3].astype(np.float64), box[:, None, 3:].astype(np.float64)
    pick = np.array([[(n >> a) & 1 for a in range(3)] for n in range(8)], bool)
    return np.where(pick[None], hi, lo)


def test_box_rule_is_the_frustum_in_float64_away_from_the_planes():
    """The float32 8-corner rule says what exact geometry says (every corner outside one of
    the camera's planes, in float64 from `Camera.frustum_planes()`), where every corner's
    distance to every plane is larger than float32 rounding; and the culling matrix puts the
    near plane at depth 1, the far plane at 0."""
    rng = np.random.default_rng(3)
    for cam in random_cameras(rng, 6, fovs=(30.0, 60.0, 90.0)):
        lo = rng.normal(size=(3000, 3)) * 6
        box = np.concatenate([lo, lo + rng.uniform(0.0, 3.0, size=(3000, 3))], axis=1).astype(np.float32)
        world = _corners(box)
        planes = cam.frustum_planes()
        with np.errstate(invalid="ignore"):
            side = world @ planes[:, :3].T + planes[:, 3]  # (N, 8, 6)
        margin = np.nan_to_num(np.abs(side), posinf=np.inf).min(axis=(1, 2))
        keep = margin > 1e-3
        want = ~np.any(np.all(side < 0, axis=1), axis=1)
        got = box_in_frustum(box, np.eye(3, 4), cull_frustum(cam, "frustum"))
        assert np.array_equal(got[keep], want[keep])
        assert 0 < got[keep].sum() < keep.sum()
    cam = js.Camera((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), near=0.5, far=40.0)
    clip = cam.cull_matrix() @ np.array([[0.3, -0.1, -0.5, 1.0], [2.0, 1.0, -40.0, 1.0], [0.0, 1.0, -2.0, 1.0]]).T
    np.testing.assert_allclose(clip[2] / clip[3], [1.0, 0.0, 0.5 * 38.0 / (2.0 * 39.5)], rtol=1e-12)
    assert clip[1, 2] < 0  # y points down the screen, as the sample's flipped projection
    np.testing.assert_allclose(clip[3], [0.5, 40.0, 2.0])  # w: the distance along the view


def test_box_test_equals_the_oracle_bit_for_bit():
    """JAX's box test (per plane over all corners) and the oracle's (AND of per-corner
    outcodes) decide alike on boxes made to touch the frustum's planes, in every transform."""
    rng = np.random.default_rng(4)
    for k, cam in enumerate(random_cameras(rng, 4)):
        n = 4000
        # Corners on a plane: boxes that end where a point on a side plane lies.
        lo = (rng.normal(size=(n, 3)) * 4).astype(np.float32)
        box = np.concatenate([lo, lo + rng.uniform(0.0, 1.0, size=(n, 3)).astype(np.float32)], axis=1)
        xf = np.stack([np.concatenate([_rotation(rng) * 10 ** rng.uniform(-0.3, 0.3), rng.normal(size=(3, 1))], axis=1)
                       for _ in range(n)]).astype(np.float32)  # fmt: skip
        frustum = cull_frustum(cam, "frustum")
        want = box_in_frustum(box, xf, frustum)
        zero = jax.numpy.int32(0)
        got = jax.jit(lambda b, x, p, z: box_visible(b, instance_matrices(p, x, z), z))(box, xf, frustum, zero)
        assert np.array_equal(np.asarray(got), want)
        assert 0 < want.sum() < n


def test_render_preloaded_culling_api(assets):
    # A row of 10 copies along x (the random scenes' shapes, so nothing recompiles), seen from
    # its middle looking along +x: half of it ahead, half behind.
    row = [(0, np.concatenate([np.eye(3), [[3.0 * i - 13.5], [0.0], [0.0]]], axis=1)) for i in range(10)]
    scene = js.Scene.from_assets(assets, row)
    cam = js.Camera(eye=(0.0, 1.0, 0.0), target=(1.0, 1.0, 0.2), fov_y_degrees=40.0)
    px = 4.0
    full = js.render_preloaded(scene, cam, px, SMALL)
    culled = js.render_preloaded(scene, cam, px, SMALL, culling=True)
    rt = js.render_preloaded(scene, cam, px, SMALL, culling=True, ray_tracing=True)
    assert 0 < len(culled) < len(rt) < len(full)  # ray tracing keeps out-of-view instances, coarser
    spheres = js.render_preloaded(scene, cam, px, SMALL, culling=True, culling_bounds="spheres")
    assert 0 < len(spheres) < len(full)
    for i in range(scene.num_instances):
        t = scene.instance_transforms[i]
        for got, rt_on, frustum in ((culled, False, cam.cull_matrix()), (rt, True, cam.cull_matrix()),
                                    (spheres, False, cam.frustum_planes())):  # fmt: skip
            cull = dict(frustum=frustum.astype(np.float32), ray_tracing=rt_on)
            want = select_clusters(scene.assets[0], cam.position, cam.threshold(px), t, cam.near, **cull)
            assert np.array_equal(got.for_instance(i), want), (i, rt_on)
    with pytest.raises(ValueError, match="culled_error_scale"):
        js.render_preloaded(scene, cam, px, SMALL, culling=True, ray_tracing=True, culled_error_scale=0.5)


def turning_cameras(n, radius=6.0, size=(1600, 900)):
    """Beside the 2 x 2 grid, turning while drifting round it: the grid leaves and enters the
    view, now whole, now cut by a plane, now behind the eye."""
    out = []
    for f in range(n):
        a = 2.0 * math.pi * 1.5 * f / n
        eye = (radius * math.cos(0.3 * a), 1.0, radius * math.sin(0.3 * a))
        target = (eye[0] + math.cos(a), 0.8, eye[2] + math.sin(a))
        out.append(js.Camera(eye, target, fov_y_degrees=50.0, width=size[0], height=size[1]))
    return out


def run_both(scene, cams, static: dict, budgets: dict, px=1.0):
    """The JAX Streamer and the oracle, compared every frame (as test_streaming_oracle.py);
    with occlusion, the oracle draws its depth image at the same camera."""
    config = StreamingConfig(**CAPS, runtime=RuntimeConfig(**RT), culling=True, **static)
    jx = js.Streamer(scene, config, config.budgets(**budgets))
    kw = dict(CAPS, **RT, **static, **budgets, culling=True)
    kw.setdefault("loads_per_frame", config.max_loads)
    kw.setdefault("unloads_per_frame", config.max_unloads)
    ref = ReferenceStreamer(scene, **kw)
    for f, cam in enumerate(cams):
        got = jx.step(cam, px)
        raster = (camera_rows(cam), depth_map(cam)) if config.occlusion else None
        want = ref.step(cam.position, cam.threshold(1.0), px, cam.near, frustum=cull_frustum(cam, config.culling_mode),
                        raster=raster)  # fmt: skip
        jx.check()
        ref.check()
        assert_same_frame(got, want, jx, ref, f)
        rl = jx.rendered()
        assert np.array_equal(rl.instance_ids, ref.render_instance), f
        offsets = np.concatenate([[0], np.cumsum([a.num_clusters for a in scene.assets])])
        assert np.array_equal(rl.cluster_ids + offsets[scene.instance_geometry[rl.instance_ids]], ref.render_cluster), f
    return jx, ref


@pytest.fixture(scope="module")
def grid(assets):
    return js.Scene.grid(assets[0], 4, unique=True)


def oracle_history(scene, cams, px=1.0, **kw):
    ref = ReferenceStreamer(scene, **CAPS, **RT, **kw)
    mode = culling_mode(True, False, kw.get("culling_bounds", "boxes"))
    raster = (lambda c: (camera_rows(c), depth_map(c))) if kw.get("occlusion") else (lambda c: None)
    rows = [ref.step(c.position, c.threshold(1.0), px, c.near, frustum=cull_frustum(c, mode), raster=raster(c))
            for c in cams]  # fmt: skip
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}


@pytest.mark.parametrize("bounds", ["boxes", "spheres"])
def test_streaming_culling_matches_the_oracle(grid, bounds):
    cams = turning_cameras(40)
    jx, _ = run_both(grid, cams, dict(culling_bounds=bounds), dict(age_threshold=4))
    h = jx.history
    assert h["loads_served"].sum() > 20 and h["unloads_served"].sum() > 5
    # Culled groups are never requested: against the same path without culling, fewer loads.
    off = oracle_history(grid, cams, age_threshold=4)
    assert h["loads_requested"].sum() < off["loads_requested"].sum()
    assert h["rendered_clusters"].sum() < off["rendered_clusters"].sum()
    # replay's inputs (frame_inputs) cull with the same one-frame-old frustum as stepping.
    from jaxstream.host.streamer import frame_inputs

    inputs = frame_inputs(cams, 1.0, jx.config)
    assert inputs.culled_error_scale is None
    for f in range(len(cams)):
        want = cull_frustum(cams[max(f - 1, 0)], jx.config.culling_mode)
        assert np.array_equal(np.asarray(inputs.frustum[f]), want), f


def test_streaming_occlusion_matches_the_oracle(grid):
    """HiZ occlusion culling while streaming: the JAX frame equals the oracle frame for frame
    (its own pyramid, depth image and box tests), with a triangle capacity some frames
    overflow (the clusters past it not drawn); occlusion culls more than the frustum alone."""
    size = (160, 90)
    cams = turning_cameras(24, size=size)
    occ = dict(occlusion=True, occlusion_viewport=size, occlusion_triangles=3000)
    jx, ref = run_both(grid, cams, occ, dict(age_threshold=4))
    h = jx.history
    assert h["loads_served"].sum() > 20 and h["unloads_served"].sum() > 5
    assert h["occlusion_undrawn_clusters"].max() > 0 and h["occlusion_drawn_triangles"].max() <= 3000
    frustum = oracle_history(grid, cams, culling=True, age_threshold=4)
    assert h["rendered_clusters"].sum() < frustum["rendered_clusters"].sum()
    assert h["loads_requested"].sum() <= frustum["loads_requested"].sum()


@pytest.mark.parametrize("order", [dict(request_order="chunks"), dict(load_order="error")], ids=["chunks", "error"])
def test_streaming_two_pass_matches_the_oracle(grid, order):
    """Two-pass culling while streaming: the JAX frame equals the oracle frame for frame, both
    passes' requests in one list (each pass's "chunks" order, or load_order "error" over both), a triangle
    capacity some passes overflow. Turning, the second pass renders what the first culled
    with the last frame's view: over the path it renders more than the single pass."""
    size = (160, 90)
    cams = turning_cameras(24, size=size)
    occ = dict(occlusion=True, occlusion_viewport=size, occlusion_triangles=3000, two_pass=True, **order)
    jx, _ = run_both(grid, cams, occ, dict(age_threshold=4))
    h = jx.history
    assert h["loads_served"].sum() > 20 and h["unloads_served"].sum() > 5
    assert h["occlusion_second_pass_clusters"].max() > 0 and h["occlusion_undrawn_clusters"].max() > 0
    one = oracle_history(grid, cams, culling=True, age_threshold=4, occlusion=True, occlusion_viewport=size,
                         occlusion_triangles=3000, **order)  # fmt: skip
    assert "occlusion_second_pass_clusters" not in one
    assert h["rendered_clusters"].sum() > one["rendered_clusters"].sum()


def test_streaming_culling_ray_tracing_matches_the_oracle(grid):
    cams = turning_cameras(24)
    jx, _ = run_both(grid, cams, CLAS, {}, px=8.0)
    h = jx.history
    off = oracle_history(grid, cams, px=8.0, **CLAS)
    # Nothing is dropped, only coarser: fewer clusters rendered, but never none.
    assert h["rendered_clusters"].min() > 0
    assert h["rendered_clusters"].sum() < off["rendered_clusters"].sum()


def test_requests_stay_in_view(grid):
    """A still camera: every group ever requested has its leaf's box in view (one instance
    per geometry here), so nothing outside the frustum is loaded."""
    cam = turning_cameras(48)[20]  # the grid partly in view
    config = StreamingConfig(**CAPS, runtime=RuntimeConfig(**RT), culling=True)
    st = js.Streamer(grid, config)
    arrays = scene_arrays(grid, to_device=False, culling="frustum")
    requested = set()
    for _ in range(8):
        st.step(cam)
        req = jax.device_get(st.host.requests)
        for lst, n in zip(req.load_list, req.load_count):
            requested.update(int(g) for g in lst[: min(int(n), lst.size)])
    assert requested
    groups = np.array(sorted(requested))
    geometry = arrays.group_link[groups, 2]
    inst = np.array([int(np.flatnonzero(grid.instance_geometry == g)[0]) for g in geometry])
    xf = arrays.instance_transform[inst]
    leaf = np.full(arrays.group_link.shape[0], -1)
    is_leaf = arrays.node_link[:, 2] >= 0
    leaf[arrays.node_link[is_leaf, 2]] = np.flatnonzero(is_leaf)
    visible = box_in_frustum(arrays.node_box[leaf[groups]], xf, cam.cull_matrix().astype(np.float32))
    assert visible.all()


def test_culling_off_compiles_to_nothing(assets):
    """Off, no frustum input, no boxes or cluster spheres and none of the plane tests exist in
    the traversal's program; each mode has only its own part. (The lowered program: what is
    absent there cannot appear after compiling.)"""
    from jaxstream.runtime.frame import preloaded_frame

    scene = js.Scene.grid(assets[0], 5)  # 5 instances: no (instances, 4) array reads as a 4 x 4 matrix
    cam = js.Camera(eye=(0.0, 1.0, 6.0), target=(0.0, 0.0, 0.0))

    def program(culling, rt, bounds="boxes"):
        r = PreloadedRenderer(scene, SMALL, culling=culling, ray_tracing=rt, culling_bounds=bounds)
        return preloaded_frame.lower(r.arrays, r.view(cam), r.work, r.config, r.shape, r.culling).as_text(), r

    off, r_off = program(False, False)
    boxes, r_bx = program(True, False)
    scaled, r_rt = program(True, True)
    spheres, r_sp = program(True, False, "spheres")
    assert all(x is None for x in (r_off.arrays.cluster_sphere, r_off.arrays.node_box, r_off.arrays.cluster_box))
    assert r_bx.arrays.cluster_box is not None and r_bx.arrays.node_box is not None and r_bx.arrays.cluster_sphere is None
    assert r_rt.arrays.node_box is not None and r_rt.arrays.cluster_box is None  # ray tracing tests instances only
    assert r_sp.arrays.cluster_sphere is not None and r_sp.arrays.node_box is None
    c, n = r_bx.arrays.num_clusters, r_bx.arrays.node_link.shape[0]
    assert "<4x4xf32>" not in off + spheres and "<4x4xf32>" in boxes and "<4x4xf32>" in scaled
    assert "<6x4xf32>" not in off + boxes + scaled and "<6x4xf32>" in spheres
    assert f"{c}x6xf32" in boxes and f"{c}x6xf32" not in off + scaled + spheres
    assert f"{n}x6xf32" in boxes + scaled and f"{n}x6xf32" not in off + spheres
    assert f"{c}x4xf32" in spheres and f"{c}x4xf32" not in off + boxes + scaled
    assert off.count("compare") < scaled.count("compare") < boxes.count("compare")
    # The streaming frame: the same switch.
    from jaxstream.host.drivers import setup
    from jaxstream.host.step import frame, frame_inputs

    def device_program(config):
        s = setup(scene, config)
        inp = jax.tree_util.tree_map(lambda x: x[0], frame_inputs([cam], 1.0, s.config))
        return jax.jit(frame).lower(s.model, s.state, inp, s.budgets).as_text()

    base = dict(CAPS, runtime=SMALL)
    plain = device_program(StreamingConfig(**base))
    assert "<4x4xf32>" not in plain and "<6x4xf32>" not in plain
    frustum = device_program(StreamingConfig(**base, culling=True))
    assert "<4x4xf32>" in frustum
    assert "<6x4xf32>" in device_program(StreamingConfig(**base, culling=True, culling_bounds="spheres"))
    # Occlusion: off, no pyramid in the state and none of its ops (its flat texels, the depth
    # image, the triangles) in the program; on, all of them.
    from jaxstream.runtime.occlusion import HizLayout

    port = (56, 30)  # a layout of 28 x 15 texels at level 0: 620 in all
    texels = HizLayout(*port).texels
    occ = StreamingConfig(**base, culling=True, occlusion=True, occlusion_viewport=port, occlusion_triangles=1000)
    assert setup(scene, StreamingConfig(**base, culling=True)).state.hiz is None
    assert setup(scene, occ).state.hiz.shape == (texels,) and setup(scene, StreamingConfig(**base)).model.occluders is None
    cam_occ = js.Camera(eye=(0.0, 1.0, 6.0), target=(0.0, 0.0, 0.0), width=port[0], height=port[1])
    s = setup(scene, occ)
    inp = jax.tree_util.tree_map(lambda x: x[0], frame_inputs([cam_occ], 1.0, s.config))
    on = jax.jit(frame).lower(s.model, s.state, inp, s.budgets).as_text()
    for marker in (f"<{texels}xf32>", f"<{port[1]}x{port[0]}xf32>", "<1000x3x3xf32>"):
        assert marker in on and marker not in frustum + plain, marker
    # Two passes: this frame's own view-projection is an input only then, and the depth is
    # drawn twice (the first pass's clusters, then the second's), each of at most 1000 triangles.
    s = setup(scene, occ.replace(two_pass=True))
    inp = jax.tree_util.tree_map(lambda x: x[0], frame_inputs([cam_occ], 1.0, s.config))
    assert inp.now_frustum is not None and frame_inputs([cam_occ], 1.0, occ).now_frustum is None
    twice = jax.jit(frame).lower(s.model, s.state, inp, s.budgets).as_text()
    draws = lambda text: text.count("<1000x3x3xf32>")  # noqa: E731
    assert draws(twice) >= 2 * draws(on) > 0


def test_bad_culling_settings_are_refused(grid):
    with pytest.raises(ValueError, match="culling must be True or False"):
        StreamingConfig(culling="yes")
    with pytest.raises(ValueError, match="culled_error_scale"):
        StreamingConfig(culling=True, ray_tracing=True, culled_error_scale=0.5)
    with pytest.raises(ValueError, match="culled_error_scale"):
        StreamingConfig(culled_error_scale=float("nan"))
    with pytest.raises(ValueError, match="culling_bounds"):
        StreamingConfig(culling=True, culling_bounds="cones")
    with pytest.raises(ValueError, match="occlusion=True needs culling=True"):
        StreamingConfig(occlusion=True)
    with pytest.raises(ValueError, match="occlusion=True tests boxes"):
        StreamingConfig(culling=True, occlusion=True, culling_bounds="spheres")
    with pytest.raises(ValueError, match="occlusion=True needs the raster path"):
        StreamingConfig(culling=True, occlusion=True, ray_tracing=True)
    with pytest.raises(ValueError, match="occlusion_viewport"):
        StreamingConfig(culling=True, occlusion=True, occlusion_viewport=(0, 10))
    with pytest.raises(ValueError, match="occlusion_triangles"):
        StreamingConfig(culling=True, occlusion=True, occlusion_triangles=0)
    with pytest.raises(ValueError, match="occlusion_viewport.*camera's viewport is 1600 x 900"):
        js.Streamer(grid, StreamingConfig(**CAPS, culling=True, occlusion=True)).step(turning_cameras(2)[0])
    ref = ReferenceStreamer(grid, **CAPS, culling=True)
    with pytest.raises(ValueError, match="frustum"):
        ref.step((0.0, 0.0, 5.0), 1e-3)
    with pytest.raises(ValueError, match="culling_bounds.*view-projection"):
        ref.step((0.0, 0.0, 5.0), 1e-3, frustum=np.zeros((6, 4)))  # planes where boxes are culled
    r = PreloadedRenderer(grid, SMALL, culling=True)
    cam = js.Camera(eye=(0.0, 1.0, 6.0), target=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="View.frustum"):
        r.run(js.runtime.view_of(cam))
    with pytest.raises(ValueError, match=r"View.frustum \(4, 4\)"):  # the planes of sphere culling
        r.run(js.runtime.view_of(cam, culling="frustum_spheres"))
