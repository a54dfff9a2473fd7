#!/usr/bin/env bash
# One GPU lease: the one-GPU sweep benchmark and the traversal benchmark of the code carried,
# each under its own time limit (SWEEP_S, TRAVERSAL_S). Carry .bench_cache. Copy the JSON
# files from $OUT into docs/ and re-render the pages here with `--report`.
set -u
export PYTHONPATH="$PWD" PYTHONUNBUFFERED=1
nvidia-smi -L
python -c "import jax, numpy; print(jax.__version__, numpy.__version__, jax.devices())"
timeout "${SWEEP_S:-260}" python scripts/bench_sweep.py --devices 1 --docs "$OUT" 2>&1 | tee "$OUT/sweep.log" | tail -15
timeout "${TRAVERSAL_S:-250}" python scripts/bench_traversal.py --no-numpy --repeat 15 --docs "$OUT" --tag _default 2>&1 | tee "$OUT/traversal.log" | tail -25
rm -f "$OUT"/*.md
ls -la "$OUT"
