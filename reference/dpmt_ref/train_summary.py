# SPDX-License-Identifier: Apache-2.0
"""Summarises a training run's log.jsonl and checkpoint as markdown.

    /usr/bin/python3 -m dpmt_ref.train_summary --run ../runs/NAME > ../models/NAME/training_log_summary.md
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="run directory (log.jsonl, checkpoint.pt)")
    args = ap.parse_args(argv)
    log = os.path.join(args.run, "log.jsonl")
    ck_path = os.path.join(args.run, "checkpoint.pt")
    if not os.path.exists(log) or not os.path.exists(ck_path):
        print(f"train_summary: error: {args.run} lacks log.jsonl or checkpoint.pt", file=sys.stderr)
        return 1
    steps, vals = [], []
    with open(log) as f:
        for line in f:
            rec = json.loads(line)
            (vals if "val" in rec else steps).append(rec.get("val", rec))
    ck = torch.load(ck_path, map_location="cpu")
    st = ck["state"]
    train = ck["training_config"]["train"]
    print("# Training log summary\n")
    print(f"- sequences seen: {st['seen']:,} of a {train['total_sequences']:,}-sequence schedule "
          f"(batch {train['batch']}, {train['optimizer']}, lr {train['lr']:g} cosine to {train['lr_min']:g}"
          + (f"; restarted at {int(train['restart_at']):,} sequences from "
             f"{float(train.get('restart_lr') or train['lr']):g}" if int(train.get('restart_at', 0)) > 0 else "")
          + ")")
    print(f"- training time: {st['elapsed_s'] / 60:.1f} minutes of optimisation steps on "
          f"{train['threads']} CPU threads (wall time a little longer: validation, checkpoints)")
    if steps:
        rates = [s["seq_per_s"] for s in steps]
        print(f"- throughput: median {sorted(rates)[len(rates) // 2]:.1f} sequences/s "
              f"(min {min(rates):.1f}, max {max(rates):.1f})")
        last = steps[-1]
        print(f"- last logged step: loss est {last['loss_est']:.4f}, loss pred {last['loss_pred']:.4f}, "
              f"lr {last['lr']:.2e}, initial-rotation range +-{last['init_range']:.0f} deg, K <= {last['speed_max']}")
    recipe = [f"bf16 autocast {'on' if train.get('amp_bf16') else 'off'}",
              f"aux per-slice loss weight {train.get('aux_loss_weight', 0)}",
              f"rotation loss {train.get('rot_loss', 'mse')}" + (f" (geodesic from {train['geodesic_from']:,} sequences)" if train.get('geodesic_from') is not None else ""),
              "augmentation " + ", ".join(f"{k[4:]} {train[k]}" for k in
                                          ("aug_scale", "aug_gamma", "aug_bias", "aug_remap", "aug_noise")
                                          if train.get(k)) if any(train.get(k) for k in
                                          ("aug_scale", "aug_gamma", "aug_bias", "aug_remap", "aug_noise")) else "no augmentation"]
    model = ck.get("config", {})
    recipe.append(f"decoder {'residual' if model.get('decoder_residual') else 'absolute'}, centring "
                  f"{model.get('centring', 'brain_centre')}")
    print("- recipe: " + "; ".join(recipe))
    if steps and steps[-1].get("loss_aux") is not None:
        print(f"- last auxiliary per-slice loss {steps[-1]['loss_aux']:.4f}")
    if train.get("volumes"):
        names = lambda vs: ", ".join(os.path.basename(v["image"]) for v in vs)  # noqa: E731
        print(f"- training volumes of your own: {names(train['volumes'])}; validation volumes "
              f"{names(train['val_volumes'])} ({train['val_sequences']} fixed sequences at +-60 deg)\n")
        print("## Validation during training (PyTorch, validation volumes)\n")
    else:
        print(f"- training weeks {train['weeks']}; validation weeks {train['val_weeks']} "
              f"({train['val_sequences']} fixed sequences at +-60 deg); test weeks never used\n")
        print("## Validation during training (PyTorch, weeks " + ", ".join(map(str, train["val_weeks"])) + ")\n")
    print("| sequences | minutes | estimation deg | one-step deg | multi-step deg | z MAE mm |")
    print("|---:|---:|---:|---:|---:|---:|")
    for v in vals:
        print(f"| {v['seen']:,} | {v['minutes']} | {v['est_deg']:.2f} | {v['osp_deg']:.2f} | "
              f"{v['msp_deg']:.2f} | {v['z_mae_mm']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
