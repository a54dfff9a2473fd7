"""scripts/benchpage.py's provenance rule, on a throwaway git repository: a page renders a
run only if the run's recorded commit is an ancestor of the tree it renders from, or if the
run carries a note (which the page then shows, after the run's state)."""

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import benchpage as bp  # noqa: E402

MISSING = "0123abc"  # a commit no repository here has


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout.strip()


def _commit(repo: Path, path: str, text: str) -> str:
    f = repo / path
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(text)
    _git(repo, "add", path)
    _git(repo, "commit", "-q", "-m", f"{path}: {text}")
    return _git(repo, "rev-parse", "--short", "HEAD")


@pytest.fixture(scope="module")
def repo(tmp_path_factory):
    """main: a -> b (the package changes) -> d (only docs change); side: a -> c."""
    r = tmp_path_factory.mktemp("repo")
    _git(r, "init", "-q")
    _git(r, "config", "user.email", "bench@example.com")
    _git(r, "config", "user.name", "bench")
    _git(r, "checkout", "-q", "-b", "main")
    a = _commit(r, "jaxstream/x.py", "1")
    b = _commit(r, "jaxstream/x.py", "2")
    _git(r, "checkout", "-q", "-b", "side", a)
    c = _commit(r, "jaxstream/x.py", "3")
    _git(r, "checkout", "-q", "main")
    d = _commit(r, "docs/page.md", "text")
    return SimpleNamespace(path=r, a=a, b=b, c=c, d=d)


def _run(code, note="", metric="sample (agg 4.1)", what="CPU run"):
    return bp.Source(what, code, note, metric)


def test_code_version_marks_changed_code_but_not_the_pages(repo, monkeypatch):
    monkeypatch.delenv("JAXSTREAM_COMMIT", raising=False)
    page, code = repo.path / "docs" / "page.md", repo.path / "jaxstream" / "x.py"
    try:
        page.write_text("a run's own output")
        assert bp.code_version(repo.path) == repo.d  # a benchmark writing its page changes no code
        code.write_text("changed")
        assert bp.code_version(repo.path) == repo.d + "+"
    finally:
        _git(repo.path, "checkout", "-q", "--", ".")


def test_state_text():
    assert bp.state_text("abc1234", "not-in-history") == "code abc1234 is not in this repository's history"
    assert bp.state_text(None, "unrecorded") == "no code was recorded"
    assert bp.state_text("abc1234", "ancestor") == "code abc1234"


def test_revision_reads_every_recorded_form():
    assert bp.revision("abc1234") == "abc1234"
    assert bp.revision("abc1234+") == "abc1234"
    assert bp.revision("parent of abc1234") == "abc1234^"
    assert [bp.revision(x) for x in (None, "", "unknown", "unrecorded")] == [None] * 4


def test_code_state_against_head(repo):
    state = {code: bp.code_state(code, repo.path) for code in
             (repo.a, repo.b, repo.d, repo.a + "+", f"parent of {repo.b}", repo.c, MISSING, None, "unknown")}  # fmt: skip
    assert state == {
        repo.a: "ancestor",
        repo.b: "ancestor",
        repo.d: "ancestor",
        repo.a + "+": "ancestor",
        f"parent of {repo.b}": "ancestor",
        repo.c: "not-ancestor",
        MISSING: "not-in-history",
        None: "unrecorded",
        "unknown": "unrecorded",
    }
    # The same commit seen from the side branch: main's b is not an ancestor there.
    _git(repo.path, "checkout", "-q", "side")
    try:
        assert bp.code_state(repo.b, repo.path) == "not-ancestor"
        assert bp.code_state(repo.c, repo.path) == "ancestor"
    finally:
        _git(repo.path, "checkout", "-q", "main")


@pytest.mark.parametrize("which", ["c", "missing", "unrecorded"])
def test_refuses_a_run_of_other_code_without_a_note(repo, tmp_path, which):
    code = {"c": repo.c, "missing": MISSING, "unrecorded": None}[which]
    state = {"c": "not-ancestor", "missing": "not-in-history", "unrecorded": "unrecorded"}[which]
    runs = [_run(repo.d, what="CPU run"), _run(code, what="GPU run")]
    with pytest.raises(bp.StaleRunError) as e:
        bp.write_page(tmp_path, "page", "Title", ["intro"], ["body"], runs, repo=repo.path)
    message = str(e.value)
    assert f"GPU run: {bp.state_text(code, state)}" in message
    assert "CPU run" not in message  # the run of HEAD's code is fine
    assert not (tmp_path / "page.md").exists()


@pytest.mark.parametrize("which", ["c", "missing", "unrecorded"])
def test_a_note_lets_the_page_render_and_the_page_shows_it(repo, tmp_path, which):
    code = {"c": repo.c, "missing": MISSING, "unrecorded": None}[which]
    state = {"c": "not-ancestor", "missing": "not-in-history", "unrecorded": "unrecorded"}[which]
    runs = [_run(repo.d), _run(code, note="Made on a branch since dropped; rerun pending.", what="GPU run")]
    path = bp.write_page(tmp_path, "page", "Title", ["intro"], ["## body"], runs, repo=repo.path)
    text = path.read_text()
    assert text.startswith("# Title\n\nintro\n\n**Runs on this page**: ")
    assert f"- GPU run: {bp.state_text(code, state)}. Made on a branch since dropped; rerun pending." in text
    assert text.rstrip().endswith("## body")


def test_runs_of_head_need_no_note_and_say_whether_the_package_changed_since(repo):
    lines = bp.provenance([_run(repo.a, what="old run"), _run(repo.b, what="new run")], repo.path)
    head = lines[0]
    # a -> b changed jaxstream/; b -> d (HEAD) changed only docs/.
    assert f"old run: code {repo.a} (jaxstream/ has changed since)" in head
    assert f"new run: code {repo.b};" not in head and f"new run: code {repo.b}." in head
    assert "**These runs measured different code**" in head
    assert not any(x.startswith("- ") for x in lines)  # no notes: none needed, none given


def test_runs_of_commits_with_the_same_package_are_said_to_measure_the_same_code(repo):
    """b and d differ only in docs/: their runs measured the same jaxstream/; a and b do not."""
    same = bp.provenance([_run(repo.b), _run(repo.d, what="GPU run")], repo.path)[0]
    assert "the runs measured the same code" in same and "**These runs measured different code**" not in same
    assert bp.same_package([repo.b, repo.d], repo.path) and not bp.same_package([repo.a, repo.b], repo.path)
    assert not bp.same_package([repo.d, repo.d + "+"], repo.path) and not bp.same_package([repo.d, None], repo.path)


def test_a_note_on_a_run_of_head_is_shown_too(repo):
    lines = bp.provenance([_run(repo.d, note="Measured on a shared machine.")], repo.path)
    assert f"- CPU run: code {repo.d}. Measured on a shared machine." in lines
    assert "different code" not in lines[0]


def test_mixed_lod_metrics_are_named(repo):
    same = bp.provenance([_run(repo.d), _run(repo.d, what="GPU run")], repo.path)[0]
    mixed = bp.provenance([_run(repo.d), _run(repo.d, metric="bound (agg 7)", what="GPU run")], repo.path)[0]
    assert "LoD error metric" not in same and "different code" not in same
    assert "They differ in LoD error metric too (bound (agg 7), sample (agg 4.1))" in mixed


def test_no_history_renders_nothing(tmp_path):
    bare = tmp_path / "no_git"
    bare.mkdir()
    docs = tmp_path / "docs"
    docs.mkdir()
    assert not bp.has_history(bare)
    assert bp.write_page(docs, "page", "Title", [], [], [_run("abc1234")], repo=bare) is None
    assert not (docs / "page.md").exists()


def test_load_runs_reads_info_kept_under_machine(tmp_path):
    (tmp_path / "x_gpu.json").write_text('{"machine": {"backend": "gpu", "code": "abc"}}')
    (tmp_path / "x_cpu.json").write_text('{"info": {"backend": "cpu", "code": "def"}}')
    runs = bp.load_runs(tmp_path, "x")
    assert [r["info"]["code"] for r in runs] == ["def", "abc"]  # CPU first


def test_run_record_names_the_full_commit_and_the_machine(repo, monkeypatch):
    monkeypatch.delenv("JAXSTREAM_COMMIT", raising=False)
    assert bp.full_commit(repo.path) == _git(repo.path, "rev-parse", "HEAD")
    monkeypatch.setenv("JAXSTREAM_COMMIT", "abc1234")  # a device machine: no .git
    record = bp.run_record()
    assert record["code"] == record["commit"] == "abc1234" and "nice" in record["machine"]
