"""LoD assets on disk: a versioned, checksummed file, written atomically (docs/design.md).

File format ("jaxstream-lod", FORMAT_VERSION): an uncompressed `.npz` (a zip of `.npy`
arrays, never pickled) holding every array of `ARRAY_FIELDS` under its own name, plus
`__meta__`, a uint8 array of UTF-8 JSON:

    format          "jaxstream-lod"
    format_version  FORMAT_VERSION (bump it whenever a field or its meaning changes)
    mesh_hash       `jaxstream.lod.mesh.mesh_digest` of the input mesh
    config          LodConfig.to_dict(), and config_digest, LodConfig.digest()
    build_info      what the build did (repairs, stuck triangles, timings); cache keys dropped
    arrays          name -> {dtype, shape}, for readable errors
    checksum        "sha256:<hex>" over every array (name, dtype, shape, bytes) in ARRAY_FIELDS order

The zip's own CRC-32 catches most damage; the sha256 catches the rest, and the stored
mesh hash and config digest make a stale cache detectable without reading its arrays.
`load_asset` refuses anything doubtful with an `AssetFileError` whose `reason` says why;
`build_lod_file` turns such a refusal into a rebuild, never into silent use.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import warnings
from pathlib import Path

import numpy as np

from .asset import ARRAY_FIELDS, LodAsset
from .config import LodConfig

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "AssetFileError",
    "AssetFileMissingError",
    "AssetCacheWarning",
    "is_asset_file",
    "save_asset",
    "load_asset",
    "build_lod_file",
    "cache_paths",
    "default_cache_dir",
]

FORMAT_NAME = "jaxstream-lod"
FORMAT_VERSION = 4  # 2: group errors by LodConfig.error_metric (the sample's quadric estimate by default); 3: cluster and node boxes; 4: group bytes in the sample's layout, with the mesh's normals and UVs
CACHE_SUFFIX = ".lod.npz"
_META_KEY = "__meta__"
# Keys of build_info that describe one load of the cache, not the asset: never saved.
_CACHE_KEYS = ("cache", "cache_path", "cache_problem")
# Leading dimension of each field, by name prefix (see LodAsset's Attributes table).
_LEADING = (("vertices", "V"), ("triangles", "T"), ("cluster_", "C"), ("group_", "G"), ("node_", "N"))


class AssetFileError(ValueError):
    """An asset file that cannot be used. `reason` is one of
    "missing" (no such file), "truncated" (cut off), "corrupt" (damaged or not an asset),
    "version" (another format version), "stale" (built from another mesh or config)."""

    REASONS = ("missing", "truncated", "corrupt", "version", "stale")

    def __init__(self, path: str | os.PathLike, reason: str, problem: str):
        assert reason in self.REASONS, reason
        self.path = str(path)
        self.reason = reason
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):  # keep (path, reason, problem) through pickling, e.g. across processes
        return (type(self), (self.path, self.reason, self.problem))


class AssetFileMissingError(AssetFileError, FileNotFoundError):
    """reason == "missing": also a FileNotFoundError, so either `except` catches it."""


class AssetCacheWarning(UserWarning):
    """The asset was built but its cache file could not be written."""


# ---------------------------------------------------------------- save


def save_asset(asset: LodAsset, path: str | os.PathLike) -> Path:
    """Write `asset` to `path` atomically and return the path.

    The file is written to a temporary file in the same folder, flushed and fsynced, then
    renamed over `path` (`os.replace`, atomic on POSIX and Windows). If anything fails, the
    temporary file is removed and whatever was at `path` before is left as it was.
    """
    path = Path(path)
    arrays = {name: np.ascontiguousarray(getattr(asset, name)) for name in ARRAY_FIELDS}
    problem = _check_arrays(arrays)
    if problem is not None:
        raise ValueError(f"save_asset: refusing to write {path}: {problem}")
    build_info = {k: v for k, v in (asset.build_info or {}).items() if k not in _CACHE_KEYS}
    meta = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "mesh_hash": str(asset.mesh_hash),
        "config": asset.config.to_dict(),
        "config_digest": asset.config.digest(),
        "build_info": build_info,
        "arrays": {name: {"dtype": a.dtype.str, "shape": list(a.shape)} for name, a in arrays.items()},
        "checksum": _checksum(arrays),
    }
    try:
        meta_bytes = json.dumps(meta, default=_json_default, sort_keys=True).encode()
    except (TypeError, ValueError) as error:
        raise ValueError(f"save_asset: asset.build_info is not JSON-serialisable: {error}") from error
    payload = dict(arrays)
    payload[_META_KEY] = np.frombuffer(meta_bytes, dtype=np.uint8)

    folder = path.parent
    tmp = folder / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    # O_EXCL: never reuse someone else's file; 0o666 minus the umask, like a plain open().
    # Errors name `path`, never the temporary file (an internal name the user never chose).
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    except OSError as error:
        raise _write_error(path, error) from None
    try:
        with os.fdopen(fd, "wb") as file:
            # Object arrays are impossible here (_check_arrays checked every dtype), so
            # nothing is pickled.
            np.savez(file, **payload)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(error, OSError):
            raise _write_error(path, error) from None
        raise
    _fsync_folder(folder)
    return path


def _write_error(path: Path, error: OSError) -> OSError:
    """The same kind of error, worded with the target path only."""
    reason = error.strerror or str(error)
    if isinstance(error, IsADirectoryError) or path.is_dir():
        reason = "is a folder, not a file"
    elif not path.parent.is_dir():
        reason = f"the folder {path.parent} does not exist"
    if not error.errno:
        return OSError(f"{path}: {reason}")
    out = type(error)(error.errno, reason)
    out.filename = str(path)
    return out


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable (POSIX); best effort elsewhere."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} value {value!r}")


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    digest = hashlib.sha256()
    for name in ARRAY_FIELDS:
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}\0{array.dtype.str}\0{list(array.shape)}\0".encode())
        digest.update(memoryview(array).cast("B"))
    return "sha256:" + digest.hexdigest()


def _check_arrays(arrays: dict[str, np.ndarray]) -> str | None:
    """What is wrong with these arrays as an asset, or None: presence, dtype, shape,
    consistent leading sizes, and every index in range."""
    sizes: dict[str, tuple[int, str]] = {}
    for name, (dtype, trailing) in ARRAY_FIELDS.items():
        if name not in arrays:
            return f"array {name!r} is missing"
        array = arrays[name]
        want = np.dtype(dtype)
        if array.dtype.kind != want.kind or array.dtype.itemsize != want.itemsize:
            return f"array {name!r} has dtype {array.dtype}, expected {want}"
        if array.ndim != 1 + len(trailing) or array.shape[1:] != trailing:
            expected = "(n, " + ", ".join(map(str, trailing)) + ")" if trailing else "(n,)"
            return f"array {name!r} has shape {array.shape}, expected {expected}"
        letter = next(letter for prefix, letter in _LEADING if name.startswith(prefix))
        if letter in sizes and sizes[letter][0] != array.shape[0]:
            first, count = sizes[letter][1], sizes[letter][0]
            return f"array {name!r} has {array.shape[0]} rows but {first!r} has {count} (both are {letter}-sized)"
        sizes.setdefault(letter, (array.shape[0], name))
    V, T, C, G, N = (sizes[letter][0] for _, letter in _LEADING)
    if G == 0 or N == 0:
        return f"an asset needs at least one group and one node, got {G} groups and {N} nodes"

    def out_of(name: str, low: int, high: int, values=None) -> str | None:
        values = arrays[name] if values is None else values
        if values.size and (int(values.min()) < low or int(values.max()) >= high):
            return f"{name} holds values in [{int(values.min())}, {int(values.max())}], outside [{low}, {high})"
        return None

    def ranges_fit(offset: str, count: str, total: int) -> str | None:
        start, length = arrays[offset].astype(np.int64), arrays[count].astype(np.int64)
        if length.size and (start.min() < 0 or length.min() < 0 or (start + length).max() > total):
            return f"{offset} + {count} address rows outside [0, {total})"
        return None

    return (
        out_of("triangles", 0, V)
        or ranges_fit("cluster_triangle_offset", "cluster_triangle_count", T)
        or out_of("cluster_group", 0, G)
        or out_of("cluster_generating_group", -1, G)
        or ranges_fit("group_cluster_offset", "group_cluster_count", C)
        or ranges_fit("node_child_offset", "node_child_count", N)
        or out_of("node_group", -1, G)
    )


# ---------------------------------------------------------------- load


def load_asset(
    path: str | os.PathLike, expect_mesh_hash: str | None = None, expect_config: LodConfig | str | None = None
) -> LodAsset:
    """Read and verify an asset file written by `save_asset`.

    `expect_mesh_hash` and `expect_config` (a LodConfig or its digest), when given, must
    match what the file was built from. Raises `AssetFileError` with `reason`
    "missing", "truncated", "corrupt", "version" or "stale"; nothing is unpickled.
    """
    path = Path(path)
    if not path.exists():
        raise AssetFileMissingError(path, "missing", "no such asset file")
    if path.is_dir():
        raise AssetFileError(path, "missing", "is a directory, not an asset file")
    size = path.stat().st_size
    if size == 0:
        raise AssetFileError(path, "truncated", "the asset file is empty (0 bytes)")
    with path.open("rb") as file:
        head = file.read(4)
        file.seek(max(0, size - (1 << 16) - 22))
        tail = file.read()
    if len(head) < 4 and b"PK\x03\x04".startswith(head):
        raise AssetFileError(path, "truncated", f"the file ends early ({size} bytes)")
    if head != b"PK\x03\x04":
        raise AssetFileError(path, "corrupt", f"not a {FORMAT_NAME} file (it does not start with a zip header)")
    # NOTE: the zip directory and its end record are the last thing written; a file cut
    # anywhere has lost (part of) them.
    end = tail.rfind(b"PK\x05\x06")
    if end < 0 or len(tail) - end < 22:
        raise AssetFileError(path, "truncated", f"the file ends early ({size} bytes, no complete zip directory)")
    comment_length = int.from_bytes(tail[end + 20 : end + 22], "little")
    if len(tail) - end < 22 + comment_length:
        raise AssetFileError(path, "truncated", f"the file ends early ({size} bytes, zip end record cut off)")

    try:
        npz = np.load(path, allow_pickle=False)
    except Exception as error:  # noqa: BLE001 (zipfile raises many kinds for a damaged directory)
        raise AssetFileError(path, "corrupt", f"cannot open the archive: {type(error).__name__}: {error}") from error
    with npz:
        meta = _read_meta(path, npz)
        config = _check_meta(path, meta, expect_mesh_hash, expect_config)
        arrays = {}
        for name in ARRAY_FIELDS:
            if name not in npz.files:
                raise AssetFileError(path, "corrupt", f"array {name!r} is missing")
            arrays[name] = _read_member(path, npz, name)
    problem = _check_arrays(arrays)
    if problem is not None:
        raise AssetFileError(path, "corrupt", problem)
    if _checksum(arrays) != meta.get("checksum"):
        raise AssetFileError(path, "corrupt", "the array checksum does not match: the file was damaged")
    return LodAsset(
        **arrays, config=config, mesh_hash=str(meta.get("mesh_hash", "")), build_info=dict(meta.get("build_info") or {})
    )


def _read_member(path: Path, npz, name: str) -> np.ndarray:
    try:
        return npz[name]
    except Exception as error:  # noqa: BLE001 (bad CRC, bad header, zlib, pickled data: all damage)
        raise AssetFileError(path, "corrupt", f"cannot read array {name!r}: {type(error).__name__}: {error}") from error


def _read_meta(path: Path, npz) -> dict:
    if _META_KEY not in npz.files:
        raise AssetFileError(path, "corrupt", f"not a {FORMAT_NAME} file (no {_META_KEY} entry)")
    raw = _read_member(path, npz, _META_KEY)
    try:
        meta = json.loads(raw.astype(np.uint8).tobytes().decode())
    except (ValueError, UnicodeDecodeError) as error:
        raise AssetFileError(path, "corrupt", f"the metadata is not valid JSON: {error}") from error
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise AssetFileError(path, "corrupt", f"not a {FORMAT_NAME} file (format {got!r})")
    return meta


def _check_meta(path: Path, meta: dict, expect_mesh_hash, expect_config) -> LodConfig:
    """Version and staleness from the metadata alone; returns the file's LodConfig."""
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise AssetFileError(
            path,
            "version",
            f"written in {FORMAT_NAME} format version {version!r}; this jaxstream reads version "
            f"{FORMAT_VERSION}: rebuild the asset",
        )
    if expect_mesh_hash is not None and meta.get("mesh_hash") != expect_mesh_hash:
        raise AssetFileError(
            path,
            "stale",
            f"built from another mesh (mesh hash {str(meta.get('mesh_hash'))[:12]}..., expected {expect_mesh_hash[:12]}...)",
        )
    try:
        config = LodConfig(**meta["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise AssetFileError(
            path, "stale", f"its build configuration does not fit this jaxstream's LodConfig: {error}"
        ) from error
    if config.digest() != meta.get("config_digest"):
        raise AssetFileError(path, "stale", "its build configuration digest does not match its configuration")
    if expect_config is not None:
        want = expect_config if isinstance(expect_config, str) else expect_config.digest()
        if config.digest() != want:
            changed = ""
            if isinstance(expect_config, LodConfig):
                diff = {
                    k: (v, getattr(expect_config, k))
                    for k, v in config.to_dict().items()
                    if k != "processes" and getattr(expect_config, k) != v
                }
                changed = ": " + ", ".join(f"{k} {old!r} -> {new!r}" for k, (old, new) in diff.items())
            raise AssetFileError(path, "stale", f"built with another configuration{changed}")
    return config


# ---------------------------------------------------------------- cache


def default_cache_dir() -> Path:
    """`$XDG_CACHE_HOME/jaxstream`, by default `~/.cache/jaxstream`."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(root) / "jaxstream"


def is_asset_file(path: str | os.PathLike) -> bool:
    """Whether `path` is a file this module's writer made (a zip whose metadata names the
    format), whole or damaged; False for anything else (a missing file, another zip, text).
    What may be replaced by a rebuilt cache: `jaxstream`'s commands never replace anything else."""
    import zipfile  # noqa: PLC0415

    try:
        with zipfile.ZipFile(path) as z:
            names = [n for n in z.namelist() if n.startswith("__meta__")]
            if not names:
                return False
            return FORMAT_NAME.encode() in z.read(names[0])
    except (OSError, zipfile.BadZipFile, KeyError, ValueError):
        return False


def cache_paths(
    mesh_path: str | os.PathLike, cache_dir: str | os.PathLike | None = None, config: LodConfig | None = None
) -> list[Path]:
    """Where the cache of a mesh file built with `config` is looked for, in order.

    Without `cache_dir`: `<mesh file name>.lod.npz` next to the mesh, then the default
    cache folder. With it: only `cache_dir`. In a cache folder the name also carries a
    hash of the mesh's absolute path, so meshes of the same name in different folders do
    not evict each other. The cache is keyed by the build configuration: the default
    `LodConfig()` has the plain names, any other config adds `cfg-<first 10 hex digits of
    its digest>` before the suffix, so builds with different options sit side by side and
    never overwrite each other.
    """
    mesh_path = Path(mesh_path)
    config = LodConfig() if config is None else config
    key = "" if config.digest() == LodConfig().digest() else f".cfg-{config.digest()[:10]}"
    tag = hashlib.sha256(str(mesh_path.resolve()).encode()).hexdigest()[:12]
    in_folder = f"{mesh_path.name}.{tag}{key}{CACHE_SUFFIX}"
    if cache_dir is not None:
        return [Path(cache_dir) / in_folder]
    return [mesh_path.with_name(mesh_path.name + key + CACHE_SUFFIX), default_cache_dir() / in_folder]


def build_lod_file(
    path: str | os.PathLike,
    config: LodConfig = LodConfig(),
    cache_dir: str | os.PathLike | None = None,
    progress: bool = False,
    rebuild: bool = False,
    write_cache: bool = True,
) -> LodAsset:
    """Load a mesh file and return its LoD asset, reusing a valid cache when there is one.

    A cache is valid when its mesh hash and config digest match and it passes every check
    of `load_asset`. Anything else (stale, corrupt, truncated, old version) is rebuilt and
    replaced, never used. `asset.build_info["cache"]` says what happened: "hit", "miss"
    (no cache file), "rebuild" (asked for), or the reason the cache was refused; with
    "cache_path" (the file read or written, None if saving failed) and "cache_problem"
    (why a cache was refused). If the cache cannot be written anywhere, the asset is still
    returned, with an `AssetCacheWarning`. `write_cache=False` reads a valid cache but never
    writes one (`jaxstream build --out` saves its one file itself).
    """
    from .meshio import load_mesh  # noqa: PLC0415 (imports trimesh)
    from .mesh import mesh_digest  # noqa: PLC0415 (the builder's modules, loaded on demand)

    path = Path(path)
    vertices, faces, source = load_mesh(path, return_info=True)
    mesh_hash = mesh_digest(vertices, faces)
    attributes = source["vertex_attributes"]
    candidates = cache_paths(path, cache_dir, config)

    status, problem = ("rebuild" if rebuild else "miss"), None
    if not rebuild:
        for candidate in candidates:
            if not candidate.exists():
                continue
            try:
                asset = load_asset(candidate, expect_mesh_hash=mesh_hash, expect_config=config)
                if asset.vertex_attributes != attributes:  # the file's normals or UVs changed
                    raise AssetFileError(candidate, "stale", f"built for vertex attributes {asset.vertex_attributes}, "
                                         f"the mesh now has {attributes}")  # fmt: skip
            except AssetFileError as error:
                if problem is None:  # report the first refusal: that is the file a user expects to be used
                    status, problem = error.reason, str(error)
                continue
            # The digest ignores `processes`; hand back the config the caller asked for.
            info = dict(asset.build_info, cache="hit", cache_path=str(candidate))
            return asset.replace(config=config, build_info=info)

    from .build import build_lod  # noqa: PLC0415

    asset = build_lod(vertices, faces, config=config, progress=progress, attributes=attributes)
    # The cache is keyed by what we hashed and asked for; make the asset say the same.
    changes = {}
    if asset.mesh_hash != mesh_hash:
        changes["mesh_hash"] = mesh_hash
    if asset.config != config:
        changes["config"] = config
    info = dict(asset.build_info)
    info.setdefault("source", {**source, "file": str(path)})

    saved, errors = None, []
    for candidate in candidates if write_cache else ():
        folder = candidate.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
            if not os.access(folder, os.W_OK):
                raise PermissionError(f"folder {folder} is not writable")
            save_asset(asset.replace(**changes, build_info=info), candidate)
        except OSError as error:
            errors.append(f"{candidate}: {error}")
            continue
        saved = candidate
        break
    if saved is None and write_cache:
        warnings.warn(
            f"{path}: built the LoD asset but could not save its cache ({'; '.join(errors)}); "
            "it will be rebuilt next time",
            AssetCacheWarning,
            stacklevel=2,
        )
    info.update(cache=status, cache_path=None if saved is None else str(saved))
    if problem is not None:
        info["cache_problem"] = problem
    return asset.replace(**changes, build_info=info)
