#!/usr/bin/env bash
# One GPU lease for the performance issue: the traversal's loop variants (bench_schedule) and
# the frame time now against the code before (bench_passes), each under its own time limit
# (SCHEDULE_S, PASSES_S). Carry .bench_cache and .baseline (made here by
# `python scripts/bench_passes.py --prepare`). Copy the JSON files from $OUT into docs/ and
# re-render the pages here with `--report`.
set -u
export PYTHONPATH="$PWD" PYTHONUNBUFFERED=1
nvidia-smi -L
python -c "import jax, numpy; print(jax.__version__, numpy.__version__, jax.devices())"
timeout "${SCHEDULE_S:-300}" python scripts/bench_schedule.py --frames 1000 --docs "$OUT" 2>&1 | tee "$OUT/schedule.log" | grep -v "^|" | tail -12
timeout "${PASSES_S:-270}" python scripts/bench_passes.py --frames 1000 --rounds 2 --repeat 2 --child-timeout 120 --docs "$OUT" 2>&1 | tee "$OUT/passes.log" | grep "round" | tail -12
rm -f "$OUT"/*.md
ls -la "$OUT"
