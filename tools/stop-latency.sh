#!/usr/bin/env bash
# How long `ramdepth train` takes from SIGTERM to its exit: trains CONFIG
# (default configs/sample_general.toml) into a scratch folder, stops it with
# SIGTERM after each of the given delays (seconds; the first includes data
# generation and start-up), continues each time with --auto-resume, and
# prints the step, the time from the signal to the exit and the status.
#   tools/stop-latency.sh [CONFIG] [DELAY...]
set -euo pipefail
cd "$(dirname "$0")/.."
config=${1:-configs/sample_general.toml}
shift || true
delays=("$@")
[[ ${#delays[@]} -gt 0 ]] || delays=(75 23 31 37 44)
bin=${RAMDEPTH:-target/debug/ramdepth}
[[ -x $bin ]] || { echo "no $bin: build it first (cargo build --workspace), or set RAMDEPTH" >&2; exit 1; }
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
# The same run, its outputs in the scratch folder (the dataset stays where
# the config says, so that it is generated once).
sed -e "s#^output_dir = .*#output_dir = \"$scratch/runs\"#" "$config" > "$scratch/run.toml"
echo "| stopped at step | signal to exit | exit status |"
echo "|---|---|---|"
for delay in "${delays[@]}"; do
  "$bin" train --quiet --auto-resume --config "$scratch/run.toml" > /dev/null 2> "$scratch/err.txt" &
  pid=$!
  sleep "$delay"
  t0=$(date +%s.%N)
  kill -TERM "$pid"
  status=0
  wait "$pid" || status=$?
  t1=$(date +%s.%N)
  step=$(sed -n 's/^stopped at step \([0-9]*\).*/\1/p' "$scratch/err.txt")
  printf '| %s | %.3f s | %s |\n' "${step:-none}" "$(echo "$t1 - $t0" | bc)" "$status"
done
