# SPDX-License-Identifier: Apache-2.0
"""Predictors the model is compared with (reference/EVALUATION.md, "Baselines"), behind one
protocol: ``predict(past (n, 4)) -> (m, 4)``, fed either the engine's estimates of the window
or the true poses (how predictable the motion itself is). A new baseline is one class here and
one line in :func:`standard_predictors`.

* zero velocity: the last pose held;
* AR(2) with intercept per component, in the chart of the last pose;
* the linear extrapolator: a least-squares 10 -> 10 map fitted on simulated true trajectories
  of the training motion;
* the ridge predictor: a ridge map from the past *estimates* to the true future poses, fitted on
  the engine's own estimates of validation sequences (a stand-in for a decoder trained from
  every prefix; the steering issue's test of what better predictions would buy).
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence

import numpy as np

from . import simulator as sim
from .geometry import matrix_to_rotvec, rotvec_to_matrix

AR_ORDER = 2
LIN_FIT_TRAJECTORIES = 20000
LIN_FIT_SEED = 20261216
INIT_RANGE_DEG = 60.0
MOTION_RANGE_DEG = 30.0


class Predictor:
    """``key`` names the metrics (``<key>_osp_deg`` ...), ``label`` the report row; ``on_truth``:
    the predictor is also run on the true past poses."""
    key = ""
    label = ""
    on_truth = True

    def predict(self, past) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def info(self) -> dict:
        return {}


def chart(past) -> tuple:
    """Rotations of poses (n, 4) in the chart of the last one: q_t = log(R_t R_last^T) (n, 3),
    and R_last."""
    R = rotvec_to_matrix(np.asarray(past, np.float64)[:, :3])
    return matrix_to_rotvec(R @ R[-1].T), R[-1]


def from_chart(q, R_last) -> np.ndarray:
    """Rotation vectors of exp(q) R_last (k, 3)."""
    return matrix_to_rotvec(rotvec_to_matrix(q) @ R_last)


def linear_in_chart(A, past, z_future) -> np.ndarray:
    """(m, 4) predictions of a linear map A (m x n) on the past poses' rotations in the chart of
    the last one (shared by the three components), with the z values `z_future` (m,)."""
    q, RL = chart(past)
    out = np.empty((A.shape[0], 4))
    out[:, :3] = from_chart(A @ q, RL)
    out[:, 3] = z_future
    return out


# ------------------------------------------------------------------ zero velocity
def zero_velocity_forecast(est, horizon: int) -> np.ndarray:
    """Zero-velocity baseline: the last estimate, held for ``horizon`` steps (horizon, 4)."""
    est = np.asarray(est, np.float64)
    return np.repeat(est[-1:], horizon, axis=0)


class ZeroVelocity(Predictor):
    key, label = "zero_velocity", "zero velocity (hold last estimate)"

    def __init__(self, horizon: int):
        self.horizon = horizon

    def predict(self, past) -> np.ndarray:
        return zero_velocity_forecast(past, self.horizon)


# ------------------------------------------------------------------ AR
def fit_ar(x, order: int = AR_ORDER):
    """Least-squares AR(p) with intercept, ``x_t = c + sum_i a_i x_{t-i}``, on a 1-D
    series.  The order is reduced while there are fewer equations than unknowns.
    Rank-deficient systems (a constant series, an exact linear ramp) take the
    minimum-norm solution (singular values below 1e-10 of the largest are dropped),
    which still reproduces a ramp exactly.  Returns ``(c, a (p,))``, or None when the
    fitted recursion is explosive (companion spectral radius > 1.001) or p = 0: the
    caller then holds the last value (zero velocity)."""
    x = np.asarray(x, np.float64).reshape(-1)
    p = int(order)
    while p > 0 and len(x) - p < p + 1:
        p -= 1
    if p == 0:
        return None
    X = np.column_stack([np.ones(len(x) - p)] + [x[p - i:len(x) - i] for i in range(1, p + 1)])
    coef, *_ = np.linalg.lstsq(X, x[p:], rcond=1e-10)
    if not np.all(np.isfinite(coef)):
        return None
    c, a = float(coef[0]), coef[1:]
    comp = np.zeros((p, p))
    comp[0] = a
    comp[1:, :-1] = np.eye(p - 1)
    if np.max(np.abs(np.linalg.eigvals(comp))) > 1.001:
        return None
    return c, a


def ar_forecast(est, horizon: int, order: int = AR_ORDER) -> np.ndarray:
    """Autoregressive baseline (horizon, 4) from the window's estimates est (n, 4).

    Rotation: every estimate is expressed relative to the last one,
    ``q_t = log(R_t R_{n-1}^T)`` (angle-axis, radians; ``q_{n-1} = 0``), a chart
    centred on the current pose in which the window's motion is a small vector.
    Each of the 3 components of ``q`` gets its own AR(order) with intercept fitted by
    least squares on the n values (:func:`fit_ar`; n = 10 gives 8 equations for 3
    unknowns), the recursion runs forward from the last values, and the predictions
    map back as ``R = exp(q) R_{n-1}``.  z: the same AR on the z estimates directly.
    A component whose fit is explosive holds its last value.  A linear ramp (constant
    angular velocity about a fixed axis; z stepping by the slice gap) is extrapolated
    exactly."""
    est = np.asarray(est, np.float64)
    if est.shape[0] < 2:
        return zero_velocity_forecast(est, horizon)
    q, RL = chart(est)                                                   # (n, 3), q[-1] = 0
    series = np.column_stack([q, est[:, 3]])                            # (n, 4)
    out = np.empty((horizon, 4))
    for j in range(4):
        fit = fit_ar(series[:, j], order)
        h = list(series[:, j])
        for k in range(horizon):
            if fit is None:
                v = h[-1]
            else:
                c, a = fit
                v = c + sum(a[i] * h[-1 - i] for i in range(len(a)))
            h.append(v)
            out[k, j] = v
    out[:, :3] = from_chart(out[:, :3], RL)
    return out


class AutoRegressive(Predictor):
    key = "ar"

    def __init__(self, horizon: int, order: int = AR_ORDER):
        self.horizon, self.order = horizon, order
        self.label = f"AR({order}) per component, relative to last estimate"

    def predict(self, past) -> np.ndarray:
        return ar_forecast(past, self.horizon, self.order)


# ------------------------------------------------------------------ linear extrapolator
class LinearPredictor(Predictor):
    """The fitted linear extrapolator (``lin_*`` baselines): a least-squares linear map from
    the n past poses to the m future ones, fitted on simulated trajectories of the training
    motion (synthetic splines, K from the paper's distribution, initial rotations +-60 deg)
    with their true poses, never on test data.

    Parameterisation: rotations in the chart of the last past pose, ``q_t = log(R_t R_{n-1}^T)``
    (angle-axis, radians; ``q_{n-1} = 0``); one map ``Q_future = A Q_past`` (m x n, no
    intercept: the motion has no preferred direction) shared by the three components; the
    predictions map back as ``R = exp(q) R_{n-1}``. z: the least-squares line through the n
    past values, extrapolated."""
    key, label = "lin", "linear extrapolator fitted on training-motion trajectories"

    def __init__(self, n_est: int = 10, n_pred: int = 10, trajectories: int = LIN_FIT_TRAJECTORIES,
                 seed: int = LIN_FIT_SEED, init_range_deg: float = INIT_RANGE_DEG,
                 motion_range_deg: float = MOTION_RANGE_DEG, gap: float = sim.DEFAULT_GAP_MM):
        rng = np.random.default_rng(seed)
        T = n_est + n_pred
        past, fut = [], []
        for _ in range(trajectories):
            R, _ = sim.synthetic_motion(rng, T, None, init_range_deg, motion_range_deg)
            q = matrix_to_rotvec(R @ R[n_est - 1].T)            # (T, 3)
            past.append(q[:n_est].T)                             # (3, n)
            fut.append(q[n_est:].T)
        X = np.concatenate(past)                                 # (3N, n)
        Y = np.concatenate(fut)                                  # (3N, m)
        self.A = np.linalg.lstsq(X, Y, rcond=None)[0].T          # (m, n)
        # z: the least-squares line through the past z values, extrapolated (the true z of a
        # fixed slice plan is a ramp, so fitting on true poses would be degenerate)
        tp = np.column_stack([np.arange(n_est), np.ones(n_est)])
        tf = np.column_stack([np.arange(n_est, T), np.ones(n_pred)])
        self.Az = tf @ np.linalg.pinv(tp)                         # (m, n)
        self.n_est, self.n_pred = n_est, n_pred
        self.fit_info = {"trajectories": trajectories, "seed": seed, "speed": "paper distribution",
                         "init_range_deg": init_range_deg, "motion_range_deg": motion_range_deg}

    def predict(self, past) -> np.ndarray:
        """(n, 4) past poses -> (m, 4) predictions."""
        past = np.asarray(past, np.float64)
        if past.shape[0] != self.n_est:
            raise ValueError(f"linear predictor fitted for {self.n_est} past poses, got {past.shape[0]}")
        return linear_in_chart(self.A, past, self.Az @ past[:, 3])

    def info(self) -> dict:
        return {**self.fit_info, "parameterisation": "rotations as log(R_t R_last^T), one least-squares "
                "10 -> 10 map shared by the 3 components; z: least-squares line through the past values"}


# ------------------------------------------------------------------ ridge on the engine's estimates
RIDGE_LAMBDAS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)  # relative to the mean squared feature


class RidgePredictor(Predictor):
    """A ridge map from the n past *estimates* to the m true future poses, fitted on pairs
    (engine estimates, truth) of validation sequences, so it learns the estimates' errors as well
    as the motion (what a decoder trained from the estimates could reach, linearly).

    Rotations: the past estimates in the chart of the last one, q_t = log(R_t R_last^T) (n, 3);
    targets: the true future rotations in that chart, log(R_true R_last^T) (m, 3); one map
    (m x n) shared by the three components. z: the past estimates minus the last one, and a
    constant, mapped to the true future z minus the last estimate. The ridge weight is chosen
    from RIDGE_LAMBDAS on a held-out fifth of the fit pairs; the map is then refitted on all."""
    key, label = "ridge", "ridge map from the estimates, fitted on validation estimates"
    on_truth = False  # fitted on estimates: fed true poses it would correct errors that are not there

    def __init__(self, pasts: Sequence[np.ndarray], futures: Sequence[np.ndarray]):
        pasts = [np.asarray(p, np.float64) for p in pasts]
        futures = [np.asarray(f, np.float64) for f in futures]
        if len(pasts) < 10 or len(pasts) != len(futures):
            raise ValueError(f"ridge predictor: need at least 10 (past, future) pairs, got {len(pasts)}")
        self.n_past, self.n_pred = pasts[0].shape[0], futures[0].shape[0]
        Xr, Yr, Xz, Yz = [], [], [], []
        for p, f in zip(pasts, futures):
            q, RL = chart(p)
            Xr.append(q.T)                                                     # (3, n)
            Yr.append(matrix_to_rotvec(rotvec_to_matrix(f[:, :3]) @ RL.T).T)   # (3, m)
            Xz.append(np.append(p[:, 3] - p[-1, 3], 1.0))
            Yz.append(f[:, 3] - p[-1, 3])
        self.pairs = len(pasts)
        self.lam_r, self.A = self._fit(np.concatenate(Xr), np.concatenate(Yr), groups=3)
        self.lam_z, self.Az = self._fit(np.array(Xz), np.array(Yz), groups=1)

    @staticmethod
    def _solve(X, Y, lam):
        scale = float(np.mean(X * X)) or 1.0
        G = X.T @ X + lam * scale * len(X) * np.eye(X.shape[1])
        return np.linalg.solve(G, X.T @ Y).T                                    # (m, n)

    @classmethod
    def _fit(cls, X, Y, groups: int):
        n_pairs = len(X) // groups
        hold = np.zeros(len(X), bool)
        hold[(np.arange(len(X)) // groups) % 5 == 4] = True                    # every fifth pair
        best = None
        for lam in RIDGE_LAMBDAS:
            A = cls._solve(X[~hold], Y[~hold], lam)
            err = float(np.mean((X[hold] @ A.T - Y[hold]) ** 2)) if n_pairs >= 5 else 0.0
            if best is None or err < best[0]:
                best = (err, lam)
        return best[1], cls._solve(X, Y, best[1])

    def predict(self, past) -> np.ndarray:
        past = np.asarray(past, np.float64)
        if past.shape[0] != self.n_past:
            raise ValueError(f"ridge predictor fitted for {self.n_past} past poses, got {past.shape[0]}")
        return linear_in_chart(self.A, past, past[-1, 3] + self.Az @ np.append(past[:, 3] - past[-1, 3], 1.0))

    def info(self) -> dict:
        return {"pairs": self.pairs, "lambda_rotation": self.lam_r, "lambda_z": self.lam_z,
                "lambdas_tried": list(RIDGE_LAMBDAS),
                "parameterisation": "past estimates as log(R_t R_last^T) -> true future log(R R_last^T), one "
                                    "ridge map shared by the 3 components; z relative to the last estimate, "
                                    "with a constant"}


def standard_predictors(n_est: int, n_pred: int, ridge: Optional[RidgePredictor] = None) -> List[Predictor]:
    """The baselines of every evaluation, in report order."""
    out: List[Predictor] = [ZeroVelocity(n_pred), AutoRegressive(n_pred), LinearPredictor(n_est, n_pred)]
    if ridge is not None:
        out.append(ridge)
    return out


def predictor_infos(predictors: Sequence[Predictor]) -> Dict[str, dict]:
    return {p.key: {"label": p.label, "on_truth": p.on_truth, **p.info()} for p in predictors}
