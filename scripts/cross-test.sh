#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Cross-compiles the engine and its C++ tests for another architecture and runs them under
# user-mode emulation. Does its own set-up (Debian packages). Usage: scripts/cross-test.sh aarch64
#
# Only the engine library and its GoogleTest suite are built (DPMT_ENGINE_ONLY): the CLI's NIfTI,
# ISMRMRD and ITK dependencies and the benchmarks are host-only. The test models are made by
# the host's Python converter (architecture-independent files). The engine runs its best set for
# the target: on aarch64 the Highway NEON kernels (`kernels  neon`), then again capped to the
# reference set (DPMT_ISA=reference).
set -euo pipefail
cd "$(dirname "$0")/.."
arch=${1:-}
if [ "$arch" != "aarch64" ]; then
  echo "usage: scripts/cross-test.sh aarch64" >&2
  exit 2
fi
export PYTHON=/usr/bin/python3
./scripts/install-deps.sh
need=(g++-aarch64-linux-gnu binutils-aarch64-linux-gnu qemu-user libc6-dev-arm64-cross)
missing=()
for p in "${need[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  echo "[cross-test] installing: ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
jobs=$(nproc 2>/dev/null || echo 2)
out=build-$arch
# Header-only dependencies seen by the cross compiler without the host's whole /usr/include.
inc=$out/host-include
mkdir -p "$inc"
ln -sfn /usr/include/flatbuffers "$inc/flatbuffers"
ln -sfn /usr/include/hwy "$inc/hwy"
cmake -S . -B "$out" -DCMAKE_TOOLCHAIN_FILE="$PWD/cmake/aarch64-linux-gnu.cmake" -DCMAKE_BUILD_TYPE=Release \
  -DDPMT_ENGINE_ONLY=ON -DDPMT_BUILD_BENCH=OFF -DDPMT_FLATBUFFERS_INCLUDE="$PWD/$inc" \
  -DDPMT_HWY_INCLUDE="$PWD/$inc" -DDPMT_PYTHON=$PYTHON >/dev/null
cmake --build "$out" -j"$jobs" --target dpmt dpmt_static dpmt_tests dpmt_alloc_tests
file "$out/tests/dpmt_tests" | grep -q "ARM aarch64" || { echo "[cross-test] not an aarch64 binary" >&2; exit 1; }
echo "[cross-test] ctest under qemu-$arch (the engine's own set)"
(cd "$out" && DPMT_UNDER_EMULATOR=1 ctest --output-on-failure -j"$jobs" --timeout 1200)
echo "[cross-test] ctest under qemu-$arch with DPMT_ISA=reference"
(cd "$out" && DPMT_UNDER_EMULATOR=1 DPMT_ISA=reference ctest --output-on-failure -j"$jobs" --timeout 1200)
echo "[cross-test] $arch: all C++ tests passed"
