"""Housekeeping for long-lived processes that compile many programs.

Each compiled XLA:CPU executable holds about a dozen memory mappings for as long as JAX keeps
it, so a process that compiles thousands of programs (a notebook trying many scene shapes, a
soak of random scenes, a test worker) can reach the kernel's limit on mappings
(`vm.max_map_count`, 65,530 by default). Past it LLVM fails mid-compile ("LLVM compilation
error: Cannot allocate memory", or "Fatal Python error: Aborted"). `bound_mappings` drops
JAX's compiled programs when the process holds many mappings; what runs next compiles again
what it needs, and results do not change.
"""

from __future__ import annotations

import gc
import sys

__all__ = ["MAPPING_LIMIT", "mappings", "bound_mappings"]

MAPPING_LIMIT = 25_000  # well under the kernel's default 65,530, with room for one big compile


def mappings() -> int:
    """This process's memory mappings (lines of /proc/self/maps); 0 where there is no /proc."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return f.read().count(b"\n")
    except OSError:
        return 0


def bound_mappings(limit: int = MAPPING_LIMIT) -> bool:
    """If JAX is loaded and the process holds more than `limit` mappings, clear JAX's caches
    (`jax.clear_caches()`: its compiled programs and their mappings) and collect garbage.
    Returns whether it cleared them. Call it between units of work, never inside one."""
    if "jax" not in sys.modules or mappings() <= limit:
        return False
    sys.modules["jax"].clear_caches()
    gc.collect()
    return True
