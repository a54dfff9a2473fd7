"""The small scene and configuration the stability and invariant tests share (one compile of
each jitted half per process, whatever the transforms, cameras and budgets)."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

import jaxstream as js
from jaxstream.lod import LodConfig, build_lod
from jaxstream.lod import procedural as P
from jaxstream.runtime import RuntimeConfig
from jaxstream.runtime.streaming import StreamingConfig

RT = RuntimeConfig(max_traversal_items=1 << 11, max_render_clusters=1 << 11)
CONFIG = StreamingConfig(max_groups=512, max_clusters=1 << 13, runtime=RT, age_threshold=3, latency_frames=2)
INSTANCES = 3
FRAMES = 16  # every replay of these tests has this many frames (one compiled scan length)


@lru_cache(maxsize=None)
def asset(scale: float = 1.0):
    v, f = P.demo_mesh(2000)
    return build_lod(v * scale, f, LodConfig(cluster_triangles=16, group_clusters=8))


def placements(scale=1.0, offset=(0.0, 0.0, 0.0), linear=None) -> np.ndarray:
    """INSTANCES transforms: `linear` (3, 3; default scale x identity) and instances 3 radii
    apart along x, around `offset`."""
    m = np.eye(3) * scale if linear is None else np.asarray(linear, np.float64)
    out = np.zeros((INSTANCES, 3, 4))
    for i in range(INSTANCES):
        out[i, :, :3] = m
        out[i, :, 3] = np.asarray(offset, np.float64) + [3.0 * scale * (i - 1), 0.0, 0.0]
    return out


def scene(transforms=None, object_scale: float = 1.0):
    t = placements() if transforms is None else transforms
    return js.Scene([asset(object_scale)] * INSTANCES, np.arange(INSTANCES, dtype=np.int32), np.asarray(t, np.float32))


def moving(n=FRAMES, center=(0.0, 0.0, 0.0), scale=1.0, near=1.5, far=300.0, **camera):
    """Twice in and out around `center` (distances in units of `scale`): loads and unloads both."""
    c = np.asarray(center, np.float64)
    out = []
    for f in range(n):
        a = 2.0 * math.pi * f / n
        d = scale * near * (far / near) ** (0.5 - 0.5 * math.cos(2.0 * math.pi * f / (n / 2)))
        eye = c + [d * math.cos(a), 0.3 * d, d * math.sin(a)]
        camera.setdefault("near", 0.01 * scale)
        out.append(js.Camera(eye=tuple(eye), target=tuple(c), **camera))
    return out
