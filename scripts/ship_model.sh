#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Turns a training run into a shipped model: converts the checkpoint, fits its output
# correction on the validation weeks (stored in the model file), evaluates it through the
# engine on the held-out weeks (fp32; int8w, the int8-stored decoder matrices; bf16 where the CPU
# has AVX512-BF16; physical slices at 1 mm and 0.5 mm pixels resampled by the engine), writes the training log summary, and keeps
# the checkpoint (model, optimiser, RNG, progress) so training can continue in a later session.
#   scripts/ship_model.sh NAME   (run dir runs/NAME, output models/NAME)
set -euo pipefail
cd "$(dirname "$0")/.."
name=${1:?usage: scripts/ship_model.sh NAME}
run=runs/$name
out=models/$name
[ -f "$run/checkpoint.pt" ] || { echo "ship_model: $run/checkpoint.pt not found" >&2; exit 1; }
./scripts/build.sh >/dev/null
weeks=$(/usr/bin/python3 -c "import json,sys; c=json.load(open(sys.argv[1])); print(' '.join(map(str, c.get('train', {}).get('weeks', [29,30,31,32,33,34,35]))))" "$out/train_config.json")
echo "ship_model: converting $run/checkpoint.pt (trained on atlas weeks $weeks)"
notes="trained on CRL fetal atlas weeks $weeks (Gholipour et al. 2017); see models/$name/README.md"
# the network alone first (kept in the run directory): the output correction is fitted on its
# outputs of validation weeks (never the held-out ones), then stored in the model file beside the
# same weights; eval-network/ is the network's own held-out evaluation, for comparison
/usr/bin/python3 weights_converter/dpmt_convert.py "$run/checkpoint.pt" -o "$run/network.dpmt" --notes "$notes"
echo "ship_model: fitting the output correction on the validation weeks"
(cd reference && /usr/bin/python3 -m dpmt_ref.correction --model "../$run/network.dpmt" --out "../$out/correction.json")
/usr/bin/python3 weights_converter/dpmt_convert.py "$run/checkpoint.pt" -o "$out/$name.dpmt" --notes "$notes" \
  --correction "$out/correction.json"
./build/dpmt verify "$out/$name.dpmt"
cp "$run/checkpoint.pt" "$out/checkpoint.pt.tmp" && mv "$out/checkpoint.pt.tmp" "$out/checkpoint.pt"
cp "$run/log.jsonl" "$out/training_log.jsonl"
(cd reference && /usr/bin/python3 -m dpmt_ref.train_summary --run "../$run" > "../$out/training_log_summary.md")
ev() { (cd reference && /usr/bin/python3 -m dpmt_ref.evaluate --model "../$out/$name.dpmt" --force "$@"); }
ev --out "../$out/eval"
(cd reference && /usr/bin/python3 -m dpmt_ref.evaluate --model "../$run/network.dpmt" --force --out "../$out/eval-network")
ev --out "../$out/eval-1mm" --input-pixel-mm 1.0 --probe-per-speed 0
ev --out "../$out/eval-0.5mm" --input-pixel-mm 0.5 --probe-per-speed 0
# recorded head motion (real fMRI MCFLIRT parameters from Debian's python3-nipype, scaled to a
# 30-degree peak; fetched, never committed): 160 sequences per held-out week
traj=$(realpath -m out/trajectories)
(cd reference && /usr/bin/python3 -m dpmt_ref.recorded_motion --out "$traj")
ev --out "../$out/eval-recorded" --trajectories "$traj" --per-speed 160 --probe-per-speed 0
# int8-stored decoder matrices (any CPU): its accuracy cost, synthetic and recorded
ev --out "../$out/eval-int8w" --precision int8w --probe-per-speed 0
ev --out "../$out/eval-int8w-recorded" --precision int8w --trajectories "$traj" --per-speed 160 --probe-per-speed 0
if ./build/dpmt info "$out/$name.dpmt" | grep -q "bf16 sessions available"; then
  ev --out "../$out/eval-bf16" --precision bf16 --probe-per-speed 0
fi
echo "ship_model: wrote $out/"
