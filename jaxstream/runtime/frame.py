"""The preloaded frame (everything resident, the sample without streaming) and its wrapper."""

from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass, field
from functools import partial

import jax
import numpy as np

from ..scene.camera import Camera
from ..scene.scene import Scene
from .scene_arrays import geometry_offsets, scene_arrays, scene_shape
from .traversal import SceneShape, Workspace, make_workspace, traversal_run
from .culling import cull_frustum
from .occluded import occluded_traversal
from .occlusion import OcclusionStatic, depth_map, scene_occluders
from .raster import camera_rows
from .types import (
    ERROR_BITS,
    RuntimeConfig,
    SceneArrays,
    TraversalResult,
    View,
    check_culled_error_scale,
    culling_kind,
    culling_mode,
)

__all__ = ["preloaded_frame", "preloaded_occlusion_frame", "PreloadedRenderer", "RenderList", "render_preloaded", "view_of", "readback"]


@partial(jax.jit, static_argnames=("config", "shape", "culling"), donate_argnames=("work",))
def preloaded_frame(
    scene: SceneArrays, view: View, work: Workspace, config: RuntimeConfig, shape: SceneShape, culling: str = "off"
) -> tuple[TraversalResult, Workspace]:
    """One preloaded frame: the traversal with every group resident. Pure; `work` is donated.
    `culling` is a `types.CULLING_MODES` entry (the view must then carry its frustum)."""
    return traversal_run(scene, view, work, config, shape, culling=culling)


@partial(jax.jit, static_argnames=("config", "shape", "occlusion"), donate_argnames=("work",))
def preloaded_occlusion_frame(scene: SceneArrays, view: View, work: Workspace, config: RuntimeConfig, shape: SceneShape,
                              occluders, raster_view, dmap, occlusion: OcclusionStatic, now_frustum=None):  # fmt: skip
    """One preloaded frame with occlusion culling ("frustum" boxes, the last frame's
    view-projection and pyramid in `view`; with `occlusion.two_pass` a second pass with this
    frame's `now_frustum`, `runtime.occluded`), its rendered clusters drawn at `raster_view`
    into the pyramid the next frame tests against. Returns (result, workspace, pyramid,
    `occluded.OcclusionCounts`)."""
    (result, work), hiz, counts = occluded_traversal(scene, view, work, config, shape, None, occluders, raster_view,
                                                     dmap, occlusion, now_frustum)  # fmt: skip
    return result, work, hiz, counts


def view_of(
    camera: Camera,
    pixel_error: float = 1.0,
    error_scale: float = 1.0,
    culling: str = "off",
    culled_error_scale: float = 2.0,
    cull_camera: Camera | None = None,
) -> View:
    """The per-frame traversal inputs of a camera (docs/design.md). With `culling` (a
    `types.CULLING_MODES` entry) on, the frustum of `cull_camera` (default: `camera`) that the
    mode culls with (`culling.cull_frustum`) and, for "error_scale", the error scale of
    out-of-view instances."""
    return View.make(
        eye=camera.position,
        threshold=camera.threshold(pixel_error),
        near=camera.near,
        pixel_scale=camera.threshold(1.0),
        error_scale=error_scale,
        frustum=cull_frustum(cull_camera or camera, culling),
        culled_error_scale=culled_error_scale if culling_kind(culling) == "error_scale" else None,
    )


def readback(result: TraversalResult) -> dict:
    """The small per-frame statistics, as Python numbers (one device-to-host transfer)."""
    small = jax.device_get(
        (
            result.render_count,
            result.render_triangles,
            result.node_items,
            result.group_items,
            result.error_bits,
            result.error_max_px,
            result.error_sum_px,
        )
    )
    count, tris, nodes, groups, bits, emax, esum = (x.item() for x in small)
    return {
        "rendered_clusters": int(count),
        "rendered_triangles": int(tris),
        "traversal_items": int(nodes),
        "traversed_groups": int(groups),
        "traversal_overflow": bool(bits & ERROR_BITS["traversal_overflow"]),
        "group_overflow": bool(bits & ERROR_BITS["group_overflow"]),
        "render_overflow": bool(bits & ERROR_BITS["render_overflow"]),
        "error_bits": int(bits),
        "delivered_error_max_px": float(emax),
        "delivered_error_mean_px": float(esum / count) if count else 0.0,
    }


@dataclass
class RenderList:
    """The clusters a frame renders. `cluster_ids` index the instance's geometry asset."""

    instance_ids: np.ndarray
    cluster_ids: np.ndarray
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.cluster_ids.shape[0])

    def for_instance(self, instance: int) -> np.ndarray:
        """Sorted cluster ids rendered for one instance."""
        return np.sort(self.cluster_ids[self.instance_ids == instance])


class PreloadedRenderer:
    """Holds a scene's device arrays and work lists; renders cameras without recompiling.

    `culling=True` culls against each camera's frustum: without `ray_tracing` what is
    out of view is not rendered; with it, out-of-view instances are kept and traversed with
    `culled_error_scale` (the sample's 2). `culling_bounds`: "boxes" (the sample's test of
    each instance's, node's and cluster's box by its 8 projected corners) or "spheres"
    (bounding spheres against the frustum's planes). `run(view)` then needs a view with the
    frustum (`view_of(camera, culling=renderer.culling)`).

    `occlusion=True` (raster box culling only) adds the sample's HiZ occlusion culling:
    `render` tests against the pyramid of the depth its previous call drew, with the previous
    call's camera (the sample's single pass: last frame's view-projection and depth), then
    draws this call's rendered clusters (at most `occlusion_triangles` triangles, whole
    clusters) into the next pyramid. The first call, and the first after the viewport
    changes, has an empty pyramid (all far: nothing is hidden; only boxes of at most a pixel
    are culled). `reset_occlusion()` forgets the last depth. `two_pass=True` (with
    occlusion) adds the sample's second pass: what the first pass culled is tested again
    with this call's camera against the pyramid of the first pass's depth, and drawn where
    it is seen (`runtime.occluded`)."""

    def __init__(
        self,
        scene: Scene,
        config: RuntimeConfig | None = None,
        culling: bool = False,
        ray_tracing: bool = False,
        culled_error_scale: float = 2.0,
        culling_bounds: str = "boxes",
        occlusion: bool = False,
        occlusion_triangles: int = 1 << 18,
        two_pass: bool = False,
    ):
        self.scene = scene
        self.config = config or RuntimeConfig()
        self.culling = culling_mode(bool(culling), bool(ray_tracing), culling_bounds)
        self.culled_error_scale = check_culled_error_scale("PreloadedRenderer", culled_error_scale)
        self.arrays = scene_arrays(scene, culling=self.culling)
        self.shape = scene_shape(scene)
        self.work = make_workspace(self.arrays, self.config)
        self._cluster_offset = geometry_offsets(scene)["cluster"][:-1]
        self.occlusion = bool(occlusion)
        if self.occlusion and self.culling != "frustum":
            raise ValueError("PreloadedRenderer: occlusion=True needs culling=True with the raster path "
                             f"(ray_tracing=False) and culling_bounds='boxes' (culling mode {self.culling!r})")  # fmt: skip
        if self.occlusion and (not isinstance(occlusion_triangles, int) or occlusion_triangles < 1):
            raise ValueError(f"PreloadedRenderer: occlusion_triangles must be a positive int, got {occlusion_triangles!r}")
        self.occlusion_triangles = occlusion_triangles
        self.two_pass = bool(two_pass)
        if self.two_pass and not self.occlusion:
            raise ValueError("PreloadedRenderer: two_pass=True needs occlusion=True (the second pass re-tests against "
                             "the pyramid of the first pass's depth)")  # fmt: skip
        self.occluders = scene_occluders(scene) if self.occlusion else None
        self.reset_occlusion()

    def reset_occlusion(self) -> None:
        """Forget the last depth: the next `render` hides nothing."""
        self._hiz = self._last_camera = self._occlusion_static = None

    def set_transforms(self, transforms) -> None:
        """New instance transforms (I, 3, 4): traced data, so no recompile."""
        import jax.numpy as jnp

        from ..lod.select import instance_scale

        t = np.asarray(transforms, dtype=np.float32).reshape(self.arrays.instance_transform.shape)
        s = np.array([instance_scale(x) for x in t], dtype=np.float32)
        self.arrays = SceneArrays(
            **{**self.arrays.__dict__, "instance_transform": jnp.asarray(t), "instance_scale": jnp.asarray(s)}
        )

    def run(self, view: View) -> TraversalResult:
        result, self.work = preloaded_frame(self.arrays, view, self.work, self.config, self.shape, self.culling)
        return result

    def view(self, camera: Camera, pixel_error: float = 1.0) -> View:
        """The view this renderer needs for a camera (with its frustum when culling)."""
        return view_of(camera, pixel_error, culling=self.culling, culled_error_scale=self.culled_error_scale)

    def _render_occluded(self, camera: Camera, pixel_error: float) -> tuple:
        import jax.numpy as jnp

        occ = OcclusionStatic(camera.width, camera.height, self.occlusion_triangles, self.two_pass)
        if occ != self._occlusion_static:  # a new viewport: a new, empty pyramid (the sample's resize)
            self._hiz, self._occlusion_static = jnp.zeros(occ.layout.texels, jnp.float32), occ
        view = view_of(camera, pixel_error, culling=self.culling, cull_camera=self._last_camera or camera)
        view = dataclasses.replace(view, hiz=self._hiz)
        now = jnp.asarray(cull_frustum(camera, self.culling)) if self.two_pass else None
        result, self.work, self._hiz, counts = preloaded_occlusion_frame(
            self.arrays, view, self.work, self.config, self.shape, self.occluders, jnp.asarray(camera_rows(camera)),
            jnp.asarray(depth_map(camera)), occ, now,
        )  # fmt: skip
        self._last_camera = camera
        extra = {"occlusion_undrawn_clusters": int(counts.undrawn_clusters),
                 "occlusion_drawn_triangles": int(counts.drawn_triangles)}  # fmt: skip
        if self.two_pass:
            extra["occlusion_second_pass_clusters"] = int(counts.second_pass_clusters)
        return result, extra

    def render(self, camera: Camera, pixel_error: float = 1.0) -> RenderList:
        if self.occlusion:
            result, extra = self._render_occluded(camera, pixel_error)
        else:
            result, extra = self.run(self.view(camera, pixel_error)), {}
        stats = {**readback(result), **extra}
        n = min(stats["rendered_clusters"], self.config.max_render_clusters)
        inst = np.asarray(self.work.render_instance)[:n]
        glob = np.asarray(self.work.render_cluster)[:n]
        geom = np.asarray(self.scene.instance_geometry)[inst]
        return RenderList(inst.astype(np.int32), (glob - self._cluster_offset[geom]).astype(np.int32), stats)


_renderers: "weakref.WeakKeyDictionary[Scene, dict]" = weakref.WeakKeyDictionary()


def render_preloaded(
    scene: Scene,
    camera: Camera,
    pixel_error: float = 1.0,
    config: RuntimeConfig | None = None,
    culling: bool = False,
    ray_tracing: bool = False,
    culled_error_scale: float = 2.0,
    culling_bounds: str = "boxes",
    occlusion: bool = False,
    two_pass: bool = False,
) -> RenderList:
    """Render one camera with everything resident. Device arrays and work lists are cached per
    scene (and settings), so repeated calls neither re-upload nor recompile. `culling`,
    `ray_tracing`, `culled_error_scale`, `culling_bounds`, `occlusion`, `two_pass`: as `PreloadedRenderer`.
    With `occlusion`, the camera is rendered twice, the second time against the depth of the
    first (a still camera's second frame), and the second is returned."""
    config = config or RuntimeConfig()
    key = (config, culling_mode(bool(culling), bool(ray_tracing), culling_bounds), bool(occlusion), bool(two_pass))
    per_scene = _renderers.setdefault(scene, {})
    if key not in per_scene:
        per_scene[key] = PreloadedRenderer(scene, config, culling, ray_tracing, culling_bounds=culling_bounds,
                                           occlusion=occlusion, two_pass=two_pass)  # fmt: skip
    renderer = per_scene[key]
    renderer.culled_error_scale = check_culled_error_scale("render_preloaded", culled_error_scale)
    if occlusion:
        renderer.reset_occlusion()
        renderer.render(camera, pixel_error)
    return renderer.render(camera, pixel_error)
