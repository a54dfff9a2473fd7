"""The float32 traversal decisions against a float64 evaluation of the same rule.

    python scripts/float64_decisions.py           # writes docs/float64_decisions.json, re-renders docs/reliability.md
    python scripts/float64_decisions.py --report  # only re-render docs/reliability.md

The streaming traversal decides `min(e * s, FLT_MAX) >= threshold * max(near, |eye - W(c)| - r * s)`
in float32, in the fixed order of `jaxstream.lod.select.coarse_enough` (the JAX passes and
the NumPy oracle agree with it bit for bit, tests/test_streaming_oracle.py). Here the same
rule is evaluated in float64 from the float64 placement, eye and threshold the float32 inputs
were rounded from, for every node and group metric of three instances of a small asset, seen
from random cameras at 1.5 to 300 object sizes, per instance scale and map offset. A test
"differs" when the two decisions differ; its margin is |lhs - rhs| / rhs in float64 (how far
the true value was from the threshold). Beside the NumPy rule, the JAX path decides the same
tests as the traversal runs it (`jaxstream.runtime.metric.coarse_enough`, jitted, its products
kept apart by a run-time zero): each row counts its tests that differ from float64 and from
NumPy's decision.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import benchpage as bp  # noqa: E402

from jaxstream.lod import LodConfig, build_lod  # noqa: E402
from jaxstream.lod import procedural as P  # noqa: E402
from jaxstream.lod.select import coarse_enough, instance_scale  # noqa: E402

OUT = ROOT / "docs" / "float64_decisions.json"
SCALES = (1e-6, 1e-3, 1.0, 1e3, 1e6)
OFFSETS = (0.0, 1e3, 1e5, 1e6, 1e7)
CAMERAS = 200
PIXEL_SCALE = np.tan(np.radians(45.0) / 2) / 1080  # the "hd" view (jaxstream's earlier default): fov 45, 1080 rows
f32 = np.float32


def rule64(sphere, error, eye, transform, scale, threshold, near):
    """The rule in float64 (the same formula, no clamping needed: float64 holds FLT_MAX * 1e6)."""
    c = sphere[:, :3] @ transform[:, :3].T + transform[:, 3]
    dist = np.maximum(near, np.linalg.norm(eye - c, axis=1) - sphere[:, 3] * scale)
    lhs = np.minimum(error * scale, np.float64(np.finfo(np.float32).max))
    rhs = threshold * dist
    return lhs >= rhs, lhs, rhs


def describe(rows: list) -> str:
    """The page's reading of the table, from the numbers."""
    ratio = lambda r: r["offset"] / r["scale"]  # noqa: E731
    zero = [r for r in rows if r["offset"] == 0]
    clean = [ratio(r) for r in rows if r["differ"] == 0 and r["offset"] > 0]
    dirty = sorted((r for r in rows if r["differ"]), key=ratio)
    text = (f"Reading: with no offset no test differs at any scale ({sum(r['differ'] for r in zero)} of "
            f"{sum(r['tests'] for r in zero):,}); the rule is scale-invariant and so is float32's relative error. "
            "What matters is the offset relative to the object's size, offset / scale: a float32 coordinate of "
            "size `offset` is off by up to offset x 6e-8, so the world positions of the metric spheres, and the "
            "distances, carry that error. ")  # fmt: skip
    if clean:
        text += f"Up to offset / scale = {max(clean):g} no test differs. "
    if dirty:
        first = dirty[0]
        text += (f"From {ratio(first):g} on some do: {first['differ']} of {first['tests']:,} at offset / scale "
                 f"{ratio(first):g} (margins up to {first['max_margin_differ']:.2g}, within the float32 error of "
                 "coordinates that size). ")  # fmt: skip
        far = [r for r in dirty if ratio(r) >= 1e8]
        if far:
            share = max(r["differ"] / r["tests"] for r in far)
            margin = max(r["max_margin_differ"] for r in far)
            text += (f"At offset / scale >= 1e8 the object is smaller than the float32 spacing of its own "
                     f"coordinates (it collapses to a few representable points): up to {100 * share:.1f} % of "
                     f"tests differ, with margins up to {margin:.2g}. The streaming stays stable there (no NaN or "
                     "inf, every invariant; tests/test_stability.py and the soak), but its LoD choice is that "
                     "of the rounded scene. Keep offset / scale below about 1e6 (for instance, re-centre the "
                     "map around the camera) where decisions must match exact arithmetic.")  # fmt: skip
    if all("jax_vs_numpy" in r for r in rows):
        same = sum(r["jax_vs_numpy"] for r in rows)
        total = sum(r["tests"] for r in rows)
        jd = sum(r["jax_differ"] for r in rows)
        if same == 0:
            text += (f" The JAX path decides as the NumPy rule on every test ({total:,} with finite errors, and the "
                     f"terminal metrics besides), so it differs from float64 exactly where NumPy does ({jd:,} "
                     "tests in all).")  # fmt: skip
        else:
            text += (f" The JAX path's decision differs from the NumPy rule's on {same:,} tests (of {total:,}); it "
                     f"differs from float64 on {jd:,}.")  # fmt: skip
    return text


def jax_rule():
    """The JAX path's decisions for a batch of (eye, transform, scale, threshold, near) over
    the same metrics: (B, M) bool, jitted once per shape."""
    import jax
    import jax.numpy as jnp

    from jaxstream.runtime.metric import coarse_enough as jax_coarse_enough

    def one(spheres, errors, eye, transform, scale, threshold, near, zero):
        M = errors.shape[0]
        return jax_coarse_enough(spheres, errors, eye, jnp.broadcast_to(transform, (M, 3, 4)), jnp.full(M, scale),
                                 threshold, near, jnp.float32(1.0), zero)  # fmt: skip

    return jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0, 0, None)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--report", action="store_true", help="only re-render docs/reliability.md")
    if not p.parse_args(argv).report:
        measure()
    import reliability_report

    reliability_report.main([])
    return 0


def measure() -> None:
    v, f = P.demo_mesh(2000)
    a = build_lod(v, f, LodConfig(cluster_triangles=16, group_clusters=8))
    spheres = np.concatenate([a.node_sphere, a.group_sphere]).astype(np.float64)
    errors = np.concatenate([a.node_error, a.group_error]).astype(np.float64)
    finite = errors < np.finfo(np.float32).max  # terminal groups (FLT_MAX) pass either way
    decide = jax_rule()
    rows = []
    for scale in SCALES:
        for offset in OFFSETS:
            rng = np.random.default_rng([7, int(np.log10(scale) + 10), int(np.log10(offset + 1) * 10)])
            tests = differ = jax_differ = jax_numpy = 0
            max_margin_differ, min_margin = None, np.inf
            batch, truth = [], []
            for k in range(CAMERAS):
                dist = scale * 1.5 * 200.0 ** rng.random()
                direction = rng.normal(size=3)
                eye64 = np.array([offset, 0.0, 0.0]) + dist * direction / np.linalg.norm(direction)
                pixel_error = float(rng.choice([0.5, 1.0, 2.0]))
                thr64 = PIXEL_SCALE * pixel_error
                thr32 = f32(f32(PIXEL_SCALE) * f32(pixel_error))
                near64 = 0.01 * scale
                for i in range(3):
                    t64 = np.zeros((3, 4))
                    t64[:, :3] = np.eye(3) * scale
                    t64[:, 3] = [offset + 3.0 * scale * (i - 1), 0.0, 0.0]
                    t32 = t64.astype(f32)
                    got = coarse_enough(spheres.astype(f32), errors.astype(f32), eye64.astype(f32), t32,
                                        instance_scale(t32), thr32, f32(near64))  # fmt: skip
                    want, lhs, rhs = rule64(spheres, errors, eye64, t64, scale, thr64, near64)
                    batch.append((eye64.astype(f32), t32, instance_scale(t32), thr32, f32(near64)))
                    truth.append((got, want))
                    margin = np.abs(lhs - rhs) / rhs
                    d = (got != want) & finite
                    tests += int(finite.sum())
                    differ += int(d.sum())
                    if d.any():
                        m = float(margin[d].max())
                        max_margin_differ = m if max_margin_differ is None else max(max_margin_differ, m)
                    min_margin = min(min_margin, float(margin[finite].min()))
            eyes, ts, ss, thrs, nears = (np.stack(x) for x in zip(*batch))
            jx = np.asarray(decide(spheres.astype(f32), errors.astype(f32), eyes, ts, ss, thrs, nears, np.int32(0)))
            for row, (got, want) in zip(jx, truth):
                jax_differ += int(((row != want) & finite).sum())
                jax_numpy += int((row != got).sum())  # every metric, the terminal ones included
            rows.append(dict(scale=scale, offset=offset, tests=tests, differ=differ, jax_differ=jax_differ,
                             jax_vs_numpy=jax_numpy, max_margin_differ=max_margin_differ, min_margin=min_margin))  # fmt: skip
            print(f"scale {scale:8g} offset {offset:8g}: {differ:6d} of {tests} differ (JAX {jax_differ}, "
                  f"JAX != NumPy {jax_numpy}), "
                  f"largest margin of a differing test {max_margin_differ}, smallest margin {min_margin:.3g}")  # fmt: skip
    reading = describe(rows)
    OUT.write_text(json.dumps(dict(
        what="float32 decisions of the streaming traversal against float64 (`scripts/float64_decisions.py`).",
        description=f"{CAMERAS} random cameras x 3 instances x {int(finite.sum())} node and group metrics with "
                    "finite errors; distances 1.5 to 300 object sizes, pixel errors 0.5, 1, 2; margins relative "
                    "to the threshold side, in float64",
        **bp.run_record(),
        tests_per_setting=rows[0]["tests"], rows=rows, reading=reading), indent=1) + "\n")  # fmt: skip
    print(f"wrote {OUT}")


if __name__ == "__main__":
    sys.exit(main())
