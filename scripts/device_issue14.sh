#!/usr/bin/env bash
# GPU lease for the performance issue, each step under its own time limit in seconds (0
# skips it): the traversal's loop variants and targets (bench_schedule, SCHEDULE_S), the CLAS
# allocator with per-sector gap summaries and with the full scan beside raster (bench_clas,
# CLAS_S), the frame time now against the code before (bench_passes, PASSES_S; it needs
# .baseline, made here by `python scripts/bench_passes.py --prepare`). Carry .bench_cache (and
# .baseline). Copy the JSON files from $OUT into docs/ and re-render the pages here with each
# script's `--report`.
set -u
export PYTHONPATH="$PWD" PYTHONUNBUFFERED=1
nvidia-smi -L
python -c "import jax, numpy; print(jax.__version__, numpy.__version__, jax.devices())"
step() {  # step NAME LIMIT COMMAND...: run COMMAND under LIMIT seconds, its log in $OUT/NAME.log
    local name=$1 limit=$2; shift 2
    [ "$limit" -gt 0 ] || { echo "$name: skipped"; return; }
    echo "== $name (at most $limit s)"
    timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
    echo "$name: exit $?"; grep -v "^|" "$OUT/$name.log" | tail -12
}
step schedule "${SCHEDULE_S:-250}" python scripts/bench_schedule.py --frames 1000 --repeat 9 --variants "${SCHEDULE_VARIANTS:-phases,levels}" --docs "$OUT"
step clas "${CLAS_S:-200}" python scripts/bench_clas.py --frames 1000 --repeat 2 --baseline-ref '' --docs "$OUT"
step passes "${PASSES_S:-0}" python scripts/bench_passes.py --frames 1000 --rounds 2 --repeat 2 --child-timeout 120 --docs "$OUT"
rm -f "$OUT"/*.md
ls -la "$OUT"
