"""What the sample's default view changes against jaxstream's earlier one, on (a) and (b).

The same eyes, two views: "hd" (fov 45, 1920 x 1080, near 0.01, no far plane: jaxstream's
earlier default) and "sample" (fov 60, the sample's 1152 x 562 pane, its clip planes from the
scene's size). Per scene: the triangles of the cut from the benchmark's fixed view (everything
resident, 1 pixel), and along the flythrough (streaming, the default configuration, 1 pixel)
the rendered triangles (median), resident geometry at the end and at its peak, loads served
and bytes transferred (totals).

    python scripts/compare_views.py              # (a) and (b), 120 frames
    python scripts/compare_views.py --frames 40 --scenes a
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # scripts/
import bench_scenes as S  # noqa: E402

import jaxstream as js  # noqa: E402
from jaxstream.runtime import PreloadedRenderer, RuntimeConfig, readback  # noqa: E402
from jaxstream.scene.camera import VIEWS  # noqa: E402


def views_of(b):
    """(name, fixed camera, path cameras function) for each view, the same eyes."""
    sample_fixed = b.view
    hd_fixed = sample_fixed.replace(**VIEWS["hd"], near=0.01, far=math.inf)
    near, far = b.path.near, b.path.far

    def sample(n):
        return b.path.cameras(n)

    def hd(n):
        return [c.replace(**VIEWS["hd"], near=0.01, far=math.inf) for c in b.path.cameras(n)]

    return [("hd", hd_fixed, hd), ("sample", sample_fixed, sample)], (near, far)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--scenes", nargs="+", default=["a", "b"])
    args = p.parse_args(argv)
    import jax

    print(f"machine: {platform.processor() or platform.machine()}, {jax.default_backend()}, jax {jax.__version__}")
    big = S.demo()
    rows = []
    for key in args.scenes:
        b = S.get(key, big)
        views, (near, far) = views_of(b)
        print(f"{b.name}: sample clip planes near {near:.4g}, far {far:.4g}")
        for name, fixed, cams in views:
            r = PreloadedRenderer(b.scene, RuntimeConfig())
            cut = readback(r.run(r.view(fixed, 1.0)))
            h = js.replay(b.scene, S.config(), cams(args.frames))
            mib = 1 << 20
            row = dict(scene=b.name, view=name, cut_triangles=int(cut["rendered_triangles"]),
                       rendered_median=float(np.median(h["rendered_triangles"])),
                       resident_end_mib=h["geometry_used_bytes"][-1] / mib, resident_peak_mib=h["geometry_used_bytes"].max() / mib,
                       loads=int(h["loads_served"].sum()), transfer_mib=h["transfer_bytes"].sum() / mib)  # fmt: skip
            rows.append(row)
            print("  " + ", ".join(f"{k} {v:,.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()
                                   if k != "scene"))  # fmt: skip
    print("\nratios sample / hd:")
    for key in args.scenes:
        hd, sm = [r for r in rows if r["scene"] == S.name_of(key)]
        print(f"  {hd['scene']}: " + ", ".join(f"{k} {sm[k] / hd[k]:.2f}x" for k in hd if k not in ("scene", "view") and hd[k]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
