"""The spatial hierarchy over groups (docs/design.md, last part).

For each LoD level a tree of up to `width` children per node is built over that level's
groups by k-d splits of their sphere centres; leaves are one node per group. The level roots
become children of one top root (with intermediate nodes when there are more than `width`
levels). Nodes are laid out breadth-first, so the children of a node are contiguous and have
larger ids than their parent. A node's metric is a sphere containing its children's spheres
and the largest of their errors, so a node passes the traversal test whenever any group
below it does.
"""

from __future__ import annotations

import numpy as np

from .bounds import merge_spheres

__all__ = ["build_hierarchy"]


def _split(items: np.ndarray, centres: np.ndarray, parts: int) -> list[np.ndarray]:
    """Split items into `parts` nearly equal, spatially coherent parts (binary k-d splits)."""
    if parts <= 1 or items.size <= 1:
        return [items]
    c = centres[items]
    axis = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
    order = items[np.argsort(c[:, axis], kind="stable")]
    left_parts = parts // 2
    cut = int(round(items.size * left_parts / parts))
    cut = min(max(cut, 1), items.size - 1)
    return _split(order[:cut], centres, left_parts) + _split(order[cut:], centres, parts - left_parts)


def _tree(items: np.ndarray, centres: np.ndarray, width: int):
    """Nested lists; an int is a leaf item."""
    if items.size <= width:
        return [int(i) for i in items]
    # Up to `width` parts of about n / width items; a part of one item is that leaf itself.
    parts = min(width, -(-items.size // width))
    return [int(p[0]) if p.size == 1 else _tree(p, centres, width) for p in _split(items, centres, parts)]


def build_hierarchy(
    group_sphere: np.ndarray, group_error: np.ndarray, group_level: np.ndarray, width: int
) -> dict[str, np.ndarray]:
    """Node arrays (see LodAsset): node_sphere, node_error, node_child_offset, node_child_count,
    node_group, node_lod_level."""
    num_levels = int(group_level.max()) + 1
    centres = group_sphere[:, :3].astype(np.float64)
    level_trees = []
    for level in range(num_levels):
        groups = np.flatnonzero(group_level == level)
        t = _tree(groups, centres, width)
        level_trees.append(("level", level, t))
    # Top: the level roots, chunked into intermediate nodes while there are too many.
    top = level_trees
    while len(top) > width:
        top = [top[i : i + width] for i in range(0, len(top), width)]

    # Breadth-first layout. A node is ("level", L, children) | list of children | int (group leaf).
    node_group, node_level, child_off, child_cnt = [], [], [], []
    queue = [(top, -1)]
    head = 0
    while head < len(queue):
        node, level = queue[head]
        head += 1
        if isinstance(node, tuple):
            _, level, node = node
        if isinstance(node, int):
            node_group.append(node)
            node_level.append(int(group_level[node]))
            child_off.append(0)
            child_cnt.append(0)
            continue
        node_group.append(-1)
        node_level.append(level)
        child_off.append(len(queue))
        child_cnt.append(len(node))
        for child in node:
            queue.append((child, level))
    node_group = np.asarray(node_group, dtype=np.int32)
    child_off = np.asarray(child_off, dtype=np.int32)
    child_cnt = np.asarray(child_cnt, dtype=np.int32)
    n = node_group.size

    # Metrics bottom-up, one breadth-first depth at a time.
    sphere = np.zeros((n, 4), dtype=np.float32)
    error = np.zeros(n, dtype=np.float32)
    leaf = node_group >= 0
    sphere[leaf] = group_sphere[node_group[leaf]]
    error[leaf] = group_error[node_group[leaf]]
    depth = np.zeros(n, dtype=np.int64)
    for i in range(n):
        if child_cnt[i]:
            depth[child_off[i] : child_off[i] + child_cnt[i]] = depth[i] + 1
    for d in range(int(depth.max()), -1, -1):
        inner = np.flatnonzero((depth == d) & ~leaf)
        if inner.size == 0:
            continue
        kids = np.concatenate([np.arange(child_off[i], child_off[i] + child_cnt[i]) for i in inner.tolist()])
        seg = np.repeat(np.arange(inner.size), child_cnt[inner])
        sphere[inner] = merge_spheres(sphere[kids], seg, inner.size)
        err = np.full(inner.size, -np.inf, dtype=np.float32)
        np.maximum.at(err, seg, error[kids])
        error[inner] = err
    return {
        "node_sphere": sphere,
        "node_error": error,
        "node_child_offset": child_off,
        "node_child_count": child_cnt,
        "node_group": node_group,
        "node_lod_level": np.asarray(node_level, dtype=np.int32),
    }
