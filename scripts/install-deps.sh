#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Installs dpmt's Debian 12 dependencies. Idempotent: packages already present are
# skipped, and apt is only touched when something is missing.
set -euo pipefail

PACKAGES=(
  build-essential cmake pkg-config
  libdnnl-dev libeigen3-dev libflatbuffers-dev flatbuffers-compiler
  libbenchmark-dev libgtest-dev libnifti2-dev zlib1g-dev libcli11-dev nlohmann-json3-dev
  libismrmrd-dev ismrmrd-tools python3-h5py libinsighttoolkit5-dev
  python3-torch python3-numpy python3-scipy python3-nibabel python3-flatbuffers
  python3-pytest python3-matplotlib libopenblas0-pthread python3-numba
  python3-venv python3-pip python3-setuptools python3-wheel
  mricron-data
  clang-14 libclang-rt-14-dev
  libhwy-dev
)

missing=()
for p in "${PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if [ ${#missing[@]} -eq 0 ]; then
  echo "[install-deps] all ${#PACKAGES[@]} Debian packages already installed"
  exit 0
fi

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
echo "[install-deps] installing: ${missing[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
echo "[install-deps] done"
