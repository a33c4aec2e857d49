#!/usr/bin/env bash
# Consecutive fresh-clone runs of CI's command while spinning processes keep cores busy (issue: "five
# consecutive fresh-clone ./run test runs all green while one core is kept busy").
#   bench/suite_runs.sh [RUNS] [SPINNERS] [REPO]      defaults: 5 runs, 1 spinner, this checkout
# One line per run on stdout (markdown table row): commit, load average at start and end, pytest's own
# wall time, the result line; each run's whole output is kept under $OUT (default /tmp/suite-runs).
# Stops at the first failed run (the count is of consecutive green runs). Ctrl-C stops the spinners.
set -uo pipefail
runs=${1:-5}
spinners=${2:-1}
repo=${3:-$(cd "$(dirname "$0")/.." && pwd)}
out=${OUT:-/tmp/suite-runs}
mkdir -p "$out"

pids=()
stop_spinners() { [ ${#pids[@]} -gt 0 ] && kill "${pids[@]}" 2>/dev/null; pids=(); }
trap 'stop_spinners; exit 130' INT TERM
trap stop_spinners EXIT
for _ in $(seq "$spinners"); do
    python3 -c 'while True: pass' &
    pids+=($!)
done

echo "| run | commit | spinners | load avg start → end | pytest wall | result |"
echo "| --- | --- | --- | --- | --- | --- |"
for i in $(seq "$runs"); do
    clone=$(mktemp -d)
    git clone -q "$repo" "$clone"
    commit=$(git -C "$clone" rev-parse --short HEAD)  # each run's own: the repo may move between runs
    load0=$(cut -d' ' -f1 /proc/loadavg)
    log="$out/run-$i.log"
    (cd "$clone" && CI=true bash .ci/run) >"$log" 2>&1
    rc=$?
    load1=$(cut -d' ' -f1 /proc/loadavg)
    result=$(grep -E '^=+ .*(passed|failed|error).* in [0-9.]+s' "$log" | tail -1 | sed 's/=//g; s/^ *//; s/ *$//')
    wall=$(sed -n 's/.* in \([0-9.]*\)s.*/\1/p' <<<"$result")
    echo "| $i | $commit | $spinners | $load0 → $load1 | ${wall:-?} s | ${result:-exit $rc, see $log} |"
    rm -rf "$clone"
    [ "$rc" -eq 0 ] || exit "$rc"
done
