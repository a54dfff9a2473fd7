"""HiZ occlusion culling: the pyramid and the box test in JAX equal the NumPy oracle bit for bit
(random depth images of odd sizes and 1 x 1, random boxes: in view, crossing the eye plane,
tiny), the rules hold on cases built by hand, and the empty pyramid lets everything pass."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxstream as js
from jaxstream.lod.select import box_in_frustum, cull_matrices
from jaxstream.reference.occlusion import occlusion_parts, pyramid_levels, texture_side
from jaxstream.runtime.culling import instance_matrices
from jaxstream.runtime.occlusion import HizLayout, boxes_unoccluded, hiz_pyramid

ZERO = jnp.int32(0)


def _depth_image(rng, w, h):
    """Reversed-Z depth: blocks of depths in (0, 1], empty (0) pixels between them."""
    d = rng.uniform(0.001, 0.2, size=(h, w)).astype(np.float32)
    d[rng.random((h, w)) < 0.2] = 0.0
    return d


@pytest.mark.parametrize("size", [(1, 1), (2, 1), (1, 5), (3, 3), (7, 5), (16, 9), (33, 17), (64, 64), (97, 45)])
def test_pyramid_equals_the_oracle(size):
    rng = np.random.default_rng(size[0] * 131 + size[1])
    w, h = size
    depth = _depth_image(rng, w, h)
    flat = np.asarray(jax.jit(hiz_pyramid)(jnp.asarray(depth)))
    levels = pyramid_levels(depth)
    layout = HizLayout(w, h)
    assert layout.side == texture_side(w, h) and layout.levels == len(levels)
    assert [lv.shape[::-1] for lv in levels] == list(layout.sizes)
    np.testing.assert_array_equal(flat, np.concatenate([lv.reshape(-1) for lv in levels]))
    # The last level is the min of every texel level 0 reads (an odd last row or column is
    # not read, as in the sample: mip 0 is W // 2 x H // 2).
    rows, cols = max(2, 2 * (h // 2)), max(2, 2 * (w // 2))
    assert levels[-1].shape == (1, 1) and levels[-1][0, 0] == depth[:rows, :cols].min()


def test_layout_of_the_sample_view():
    """1152 x 562: 576 x 281 used inside a 1024 texture, 11 levels (down to 1 x 1)."""
    layout = HizLayout(1152, 562)
    assert (layout.side, layout.levels, layout.sizes[0], layout.sizes[-1]) == (1024, 11, (576, 281), (1, 1))
    assert layout.factors[0] == np.float32(576 / 1024) and layout.factors[3] == np.float32(279 / 1024)


def _camera(rng, w, h):
    far = math.inf if rng.random() < 0.5 else float(rng.uniform(20, 60))
    return js.Camera((0.0, 0.0, 0.0), tuple(rng.normal(size=3) * 0.05 + (0, 0, -1)), near=float(rng.uniform(0.05, 0.5)),
                     far=far, width=w, height=h)  # fmt: skip


def _boxes(rng, n):
    """Boxes in front of the eye and behind it, some crossing the eye plane, some tiny."""
    centre = rng.normal(size=(n, 3)) * (3, 3, 8) + (0, 0, -6)
    half = np.exp(rng.uniform(-7, 1, size=(n, 3)))
    return np.concatenate([centre - half, centre + half], axis=1).astype(np.float32)


def _transforms(rng, n):
    out = []
    for _ in range(n):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q * np.sign(np.diag(r)) * 10 ** rng.uniform(-0.3, 0.3)
        out.append(np.concatenate([q, rng.normal(size=(3, 1)) * 0.5], axis=1))
    return np.asarray(out, np.float32)


@pytest.mark.parametrize("size", [(1, 1), (5, 3), (40, 23), (97, 45), (128, 64)])
def test_box_test_equals_the_oracle(size):
    w, h = size
    rng = np.random.default_rng(w * 7 + h)
    n = 400
    cam = _camera(rng, w, h)
    view_proj = cam.cull_matrix().astype(np.float32)
    transforms = _transforms(rng, n)
    boxes = _boxes(rng, n)
    # Depths near those of the boxes (z / w = near / distance), so both outcomes occur.
    depth = (np.float32(cam.near) / rng.uniform(5, 7, size=(h, w))).astype(np.float32)
    depth[: h // 3, : w // 3] = 0.0
    mats = instance_matrices(jnp.asarray(view_proj), jnp.asarray(transforms), ZERO)
    parts = jax.jit(boxes_unoccluded, static_argnums=3)(jnp.asarray(boxes), mats, hiz_pyramid(jnp.asarray(depth)),
                                                        (w, h), ZERO)  # fmt: skip
    want = occlusion_parts(boxes, cull_matrices(transforms, view_proj), pyramid_levels(depth), (w, h))
    for name, got, exp in zip(parts._fields, parts, want):
        np.testing.assert_array_equal(np.asarray(got), exp, err_msg=name)
    # The frustum part is the frustum test's; the cases cover every part both ways.
    np.testing.assert_array_equal(np.asarray(parts.in_frustum), box_in_frustum(boxes, transforms, view_proj))
    for name, v in zip(parts._fields[:2], want[:2]):
        assert v.any() and (~v).any(), name
    if w * h > 100:  # a real image (in 1 x 1 nothing is wider than a pixel): sizes both ways, and
        # some valid boxes in view are hidden, some not
        assert want[2].any() and (~want[2]).any()
        valid = want[0] & want[1] & want[2]
        assert (valid & want[3]).any() and (valid & ~want[3]).any()


def test_hand_made_cases():
    """A wall at depth 0.5 hides a box behind it, not one in front; a box crossing the eye plane
    or the far plane is not tested (clip not valid); a box under a pixel is culled; nothing
    empty hides anything."""
    w, h = 64, 32
    cam = js.Camera((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), near=1.0, far=math.inf, width=w, height=h, fov_y_degrees=60.0)
    vp = cam.cull_matrix().astype(np.float32)
    ident = np.eye(3, 4, dtype=np.float32)
    wall = np.full((h, w), 0.5, np.float32)  # z / w = near / distance: a wall at distance 2
    boxes = np.array([
        [-0.5, -0.5, -6.0, 0.5, 0.5, -5.0],    # behind the wall
        [-0.2, -0.2, -1.6, 0.2, 0.2, -1.5],    # in front of it
        [-0.5, -0.5, -6.0, 0.5, 0.5, 1.0],     # crossing the eye plane
        [-1e-3, -1e-3, -6.0, 1e-3, 1e-3, -5.99],  # under a pixel
    ], np.float32)  # fmt: skip
    mats = instance_matrices(jnp.asarray(vp), jnp.asarray(np.broadcast_to(ident, (4, 3, 4))), ZERO)
    for depth, hidden in ((wall, [False, True, True, False]), (np.zeros_like(wall), [True, True, True, False])):
        t = boxes_unoccluded(jnp.asarray(boxes), mats, hiz_pyramid(jnp.asarray(depth)), (w, h), ZERO)
        assert np.asarray(t.visible).tolist() == hidden
        want = occlusion_parts(boxes, cull_matrices(ident, vp), pyramid_levels(depth), (w, h))
        assert np.array_equal(np.asarray(t.visible), want[0] & (~want[1] | (want[2] & want[3])))
    assert np.asarray(t.clip_valid).tolist() == [True, True, False, True]


def test_empty_pyramid_passes_every_valid_box():
    """With no depth (0 = far everywhere), the HiZ part passes every box: only the size test culls."""
    rng = np.random.default_rng(5)
    w, h = 96, 54
    cam = _camera(rng, w, h)
    boxes = _boxes(rng, 300)
    ident = np.broadcast_to(np.eye(3, 4, dtype=np.float32), (300, 3, 4))
    mats = instance_matrices(jnp.asarray(cam.cull_matrix().astype(np.float32)), jnp.asarray(ident), ZERO)
    t = boxes_unoccluded(jnp.asarray(boxes), mats, hiz_pyramid(jnp.zeros((h, w), jnp.float32)), (w, h), ZERO)
    valid = np.asarray(t.clip_valid)
    assert valid.any() and np.asarray(t.hiz)[valid].all()
    np.testing.assert_array_equal(np.asarray(t.visible), np.asarray(t.in_frustum & (~t.clip_valid | t.size)))


# ---------------------------------------------------------------------------- in the streaming frame

PORT = (96, 64)


@pytest.fixture(scope="module")
def walled():
    """A small sphere (geometry 1) behind a wall (geometry 0, a thin box between it and the
    camera at +z)."""
    import trimesh

    from jaxstream.lod import LodConfig, build_lod

    wall = trimesh.creation.box(extents=(4.0, 3.0, 0.2))
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.6)
    cfg = LodConfig(cluster_triangles=32, group_clusters=8)
    assets = [build_lod(np.asarray(m.vertices), np.asarray(m.faces), cfg) for m in (wall, ball)]
    place = lambda z: np.concatenate([np.eye(3), [[0.0], [0.0], [z]]], axis=1)  # noqa: E731
    return js.Scene.from_assets(assets, [(0, place(0.0)), (1, place(-3.0))])


def _camera_at(eye, target=(0.0, 0.0, -3.0)):
    return js.Camera(tuple(eye), tuple(target), width=PORT[0], height=PORT[1])


BESIDE, BEHIND, PAST = (8.0, 0.0, 4.0), (0.0, 0.0, 6.0), (0.0, 0.0, -1.0)  # the eye: ball seen, hidden, seen


def _walk(scene, cams, occlusion: bool, px=0.25):
    """Step a Streamer along `cams`; per frame: the ball's groups requested and its
    non-persistent groups resident."""
    from jaxstream.runtime import RuntimeConfig
    from jaxstream.runtime.scene_arrays import geometry_offsets

    config = js.StreamingConfig(max_groups=256, max_clusters=4096, age_threshold=4, culling=True, occlusion=occlusion,
                                occlusion_viewport=PORT, occlusion_triangles=8192,
                                runtime=RuntimeConfig(max_traversal_items=1 << 10, max_render_clusters=1 << 10))  # fmt: skip
    st = js.Streamer(scene, config)
    first = int(geometry_offsets(scene)["group"][1])
    persistent = np.asarray(st.tables.group_persistent)
    rows = []
    for f, cam in enumerate(cams):
        st.step(cam, px)
        req = jax.device_get(st.host.requests)
        k = int(np.flatnonzero(np.asarray(req.frame) == f)[0])
        asked = {int(g) for g in req.load_list[k][: min(int(req.load_count[k]), req.load_list.shape[1])]}
        s = jax.device_get(st.state)
        resident = {int(g) for g in s.resident_group if g >= 0}
        rows.append(dict(asked={g for g in asked if g >= first}, ball={g for g in resident if g >= first and not persistent[g]}))
    return rows


def test_hidden_instance_is_not_requested_and_unloads(walled):
    """Seen beside the wall, the ball loads; moved behind the wall, it is no longer requested
    and its groups unload after the age threshold (4 frames, with the latency); once the eye
    is past the wall it loads again. Frustum culling alone keeps it resident behind the wall."""
    cams = [_camera_at(BESIDE)] * 12 + [_camera_at(BEHIND)] * 16 + [_camera_at(PAST)] * 10
    on, off = _walk(walled, cams, True), _walk(walled, cams, False)
    assert on[11]["ball"] and on[11]["ball"] == off[11]["ball"]  # seen: the same groups resident
    # Behind the wall: from the second frame on (the first still tests against the frame before
    # the move), nothing of the ball is requested, and after the age threshold and the
    # latency nothing of it is resident; without occlusion it stays.
    assert all(not r["asked"] for r in on[14:28])
    assert not on[27]["ball"] and off[27]["ball"]
    # Past the wall: requested and loaded again.
    assert any(r["asked"] for r in on[28:]) and on[-1]["ball"]


def test_hidden_from_the_start_is_requested_only_in_the_first_frame(walled):
    """Behind the wall from the first frame: the empty pyramid of frame 0 hides nothing, so
    frame 0 requests the ball's coarse groups; no later frame requests any (frustum culling
    alone goes on requesting finer ones)."""
    cams = [_camera_at(BEHIND)] * 12
    on, off = _walk(walled, cams, True), _walk(walled, cams, False)
    assert on[0]["asked"] and on[0]["asked"] == off[0]["asked"]
    assert all(not r["asked"] for r in on[1:])
    assert any(r["asked"] for r in off[1:])
    assert not on[-1]["ball"] and off[-1]["ball"]


def _patch(cx, n=8, size=1.0, seed=0):
    """An n x n grid of quads (2 n^2 triangles) near the plane z = 0 (bumpy, so that its
    coarser levels have an error), centred at (cx, 0, 0)."""
    xs = np.linspace(-size / 2, size / 2, n + 1)
    bump = np.random.default_rng(seed).normal(size=(n + 1) ** 2) * 0.05
    v = np.array([(cx + x, y, 0.0) for y in xs for x in xs]) + np.outer(bump, (0.0, 0.0, 1.0))
    f = []
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            f += [(a, a + 1, a + n + 2), (a, a + n + 2, a + n + 1)]
    return v, np.array(f)


def test_group_with_every_cluster_culled_stays_alive():
    """Two patches far apart, one mesh: its finest group holds clusters of both, so its node's
    box spans the gap while each cluster's box lies on one side. Looking into the gap (a narrow
    view), the node is visible and every cluster is culled: the group is traversed, renders
    nothing, and stays resident (its age is reset every frame, as the sample resets it before
    the per-cluster tests). Turned away, its node is culled too, and it unloads."""
    from jaxstream.lod import LodConfig, build_lod
    from jaxstream.runtime import RuntimeConfig

    (v1, f1), (v2, f2) = _patch(-3.0, seed=1), _patch(3.0, seed=2)
    asset = build_lod(np.concatenate([v1, v2]), np.concatenate([f1, f2 + len(v1)]),
                      LodConfig(cluster_triangles=64, group_clusters=8))  # fmt: skip
    scene = js.Scene.from_assets([asset])
    finest = int(np.flatnonzero(asset.group_lod_level == 0)[0])
    clusters = np.arange(asset.group_cluster_offset[finest], asset.group_cluster_offset[finest] + asset.group_cluster_count[finest])
    into_gap = js.Camera((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), fov_y_degrees=20.0, width=PORT[0], height=PORT[1])
    away = js.Camera((0.0, 0.0, 5.0), (0.0, 0.0, 10.0), fov_y_degrees=20.0, width=PORT[0], height=PORT[1])
    ident = np.eye(3, 4, dtype=np.float32)
    vp = into_gap.cull_matrix().astype(np.float32)
    leaf = int(np.flatnonzero(asset.node_group == finest)[0])
    assert box_in_frustum(asset.node_box[leaf : leaf + 1], ident, vp)[0]
    assert not box_in_frustum(asset.cluster_box[clusters], ident, vp).any()
    config = js.StreamingConfig(max_groups=64, max_clusters=1024, age_threshold=4, culling=True, occlusion=True,
                                occlusion_viewport=PORT, occlusion_triangles=4096,
                                runtime=RuntimeConfig(max_traversal_items=256, max_render_clusters=256))  # fmt: skip
    st = js.Streamer(scene, config)
    for f in range(20):
        st.step(into_gap, 0.05)
        if f >= 4:  # loaded by then (latency 2): resident, traversed (age 1 after the filter), nothing drawn of it
            s = jax.device_get(st.state)
            assert s.address[finest] >= 0 and s.resident_age[s.address[finest]] == 1, f
            assert not np.isin(st.rendered().cluster_ids, clusters).any(), f
    for _ in range(8):
        st.step(away, 0.05)
    assert jax.device_get(st.state).address[finest] < 0


def test_render_preloaded_occlusion(walled):
    """Everything resident: behind the wall the ball is drawn on a first frame (nothing drawn
    yet to hide it) and hidden on the second (`render_preloaded(occlusion=True)` renders the
    camera twice); beside the wall it stays. Occlusion needs raster box culling."""
    from jaxstream.runtime import PreloadedRenderer, RuntimeConfig

    small = RuntimeConfig(max_traversal_items=1 << 10, max_render_clusters=1 << 10)
    behind, beside = _camera_at(BEHIND), _camera_at(BESIDE)
    frustum = js.render_preloaded(walled, behind, 0.25, small, culling=True)
    occluded = js.render_preloaded(walled, behind, 0.25, small, culling=True, occlusion=True)
    assert len(frustum.for_instance(1)) and not len(occluded.for_instance(1))
    assert np.array_equal(occluded.for_instance(0), frustum.for_instance(0))  # the wall itself
    assert occluded.stats["occlusion_drawn_triangles"] > 0
    seen = js.render_preloaded(walled, beside, 0.25, small, culling=True, occlusion=True)
    assert np.array_equal(seen.for_instance(1), js.render_preloaded(walled, beside, 0.25, small, culling=True).for_instance(1))
    r = PreloadedRenderer(walled, small, culling=True, occlusion=True)
    first, second = r.render(behind, 0.25), r.render(behind, 0.25)
    assert len(first.for_instance(1)) and not len(second.for_instance(1))
    with pytest.raises(ValueError, match="occlusion=True needs culling=True"):
        PreloadedRenderer(walled, small, culling=True, ray_tracing=True, occlusion=True)


def _picture(scene, cam, render_list):
    from jaxstream.render import render_picture

    return render_picture(scene, cam, render_list, mode="lod", legend=False).image


def test_two_pass_picture_equals_the_frustum_picture(walled):
    """The eye jumps from behind the wall (the ball hidden) to beside it. On the jump's frame
    one pass, testing against the last frame's view and depth, leaves the ball out; two passes
    draw it, and their picture equals frustum culling's pixel for pixel, on that frame and on
    the settled frames after it. While streaming too: a settled frame's picture with two
    passes equals frustum culling's."""
    from jaxstream.runtime import PreloadedRenderer, RuntimeConfig

    small = RuntimeConfig(max_traversal_items=1 << 10, max_render_clusters=1 << 10)
    behind, beside = _camera_at(BEHIND), _camera_at(BESIDE)
    one = PreloadedRenderer(walled, small, culling=True, occlusion=True)
    two = PreloadedRenderer(walled, small, culling=True, occlusion=True, two_pass=True)
    frustum = PreloadedRenderer(walled, small, culling=True)
    for r in (one, two):
        r.render(behind, 0.25), r.render(behind, 0.25)
    want = frustum.render(beside, 0.25)
    jump_one, jump_two = one.render(beside, 0.25), two.render(beside, 0.25)
    assert len(want.for_instance(1)) and not len(jump_one.for_instance(1))  # one pass: a hole
    assert jump_two.stats["occlusion_second_pass_clusters"] >= len(want.for_instance(1)) > 0
    assert "occlusion_second_pass_clusters" not in jump_one.stats
    assert np.array_equal(_picture(walled, beside, jump_two), _picture(walled, beside, want))
    assert not np.array_equal(_picture(walled, beside, jump_one), _picture(walled, beside, want))
    for _ in range(2):  # settled: the first pass finds everything, the second adds nothing
        settled = two.render(beside, 0.25)
        assert np.array_equal(_picture(walled, beside, settled), _picture(walled, beside, want))
    assert settled.stats["occlusion_second_pass_clusters"] == 0
    # Streaming: the eye behind the wall, then beside it until settled.
    config = dict(max_groups=256, max_clusters=4096, age_threshold=4, culling=True, occlusion_viewport=PORT,
                  occlusion_triangles=8192, runtime=small)  # fmt: skip
    streamers = [js.Streamer(walled, js.StreamingConfig(**config, **extra))
                 for extra in ({}, dict(occlusion=True, two_pass=True))]  # fmt: skip
    for st in streamers:
        for cam in [behind] * 6 + [beside] * 14:
            st.step(cam, 0.25)
        assert st.history["loads_requested"][-4:].sum() == 0  # settled
    pictures = [_picture(walled, beside, st.rendered()) for st in streamers]
    assert np.array_equal(pictures[0], pictures[1]) and (pictures[0] != pictures[0][0, 0]).any()


@pytest.mark.slow
@pytest.mark.parametrize("two_pass", [False, True])
def test_sweep_with_occlusion_equals_replay(two_pass):
    """A sweep (vmap over settings) with occlusion culling, one pass or two: each setting's
    stats equal its own replay's bit for bit (the pyramid is per setting state)."""
    from jaxstream.lod import LodConfig, build_lod
    from jaxstream.lod import procedural as P
    from jaxstream.runtime import RuntimeConfig

    scene = js.Scene.grid(build_lod(*P.demo_mesh(2000), LodConfig(cluster_triangles=16, group_clusters=8)), 4, unique=True)
    lo, hi = scene.bounds()
    c = (lo + hi) / 2
    cams = [js.Camera(tuple(c + np.array([0.3 * f, 1.0, 5.0])), tuple(c), width=64, height=40) for f in range(6)]
    cfg = js.StreamingConfig(max_groups=512, max_clusters=1 << 13, culling=True, occlusion=True, occlusion_viewport=(64, 40),
                             occlusion_triangles=4096, two_pass=two_pass,
                             runtime=RuntimeConfig(max_traversal_items=1 << 11, max_render_clusters=1 << 11))  # fmt: skip
    rows = js.sweep(scene, [dict(age_threshold=2), dict(age_threshold=8, pixel_error=0.5)], cams, cfg)
    for r, (age, px) in zip(rows, ((2, 1.0), (8, 0.5))):
        h = js.replay(scene, cfg.replace(age_threshold=age), cams, pixel_error=px)
        assert h["occlusion_drawn_triangles"].max() > 0
        for k in h:
            assert np.array_equal(np.asarray(r[k]), np.asarray(h[k])), k
