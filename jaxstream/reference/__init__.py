"""NumPy implementations of the device passes: the oracle (sequential, readable) and the
vectorised versions a user would write by hand (for speed comparisons)."""

from .traversal import traverse_vectorized

__all__ = ["traverse_vectorized"]
