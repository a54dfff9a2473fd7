"""Validate, weld and clean an input mesh before the LoD build (docs/design.md)."""

from __future__ import annotations

import hashlib

import numpy as np

__all__ = [
    "MeshError",
    "prepare_mesh",
    "prepare_mesh_with_edges",
    "mesh_digest",
    "weld_positions",
    "edge_counts",
    "edge_table",
    "runs",
    "unique_ints",
    "stable_argsort",
    "first_of_rows",
    "sort_rows3",
]


def unique_ints(x: np.ndarray) -> np.ndarray:
    """Sorted unique values of an integer array.

    NOTE: plain `np.unique` of integers takes a hash-based path in NumPy 2.3+ that measured
    about 60x slower than sorting here (0.38 s vs 6 ms for 600k int64)."""
    x = np.asarray(x).reshape(-1)
    if x.size > 64 and x.dtype.kind in "iu":
        lo, hi = int(x.min()), int(x.max())
        if hi - lo < 32 * x.size + 4096:
            # NOTE: values in a narrow range (vertex ids of a group): a mask over the range is
            # an O(n) unique, far faster than sorting (the same sorted values).
            seen = np.zeros(hi - lo + 1, dtype=bool)
            seen[x - lo] = True
            return (np.flatnonzero(seen) + lo).astype(x.dtype, copy=False)
    small = x.dtype == np.int64 and x.size > 64 and int(x.min()) >= 0 and int(x.max()) < 1 << 31
    # NOTE: int64 keys that fit in int32 sort about 1.7x faster as int32 (same values).
    s = np.sort(x.astype(np.int32) if small else x)
    if s.size >= 2:
        s = s[np.concatenate([[True], s[1:] != s[:-1]])]
    return s.astype(np.int64) if small else s


def stable_argsort(keys: np.ndarray) -> np.ndarray:
    """`np.argsort(keys, kind="stable")` of a 1-D integer array, the same permutation.

    NOTE: NumPy's stable sort is a radix sort only for 16-bit types; keys that fit in
    [0, 65536) (cluster or group ids) are sorted as uint16, several times faster than int64."""
    keys = np.asarray(keys)
    if keys.size and keys.dtype.kind in "iu" and int(keys.min()) >= 0 and int(keys.max()) < 1 << 16:
        return np.argsort(keys.astype(np.uint16), kind="stable")
    return np.argsort(keys, kind="stable")


def sort_rows3(rows: np.ndarray) -> np.ndarray:
    """`np.sort(rows, axis=1)` of an (n, 3) int array, by min / max (much faster for 3 columns)."""
    a, b, c = rows[:, 0], rows[:, 1], rows[:, 2]
    lo = np.minimum(np.minimum(a, b), c)
    hi = np.maximum(np.maximum(a, b), c)
    return np.stack([lo, a + b + c - lo - hi, hi], axis=1)


def first_of_rows(rows: np.ndarray) -> np.ndarray:
    """Indices of the first occurrence of every distinct row of a non-negative (n, k) int array,
    in the order `np.unique(rows, axis=0, return_index=True)` gives them (rows sorted)."""
    n = int(rows.max()) + 1 if rows.size else 1
    k = rows.shape[1]
    if n ** k >= 1 << 62:  # the packed key would overflow
        return np.unique(rows, axis=0, return_index=True)[1]
    key = np.zeros(rows.shape[0], dtype=np.int64)
    for j in range(k):
        key = key * n + rows[:, j]
    # NOTE: packed int64 keys sort far faster than np.unique(axis=0)'s row views.
    order = np.argsort(key, kind="stable")
    ks = key[order]
    return order[np.concatenate([[True], ks[1:] != ks[:-1]])] if ks.size else order


class MeshError(ValueError):
    """The input mesh cannot be built; the message names the problem."""


def mesh_digest(vertices, faces) -> str:
    """sha256 of the input mesh as given (float32 positions, int64 indices, shapes)."""
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32))
    f = np.ascontiguousarray(np.asarray(faces).astype(np.int64, copy=False))
    h = hashlib.sha256()
    h.update(repr((v.shape, f.shape)).encode())
    h.update(v.tobytes())
    h.update(f.tobytes())
    return h.hexdigest()


def _check_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    try:
        v = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MeshError(f"vertices are not numeric: {exc}") from None
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"vertices must have shape (V, 3), got {v.shape}")
    f = np.asarray(faces)
    if f.ndim != 2:
        raise MeshError(f"faces must have shape (F, 3), got {f.shape}")
    if f.shape[0] == 0:
        raise MeshError("the mesh has no triangles (faces is empty)")
    if f.shape[1] != 3:
        raise MeshError(
            f"faces must be triangles, shape (F, 3); got polygons with {f.shape[1]} corners: "
            "triangulate them first (load_mesh does this for files)"
        )
    if not np.issubdtype(f.dtype, np.integer):
        if np.issubdtype(f.dtype, np.floating) and np.all(np.isfinite(f)) and np.all(f == np.round(f)):
            f = f.astype(np.int64)
        else:
            raise MeshError(f"face indices must be integers, got dtype {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if v.shape[0] == 0:
        raise MeshError("the mesh has faces but no vertices")
    bad_v = ~np.isfinite(v).all(axis=1)
    if bad_v.any():
        i = int(np.flatnonzero(bad_v)[0])
        raise MeshError(f"{int(bad_v.sum())} vertices have non-finite coordinates (first: vertex {i} = {v[i].tolist()})")
    bad_f = ((f < 0) | (f >= v.shape[0])).any(axis=1)
    if bad_f.any():
        i = int(np.flatnonzero(bad_f)[0])
        raise MeshError(
            f"{int(bad_f.sum())} faces index vertices out of range [0, {v.shape[0]}) (first: face {i} = {f[i].tolist()})"
        )
    f32 = v.astype(np.float32)
    if not np.isfinite(f32).all():
        raise MeshError("vertex coordinates overflow float32 (magnitude above 3.4e38)")
    return v, f


def weld_positions(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge bit-identical float32 positions (-0 and +0 are the same). Returns (unique, inverse)."""
    p = np.ascontiguousarray(positions, dtype=np.float32) + np.float32(0.0)  # NOTE: turns -0.0 into +0.0
    keys = p.view(np.dtype((np.void, 12))).reshape(-1)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    # Keep the first occurrence's order so welded vertices follow the input order.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return p[first[order]], rank[inverse.reshape(-1)]


def edge_counts(faces: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges of `faces` as unique int64 keys (a * V + b, a < b) and their use counts."""
    f = np.asarray(faces, dtype=np.int64)
    a = f[:, [0, 1, 2]].reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    keys = np.minimum(a, b) * num_vertices + np.maximum(a, b)
    if keys.size == 0:
        return keys, keys
    # NOTE: keys below 2**31 sort about 1.7x faster as int32 (same order, same values).
    keys = np.sort(keys.astype(np.int32)) if num_vertices < 46340 else np.sort(keys)
    start = np.flatnonzero(np.concatenate([[True], keys[1:] != keys[:-1]]))
    return keys[start].astype(np.int64), np.diff(np.concatenate([start, [keys.size]]))


def edge_table(faces: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(order, sorted keys) of the 3F corner edges of `faces` (edge i of face i // 3, key
    a * V + b with a < b): `order` sorts them, `sorted keys` are the keys in that order. The
    order among uses of one edge is unspecified (what uses it is the same whatever it is)."""
    f = np.asarray(faces, dtype=np.int64)
    a = f[:, [0, 1, 2]].reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(a, b) * num_vertices + np.maximum(a, b)
    order = np.argsort(key.astype(np.int32) if num_vertices < 46340 else key)
    return order, key[order]


def runs(sorted_keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distinct keys, counts) of a sorted key array (what `edge_counts` returns)."""
    if sorted_keys.size == 0:
        return sorted_keys, sorted_keys
    start = np.flatnonzero(np.concatenate([[True], sorted_keys[1:] != sorted_keys[:-1]]))
    return sorted_keys[start], np.diff(np.concatenate([start, [sorted_keys.size]]))


def prepare_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray, dict]:
    """Validate the input, weld vertices by float32 position, drop degenerate and duplicate faces.

    Returns (positions float64 (V, 3) holding float32 values, faces int64 (F, 3), repairs),
    where `repairs` counts what was changed. Raises `MeshError` for input that cannot be built.
    """
    return prepare_mesh_with_edges(vertices, faces)[:3]


def prepare_mesh_with_edges(vertices, faces) -> tuple[np.ndarray, np.ndarray, dict, tuple[np.ndarray, np.ndarray]]:
    """`prepare_mesh`, and the `edge_table` of its faces (the builder reuses it)."""
    v, f = _check_arrays(vertices, faces)
    repairs: dict[str, int] = {"input_vertices": int(v.shape[0]), "input_triangles": int(f.shape[0])}
    used = np.zeros(v.shape[0], dtype=bool)
    used[f.reshape(-1)] = True
    repairs["unused_vertices_dropped"] = int((~used).sum())

    welded, remap = weld_positions(v)
    f = remap[f]
    repairs["vertices_welded"] = int(v.shape[0] - welded.shape[0])

    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    repairs["degenerate_triangles_removed"] = int(degenerate.sum())
    f = f[~degenerate]
    if f.shape[0] == 0:
        raise MeshError("every triangle is degenerate after welding vertices by position: nothing to build")

    # Duplicate faces (same three vertices, either winding): keep the first.
    s = sort_rows3(f)
    first = first_of_rows(s)
    keep = np.zeros(f.shape[0], dtype=bool)
    keep[first] = True
    repairs["duplicate_triangles_removed"] = int((~keep).sum())
    f = f[keep]

    # Drop vertices no face uses (after welding), keeping order.
    used = np.zeros(welded.shape[0], dtype=bool)
    used[f.reshape(-1)] = True
    new_index = np.cumsum(used) - 1
    positions = welded[used].astype(np.float64)
    f = new_index[f]

    p = positions[f]
    # Zero area: the cross product is exactly zero. (Its norm cannot underflow to zero here:
    # coordinates are float32 values, so nonzero components are far above 1e-154.)
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    repairs["zero_area_triangles_kept"] = int((cross == 0).all(axis=1).sum())
    table = edge_table(f, positions.shape[0])
    _, counts = runs(table[1])
    repairs["open_edges"] = int((counts == 1).sum())
    repairs["non_manifold_edges"] = int((counts > 2).sum())
    repairs["vertices"] = int(positions.shape[0])
    repairs["triangles"] = int(f.shape[0])
    return positions, f, repairs, table
