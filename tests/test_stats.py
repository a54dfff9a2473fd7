"""The frame's typed statistics (host/stats.py): every field reaches the raw and public forms,
no name is used twice or shared with a budget, the packed read-back is exact, and tracing the
frame writes no module-level state."""

from __future__ import annotations

import dataclasses

import chex
import jax
import numpy as np
import pytest

import jaxstream as js
from jaxstream.config import StreamingConfig
from jaxstream.host import stats as stats_module
from jaxstream.host import streamer as streamer_module
from jaxstream.host.drivers import setup
from jaxstream.host.stats import FrameStats, finish_stats, packer
from jaxstream.host.step import camera_inputs, frame
from jaxstream.lod import build_lod
from jaxstream.lod import procedural as P
from jaxstream.runtime import RuntimeConfig
from jaxstream.runtime.streaming import StreamingBudgets

SMALL = dict(max_groups=64, max_clusters=1 << 11, max_request_candidates=256,
             runtime=RuntimeConfig(max_traversal_items=1 << 10, max_render_clusters=1 << 10))  # fmt: skip
# Each optional record of FrameStats / HostStats on at least once.
CONFIGS = {
    "default": {},
    # sectors of 32 << 7 units of 128 B (512 KiB)
    "ray tracing, coarse to fine, transients": dict(ray_tracing=True, load_order="coarse_to_fine", transients=True,
                                                    clas_sector_shift=7, clas_initial_bytes=1 << 20,
                                                    clas_max_bytes=4 << 20, clas_grow_bytes=1 << 19),
    "queue, async, exact sums": dict(task_model="queue", async_transfer=True, storage_model="sum", cluster_ids="count"),
    "culling, occlusion": dict(culling=True, occlusion=True, occlusion_triangles=4096),
}  # fmt: skip


@pytest.fixture(scope="module")
def scene():
    return js.Scene.grid(build_lod(*P.demo_mesh(400)), 4, unique=True)


def fields_of(record, prefix=""):
    """(path, value) of every leaf field of a stats record, None sub-records skipped."""
    for f in dataclasses.fields(record):
        v = getattr(record, f.name)
        if v is None:
            continue
        if dataclasses.is_dataclass(v):
            yield from fields_of(v, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", f.name, v


def one_frame(scene, kw):
    s = setup(scene, StreamingConfig(**SMALL, **kw))
    lo, hi = scene.bounds()
    cam = js.Camera(eye=tuple((lo + hi) / 2 + np.array([0.0, 0.5, 2.0])), target=tuple((lo + hi) / 2))
    inp = camera_inputs(cam, 1.0, s.config)
    state, _, stats = jax.jit(frame)(s.model, s.state, inp, s.budgets)
    return s, inp, stats


@pytest.mark.parametrize("name", list(CONFIGS))
def test_every_field_reaches_the_raw_and_public_forms(scene, name):
    s, inp, stats = one_frame(scene, CONFIGS[name])
    leaves = list(fields_of(stats))
    names = [n for _, n, _ in leaves]
    assert len(names) == len(set(names)), "a statistic's name is used by two records"
    raw = stats.to_raw()
    assert set(raw) == set(names)
    chex.assert_tree_all_finite(raw)
    public = finish_stats(jax.device_get(raw))
    for path, n, v in leaves:  # every field reaches the public dict, units converted by name
        if n.endswith("_units"):
            key = n[: -len("_units")] + "_bytes"
            assert np.array_equal(public[key], np.asarray(v).astype(np.int64) * 16), path
        elif n == "delivered_error_sum_px":
            assert "delivered_error_mean_px" in public
        elif n in ("host_wait_ticks", "clock_ticks_per_frame"):
            assert "host_wait_frames" in public
        else:
            assert np.array_equal(public[n], np.asarray(v)), path
    assert not [k for k in public if k.endswith("_units")]
    # A budget and a statistic never share a name (budgets: StreamingBudgets' fields and the
    # config's budget defaults).
    budgets = {f.name for f in dataclasses.fields(StreamingBudgets)}
    budgets |= {"transfer_bytes_per_frame", "geometry_bytes", "age_threshold", "transfer_bandwidth"}
    assert not budgets & (set(raw) | set(public)), budgets & (set(raw) | set(public))
    # The optional records exist exactly with their effects.
    assert (stats.clas is not None) == s.config.ray_tracing
    assert (stats.transients is not None) == s.config.transients
    assert (stats.orphan_loads is not None) == (s.config.load_order == "coarse_to_fine")
    assert (stats.host.storage is not None) == (s.config.storage_model == "blocks")
    assert (stats.occlusion is not None) == s.config.occlusion


def test_packed_read_back_is_exact(scene):
    s, inp, stats = one_frame(scene, CONFIGS["ray tracing, coarse to fine, transients"])
    shape = jax.eval_shape(lambda m, st, i, b: frame(m, st, i, b)[2], s.model, s.state, inp, s.budgets)
    assert isinstance(shape, FrameStats)
    pack, unpack = packer(shape)
    got = jax.device_get(unpack(*jax.jit(pack)(stats)))
    want = jax.device_get(stats.to_raw())
    assert set(got) == set(want)
    for k in want:
        assert np.asarray(got[k]).dtype.kind == np.asarray(want[k]).dtype.kind and got[k] == want[k], k


def test_tracing_the_frame_writes_no_module_state(scene):
    """Tracing (eval_shape, jit) of the frame leaves the modules' globals as they were: the
    stats layout is made on the host from the abstract value, outside any trace."""
    s = setup(scene, StreamingConfig(**SMALL, transients=True))
    lo, hi = scene.bounds()
    inp = camera_inputs(js.Camera(eye=tuple(hi + 1.0), target=tuple(lo)), 1.0, s.config)

    def snapshot():
        out = {}
        for mod in (stats_module, streamer_module):
            for k, v in vars(mod).items():
                if isinstance(v, (dict, list, set)):
                    out[(mod.__name__, k)] = repr(sorted(map(repr, v)) if isinstance(v, set) else v)
        return out

    before = snapshot()
    jax.eval_shape(frame, s.model, s.state, inp, s.budgets)
    jax.jit(frame).lower(s.model, s.state, inp, s.budgets)
    assert snapshot() == before
