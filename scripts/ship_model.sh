#!/usr/bin/env bash
# Turns a training run into a shipped model: converts the checkpoint, evaluates it through the
# engine on the held-out weeks (fp32 and, where the CPU has AVX512-BF16, bf16), and writes the
# training log summary.   scripts/ship_model.sh NAME   (run dir runs/NAME, output models/NAME)
set -euo pipefail
cd "$(dirname "$0")/.."
name=${1:?usage: scripts/ship_model.sh NAME}
run=runs/$name
out=models/$name
[ -f "$run/checkpoint.pt" ] || { echo "ship_model: $run/checkpoint.pt not found" >&2; exit 1; }
./scripts/build.sh >/dev/null
/usr/bin/python3 weights_converter/dpmt_convert.py "$run/checkpoint.pt" -o "$out/$name.dpmt" \
  --notes "trained on CRL fetal atlas weeks 29-35 (Gholipour et al. 2017); see models/$name/README.md"
./build/dpmt verify "$out/$name.dpmt"
(cd reference && /usr/bin/python3 -m dpmt_ref.train_summary --run "../$run" > "../$out/training_log_summary.md")
(cd reference && /usr/bin/python3 -m dpmt_ref.evaluate --model "../$out/$name.dpmt" --out "../$out/eval")
if ./build/dpmt info "$out/$name.dpmt" | grep -q "bf16 sessions available"; then
  (cd reference && /usr/bin/python3 -m dpmt_ref.evaluate --model "../$out/$name.dpmt" --out "../$out/eval-bf16" \
     --precision bf16 --probe-per-speed 0)
fi
echo "ship_model: wrote $out/"
