"""jaxstream: simulate cluster LoD streaming (vk_lod_clusters) end to end.

The offline builder (`jaxstream.lod`) is NumPy only; names that need JAX are loaded lazily,
so `import jaxstream.lod` never imports JAX.
"""

from .lod import LodAsset, LodConfig, build_lod, select_clusters

__version__ = "0.1.0"

__all__ = ["LodAsset", "LodConfig", "build_lod", "select_clusters", "__version__"]
