"""`StreamingConfig`: every setting of a streamed scene, grouped by the stage that reads it.

Each stage declares its own options, their valid values (as `Literal` types) and their checks
in its own module; this class only composes them and derives the static settings:

  tables           TableOptions       runtime/streaming.py  resident table capacities, persistent rule
  requests         RequestOptions     runtime/streaming.py  request lists, the load list's order
  budget_defaults  BudgetDefaults     runtime/streaming.py  default transfer / geometry / age budgets
  tasks            TaskOptions        host/plan.py          latency, task slots or queue, async transfer
  adaptive         AdaptiveOptions    host/plan.py          the adaptive pixel error
  memory           MemoryModel        host/storage.py       storage blocks or sums, cluster-id ranges or counts
  loading          LoadPolicy         runtime/policies.py   which missing groups are requested first
  unloading        UnloadPolicy       runtime/policies.py   which old groups are unloaded first
  diagnostics      TransientOptions   runtime/policies.py   pops and distance to the ideal cut
  view_culling     CullingOptions     runtime/types.py      frustum and occlusion culling
  raytracing       RayTracingOptions  runtime/clas.py       CLAS memory
  runtime          RuntimeConfig      runtime/types.py      traversal capacities and loop schedule

Two ways to write one, which give equal configurations:

    StreamingConfig(latency_frames=3, load_order="error")            # flat keywords
    StreamingConfig(tasks=TaskOptions(latency_frames=3), loading=LoadPolicy("error"))

Every option reads back flat too (`config.latency_frames`), and `config.replace(...)` takes
either form. The static settings (`static()`) are derived from these and nothing else: the
static record has no defaults of its own.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .host.plan import AdaptiveOptions, TaskOptions
from .host.storage import MemoryModel
from .runtime.clas import Effects, RayTracingOptions, clas_static
from .runtime.policies import SORTED_ORDERS, LoadPolicy, TransientOptions, UnloadPolicy
from .runtime.streaming import (
    MAX_BLOCKS,
    SAMPLE_BLOCK_UNITS,
    SAMPLE_BUDGET_MIB,
    TASK_SLOTS,
    BudgetDefaults,
    RequestOptions,
    StreamingBudgets,
    StreamingStatic,
    TableOptions,
    allocation_capacity,
    group_size,
)
from .runtime.occlusion import OcclusionStatic
from .runtime.types import CullingOptions, RuntimeConfig, culling_mode

__all__ = ["StreamingConfig", "GROUPS", "option_group"]

# group name -> its record type (the module docstring's table)
GROUPS = {
    "tables": TableOptions,
    "requests": RequestOptions,
    "budget_defaults": BudgetDefaults,
    "tasks": TaskOptions,
    "adaptive": AdaptiveOptions,
    "memory": MemoryModel,
    "loading": LoadPolicy,
    "unloading": UnloadPolicy,
    "diagnostics": TransientOptions,
    "view_culling": CullingOptions,
    "raytracing": RayTracingOptions,
}
# flat option name -> the group that holds it
_FLAT = {f.name: group for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}
assert len(_FLAT) == sum(len(dataclasses.fields(c)) for c in GROUPS.values()), "an option name is in two groups"


def option_group(name: str) -> str:
    """The group (a `StreamingConfig` field) that holds the flat option `name`."""
    if name == "runtime":
        return "runtime"
    if name not in _FLAT:
        raise AttributeError(f"StreamingConfig has no option {name!r}")
    return _FLAT[name]


@dataclass(frozen=True, init=False)
class StreamingConfig:
    """Streaming settings with the sample's defaults (docs/design.md lists them, and the
    sample's value wherever ours differs), grouped by stage (the module docstring).

    Capacities and switches are static (changing one recompiles); the budgets are only the
    defaults of `StreamingBudgets`, which are traced (a sweep changes them freely, up to the
    capacities). `StreamingConfig.sample()` is the sample's own start-up configuration.
    """

    tables: TableOptions
    requests: RequestOptions
    budget_defaults: BudgetDefaults
    tasks: TaskOptions
    adaptive: AdaptiveOptions
    memory: MemoryModel
    loading: LoadPolicy
    unloading: UnloadPolicy
    diagnostics: TransientOptions
    view_culling: CullingOptions
    raytracing: RayTracingOptions
    runtime: RuntimeConfig

    def __init__(self, **options) -> None:
        groups: dict[str, object] = {}
        flat: dict[str, dict] = {}
        for name, value in options.items():
            if name in GROUPS or name == "runtime":
                groups[name] = value
            elif name in _FLAT:
                flat.setdefault(_FLAT[name], {})[name] = value
            else:
                raise TypeError(f"StreamingConfig: unknown option {name!r}")
        for name, cls in {**GROUPS, "runtime": RuntimeConfig}.items():
            group = groups.get(name)
            if group is None:
                group = cls(**flat.get(name, {}))
            elif not isinstance(group, cls):
                raise ValueError(f"StreamingConfig: {name} must be a {cls.__name__}, got {type(group).__name__}")
            elif name in flat:
                group = dataclasses.replace(group, **flat[name])
            object.__setattr__(self, name, group)
        if self.view_culling.occlusion and self.raytracing.ray_tracing:
            raise ValueError("StreamingConfig: occlusion=True needs the raster path (ray_tracing=False): the sample "
                             "culls ray-traced instances by an error scale, never by occlusion")  # fmt: skip

    def __getattr__(self, name: str):
        group = _FLAT.get(name)
        if group is None:
            raise AttributeError(f"'StreamingConfig' object has no attribute {name!r}")
        return getattr(object.__getattribute__(self, group), name)

    def replace(self, **options) -> "StreamingConfig":
        """A copy with `options` changed (flat option names or whole groups)."""
        current = {name: getattr(self, name) for name in (*GROUPS, "runtime") if name not in options}
        return StreamingConfig(**current, **options)

    def options(self) -> dict:
        """Every option by its flat name (and `runtime`)."""
        out = {name: getattr(self, name) for name in _FLAT}
        out["runtime"] = self.runtime
        return out

    @classmethod
    def sample(cls, device_memory_gib: float = 8.0, ray_tracing: bool = True, **changes) -> "StreamingConfig":
        """The sample's start-up configuration: its renderer (ray tracing, with the persistent
        CLAS allocator), its frustum culling (on), and its budgets for a device with
        `device_memory_gib` of memory (2048 MiB of geometry and of CLAS from 8 GiB on, else
        1024 MiB of each). `changes` override any option. Every other option already defaults
        to the sample's value."""
        if not device_memory_gib > 0:
            raise ValueError(f"StreamingConfig.sample: device_memory_gib must be positive, got {device_memory_gib!r}")
        budget = SAMPLE_BUDGET_MIB[device_memory_gib >= 8] << 20
        values = dict(ray_tracing=ray_tracing, clas_scheme="allocator", culling=True, geometry_bytes=budget,
                      clas_max_bytes=budget)  # fmt: skip
        values.update(changes)
        return cls(**values)

    @property
    def effects(self) -> Effects:
        """The effects this configuration simulates (ray tracing and its CLAS scheme)."""
        return self.raytracing.effects

    @property
    def uses_candidates(self) -> bool:
        """Whether the frame's requests go through the candidate list (a sorted order)."""
        return self.load_order in SORTED_ORDERS or self.request_order == "chunks"

    @property
    def culling_mode(self) -> str:
        """The traversal's culling mode (`types.CULLING_MODES`)."""
        return culling_mode(self.culling, self.ray_tracing, self.culling_bounds)

    def static(self, tables=None) -> StreamingStatic:
        """The static settings; with a scene's tables (`scene_tables(..., to_device=False)`),
        the table capacities are grown to hold its persistent groups (docs/streaming_model.md)."""
        groups, clusters = self.max_groups, self.max_clusters
        if clusters is None:
            clusters = groups * group_size(tables)
        clas = None
        if self.ray_tracing:
            if tables is None or tables.clas is None:
                raise ValueError("StreamingConfig.static: ray tracing needs the scene's tables with CLAS sizes "
                                 "(scene_tables(scene, to_device=False, config=config))")  # fmt: skip
            clas = clas_static(self, tables)
        num_groups, num_persistent = groups, 0
        if tables is not None:
            persistent = np.asarray(tables.group_persistent)
            num_groups, num_persistent = persistent.size, int(persistent.sum())
            groups = max(groups, num_persistent)
            clusters = max(clusters, int(np.asarray(tables.group_clusters)[persistent].sum()))
            big = np.asarray(tables.group_units)[~persistent] >= SAMPLE_BLOCK_UNITS
            if self.storage_model == "blocks" and np.any(big):
                raise ValueError(
                    f"StreamingConfig: storage_model='blocks': group {int(np.flatnonzero(~persistent)[big][0])} "
                    "needs 128 MiB or more, more than a storage block (the sample would give it a buffer of its own)"
                )
        nodes = 0
        if self.storage_model == "blocks":  # the offset allocators' node pool (a bound: never runs dry)
            nodes = 2 * allocation_capacity(num_groups, num_persistent, groups, self.max_tasks, self.latency_frames,
                                            self.max_unloads) + 2 * MAX_BLOCKS + 2  # fmt: skip
        return StreamingStatic(
            max_groups=groups,
            max_clusters=clusters,
            max_loads=self.max_loads,
            max_unloads=self.max_unloads,
            latency_frames=self.latency_frames,
            async_transfer=self.async_transfer,
            adaptive_error=self.adaptive_error,
            max_tasks=TASK_SLOTS if self.task_model == "slots" else self.max_tasks,
            runtime=self.runtime.resolved(),
            clas=clas,
            culling=self.culling_mode,
            adaptive_timing=self.adaptive_timing,
            storage_model=self.storage_model,
            cluster_ids=self.cluster_ids,
            storage_nodes=nodes,
            task_model=self.task_model,
            request_order=self.request_order,
            max_request_candidates=self.max_request_candidates if self.uses_candidates else 0,
            load_order=self.load_order,
            prefetch_frames=self.prefetch_frames if self.load_order == "prefetch" else 0,
            unload_order=self.unload_order,
            transients=self.transients,
            occlusion=OcclusionStatic(*self.occlusion_viewport, self.occlusion_triangles, self.two_pass) if self.occlusion else None,
        )

    def budgets(self, **changes) -> StreamingBudgets:
        """The default budgets (`StreamingBudgets.make`), with `changes`."""
        values = dict(
            loads_per_frame=self.max_loads,
            unloads_per_frame=self.max_unloads,
            transfer_bytes_per_frame=self.transfer_bytes_per_frame,
            geometry_bytes=self.geometry_bytes,
            age_threshold=self.age_threshold,
            transfer_bandwidth=self.transfer_bandwidth,
            max_resident_groups=None,
            max_resident_clusters=None,
        )
        values.update(changes)
        return StreamingBudgets.make(**values)
