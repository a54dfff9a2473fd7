"""Camera paths shared by the streaming tests."""

from __future__ import annotations

import math

import jaxstream as js


def moving_cameras(n, near=3.0, far=60.0):
    """Around the scene, in and out between `near` and `far` twice: loads and unloads both happen."""
    out = []
    for f in range(n):
        a = 2.0 * math.pi * f / n
        d = near * (far / near) ** (0.5 - 0.5 * math.cos(2.0 * math.pi * f / (n / 2)))
        out.append(js.Camera(eye=(d * math.cos(a), 0.3 * d, d * math.sin(a)), target=(0.0, 0.0, 0.0)))
    return out
