#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Builds dpmt (Release) into build/. Installs the Debian dependencies first if missing.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/install-deps.sh
jobs=$(nproc 2>/dev/null || echo 2)
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build build -j"$jobs"
echo "[build] built build/dpmt, build/libdpmt.so, tests and benchmarks"
