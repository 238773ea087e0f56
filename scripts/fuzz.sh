#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Builds the libFuzzer targets (clang 14, ASan + UBSan) into build-fuzz/ and runs each for
# SECONDS (default 60) from the seed corpora in fuzz/corpus/. Exits non-zero on any finding
# (crash, sanitizer report, leak, timeout, out-of-memory); the input that caused it is saved
# in build-fuzz/artifacts/ and the command to replay it is printed.
#   scripts/fuzz.sh [SECONDS]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-60}
case "$seconds" in ''|*[!0-9]*) echo "usage: scripts/fuzz.sh [SECONDS]" >&2; exit 2 ;; esac
./scripts/install-deps.sh
jobs=$(nproc 2>/dev/null || echo 2)
CC=clang-14 CXX=clang++-14 cmake -S . -B build-fuzz -DCMAKE_BUILD_TYPE=RelWithDebInfo -DDPMT_FUZZ=ON \
  -DDPMT_BUILD_TESTS=OFF -DDPMT_BUILD_BENCH=OFF >/dev/null
cmake --build build-fuzz -j"$jobs" --target fuzz_model fuzz_nifti fuzz_ismrmrd
mkdir -p build-fuzz/artifacts
status=0
for target in model nifti ismrmrd; do
  # A working copy of the seeds: what the fuzzer adds stays in build-fuzz, not in the repo.
  work=build-fuzz/corpus-$target
  mkdir -p "$work"
  cp -n fuzz/corpus/$target/* "$work"/
  echo "[fuzz] fuzz_$target for ${seconds}s"
  if ! ASAN_OPTIONS=detect_leaks=1:allocator_may_return_null=1 UBSAN_OPTIONS=print_stacktrace=1 \
      build-fuzz/fuzz_$target "$work" -max_total_time="$seconds" -timeout=20 -rss_limit_mb=3072 \
      -max_len=65536 -print_final_stats=1 -artifact_prefix=build-fuzz/artifacts/$target- \
      > build-fuzz/fuzz_$target.log 2>&1; then
    echo "[fuzz] fuzz_$target: FINDING (log build-fuzz/fuzz_$target.log):" >&2
    grep -E "ERROR|SUMMARY|runtime error|Test unit written" build-fuzz/fuzz_$target.log | head -20 >&2
    echo "[fuzz] replay: build-fuzz/fuzz_$target build-fuzz/artifacts/$target-*" >&2
    status=1
  else
    grep -E "^stat::number_of_executed_units|^stat::peak_rss_mb" build-fuzz/fuzz_$target.log | tr '\n' ' '
    echo
  fi
done
exit $status
