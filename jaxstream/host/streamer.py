"""The thin stateful wrapper: a `Streamer` steps one scene frame by frame.

Each `step(camera)` runs the one frame function (`step.frame`, the host's decisions then the
device's passes) as one jitted call over the streaming state and reads the frame's statistics
back in two transfers (`stats.packer`). `replay`, `replay_chunked` and `sweep` (host/drivers.py)
run the same function inside a `lax.scan`, so stepping and replaying give the same frames bit
for bit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..runtime.frame import RenderList
from ..runtime.scene_arrays import geometry_offsets
from ..config import StreamingConfig
from ..runtime.streaming import StreamingBudgets, StreamingState, UpdateTask
from ..runtime.types import ERROR_BITS
from .invariants import StreamingError, check_invariants
from .plan import HostState
from .drivers import (
    CompiledReplay,
    Setup,
    batched_call,
    check_frames,
    replay,
    replay_chunked,
    resolve_settings,
    setup,
    sweep,
    sweep_call,
)
from .stats import WARNINGS, finish_stats, packer
from .step import FrameInputs, Model, ModelParts, State, camera_inputs, check_pixel_error, frame, frame_inputs

__all__ = [
    "Streamer",
    "replay",
    "replay_chunked",
    "sweep",
    "sweep_call",
    "setup",
    "Setup",
    "CompiledReplay",
    "resolve_settings",
    "batched_call",
    "FrameInputs",
    "frame_inputs",
    "camera_inputs",
    "finish_stats",
    "StreamingError",
    "WARNINGS",
]


def step_packed(model: Model, state: State, inputs: FrameInputs, budgets: StreamingBudgets, pack):
    """One frame, its statistics packed into an int32 and a float32 vector (`stats.packer`):
    what `Streamer.step` runs, jitted by `jit_frame`."""
    state, task, stats = frame(model, state, inputs, budgets)
    return state, task, pack(stats)


def jit_frame(fn=step_packed):
    """`fn` (with `step_packed`'s arguments) jitted as the Streamer runs it: the state
    donated, the packer static. A test wraps `step_packed` first (to count its traces)."""
    return jax.jit(fn, donate_argnames=("state",), static_argnames=("pack",))


_step_packed = jit_frame()


_PACKERS: dict = {}  # (static, shape) -> (pack, unpack): the layout of a frame's statistics


def _packer(model: Model, state: State, inputs: FrameInputs, budgets: StreamingBudgets):
    """The frame's statistics layout, from its abstract value (computed on the host, once per
    static settings and scene shape; nothing is recorded while tracing)."""
    key = (model.static, model.shape)
    if key not in _PACKERS:
        shape = jax.eval_shape(lambda m, s, i, b: frame(m, s, i, b)[2], model, state, inputs, budgets)
        _PACKERS[key] = packer(shape)
    return _PACKERS[key]


class Streamer(ModelParts):
    """Holds the streaming state of one scene and steps it frame by frame.

    `step(camera)` runs the host's decisions and one device frame and returns that frame's
    stats; `history` collects them as NumPy arrays; `check()` verifies every invariant.
    What the last frame did is public: `last_camera`, `last_task` (the update it applied),
    `last_stats`, `frames_run`.
    """

    def __init__(self, scene, config: StreamingConfig | None = None, budgets: StreamingBudgets | None = None,
                 start_frame: int = 0):  # fmt: skip
        """`start_frame`: the frame counter's first value (0, as the sample; a large one tests
        the counter near its int32 limit, `invariants.FRAME_LIMIT`)."""
        self.scene = scene
        self.setup = setup(scene, config, budgets)
        self.config, self.budgets, self.model = self.setup.config, self.setup.budgets, self.setup.model
        if isinstance(start_frame, bool) or not isinstance(start_frame, (int, np.integer)) or start_frame < 0:
            raise ValueError(f"Streamer: start_frame must be an int >= 0, got {start_frame!r}")
        check_frames(1, self.static, int(start_frame))
        self.carry = self.setup.state
        if start_frame:
            st = dataclasses.replace(self.carry.state, frame=jnp.int32(start_frame))
            self.carry = dataclasses.replace(self.carry, state=st)
        self._frame = int(start_frame)  # the next frame's number (kept here: no device read per step)
        self._cluster_offset = geometry_offsets(scene)["cluster"][:-1]
        self._rows: list[dict] = []
        self.last_camera = None  # culling uses the previous frame's frustum, as the sample does
        self.last_task: UpdateTask | None = None  # the update applied in the last frame (its loads)
        # The jitted frame (module-level: Streamers of the same static settings share compiled
        # code); a subclass may wrap it (a benchmark times it).
        self.frame_fn = _step_packed

    # ---- what the Streamer holds (static, shape, arrays, tables: ModelParts)
    @property
    def state(self) -> StreamingState:
        return self.carry.state

    @property
    def host(self) -> HostState:
        return self.carry.host

    @property
    def frames_run(self) -> int:
        return len(self._rows)

    @property
    def last_stats(self) -> dict | None:
        return dict(self._rows[-1]) if self._rows else None

    # ---- stepping
    def step(self, camera, pixel_error: float = 1.0, ahead=None) -> dict:
        """One frame. `ahead` (load_order "prefetch"): the camera `prefetch_frames` ahead on
        the path, whose missing groups are requested after the frame's own (default `camera`
        itself: without a known path nothing is prefetched beyond the frame's view)."""
        check_frames(1, self.static, self._frame)
        check_pixel_error(pixel_error)
        inp = camera_inputs(camera, pixel_error, self.config, self.last_camera or camera, ahead)
        self.last_camera = camera
        pack, unpack = _packer(self.model, self.carry, inp, self.budgets)
        self.carry, self.last_task, (ints, floats) = self.frame_fn(self.model, self.carry, inp, self.budgets, pack=pack)
        ints, floats = jax.device_get((ints, floats))
        stats = {k: v.item() for k, v in finish_stats(unpack(ints, floats)).items()}
        self._rows.append(stats)
        self._frame += 1
        if stats["request_error_bits"]:
            raise StreamingError(f"frame {stats['frame']}: the device reported {describe_bits(stats['request_error_bits'])}")
        return stats

    def run(self, cameras, pixel_error: float = 1.0) -> dict:
        """Step through a camera path (with load_order "prefetch", each frame prefetches the
        path's camera `prefetch_frames` ahead, as `replay` does)."""
        cameras = list(cameras)
        k = self.static.prefetch_frames
        for f, cam in enumerate(cameras):
            self.step(cam, pixel_error, cameras[min(f + k, len(cameras) - 1)] if k else None)
        return self.history

    @property
    def history(self) -> dict:
        if not self._rows:
            return {}
        return {k: np.array([r[k] for r in self._rows]) for k in self._rows[0]}

    def rendered(self) -> RenderList:
        """The render list of the last frame (cluster ids index each instance's asset)."""
        n = min(int(self._rows[-1]["rendered_clusters"]), self.static.runtime.max_render_clusters) if self._rows else 0
        inst = np.asarray(self.carry.work.render_instance)[:n]
        glob = np.asarray(self.carry.work.render_cluster)[:n]
        geom = np.asarray(self.scene.instance_geometry)[inst]
        stats = dict(self._rows[-1]) if self._rows else {}
        return RenderList(inst.astype(np.int32), (glob - self._cluster_offset[geom]).astype(np.int32), stats)

    def render(self, mode: str = "lod", camera=None, **kwargs) -> np.ndarray:
        """A picture of the last frame, (height, width, 3) uint8: its render list's triangles
        rasterised in JAX, coloured by `mode` (`jaxstream.render.COLOUR_MODES`: "lod",
        "cluster", "group", "instance", "residency", "error"), with a legend. Keywords as
        `jaxstream.render_frame` (`width`, `height`, `legend`, ...)."""
        from ..render import render_streamer

        return render_streamer(self, mode, camera, **kwargs)

    def check(self) -> None:
        check_invariants(self.scene, self.carry, self.tables, self.static, self.budgets, self._rows[-1] if self._rows else None)


def describe_bits(bits: int) -> str:
    names = [k for k, v in ERROR_BITS.items() if bits & v]
    return ", ".join(names) + " (raise the matching capacity in StreamingConfig / RuntimeConfig)"
