#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Installs the build into a temporary prefix, then builds examples/host.c against it twice, as
# a host would: with find_package(dpmt) (CMake) and with pkg-config, and runs both.
#   tests/install/run.sh BUILD_DIR MODEL.dpmt
set -euo pipefail
build=$(cd "$1" && pwd)
model=$2
src=$(cd "$(dirname "$0")/../.." && pwd)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
cmake --install "$build" --prefix "$tmp/prefix" >/dev/null
test -f "$tmp/prefix/include/dpmt/dpmt.h" && test -x "$tmp/prefix/bin/dpmt"
version=$("$tmp/prefix/bin/dpmt" --version | awk '{print $2}')  # e.g. 0.2.0
echo "dpmt $version"
# the consumer asks for this major.minor, as a host built against this dpmt.h would
cmake -S "$src/tests/install" -B "$tmp/consumer" -DCMAKE_PREFIX_PATH="$tmp/prefix" \
  -DDPMT_EXAMPLE="$src/examples/host.c" -DDPMT_WANTED="${version%.*}" >/dev/null
cmake --build "$tmp/consumer" >/dev/null
"$tmp/consumer/host" "$model" 12 >/dev/null
libdir=$(dirname "$(find "$tmp/prefix" -name dpmt.pc | head -1)")
cc -o "$tmp/host_pc" "$src/examples/host.c" $(PKG_CONFIG_PATH="$libdir" pkg-config --cflags --libs dpmt) -lm \
  -Wl,-rpath,"$(PKG_CONFIG_PATH="$libdir" pkg-config --variable=libdir dpmt)"
"$tmp/host_pc" "$model" 12 >/dev/null
# the shipped models come with the install, and verify there
shipped="$tmp/prefix/share/dpmt/models/dpmt-fetal64s/dpmt-fetal64s.dpmt"
test -f "$shipped" && test -f "$(dirname "$shipped")/README.md"
"$tmp/prefix/bin/dpmt" verify "$shipped" >/dev/null
echo "installed package OK: find_package(dpmt) and pkg-config builds of examples/host.c ran; the shipped models verify"
