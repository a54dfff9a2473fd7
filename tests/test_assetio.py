"""Asset files: exact round trip, every kind of damage detected, atomic writes, and the
build cache of build_lod_file (hit, miss, stale, corrupt, unwritable)."""

from __future__ import annotations

import json
import os
import zipfile

import numpy as np
import pytest
import trimesh

import jaxstream.lod.assetio as assetio
import jaxstream.lod.build as build_module
from handmade_asset import make_asset
from jaxstream.lod.asset import ARRAY_FIELDS
from jaxstream.lod.assetio import (
    FORMAT_NAME,
    FORMAT_VERSION,
    AssetCacheWarning,
    AssetFileError,
    AssetFileMissingError,
    build_lod_file,
    cache_paths,
    load_asset,
    save_asset,
)
from jaxstream.lod.config import LodConfig
from jaxstream.lod.meshio import MeshFileError, load_mesh
from jaxstream.lod.procedural import demo_mesh, torus

HASH = "ab" * 32


@pytest.fixture
def asset():
    info = {
        "repairs": {"vertices_welded": np.int64(3), "degenerate_triangles_removed": 1},
        "notes": ["a note"],
        "build_seconds": np.float32(0.25),
        "cache": "hit",  # describes one load, not the asset: never saved
    }
    return make_asset([[[10, 8], [12], [20]], [[9, 7]], [[6]]], stuck=[1], mesh_hash=HASH, build_info=info)


@pytest.fixture
def saved(tmp_path, asset):
    return save_asset(asset, tmp_path / "a.lod.npz")


def assert_same_arrays(a, b):
    for name in ARRAY_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name


def reason_of(path, **expect):
    with pytest.raises(AssetFileError) as info:
        load_asset(path, **expect)
    assert str(path) in str(info.value)
    return info.value.reason


def rewrite(path, arrays, meta):
    """An npz written by hand, bypassing save_asset's checks."""
    payload = dict(arrays)
    payload["__meta__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with open(path, "wb") as file:
        np.savez(file, **payload)


def contents(path):
    with np.load(path, allow_pickle=False) as npz:
        meta = json.loads(npz["__meta__"].tobytes())
        return {name: npz[name] for name in npz.files if name != "__meta__"}, meta


# ---------------------------------------------------------------- round trip


def test_round_trip_is_exact(saved, asset):
    loaded = load_asset(saved, expect_mesh_hash=HASH, expect_config=asset.config)
    assert_same_arrays(asset, loaded)
    assert loaded.config == asset.config and loaded.mesh_hash == HASH
    assert loaded.build_info == {
        "repairs": {"vertices_welded": 3, "degenerate_triangles_removed": 1},
        "notes": ["a note"],
        "build_seconds": 0.25,
    }
    assert loaded.report().to_dict() == asset.report().to_dict()


def test_file_layout(saved, asset):
    arrays, meta = contents(saved)  # a plain npz, readable without pickle
    assert set(arrays) == set(ARRAY_FIELDS)
    assert meta["format"] == FORMAT_NAME and meta["format_version"] == FORMAT_VERSION
    assert meta["mesh_hash"] == HASH
    assert meta["config"] == asset.config.to_dict() and meta["config_digest"] == asset.config.digest()
    assert meta["checksum"].startswith("sha256:") and len(meta["checksum"]) == 7 + 64
    assert meta["arrays"]["vertices"] == {"dtype": "<f4", "shape": list(asset.vertices.shape)}


def test_saved_file_respects_umask(saved):
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(saved).st_mode & 0o777 == 0o666 & ~umask


def test_expected_config_may_be_a_digest_and_ignores_processes(saved, asset):
    load_asset(saved, expect_config=asset.config.digest())
    load_asset(saved, expect_config=LodConfig(processes=4))


# ---------------------------------------------------------------- damage


def test_missing_file(tmp_path):
    path = tmp_path / "none.lod.npz"
    with pytest.raises(AssetFileMissingError, match="none.lod.npz") as info:
        load_asset(path)
    assert isinstance(info.value, FileNotFoundError) and isinstance(info.value, AssetFileError)
    assert info.value.reason == "missing"
    assert reason_of(tmp_path) == "missing"  # a directory


def test_corrupted_byte_in_the_middle_of_an_array(saved):
    data = bytearray(saved.read_bytes())
    with zipfile.ZipFile(saved) as archive:
        member = max(archive.infolist(), key=lambda m: m.file_size)  # the vertex array
    start = member.header_offset + 30 + len(member.filename.encode()) + len(member.extra)
    position = start + member.compress_size // 2
    data[position] ^= 0x40
    saved.write_bytes(bytes(data))
    assert reason_of(saved) == "corrupt"


def test_any_flipped_byte_is_detected_or_harmless(saved, asset):
    """Bytes of zip bookkeeping (timestamps, attributes) may not matter; but a flipped byte
    never yields different data."""
    original = saved.read_bytes()
    positions = np.unique(np.linspace(0, len(original) - 1, 300).astype(int))
    detected = 0
    for position in positions:
        data = bytearray(original)
        data[position] ^= 0xFF
        saved.write_bytes(bytes(data))
        try:
            loaded = load_asset(saved)
        except AssetFileError:
            detected += 1
            continue
        assert_same_arrays(asset, loaded)
        assert loaded.mesh_hash == asset.mesh_hash and loaded.config == asset.config
    assert detected > 0.8 * len(positions)


def test_checksum_catches_damage_the_zip_cannot(saved):
    """Arrays changed and the zip rewritten with valid CRCs: only the sha256 notices."""
    arrays, meta = contents(saved)
    arrays["vertices"] = arrays["vertices"].copy()
    arrays["vertices"][0, 0] += 1.0
    rewrite(saved, arrays, meta)
    with pytest.raises(AssetFileError, match="checksum") as info:
        load_asset(saved)
    assert info.value.reason == "corrupt"


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.5, 0.9, 0.999])
def test_truncated_file(saved, fraction):
    data = saved.read_bytes()
    saved.write_bytes(data[: int(len(data) * fraction)])
    assert reason_of(saved) == "truncated"


def test_not_an_asset_file(tmp_path):
    garbage = tmp_path / "garbage.lod.npz"
    garbage.write_bytes(b"this is not an asset\n" * 10)
    assert reason_of(garbage) == "corrupt"
    plain = tmp_path / "plain.npz"
    np.savez(plain, vertices=np.zeros((3, 3), np.float32))  # an npz, but not ours
    with pytest.raises(AssetFileError, match="not a jaxstream-lod file") as info:
        load_asset(plain)
    assert info.value.reason == "corrupt"


def test_other_format_name(saved):
    arrays, meta = contents(saved)
    rewrite(saved, arrays, dict(meta, format="something-else"))
    assert reason_of(saved) == "corrupt"


def test_wrong_version(tmp_path, asset, monkeypatch):
    monkeypatch.setattr(assetio, "FORMAT_VERSION", FORMAT_VERSION + 1)
    path = save_asset(asset, tmp_path / "new.lod.npz")
    monkeypatch.undo()
    with pytest.raises(AssetFileError, match=f"version {FORMAT_VERSION + 1}.*reads version {FORMAT_VERSION}") as info:
        load_asset(path)
    assert info.value.reason == "version"


def test_stale_mesh_hash(saved):
    with pytest.raises(AssetFileError, match="another mesh") as info:
        load_asset(saved, expect_mesh_hash="cd" * 32)
    assert info.value.reason == "stale"


def test_stale_config_names_the_change(saved):
    with pytest.raises(AssetFileError, match="cluster_triangles 128 -> 64") as info:
        load_asset(saved, expect_config=LodConfig(cluster_triangles=64))
    assert info.value.reason == "stale"
    assert reason_of(saved, expect_config=LodConfig(decimation=0.6).digest()) == "stale"


def test_config_from_another_jaxstream_is_stale(saved):
    arrays, meta = contents(saved)
    rewrite(saved, arrays, dict(meta, config=dict(meta["config"], new_knob=3)))
    assert reason_of(saved) == "stale"
    rewrite(saved, arrays, dict(meta, config_digest="0" * 64))
    assert reason_of(saved) == "stale"


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda a: a.pop("group_error"), "'group_error' is missing"),
        (lambda a: a.update(group_error=a["group_error"].astype(np.float64)), "dtype float64"),
        (lambda a: a.update(cluster_sphere=a["cluster_sphere"][:, :3].copy()), "shape"),
        (lambda a: a.update(group_stuck=a["group_stuck"][:-1].copy()), "rows"),
        (lambda a: a.update(triangles=a["triangles"] + 10_000), "triangles holds values"),
        (lambda a: a.update(cluster_triangle_count=a["cluster_triangle_count"] * 100), "cluster_triangle_offset"),
        (lambda a: a.update(cluster_group=a["cluster_group"] * 0 - 1), "cluster_group"),
    ],
)
def test_bad_fields_are_refused(saved, damage, message):
    arrays, meta = contents(saved)
    damage(arrays)
    if set(arrays) == set(ARRAY_FIELDS):
        meta["checksum"] = assetio._checksum(arrays)  # so the structure check is what catches it
    rewrite(saved, arrays, meta)
    with pytest.raises(AssetFileError, match=message) as info:
        load_asset(saved)
    assert info.value.reason == "corrupt"


def test_pickled_member_is_refused(saved):
    arrays, meta = contents(saved)
    arrays["vertices"] = np.array([object()] * 3)  # np.savez pickles object arrays
    rewrite(saved, arrays, meta)
    with pytest.raises(AssetFileError, match="vertices") as info:
        load_asset(saved)
    assert info.value.reason == "corrupt"


# ---------------------------------------------------------------- atomic writes


def folder_state(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir()}


def test_failed_replace_keeps_the_old_file(saved, asset, monkeypatch):
    before = folder_state(saved.parent)

    def boom(*args):
        raise OSError("disk on fire")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk on fire"):
        save_asset(asset.replace(mesh_hash="cd" * 32), saved)
    assert folder_state(saved.parent) == before  # old file intact, no temporary left


@pytest.mark.parametrize("error", [RuntimeError("savez failed"), KeyboardInterrupt()])
def test_failed_write_keeps_the_old_file(saved, asset, monkeypatch, error):
    before = folder_state(saved.parent)

    def half_written(file, **arrays):
        file.write(b"PK\x03\x04 half of an archive")
        raise error

    monkeypatch.setattr(assetio.np, "savez", half_written)
    with pytest.raises(type(error)):
        save_asset(asset, saved)
    assert folder_state(saved.parent) == before


def test_failed_fsync_keeps_the_old_file(saved, asset, monkeypatch):
    before = folder_state(saved.parent)
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(OSError("no space left")))
    with pytest.raises(OSError, match="no space"):
        save_asset(asset, saved)
    assert folder_state(saved.parent) == before


def test_save_into_missing_folder(tmp_path, asset):
    with pytest.raises(FileNotFoundError):
        save_asset(asset, tmp_path / "nope" / "a.lod.npz")
    assert not (tmp_path / "nope").exists()


def test_save_refuses_bad_assets_and_keeps_the_old_file(saved, asset):
    before = folder_state(saved.parent)
    bad = asset.replace()
    bad.triangles = bad.triangles + 10_000
    with pytest.raises(ValueError, match="triangles holds values"):
        save_asset(bad, saved)
    with pytest.raises(ValueError, match="JSON"):
        save_asset(asset.replace(build_info={"thing": object()}), saved)
    assert folder_state(saved.parent) == before


# ---------------------------------------------------------------- build cache


@pytest.fixture
def builds(monkeypatch, tmp_path):
    """Counts calls of the real builder; keeps the default cache folder inside tmp_path."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    calls = []
    real = build_module.build_lod

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(build_module, "build_lod", counting)
    return calls


@pytest.fixture
def mesh_file(tmp_path):
    folder = tmp_path / "meshes"
    folder.mkdir()
    path = folder / "demo.ply"
    path.write_bytes(trimesh.Trimesh(*demo_mesh(3000), process=False).export(file_type="ply"))
    return path


def test_cache_miss_then_hit(mesh_file, builds):
    first = build_lod_file(mesh_file)
    cache = mesh_file.with_name("demo.ply.lod.npz")
    assert first.build_info["cache"] == "miss" and first.build_info["cache_path"] == str(cache)
    assert cache.exists() and len(builds) == 1
    assert first.build_info["source"]["file"] == str(mesh_file) and first.build_info["source"]["format"] == "ply"
    second = build_lod_file(mesh_file)
    assert second.build_info["cache"] == "hit" and len(builds) == 1
    assert_same_arrays(first, second)
    assert second.mesh_hash == first.mesh_hash and second.config == LodConfig()
    # The cached asset is what the builder makes of the loaded mesh.
    direct = build_module.build_lod(*load_mesh(mesh_file))
    assert_same_arrays(direct, second)
    assert sorted(p.name for p in mesh_file.parent.iterdir()) == ["demo.ply", "demo.ply.lod.npz"]


def test_cache_is_keyed_by_the_config_side_by_side(mesh_file, builds):
    first = build_lod_file(mesh_file)
    default_cache = mesh_file.with_name("demo.ply.lod.npz")
    before = default_cache.read_bytes()
    small = LodConfig(cluster_triangles=64)
    other = build_lod_file(mesh_file, config=small)
    (small_cache,) = cache_paths(mesh_file, config=small)[:1]
    assert small_cache.name == f"demo.ply.cfg-{small.digest()[:10]}.lod.npz"
    assert other.build_info["cache"] == "miss" and other.build_info["cache_path"] == str(small_cache)
    assert len(builds) == 2 and other.config == small
    assert default_cache.read_bytes() == before, "the first config's cache is never overwritten"
    assert build_lod_file(mesh_file, config=small).build_info["cache"] == "hit"
    assert build_lod_file(mesh_file, config=LodConfig(cluster_triangles=64, processes=2)).build_info["cache"] == "hit"
    assert build_lod_file(mesh_file).build_info["cache"] == "hit"
    assert len(builds) == 2
    assert first.config == LodConfig()


def test_cache_stale_config_is_rebuilt_and_replaced(mesh_file, builds):
    # A file at a config's name that holds another config's build (copied there by hand).
    build_lod_file(mesh_file)
    small = LodConfig(cluster_triangles=64)
    small_cache = cache_paths(mesh_file, config=small)[0]
    small_cache.write_bytes(mesh_file.with_name("demo.ply.lod.npz").read_bytes())
    other = build_lod_file(mesh_file, config=small)
    assert other.build_info["cache"] == "stale" and "cluster_triangles" in other.build_info["cache_problem"]
    assert len(builds) == 2 and other.config == small
    assert build_lod_file(mesh_file, config=small).build_info["cache"] == "hit"


def test_cache_stale_mesh_is_rebuilt(mesh_file, builds):
    build_lod_file(mesh_file)
    mesh_file.write_bytes(trimesh.Trimesh(*torus(30, 12, detail=1.0), process=False).export(file_type="ply"))
    asset = build_lod_file(mesh_file)
    assert asset.build_info["cache"] == "stale" and "another mesh" in asset.build_info["cache_problem"]
    assert asset.num_triangles == 720 and len(builds) == 2


@pytest.mark.parametrize("damage, reason", [("flip", "corrupt"), ("cut", "truncated"), ("garbage", "corrupt")])
def test_bad_cache_is_rebuilt_never_used(mesh_file, builds, damage, reason):
    good = build_lod_file(mesh_file)
    cache = mesh_file.with_name("demo.ply.lod.npz")
    data = bytearray(cache.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0x01
    elif damage == "cut":
        data = data[: len(data) // 3]
    else:
        data = bytearray(b"nonsense" * 100)
    cache.write_bytes(bytes(data))
    rebuilt = build_lod_file(mesh_file)
    assert rebuilt.build_info["cache"] == reason and len(builds) == 2
    assert_same_arrays(good, rebuilt)
    load_asset(cache)  # replaced by a good file
    assert build_lod_file(mesh_file).build_info["cache"] == "hit"


def test_old_version_cache_is_rebuilt(mesh_file, builds, monkeypatch):
    monkeypatch.setattr(assetio, "FORMAT_VERSION", FORMAT_VERSION - 1)
    build_lod_file(mesh_file)
    monkeypatch.setattr(assetio, "FORMAT_VERSION", FORMAT_VERSION)
    assert build_lod_file(mesh_file).build_info["cache"] == "version" and len(builds) == 2


def test_rebuild_flag(mesh_file, builds):
    build_lod_file(mesh_file)
    assert build_lod_file(mesh_file, rebuild=True).build_info["cache"] == "rebuild" and len(builds) == 2


def test_cache_dir(mesh_file, builds, tmp_path):
    folder = tmp_path / "cache"
    first = build_lod_file(mesh_file, cache_dir=folder)
    (cache,) = folder.iterdir()
    assert cache.name.startswith("demo.ply.") and cache.name.endswith(".lod.npz")
    assert first.build_info["cache_path"] == str(cache) and cache_paths(mesh_file, folder) == [cache]
    assert not mesh_file.with_name("demo.ply.lod.npz").exists()
    assert build_lod_file(mesh_file, cache_dir=folder).build_info["cache"] == "hit" and len(builds) == 1


def test_unwritable_mesh_folder_uses_the_default_cache(mesh_file, builds, tmp_path, monkeypatch):
    real_access = os.access

    def access(path, mode, **kwargs):
        if mode == os.W_OK and os.path.samefile(path, mesh_file.parent):
            return False
        return real_access(path, mode, **kwargs)

    monkeypatch.setattr(os, "access", access)
    asset = build_lod_file(mesh_file)
    default = cache_paths(mesh_file)[1]
    assert default.parent == tmp_path / "xdg" / "jaxstream"
    assert asset.build_info["cache"] == "miss" and asset.build_info["cache_path"] == str(default)
    assert default.exists() and not mesh_file.with_name("demo.ply.lod.npz").exists()
    assert build_lod_file(mesh_file).build_info["cache"] == "hit" and len(builds) == 1


def test_unsavable_cache_warns_and_still_returns(mesh_file, builds, monkeypatch):
    def refuse(asset, path):
        raise PermissionError(f"{path}: read-only file system")

    monkeypatch.setattr(assetio, "save_asset", refuse)
    with pytest.warns(AssetCacheWarning, match="could not save"):
        asset = build_lod_file(mesh_file)
    assert asset.num_triangles > 2800 and asset.build_info["cache_path"] is None
    assert asset.build_info["cache"] == "miss"


def test_bad_mesh_file_writes_no_cache(tmp_path, builds):
    path = tmp_path / "broken.obj"
    path.write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(MeshFileError, match="broken.obj"):
        build_lod_file(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.obj"] and not builds


def test_is_asset_file_knows_our_files_whole_or_damaged_and_nothing_else(saved, tmp_path):
    assert assetio.is_asset_file(saved)
    data = bytearray(saved.read_bytes())
    data[len(data) // 2] ^= 0x01  # damaged inside an array: still ours (a rebuild may replace it)
    flipped = tmp_path / "flipped.lod.npz"
    flipped.write_bytes(bytes(data))
    assert assetio.is_asset_file(flipped)
    text = tmp_path / "notes.lod.npz"
    text.write_text("my notes")
    other = tmp_path / "other.npz"
    np.savez(other, x=np.arange(3))
    assert not any(assetio.is_asset_file(p) for p in (text, other, tmp_path / "missing.lod.npz", tmp_path))
