# SPDX-License-Identifier: Apache-2.0
"""Streaming evaluation: the one-step prediction a session makes after each push, by the number
of slices seen, through the C engine.

A scanner steers slice t + 1 from the prediction made after slice t, with t + 1 slices in the
window; the main evaluation (dpmt_ref.evaluate) scores only the full window's predictions. Here
every acquisition (the held-out protocol of dpmt_ref.evaluate: weeks, speeds K = 4..8, seeds,
mask-centred canvases) is run prefix by prefix (the window of its first t + 1 slices, as a
streaming session holds it after push t), and the error of prediction t (geodesic degrees against the true pose of slice t + 1) is reported
per prefix length t + 1 = 1 .. n_est, beside zero velocity (the estimate of slice t held).

    python3 -m dpmt_ref.streaming_eval --model ../models/dpmt-fetal64m/dpmt-fetal64m.dpmt \\
        [--model2 OTHER.dpmt] [--per-speed 32] [--precision fp32|bf16w|int8w|bf16] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from . import simulator as sim
from .evaluate import (DEFAULT_WEEKS, INIT_RANGE_DEG, MOTION_RANGE_DEG, SPEEDS, SequenceSpec, draw_batch,
                       rotation_error_deg, whiten_stack)


def prefix_errors(model_path: str, weeks=DEFAULT_WEEKS, per_speed: int = 32, seed: int = 7, n_est: int = 10,
                  precision: str = "fp32", progress: bool = True) -> dict:
    """Per prefix length p = 1 .. n_est: mean one-step error of the model and of zero velocity."""
    from . import engine
    model = engine.Model(str(model_path))
    size, fov = int(model.input_size), float(model.info["field_of_view_mm"])
    err = np.zeros((0, n_est))
    zv = np.zeros((0, n_est))
    at_push = np.zeros((0, n_est))
    t0 = time.perf_counter()
    with model.session(n_est, 1, precision=precision) as session:
        for w in weeks:
            vol = sim.atlas_volume(w)
            for k in SPEEDS:
                specs = [SequenceSpec(w, str(k), i, (seed, 0, w, k, i), k) for i in range(per_speed)]
                raw, truth = draw_batch(vol, specs, size=size, n_est=n_est, n_pred=n_est, fov_mm=fov,
                                        init_range_deg=INIT_RANGE_DEG, motion_range_deg=MOTION_RANGE_DEG,
                                        centring=model.centring)
                x = whiten_stack(raw)
                e_rows, z_rows, a_rows = [], [], []
                for j in range(len(specs)):
                    pred, est = [], []
                    for t in range(n_est):
                        # the window of the first t + 1 canvases, from zero state: what a streaming
                        # session predicts after push t (the engine's run_window equals its pushes
                        # bit for bit, Session.StreamingEqualsFullWindow)
                        e, p = session.run_window(np.ascontiguousarray(x[j, :t + 1]), 1)
                        pred.append(np.array(p[0]))
                        est.append(np.array(e[-1]))
                    pred, est = np.asarray(pred), np.asarray(est)
                    nxt = truth[j, 1:n_est + 1]
                    e_rows.append(rotation_error_deg(pred, nxt))
                    z_rows.append(rotation_error_deg(est, nxt))
                    a_rows.append(rotation_error_deg(est, truth[j, :n_est]))  # slice t as push t reports it
                err = np.vstack([err, np.asarray(e_rows)])
                zv = np.vstack([zv, np.asarray(z_rows)])
                at_push = np.vstack([at_push, np.asarray(a_rows)])
            if progress:
                print(f"[streaming_eval] week {w}: {err.shape[0]} sequences, {time.perf_counter() - t0:.0f} s",
                      file=sys.stderr, flush=True)
    m, z = err.mean(axis=0), zv.mean(axis=0)
    return {"model": str(model_path), "precision": precision, "kernels": model.info["kernels"],
            "n_sequences": int(err.shape[0]), "weeks": list(weeks),
            "osp_by_prefix_deg": [round(float(v), 2) for v in m],
            "zero_velocity_by_prefix_deg": [round(float(v), 2) for v in z],
            "osp_prefix2_over_full": round(float(m[1] / m[-1]), 3),
            "est_at_push_by_slice_deg": [round(float(v), 2) for v in at_push.mean(axis=0)],
            "est_at_push_deg": round(float(at_push.mean()), 3)}


def table(results) -> str:
    n = len(results[0]["osp_by_prefix_deg"])
    head = "| slices seen | " + " | ".join(str(p) for p in range(1, n + 1)) + " | 2 / full |"
    rows = [head, "|---|" + "---:|" * (n + 1)]
    for r in results:
        name = r["model"].rsplit("/", 1)[-1]
        rows.append(f"| {name} ({r['precision']}) | " + " | ".join(f"{v:.1f}" for v in r["osp_by_prefix_deg"])
                    + f" | {r['osp_prefix2_over_full']:.2f} |")
    rows.append("| zero velocity (first model's estimates) | " +
                " | ".join(f"{v:.1f}" for v in results[0]["zero_velocity_by_prefix_deg"]) + " | |")
    rows.append("")
    for r in results:
        by_slice = " ".join(f"{v:.1f}" for v in r["est_at_push_by_slice_deg"])
        rows.append(f"{r['model'].rsplit('/', 1)[-1]}: each slice's estimate as its own push reports it, "
                    f"mean {r['est_at_push_deg']:.2f} deg (by slice: {by_slice})")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help=".dpmt model")
    ap.add_argument("--model2", default=None, help="a second model, on the same acquisitions")
    ap.add_argument("--per-speed", type=int, default=32, help="sequences per speed and week (default 32: 800)")
    ap.add_argument("--precision", choices=["fp32", "bf16w", "int8w", "bf16"], default="fp32")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args(argv)
    if args.per_speed < 1:
        print("streaming_eval: --per-speed must be >= 1", file=sys.stderr)
        return 2
    try:
        res = [prefix_errors(m, per_speed=args.per_speed, precision=args.precision)
               for m in [args.model] + ([args.model2] if args.model2 else [])]
    except (OSError, ValueError, RuntimeError) as e:
        print(f"streaming_eval: error: {e}", file=sys.stderr)
        return 1
    print(table(res))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
