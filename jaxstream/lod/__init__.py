"""Offline cluster LoD building (docs/design.md). NumPy only: this package never imports JAX."""

from .asset import LodAsset, group_device_bytes
from .build import build_lod
from .config import LodConfig
from .mesh import MeshError, mesh_digest, prepare_mesh
from .select import coarse_enough, instance_scale, select_clusters

# File I/O pulls in trimesh; load it on first use so `import jaxstream.lod` stays light.
_LAZY = {
    "load_mesh": "jaxstream.lod.meshio",
    "load_scene_meshes": "jaxstream.lod.meshio",
    "save_asset": "jaxstream.lod.assetio",
    "load_asset": "jaxstream.lod.assetio",
    "build_lod_file": "jaxstream.lod.assetio",
    "AssetFileError": "jaxstream.lod.assetio",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'jaxstream.lod' has no attribute {name!r}")


__all__ = [
    *_LAZY,
    "LodAsset",
    "LodConfig",
    "MeshError",
    "build_lod",
    "coarse_enough",
    "group_device_bytes",
    "instance_scale",
    "mesh_digest",
    "prepare_mesh",
    "select_clusters",
]
