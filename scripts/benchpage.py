"""What every benchmark page shares: the machine and code a run measured, markdown tables,
the warning for a page that mixes runs of different code, and writing a page with its JSON.

A benchmark script measures into a dict `{"info": machine(...) | its own, ...}`, saves it
with `save_run` (docs/<name>_<backend>.json, so CPU and GPU runs made on different machines
sit side by side), and renders its page from every such file present with `write_page`.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def code_version() -> str:
    """The git commit measured (JAXSTREAM_COMMIT where the checkout has no .git, as on a
    device machine), with '+' when the tree had uncommitted changes."""
    if os.environ.get("JAXSTREAM_COMMIT"):
        return os.environ["JAXSTREAM_COMMIT"]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        return head + ("+" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def lod_metric() -> str:
    """The default LoD error metric the run's assets were built with (and its aggressiveness)."""
    from jaxstream.lod import LodConfig

    c = LodConfig()
    return f"{c.error_metric} (agg {c.simplify_aggressiveness:g})"


def machine() -> dict:
    """The machine, JAX backend, code and LoD metric of a run."""
    import jax
    import numpy as np

    dev = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "devices": jax.device_count(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "code": code_version(),
        "lod_error_metric": lod_metric(),
    }


def machine_line(info: dict) -> str:
    """One line naming what a run measured on."""
    dev = info["device_kind"] if info["backend"] != "cpu" else f"{info['cpu']} ({info['cores']} cores)"
    return (f"{info['backend']}, {dev}, jax {info['jax']}, {info['date']}, code {info.get('code', 'unrecorded')}, "
            f"LoD error {info.get('lod_error_metric', 'unrecorded')}")  # fmt: skip


def mixed_runs_note(runs: list[dict]) -> list[str]:
    """A warning for a page whose runs measured different code or LoD error metrics (each
    machine's section names its own), so no one compares them as if they were alike."""
    kinds = sorted({(r["info"].get("code", "unrecorded"), r["info"].get("lod_error_metric", "unrecorded")) for r in runs})
    if len(kinds) < 2:
        return []
    listed = "; ".join(f"code {c}, LoD error {m}" for c, m in kinds)
    return [
        f"**These runs measured different code** ({listed}). The LoD error metric changes every cut, so "
        "figures of different metrics are not comparable: a target that sets one machine against another "
        "compares different work until both are rerun on the same code.",
        "",
    ]


def cell(x, fmt: str = "{:.2f}") -> str:
    """A table cell of a number: `fmt` of it, "-" for a missing one (None or NaN)."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return fmt.format(x)


def md_table(head: list[str], rows: list[list], right: set[int] | None = None) -> list[str]:
    """A markdown table; columns in `right` (default: all but the first) align right."""
    right = set(range(1, len(head))) if right is None else right
    rule = ["---:" if i in right else "---" for i in range(len(head))]
    out = ["| " + " | ".join(head) + " |", "|" + "|".join(rule) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out + [""]


def save_run(docs: Path, name: str, data: dict) -> Path:
    """docs/<name>_<backend>.json."""
    docs.mkdir(parents=True, exist_ok=True)
    path = docs / f"{name}_{data['info']['backend']}.json"
    path.write_text(json.dumps(data, indent=1, default=float))
    return path


def load_runs(docs: Path, name: str) -> list[dict]:
    """Every saved run of a benchmark, CPU first."""
    runs = [json.loads(p.read_text()) for p in sorted(docs.glob(f"{name}_*.json"))]
    return sorted(runs, key=lambda r: r["info"]["backend"] != "cpu")


def write_page(docs: Path, name: str, lines: list[str]) -> Path:
    """docs/<name>.md from its lines."""
    path = docs / f"{name}.md"
    path.write_text("\n".join(lines).rstrip() + "\n")
    return path
