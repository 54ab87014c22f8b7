#!/usr/bin/env bash
# Runs every fuzz target for SECONDS (default 1200) at once, at low priority, and prints one JSON
# line per target: executions, corpus size, and whether libFuzzer found a crash (kept under
# fuzz/artifacts/<target>/; copy such an input into tests/fuzz_regressions.rs's seeds).
#   fuzz/run-all.sh [SECONDS]        (needs a nightly toolchain and cargo-fuzz)
set -euo pipefail
cd "$(dirname "$0")"
secs="${1:-1200}"
targets=$(cargo +nightly fuzz list)
nice -n 19 cargo +nightly fuzz build >/dev/null
logs=$(mktemp -d)
for t in $targets; do
  mkdir -p "corpus/$t"
  nice -n 19 cargo +nightly fuzz run "$t" -- -max_total_time="$secs" -print_final_stats=1 \
    >"$logs/$t.log" 2>&1 &
done
wait || true
for t in $targets; do
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$logs/$t.log" | grep -o '[0-9]*$' || echo 0)
  crashed=false
  grep -qE 'ERROR: libFuzzer|SUMMARY: .*Sanitizer|panicked at' "$logs/$t.log" && crashed=true
  corpus=$(find "corpus/$t" -type f | wc -l)
  echo "{\"target\": \"$t\", \"seconds\": $secs, \"executions\": ${execs:-0}, \"corpus\": $corpus, \"crashed\": $crashed}"
done
