# SPDX-License-Identifier: Apache-2.0
"""The output correction (docs/DESIGN.md, "Output correction"): linear maps, fitted on the engine's
own outputs of validation acquisitions, from the network's estimates and predictions of a window
to the true rotations. The engine applies them to every push's outputs (schema ``Correction``);
this module fits them, and :func:`apply` is their reference.

The network's encoder is causal: the estimate of slice i has seen slices 0..i only. The maps use
the whole window. For a window of n slices:

* estimate i, in its own chart: exp(sum_{j != i} a_j log(E_j E_i^T)) E_i (a = 0 leaves it as is);
* prediction k, in the chart of the newest estimate E: exp(sum_{i < n-1} b_i log(E_i E^T) +
  sum_{j <= k} c_j log(P_j E^T)) E, so any shorter horizon can be corrected too.

One map per (n, i) and (n, k), shared by the three rotation components; z is left alone. Each is a
ridge fit regularised towards leaving the output as it is, with the ridge weight chosen by
leave-one-week-out validation, and it is kept only where it lowers the mean error on every
left-out week; a map that does not is the identity. Fitted on the windows of the evaluation's
ridge baseline (validation weeks 24-25, seed rule mode 2, speeds K = 4..8), every prefix
n = 1..W of each.

    cd reference && python3 -m dpmt_ref.correction --model M.dpmt --out correction.json
    python3 ../weights_converter/dpmt_convert.py CHECKPOINT -o M.dpmt --correction correction.json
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
from .metrics import rotvec_geodesic_deg
from .protocol import DEFAULT_WEEKS as HELD_OUT_WEEKS, MOTION_RANGE_DEG, N_EST, N_PRED, RIDGE_FIT_PER_SPEED, RIDGE_FIT_WEEKS, SPEEDS, Protocol, _volumes

PROG = "dpmt-correction"


def est_offset(n: int, i: int) -> int:
    """Where the map of estimate i in a window of n slices starts (CorrectionW::est_offset)."""
    return sum(m * (m - 1) for m in range(1, n)) + i * (n - 1)


def pred_offset(n: int, k: int, horizon: int) -> int:
    """Where the map of prediction k in a window of n slices starts (CorrectionW::pred_offset)."""
    return sum(m + j for m in range(1, n) for j in range(horizon)) + sum(n + j for j in range(k))


def sizes(window: int, horizon: int) -> tuple:
    """Coefficients of a correction (schema Correction): (estimate floats, prediction floats)."""
    return est_offset(window + 1, 0), pred_offset(window + 1, 0, horizon)


def log_chart(rotvecs, R) -> np.ndarray:
    """log(R_t R^T) of rotation vectors (..., 3) in the chart of the rotation matrices R (3, 3)
    or (..., 3, 3), broadcast; an empty input gives an empty output."""
    r = np.asarray(rotvecs, np.float64)
    return matrix_to_rotvec(rotvec_to_matrix(r) @ np.swapaxes(R, -1, -2)) if r.size else np.zeros(r.shape)


def apply(corr: dict, est, pred):
    """The corrected (estimates (n, 4), predictions (m, 4)) of a window's network outputs: the
    engine's correct_outputs, in float64 (the engine leaves a window that holds a lost slice
    as the network made it)."""
    est, pred = np.array(est, np.float64), np.array(pred, np.float64)
    n, W, M = len(est), int(corr["window"]), int(corr["horizon"])
    if not 1 <= n <= W:
        return est, pred
    a_all, b_all = np.asarray(corr["estimates"], np.float64), np.asarray(corr["predictions"], np.float64)
    E = rotvec_to_matrix(est[:, :3])
    out_e, out_p = est.copy(), pred.copy()
    q, p = log_chart(est[:-1, :3], E[-1]), log_chart(pred[:, :3], E[-1])
    for k in range(min(len(pred), M)):
        b = b_all[pred_offset(n, k, M):pred_offset(n, k, M) + n + k]
        out_p[k, :3] = matrix_to_rotvec(rotvec_to_matrix(b[:n - 1] @ q + b[n - 1:] @ p[:k + 1]) @ E[-1])
    for i in range(n):
        a = a_all[est_offset(n, i):est_offset(n, i) + n - 1]
        others = [j for j in range(n) if j != i]
        v = a @ log_chart(est[others, :3], E[i])
        out_e[i, :3] = matrix_to_rotvec(rotvec_to_matrix(v) @ E[i])
    return out_e, out_p


# ------------------------------------------------------------------ fitting
#: slow motion like the trainer's (train.slow_motion_fraction: the spline's control values scaled by
#: U(0, 1)), as four fixed fractions of the full range; a map is kept only where it helps both the
#: full-range and the slow windows (a correction must not make slow motion worse)
SLOW_FRACTIONS = (0.125, 0.375, 0.625, 0.875)
SLOW_PER_SPEED = 16  # per fraction, speed and week: as many slow windows as full-range ones (640 each)


def fitting_protocols(weeks, per_speed: int, slow_per_speed: int, seed: int, n_est: int, n_pred: int):
    """The fitting windows: the evaluation ridge baseline's (the protocol's speeds at the full
    motion range, seed rule mode 2) and, like the trainer's, slow ones (the same speeds with the
    motion range scaled by SLOW_FRACTIONS, their own seed keys)."""
    base = dict(weeks=weeks, probe_n=0, seed=seed, mode_tag=2, n_est=n_est, n_pred=n_pred)
    out = [Protocol(per_speed=per_speed, groups=[(str(k), k, None, k) for k in SPEEDS], **base)]
    for f, frac in enumerate(SLOW_FRACTIONS if slow_per_speed > 0 else ()):
        out.append(Protocol(per_speed=slow_per_speed, motion_range_deg=MOTION_RANGE_DEG * frac,
                            groups=[(f"slow{frac:g}-{k}", k, None, 100 * (f + 1) + k) for k in SPEEDS], **base))
    return out


def collect(model_path, weeks: Sequence[int] = RIDGE_FIT_WEEKS, per_speed: int = RIDGE_FIT_PER_SPEED,
            slow_per_speed: int = SLOW_PER_SPEED, seed: int = 7, n_est: int = N_EST, n_pred: int = N_PRED,
            atlas_dir=None, progress: bool = True):
    """The engine's raw outputs of every prefix of the fitting windows: ({n: (est (N, n, 4),
    pred (N, m, 4))}, truth (N, n_est + n_pred, 4), week of each acquisition (N,), its motion
    regime (N,): 0 full range, 1 slow)."""
    from . import engine
    model = engine.Model(str(model_path))
    protocols = fitting_protocols(weeks, per_speed, slow_per_speed, seed, n_est, n_pred)
    volumes = _volumes(list(weeks), atlas_dir)
    out = {n: ([], []) for n in range(1, n_est + 1)}
    truths, groups, regimes = [], [], []
    t0 = time.perf_counter()
    total = sum(len(weeks) * len(p.groups) * p.per_speed for p in protocols)
    with model.session(n_est, n_pred, raw_outputs=True) as session:
        for regime, proto in enumerate(protocols):
            for vol, traj, specs in proto.batches(volumes):
                inputs, truth = proto.inputs(model, vol, traj, specs)
                for j, spec in enumerate(specs):
                    for n in range(1, n_est + 1):
                        e, p = session.run_window(np.ascontiguousarray(inputs[j, :n]), n_pred)
                        out[n][0].append(np.array(e))
                        out[n][1].append(np.array(p))
                    truths.append(truth[j])
                    groups.append(spec.week)
                    regimes.append(min(regime, 1))
                if progress:
                    print(f"[{PROG}] {len(truths)}/{total} validation windows, {time.perf_counter() - t0:.0f} s",
                          file=sys.stderr, flush=True)
    model.close()
    return ({n: (np.asarray(e), np.asarray(p)) for n, (e, p) in out.items()}, np.asarray(truths),
            np.asarray(groups), np.asarray(regimes))


def _ridge(X, Y, a0, lam):
    """argmin |X a - Y|^2 + lam s N |a - a0|^2 over rows X (N, f), s the mean squared feature."""
    scale = float(np.mean(X * X)) or 1.0
    L = lam * scale * len(X)
    return np.linalg.solve(X.T @ X + L * np.eye(X.shape[1]), X.T @ Y + L * a0)


def fit_map(X, Y, a0, folds, regimes=None, lambdas=RIDGE_LAMBDAS):
    """One map: X (N, 3, f) features, Y (N, 3) the true rotation in the same chart, a0 the
    identity; `regimes` (N,) labels the motion regimes (None: one). Each fold is left out in
    turn and scored per regime. Returns (coefficients, chosen lambda or None for the identity,
    per (fold, regime) errors (identity, fitted) in degrees): the map is kept only where it
    lowers the error in every left-out fold and every regime."""
    if X.shape[2] == 0:
        return a0, None, []
    regimes = np.zeros(len(X), int) if regimes is None else np.asarray(regimes)
    best = None
    for lam in lambdas:
        errs = []
        for g in np.unique(folds):
            tr = folds != g
            a = _ridge(X[tr].reshape(-1, X.shape[2]), Y[tr].reshape(-1), a0, lam)
            for r in np.unique(regimes):
                ho = (folds == g) & (regimes == r)
                errs.append((float(rotvec_geodesic_deg(X[ho] @ a0, Y[ho]).mean()),
                             float(rotvec_geodesic_deg(X[ho] @ a, Y[ho]).mean())))
        score = float(np.mean([e[1] for e in errs]))
        if best is None or score < best[0]:
            best = (score, lam, errs)
    _, lam, errs = best
    if not all(fitted < ident for ident, fitted in errs):
        return a0, None, errs
    return _ridge(X.reshape(-1, X.shape[2]), Y.reshape(-1), a0, lam), lam, errs


def _folds(groups) -> np.ndarray:
    """Leave-one-week-out folds; a single week is split into five interleaved folds."""
    groups = np.asarray(groups)
    return groups if len(np.unique(groups)) > 1 else np.arange(len(groups)) % 5


def fit(windows: dict, truth: np.ndarray, groups, horizon: int = N_PRED, lambdas=RIDGE_LAMBDAS,
        regimes=None) -> dict:
    """The correction (window, horizon, estimates, predictions, fit) from collect()'s outputs.
    The fit record holds, per window length, the left-out weeks' mean error of the network's
    outputs and of the kept maps, and which maps were kept."""
    W, folds = max(windows), _folds(groups)
    est_c = np.zeros(est_offset(W + 1, 0))
    pred_c = np.zeros(pred_offset(W + 1, 0, horizon))
    record = []
    for n in range(1, W + 1):
        est, pred = windows[n]
        E = rotvec_to_matrix(est[:, :, :3])                                           # (N, n, 3, 3)
        row = {"window": n, "estimates_kept": 0, "predictions_kept": 0}
        e_id, e_fit = [], []
        for i in range(n if n > 1 else 0):   # a one-slice window has no other estimates to map
            others = [j for j in range(n) if j != i]
            X = log_chart(est[:, others, :3], E[:, i:i + 1]).transpose(0, 2, 1)      # (N, 3, n-1)
            Y = log_chart(truth[:, i, :3], E[:, i])                                    # (N, 3)
            a, lam, errs = fit_map(X, Y, np.zeros(n - 1), folds, regimes, lambdas)
            est_c[est_offset(n, i):est_offset(n, i) + n - 1] = a
            row["estimates_kept"] += lam is not None
            e_id.append(np.mean([e[0] for e in errs]))
            e_fit.append(np.mean([e[1] if lam is not None else e[0] for e in errs]))
        newest = E[:, n - 1:n]
        q = log_chart(est[:, :n - 1, :3], newest)                                      # (N, n-1, 3)
        p = log_chart(pred[:, :, :3], newest)                                          # (N, m, 3)
        p_id, p_fit = [], []
        for k in range(horizon):
            X = np.concatenate([q, p[:, :k + 1]], axis=1).transpose(0, 2, 1)         # (N, 3, n+k)
            Y = log_chart(truth[:, n + k, :3], newest[:, 0])
            a0 = np.zeros(n + k)
            a0[n - 1 + k] = 1.0
            a, lam, errs = fit_map(X, Y, a0, folds, regimes, lambdas)
            pred_c[pred_offset(n, k, horizon):pred_offset(n, k, horizon) + n + k] = a
            row["predictions_kept"] += lam is not None
            p_id.append(np.mean([e[0] for e in errs]))
            p_fit.append(np.mean([e[1] if lam is not None else e[0] for e in errs]))
        row.update({"estimate_deg": _r(np.mean(e_id)) if e_id else None,
                    "estimate_corrected_deg": _r(np.mean(e_fit)) if e_id else None,
                    "one_step_deg": _r(p_id[0]), "one_step_corrected_deg": _r(p_fit[0]),
                    "prediction_deg": _r(np.mean(p_id)), "prediction_corrected_deg": _r(np.mean(p_fit))})
        record.append(row)
    for c in (est_c, pred_c):
        if not np.all(np.isfinite(c)) or np.max(np.abs(c), initial=0.0) > 1000.0:
            raise ValueError("the fitted correction has coefficients beyond +-1000 (a degenerate fit)")
    return {"window": W, "horizon": horizon, "estimates": est_c.tolist(), "predictions": pred_c.tolist(),
            "fit": {"acquisitions": int(len(truth)), "folds": "leave one week out" if len(np.unique(groups)) > 1
                    else "five interleaved", "lambdas_tried": list(lambdas), "left_out_weeks": record}}


def _r(x) -> float:
    return round(float(x), 3)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help=".dpmt model (the network's own outputs are corrected)")
    ap.add_argument("--out", required=True, help="correction JSON for dpmt_convert.py --correction")
    ap.add_argument("--weeks", type=int, nargs="+", default=list(RIDGE_FIT_WEEKS),
                    help="validation atlas weeks (never the held-out ones)")
    ap.add_argument("--per-speed", type=int, default=RIDGE_FIT_PER_SPEED, help="acquisitions per speed and week")
    ap.add_argument("--slow-per-speed", type=int, default=SLOW_PER_SPEED,
                    help="slow acquisitions per motion fraction, speed and week (0: none)")
    ap.add_argument("--atlas-dir", default=None, help="CRL atlas directory (default $DPMT_ATLAS_DIR)")
    args = ap.parse_args(argv)
    if set(args.weeks) & set(HELD_OUT_WEEKS):
        print(f"{PROG}: error: weeks {sorted(set(args.weeks) & set(HELD_OUT_WEEKS))} are held out for evaluation",
              file=sys.stderr)
        return 2
    if args.per_speed < 5 or args.slow_per_speed < 0:
        print(f"{PROG}: error: --per-speed must be at least 5 and --slow-per-speed at least 0", file=sys.stderr)
        return 2
    try:
        windows, truth, groups, regimes = collect(args.model, args.weeks, args.per_speed, args.slow_per_speed,
                                                  atlas_dir=args.atlas_dir)
        corr = fit(windows, truth, groups, regimes=regimes)
    except Exception as e:  # engine, atlas and fit errors all end the run with a message
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    corr["fit"].update({"model": os.path.basename(args.model), "weeks": args.weeks, "per_speed": args.per_speed,
                        "slow_per_speed": args.slow_per_speed, "slow_fractions": list(SLOW_FRACTIONS)})
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(corr, f, indent=1)
    os.replace(tmp, args.out)
    print("left-out weeks, network -> corrected (deg):")
    for r in corr["fit"]["left_out_weeks"]:
        est = (f"estimates {r['estimate_deg']:.2f} -> {r['estimate_corrected_deg']:.2f} "
               f"({r['estimates_kept']}/{r['window']} maps)" if r["window"] > 1 else "estimates (none to map)")
        print(f"window {r['window']:2d}: {est}; one-step {r['one_step_deg']:.2f} -> {r['one_step_corrected_deg']:.2f}, "
              f"all {corr['horizon']} {r['prediction_deg']:.2f} -> {r['prediction_corrected_deg']:.2f} "
              f"({r['predictions_kept']}/{corr['horizon']} maps)")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
