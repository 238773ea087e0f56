#!/usr/bin/env bash
# Runs every test from a fresh clone: installs dependencies, builds, then
#   1. GoogleTest through ctest (Release),
#   2. pytest (reference model, simulator, converter, engine vs PyTorch, CLI, evaluation),
#   3. the C++ tests again under AddressSanitizer + UndefinedBehaviorSanitizer,
#   4. the concurrency tests under ThreadSanitizer.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHON=/usr/bin/python3   # Debian's interpreter (sees python3-torch etc.)
jobs=$(nproc 2>/dev/null || echo 2)
./scripts/build.sh

echo "[test] 1/4 ctest (Release)"
(cd build && ctest --output-on-failure -j"$jobs")

echo "[test] 2/4 pytest"
$PYTHON -m pytest -q tests/python

echo "[test] 3/4 ctest under ASan + UBSan"
cmake -S . -B build-asan -DCMAKE_BUILD_TYPE=RelWithDebInfo -DDPMT_SANITIZE=ON -DDPMT_BUILD_BENCH=OFF >/dev/null
cmake --build build-asan -j"$jobs" --target dpmt_tests dpmt_cli dpmt_example_host
(cd build-asan && ASAN_OPTIONS=detect_leaks=1 UBSAN_OPTIONS=print_stacktrace=1 ctest --output-on-failure -j"$jobs")

echo "[test] 4/4 concurrent sessions under TSan"
cmake -S . -B build-tsan -DCMAKE_BUILD_TYPE=RelWithDebInfo -DDPMT_TSAN=ON -DDPMT_BUILD_BENCH=OFF >/dev/null
cmake --build build-tsan -j"$jobs" --target dpmt_tests
(cd build-tsan && TSAN_OPTIONS=halt_on_error=1 ctest --output-on-failure -R "make_test_models|Session\.|SpinPool\.")

echo "[test] all test stages passed"
