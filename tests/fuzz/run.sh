#!/usr/bin/env bash
# Builds the libFuzzer targets (tests/fuzz/*_fuzzer.cc, in the clang ASan + UBSan build that
# tests/sanitize/run.sh asan uses) and runs each for a bounded time, starting from its committed
# seed corpus tests/fuzz/corpus/<target>/ (every seed runs first, so a seed that once crashed is
# a regression test). Fails on any crash, sanitizer report, leak, input slower than 10 s or
# above 2 GB of memory; the input that did it is kept under BUILD_DIR/fuzz/<target>/artifacts/.
# New inputs found on the way go to BUILD_DIR/fuzz/<target>/corpus/, never into the repository.
#
# Usage: tests/fuzz/run.sh [BUILD_DIR]   (default build-asan)
# VLA_FUZZ_SECONDS: time per target (default 60). JOBS: build parallelism (default: nproc).
# VLA_FUZZ_SEED: libFuzzer's -seed (default 1, so CI's run is the same input sequence each time:
# a run here of that seed for at least as long covers CI's, which is then reproducible; 0 = a
# random seed each run, for exploring).
set -euo pipefail
cd "$(dirname "$0")/../.."
source tests/sanitize/lib.sh
step() { echo "== fuzz [$(date -u +%H:%M:%S)]: $*"; }

dir=${1:-build-asan}
seconds=${VLA_FUZZ_SECONDS:-60}
seed=${VLA_FUZZ_SEED:-1}
jobs=${JOBS:-$(nproc)}
targets=(request_fuzzer checkpoint_fuzzer)

step "configure $dir (clang, ASan + UBSan + libFuzzer)"
vla_sanitizer_configure "$dir" asan
step "build ${targets[*]} (-j $jobs)"
timeout "${VLA_FUZZ_BUILD_TIMEOUT_S:-1800}" cmake --build "$dir" --target "${targets[@]}" -j "$jobs"
vla_sanitizer_env

failed=()
for t in "${targets[@]}"; do
  seeds="tests/fuzz/corpus/$t"
  work="$dir/fuzz/$t"
  rm -rf "$work"
  mkdir -p "$work/corpus" "$work/artifacts"
  step "$t: ${seconds} s from $seeds ($(ls "$seeds" | wc -l) seeds), -seed=$seed"
  rc=0
  # The log also holds the decoders' warnings on corrupt input (libpng, libjpeg).
  timeout $((seconds + 300)) "$dir/bin/$t" -max_total_time="$seconds" -seed="$seed" -timeout=10 \
    -rss_limit_mb=2048 -print_final_stats=1 \
    -artifact_prefix="$work/artifacts/" "$work/corpus" "$seeds" >"$work/log" 2>&1 || rc=$?
  grep -E '^(Done [0-9]+ runs|stat::number_of_executed_units|stat::new_units_added|stat::peak_rss_mb)' \
    "$work/log" || true
  if [[ $rc -ne 0 ]]; then
    echo "fuzz: $t FAILED (status $rc); its log ends:"
    tail -n 80 "$work/log"
    ls -l "$work/artifacts"
    failed+=("$t")
  fi
done
if [[ ${#failed[@]} -gt 0 ]]; then
  echo "fuzz: failed: ${failed[*]}"
  exit 1
fi
step "every fuzz target ran ${seconds} s (-seed=$seed) without a finding"
