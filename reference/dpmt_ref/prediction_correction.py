# SPDX-License-Identifier: Apache-2.0
"""The prediction correction (docs/DESIGN.md, "Prediction correction"): a ridge map, fitted on the
engine's own outputs of validation acquisitions, from the window's estimates and the decoder's
predictions to the true coming rotations. The engine applies it to every push's predictions
(schema ``PredictionCorrection``); this module fits it, and :func:`apply` is its reference.

For a window of n slices and prediction k, every rotation is taken into the chart of the newest
estimate R: q_i = log(R_i R^T) (the other n - 1 estimates) and p_j = log(P_j R^T) (the decoder's
predictions j = 0..k, so any shorter horizon can be corrected too); the corrected rotation is
exp(sum a_i q_i + sum b_j p_j) R, one map shared by the three components. z is left alone.

Fitted on the windows of the evaluation's ridge baseline (validation weeks 24-25, seed rule mode 2,
the protocol's speeds K = 4..8), every prefix n = 1..W of each: per (n, k) the ridge weight is chosen
on every fifth acquisition, then the map is refitted on all of them.

    cd reference && python3 -m dpmt_ref.prediction_correction --model M.dpmt --out corr.json
    python3 ../weights_converter/dpmt_convert.py CHECKPOINT -o M.dpmt --prediction-correction corr.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Sequence

import numpy as np

from .baselines import RIDGE_LAMBDAS
from .geometry import matrix_to_rotvec, rotvec_to_matrix
from .metrics import rotation_error_deg
from .protocol import N_EST, N_PRED, RIDGE_FIT_PER_SPEED, RIDGE_FIT_WEEKS, SPEEDS, Protocol, _volumes

PROG = "dpmt-prediction-correction"


def offset(n: int, k: int, horizon: int) -> int:
    """Where the map of prediction k in a window of n slices starts (the engine's
    PredictionCorrectionW::offset)."""
    a, m = n - 1, horizon
    return m * a * (a + 1) // 2 + a * m * (m - 1) // 2 + k * n + k * (k - 1) // 2


def size(window: int, horizon: int) -> int:
    return offset(window + 1, 0, horizon)


def chart(est, pred):
    """(q (n-1, 3), p (m, 3), R): the window's other estimates and the predictions in the chart of
    the newest estimate's rotation R."""
    est, pred = np.asarray(est, np.float64), np.asarray(pred, np.float64)
    R = rotvec_to_matrix(est[-1, :3])
    q = matrix_to_rotvec(rotvec_to_matrix(est[:-1, :3]) @ R.T) if len(est) > 1 else np.zeros((0, 3))
    return q, matrix_to_rotvec(rotvec_to_matrix(pred[:, :3]) @ R.T), R


def apply(corr: dict, est, pred) -> np.ndarray:
    """The corrected predictions (m, 4) of a window's estimates (n, 4) and the decoder's
    predictions (m, 4): the engine's correct_predictions, in float64."""
    pred = np.array(pred, np.float64)
    n, W, M = len(est), int(corr["window"]), int(corr["horizon"])
    if not 1 <= n <= W:
        return pred
    coef = np.asarray(corr["coefficients"], np.float64)
    q, p, R = chart(est, pred)
    for k in range(min(len(pred), M)):
        a = coef[offset(n, k, M):offset(n, k, M) + n + k]
        v = a[:n - 1] @ q + a[n - 1:] @ p[:k + 1]
        pred[k, :3] = matrix_to_rotvec(rotvec_to_matrix(v) @ R)
    return pred


def collect(model_path, weeks: Sequence[int] = RIDGE_FIT_WEEKS, per_speed: int = RIDGE_FIT_PER_SPEED,
            seed: int = 7, n_est: int = N_EST, n_pred: int = N_PRED, atlas_dir=None, progress: bool = True):
    """The engine's raw outputs of every prefix of the validation windows: {n: (est (N, n, 4),
    pred (N, m, 4))} and the truth (N, n_est + n_pred, 4)."""
    from . import engine
    model = engine.Model(str(model_path))
    proto = Protocol(weeks=weeks, per_speed=per_speed, probe_n=0, seed=seed,
                     groups=[(str(k), k, None, k) for k in SPEEDS], mode_tag=2, n_est=n_est, n_pred=n_pred)
    volumes = _volumes(list(weeks), atlas_dir)
    out = {n: ([], []) for n in range(1, n_est + 1)}
    truths = []
    t0 = time.perf_counter()
    with model.session(n_est, n_pred, raw_predictions=True) as session:
        for vol, traj, specs in proto.batches(volumes):
            inputs, truth = proto.inputs(model, vol, traj, specs)
            for j in range(len(specs)):
                for n in range(1, n_est + 1):
                    e, p = session.run_window(np.ascontiguousarray(inputs[j, :n]), n_pred)
                    out[n][0].append(np.array(e))
                    out[n][1].append(np.array(p))
                truths.append(truth[j])
            if progress:
                print(f"[{PROG}] {len(truths)}/{len(weeks) * len(SPEEDS) * per_speed} validation windows, "
                      f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    model.close()
    return {n: (np.asarray(e), np.asarray(p)) for n, (e, p) in out.items()}, np.asarray(truths)


def _solve(X, Y, lam):
    scale = float(np.mean(X * X)) or 1.0
    return np.linalg.solve(X.T @ X + lam * scale * len(X) * np.eye(X.shape[1]), X.T @ Y)


def fit(windows: dict, truth: np.ndarray, horizon: int = N_PRED, lambdas=RIDGE_LAMBDAS) -> dict:
    """The correction (window, horizon, coefficients, fit) from collect()'s outputs. The fit
    record holds, per window length, the one-step and mean error of the decoder and of the
    correction on the held-out fifth (fitted on the other four fifths)."""
    W = max(windows)
    coef = np.zeros(size(W, horizon))
    per_window = []
    for n in range(1, W + 1):
        est, pred = windows[n]
        N = len(est)
        charts = [chart(e, p) for e, p in zip(est, pred)]
        q = np.array([c[0] for c in charts]).reshape(N, n - 1, 3)
        p = np.array([c[1] for c in charts])
        R = np.array([c[2] for c in charts])
        target = np.array([matrix_to_rotvec(rotvec_to_matrix(t[n:n + horizon, :3]) @ Rj.T)
                           for t, Rj in zip(truth, R)])                                  # (N, m, 3)
        hold = np.arange(N) % 5 == 4
        held = np.empty((int(hold.sum()), horizon, 3))
        for k in range(horizon):
            X = np.concatenate([q, p[:, :k + 1]], axis=1).transpose(0, 2, 1)         # (N, 3, n + k)
            Y = target[:, k]                                                          # (N, 3)
            best = None
            for lam in lambdas:
                a = _solve(X[~hold].reshape(-1, n + k), Y[~hold].reshape(-1), lam)
                err = float(np.mean((X[hold] @ a - Y[hold]) ** 2))
                if best is None or err < best[0]:
                    best = (err, lam, a)
            held[:, k] = X[hold] @ best[2]
            o = offset(n, k, horizon)
            coef[o:o + n + k] = _solve(X.reshape(-1, n + k), Y.reshape(-1), best[1])
        # the held-out fifth's errors, decoder against correction (the four-fifths fit)
        true_rot = truth[hold, n:n + horizon, :3]
        corrected = np.array([matrix_to_rotvec(rotvec_to_matrix(h) @ Rj) for h, Rj in zip(held, R[hold])])
        e_dec = np.array([rotation_error_deg(a, b) for a, b in zip(pred[hold], true_rot)])
        e_cor = np.array([rotation_error_deg(a, b) for a, b in zip(corrected, true_rot)])
        per_window.append({"window": n, "decoder_osp_deg": round(float(e_dec[:, 0].mean()), 3),
                           "corrected_osp_deg": round(float(e_cor[:, 0].mean()), 3),
                           "decoder_mean_deg": round(float(e_dec.mean()), 3),
                           "corrected_mean_deg": round(float(e_cor.mean()), 3)})
    if not np.all(np.isfinite(coef)) or np.max(np.abs(coef)) > 1000.0:
        raise ValueError("the fitted correction has coefficients beyond +-1000 (a degenerate fit)")
    return {"window": W, "horizon": horizon, "coefficients": [float(c) for c in coef],
            "fit": {"acquisitions": int(len(truth)), "lambdas_tried": list(lambdas),
                    "held_out_fifth": per_window}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help=".dpmt model (its decoder's own predictions are corrected)")
    ap.add_argument("--out", required=True, help="correction JSON for dpmt_convert.py --prediction-correction")
    ap.add_argument("--weeks", type=int, nargs="+", default=list(RIDGE_FIT_WEEKS),
                    help="validation atlas weeks (never the held-out 26-28, 36-37)")
    ap.add_argument("--per-speed", type=int, default=RIDGE_FIT_PER_SPEED, help="acquisitions per speed and week")
    ap.add_argument("--atlas-dir", default=None, help="CRL atlas directory (default $DPMT_ATLAS_DIR)")
    args = ap.parse_args(argv)
    if set(args.weeks) & {26, 27, 28, 36, 37}:
        print(f"{PROG}: error: weeks {sorted(set(args.weeks) & {26, 27, 28, 36, 37})} are held out for "
              f"evaluation", file=sys.stderr)
        return 2
    if args.per_speed < 5:
        print(f"{PROG}: error: --per-speed must be at least 5", file=sys.stderr)
        return 2
    try:
        windows, truth = collect(args.model, args.weeks, args.per_speed, atlas_dir=args.atlas_dir)
        corr = fit(windows, truth)
    except Exception as e:  # engine, atlas and fit errors all end the run with a message
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    corr["fit"].update({"model": os.path.basename(args.model), "weeks": args.weeks, "per_speed": args.per_speed})
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(corr, f, indent=1)
    os.replace(tmp, args.out)
    for r in corr["fit"]["held_out_fifth"]:
        print(f"window {r['window']:2d}: one-step {r['decoder_osp_deg']:.2f} -> {r['corrected_osp_deg']:.2f} deg, "
              f"mean of {corr['horizon']} {r['decoder_mean_deg']:.2f} -> {r['corrected_mean_deg']:.2f} deg")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
