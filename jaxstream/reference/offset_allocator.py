"""The sample's geometry storage and cluster ids, for the oracle, in plain Python.

Three small allocators, each written as the sample's own data structure works (read from
nvpro_core2: `nvvk::BufferSubAllocator`, the OffsetAllocator it wraps, `nvutils::IDPool`),
with linked lists, bit masks and sorted lists, so that the JAX host plan
(`jaxstream/host/storage.py`, vectorised over region tables with insertion stamps) is
checked against a different formulation of the same rules.

Sizes are counts of 16-byte units (group sizes are 16-byte aligned, so a group's units are
exact and the sample's 16-byte alignment adds nothing).

- `bin_round_down`, `bin_round_up`, `bin_size`: the allocator's size classes, a tiny float
  with 3 mantissa bits (sizes below 8 exact). A free region lives in the bin of its size
  rounded down; a request searches from the bin of its size rounded up.
- `OffsetAllocator`: one block. Every region (free or used) is a node with its address
  neighbours; every bin holds its free nodes as a LIFO doubly linked list; a 32-bit mask
  says which of the 32 top bins hold anything and an 8-bit mask per top bin which of its
  leaf bins do. `allocate` takes the head (the most recently inserted region) of the lowest
  non-empty bin at or above the request's rounded-up bin, keeps exactly the requested size
  and inserts the remainder as a new free node after it; `free` merges with free address
  neighbours and inserts the merged region at the head of its bin.
- `BlockStorage`: the sub-allocator over blocks of `block_units`. A counter of requested
  units is raised by every request that passes the sum check (requested + size <= limit) and
  is not lowered when the blocks then refuse it (the sample's counter does the same: each
  such failure inflates it until the end). Blocks are tried in the order of their list,
  whose head is the most recently created; when none fits and fewer than the most blocks are
  live, a block is created (in the most recently freed slot, else a new one) at the head.
  A block emptied by a free is destroyed while another block is live.
- `IdRanges`: a sorted list of free id ranges; `create_range(n)` takes the first n ids of
  the lowest range that has n (first fit by address), `destroy_range` gives them back and
  merges with the neighbours.
"""

from __future__ import annotations

__all__ = [
    "MANTISSA_BITS",
    "MAX_BLOCKS",
    "SAMPLE_BLOCK_UNITS",
    "bin_round_down",
    "bin_round_up",
    "bin_size",
    "OffsetAllocator",
    "BlockStorage",
    "IdRanges",
]

MANTISSA_BITS = 3
_LEAVES = 1 << MANTISSA_BITS  # leaf bins per top bin
NUM_BINS = 32 * _LEAVES
SAMPLE_BLOCK_UNITS = (128 << 20) // 16  # the sample's block: 128 MiB
MAX_BLOCKS = 256  # live blocks at most (32 GiB of 128 MiB blocks; the JAX block table)


def bin_round_down(size: int) -> int:
    """The bin whose size is the largest at or below `size`."""
    if size < _LEAVES:
        return size
    shift = size.bit_length() - 1 - MANTISSA_BITS
    return ((shift + 1) << MANTISSA_BITS) | ((size >> shift) & (_LEAVES - 1))


def bin_round_up(size: int) -> int:
    """The bin whose size is the smallest at or above `size` (a carry may raise the exponent)."""
    if size < _LEAVES:
        return size
    shift = size.bit_length() - 1 - MANTISSA_BITS
    exact = size & ((1 << shift) - 1) == 0
    return (((shift + 1) << MANTISSA_BITS) + ((size >> shift) & (_LEAVES - 1))) + (0 if exact else 1)


def bin_size(index: int) -> int:
    """The size a bin stands for."""
    exponent, mantissa = index >> MANTISSA_BITS, index & (_LEAVES - 1)
    return mantissa if exponent == 0 else (mantissa | _LEAVES) << (exponent - 1)


class _Node:
    __slots__ = ("offset", "size", "used", "bin_prev", "bin_next", "left", "right")

    def __init__(self, offset, size):
        self.offset, self.size, self.used = offset, size, False
        self.bin_prev = self.bin_next = None  # free list of its bin
        self.left = self.right = None  # address neighbours


class OffsetAllocator:
    """One block of `size` units (see the module doc). `allocate` returns a node (its
    `offset`) or None; `free` takes that node back."""

    def __init__(self, size: int):
        self.size = size
        self.nodes_in_use = 0  # allocations and free regions (the sample's pool has 128 Ki per block)
        self.free_units = 0
        self.heads = [None] * NUM_BINS
        self.top_mask = 0
        self.leaf_masks = [0] * 32
        self._insert(0, size)

    # ---------------------------------------------------------------- bins
    def _insert(self, offset: int, size: int) -> _Node:
        b = bin_round_down(size)
        node = _Node(offset, size)
        self.nodes_in_use += 1
        head = self.heads[b]
        if head is None:
            self.top_mask |= 1 << (b >> MANTISSA_BITS)
            self.leaf_masks[b >> MANTISSA_BITS] |= 1 << (b & (_LEAVES - 1))
        else:
            head.bin_prev = node
        node.bin_next = head
        self.heads[b] = node
        self.free_units += size
        return node

    def _unlink(self, node: _Node) -> None:
        """Take a free node out of its bin's list."""
        b = bin_round_down(node.size)
        if node.bin_prev is not None:
            node.bin_prev.bin_next = node.bin_next
        else:
            self.heads[b] = node.bin_next
        if node.bin_next is not None:
            node.bin_next.bin_prev = node.bin_prev
        node.bin_prev = node.bin_next = None
        if self.heads[b] is None:
            top = b >> MANTISSA_BITS
            self.leaf_masks[top] &= ~(1 << (b & (_LEAVES - 1)))
            if self.leaf_masks[top] == 0:
                self.top_mask &= ~(1 << top)
        self.free_units -= node.size

    def _lowest_bin_from(self, first: int) -> int | None:
        top, leaf = first >> MANTISSA_BITS, first & (_LEAVES - 1)
        if top < 32 and self.top_mask >> top & 1:
            leaves = self.leaf_masks[top] >> leaf << leaf
            if leaves:
                return (top << MANTISSA_BITS) | ((leaves & -leaves).bit_length() - 1)
        higher = self.top_mask >> (top + 1) << (top + 1) if top + 1 < 32 else 0
        if not higher:
            return None
        top = (higher & -higher).bit_length() - 1
        leaves = self.leaf_masks[top]
        return (top << MANTISSA_BITS) | ((leaves & -leaves).bit_length() - 1)

    # ---------------------------------------------------------------- the two calls
    def allocate(self, size: int) -> _Node | None:
        b = self._lowest_bin_from(bin_round_up(size))
        if b is None:
            return None
        node = self.heads[b]
        self._unlink(node)  # the node stays in use: it becomes the allocation
        whole = node.size
        node.size, node.used = size, True
        if whole > size:
            rest = self._insert(node.offset + size, whole - size)
            rest.left, rest.right = node, node.right
            if node.right is not None:
                node.right.left = rest
            node.right = rest
        return node

    def free(self, node: _Node) -> None:
        assert node.used, "offset allocator: double free"
        offset, size = node.offset, node.size
        left, right = node.left, node.right
        if left is not None and not left.used:
            self._unlink(left)
            self.nodes_in_use -= 1
            offset, size = left.offset, size + left.size
            left = left.left
        if right is not None and not right.used:
            self._unlink(right)
            self.nodes_in_use -= 1
            size += right.size
            right = right.right
        node.used = False
        self.nodes_in_use -= 1
        merged = self._insert(offset, size)
        merged.left, merged.right = left, right
        if left is not None:
            left.right = merged
        if right is not None:
            right.left = merged

    # ---------------------------------------------------------------- views
    def free_regions(self) -> list[tuple[int, int]]:
        """(offset, size) of every free region, by address (walking the bins)."""
        out = []
        for head in self.heads:
            node = head
            while node is not None:
                out.append((node.offset, node.size))
                node = node.bin_next
        return sorted(out)

    def empty(self) -> bool:
        return self.free_units == self.size


class BlockStorage:
    """The geometry storage (see the module doc). Handles are (slot, node, size)."""

    def __init__(self, block_units: int):
        if block_units < 1:
            raise ValueError("BlockStorage: block_units must be at least 1")
        self.block_units = block_units
        self.requested = 0  # the sample's allocated size: raised by refused requests too
        self.slots: list[OffsetAllocator | None] = []
        self.free_slots: list[int] = []  # a stack: the most recently destroyed slot on top
        self.active: list[int] = []  # the block list, head (most recently created) first
        self._create()  # the sample keeps one block from the start

    def max_blocks(self, limit: int) -> int:
        return min(MAX_BLOCKS, -(-limit // self.block_units))

    def _create(self) -> int:
        if self.free_slots:
            slot = self.free_slots.pop()
            self.slots[slot] = OffsetAllocator(self.block_units)
        else:
            slot = len(self.slots)
            self.slots.append(OffsetAllocator(self.block_units))
        self.active.insert(0, slot)
        return slot

    def allocate(self, size: int, limit: int):
        """A handle, or None. `limit`: the budget of the sum check, in units."""
        if size + self.requested > limit:
            return None
        self.requested += size
        if size >= self.block_units:  # never a block's region (the sample: a dedicated buffer)
            return None
        for slot in self.active:
            node = self.slots[slot].allocate(size)
            if node is not None:
                return (slot, node, size)
        if len(self.active) >= self.max_blocks(limit):
            return None
        slot = self._create()
        return (slot, self.slots[slot].allocate(size), size)

    def free(self, handle) -> None:
        slot, node, size = handle
        block = self.slots[slot]
        block.free(node)
        self.requested -= size
        if block.empty() and len(self.active) > 1:
            self.active.remove(slot)
            self.slots[slot] = None
            self.free_slots.append(slot)

    @staticmethod
    def address(handle) -> tuple[int, int]:
        return handle[0], handle[1].offset


class IdRanges:
    """Free ids as sorted, disjoint, non-adjacent [first, end) ranges over [0, capacity)."""

    def __init__(self, capacity: int, taken: int = 0):
        self.capacity = capacity
        self.ranges: list[list[int]] = [[taken, capacity]] if taken < capacity else []

    def find(self, n: int, limit: int) -> int | None:
        """Index of the lowest range holding n ids below `limit`, or None."""
        for i, (first, end) in enumerate(self.ranges):
            if min(end, limit) - first >= n:
                return i
        return None

    def create_range(self, n: int, limit: int) -> int | None:
        i = self.find(n, limit)
        if i is None:
            return None
        first = self.ranges[i][0]
        self.ranges[i][0] += n
        if self.ranges[i][0] == self.ranges[i][1]:
            del self.ranges[i]
        return first

    def destroy_range(self, first: int, n: int) -> None:
        end = first + n
        i = 0
        while i < len(self.ranges) and self.ranges[i][1] <= first:
            i += 1  # ranges[i] is the first free range after the freed ids
        assert i == len(self.ranges) or self.ranges[i][0] >= end, "IdRanges: freeing free ids"
        joins_left = i > 0 and self.ranges[i - 1][1] == first
        joins_right = i < len(self.ranges) and self.ranges[i][0] == end
        if joins_left and joins_right:
            self.ranges[i - 1][1] = self.ranges[i][1]
            del self.ranges[i]
        elif joins_left:
            self.ranges[i - 1][1] = end
        elif joins_right:
            self.ranges[i][0] = first
        else:
            self.ranges.insert(i, [first, end])

    def free_count(self) -> int:
        return sum(e - f for f, e in self.ranges)
