# SPDX-License-Identifier: Apache-2.0
"""The evaluation protocol (reference/EVALUATION.md): which sequences, drawn how, run through the
engine, scored by the metrics (:mod:`metrics`) against the baselines (:mod:`baselines`). The
report is :mod:`report`; the command line :mod:`evaluate`.
"""
from __future__ import annotations

import hashlib
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np

from . import simulator as sim
from .baselines import AR_ORDER, INIT_RANGE_DEG, LIN_FIT_TRAJECTORIES, MOTION_RANGE_DEG, Predictor, RidgePredictor, predictor_infos, \
    standard_predictors
from .geometry import matrix_to_rotvec
from .metrics import component_mse_deg2, distribution, mean, rotation_error_deg, sequence_errors, summarize_all
from .preprocess import whiten_stack

PROG = "dpmt-evaluate"
DEFAULT_WEEKS = (26, 27, 28, 36, 37)
RIDGE_FIT_WEEKS = (24, 25)  # the trainer's validation weeks: neither trained on nor held out
RIDGE_FIT_PER_SPEED = 64  # 640 windows; the output correction (dpmt_ref.correction) is fitted on the same ones, and as many slow ones
SPEEDS = (4, 5, 6, 7, 8)
N_EST = 10
N_PRED = 10
NORMAL = "coronal"
#: key -> (description, test) on the overall metrics
TARGETS = {
    "estimation": ("estimation error <= 6 deg (goal 3.5)", lambda m: m["est_deg"] <= 6.0),
    "osp": ("one-step prediction (OSP) <= 8 deg (goal 5)", lambda m: m["osp_deg"] <= 8.0),
    "msp_vs_zero_velocity": ("MSP <= 0.75 x zero velocity on the same estimates",
                             lambda m: m["msp_deg"] <= 0.75 * m["zero_velocity_msp_deg"]),
    "vs_ridge": ("one-step and multi-step at most the ridge predictor's (fitted on validation estimates)",
                 lambda m: "ridge_osp_deg" in m and m["osp_deg"] <= m["ridge_osp_deg"] and m["msp_deg"] <= m["ridge_msp_deg"]),
}


class EvaluationError(RuntimeError):
    """A user-facing problem (missing model, atlas, trajectories ...)."""


def progress_line(msg: str):
    print(f"[{PROG}] {msg}", file=sys.stderr, flush=True)


def _fmt_s(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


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
        p[:, 3] = o  # the engine's public z: the plain offset in mm (the network's is + Z_OFFSET_MM)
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


@dataclass
class Protocol:
    """What one evaluation runs: the weeks, the groups of sequences (speeds or trajectory files)
    and how each window's input is made."""
    weeks: Sequence[int]
    per_speed: int
    probe_n: int
    seed: int
    groups: list                   # (name, speed or None, trajectory or None, seed key)
    mode_tag: int                  # 0 synthetic, 1 recorded, 2 the ridge fit's validation windows
    amplitude: float = 1.0
    n_est: int = N_EST
    n_pred: int = N_PRED
    init_range_deg: float = INIT_RANGE_DEG
    motion_range_deg: float = MOTION_RANGE_DEG
    input_pixel_mm: Optional[float] = None
    resample: str = "engine"
    batch: int = 32

    def batches(self, volumes: Dict[int, sim.Volume]):
        """(volume, trajectory, specs) per batch, in the order of the seed rule."""
        for w in self.weeks:
            for gname, speed, traj, gkey in self.groups:
                specs = [SequenceSpec(w, gname, i, (self.seed, self.mode_tag, w, gkey, i), speed)
                         for i in range(self.per_speed)]
                for b0 in range(0, self.per_speed, self.batch):
                    yield volumes[w], traj, specs[b0:b0 + self.batch]

    def inputs(self, model, volume, traj, specs):
        """The engine's window inputs (B, n_est, S, S) and the truth (B, T, 4) of a batch."""
        size, fov, centring = int(model.input_size), float(model.info["field_of_view_mm"]), model.centring
        drawn = draw_batch(volume, specs, size=size, n_est=self.n_est, n_pred=self.n_pred, trajectory=traj,
                           amplitude=self.amplitude, fov_mm=fov, init_range_deg=self.init_range_deg,
                           motion_range_deg=self.motion_range_deg, centring=centring,
                           input_pixel_mm=self.input_pixel_mm)
        if self.input_pixel_mm is None:
            raw, truth = drawn
            return whiten_stack(raw), truth
        raw, truth, masks = drawn   # physical slices through the engine's own preprocessing
        inputs = np.empty((len(specs), self.n_est, size, size), np.float32)
        for j in range(len(specs)):
            for t in range(self.n_est):
                mk = masks[j, t] if centring == "slice_mask" else None
                if self.resample == "plain":   # the comparison: no prefilter
                    from .preprocess import preprocess_slice
                    inputs[j, t] = preprocess_slice(raw[j, t], self.input_pixel_mm, size, fov, mask=mk,
                                                    centring=centring, prefilter=False)[0]
                else:
                    inputs[j, t] = model.preprocess(raw[j, t], (self.input_pixel_mm, self.input_pixel_mm),
                                                    mask=mk)[0]
        return inputs, truth


# --------------------------------------------------------------------------- running it
@dataclass
class Evaluation:
    """Everything one run produced: ``metrics`` (the metrics.json object) and the
    per-sequence arrays behind it (for plots and sequences.csv)."""
    metrics: dict
    specs: list
    geo: np.ndarray            # (N, T) model geodesic error per timestep
    mse: np.ndarray            # (N, T) component MSE
    zerr: np.ndarray           # (N, T) |z error|
    predictor_geo: Dict[str, np.ndarray] = field(default_factory=dict)  # key -> (N, m) per predictor
    example: dict = field(default_factory=dict)

    @property
    def zv_geo(self) -> np.ndarray:
        return self.predictor_geo["zero_velocity"]

    @property
    def ar_geo(self) -> np.ndarray:
        return self.predictor_geo["ar"]

    @property
    def lin_geo(self) -> Optional[np.ndarray]:
        return self.predictor_geo.get("lin")


class Scores:
    """The errors of the model and of every predictor, sequence by sequence."""

    def __init__(self, predictors: Sequence[Predictor], n_est: int):
        self.predictors, self.n_est = list(predictors), n_est
        self.specs, self.model = [], ([], [], [])
        self.pred = {p.key: ([], []) for p in self.predictors}          # on the estimates
        self.truth = {p.key: [] for p in self.predictors if p.on_truth}  # on the true past poses
        self.examples = []

    def add(self, spec, est, pred, truth):
        g, m, z = sequence_errors(est, pred, truth)
        for acc, a in zip(self.model, (g, m, z)):
            acc.append(a)
        tp = truth[self.n_est:]
        outs = {}
        for p in self.predictors:
            y = p.predict(est)
            outs[p.key] = y
            self.pred[p.key][0].append(rotation_error_deg(y, tp))
            self.pred[p.key][1].append(component_mse_deg2(y, tp))
            if p.on_truth:
                self.truth[p.key].append(rotation_error_deg(p.predict(truth[:self.n_est]), tp))
        self.specs.append(spec)
        self.examples.append((est, pred, truth, outs))
        return g, m, z

    def arrays(self):
        model = tuple(np.asarray(a) for a in self.model)
        return model, {k: (np.asarray(g), np.asarray(m)) for k, (g, m) in self.pred.items()}


class LostProbe:
    """The paper's Table 2: the same windows again with an all-zero slice at each position."""

    def __init__(self, n_est: int):
        self.n_est = n_est
        self.rows = {p: ([], [], []) for p in range(n_est + 1)}   # 0 = none, p = lost at position p
        self.lost_err = {p: [] for p in range(1, n_est + 1)}

    def add(self, session, x, n_pred, truth, errors):
        for k, a in enumerate(errors):
            self.rows[0][k].append(a)
        for p in range(1, self.n_est + 1):
            xl = x.copy()
            xl[p - 1] = 0.0          # the lost slice: all zero (whitening keeps it 0)
            e2, p2 = session.run_window(xl, n_pred)
            g2, m2, z2 = sequence_errors(e2, p2, truth)
            for k, a in enumerate((g2, m2, z2)):
                self.rows[p][k].append(a)
            self.lost_err[p].append(g2[p - 1])

    def summary(self) -> dict:
        if not self.rows[0][0]:
            return {}
        n, out = self.n_est, {}
        for p in range(n + 1):
            pg, pm, pz = (np.asarray(a) for a in self.rows[p])
            row = {"est_deg": mean(pg[:, :n]), "osp_deg": mean(pg[:, n]), "msp_deg": mean(pg[:, n:]),
                   "est_mse_deg2": mean(pm[:, :n]), "osp_mse_deg2": mean(pm[:, n]), "msp_mse_deg2": mean(pm[:, n:]),
                   "z_mae_mm": mean(pz[:, :n]), "n_sequences": int(pg.shape[0])}
            if p > 0:
                row["lost_timestep_est_deg"] = mean(self.lost_err[p])
            out["none" if p == 0 else str(p)] = row
        return out


def fit_ridge(model, session, volumes, proto: Protocol, weeks: Sequence[int], per_speed: int,
              progress: bool) -> RidgePredictor:
    """The ridge predictor fitted on the engine's estimates of validation windows (synthetic
    motion, the protocol's speeds, seed rule mode 2)."""
    fit = Protocol(weeks=weeks, per_speed=per_speed, probe_n=0, seed=proto.seed,
                   groups=[(str(k), k, None, k) for k in SPEEDS], mode_tag=2, n_est=proto.n_est,
                   n_pred=proto.n_pred, init_range_deg=proto.init_range_deg,
                   motion_range_deg=proto.motion_range_deg, input_pixel_mm=proto.input_pixel_mm,
                   resample=proto.resample, batch=proto.batch)
    if progress:
        progress_line(f"fitting the ridge predictor on the engine's estimates of {len(weeks) * len(SPEEDS) * per_speed} "
                      f"validation windows (weeks {list(weeks)})")
    pasts, futures = [], []
    for vol, traj, specs in fit.batches(volumes):
        inputs, truth = fit.inputs(model, vol, traj, specs)
        for j in range(len(specs)):
            est, _ = session.run_window(np.ascontiguousarray(inputs[j]), proto.n_pred)
            pasts.append(est)
            futures.append(truth[j, proto.n_est:])
    return RidgePredictor(pasts, futures)


#: the numbers of your own volumes in an evaluation's outputs (in place of atlas weeks)
OWN_ID, RIDGE_OWN_ID = 1000, 2000


def _volumes(weeks, atlas_dir) -> Dict[int, sim.Volume]:
    out = {}
    for w in weeks:
        try:
            out[w] = sim.atlas_volume(w, atlas_dir)
        except FileNotFoundError as e:
            raise EvaluationError(f"{e} (set --atlas-dir or $DPMT_ATLAS_DIR)") from None
    return out


def _check(model_path: Path, weeks, per_speed, probe_per_speed, resample, input_pixel_mm, amplitude, trajectories):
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


def evaluate(model_path, *, weeks: Sequence[int] = DEFAULT_WEEKS, per_speed: int = 32,
             probe_per_speed: int = 8, seed: int = 7, trajectories=None, amplitude: float = 1.0,
             atlas_dir=None, batch: int = 32, n_est: int = N_EST, n_pred: int = N_PRED,
             init_range_deg: float = INIT_RANGE_DEG, motion_range_deg: float = MOTION_RANGE_DEG,
             progress: bool = True, precision: str = "fp32",
             input_pixel_mm: Optional[float] = None, resample: str = "engine",
             ridge_weeks: Sequence[int] = RIDGE_FIT_WEEKS, ridge_per_speed: int = RIDGE_FIT_PER_SPEED,
             own_volumes=None, own_ridge_volumes=None) -> Evaluation:
    """Run the evaluation (see reference/EVALUATION.md) and return an :class:`Evaluation`.
    ``own_volumes`` / ``own_ridge_volumes``: (image, mask) pairs of your own volumes to evaluate
    on / fit the ridge predictor on, instead of the atlas weeks (numbered OWN_ID + i and
    RIDGE_OWN_ID + i in the outputs, where a week number would be)."""
    t_start = time.perf_counter()
    model_path = Path(model_path)
    own = {}
    if own_volumes:
        from .own_volumes import load_volume
        own = {OWN_ID + i: load_volume(im, mk) for i, (im, mk) in enumerate(own_volumes)}
        weeks = sorted(own)
        ridge = {RIDGE_OWN_ID + i: load_volume(im, mk) for i, (im, mk) in enumerate(own_ridge_volumes or [])}
        own.update(ridge)
        ridge_weeks = sorted(ridge)
    _check(model_path, weeks, per_speed, probe_per_speed, resample, input_pixel_mm, amplitude, trajectories)
    T = n_est + n_pred
    if trajectories is not None:
        groups = [(name, None, tr, zlib.crc32(name.encode()) & 0x7FFFFFFF)
                  for name, tr in _load_trajectories(trajectories, T)]
    else:
        groups = [(str(k), k, None, k) for k in SPEEDS]
    proto = Protocol(weeks=weeks, per_speed=per_speed, probe_n=min(probe_per_speed, per_speed), seed=seed,
                     groups=groups, mode_tag=1 if trajectories is not None else 0, amplitude=amplitude, n_est=n_est,
                     n_pred=n_pred, init_range_deg=init_range_deg, motion_range_deg=motion_range_deg,
                     input_pixel_mm=input_pixel_mm, resample=resample, batch=batch)

    from . import engine  # the dpmt package; imported late so the metric helpers need no library
    model = engine.Model(str(model_path))
    volumes = own or _volumes(list(weeks) + [w for w in ridge_weeks if w not in weeks], atlas_dir)
    n_total = len(weeks) * len(groups) * per_speed
    if progress:
        progress_line(f"model {model_path.name}: input {model.input_size} px, kernels {model.info['kernels']}; "
                      f"{n_total} sequences ({len(weeks)} weeks x {len(groups)} "
                      f"{'files' if trajectories is not None else 'speeds'} x {per_speed})"
                      f" + lost-slice probe on {proto.probe_n} per group")
        progress_line(f"fitting the linear extrapolator on {LIN_FIT_TRAJECTORIES} simulated trajectories")
    session = model.session(n_est, n_pred, precision=precision)
    ridge = fit_ridge(model, session, volumes, proto, ridge_weeks, ridge_per_speed, progress) if ridge_weeks else None
    scores, probe = Scores(standard_predictors(n_est, n_pred, ridge), n_est), LostProbe(n_est)
    t_sim = t_eng = 0.0
    t_loop, last_report = time.perf_counter(), 0.0
    for vol, traj, specs in proto.batches(volumes):
        t0 = time.perf_counter()
        inputs, truth = proto.inputs(model, vol, traj, specs)
        t1 = time.perf_counter()
        t_sim += t1 - t0
        for j, spec in enumerate(specs):
            x = np.ascontiguousarray(inputs[j])
            est, pred = session.run_window(x, n_pred)
            errors = scores.add(spec, est, pred, truth[j])
            if spec.index < proto.probe_n:
                probe.add(session, x, n_pred, truth[j], errors)
        t_eng += time.perf_counter() - t1
        done, now = len(scores.specs), time.perf_counter()
        if progress and (now - last_report > 2.0 or done == n_total):
            last_report = now
            el = now - t_loop
            progress_line(f"{done}/{n_total} sequences, {_fmt_s(el)} elapsed, ETA {_fmt_s(el / done * (n_total - done))}")
    session.close()
    info, centring = dict(model.info), model.centring
    model.close()
    ev = _assemble(scores, probe, proto, trajectories)
    wall = time.perf_counter() - t_start
    ev.metrics.update({
        "model": {"path": str(model_path), "sha256": _file_digest(model_path), "bytes": model_path.stat().st_size,
                  **info},
        "config": _config(proto, trajectories, int(info["input_size"]), float(info["field_of_view_mm"]), centring,
                          ridge_weeks, ridge_per_speed),
        "own_volumes": {str(k): v.name for k, v in sorted(own.items())} or None,
        "wall_time_s": wall,
        "timing_s": {"simulation": t_sim, "engine_and_metrics": t_eng, "total": wall},
        "n_engine_windows": int(len(scores.specs) + proto.probe_n * len(weeks) * len(groups) * n_est
                                + (len(ridge_weeks) * len(SPEEDS) * ridge_per_speed if ridge else 0)),
    })
    return ev


def _config(proto: Protocol, trajectories, size: int, fov: float, centring: str, ridge_weeks, ridge_per_speed) -> dict:
    recorded = trajectories is not None
    return {"mode": "recorded" if recorded else "synthetic",
            "weeks": [int(w) for w in proto.weeks], "per_speed": int(proto.per_speed),
            "probe_per_speed": int(proto.probe_n), "speeds": None if recorded else list(SPEEDS),
            "trajectories": str(trajectories) if recorded else None,
            "trajectory_files": [g[0] for g in proto.groups] if recorded else None,
            "amplitude": float(proto.amplitude), "n_est": proto.n_est, "n_pred": proto.n_pred,
            "input_size": size, "field_of_view_mm": fov, "normal": NORMAL,
            "gap_mm": sim.DEFAULT_GAP_MM, "init_range_deg": float(proto.init_range_deg),
            "motion_range_deg": None if recorded else float(proto.motion_range_deg),
            "ar_order": AR_ORDER, "lost_slices_main_set": 0, "centring": centring,
            "input_pixel_mm": proto.input_pixel_mm, "resample": proto.resample,
            "ridge_fit_weeks": [int(w) for w in ridge_weeks], "ridge_fit_per_speed": int(ridge_per_speed),
            "seed_rule": "default_rng([seed, mode (0 synthetic, 1 recorded, 2 ridge fit), week, "
                         "K or crc32(file name), index])"}


def _assemble(scores: Scores, probe: LostProbe, proto: Protocol, trajectories) -> Evaluation:
    """metrics.json's content (less the model, config and timing) from the scores."""
    n_est, n_pred = proto.n_est, proto.n_pred
    (geo, mse, zerr), preds = scores.arrays()
    specs = scores.specs

    def sub(mask):
        return summarize_all((geo[mask], mse[mask], zerr[mask]), {k: (g[mask], m[mask]) for k, (g, m) in preds.items()},
                             n_est)

    overall = summarize_all((geo, mse, zerr), preds, n_est)
    weeks_arr, groups_arr = np.array([s.week for s in specs]), np.array([s.group for s in specs])
    full = {k: np.concatenate([geo[:, :n_est], g], axis=1).mean(0).tolist() for k, (g, _) in preds.items()}
    per_timestep = {"t": list(range(1, n_est + n_pred + 1)), "phase": ["estimation"] * n_est + ["prediction"] * n_pred,
                    "model_deg": geo.mean(0).tolist(), "model_mse_deg2": mse.mean(0).tolist(),
                    "model_z_mae_mm": zerr.mean(0).tolist()}
    for k in preds:
        per_timestep[f"{k}_deg"] = full[k]
    for k in ("zero_velocity", "ar"):
        per_timestep[f"{k}_mse_deg2"] = np.concatenate([mse[:, :n_est], preds[k][1]], 1).mean(0).tolist()
    on_truth = {}
    for k, errs in scores.truth.items():
        e = np.asarray(errs)
        on_truth.update({f"{k}_osp_deg": mean(e[:, 0]), f"{k}_msp_deg": mean(e)})
    on_truth["note"] = ("zero velocity, AR and the linear extrapolator fed the true poses of the 10 estimation "
                        "timesteps: how predictable the motion is, independent of the model")
    msp_seq = geo[:, n_est:].mean(1)
    k_ex = int(np.argmin(np.abs(msp_seq - np.median(msp_seq))))   # the median-MSP sequence
    est, pred, truth, outs = scores.examples[k_ex]
    s = specs[k_ex]
    example = {"week": s.week, "group": s.group, "index": s.index, "seed": list(s.seed),
               "truth": np.asarray(truth, float).tolist(), "est": np.asarray(est, float).tolist(),
               "pred": np.asarray(pred, float).tolist(), **{k: np.asarray(v).tolist() for k, v in outs.items()},
               "est_deg": float(geo[k_ex, :n_est].mean()), "msp_deg": float(msp_seq[k_ex])}
    infos = predictor_infos(scores.predictors)
    metrics = dict(overall)
    metrics.update({
        "per_timestep": per_timestep,
        "per_speed": {g[0]: sub(groups_arr == g[0]) for g in proto.groups},
        "per_week": {str(w): sub(weeks_arr == w) for w in proto.weeks},
        "lost_slice_probe": probe.summary(),
        "distribution": {"est_deg": distribution(geo[:, :n_est].mean(1)), "osp_deg": distribution(geo[:, n_est]),
                         "msp_deg": distribution(msp_seq)},
        "baselines_on_truth": on_truth,
        "lin_truth_msp_deg": on_truth.get("lin_msp_deg", float("nan")),
        "linear_predictor": {k: v for k, v in infos.get("lin", {}).items() if k not in ("label", "on_truth")},
        "predictors": infos,
        "msp_zero_velocity_fraction": (overall["msp_deg"] / overall["zero_velocity_msp_deg"]
                                       if overall["zero_velocity_msp_deg"] > 0 else float("nan")),
        "targets": {k: {"description": d, "met": bool(f(overall))} for k, (d, f) in TARGETS.items()},
        "msp_zero_velocity_ratio": (overall["zero_velocity_msp_deg"] / overall["msp_deg"]
                                    if overall["msp_deg"] > 0 else float("inf")),
        "seed": int(proto.seed),
        "example_sequence": example,
    })
    return Evaluation(metrics=metrics, specs=specs, geo=geo, mse=mse, zerr=zerr,
                      predictor_geo={k: g for k, (g, _) in preds.items()}, example=example)
