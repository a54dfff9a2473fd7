#!/usr/bin/env bash
# One GPU lease for the accuracy study's scenes and the render benchmark, each under its own
# time limit (ACCURACY_S, RENDER_S), so that one slow step cannot cost the other's result.
# Carry .bench_cache. Copy the JSON files from $OUT into docs/ and re-render the pages here
# with `--report`.
set -u
export PYTHONPATH="$PWD" PYTHONUNBUFFERED=1
nvidia-smi -L
timeout "${ACCURACY_S:-430}" python scripts/bench_accuracy.py --no-switches --docs "$OUT" 2>&1 | tee "$OUT/accuracy.log" | tail -12
timeout "${RENDER_S:-120}" python scripts/bench_render.py --repeat 10 --docs "$OUT" 2>&1 | tee "$OUT/render.log" | tail -8
rm -f "$OUT"/*.md "$OUT"/*.png
ls -la "$OUT"
