"""The runtime's data model: static capacities, the scene's device arrays, per-frame inputs.

Everything a jitted frame reads is here. Static values (capacities, chunk sizes) live in
frozen, hashable configs: changing one recompiles. Everything else is a traced leaf: the
camera, thresholds and instance transforms change every frame without recompiling, and the
scene's big tables are arguments, never compiled constants.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "RuntimeConfig",
    "SceneArrays",
    "View",
    "TraversalResult",
    "ERROR_BITS",
    "CULLING_MODES",
    "culling_mode",
    "culling_kind",
    "culling_bounds",
    "CULLING_BOUNDS",
    "check_culled_error_scale",
    "CullingOptions",
    "check_choice",
    "check_flag",
    "check_count",
    "check_bytes",
    "pytree_dataclass",
    "read_scalar",
    "after",
]


def pytree_dataclass(cls):
    """A frozen dataclass whose fields are pytree leaves (or sub-trees), except those declared
    with `dataclasses.field(metadata={"static": True})`: static ints that shape the arrays."""
    cls = dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static")]
    meta = [f.name for f in fields if f.metadata.get("static")]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def read_scalar(arr, i):
    """arr[i] for a 1-D array, computed as a reduction over its aligned window of 8.

    Inside a loop body that later writes `arr` (or writes another array with the value), a
    plain `arr[i]` is fused into its consumers, so XLA keeps the old `arr` alive past the write
    and copies the whole array every iteration; a reduction is computed on its own, before
    the write. Use it for a value read from an array that is written afterwards in the same
    iteration; plain reads are fine where the value only feeds the array's next write."""
    n = arr.shape[0]
    i = jnp.clip(i, 0, n - 1)
    width = min(8, n)
    base = jnp.minimum((i // width) * width, n - width)
    window = jax.lax.dynamic_slice(arr, (base,), (width,))
    low = jnp.iinfo(arr.dtype).min if jnp.issubdtype(arr.dtype, jnp.integer) else -jnp.inf
    return jnp.max(jnp.where(jnp.arange(width) == i - base, window, low))


def after(zero, *values):
    """An int32 0 at run time that depends on `values` (their first elements), to add to the
    index of a write so that the write waits for them.

    XLA updates an array in place only when every read of its old contents is ordered before
    the write; a read that feeds some other value (another array's write, a loop's input) is
    not ordered by the data, and XLA then keeps the old array and copies it whole. `zero` is
    the frame's run-time int32 0 (`FrameInputs.zero`, which the compiler cannot fold): adding
    `after(zero, v)` to a write's index orders the write after v. None: a constant 0 (no
    order, only the copy: for callers without a frame)."""
    if zero is None:
        return jnp.int32(0)
    t = jnp.int32(0)
    for v in values:
        t = t + jnp.ravel(jnp.asarray(v))[0].astype(jnp.int32)
    return zero * t


# Error / overflow bits of a readback (docs/design.md: overflow is data).
ERROR_BITS = {
    "traversal_overflow": 1 << 0,  # more node items than max_traversal_items
    "group_overflow": 1 << 1,  # more traversed groups than max_traversal_items
    "render_overflow": 1 << 2,  # more rendered clusters than max_render_clusters
    "clas_alloc_failed": 1 << 5,  # ray tracing: a new CLAS found no place (the host's guarantee broke)
}


# Culling, a static switch of the traversal, as the sample compiles it:
#   "off"          nothing is culled, every test uses the view's error scale;
#   "frustum"      (raster) instances, nodes and clusters whose box is out of view are dropped;
#   "error_scale"  (ray tracing) nothing is dropped; out-of-view instances use the culled error scale.
# Boxes are tested as the sample does, by their 8 corners projected with the culling
# view-projection (`View.frustum` (4, 4)); the "_spheres" modes test bounding spheres against
# the frustum's 6 planes instead (`View.frustum` (6, 4)), jaxstream's earlier rule.
CULLING_MODES = ("off", "frustum", "error_scale", "frustum_spheres", "error_scale_spheres")
CullingBounds = Literal["boxes", "spheres"]
CULLING_BOUNDS = get_args(CullingBounds)  # StreamingConfig.culling_bounds


def culling_mode(culling: bool, ray_tracing: bool, bounds: str = "boxes") -> str:
    """The traversal's culling mode for a culling switch, a ray-tracing switch and the bounds
    culled ("boxes", the sample's, or "spheres")."""
    if bounds not in CULLING_BOUNDS:
        raise ValueError(f"culling_bounds must be one of {CULLING_BOUNDS}, got {bounds!r}")
    if not culling:
        return "off"
    return ("error_scale" if ray_tracing else "frustum") + ("_spheres" if bounds == "spheres" else "")


def culling_kind(mode: str) -> str:
    """What a culling mode does: "off", "frustum" (drops) or "error_scale" (coarsens)."""
    return mode.removesuffix("_spheres")


def culling_bounds(mode: str) -> str | None:
    """What a culling mode tests: "boxes", "spheres", or None when off."""
    return None if mode == "off" else ("spheres" if mode.endswith("_spheres") else "boxes")


def check_culled_error_scale(owner: str, value) -> float:
    """The error scale of out-of-view instances (the sample's `culledErrorScale`): finite, >= 1."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: culled_error_scale must be a number >= 1, got {value!r}") from None
    if isinstance(value, bool) or not np.isfinite(v) or v < 1.0:
        raise ValueError(f"{owner}: culled_error_scale must be a finite number >= 1, got {value!r}")
    return v


# ---- checks of the option records (each stage's options live in the stage's module; their
# messages name the option as `StreamingConfig` takes it)
OWNER = "StreamingConfig"


def check_choice(name: str, value, choices: tuple) -> None:
    """`value` is one of `choices` (a stage's Literal type's values, `typing.get_args`)."""
    if value not in choices:
        raise ValueError(f"{OWNER}: {name} must be one of {choices}, got {value!r}")


def check_flag(name: str, value) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{OWNER}: {name} must be True or False, got {value!r}")


def check_count(name: str, value, low: int = 1) -> None:
    """An int (not a bool) >= `low`."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
        what = "a positive int" if low == 1 else f"an int >= {low}"
        raise ValueError(f"{OWNER}: {name} must be {what}, got {value!r}")


def check_bytes(name: str, value, unit: int = 16) -> None:
    """A byte count of 0..32 GiB (budgets count 16-byte units in int32)."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0 or value // unit >= 1 << 31:
        raise ValueError(f"{OWNER}: {name} must be 0..32 GiB in bytes, got {value!r}")


@dataclass(frozen=True)
class CullingOptions:
    """Frustum culling (`StreamingConfig(culling=True)`): raster drops what is out of view;
    ray tracing keeps out-of-view instances, traversed with `culled_error_scale` (the default
    of a frame's inputs; traced). `culling_bounds`: what is tested, "boxes" (the sample's: 8
    projected corners of each instance's, node's and cluster's box) or "spheres" (bounding
    spheres against 6 planes). The traversal's mode: `culling_mode`."""

    culling: bool = False
    culled_error_scale: float = 2.0
    culling_bounds: CullingBounds = "boxes"
    # HiZ occlusion culling (raster, boxes; off by default: a depth image and its pyramid every
    # frame, docs/culling.md): each frame's rendered clusters drawn into a depth image of
    # `occlusion_viewport` (width, height: the cameras' own), at most `occlusion_triangles`
    # triangles (whole clusters; the rest are not drawn, which only hides less), reduced to
    # the pyramid the next frame tests instances, nodes and clusters against. `two_pass`
    # (occlusion only; the sample's "two-pass culling", off there by default): a second pass
    # re-tests what the first culled against the pyramid of the first pass's depth with this
    # frame's view, drawing what it finds (docs/culling.md).
    occlusion: bool = False
    occlusion_viewport: tuple = (1152, 562)
    occlusion_triangles: int = 1 << 18
    two_pass: bool = False

    def __post_init__(self) -> None:
        check_flag("culling", self.culling)
        check_culled_error_scale(OWNER, self.culled_error_scale)
        check_choice("culling_bounds", self.culling_bounds, CULLING_BOUNDS)
        check_flag("occlusion", self.occlusion)
        check_flag("two_pass", self.two_pass)
        check_count("occlusion_triangles", self.occlusion_triangles)
        port = self.occlusion_viewport
        if (not isinstance(port, tuple) or len(port) != 2
                or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 1 <= v <= 8191 for v in port)):  # fmt: skip
            raise ValueError(f"{OWNER}: occlusion_viewport must be (width, height), ints in [1, 8191] pixels, got {port!r}")
        if self.occlusion and not self.culling:
            raise ValueError(f"{OWNER}: occlusion=True needs culling=True (the occlusion test is part of culling)")
        if self.two_pass and not self.occlusion:
            raise ValueError(f"{OWNER}: two_pass=True needs occlusion=True (the second pass re-tests against the "
                             "pyramid of the first pass's depth)")  # fmt: skip
        if self.occlusion and self.culling_bounds != "boxes":
            raise ValueError(f"{OWNER}: occlusion=True tests boxes; it needs culling_bounds='boxes', "
                             f"got {self.culling_bounds!r}")  # fmt: skip


SCHEDULES = ("levels", "phases", "unrolled")  # RuntimeConfig.schedule
PREFIX_SUMS = ("scan", "cumsum")  # RuntimeConfig.prefix_sum
APPENDS = ("window", "direct")  # RuntimeConfig.append


@dataclass(frozen=True)
class RuntimeConfig:
    """Static capacities of the device passes. Changing any field recompiles.

    The sample uses 2^20 traversal items and 2^20 render clusters. Lists never grow: items
    past a capacity are dropped and counted, and an error bit is set.
    """

    max_traversal_items: int = 1 << 20  # node items (and, separately, traversed groups) per frame
    max_render_clusters: int = 1 << 20  # rendered (instance, cluster) pairs per frame
    # Work taken per loop iteration; None picks the backend's default (`CHUNK_DEFAULTS`).
    node_chunk: int | None = None  # node items per iteration while the queue is long
    node_chunk_small: int | None = None  # ... and while it is short (the cost follows the work)
    group_chunk: int | None = None  # traversed groups whose clusters are tested per iteration
    group_chunk_small: int | None = None  # ... for the last groups
    # How the loop is scheduled (the same results either way, docs/design.md): "levels", one
    # loop whose iteration takes a chunk of node items and a chunk of traversed groups, so a
    # breadth-first level of the hierarchy and the groups it found cost one iteration; or
    # "phases", the node items to the end first, then the groups; or "unrolled", one step per
    # breadth-first level of the scene (`SceneShape.level_items`), a straight-line program with
    # no loop whose trip count the data decides (the chunks cap each step's width; work a step
    # could not take is finished by "phases" loops). None: the backend's default.
    schedule: str | None = None
    # How the lists' prefix sums run: "scan" (`lax.associative_scan`) or "cumsum"
    # (`jnp.cumsum`); the same integers either way. None: the backend's default.
    prefix_sum: str | None = None
    # How a list append writes: "window", scattering into the entries from the list's end and
    # writing them back, its mask read from one 32-bit word per row (each XLA:CPU kernel on
    # one thread, the mask's test computed once); or "direct", scattering into the whole list.
    # The same lists either way. None: the backend's default.
    append: str | None = None

    def __post_init__(self) -> None:
        if self.schedule is not None and self.schedule not in SCHEDULES:
            raise ValueError(f"RuntimeConfig: schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.prefix_sum is not None and self.prefix_sum not in PREFIX_SUMS:
            raise ValueError(f"RuntimeConfig: prefix_sum must be one of {PREFIX_SUMS}, got {self.prefix_sum!r}")
        if self.append is not None and self.append not in APPENDS:
            raise ValueError(f"RuntimeConfig: append must be one of {APPENDS}, got {self.append!r}")
        for name in (
            "max_traversal_items",
            "max_render_clusters",
            "node_chunk",
            "node_chunk_small",
            "group_chunk",
            "group_chunk_small",
        ):
            value = getattr(self, name)
            if value is None and name.endswith(("chunk", "small")):
                continue
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"RuntimeConfig: {name} must be a positive int, got {value!r}")
        if self.max_traversal_items >= 1 << 30 or self.max_render_clusters >= 1 << 30:
            raise ValueError("RuntimeConfig: capacities must stay below 2^30 (int32 counters)")


    def resolved(self, backend: str | None = None) -> "RuntimeConfig":
        """The config with every chunk size filled in for `backend` (default: JAX's)."""
        backend = backend or jax.default_backend()
        defaults = dict(CHUNK_DEFAULTS.get(backend, CHUNK_DEFAULTS["cpu"]))
        defaults.update(LOOP_DEFAULTS.get(backend, LOOP_DEFAULTS["cpu"]))
        fill = {k: v for k, v in defaults.items() if getattr(self, k) is None}
        return dataclasses.replace(self, **fill) if fill else self


# Measured (docs/traversal.md): on XLA:CPU wide chunks waste work on short queues; on a GPU
# every loop iteration is a handful of kernel launches, so chunks are 64x wider there.
CHUNK_DEFAULTS = {
    "cpu": dict(node_chunk=1024, node_chunk_small=64, group_chunk=256, group_chunk_small=16),
    "gpu": dict(node_chunk=65536, node_chunk_small=4096, group_chunk=16384, group_chunk_small=1024),
}
# Measured (docs/schedule.md): on XLA:CPU (jax 0.10) "phases" with the scan and appends through a
# window of the lists is the fastest (the window keeps XLA from splitting a scatter into a whole
# list over threads; with prefix sums over row totals only, the scan and `jnp.cumsum` cost about
# the same); "levels" and "unrolled" cost more there, where the cost follows the work. On an
# H200 (jax 0.11) "phases" with the scan beat "levels" (traversal of (c) 1.94 against 2.54 ms,
# its replay 399 against 259 fps): with the GPU's wide chunks "phases" already takes about one
# iteration per hierarchy level, and a merged iteration runs both steps' kernels. "unrolled"
# (a loop of static trip count: no loop test read back) then beat "phases" on every scene on
# the H200 (code ab98109: (a) 0.40 against 0.84 ms, (c) 1.13 against 1.76 ms, (c) with 40,960
# far instances 2.16 against 4.20 ms, the replay of (c) 478 against 445 fps), so it is the GPU's.
LOOP_DEFAULTS = {
    "cpu": dict(schedule="phases", prefix_sum="scan", append="window"),
    "gpu": dict(schedule="unrolled", prefix_sum="scan", append="direct"),
}


@pytree_dataclass
class SceneArrays:
    """The scene on the device: metrics, counts, links and instances; no vertex data.

    All geometries are concatenated; ids below are global (a geometry's local id plus its
    offset). Attributes:
      node_metric          (N, 5) float32  sphere x, y, z, radius and error of each node
      node_link            (N, 3) int32    first child node, child count, group (-1: inner)
      group_metric         (G, 5) float32  sphere and error E of each group
      group_link           (G, 3) int32    first cluster, cluster count, geometry
      cluster_link         (C, 2) int32    generating group (-1 at level 0), triangle count
      geometry_root        (Gg,)  int32    root node of each geometry
      geometry_cluster_offset (Gg,) int32  first global cluster id of each geometry
      geometry_group_offset   (Gg,) int32  first global group id of each geometry
      instance_geometry    (I,)   int32
      instance_transform   (I, 3, 4) float32  object to world, row-major [R | t]
      instance_scale       (I,)   float32  largest column length of R (float32, fixed order)
      cluster_sphere       (C, 4) float32  bounding sphere of each cluster, only for raster
                                           sphere culling ("frustum_spheres"), else None
      node_box             (N, 6) float32  box (lo, hi) of each node, only for box culling
                                           (raster or ray tracing: the roots test instances)
      cluster_box          (C, 6) float32  box of each cluster, only for raster box culling
      (`scene_arrays(..., culling=mode)` adds what the mode tests)
    """

    node_metric: jax.Array
    node_link: jax.Array
    group_metric: jax.Array
    group_link: jax.Array
    cluster_link: jax.Array
    geometry_root: jax.Array
    geometry_cluster_offset: jax.Array
    geometry_group_offset: jax.Array
    instance_geometry: jax.Array
    instance_transform: jax.Array
    instance_scale: jax.Array
    cluster_sphere: "jax.Array | None" = None
    node_box: "jax.Array | None" = None
    cluster_box: "jax.Array | None" = None

    @property
    def num_instances(self) -> int:
        return int(self.instance_geometry.shape[0])

    @property
    def num_groups(self) -> int:
        return int(self.group_link.shape[0])

    @property
    def num_clusters(self) -> int:
        return int(self.cluster_link.shape[0])


@pytree_dataclass
class View:
    """Per-frame inputs of the traversal, all traced (a new camera never recompiles).

      eye          (3,) float32  camera position, world space
      threshold    ()   float32  LoD threshold: tan(fov_y / 2) * pixel_error / height
      near         ()   float32  distance clamp of the traversal metric
      pixel_scale  ()   float32  tan(fov_y / 2) / height: one pixel of error, for readbacks
      error_scale  ()   float32  1: the error scale of every test (of in-view instances when culling)
      zero         ()   int32    always 0; see `runtime.metric` (keeps float32 rounding exact)
      frustum      culling only (else None): the frustum to cull against; box culling: the
                   (4, 4) float32 culling view-projection `Camera.cull_matrix()`; sphere
                   culling: the (6, 4) float32 planes `Camera.frustum_planes()` (inward unit
                   normals, d may be inf); `runtime.culling.cull_frustum(camera, mode)`
      culled_error_scale () float32  culling when ray tracing only (else None): the error
                                 scale of instances out of view (the sample's 2)
      hiz          occlusion culling only (else None): the flat pyramid of the depth the
                   frustum's frame drew (`runtime.occlusion.hiz_pyramid`)
    """

    eye: jax.Array
    threshold: jax.Array
    near: jax.Array
    pixel_scale: jax.Array
    error_scale: jax.Array
    zero: jax.Array
    frustum: "jax.Array | None" = None
    culled_error_scale: "jax.Array | None" = None
    hiz: "jax.Array | None" = None

    @staticmethod
    def make(eye, threshold, near, pixel_scale, error_scale=1.0, frustum=None, culled_error_scale=None) -> "View":
        f = np.float32
        return View(
            eye=jnp.asarray(np.asarray(eye, dtype=f).reshape(3)),
            threshold=jnp.asarray(f(threshold)),
            near=jnp.asarray(f(near)),
            pixel_scale=jnp.asarray(f(pixel_scale)),
            error_scale=jnp.asarray(f(error_scale)),
            zero=jnp.asarray(np.int32(0)),
            frustum=None if frustum is None else jnp.asarray(np.asarray(frustum, dtype=f)),
            culled_error_scale=None if culled_error_scale is None else jnp.asarray(f(culled_error_scale)),
        )


@pytree_dataclass
class TraversalResult:
    """The counters of one traversal; its lists are in the `Workspace` it returns.

    (Returning a list both here and in the workspace would make XLA copy it: two outputs
    cannot share a buffer.)

      render_count      ()    int32  rendered clusters, counted past the capacity
      render_triangles  ()    int32  triangles of the rendered clusters (all, also past capacity)
      node_items        ()    int32  node items pushed, counted past the capacity
      group_items       ()    int32  traversed groups, counted past the capacity
      error_bits        ()    int32  ERROR_BITS
      error_max_px      ()    float32  delivered screen-space error of the rendered clusters, pixels
      error_sum_px      ()    float32  sum of the same (mean = sum / render_count)
      forced_clusters   ()    int32  rendered only because their generating group is missing
    """

    render_count: jax.Array
    render_triangles: jax.Array
    node_items: jax.Array
    group_items: jax.Array
    error_bits: jax.Array
    error_max_px: jax.Array
    error_sum_px: jax.Array
    forced_clusters: jax.Array
