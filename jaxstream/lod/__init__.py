"""Offline cluster LoD building (SPEC section 3). NumPy only: this package never imports JAX."""

from .asset import LodAsset, group_device_bytes
from .build import build_lod
from .config import LodConfig
from .mesh import MeshError, mesh_digest, prepare_mesh
from .select import coarse_enough, instance_scale, select_clusters

__all__ = [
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
