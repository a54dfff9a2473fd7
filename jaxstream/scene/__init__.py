"""Scenes, cameras and camera paths (docs/design.md). Plain NumPy: no JAX in this package."""

from .camera import FRUSTUM_PLANE_NAMES, Camera
from .path import CameraPath, CameraPathError, CameraPathWarning, Keyframe
from .scene import Scene, demo_path, demo_scene

__all__ = [
    "Camera",
    "CameraPath",
    "CameraPathError",
    "CameraPathWarning",
    "FRUSTUM_PLANE_NAMES",
    "Keyframe",
    "Scene",
    "demo_path",
    "demo_scene",
]
