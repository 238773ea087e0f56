#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# The main job: simulate an acquisition with motion, track it with the shipped model through
# the engine, and report per-slice estimate and prediction errors.
#   scripts/demo.sh [--seed N] [--speed K] [--out DIR] [--atlas-week W] [--model M.dpmt]
# Default anatomy: Debian's Colin27 template (mricron-data, on any machine), brought to fetal
# size (x0.55) and a T2-like contrast; it is an adult brain the model never saw. With the fetal
# atlas present (../shared/data/crl-fetal-atlas or $DPMT_ATLAS_DIR), a held-out week (27) is
# tracked too; --atlas-week W tracks that week only.
set -euo pipefail
user_dir="$(pwd)"   # paths are printed relative to where the demo was started
cd "$(dirname "$0")/.."
rel() { realpath -m --relative-to="$user_dir" "$1"; }
seed=3; speed=6; out=out/demo; week=""; model=models/dpmt-fetal64s/dpmt-fetal64s.dpmt
usage="usage: scripts/demo.sh [--seed N] [--speed K 4..8] [--out DIR] [--atlas-week W] [--model M.dpmt]"
while [ $# -gt 0 ]; do
  case "$1" in
    --seed|--speed|--out|--atlas-week|--model)
      [ $# -ge 2 ] || { echo "$usage" >&2; exit 2; } ;;&
    --seed) seed="$2"; shift 2 ;;
    --speed) speed="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --atlas-week) week="$2"; shift 2 ;;
    --model) model="$2"; shift 2 ;;
    -h|--help) echo "$usage"; exit 0 ;;
    *) echo "$usage" >&2; exit 2 ;;
  esac
done
atlas_dir="${DPMT_ATLAS_DIR:-../shared/data/crl-fetal-atlas}"
held_out_shown="$(dirname "$model")/eval/metrics.json"   # as the user gave it
out="$(realpath -m "$out")"; model="$(realpath -m "$model")"
held_out="$(dirname "$model")/eval/metrics.json"
figures="the errors in its eval/metrics.json"
if [ -f "$held_out" ] && [ -x /usr/bin/python3 ]; then
  figures=$(/usr/bin/python3 -c 'import json, sys
m = json.load(open(sys.argv[1]))
print("%.1f degrees estimation (the window as its last push reports it; %.1f for its newest slice alone) and %.1f multi-step prediction error (zero velocity %.1f)"
      % (m["est_deg"], m.get("est_newest_deg", m["est_deg"]), m["msp_deg"], m["zero_velocity_msp_deg"]))' "$held_out" 2>/dev/null) \
    || figures="the errors in its eval/metrics.json"
fi
echo "[demo] What to expect: on held-out fetal atlas weeks the model reaches $figures ($held_out_shown). Colin27, the only brain on a fresh machine, is an adult anatomy (made fetal-sized and T2-like) that it does not track: its errors below are far larger and show the pipeline end to end, not the model's accuracy. For a case it handles, run this with the fetal atlas present (../shared/data/crl-fetal-atlas or \$DPMT_ATLAS_DIR): a held-out week is tracked too."
./scripts/build.sh >/dev/null
[ -f "$model" ] || { echo "demo: model $model missing" >&2; exit 1; }
size=$(./build/dpmt info "$model" | awk '/^input/ {print $4}')
echo "[demo] model: $(rel "$model") (input ${size}x${size}); verifying it against its embedded PyTorch outputs"
./build/dpmt verify "$model" | tail -1

run_case() {  # name, description, anatomy note, simulator source arguments...
  local name="$1" desc="$2" note="$3"; shift 3
  local dir="$out/$name"
  mkdir -p "$dir"
  echo
  echo "[demo] === $desc: 10 slices + 10 future poses, speed K=$speed, seed $seed, slice 4 lost"
  (cd reference && /usr/bin/python3 -m dpmt_ref.simulate "$@" --out "$dir" --size "$size" \
     --slices 10 --horizon 10 --speed "$speed" --seed "$seed" --lost 4) | sed 's/^/[demo]   /'
  echo "[demo] tracking with the engine: dpmt track --mask (each slice centred on its brain mask)"
  ./build/dpmt track --model "$model" --input "$dir/stack.nii.gz" --mask "$dir/mask.nii.gz" \
    --output "$dir/poses.csv" --summary "$dir/track_summary.json" --horizon 10 --quiet
  local ho=()
  [ -f "$held_out" ] && ho=(--held-out "$held_out")
  (cd reference && /usr/bin/python3 -m dpmt_ref.demo_report --poses "$dir/poses.csv" \
     --truth "$dir/truth.csv" --plot "$dir/demo.png" --summary "$dir/track_summary.json" \
     --anatomy "$note" --title "$desc, speed K=$speed, seed $seed, model $(basename "$model" .dpmt)" \
     --show-relative-to "$user_dir" "${ho[@]}")
  echo "[demo] wrote $(rel "$dir")/{stack,mask}.nii.gz, poses.csv, truth.csv, track_summary.json, demo.png"
}

if [ -z "$week" ]; then
  run_case colin27 "Colin27 adult brain, fetal-sized (x0.55), T2-like contrast" \
    "Colin27 adult template (mricron-data): NOT seen in training, an adult anatomy" \
    --colin27 --contrast t2like --scale 0.55
  if [ -f "$atlas_dir/STA27.nii.gz" ]; then
    run_case week27 "fetal atlas week 27 (held out)" \
      "fetal atlas week 27: held out, NOT seen in training or model selection" --atlas-week 27
  else
    echo "[demo] (the fetal atlas is not on this machine: the held-out fetal figures above come from $(dirname "$held_out_shown"))"
  fi
else
  case "$week" in
    26|27|28|36|37) note="fetal atlas week $week: held out, NOT seen in training or model selection" ;;
    21|22|23|29|30|31|32|33|34|35) note="fetal atlas week $week: SEEN in training" ;;
    *) note="fetal atlas week $week: not seen in training (weeks 24-25 served for validation)" ;;
  esac
  run_case "week$week" "fetal atlas week $week" "$note" --atlas-week "$week"
fi
