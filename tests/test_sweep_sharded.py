"""`sweep` sharded over several devices equals the unsharded `vmap` bit for bit.

The devices are simulated CPU devices (XLA_FLAGS=--xla_force_host_platform_device_count=4),
which must be set before JAX starts, so the checks run in a subprocess
(tests/sharded_sweep_worker.py) and the rest of the suite keeps its single device."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


@pytest.fixture(scope="module", params=["short", pytest.param("full", marks=pytest.mark.slow)])
def report(request):
    """The worker's report: "short" (the suite's case) runs one padded size on 4 devices; "full"
    adds a second padded size and 2 devices."""
    env = dict(os.environ)
    # Four CPU devices; LLVM's optimisation off halves the compile times (both sides of every
    # comparison are compiled with the same flags).
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
                        " --xla_backend_optimization_level=0").strip()  # fmt: skip
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    args = [sys.executable, str(HERE / "sharded_sweep_worker.py")] + (["--full"] if request.param == "full" else [])
    r = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    out["mode"] = request.param
    return out


def test_four_simulated_devices(report):
    assert report["devices"] == 4


def test_sharded_equals_unsharded_every_key_every_setting(report):
    assert len(report["cases"]) == (7 if report["mode"] == "full" else 4)
    for c in report["cases"]:
        assert c["differ"] == [], c


def test_padding_is_dropped(report):
    for c in report["cases"]:
        assert c["results"] == c["settings"], c
    assert report["padded"] == [3, 4]


def test_one_compile_per_padded_batch_and_device_count(report):
    compiled = [(c["devices"], c["settings"], c["compiled"]) for c in report["cases"]]
    if report["mode"] == "short":  # one padded size: one compile throughout
        assert compiled == [(4, 3, 1), (4, 4, 1), (4, 4, 1), (4, 4, 1)]
        assert report["compiled_4_after_lower"] == 1
        return
    assert compiled == [
        (4, 3, 1),  # padded to 4
        (4, 4, 1),  # the same padded size
        (4, 6, 2),  # padded to 8
        (4, 4, 2),  # new budget values
        (4, 4, 2),  # devices=None: all local devices
        (2, 3, 1),  # padded to 4 on 2 devices
        (2, 4, 1),
    ]
    assert report["compiled_4_after_lower"] == 2


def test_single_device_is_the_plain_path(report):
    assert report["single_device_is_plain"]


def test_no_collectives_and_outputs_split_over_the_batch(report):
    assert report["collectives"] == []
    assert report["out_spec"] in ("P('batch',)", "PartitionSpec('batch',)")
    assert report["out_devices"] == 4


def test_streaming_happened(report):
    served = report["reference_settled"]
    assert min(served) > 0 and len(set(served)) > 1  # the budgets matter: settings differ
