"""The rules for the files the commands write: a command never replaces its input, nor a
file jaxstream did not write. An asset (`.lod.npz`) or a build report that exists is replaced
only with `--force`; a run's output folder is marked as jaxstream's (`OUT_MARK`), and its files
are replaced by the next run into it; in a folder that is not marked, a file of an output's
name is never replaced. Checked before the work; files written whole or not at all."""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..lod.assetio import is_asset_file

__all__ = [
    "OUT_MARK",
    "check_out_dir",
    "check_out_file",
    "write_text_atomic",
    "is_asset_file",
    "REPORT_KEY",
    "is_report_file",
    "same_file",
    "check_asset_out",
    "check_report_out",
    "claim_out_dir",
]

# The file that marks a folder as a jaxstream run's output folder (its files are replaced by
# the next run into it).
OUT_MARK = ".jaxstream-out"


def check_out_dir(option: str, folder) -> Path:
    """An output folder: an existing writable folder, or one that can be made (its nearest
    existing parent a writable folder). Checked before the work."""
    folder = Path(folder)
    if folder.exists():
        if not folder.is_dir():
            raise ValueError(f"{option} {folder}: exists and is not a folder")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise ValueError(f"{option} {folder}: the folder is not writable (permission denied)")
        return folder
    parent = folder.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {folder}: cannot be created ({parent} is not a writable folder)")
    return folder


def check_out_file(option: str, file) -> Path:
    """An output file: not a folder, in a writable folder that exists or can be made (as an
    output folder: `check_out_dir`)."""
    file = Path(file)
    if file.is_dir():
        raise ValueError(f"{option} {file}: is a folder, not a file")
    parent = file.absolute().parent
    if parent.exists() and not parent.is_dir():
        raise ValueError(f"{option} {file}: {parent} is not a folder")
    if not parent.exists():
        check_out_dir(option, parent)
    elif not os.access(parent, os.W_OK | os.X_OK) or (file.exists() and not os.access(file, os.W_OK)):
        raise ValueError(f"{option} {file}: not writable (permission denied)")
    return file


def write_text_atomic(path: Path, text: str) -> None:
    """Write a whole file or nothing: a hidden file next to it, then renamed over it (an
    earlier file of that name stays as it was until the rename). Errors name `path` only."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as error:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise OSError(f"{path}: could not write ({error.strerror or error})") from None


REPORT_KEY = "jaxstream_build_report"


def is_report_file(path) -> bool:
    """A build report `jaxstream build --json` wrote (JSON with `REPORT_KEY`)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(data, dict) and REPORT_KEY in data


def same_file(a, b) -> bool:
    try:
        return Path(a).exists() and Path(b).exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _refuse_input(option: str, path, inputs) -> None:
    for source in inputs:
        if source is not None and same_file(path, source):
            also = "" if str(path) == str(source) else f" ({source})"
            raise ValueError(f"{option} {path}: is an input of this command{also}; it is never overwritten")


def _check_own_out(option: str, path, inputs, force: bool, ours, what: str) -> Path:
    """An output file of a kind jaxstream writes (`ours(path)` tells one, `what` names it):
    never an input, never a file of another kind; one of its kind only with `force`."""
    path = check_out_file(option, path)
    _refuse_input(option, path, inputs)
    if path.exists():
        if not ours(path):
            raise ValueError(f"{option} {path}: exists and is not {what}; it is never overwritten (choose another file)")
        if not force:
            raise ValueError(f"{option} {path}: {what} exists there; pass --force to replace it")
    return path


def check_asset_out(option: str, path, inputs=(), force: bool = False) -> Path:
    """An asset's output file: never an input, never a file that is not an asset; an asset
    that exists only with `force`. Checked before the work."""
    return _check_own_out(option, path, inputs, force, is_asset_file, "a jaxstream asset")


def check_report_out(option: str, path, inputs=(), force: bool = False) -> Path:
    """A build report's output file: as `check_asset_out`, for a report jaxstream wrote."""
    return _check_own_out(option, path, inputs, force, is_report_file, "a jaxstream build report")


def _ours(folder: Path) -> bool:
    """A folder a jaxstream run wrote: marked, or (before the mark) holding its summary."""
    if (folder / OUT_MARK).exists():
        return True
    try:
        data = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(data, dict) and "backend" in data and "outputs" in data


def claim_out_dir(option: str, folder, names=(), inputs=(), create: bool = True) -> Path:
    """A run's output folder, checked before the work: writable (`check_out_dir`); never
    holding an input under one of the `names` the run writes (paths relative to the folder);
    if it exists and is not a jaxstream output folder, holding none of them. With `create`,
    the folder is made and marked as jaxstream's."""
    folder = check_out_dir(option, folder)
    for name in names:
        _refuse_input(option, folder / name, inputs)
    if folder.exists() and not _ours(folder):
        there = [n for n in names if (folder / n).exists()]
        if there:
            raise ValueError(f"{option} {folder}: holds {there[0]}, which jaxstream did not write; it is never "
                             "overwritten (choose another folder)")  # fmt: skip
    if create:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            (folder / OUT_MARK).touch()
        except OSError as error:
            raise OSError(f"{option} {folder}: could not create the folder ({error.strerror or error})") from None
    return folder
