# SPDX-License-Identifier: Apache-2.0
"""Error metrics of the evaluation (reference/EVALUATION.md, "Metrics"): the geodesic rotation
error, the paper's angle-axis component MSE, |z| errors, and the summaries of a set of sequences.
"""
from __future__ import annotations

from typing import Dict, Optional

import numpy as np

from .geometry import rotvec_geodesic_deg, rotvec_mse_deg2


def rotation_error_deg(est, true) -> np.ndarray:
    """Geodesic angle (deg) between the rotations of poses (..., >=3) (angle-axis radians)."""
    est = np.asarray(est, np.float64)
    true = np.asarray(true, np.float64)
    return rotvec_geodesic_deg(est[..., :3], true[..., :3])


def component_mse_deg2(est, true) -> np.ndarray:
    """The paper's table metric per pose: mean over the 3 angle-axis components of the
    squared difference, in degrees squared (leading dims kept)."""
    est = np.asarray(est, np.float64)
    true = np.asarray(true, np.float64)
    return rotvec_mse_deg2(est[..., :3], true[..., :3], axis=-1)


def sequence_errors(est, pred, truth):
    """Per-timestep errors of one window: est (n, 4), pred (m, 4), truth (n + m, 4).

    Returns (geodesic deg (n+m,), component MSE deg^2 (n+m,), |z error| mm (n+m,))."""
    y = np.concatenate([np.asarray(est, np.float64), np.asarray(pred, np.float64)], axis=0)
    truth = np.asarray(truth, np.float64)
    if y.shape != truth.shape:
        raise ValueError(f"estimates+predictions {y.shape} do not match truth {truth.shape}")
    return rotation_error_deg(y, truth), component_mse_deg2(y, truth), np.abs(y[:, 3] - truth[:, 3])


def mean(a) -> float:
    a = np.asarray(a, np.float64)
    return float(np.mean(a)) if a.size else float("nan")


def distribution(a) -> dict:
    a = np.asarray(a, np.float64)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "max": float(np.max(a))} if a.size else {}


def model_summary(geo, mse, zerr, n_est: int) -> dict:
    """Estimation, OSP and MSP of the model from per-timestep errors (N, n_est + n_pred)."""
    e, p = slice(0, n_est), slice(n_est, None)
    geo, mse, zerr = (np.asarray(a, np.float64) for a in (geo, mse, zerr))
    return {"est_deg": mean(geo[:, e]), "est_newest_deg": mean(geo[:, n_est - 1]),
            "osp_deg": mean(geo[:, n_est]), "msp_deg": mean(geo[:, p]),
            "est_mse_deg2": mean(mse[:, e]), "osp_mse_deg2": mean(mse[:, n_est]), "msp_mse_deg2": mean(mse[:, p]),
            "z_mae_mm": mean(zerr[:, e]), "z_pred_mae_mm": mean(zerr[:, p]), "n_sequences": int(geo.shape[0])}


def predictor_summary(key: str, geo, mse) -> dict:
    """OSP and MSP of one predictor from its prediction errors (N, n_pred): `<key>_osp_deg` ..."""
    geo, mse = np.asarray(geo, np.float64), np.asarray(mse, np.float64)
    return {f"{key}_osp_deg": mean(geo[:, 0]), f"{key}_msp_deg": mean(geo),
            f"{key}_osp_mse_deg2": mean(mse[:, 0]), f"{key}_msp_mse_deg2": mean(mse)}


def summarize_all(model: tuple, predictors: Dict[str, tuple], n_est: int) -> dict:
    """The headline numbers of a set of sequences: `model` = (geo, mse, zerr) per timestep
    (N, n_est + n_pred), `predictors` = {key: (geo, mse)} per prediction step (N, n_pred)."""
    out = model_summary(*model, n_est=n_est)
    n = out.pop("n_sequences")
    for key, (g, m) in predictors.items():
        out.update(predictor_summary(key, g, m))
    out["n_sequences"] = n
    return out


def summarize(geo, mse, zerr, zv_geo, zv_mse, ar_geo, ar_mse, lin_geo=None, lin_mse=None,
              n_est: int = 10, **others: Optional[tuple]) -> dict:
    """summarize_all with the baselines by name (zero velocity, AR, and the linear extrapolator
    when given); `others`: further predictors as key=(geo, mse)."""
    predictors = {"zero_velocity": (zv_geo, zv_mse), "ar": (ar_geo, ar_mse)}
    if lin_geo is not None:
        predictors["lin"] = (lin_geo, lin_mse)
    predictors.update({k: v for k, v in others.items() if v is not None})
    return summarize_all((geo, mse, zerr), predictors, n_est)
