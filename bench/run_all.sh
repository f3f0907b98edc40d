#!/usr/bin/env bash
# Run every benchmark in bench/, write bench/results/*.json, regenerate the README's
# Performance section from them (bench/readme_table.py), and print the side-by-side tables.
#
#   bench/run_all.sh [--quick]
#
# Keeps going when one benchmark fails, and says which at the end (exit status 1 then).
# --quick: smoke sizes, results to a temp folder, README untouched. The full run took
# 31 minutes on this 2-vCPU machine, idle (2026-12-14; forecaster 19 of them).
set -u
cd "$(dirname "$0")/.."
export HF_HUB_OFFLINE=1
quick=0
[ "${1:-}" = "--quick" ] && quick=1
out=bench/results
if [ $quick = 1 ]; then out=$(mktemp -d /tmp/bench_quick.XXXXXX); fi
failed=()
run() {  # run NAME ARGS...: one benchmark, timed, its failure recorded
  local name=$1; shift
  echo "=== $name $*"
  local t0=$SECONDS
  if python "bench/$name.py" "$@" --out "$out/$name.json"; then
    echo "=== $name done in $((SECONDS - t0)) s"
  else
    echo "=== $name FAILED (exit $?) after $((SECONDS - t0)) s"
    failed+=("$name")
  fi
}
if [ $quick = 1 ]; then
  run matmul_flops --repeats 2
  run forecaster --quick
  run data_pipeline --minutes 2 --sim-minutes 1 --repeats 1 --batches 20
  run text_encoder --texts 64 --repeats 1
  run lm_generate --new-tokens 4 --ann-tokens 8 --repeats 1
else
  run matmul_flops
  run forecaster
  run data_pipeline
  run text_encoder
  run lm_generate
fi
if [ $quick = 0 ] && [ ${#failed[@]} -eq 0 ]; then
  python bench/readme_table.py || failed+=(readme_table)
elif [ $quick = 0 ]; then
  echo "README not regenerated: a benchmark failed (its JSON in $out may be stale)"
fi
python bench/readme_table.py --print "$out" || failed+=(readme_table-print)
if [ ${#failed[@]} -gt 0 ]; then
  echo "FAILED: ${failed[*]}"
  exit 1
fi
echo "all benchmarks ran; results in $out"
