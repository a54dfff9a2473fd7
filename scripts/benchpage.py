"""What every benchmark page shares: the machine and code a run measured, where a page's
figures come from, markdown tables, and writing a run's JSON and its page.

A benchmark script measures into a dict `{"info": machine() | its own, ...}`, saves it with
`save_run` (docs/<name>_<backend>.json, so CPU and GPU runs made on different machines sit
side by side) and renders its page from every such file present with `write_page`.

The provenance rule (`provenance`): a page names the code of every run it shows, and
`write_page` refuses (`StaleRunError`) to render a run whose recorded commit is not an
ancestor of the tree it renders from (`git merge-base --is-ancestor`; a commit that is not in
the repository at all, or that was not recorded, counts the same), unless that run carries a
note saying why it is still shown (its info's "note"). The page then prints the run's state
("is not in this repository's history", ...) and the note. Where no git history can be read
(a lent device machine has none) nothing can be checked, and the page is not written: save
the JSON there and render with `--report` in a checkout.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- the run


def code_version(root: Path = ROOT) -> str:
    """The git commit measured (JAXSTREAM_COMMIT where the checkout has no .git, as on a
    device machine), with '+' when the tree had uncommitted changes outside docs/ (what the
    benchmarks write there, a run's own JSON among it, is not the code measured)."""
    if os.environ.get("JAXSTREAM_COMMIT"):
        return os.environ["JAXSTREAM_COMMIT"]
    try:
        head = _git(root, "rev-parse", "--short", "HEAD", check=True).stdout.strip()
        dirty = _git(root, "status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)docs").stdout.strip()
        return head + ("+" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def full_commit(root: Path = ROOT) -> str:
    """The full commit measured (`git rev-parse HEAD`; JAXSTREAM_COMMIT where the checkout has
    no .git), "unknown" where neither is there."""
    if os.environ.get("JAXSTREAM_COMMIT"):
        return os.environ["JAXSTREAM_COMMIT"]
    try:
        return _git(root, "rev-parse", "HEAD", check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_record() -> dict:
    """What a long run records of itself: `code` (`code_version`), `commit` (`full_commit`) and
    `machine` (`machine()` and the process's nice value)."""
    return dict(code=code_version(), commit=full_commit(), machine={**machine(), "nice": os.nice(0)})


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


def host() -> dict:
    """The machine and code of a run that does not use JAX (the builder, NumPy studies)."""
    import numpy as np

    return {
        "numpy": np.__version__,
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "code": code_version(),
    }


def machine() -> dict:
    """The machine, JAX backend, code and LoD metric of a run."""
    import jax

    dev = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "devices": jax.device_count(),
        "jax": jax.__version__,
        **host(),
        "lod_error_metric": lod_metric(),
    }


def machine_line(info: dict) -> str:
    """One line naming what a run measured on."""
    cores = f" ({info['cores']} cores)" if info.get("cores") else ""
    dev = info["device_kind"] if info["backend"] != "cpu" else f"{info['cpu']}{cores}"
    return (f"{info['backend']}, {dev}, jax {info['jax']}, {info['date']}, code {info.get('code', 'unrecorded')}, "
            f"LoD error {info.get('lod_error_metric', 'unrecorded')}")  # fmt: skip


# ----------------------------------------------------------------------------- provenance


class StaleRunError(SystemExit):
    """A page would show a run of code that the tree it renders from does not contain, and
    the run carries no note saying so.

    NOTE: a SystemExit, as argparse's errors are: uncaught, it ends a script with its message
    and no traceback (the run's JSON is saved before its page is rendered)."""


@dataclasses.dataclass(frozen=True)
class Source:
    """One run shown on a page: what it was (for the reader), the code it recorded, the
    note it carries (required when that code is not an ancestor of the rendering tree) and,
    for the mixed-runs warning, its LoD error metric."""

    what: str
    code: str | None
    note: str = ""
    lod_error_metric: str | None = None


def source(info: dict, what: str | None = None) -> Source:
    """The Source of a run's info dict: its "code" (or "commit"), "note" and LoD metric."""
    if what is None:
        dev = info.get("device_kind") if info.get("backend") not in (None, "cpu") else info.get("cpu")
        what = ", ".join(str(x) for x in (str(info.get("backend", "")).upper(), dev, info.get("date")) if x)
    return Source(what, info.get("code", info.get("commit")), info.get("note", ""), info.get("lod_error_metric"))


def sources(runs: list[dict]) -> list[Source]:
    """The Sources of runs saved by `save_run` (their "info")."""
    return [source(r["info"]) for r in runs]


def revision(code: str | None) -> str | None:
    """The git revision a recorded code names: "abc1234", "abc1234+" (uncommitted changes on
    top of it) and "parent of abc1234" (abc1234^); None when none was recorded."""
    if not code or code in ("unknown", "unrecorded"):
        return None
    code = code.strip()
    if code.startswith("parent of "):
        return code[len("parent of ") :].strip().rstrip("+") + "^"
    return code.rstrip("+")


STATES = {
    "ancestor": "",
    "not-ancestor": "is not an ancestor of the tree this page was rendered from",
    "not-in-history": "is not in this repository's history",
    "unrecorded": "was not recorded",
}


def state_text(code: str | None, state: str) -> str:
    """What a page says of a run's code: "code abc1234 is not in this repository's history"."""
    return "no code was recorded" if state == "unrecorded" else f"code {code} {STATES[state]}".rstrip()


def code_state(code: str | None, repo: Path = ROOT) -> str:
    """Where a run's recorded code stands against `repo`'s HEAD: one of STATES."""
    rev = revision(code)
    if rev is None:
        return "unrecorded"
    if _git(repo, "cat-file", "-e", f"{rev}^{{commit}}").returncode != 0:
        return "not-in-history"
    if _git(repo, "merge-base", "--is-ancestor", rev, "HEAD").returncode != 0:
        return "not-ancestor"
    return "ancestor"


def has_history(repo: Path = ROOT) -> bool:
    """Whether `repo` is a git checkout with a HEAD to check recorded commits against."""
    try:
        return _git(repo, "rev-parse", "--verify", "--quiet", "HEAD").returncode == 0
    except OSError:
        return False


def changed_since(code: str | None, repo: Path = ROOT, package: str = "jaxstream") -> bool:
    """Whether `package` (a folder of `repo`) differs between a run's commit and HEAD."""
    return _git(repo, "diff", "--quiet", revision(code), "HEAD", "--", package).returncode != 0


def provenance(runs: list[Source], repo: Path = ROOT, package: str = "jaxstream") -> list[str]:
    """The lines that tell where a page's figures come from: every run and its code (and
    whether `package` has changed since); a warning when the runs measured different code
    (or LoD error metrics); each run's note, after its state where its code is not an
    ancestor of `repo`'s HEAD. Raises StaleRunError, naming every such run, if any of them
    has no note."""
    if not runs:
        return []
    states = [code_state(s.code, repo) for s in runs]
    bad = [f"{s.what}: {state_text(s.code, st)}" for s, st in zip(runs, states) if st != "ancestor" and not s.note]
    if bad:
        raise StaleRunError(
            "refusing to render a page from runs of code this tree does not contain, with no note saying so: "
            + "; ".join(bad) + ". Rerun them here, or add a \"note\" to the run's info in its JSON saying why "
            "the page may still show it."
        )  # fmt: skip
    since = [st == "ancestor" and changed_since(s.code, repo, package) for s, st in zip(runs, states)]
    out = ["**Runs on this page**: " + "; ".join(
        f"{s.what}: code {s.code or 'unrecorded'}" + (f" ({package}/ has changed since)" if ch else "")
        for s, ch in zip(runs, since)) + "."]  # fmt: skip
    codes = {s.code or "unrecorded" for s in runs}
    metrics = {s.lod_error_metric for s in runs if s.lod_error_metric}
    if len(codes) > 1 and same_package(sorted(codes), repo, package):
        out[0] += (f" Their commits differ, but not in {package}/: the runs measured the same code.")
    elif len(codes) > 1:
        out[0] += (" **These runs measured different code**: a figure that sets one run against another "
                   "compares different work until both are rerun on the same code.")  # fmt: skip
    if len(metrics) > 1:
        out[0] += (f" They differ in LoD error metric too ({', '.join(sorted(metrics))}), which changes every cut: "
                   "their figures are not comparable.")  # fmt: skip
    notes = [(s, st) for s, st in zip(runs, states) if s.note or st != "ancestor"]
    if notes:
        out.append("")
        out += [f"- {s.what}: {state_text(s.code, st)}. {s.note}".rstrip() for s, st in notes]
    return out + [""]


def same_package(codes: list, repo: Path = ROOT, package: str = "jaxstream") -> bool:
    """Whether recorded codes (clean commits, none unrecorded or with local changes) hold the
    same `package`/ tree in `repo`'s history."""
    if any(c in (None, "unrecorded") or str(c).endswith("+") for c in codes):
        return False
    first = codes[0]
    return all(_git(repo, "diff", "--quiet", first, c, "--", package).returncode == 0 for c in codes[1:])


def _git(repo: Path, *args: str, check: bool = False) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=check)


# ----------------------------------------------------------------------------- tables


def cell(x, fmt: str = "{:.2f}") -> str:
    """A table cell of a number: `fmt` of it, "-" for a missing one (None or NaN)."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return fmt.format(x)


def verdict(ok: bool, fail: str = "**FAIL**") -> str:
    """A target's verdict cell."""
    return "pass" if ok else fail


def md_table(head: list[str], rows: list[list], right: set[int] | None = None) -> list[str]:
    """A markdown table; columns in `right` (default: all but the first) align right."""
    right = set(range(1, len(head))) if right is None else right
    rule = ["---:" if i in right else "---" for i in range(len(head))]
    out = ["| " + " | ".join(head) + " |", "|" + "|".join(rule) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out + [""]


# ----------------------------------------------------------------------------- files


def save_run(docs: Path, name: str, data: dict, suffix: str = "") -> Path:
    """docs/<name>_<backend><suffix>.json."""
    docs.mkdir(parents=True, exist_ok=True)
    path = docs / f"{name}_{data['info']['backend']}{suffix}.json"
    path.write_text(json.dumps(data, indent=1, default=float))
    print("wrote", path, flush=True)
    return path


def load_runs(docs: Path, name: str) -> list[dict]:
    """Every saved run of a benchmark (docs/<name>_*.json), CPU first, then by file name.
    Runs that kept their info under "machine" (older CLAS runs) have it under "info" too."""
    runs = [json.loads(p.read_text()) for p in sorted(docs.glob(f"{name}_*.json"))]
    for r in runs:
        if "info" not in r and "machine" in r:
            r["info"] = r["machine"]
    return sorted(runs, key=lambda r: r["info"]["backend"] != "cpu")


def page_text(title: str, intro: list[str], body: list[str], runs: list[Source], repo: Path = ROOT) -> str:
    """A page: its title, the intro, where its figures come from (`provenance`), the body."""
    lines = [f"# {title}", "", *intro, "", *provenance(runs, repo), *body]
    return "\n".join(lines).rstrip() + "\n"


def write_page(docs: Path, name: str, title: str, intro: list[str], body: list[str], runs: list[Source],
               repo: Path = ROOT) -> Path | None:  # fmt: skip
    """docs/<name>.md from `page_text`; raises StaleRunError as `provenance` does. Where
    `repo` has no git history to check the runs against, writes nothing and returns None."""
    if not has_history(repo):
        print(f"{name}.md not rendered: no git history in {repo} to check its runs' commits against "
              "(render it with --report in a checkout)", flush=True)  # fmt: skip
        return None
    text = page_text(title, intro, body, runs, repo)
    path = Path(docs) / f"{name}.md"
    path.write_text(text)
    print("wrote", path, flush=True)
    return path
