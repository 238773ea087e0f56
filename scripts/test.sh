#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Runs every test from a fresh clone: installs dependencies, builds, then
#   1. GoogleTest through ctest (Release),
#   2. pytest (reference model, simulator, converter, engine vs PyTorch, CLI, evaluation),
#      then, for every lower level this CPU runs (DPMT_ISA: avx512 without BF16, avx2, neon,
#      reference), ctest and the engine-level pytest again, and the C++ tests under qemu-x86_64
#      as an AVX2-only and an SSE-only CPU (scripts/cross-test.sh x86-64),
#   3. the C++ tests again under AddressSanitizer + UndefinedBehaviorSanitizer (clang 14, with
#      float-cast-overflow, float-divide-by-zero, local-bounds and nullability),
#   4. the concurrency tests under ThreadSanitizer,
#   5. the libFuzzer targets (model loader + session, NIfTI reader), DPMT_FUZZ_SECONDS each
#      (default 60).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHON=/usr/bin/python3   # Debian's interpreter (sees python3-torch etc.)
jobs=$(nproc 2>/dev/null || echo 2)
./scripts/build.sh

echo "[test] 1/5 ctest (Release)"
(cd build && ctest --output-on-failure -j"$jobs")

echo "[test] 2/5 pytest"
$PYTHON -m pytest -q tests/python

# Every lower level this CPU runs (DPMT_ISA caps the engine as a CPU without the higher sets
# would; "avx512" is AVX-512 without AVX512-BF16, what an Ice Lake runs): the C++ tests and the
# engine-level Python tests again, so each path is tested on whatever machine this runs on. A
# level is run when its set or its precision modes differ from every run before it.
level() {  # the set and the precision modes `dpmt info` reports under DPMT_ISA=$1
  DPMT_ISA=$1 ./build/dpmt info build/test_models/small.dpmt 2>/dev/null |
    awk '$1 == "kernels" {k = $2} $1 == "precisions" {sub(/^precisions +/, ""); sub(/  \(.*/, ""); p = $0}
         END {print k "|" p}' || true
}
ran=("$(level "")")
for isa in avx512-bf16 avx512 avx2 neon reference; do
  got=$(level "$isa")
  case "$got" in "$isa|"*|"${isa%-bf16}|"*) ;; *) continue ;; esac  # this CPU does not run it
  seen=0
  for r in "${ran[@]}"; do [ "$r" = "$got" ] && seen=1; done
  [ $seen = 1 ] && continue
  ran+=("$got")
  echo "[test] 2b/5 DPMT_ISA=$isa: ctest and the engine-level pytest (set ${got%%|*}; precisions ${got#*|})"
  (cd build && DPMT_ISA=$isa ctest --output-on-failure -j"$jobs")
  DPMT_ISA=$isa $PYTHON -m pytest -q tests/python/test_engine_vs_torch.py tests/python/test_preprocess.py
done

# The same binaries as older x86-64 CPUs (AVX2 only, SSE only) under qemu-x86_64: an AVX-512 or
# AVX2 instruction reached without its CPU check stops the run there, as it would on such a CPU.
if [ "$(uname -m)" = x86_64 ]; then
  echo "[test] 2c/5 the C++ tests as an AVX2-only and an SSE-only x86-64 CPU (scripts/cross-test.sh x86-64)"
  ./scripts/cross-test.sh x86-64
fi

echo "[test] 3/5 ctest under ASan + UBSan"
CC=clang-14 CXX=clang++-14 cmake -S . -B build-asan -DCMAKE_BUILD_TYPE=RelWithDebInfo -DDPMT_SANITIZE=ON \
  -DDPMT_BUILD_BENCH=OFF >/dev/null
cmake --build build-asan -j"$jobs" --target dpmt_tests dpmt_cli dpmt_example_host
(cd build-asan && ASAN_OPTIONS=detect_leaks=1 UBSAN_OPTIONS=print_stacktrace=1 ctest --output-on-failure -j"$jobs")

echo "[test] 4/5 concurrent sessions under TSan"
cmake -S . -B build-tsan -DCMAKE_BUILD_TYPE=RelWithDebInfo -DDPMT_TSAN=ON -DDPMT_BUILD_BENCH=OFF >/dev/null
cmake --build build-tsan -j"$jobs" --target dpmt_tests
(cd build-tsan && TSAN_OPTIONS=halt_on_error=1 ctest --output-on-failure -R "make_test_models|Session\.|SpinPool\.|Misuse\.")

echo "[test] 5/5 fuzzing (scripts/fuzz.sh ${DPMT_FUZZ_SECONDS:-60})"
./scripts/fuzz.sh "${DPMT_FUZZ_SECONDS:-60}"

echo "[test] all test stages passed"
