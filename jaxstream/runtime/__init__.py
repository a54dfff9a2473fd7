"""The device passes in JAX (docs/design.md): pure functions over pytrees."""

from .frame import PreloadedRenderer, RenderList, preloaded_frame, readback, render_preloaded, view_of
from .scene_arrays import scene_arrays, scene_shape
from .traversal import SceneShape, Workspace, make_workspace, traversal_run
from .types import ERROR_BITS, RuntimeConfig, SceneArrays, TraversalResult, View

__all__ = [
    "ERROR_BITS",
    "PreloadedRenderer",
    "RenderList",
    "RuntimeConfig",
    "SceneArrays",
    "SceneShape",
    "TraversalResult",
    "View",
    "Workspace",
    "make_workspace",
    "preloaded_frame",
    "readback",
    "render_preloaded",
    "scene_arrays",
    "scene_shape",
    "traversal_run",
    "view_of",
]
