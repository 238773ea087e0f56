#!/usr/bin/env bash
# The main job: simulate an acquisition with motion from an anatomy available on any Debian
# machine (Colin27, from mricron-data), track it with the shipped model through the engine,
# and report per-slice estimate and prediction errors.
#   scripts/demo.sh [--seed N] [--speed K] [--out DIR] [--atlas-week W]
# --atlas-week uses a fetal atlas template (needs ../shared/data/crl-fetal-atlas) instead of
# Colin27; weeks 26-28 and 36-37 are held out from training.
set -euo pipefail
cd "$(dirname "$0")/.."
seed=3; speed=6; out=out/demo; week=""
while [ $# -gt 0 ]; do
  case "$1" in
    --seed) seed="$2"; shift 2 ;;
    --speed) speed="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --atlas-week) week="$2"; shift 2 ;;
    *) echo "usage: scripts/demo.sh [--seed N] [--speed K 4..8] [--out DIR] [--atlas-week W]" >&2; exit 2 ;;
  esac
done
if [ -z "$week" ]; then
  source_args=(--colin27)
  source_name="the Colin27 brain"
  anatomy="Colin27 adult brain template (mricron-data): NOT seen in training; the model was trained on fetal atlas weeks 29-35 only, so expect large errors (held-out fetal weeks: models/dpmt-fetal64/README.md)"
else
  source_args=(--atlas-week "$week")
  source_name="fetal atlas week $week"
  case "$week" in
    26|27|28|36|37) anatomy="fetal atlas week $week: held out, NOT seen in training or model selection" ;;
    29|30|31|32|33|34|35) anatomy="fetal atlas week $week: SEEN in training (weeks 29-35)" ;;
    *) anatomy="fetal atlas week $week: not seen in training (weeks 24-25 served for validation)" ;;
  esac
fi
./scripts/build.sh >/dev/null
model=models/dpmt-fetal64/dpmt-fetal64.dpmt
[ -f "$model" ] || { echo "demo: shipped model $model missing" >&2; exit 1; }
size=$(./build/dpmt info "$model" | awk '/^input/ {print $4}')
mkdir -p "$out"
echo "[demo] model: $model (input ${size}x${size}); verifying it against its embedded PyTorch outputs"
./build/dpmt verify "$model" | tail -1
echo "[demo] simulating 10 slices + 10 future poses of $source_name, speed K=$speed, seed $seed"
(cd reference && /usr/bin/python3 -m dpmt_ref.simulate "${source_args[@]}" --out "../$out" --size "$size" \
   --slices 10 --horizon 10 --speed "$speed" --seed "$seed" --lost 4) | sed 's/^/[demo]   /'
echo "[demo] tracking with the engine: dpmt track (slice 4 is lost: an all-zero image)"
./build/dpmt track --model "$model" --input "$out/stack.nii.gz" --output "$out/poses.csv" \
  --summary "$out/track_summary.json" --horizon 10
(cd reference && /usr/bin/python3 -m dpmt_ref.demo_report --poses "../$out/poses.csv" \
   --truth "../$out/truth.csv" --plot "../$out/demo.png" \
   --anatomy "$anatomy")
echo "[demo] wrote $out/poses.csv, $out/truth.csv, $out/track_summary.json, $out/demo.png"
