#!/usr/bin/python3
# SPDX-License-Identifier: Apache-2.0
"""Creates the model files the C++ tests read: freshly initialised reference models converted
by the real converter (so the tests also exercise it)."""
import json
import os
import subprocess
import sys

here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(here)
out = sys.argv[1]
os.makedirs(out, exist_ok=True)
conv = [sys.executable, os.path.join(repo, "weights_converter", "dpmt_convert.py")]
small = {"input_size": 64, "channels": [8, 8, 16, 16, 32], "kernels": [7, 3, 3, 3, 3],
         "strides": [2, 1, 1, 1, 1], "paddings": ["same", "valid", "same", "same", "same"],
         "pools": [False, True, True, True, True], "hidden": 32}
variants = {
    "small": small,
    "small_hard_single": dict(small, gate_activation="hard_sigmoid", head_variant="single",
                              padding_style="torch", channels=[12, 8, 20, 16, 24], hidden=40),
    # pushes need each slice's brain mask; predictions are increments
    "small_mask": dict(small, centring="slice_mask", decoder_residual=True),
}
jobs = [("paper", "paper")]
for name, cfg in variants.items():
    p = os.path.join(out, name + ".json")
    with open(p, "w") as f:
        json.dump(cfg, f)
    jobs.append((name, p))
for name, spec in jobs:
    target = os.path.join(out, name + ".dpmt")
    subprocess.run(conv + ["--random-init", spec, "-o", target, "--seed", "7"], check=True)
# the small model with an output correction (window 10, horizon 10): each prediction's own
# coefficient 0.9, every other 0.01, so every push runs the correction's whole path
window = horizon = 10
est = [0.01] * sum(n * (n - 1) for n in range(1, window + 1))
pred = [0.9 if i == n - 1 + k else 0.01 for n in range(1, window + 1) for k in range(horizon) for i in range(n + k)]
corr = os.path.join(out, "small_corrected.correction.json")
with open(corr, "w") as f:
    json.dump({"window": window, "horizon": horizon, "estimates": est, "predictions": pred, "fit": {"test": True}}, f)
subprocess.run(conv + ["--random-init", os.path.join(out, "small.json"), "-o", os.path.join(out, "small_corrected.dpmt"),
                       "--seed", "7", "--correction", corr], check=True)
print("test models in", out)
