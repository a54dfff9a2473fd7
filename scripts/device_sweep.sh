#!/usr/bin/env bash
# Sweep benchmark on a lent multi-GPU machine (no package index there: jax with CUDA is
# preinstalled, numpy too; jaxstream runs from the checkout). Run it on a host with 4 GPUs:
# it measures 1, 2 and 4 devices (every power of two up to all local GPUs) in one run.
# The 100k asset must come along: carry .bench_cache/demo100k.lod.npz (3.4 MB; the builder's
# packages may be missing there). Results go to $OUT: sweep_gpu_<n>dev.json and sweep.md;
# copy the JSON into docs/ and run `python scripts/bench_sweep.py --report` here.
# Extra arguments go to the benchmark (e.g. --scene b256 --frames 400).
set -u
export PYTHONPATH="$PWD"
nvidia-smi -L
python -c "import jax, numpy; print(jax.__version__, numpy.__version__, jax.devices())"
test -f .bench_cache/demo100k.lod.npz || echo "warning: .bench_cache/demo100k.lod.npz missing; the asset will be built"
python scripts/bench_sweep.py --docs "$OUT" "$@"
ls -la "$OUT"
