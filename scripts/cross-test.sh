#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Runs the engine's C++ tests on CPUs this machine is not, under user-mode emulation (qemu-user).
# Does its own set-up (Debian packages). Usage: scripts/cross-test.sh aarch64|x86-64
#
# aarch64: cross-compiles the engine and its C++ tests. Only the engine library and its
# GoogleTest suite are built (DPMT_ENGINE_ONLY): the CLI's NIfTI, ISMRMRD and ITK dependencies
# and the benchmarks are host-only. The test models are made by the host's Python converter
# (architecture-independent files). The engine runs its best set for the target: on aarch64 the
# Highway NEON kernels (`kernels  neon`), then again capped to the reference set
# (DPMT_ISA=reference).
#
# x86-64: the host's own build (scripts/build.sh: the binaries a user of this machine gets), its
# C++ test binaries and `dpmt verify` on the shipped model run under qemu-x86_64 as older x86-64
# CPUs: Haswell (AVX2 + FMA, no AVX-512: the engine must run `avx2`) and Nehalem (SSE4.2, no AVX:
# `reference`). An instruction reached without its CPU check (an AVX-512 or AVX2 kernel called
# on a CPU without it) is an illegal instruction there, as it would be on such a CPU. QEMU's TCG
# emulates no AVX-512, so AVX-512 without AVX512-BF16 (an Ice Lake) is covered natively instead,
# by DPMT_ISA=avx512 in scripts/test.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
arch=${1:-}
if [ "$arch" != "aarch64" ] && [ "$arch" != "x86-64" ]; then
  echo "usage: scripts/cross-test.sh aarch64|x86-64" >&2
  exit 2
fi
export PYTHON=/usr/bin/python3
./scripts/install-deps.sh
need=(qemu-user)
[ "$arch" = aarch64 ] && need+=(g++-aarch64-linux-gnu binutils-aarch64-linux-gnu libc6-dev-arm64-cross)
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

if [ "$arch" = x86-64 ]; then
  [ "$(uname -m)" = x86_64 ] || { echo "[cross-test] x86-64 runs the host's build: this is not an x86-64 host" >&2; exit 2; }
  ./scripts/build.sh
  model=models/dpmt-fetal64s/dpmt-fetal64s.dpmt
  quiet() { grep -v "TCG doesn't support requested feature" || true; }  # qemu's notes on the CPU model
  # One gtest binary under qemu, in $jobs shards at once; its log is printed when a shard fails.
  run_shards() {
    local cpu=$1 bin=$2 pids=() i rc=0
    for ((i = 0; i < jobs; i++)); do
      DPMT_UNDER_EMULATOR=1 GTEST_TOTAL_SHARDS=$jobs GTEST_SHARD_INDEX=$i \
        qemu-x86_64 -cpu "$cpu" "$bin" --gtest_brief=1 >"$logs/$(basename "$bin")-$i.log" 2>&1 &
      pids+=($!)
    done
    for ((i = 0; i < jobs; i++)); do
      if ! wait "${pids[$i]}"; then
        rc=1
        quiet <"$logs/$(basename "$bin")-$i.log"
      fi
    done
    local passed
    passed=$(cat "$logs/$(basename "$bin")"-*.log | awk '/^\[  PASSED  \]/ {n += $4} END {print n + 0}')
    echo "[cross-test]   $(basename "$bin"): $passed tests passed in $jobs shards$([ $rc = 0 ] || echo ", FAILED")"
    return $rc
  }
  logs=$(mktemp -d)
  trap 'rm -rf "$logs"' EXIT
  for pair in Haswell-noTSX:avx2 Nehalem:reference; do
    cpu=${pair%%:*} want=${pair#*:}
    got=$(qemu-x86_64 -cpu "$cpu" build/dpmt info "$model" 2>/dev/null | awk '$1 == "kernels" {print $2}')
    if [ "$got" != "$want" ]; then
      echo "[cross-test] as $cpu the engine runs '$got', expected '$want'" >&2
      exit 1
    fi
    echo "[cross-test] C++ tests under qemu-x86_64 -cpu $cpu (kernels $got)"
    run_shards "$cpu" build/tests/dpmt_tests
    # The allocation and seccomp tests once (as Haswell): under emulation the reference set's
    # run of them takes minutes and adds no instruction the kernel tests have not run.
    [ "$want" = reference ] || run_shards "$cpu" build/tests/dpmt_alloc_tests
    for p in fp32 bf16w int8w; do
      echo "[cross-test]   dpmt verify --precision $p $model"
      qemu-x86_64 -cpu "$cpu" build/dpmt verify --precision "$p" "$model" 2>&1 | quiet | sed 's/^/    /'
      [ "${PIPESTATUS[0]}" = 0 ] || { echo "[cross-test] dpmt verify failed as $cpu" >&2; exit 1; }
    done
  done
  echo "[cross-test] x86-64: the C++ tests passed as Haswell (avx2) and Nehalem (reference)"
  exit 0
fi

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
