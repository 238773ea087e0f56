#!/usr/bin/env bash
# The main job: simulate an acquisition with motion from an anatomy available on any Debian
# machine (Colin27, from mricron-data), track it with the shipped model through the engine,
# and report per-slice estimate and prediction errors.
#   scripts/demo.sh [--seed N] [--speed K] [--out DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
seed=3; speed=6; out=out/demo
while [ $# -gt 0 ]; do
  case "$1" in
    --seed) seed="$2"; shift 2 ;;
    --speed) speed="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    *) echo "usage: scripts/demo.sh [--seed N] [--speed K 4..8] [--out DIR]" >&2; exit 2 ;;
  esac
done
./scripts/build.sh >/dev/null
model=models/dpmt-fetal64/dpmt-fetal64.dpmt
[ -f "$model" ] || { echo "demo: shipped model $model missing" >&2; exit 1; }
size=$(./build/dpmt info "$model" | awk '/^input/ {print $4}')
mkdir -p "$out"
echo "[demo] model: $model (input ${size}x${size}); verifying it against its embedded PyTorch outputs"
./build/dpmt verify "$model" | tail -1
echo "[demo] simulating 10 slices + 10 future poses of the Colin27 brain, speed K=$speed, seed $seed"
(cd reference && /usr/bin/python3 -m dpmt_ref.simulate --colin27 --out "../$out" --size "$size" \
   --slices 10 --horizon 10 --speed "$speed" --seed "$seed" --lost 4) | sed 's/^/[demo]   /'
echo "[demo] tracking with the engine: dpmt track (slice 4 is lost: an all-zero image)"
./build/dpmt track --model "$model" --input "$out/stack.nii.gz" --output "$out/poses.csv" \
  --summary "$out/track_summary.json" --horizon 10
(cd reference && /usr/bin/python3 -m dpmt_ref.demo_report --poses "../$out/poses.csv" \
   --truth "../$out/truth.csv" --plot "../$out/demo.png" \
   --anatomy "Colin27 adult brain template (mricron-data): NOT seen in training; the model was trained on fetal atlas weeks 29-35 only")
echo "[demo] wrote $out/poses.csv, $out/truth.csv, $out/track_summary.json, $out/demo.png"
