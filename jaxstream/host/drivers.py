"""Whole replays and sweeps: drivers of the one frame function (`step.step`).

    s = setup(scene, config)                  # the tables, static settings, initial state: once
    run = s.compile_replay(cameras)           # lowered and compiled once for these frames
    stats = run()                             # the per-frame stats dict; again with new budgets:
    stats = run(budgets=config.budgets(geometry_bytes=8 << 20))

`replay` (one `lax.scan` over the frames), `replay_chunked` (scans of chunks, with a progress
bar) and `sweep` (the replay `vmap`ped over settings, sharded over the local devices) are the
same scan, so their statistics are equal bit for bit to stepping a `Streamer`.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..runtime.occlusion import scene_occluders
from ..runtime.scene_arrays import scene_arrays, scene_shape
from ..config import StreamingConfig
from ..runtime.streaming import TASK_SLOTS, UNIT_BYTES, StreamingBudgets, device_tables, init_state, scene_tables
from ..runtime.traversal import make_workspace
from .invariants import FRAME_LIMIT, StreamingError, check_invariants, describe_invariant_bits, invariant_bits
from .plan import init_host
from .sharding import batch_call
from .stats import finish_stats
from .step import Model, ModelParts, State, frame_inputs, step

__all__ = [
    "Setup",
    "CompiledReplay",
    "setup",
    "initial_state",
    "replay",
    "replay_chunked",
    "sweep",
    "sweep_call",
    "resolve_settings",
    "batched_call",
    "check_budgets",
    "check_frames",
    "raise_on_invariant_bits",
]


@dataclasses.dataclass
class Setup(ModelParts):
    """A scene set up for streaming: the configuration, its static settings (in `model`), the
    checked budgets, the scene's device tables (`model`) and the initial state. Build it once
    (`setup`) and compile replays or sweeps of it (`compile_replay`, `sweep_call`)."""

    config: StreamingConfig
    tables_np: object  # the NumPy streaming tables (SceneTables)
    budgets: StreamingBudgets
    model: Model
    state: State

    def compile_replay(self, cameras, pixel_error=1.0, budgets: StreamingBudgets | None = None, check: bool = False,
                       compiler_options: dict | None = None) -> "CompiledReplay":  # fmt: skip
        """The replay of `cameras`, lowered and compiled now (with XLA `compiler_options`, if
        any); call it for its stats, as often as needed, with these or other budgets."""
        return CompiledReplay(self, list(cameras), pixel_error, budgets or self.budgets, check, compiler_options)


def initial_state(model: Model) -> State:
    """The state before the first frame: persistent groups resident, everything else not."""
    return State(
        state=init_state(model.tables, model.static),
        work=make_workspace(model.arrays, model.static.runtime),
        host=init_host(model.tables, model.static),
        hiz=None if model.static.occlusion is None else jnp.zeros(model.static.occlusion.layout.texels, jnp.float32),
    )


def setup(scene, config: StreamingConfig | None = None, budgets: StreamingBudgets | None = None,
          check: bool = True) -> Setup:  # fmt: skip
    """What every driver needs: the static settings, checked budgets (`check`), the scene's
    device arrays and tables (built once), and the initial state."""
    config = config or StreamingConfig()
    tables_np = scene_tables(scene, to_device=False, config=config)
    static = config.static(tables_np)
    budgets = budgets if budgets is not None else config.budgets()
    if check:
        check_budgets(budgets, static)
    arrays = scene_arrays(scene, culling=static.culling)
    occluders = scene_occluders(scene) if static.occlusion is not None else None
    model = Model(arrays=arrays, tables=device_tables(tables_np), static=static, shape=scene_shape(scene),
                  occluders=occluders)
    return Setup(config, tables_np, budgets, model, initial_state(model))


def check_budgets(b: StreamingBudgets, static) -> None:
    """Budgets within the capacities of `static` (ValueError naming the budget)."""
    if int(b.loads_per_frame) > static.max_loads or int(b.unloads_per_frame) > static.max_unloads:
        raise ValueError(
            f"budgets: loads_per_frame {int(b.loads_per_frame)} / unloads_per_frame {int(b.unloads_per_frame)} "
            f"exceed the capacities max_loads {static.max_loads} / max_unloads {static.max_unloads}"
        )
    if int(b.loads_per_frame) < 0 or int(b.geometry_units) < 0 or int(b.transfer_units_per_frame) < 0:
        raise ValueError("budgets must not be negative")
    if static.task_model == "slots" and static.async_transfer:
        # The clock counts 16-byte units of bandwidth: its furthest time ahead (a request's
        # L frames, a wait, three serial transfers) must stay in int32.
        horizon = (static.latency_frames + 1) * int(b.bandwidth_units) + TASK_SLOTS * int(b.transfer_units_per_frame)
        if horizon >= 1 << 31:
            raise ValueError(
                f"budgets: with task_model='slots' and async_transfer, (latency_frames + 1) x transfer_bandwidth "
                f"+ {TASK_SLOTS} x transfer_bytes_per_frame must stay below 32 GiB (got {horizon * UNIT_BYTES} bytes)"
            )


def check_frames(n: int, static, start: int = 0) -> None:
    """The frame counter must stay within int32 and its request markers (FRAME_LIMIT)."""
    last = start + n - 1
    if n and last > FRAME_LIMIT - static.latency_frames - 2:
        raise StreamingError(
            f"frame {last} is past the last frame the int32 frame counter can run "
            f"({FRAME_LIMIT - static.latency_frames - 2} with latency_frames {static.latency_frames}: requests "
            "are marked as -(frame + 2) and the host plans latency_frames ahead)"
        )


def replay_scan(model: Model, state: State, inputs, budgets, check: bool = False):
    """The frames of `inputs` in one `lax.scan` of `step`: (final state, FrameStats per frame).
    With `check`, each frame's stats gain `invariant_bits` (`invariants.invariant_bits` of the
    frame's state); without it the body is exactly `step`."""

    def body(s, inp):
        s, stats = step(model, s, inp, budgets)
        if check:
            bits = invariant_bits(s, model.tables, model.static, budgets, stats.to_raw(), model.arrays, model.shape)
            stats = dataclasses.replace(stats, invariant_bits=bits)
        return s, stats

    return jax.lax.scan(body, state, inputs)


replay_jit = jax.jit(replay_scan, static_argnames=("check",))


def raise_on_invariant_bits(raw: dict, label: str = "") -> None:
    """Raise StreamingError at the first frame whose in-scan invariant bits are set; drops the
    `invariant_bits` key from `raw`."""
    bits = np.asarray(raw.pop("invariant_bits"))
    bad = np.flatnonzero(bits)
    if bad.size:
        f = int(bad[0])
        raise StreamingError(f"{label}frame {int(np.asarray(raw['frame'])[f])}: invariant broken: "
                             f"{describe_invariant_bits(int(bits[f]))} ({bad.size} frames with a broken invariant)")  # fmt: skip


class CompiledReplay:
    """A replay of one scene's frames, compiled once (`Setup.compile_replay`).

      compile_seconds  float  the compile
      run(budgets=None) -> dict        the per-frame stats (`finish_stats`); also `replay()`
      raw(budgets=None) -> (State, dict)  the final state and the raw stats, on the device
      finish(raw) -> dict              those raw stats as `run` returns them
    """

    def __init__(self, s: Setup, cameras, pixel_error, budgets, check: bool, options: dict | None):
        self.setup = s
        self.check = check
        self.budgets = budgets
        self.inputs = frame_inputs(cameras, pixel_error, s.config)
        check_frames(int(self.inputs.eye.shape[0]), s.static)
        t = time.perf_counter()
        self.compiled = replay_jit.lower(s.model, s.state, self.inputs, budgets, check=check).compile(
            compiler_options=options or None
        )
        self.compile_seconds = time.perf_counter() - t

    def raw(self, budgets: StreamingBudgets | None = None):
        b = budgets if budgets is not None else self.budgets
        if budgets is not None:
            check_budgets(b, self.setup.static)
        state, stats = self.compiled(self.setup.model, self.setup.state, self.inputs, b)
        return state, stats.to_raw()

    def finish(self, raw: dict) -> dict:
        """The public stats of a raw stats dict `raw()` returned."""
        raw = jax.device_get(raw)
        if self.check:
            raise_on_invariant_bits(raw)
        return finish_stats(raw)

    def run(self, budgets: StreamingBudgets | None = None) -> dict:
        return self.finish(self.raw(budgets)[1])

    __call__ = run


def replay(scene, config: StreamingConfig | None = None, cameras=(), pixel_error=1.0, budgets=None,
           check: bool = False) -> dict:  # fmt: skip
    """N frames of streaming in one compiled call (`lax.scan`); the per-frame stats as a
    dict of NumPy arrays, identical to stepping a `Streamer` through the same cameras.

    `check=True` verifies every frame: the device-checkable invariants inside the scan (as
    bits, `invariants.INVARIANT_BITS`), every invariant of `check_invariants` on the last
    state; a broken one raises StreamingError naming the frame. Off (the default) compiles
    exactly the unchecked scan."""
    s = setup(scene, config, budgets)
    inputs = frame_inputs(list(cameras), pixel_error, s.config)
    check_frames(int(inputs.eye.shape[0]), s.static)
    state, stats = replay_jit(s.model, s.state, inputs, s.budgets, check=check)
    raw = jax.device_get(stats.to_raw())
    if check:
        raise_on_invariant_bits(raw)
    out = finish_stats(raw)
    if check and int(inputs.eye.shape[0]):
        check_invariants(scene, state, s.model.tables, s.static, s.budgets, {k: v[-1] for k, v in out.items()})
    return out


def replay_chunked(scene, config=None, cameras=(), pixel_error=1.0, budgets=None, chunk=64, progress=False,
                   check: bool = False) -> dict:  # fmt: skip
    """`replay` in compiled chunks of `chunk` frames carried over, with a progress bar; the same
    results as `replay` (at most two compiled lengths: the chunk and the remainder). `check`:
    as `replay`'s, with `check_invariants` on the state after each chunk.

    With `progress`, both lengths are compiled first (ahead of time, under a bar that says so),
    then the bar restarts for the frames: its rate and time left are the frames' alone."""
    cameras = list(cameras)
    s = setup(scene, config, budgets)
    check_frames(len(cameras), s.static)
    state = s.state
    inputs = frame_inputs(cameras, pixel_error, s.config)
    starts = range(0, len(cameras), chunk)
    sliced = lambda start: jax.tree_util.tree_map(lambda x: x[start : start + chunk], inputs)  # noqa: E731
    run = lambda state, part: replay_jit(s.model, state, part, s.budgets, check=check)  # noqa: E731
    bar = None
    if progress:
        from tqdm import tqdm

        lengths = sorted({min(chunk, len(cameras) - start) for start in starts})
        bar = tqdm(total=len(lengths), unit="length", desc=f"replay: compiling the frame ({' and '.join(map(str, lengths))}-frame scans)")
        compiled = {}
        for n in lengths:
            part = sliced(len(cameras) - n if n < chunk else 0)
            compiled[n] = replay_jit.lower(s.model, state, part, s.budgets, check=check).compile()
            bar.update(1)
        bar.close()
        run = lambda state, part: compiled[int(part.eye.shape[0])](s.model, state, part, s.budgets)  # noqa: E731
        bar = tqdm(total=len(cameras), unit="frame", desc="replay")
    parts = []
    for start in starts:
        part = sliced(start)
        state, stats = run(state, part)
        raw = jax.device_get(stats.to_raw())
        if check:
            raise_on_invariant_bits(raw)
            last = finish_stats({k: v[-1:] for k, v in raw.items()})
            check_invariants(scene, state, s.model.tables, s.static, s.budgets, {k: v[-1] for k, v in last.items()})
        parts.append(raw)
        if bar is not None:
            bar.update(int(part.eye.shape[0]))
    if bar is not None:
        bar.close()
    raw = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return finish_stats(raw)


def sweep_batch(model: Model, state: State, inputs, batch, check: bool = False):
    """The replay `vmap`ped over the leading axis of `batch` = (budgets, pixel errors (S, F)):
    one device's whole batch, or its slice of a sharded one. Each setting's pixel errors
    replace the frame inputs' own, so that pixel error is traced like a budget. `check` as
    `replay_scan`'s. Returns the raw stats dict, batched."""
    budgets, pixel_error = batch

    def one(b, pe):
        inp = dataclasses.replace(inputs, pixel_error=pe)
        return replay_scan(model, state, inp, b, check)[1].to_raw()

    return jax.vmap(one)(budgets, pixel_error)


sweep_jit = jax.jit(sweep_batch, static_argnames=("check",))


def _pixel_errors(value, frames: int, where: str) -> np.ndarray:
    """One setting's pixel error as (frames,) float32: a number, or one per frame; finite
    and > 0 (a threshold of 0 or less, or NaN, selects nothing meaningful)."""
    pe = np.asarray(value, np.float64)
    if pe.ndim > 1 or (pe.ndim == 1 and pe.shape[0] != frames):
        raise ValueError(f"sweep: {where}: pixel_error must be a number or one per frame ({frames}), got shape {pe.shape}")
    if not np.all(np.isfinite(pe)) or np.any(pe <= 0):
        raise ValueError(f"sweep: {where}: pixel_error must be finite and > 0, got {value!r}")
    return np.broadcast_to(pe.astype(np.float32), (frames,))


def sweep(
    scene, configs_or_budgets, cameras, config: StreamingConfig | None = None, pixel_error=1.0, devices=None,
    check: bool = False,
) -> list[dict]:
    """Replays under several settings at once (`vmap`); one stats dict per setting, equal bit
    for bit to `replay` of that setting.

    `configs_or_budgets`: StreamingBudgets, StreamingConfig (their budgets are used; their
    static parts must equal `config`'s), or dicts of `StreamingBudgets.make` arguments that
    may also hold `pixel_error` (a number or one per frame; default the `pixel_error`
    argument). Budgets and pixel errors are traced: new values never recompile, so a grid of
    pixel errors x budgets (`jaxstream.grid`) compiles once per grid size.

    Sharding (`host/sharding.py`): the settings are split over `devices` (a list of devices;
    default all of `jax.local_devices()`) along a one-axis `Mesh` ("batch"): the stacked
    settings carry `NamedSharding(mesh, PartitionSpec("batch"))`, the scene arrays, tables,
    initial state and frame inputs are replicated, and each device runs the plain `vmap` over
    its slice (`jax.shard_map`, no collectives): the unsharded results bit for bit, floats
    included (the frame's one float32 sum has a fixed order, `traversal._halving_sum`). The
    batch is padded to a multiple of the device count with copies of the last setting and the
    padding dropped. One compile per (padded batch size, device set); with one device there is
    no mesh and no padding (the plain jitted `vmap`).

    `check=True` verifies every frame of every setting inside the scan (the invariant bits of
    `replay(..., check=True)`) and raises StreamingError naming the setting and frame; off
    (the default) compiles exactly the unchecked sweep."""
    call = sweep_call(scene, configs_or_budgets, cameras, config, pixel_error, devices, check=check)
    if call is None:
        return []
    raw = call.results(call())
    rows = [{k: v[i] for k, v in raw.items()} for i in range(call.n)]
    if check:
        for i, row in enumerate(rows):
            raise_on_invariant_bits(row, f"sweep setting {i}: ")
    return [finish_stats(row) for row in rows]


def sweep_call(scene, configs_or_budgets, cameras, config=None, pixel_error=1.0, devices=None, check: bool = False):
    """`sweep`'s batched call, prepared and not yet run (for benchmarks that time the compiled
    call): a `sharding.BatchCall`, or None when there are no settings. Every setting is checked
    here, before anything compiles."""
    cameras = list(cameras)
    s = setup(scene, config, check=False)
    budgets, errors, default_pe = resolve_settings(s, configs_or_budgets, len(cameras), pixel_error)
    if not budgets:
        return None
    return batched_call(s, budgets, errors, cameras, default_pe, devices, check)


def resolve_settings(s: Setup, configs_or_budgets, frames: int, pixel_error=1.0):
    """Each setting of a sweep as (StreamingBudgets, pixel errors (frames,)), checked against
    the static settings of `s`; returns (budgets list, pixel-error list, the default pixel
    errors)."""
    config, tables_np, static = s.config, s.tables_np, s.static
    items, errors = [], []
    default_pe = _pixel_errors(pixel_error, frames, "the pixel_error argument")
    for i, b in enumerate(configs_or_budgets):
        pe = default_pe
        if isinstance(b, StreamingConfig):
            if b.static(tables_np) != static:
                raise ValueError("sweep: every StreamingConfig must share the static settings of `config`")
            b = b.budgets()
        elif isinstance(b, dict):
            b = dict(b)
            if "pixel_error" in b:
                pe = _pixel_errors(b.pop("pixel_error"), frames, f"setting {i}")
            b = config.budgets(**b)
        elif not isinstance(b, StreamingBudgets):
            raise ValueError(f"sweep: setting {i} must be StreamingBudgets, a StreamingConfig or a dict, got {type(b).__name__}")
        check_budgets(b, static)
        items.append(b)
        errors.append(pe)
    return items, errors, default_pe


def batched_call(s: Setup, budgets, errors, cameras, default_pe, devices=None, check: bool = False):
    """The sharded (or plain, one device) vmapped call over resolved settings."""
    stacked = (jax.tree_util.tree_map(lambda *x: jnp.stack(x), *budgets), np.stack(errors))
    replicated = (s.model, s.state, frame_inputs(list(cameras), default_pe, s.config))
    extra = {"check": True} if check else {}  # off: exactly the unchecked call (and its compile cache)
    return batch_call(sweep_batch, sweep_jit, replicated, stacked, devices=devices, **extra)
