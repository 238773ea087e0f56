"""Evaluate a .dpmt model through the C engine on held-out simulated acquisitions.

    cd reference && /usr/bin/python3 -m dpmt_ref.evaluate --model M.dpmt --out DIR \
        [--weeks 26 27 28 36 37] [--per-speed 32] [--probe-per-speed 8] [--seed 7] \
        [--trajectories DIR] [--amplitude A] [--quick]

Every network input goes through the C engine (``engine.Model`` ->
``Session.run_window``), never through PyTorch.  See reference/EVALUATION.md for the
protocol, metric definitions and the baselines; in short:

* Main set: for every held-out atlas week and every speed K = 4..8, ``per_speed``
  synthetic sequences (10 estimation + 10 prediction timesteps, no lost slice), each
  drawn from its own generator ``default_rng([seed, 0, week, K, i])`` so any subset
  (``--quick``, the probe) is the same sequences as the full run.
* Trajectory mode (``--trajectories DIR``): recorded motion from every ``*.csv`` in DIR
  instead of splines; per week and file, ``per_speed`` random start rows and initial
  rotations from ``default_rng([seed, 1, week, crc32(file name), i])``; "per speed" then
  means per file.
* Metrics: rotation error as the geodesic angle (primary) and as the paper's angle-axis
  component MSE (deg^2); estimation = mean over the 10 estimation timesteps, OSP = first
  prediction, MSP = mean over the 10 predictions; z MAE (mm) on the estimates.
* Baselines from the same engine estimates: zero velocity (hold the last estimate) and
  AR(2) with intercept, fitted per component by least squares on the window's 10
  estimates expressed relative to the last one, ``log(R_t R_{n-1}^T)`` (and on z), run
  recursively for the horizon (:func:`ar_forecast`).
* Lost-slice probe (the paper's Table 2): the first ``probe_per_speed`` sequences of
  each (week, speed) again, with an all-zero slice at position 1..10.

Outputs in ``--out``: metrics.json, report.md, error_per_timestep.png, trajectory.png,
sequences.csv (one row per main-set sequence).
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from . import simulator as sim
from .geometry import matrix_to_rotvec, rotvec_geodesic_deg, rotvec_mse_deg2, rotvec_to_matrix
from .preprocess import whiten_stack

__all__ = [
    "DEFAULT_WEEKS", "SPEEDS", "TARGETS", "rotation_error_deg", "component_mse_deg2",
    "sequence_errors", "zero_velocity_forecast", "ar_forecast", "fit_ar",
    "SequenceSpec", "draw_batch", "Evaluation", "evaluate", "summarize", "write_outputs",
    "main",
]

PROG = "dpmt-evaluate"
DEFAULT_WEEKS = (26, 27, 28, 36, 37)
SPEEDS = (4, 5, 6, 7, 8)
N_EST = 10
N_PRED = 10
INIT_RANGE_DEG = 60.0
MOTION_RANGE_DEG = 30.0
NORMAL = "coronal"
AR_ORDER = 2
#: key -> (description, test) on the overall metrics
TARGETS = {
    "estimation": ("estimation error <= 6 deg (goal 3.5)", lambda m: m["est_deg"] <= 6.0),
    "osp": ("one-step prediction (OSP) <= 8 deg (goal 5)", lambda m: m["osp_deg"] <= 8.0),
    "msp_vs_zero_velocity": ("MSP <= 0.75 x zero velocity on the same estimates",
                             lambda m: m["msp_deg"] <= 0.75 * m["zero_velocity_msp_deg"]),
    "msp_vs_linear": ("MSP below the fitted linear extrapolator on the same estimates",
                      lambda m: m["msp_deg"] < m["lin_msp_deg"]),
}
LIN_FIT_TRAJECTORIES = 20000
LIN_FIT_SEED = 20261216


class EvaluationError(RuntimeError):
    """A user-facing problem (missing model, atlas, trajectories ...)."""


# --------------------------------------------------------------------------- metrics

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


def zero_velocity_forecast(est, horizon: int) -> np.ndarray:
    """Zero-velocity baseline: the last estimate, held for ``horizon`` steps (horizon, 4)."""
    est = np.asarray(est, np.float64)
    return np.repeat(est[-1:], horizon, axis=0)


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
    n = est.shape[0]
    if n < 2:
        return zero_velocity_forecast(est, horizon)
    R = rotvec_to_matrix(est[:, :3])
    RL = R[-1]
    q = matrix_to_rotvec(R @ RL.T)                                       # (n, 3), q[-1] = 0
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
    out[:, :3] = matrix_to_rotvec(rotvec_to_matrix(out[:, :3]) @ RL)
    return out


class LinearPredictor:
    """The fitted linear extrapolator (``lin_*`` baselines): a least-squares linear map from
    the n past poses to the m future ones, fitted on simulated trajectories of the training
    motion (synthetic splines, K from the paper's distribution, initial rotations +-60 deg)
    with their true poses, never on test data.

    Parameterisation: rotations in the chart of the last past pose, ``q_t = log(R_t R_{n-1}^T)``
    (angle-axis, radians; ``q_{n-1} = 0``); one map ``Q_future = A Q_past`` (m x n, no
    intercept: the motion has no preferred direction) shared by the three components; the
    predictions map back as ``R = exp(q) R_{n-1}``. z: the least-squares line through the n
    past values, extrapolated."""

    def __init__(self, n_est: int = N_EST, n_pred: int = N_PRED, trajectories: int = LIN_FIT_TRAJECTORIES,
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
        R = rotvec_to_matrix(past[:, :3])
        RL = R[-1]
        q = matrix_to_rotvec(R @ RL.T)                            # (n, 3)
        out = np.empty((self.n_pred, 4))
        out[:, :3] = matrix_to_rotvec(rotvec_to_matrix((self.A @ q)) @ RL)
        out[:, 3] = self.Az @ past[:, 3]
        return out


# --------------------------------------------------------------------------- sequences

@dataclass(frozen=True)
class SequenceSpec:
    """One evaluation sequence: the atlas week, its group (speed K or trajectory file),
    its index inside (week, group) and the generator seed."""
    week: int
    group: str                 # "4".."8" (speed K) or the trajectory file name
    index: int
    seed: tuple
    speed: Optional[int] = None


def draw_batch(volume: sim.Volume, specs: Sequence[SequenceSpec], *, size: int,
               n_est: int = N_EST, n_pred: int = N_PRED, trajectory=None,
               amplitude: float = 1.0, fov_mm: float = sim.FOV_MM,
               init_range_deg: float = INIT_RANGE_DEG, motion_range_deg: float = MOTION_RANGE_DEG,
               normal: str = NORMAL, gap: float = sim.DEFAULT_GAP_MM, centring: str = "brain_centre",
               input_pixel_mm: Optional[float] = None):
    """Raw estimation slices (B, n_est, S, S) and truth poses (B, T, 4) for a batch of
    sequences from one volume, rendered with one ``render_slices`` call.

    Each sequence is exactly ``simulate_sequence(volume, default_rng(spec.seed),
    speed=spec.speed, trajectory=trajectory, trajectory_start=None, ...)`` (same draws
    in the same order; a test checks it). ``centring="slice_mask"``: mask-centred canvases
    (:func:`simulator.render_centred`). ``input_pixel_mm``: instead of canvases, physical
    slices at that pixel size with their masks (:func:`simulator.render_acquisition`), returned as
    ``(slices, truth, masks)`` for the engine's preprocessing."""
    T = n_est + n_pred
    rots, offs, poses = [], [], []
    for spec in specs:
        rng = np.random.default_rng(list(spec.seed))
        if trajectory is None:
            R, _ = sim.synthetic_motion(rng, T, spec.speed, init_range_deg, motion_range_deg)
        else:
            R, _ = sim.recorded_motion(trajectory, rng, T, None, amplitude, init_range_deg)
        s0 = sim.draw_s0(rng, volume, normal, n_est, gap)
        o = s0 + gap * np.arange(T, dtype=np.float64)
        p = np.empty((T, 4), np.float32)
        p[:, :3] = matrix_to_rotvec(R)
        p[:, 3] = o + sim.Z_OFFSET_MM
        rots.append(R[:n_est])
        offs.append(o[:n_est])
        poses.append(p)
    B = len(specs)
    Rs, Os = np.concatenate(rots), np.concatenate(offs)
    if input_pixel_mm is not None:
        imgs, masks = sim.render_acquisition(volume, Rs, Os, input_pixel_mm, normal=normal)
        n = imgs.shape[-1]
        return (imgs.reshape(B, n_est, n, n), np.stack(poses), masks.reshape(B, n_est, n, n))
    if centring == "slice_mask":
        imgs = sim.render_centred(volume, Rs, Os, size, normal, fov_mm)[0]
    else:
        imgs = sim.render_slices(volume, Rs, Os, size, normal, fov_mm)
    return imgs.reshape(B, n_est, size, size), np.stack(poses)


# --------------------------------------------------------------------------- evaluation

@dataclass
class Evaluation:
    """Everything one run produced: ``metrics`` (the metrics.json object) and the
    per-sequence arrays behind it (for plots and sequences.csv)."""
    metrics: dict
    specs: list
    geo: np.ndarray            # (N, T) model geodesic error per timestep
    mse: np.ndarray            # (N, T) component MSE
    zerr: np.ndarray           # (N, T) |z error|
    zv_geo: np.ndarray         # (N, m)
    ar_geo: np.ndarray         # (N, m)
    lin_geo: Optional[np.ndarray] = None   # (N, m)
    example: dict = field(default_factory=dict)


def _mean(a) -> float:
    a = np.asarray(a, np.float64)
    return float(np.mean(a)) if a.size else float("nan")


def summarize(geo, mse, zerr, zv_geo, zv_mse, ar_geo, ar_mse, lin_geo=None, lin_mse=None,
              n_est: int = N_EST) -> dict:
    """The headline numbers of a set of sequences from per-timestep error arrays
    (N, n_est + n_pred) for the model and (N, n_pred) for the baselines."""
    e, p = slice(0, n_est), slice(n_est, None)
    geo, mse, zerr = (np.asarray(a, np.float64) for a in (geo, mse, zerr))
    out = {
        "est_deg": _mean(geo[:, e]), "osp_deg": _mean(geo[:, n_est]), "msp_deg": _mean(geo[:, p]),
        "est_mse_deg2": _mean(mse[:, e]), "osp_mse_deg2": _mean(mse[:, n_est]),
        "msp_mse_deg2": _mean(mse[:, p]),
        "z_mae_mm": _mean(zerr[:, e]), "z_pred_mae_mm": _mean(zerr[:, p]),
        "zero_velocity_osp_deg": _mean(zv_geo[:, 0]), "zero_velocity_msp_deg": _mean(zv_geo),
        "zero_velocity_osp_mse_deg2": _mean(zv_mse[:, 0]), "zero_velocity_msp_mse_deg2": _mean(zv_mse),
        "ar_osp_deg": _mean(ar_geo[:, 0]), "ar_msp_deg": _mean(ar_geo),
        "ar_osp_mse_deg2": _mean(ar_mse[:, 0]), "ar_msp_mse_deg2": _mean(ar_mse),
        "n_sequences": int(geo.shape[0]),
    }
    if lin_geo is not None:
        out.update({"lin_osp_deg": _mean(lin_geo[:, 0]), "lin_msp_deg": _mean(lin_geo),
                    "lin_osp_mse_deg2": _mean(lin_mse[:, 0]), "lin_msp_mse_deg2": _mean(lin_mse)})
    return out


def _distribution(a) -> dict:
    a = np.asarray(a, np.float64)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "max": float(np.max(a))} if a.size else {}


def _progress(msg: str):
    print(f"[{PROG}] {msg}", file=sys.stderr, flush=True)


def _fmt_s(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def _load_trajectories(directory, n_steps: int) -> list:
    d = Path(directory)
    if not d.is_dir():
        raise EvaluationError(f"trajectory directory not found: {d}")
    files = sorted(d.glob("*.csv"))
    if not files:
        raise EvaluationError(f"no *.csv trajectory files in {d}")
    out = []
    for f in files:
        tr = sim.load_trajectory(f)
        if len(tr) < n_steps:
            raise EvaluationError(f"trajectory {f}: has {len(tr)} rows, needs at least {n_steps} "
                                  f"(one per timestep)")
        out.append((f.name, tr))
    return out


def _file_digest(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def evaluate(model_path, *, weeks: Sequence[int] = DEFAULT_WEEKS, per_speed: int = 32,
             probe_per_speed: int = 8, seed: int = 7, trajectories=None, amplitude: float = 1.0,
             atlas_dir=None, batch: int = 32, n_est: int = N_EST, n_pred: int = N_PRED,
             init_range_deg: float = INIT_RANGE_DEG, motion_range_deg: float = MOTION_RANGE_DEG,
             progress: bool = True, precision: str = "fp32",
             input_pixel_mm: Optional[float] = None, resample: str = "engine") -> Evaluation:
    """Run the evaluation (see the module doc) and return an :class:`Evaluation`."""
    t_start = time.perf_counter()
    model_path = Path(model_path)
    if not model_path.is_file():
        raise EvaluationError(f"model file not found: {model_path}")
    if per_speed < 1:
        raise EvaluationError(f"--per-speed must be >= 1, got {per_speed}")
    if probe_per_speed < 0:
        raise EvaluationError(f"--probe-per-speed must be >= 0, got {probe_per_speed}")
    if not weeks:
        raise EvaluationError("no weeks to evaluate")
    if resample not in ("engine", "plain"):
        raise EvaluationError(f"--resample must be engine or plain, got {resample!r}")
    if resample == "plain" and input_pixel_mm is None:
        raise EvaluationError("--resample plain applies to --input-pixel-mm only")
    if input_pixel_mm is not None and not (0.1 <= input_pixel_mm <= 8.0):
        raise EvaluationError(f"--input-pixel-mm must be in [0.1, 8] mm, got {input_pixel_mm}")
    if amplitude != 1.0 and trajectories is None:
        raise EvaluationError("--amplitude applies to recorded motion only (use it with --trajectories)")
    T = n_est + n_pred
    probe_n = min(probe_per_speed, per_speed)

    if trajectories is not None:
        trajs = _load_trajectories(trajectories, T)
        groups = [(name, None, tr, zlib.crc32(name.encode()) & 0x7FFFFFFF) for name, tr in trajs]
        mode_tag = 1
    else:
        groups = [(str(k), k, None, k) for k in SPEEDS]
        mode_tag = 0

    from . import engine  # the dpmt package; imported late so the metric helpers need no library
    model = engine.Model(str(model_path))
    size = int(model.input_size)
    fov = float(model.info["field_of_view_mm"])

    volumes = {}
    for w in weeks:
        try:
            volumes[w] = sim.atlas_volume(w, atlas_dir)
        except FileNotFoundError as e:
            raise EvaluationError(f"{e} (set --atlas-dir or $DPMT_ATLAS_DIR)") from None

    n_total = len(weeks) * len(groups) * per_speed
    if progress:
        _progress(f"model {model_path.name}: input {size} px, kernels {model.info['kernels']}; "
                  f"{n_total} sequences ({len(weeks)} weeks x {len(groups)} "
                  f"{'files' if trajectories is not None else 'speeds'} x {per_speed})"
                  f" + lost-slice probe on {probe_n} per group")

    centring = model.centring
    if progress:
        _progress(f"fitting the linear extrapolator on {LIN_FIT_TRAJECTORIES} simulated trajectories")
    lin = LinearPredictor(n_est, n_pred)
    session = model.session(n_est, n_pred, precision=precision)
    specs, geo, mse, zerr = [], [], [], []
    zv_geo, zv_mse, ar_geo, ar_mse = [], [], [], []
    lin_geo, lin_mse, oracle_lin = [], [], []
    oracle_zv, oracle_ar = [], []   # the baselines run on the true estimation poses
    probe = {p: ([], [], []) for p in range(n_est + 1)}   # 0 = none, p = lost at position p
    probe_lost_err = {p: [] for p in range(1, n_est + 1)}
    ex_store = []   # (est, pred, truth, zv, ar) per sequence for the example plot
    t_sim = t_eng = 0.0
    done = 0
    t_loop = time.perf_counter()
    last_report = 0.0
    for w in weeks:
        vol = volumes[w]
        for gname, speed, traj, gkey in groups:
            all_specs = [SequenceSpec(w, gname, i, (seed, mode_tag, w, gkey, i), speed)
                         for i in range(per_speed)]
            for b0 in range(0, per_speed, batch):
                bspecs = all_specs[b0:b0 + batch]
                t0 = time.perf_counter()
                drawn = draw_batch(vol, bspecs, size=size, n_est=n_est, n_pred=n_pred,
                                   trajectory=traj, amplitude=amplitude, fov_mm=fov,
                                   init_range_deg=init_range_deg,
                                   motion_range_deg=motion_range_deg, centring=centring,
                                   input_pixel_mm=input_pixel_mm)
                if input_pixel_mm is None:
                    raw, truth = drawn
                    inputs = whiten_stack(raw)
                else:   # physical slices through the engine's own preprocessing
                    raw, truth, masks = drawn
                    inputs = np.empty((len(bspecs), n_est, size, size), np.float32)
                    for j in range(len(bspecs)):
                        for t in range(n_est):
                            mk = masks[j, t] if centring == "slice_mask" else None
                            if resample == "plain":   # the comparison: no prefilter
                                from .preprocess import preprocess_slice
                                inputs[j, t] = preprocess_slice(
                                    raw[j, t], input_pixel_mm, size, fov, mask=mk,
                                    centring=centring, prefilter=False)[0]
                            else:
                                inputs[j, t] = model.preprocess(
                                    raw[j, t], (input_pixel_mm, input_pixel_mm), mask=mk)[0]
                t1 = time.perf_counter()
                t_sim += t1 - t0
                for j, spec in enumerate(bspecs):
                    x = np.ascontiguousarray(inputs[j])
                    est, pred = session.run_window(x, n_pred)
                    g, m_, z = sequence_errors(est, pred, truth[j])
                    zv = zero_velocity_forecast(est, n_pred)
                    ar = ar_forecast(est, n_pred)
                    li = lin.predict(est)
                    tp = truth[j, n_est:]
                    lin_geo.append(rotation_error_deg(li, tp)), lin_mse.append(component_mse_deg2(li, tp))
                    oracle_lin.append(rotation_error_deg(lin.predict(truth[j, :n_est]), tp))
                    specs.append(spec)
                    geo.append(g), mse.append(m_), zerr.append(z)
                    zv_geo.append(rotation_error_deg(zv, tp)), zv_mse.append(component_mse_deg2(zv, tp))
                    ar_geo.append(rotation_error_deg(ar, tp)), ar_mse.append(component_mse_deg2(ar, tp))
                    ex_store.append((est, pred, truth[j], zv, ar, li))
                    oracle_zv.append(rotation_error_deg(zero_velocity_forecast(truth[j, :n_est], n_pred), tp))
                    oracle_ar.append(rotation_error_deg(ar_forecast(truth[j, :n_est], n_pred), tp))
                    if spec.index < probe_n:
                        for k, a in enumerate((g, m_, z)):
                            probe[0][k].append(a)
                        for p in range(1, n_est + 1):
                            xl = x.copy()
                            xl[p - 1] = 0.0          # the lost slice: all zero (whitening keeps it 0)
                            e2, p2 = session.run_window(xl, n_pred)
                            g2, m2, z2 = sequence_errors(e2, p2, truth[j])
                            for k, a in enumerate((g2, m2, z2)):
                                probe[p][k].append(a)
                            probe_lost_err[p].append(g2[p - 1])
                t_eng += time.perf_counter() - t1
                done += len(bspecs)
                now = time.perf_counter()
                if progress and (now - last_report > 2.0 or done == n_total):
                    last_report = now
                    el = now - t_loop
                    eta = el / done * (n_total - done)
                    _progress(f"{done}/{n_total} sequences, {_fmt_s(el)} elapsed, ETA {_fmt_s(eta)}")

    geo, mse, zerr = (np.asarray(a) for a in (geo, mse, zerr))
    zv_geo, zv_mse, ar_geo, ar_mse = (np.asarray(a) for a in (zv_geo, zv_mse, ar_geo, ar_mse))
    lin_geo, lin_mse = np.asarray(lin_geo), np.asarray(lin_mse)
    arrays = (geo, mse, zerr, zv_geo, zv_mse, ar_geo, ar_mse, lin_geo, lin_mse)

    def sub(mask):
        return summarize(*(a[mask] for a in arrays), n_est=n_est)

    overall = summarize(*arrays, n_est=n_est)
    weeks_arr = np.array([s.week for s in specs])
    groups_arr = np.array([s.group for s in specs])
    per_speed_d = {g[0]: sub(groups_arr == g[0]) for g in groups}
    per_week_d = {str(w): sub(weeks_arr == w) for w in weeks}

    zv_full = np.concatenate([geo[:, :n_est], zv_geo], axis=1)
    ar_full = np.concatenate([geo[:, :n_est], ar_geo], axis=1)
    per_timestep = {
        "t": list(range(1, T + 1)),
        "phase": ["estimation"] * n_est + ["prediction"] * n_pred,
        "model_deg": geo.mean(0).tolist(),
        "model_mse_deg2": mse.mean(0).tolist(),
        "model_z_mae_mm": zerr.mean(0).tolist(),
        "zero_velocity_deg": zv_full.mean(0).tolist(),
        "zero_velocity_mse_deg2": np.concatenate([mse[:, :n_est], zv_mse], 1).mean(0).tolist(),
        "ar_deg": ar_full.mean(0).tolist(),
        "lin_deg": np.concatenate([geo[:, :n_est], lin_geo], axis=1).mean(0).tolist(),
        "ar_mse_deg2": np.concatenate([mse[:, :n_est], ar_mse], 1).mean(0).tolist(),
    }

    lost_probe = {}
    if probe_n > 0:
        for p in range(n_est + 1):
            pg, pm, pz = (np.asarray(a) for a in probe[p])
            row = {"est_deg": _mean(pg[:, :n_est]), "osp_deg": _mean(pg[:, n_est]),
                   "msp_deg": _mean(pg[:, n_est:]), "est_mse_deg2": _mean(pm[:, :n_est]),
                   "osp_mse_deg2": _mean(pm[:, n_est]), "msp_mse_deg2": _mean(pm[:, n_est:]),
                   "z_mae_mm": _mean(pz[:, :n_est]), "n_sequences": int(pg.shape[0])}
            if p > 0:
                row["lost_timestep_est_deg"] = _mean(probe_lost_err[p])
            lost_probe["none" if p == 0 else str(p)] = row

    # representative sequence for trajectory.png: MSP closest to the median
    msp_seq = geo[:, n_est:].mean(1)
    k_ex = int(np.argmin(np.abs(msp_seq - np.median(msp_seq))))
    est, pred, truth, zv, ar, li = ex_store[k_ex]
    s = specs[k_ex]
    example = {"week": s.week, "group": s.group, "index": s.index, "seed": list(s.seed),
               "truth": np.asarray(truth, float).tolist(), "est": np.asarray(est, float).tolist(),
               "pred": np.asarray(pred, float).tolist(), "zero_velocity": zv.tolist(),
               "ar": ar.tolist(), "lin": li.tolist(), "est_deg": float(geo[k_ex, :n_est].mean()),
               "msp_deg": float(msp_seq[k_ex])}

    wall = time.perf_counter() - t_start
    info = dict(model.info)
    metrics = dict(overall)
    metrics.update({
        "per_timestep": per_timestep,
        "per_speed": per_speed_d,
        "per_week": per_week_d,
        "lost_slice_probe": lost_probe,
        "distribution": {"est_deg": _distribution(geo[:, :n_est].mean(1)),
                         "osp_deg": _distribution(geo[:, n_est]), "msp_deg": _distribution(msp_seq)},
        "baselines_on_truth": {
            "zero_velocity_osp_deg": _mean(np.asarray(oracle_zv)[:, 0]),
            "zero_velocity_msp_deg": _mean(oracle_zv),
            "ar_osp_deg": _mean(np.asarray(oracle_ar)[:, 0]), "ar_msp_deg": _mean(oracle_ar),
            "lin_osp_deg": _mean(np.asarray(oracle_lin)[:, 0]), "lin_msp_deg": _mean(oracle_lin),
            "note": "zero velocity, AR and the linear extrapolator fed the true poses of the 10 "
                    "estimation timesteps: how predictable the motion is, independent of the model"},
        "lin_truth_msp_deg": _mean(oracle_lin),
        "linear_predictor": {**lin.fit_info, "parameterisation":
                             "rotations as log(R_t R_last^T), one least-squares 10 -> 10 map shared "
                             "by the 3 components; z: least-squares line through the past values"},
        "msp_zero_velocity_fraction": (overall["msp_deg"] / overall["zero_velocity_msp_deg"]
                                       if overall["zero_velocity_msp_deg"] > 0 else float("nan")),
        "targets": {k: {"description": d, "met": bool(f(overall))} for k, (d, f) in TARGETS.items()},
        "msp_zero_velocity_ratio": (overall["zero_velocity_msp_deg"] / overall["msp_deg"]
                                    if overall["msp_deg"] > 0 else float("inf")),
        "model": {"path": str(model_path), "sha256": _file_digest(model_path),
                  "bytes": model_path.stat().st_size, **info},
        "seed": int(seed),
        "config": {"mode": "recorded" if trajectories is not None else "synthetic",
                   "weeks": [int(w) for w in weeks], "per_speed": int(per_speed),
                   "probe_per_speed": int(probe_n), "speeds": list(SPEEDS) if trajectories is None else None,
                   "trajectories": str(trajectories) if trajectories is not None else None,
                   "trajectory_files": [g[0] for g in groups] if trajectories is not None else None,
                   "amplitude": float(amplitude), "n_est": n_est, "n_pred": n_pred,
                   "input_size": size, "field_of_view_mm": fov, "normal": NORMAL,
                   "gap_mm": sim.DEFAULT_GAP_MM, "init_range_deg": float(init_range_deg),
                   "motion_range_deg": float(motion_range_deg) if trajectories is None else None,
                   "ar_order": AR_ORDER, "lost_slices_main_set": 0, "centring": centring,
                   "input_pixel_mm": input_pixel_mm, "resample": resample,
                   "seed_rule": "default_rng([seed, mode (0 synthetic, 1 recorded), week, "
                                "K or crc32(file name), index])"},
        "example_sequence": example,
        "wall_time_s": wall,
        "timing_s": {"simulation": t_sim, "engine_and_metrics": t_eng, "total": wall},
        "n_engine_windows": int(len(specs) + probe_n * len(weeks) * len(groups) * n_est),
    })
    session.close()
    model.close()
    return Evaluation(metrics=metrics, specs=specs, geo=geo, mse=mse, zerr=zerr,
                      zv_geo=zv_geo, ar_geo=ar_geo, example=example, lin_geo=lin_geo)


# --------------------------------------------------------------------------- outputs

def _f(x, nd=2) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def _report(m: dict) -> str:
    cfg = m["config"]
    mi = m["model"]
    recorded = cfg["mode"] == "recorded"
    L = ["# dpmt evaluation report", ""]
    L.append(f"- model: `{mi['path']}` (sha256 `{mi['sha256'][:16]}...`, {mi['parameters']:,} parameters, "
             f"input {mi['input_size']} px, kernels {mi['kernels']})")
    L.append(f"- motion: {cfg['mode']}" + (f" from {', '.join(cfg['trajectory_files'])} "
                                            f"(amplitude {cfg['amplitude']})" if recorded else
                                            f" (cubic splines, speed K = 4..8, control values "
                                            f"+-{cfg['motion_range_deg']:g} deg)")
             + f"; initial rotation Euler angles +-{cfg['init_range_deg']:g} deg")
    L.append(f"- held-out weeks {cfg['weeks']}, {cfg['per_speed']} sequences per "
             f"{'file' if recorded else 'speed'} per week, {m['n_sequences']} sequences; "
             f"seed {m['seed']}; {cfg['n_est']} estimation + {cfg['n_pred']} prediction steps; "
             f"no lost slice in the main set")
    L.append(f"- every network input ran through the C engine ({m['n_engine_windows']} windows); "
             f"wall time {m['wall_time_s']:.1f} s")
    L.append("- rotation error: geodesic angle of R_est R_true^T (deg, primary) and the paper's "
             "angle-axis component MSE (deg^2); see reference/EVALUATION.md")
    L += ["", "## Targets", "", "| target | value | status |", "|---|---|---|"]
    vals = {"estimation": f"{_f(m['est_deg'])} deg", "osp": f"{_f(m['osp_deg'])} deg",
            "msp": f"{_f(m['msp_deg'])} deg",
            "msp_vs_zero_velocity": f"MSP / zero velocity = {_f(m['msp_zero_velocity_fraction'])}",
            "msp_vs_linear": f"MSP {_f(m['msp_deg'])} vs linear {_f(m.get('lin_msp_deg'))} deg"}
    for k, t in m["targets"].items():
        L.append(f"| {t['description']} | {vals[k]} | {'met' if t['met'] else 'not met'} |")
    L += ["", "## Overall", "",
          "| metric | estimation | OSP | MSP |", "|---|---|---|---|",
          f"| geodesic (deg) | {_f(m['est_deg'])} | {_f(m['osp_deg'])} | {_f(m['msp_deg'])} |",
          f"| component MSE (deg^2) | {_f(m['est_mse_deg2'], 1)} | {_f(m['osp_mse_deg2'], 1)} | "
          f"{_f(m['msp_mse_deg2'], 1)} |",
          f"| z MAE (mm) | {_f(m['z_mae_mm'])} | | {_f(m['z_pred_mae_mm'])} (predictions) |",
          "", "Per-sequence spread (geodesic deg): " + "; ".join(
              f"{k.replace('_deg', '')} median {_f(v.get('median'))}, p90 {_f(v.get('p90'))}, "
              f"max {_f(v.get('max'))}" for k, v in m["distribution"].items()), ""]
    L += ["## Baselines (from the same engine estimates)", "",
          "| predictor | OSP (deg) | MSP (deg) | OSP MSE (deg^2) | MSP MSE (deg^2) |",
          "|---|---|---|---|---|",
          f"| model | {_f(m['osp_deg'])} | {_f(m['msp_deg'])} | {_f(m['osp_mse_deg2'], 1)} | "
          f"{_f(m['msp_mse_deg2'], 1)} |",
          f"| zero velocity (hold last estimate) | {_f(m['zero_velocity_osp_deg'])} | "
          f"{_f(m['zero_velocity_msp_deg'])} | {_f(m['zero_velocity_osp_mse_deg2'], 1)} | "
          f"{_f(m['zero_velocity_msp_mse_deg2'], 1)} |",
          f"| AR({cfg['ar_order']}) per component, relative to last estimate | {_f(m['ar_osp_deg'])} | {_f(m['ar_msp_deg'])} | "
          f"{_f(m['ar_osp_mse_deg2'], 1)} | {_f(m['ar_msp_mse_deg2'], 1)} |",
          f"| linear extrapolator fitted on training-motion trajectories | {_f(m.get('lin_osp_deg'))} | "
          f"{_f(m.get('lin_msp_deg'))} | {_f(m.get('lin_osp_mse_deg2'), 1)} | {_f(m.get('lin_msp_mse_deg2'), 1)} |",
          "", "For reference, the same baselines fed the *true* poses of the estimation timesteps "
          f"(motion predictability, no model): zero velocity OSP {_f(m['baselines_on_truth']['zero_velocity_osp_deg'])}"
          f" / MSP {_f(m['baselines_on_truth']['zero_velocity_msp_deg'])} deg, AR OSP "
          f"{_f(m['baselines_on_truth']['ar_osp_deg'])} / MSP {_f(m['baselines_on_truth']['ar_msp_deg'])} deg, "
          f"linear extrapolator OSP {_f(m['baselines_on_truth'].get('lin_osp_deg'))} / MSP "
          f"{_f(m.get('lin_truth_msp_deg'))} deg (`lin_truth_msp_deg`: the predictability floor of this set).",
          ""]

    def group_table(title, key, label):
        rows = ["## " + title, "",
                f"| {label} | n | est (deg) | OSP (deg) | MSP (deg) | est MSE | OSP MSE | MSP MSE | "
                "z MAE (mm) | zero-vel. MSP | AR MSP |",
                "|---|---|---|---|---|---|---|---|---|---|---|"]
        for g, v in m[key].items():
            rows.append(f"| {g} | {v['n_sequences']} | {_f(v['est_deg'])} | {_f(v['osp_deg'])} | "
                        f"{_f(v['msp_deg'])} | {_f(v['est_mse_deg2'], 1)} | {_f(v['osp_mse_deg2'], 1)} | "
                        f"{_f(v['msp_mse_deg2'], 1)} | {_f(v['z_mae_mm'])} | "
                        f"{_f(v['zero_velocity_msp_deg'])} | {_f(v['ar_msp_deg'])} |")
        return rows + [""]

    L += group_table("Per trajectory file" if recorded else "Per speed (K control points)",
                     "per_speed", "file" if recorded else "K")
    L += group_table("Per week", "per_week", "week")
    pr = m["lost_slice_probe"]
    if pr:
        n = pr["none"]["n_sequences"]
        L += ["## Lost-slice probe (paper Table 2)", "",
              f"{n} sequences (the first {cfg['probe_per_speed']} of each week and "
              f"{'file' if recorded else 'speed'} of the main set), an all-zero slice at one position.",
              "", "| lost slice | est (deg) | OSP (deg) | MSP (deg) | est MSE | OSP MSE | MSP MSE | "
              "error at lost timestep (deg) |", "|---|---|---|---|---|---|---|---|"]
        for k, v in pr.items():
            L.append(f"| {k} | {_f(v['est_deg'])} | {_f(v['osp_deg'])} | {_f(v['msp_deg'])} | "
                     f"{_f(v['est_mse_deg2'], 1)} | {_f(v['osp_mse_deg2'], 1)} | "
                     f"{_f(v['msp_mse_deg2'], 1)} | {_f(v.get('lost_timestep_est_deg'))} |")
        L.append("")
    pt = m["per_timestep"]
    L += ["## Per timestep (geodesic deg)", "",
          "| t | phase | model | model MSE (deg^2) | zero velocity | AR | linear | z MAE (mm) |",
          "|---|---|---|---|---|---|---|---|"]
    for i, t in enumerate(pt["t"]):
        lin = pt.get("lin_deg")
        L.append(f"| {t} | {pt['phase'][i]} | {_f(pt['model_deg'][i])} | {_f(pt['model_mse_deg2'][i], 1)} | "
                 f"{_f(pt['zero_velocity_deg'][i])} | {_f(pt['ar_deg'][i])} | "
                 f"{_f(lin[i]) if lin else 'n/a'} | {_f(pt['model_z_mae_mm'][i])} |")
    L += ["", "Plots: `error_per_timestep.png`, `trajectory.png`.", ""]
    return "\n".join(L)


def _plots(m: dict, out: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pt = m["per_timestep"]
    n_est = m["config"]["n_est"]
    # Acquisitions counted from 0, as dpmt track and the demo count them (metrics.json keeps
    # its 1-based "t").
    t = np.asarray(pt["t"]) - 1
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    ax.plot(t, pt["model_deg"], "o-", label="dpmt (engine)", color="C0")
    tp = t[n_est - 1:]
    ax.plot(tp, pt["zero_velocity_deg"][n_est - 1:], "s--", label="zero velocity", color="C3")
    ax.plot(tp, pt["ar_deg"][n_est - 1:], "^--", label=f"AR({m['config']['ar_order']})", color="C2")
    if "lin_deg" in pt:
        ax.plot(tp, pt["lin_deg"][n_est - 1:], "v--", label="linear extrapolator", color="C4")
    ax.axvline(n_est - 0.5, color="grey", lw=0.8, ls=":")
    ax.set_xlabel(f"acquisition (from 0; 0-{n_est - 1} estimation, {n_est}-{len(t) - 1} prediction)")
    ax.set_ylabel("mean geodesic error (deg)")
    ax.set_xticks(t)
    ax.legend()
    ax.set_title(f"rotation error, {m['n_sequences']} sequences")
    ax = axes[1]
    ax.plot(t, pt["model_z_mae_mm"], "o-", color="C0")
    ax.axvline(n_est - 0.5, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("acquisition (from 0)")
    ax.set_ylabel("mean |z error| (mm)")
    ax.set_xticks(t)
    ax.set_title("slice position z")
    fig.tight_layout()
    fig.savefig(out / "error_per_timestep.png", dpi=110)
    plt.close(fig)

    ex = m["example_sequence"]
    truth, est, pred = (np.asarray(ex[k]) for k in ("truth", "est", "pred"))
    zv, ar = np.asarray(ex["zero_velocity"]), np.asarray(ex["ar"])
    T = truth.shape[0]
    t = np.arange(T)  # acquisitions from 0, as in the demo
    te, tpred = t[:n_est], t[n_est:]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    names = ["rotation vector x (deg)", "rotation vector y (deg)", "rotation vector z (deg)",
             "slice position z (mm)"]
    for c, ax in enumerate(axes.ravel()):
        sc = (lambda v: np.degrees(v)) if c < 3 else (lambda v: v)
        ax.plot(t, sc(truth[:, c]), "k-", lw=1.5, label="truth")
        ax.plot(te, sc(est[:, c]), "o", color="C0", label="estimate")
        ax.plot(tpred, sc(pred[:, c]), "x-", color="C1", label="prediction")
        if c < 3:
            ax.plot(tpred, sc(zv[:, c]), ":", color="C3", label="zero velocity")
            ax.plot(tpred, sc(ar[:, c]), "--", color="C2", lw=0.9, label="AR")
        ax.axvline(n_est - 0.5, color="grey", lw=0.8, ls=":")
        ax.set_ylabel(names[c])
        if c >= 2:
            ax.set_xlabel("acquisition (from 0)")
    axes[0, 0].legend(fontsize=8)
    grp = "K" if m["config"]["mode"] == "synthetic" else "file"
    fig.suptitle(f"week {ex['week']}, {grp} {ex['group']}, sequence {ex['index']}: "
                 f"est {ex['est_deg']:.2f} deg, MSP {ex['msp_deg']:.2f} deg (median-MSP sequence)")
    fig.tight_layout()
    fig.savefig(out / "trajectory.png", dpi=110)
    plt.close(fig)


def _json_safe(o):
    if isinstance(o, dict):
        return {str(k): _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def write_outputs(ev: Evaluation, out_dir) -> Path:
    """metrics.json, report.md, error_per_timestep.png, trajectory.png and sequences.csv."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m = ev.metrics
    with open(out / "metrics.json", "w") as f:
        json.dump(_json_safe(m), f, indent=1)
        f.write("\n")
    (out / "report.md").write_text(_report(m))
    _plots(m, out)
    n_est = m["config"]["n_est"]
    with open(out / "sequences.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["week", "group", "index", "est_deg", "osp_deg", "msp_deg", "z_mae_mm",
                     "zero_velocity_msp_deg", "ar_msp_deg"])
        for i, s in enumerate(ev.specs):
            wr.writerow([s.week, s.group, s.index, f"{ev.geo[i, :n_est].mean():.4f}",
                         f"{ev.geo[i, n_est]:.4f}", f"{ev.geo[i, n_est:].mean():.4f}",
                         f"{ev.zerr[i, :n_est].mean():.4f}", f"{ev.zv_geo[i].mean():.4f}",
                         f"{ev.ar_geo[i].mean():.4f}"])
    return out


# --------------------------------------------------------------------------- CLI

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Evaluate a .dpmt model through the C engine on held-out simulated "
                    "acquisitions (estimation, one-step and multi-step prediction, baselines, "
                    "lost-slice probe). See reference/EVALUATION.md.",
        formatter_class=_HelpFormatter)
    p.add_argument("--model", required=True, metavar="M.dpmt", help="model file")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output folder, created if needed (default: <repo>/out/eval/<model name>); a "
                        "folder under models/ that already holds a report is refused without --force")
    p.add_argument("--force", action="store_true",
                   help="allow replacing a shipped report (a folder under models/ with metrics.json)")
    p.add_argument("--weeks", type=int, nargs="+", default=list(DEFAULT_WEEKS), metavar="W",
                   help="held-out atlas weeks")
    p.add_argument("--per-speed", type=int, default=32, metavar="N",
                   help="sequences per speed K (or per trajectory file) per week")
    p.add_argument("--probe-per-speed", type=int, default=8, metavar="N",
                   help="sequences per speed per week in the lost-slice probe (0: no probe)")
    p.add_argument("--seed", type=int, default=7, help="base random seed")
    p.add_argument("--trajectories", metavar="DIR", default=None,
                   help="evaluate on recorded motion: every *.csv (t,rx,ry,rz radians) in DIR")
    p.add_argument("--amplitude", type=float, default=1.0, metavar="A",
                   help="scale of the recorded rotation vectors (with --trajectories)")
    p.add_argument("--atlas-dir", metavar="DIR", default=None,
                   help="atlas folder (default: $DPMT_ATLAS_DIR or <repo>/../shared/data/crl-fetal-atlas)")
    p.add_argument("--init-range", type=float, default=INIT_RANGE_DEG, metavar="DEG",
                   help="initial Euler angles uniform in +-DEG (the protocol uses 60)")
    p.add_argument("--motion-range", type=float, default=MOTION_RANGE_DEG, metavar="DEG",
                   help="spline control values uniform in +-DEG (synthetic motion; the protocol uses 30)")
    p.add_argument("--batch", type=int, default=32, metavar="B", help="sequences rendered per batch")
    p.add_argument("--input-pixel-mm", type=float, default=None, metavar="P",
                   help="simulate physical slices with P mm pixels (160 mm field of view, with "
                        "their brain masks) and preprocess them in the engine, instead of rendering "
                        "the model's canvas directly (scanner-resolution input)")
    p.add_argument("--resample", choices=["engine", "plain"], default="engine",
                   help="with --input-pixel-mm: the engine's box-prefiltered resampling (default), "
                        "or plain bilinear without prefilter (the reference's, for comparison)")
    p.add_argument("--precision", choices=["fp32", "bf16w", "bf16"], default="fp32",
                   help="engine arithmetic (bf16w: bf16-stored matrices, any CPU; bf16 needs AVX512-BF16)")
    p.add_argument("--quick", action="store_true",
                   help="tiny run for tests and smoke runs: first week only, 2 sequences per speed, "
                        "probe on 1")
    return p


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a default only where there is one to show (not None or False) and the help text
    does not already state it."""

    def _get_help_string(self, action):
        if action.default in (None, False) or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def _output_folder(args):
    """--out, or out/eval/<model name> in the repository; shipped reports need --force."""
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = args.out or os.path.join(repo, "out", "eval", os.path.splitext(os.path.basename(args.model))[0])
    shipped = os.path.join(repo, "models") + os.sep
    if (os.path.abspath(out) + os.sep).startswith(shipped) and \
            os.path.exists(os.path.join(out, "metrics.json")) and not args.force:
        raise EvaluationError(f"{out} holds a shipped evaluation report (models/); give another --out, "
                              f"or --force to replace it")
    return out


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    weeks, per_speed, probe = args.weeks, args.per_speed, args.probe_per_speed
    if args.quick:
        weeks, per_speed, probe = weeks[:1], min(per_speed, 2), min(probe, 1)
    if args.batch < 1:
        print(f"{PROG}: error: --batch must be >= 1", file=sys.stderr)
        return 1
    try:
        out_dir = _output_folder(args)
        ev = evaluate(args.model, weeks=weeks, per_speed=per_speed, probe_per_speed=probe,
                      seed=args.seed, trajectories=args.trajectories, amplitude=args.amplitude,
                      atlas_dir=args.atlas_dir, batch=args.batch, init_range_deg=args.init_range,
                      motion_range_deg=args.motion_range, precision=args.precision,
                      input_pixel_mm=args.input_pixel_mm, resample=args.resample)
        out = write_outputs(ev, out_dir)
    except (EvaluationError, FileNotFoundError, ImportError, ValueError, OSError, RuntimeError) as e:
        msg = str(e).replace("\n", " ")
        print(f"{PROG}: error: {msg}", file=sys.stderr)
        return 1
    m = ev.metrics
    _progress(f"est {m['est_deg']:.2f} deg, OSP {m['osp_deg']:.2f} deg, MSP {m['msp_deg']:.2f} deg "
              f"(zero velocity {m['zero_velocity_msp_deg']:.2f}, AR {m['ar_msp_deg']:.2f}), "
              f"z MAE {m['z_mae_mm']:.2f} mm over {m['n_sequences']} sequences")
    _progress(f"wall time {m['wall_time_s']:.1f} s (simulation {m['timing_s']['simulation']:.1f} s, "
              f"engine+metrics {m['timing_s']['engine_and_metrics']:.1f} s); wrote {os.path.relpath(out)}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
