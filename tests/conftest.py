import os
import sys

import pytest

# Let tests import their shared helpers (tests/lodcheck.py) as plain modules.
sys.path.insert(0, os.path.dirname(__file__))

# The suite's time is mostly XLA compiles of small scenes, so LLVM's optimisation is off, set
# before JAX is imported and inherited by the subprocesses that tests start (the command line,
# notebooks, simulated devices): about a third less compile time, and the same results (XLA's CPU
# code keeps IEEE semantics at every level; every JAX == NumPy comparison in the suite runs under
# it, and the benchmarks in scripts/ run the default level). A value already in the environment
# wins.
#
# No persistent compilation cache: writing an executable to it (`executable.serialize()`) crashed
# a worker process of the suite twice in XLA:CPU (jax 0.10), and a fresh clone starts with it
# empty anyway.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
os.environ.setdefault("JAX_ENABLE_COMPILATION_CACHE", "false")


# Each compiled XLA:CPU executable holds about a dozen memory mappings until JAX drops it, and
# one worker process of the suite compiles thousands (every jit and every eager op of a new
# shape), so a worker can reach the kernel's limit on mappings (vm.max_map_count); after any
# test that leaves the process with many mappings, JAX's caches are cleared
# (`jaxstream.process.bound_mappings`), and later tests compile what they need again.
@pytest.fixture(autouse=True)
def _bounded_mappings():
    yield
    if "jax" in sys.modules:
        from jaxstream.process import bound_mappings

        bound_mappings()
