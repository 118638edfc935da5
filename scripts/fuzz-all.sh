#!/usr/bin/env bash
# Runs every fuzz target for a fixed number of executions and prints one Markdown table row per
# target: executions, seconds, executions per second, corpus size, crashes. This is how the
# "Fuzzing" figures in docs/BENCHMARKS.md are made; it takes hours at the default count.
#
#   scripts/fuzz-all.sh                  # every target, 10^7 executions each
#   RUNS=100000 scripts/fuzz-all.sh natnet vrpn
#
# Needs a nightly toolchain and cargo-fuzz (`cargo install cargo-fuzz`). Corpora grow in
# fuzz/corpus/TARGET (git ignores it); crashes are written to fuzz/artifacts/TARGET and make the
# script exit 1 after the remaining targets have run.
set -euo pipefail
cd "$(dirname "$0")/../fuzz"

RUNS="${RUNS:-10000000}"
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  targets=(decode natnet vrpn firmware config crazyflie)
fi

cargo +nightly fuzz build

echo "| target | executions | seconds | exec/s | corpus files | crashes |"
echo "|---|---|---|---|---|---|"
failed=0
for t in "${targets[@]}"; do
  mkdir -p "corpus/$t"
  seeds=()
  # The shipped configs are the config target's seeds.
  if [ "$t" = config ]; then seeds=(../examples); fi
  log="$(mktemp)"
  start=$(date +%s)
  if cargo +nightly fuzz run "$t" "corpus/$t" "${seeds[@]}" -- \
      -runs="$RUNS" -print_final_stats=1 >"$log" 2>&1; then
    crashes=0
  else
    crashes=$(ls "artifacts/$t" 2>/dev/null | wc -l)
    failed=1
  fi
  secs=$(( $(date +%s) - start ))
  done_runs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)
  rate=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log" | tail -1)
  files=$(ls "corpus/$t" | wc -l)
  echo "| \`$t\` | ${done_runs:-?} | $secs | ${rate:-?} | $files | $crashes |"
  if [ "$crashes" != 0 ]; then
    tail -40 "$log" >&2
  fi
  rm -f "$log"
done
exit "$failed"
