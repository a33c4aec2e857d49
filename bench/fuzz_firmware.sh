#!/usr/bin/env bash
# Bench step: fuzz the C firmware's frame decoder and its whole core with libFuzzer, bounded in time.
#   bench/fuzz_firmware.sh [SECONDS_PER_TARGET]      default 60
# Needs clang and libclang-rt-dev (in ./run's apt list). The corpora are kept under
# firmware_bridge/firmware/build/ (git-ignored), so repeated runs start from what earlier runs found.
# Exit status non-zero on any crash, failed invariant or sanitizer report (the reproducer is left in the
# current directory as crash-*).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
seconds=${1:-60}
fw="$here/firmware_bridge/firmware"
build="${FW_BUILD:-$fw/build/bench}"
echo "fuzz_firmware: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(clang --version | head -1)"
make -s -C "$fw" BUILD="$build" fuzz
for target in fuzz-decoder fuzz-core; do
    corpus="$build/corpus-$target"
    mkdir -p "$corpus"
    log="$build/$target.log"
    "$build/$target" -max_total_time="$seconds" -print_final_stats=1 "$corpus" "$fw/fuzz/seeds" >"$log" 2>&1 || {
        tail -40 "$log"; echo "fuzz_firmware: $target FAILED (log: $log)"; exit 1; }
    runs=$(grep -oP 'stat::number_of_executed_units:\s*\K\d+' "$log")
    cov=$(grep -oP '^#\d+\s+DONE\s+cov: \K\d+' "$log" || echo "?")
    echo "fuzz_firmware: $target: $runs executions in ${seconds} s, coverage $cov edges, corpus $(ls "$corpus" | wc -l) inputs, clean"
done
