import os
import sys

# Let tests import their shared helpers (tests/lodcheck.py) as plain modules.
sys.path.insert(0, os.path.dirname(__file__))

# The suite's time is mostly XLA compiles of small scenes, so two compile settings, made before
# JAX is imported and inherited by the subprocesses that tests start (the command line,
# notebooks, simulated devices):
# - LLVM's optimisation off: about a third less compile time, and the same results (XLA's CPU
#   code keeps IEEE semantics at every level; every JAX == NumPy comparison in the suite runs
#   under it, and the benchmarks in scripts/ run the default level);
# - a persistent compilation cache in pytest's cache folder, shared by the two worker
#   processes and the subprocesses of one run (a fresh clone starts with it empty).
# A value already in the environment wins.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
_cache = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".pytest_cache", "jax-compile")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
