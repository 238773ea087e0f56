"""Train the dpmt network on simulated acquisitions (docs/DESIGN.md section 3).

    cd reference && /usr/bin/python3 -m dpmt_ref.train --config ../models/NAME/train_config.json \
        --out ../runs/NAME [--max-minutes 120]

Resumable: the run directory holds `checkpoint.pt` (model, optimiser, RNG, progress, elapsed
training time), written atomically every few minutes and at the end; running the same command
again continues where it stopped. `--max-minutes` bounds one invocation (the schedule is defined
over the whole run, so stopping and resuming does not change it).

Split: training sequences come only from the atlas weeks in `train.weeks` (29-35); the
validation weeks (`train.val_weeks`) must not overlap the held-out test weeks 26-28, 36-37.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch

from .geometry import rotvec_geodesic_deg
from .model import DpmtNet, ModelConfig
from .preprocess import whiten_stack
from .simulator import atlas_volume, draw_speed, simulate_sequence

TEST_WEEKS = {26, 27, 28, 36, 37}
MOTION_RANGE_DEG = 30.0   # the protocol's spline control range (simulator default)

DEFAULTS = {
    "weeks": [29, 30, 31, 32, 33, 34, 35],
    "val_weeks": [24, 25],
    "val_sequences": 64,
    "batch": 32,
    "total_sequences": 200000,
    "optimizer": "adam",
    "lr": 1e-3,
    "lr_min": 1e-5,
    "weight_decay": 0.0,
    "grad_clip": 5.0,
    "n_est": 10,
    "n_pred": 10,
    "lost_per_sequence": 1,
    "init_range_start_deg": 20.0,
    "init_range_end_deg": 60.0,
    "speed_max_start": 4,
    "curriculum_fraction": 0.4,
    "fast_motion_weight": 0.5,
    "z_loss_scale_mm": 10.0,
    "pred_loss_weight": 1.0,
    "seed": 1,
    "threads": 2,
    "checkpoint_minutes": 5.0,
    "log_every": 20,
    "val_every_sequences": 8000,
    "data_workers": 0,
    # bf16 autocast of the forward pass (weights, optimiser and loss stay fp32): about 4x the
    # network step on CPUs with AVX512-BF16 (oneDNN inside PyTorch).
    "amp_bf16": False,
    # Auxiliary per-slice pose loss on the spatial encoder: a training-only head (not in the
    # model file) maps each slice's CNN features to its pose; weight against the main loss.
    "aux_loss_weight": 0.0,
    # Augmentation, drawn per sequence (one subject, one scan): anatomy scale about the brain
    # centre, uniform in 1 +- aug_scale; gamma exp(U(+-aug_gamma)) on intensities normalised
    # to the sequence's maximum; a smooth multiplicative bias field exp(a u + b v + c r^2)
    # with coefficients U(+-aug_bias) over the canvas half-width; a random monotone
    # piecewise-linear intensity remap with probability aug_remap; Gaussian noise per slice
    # with sd U(0, aug_noise) of the maximum, inside the mask. 0 disables each.
    "aug_scale": 0.0,
    "aug_gamma": 0.0,
    "aug_bias": 0.0,
    "aug_remap": 0.0,
    "aug_noise": 0.0,
    # Learning-rate cosine restarts at this many sequences (continuing a run with a larger
    # total_sequences): the cosine then runs from restart_lr (lr when null) at restart_at to
    # lr_min at the new total.
    "restart_at": 0,
    "restart_lr": None,
    # Earlier restarts of a run continued more than once, oldest first, each
    # {"at": sequences, "lr": peak, "until": sequences where its cosine reaches lr_min}: the
    # record of the schedule before restart_at (the first phase runs from lr to lr_min over
    # the first restart's "at").
    "restarts": [],
    # Slow motion: this fraction of training sequences draws its spline control values in
    # +-(motion_range * u), u uniform in [0, 1), instead of the full +-30 degrees, so the
    # decoder also sees slow and near-static motion (recorded head motion is slow).
    "slow_motion_fraction": 0.0,
    # Rotation loss: "mse" (angle-axis components) or "geodesic" (4 sin^2 of half the
    # geodesic angle, / 3; for fine-tuning a converged run, as the paper did).
    "rot_loss": "mse",
    # Geodesic fine-tuning of a continued run: from this many sequences on, the rotation loss
    # is "geodesic" whatever rot_loss says (null: rot_loss throughout). Keeps the record of a
    # run that trained on the component MSE first.
    "geodesic_from": None,
    # Streaming from the first slice: train the decoder from every prefix of the window (the
    # encoder state after slice t predicts slices t + 1 .. t + n_pred), as a streaming session
    # predicts after each push, not only from the full window. The prediction loss is then the
    # mean over prefixes, the full window's weighted prefix_full_weight against 1 for each other.
    "prefix_loss": False,
    "prefix_full_weight": 1.0,
}


def load_config(path: str) -> dict:
    with open(path) as f:
        cfg = json.load(f)
    if "model" not in cfg:
        raise ValueError(f"{path}: needs a 'model' section")
    train = dict(DEFAULTS)
    unknown = set(cfg.get("train", {})) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"{path}: unknown train keys {sorted(unknown)}")
    train.update(cfg.get("train", {}))
    if train["rot_loss"] not in ("mse", "geodesic"):
        raise ValueError(f"{path}: train.rot_loss must be mse or geodesic, not {train['rot_loss']!r}")
    if train["geodesic_from"] is not None and (not isinstance(train["geodesic_from"], int)
                                               or train["geodesic_from"] < 0):
        raise ValueError(f"{path}: train.geodesic_from must be null or a sequence count >= 0, "
                         f"not {train['geodesic_from']!r}")
    if not 0.0 <= float(train["slow_motion_fraction"]) <= 1.0:
        raise ValueError(f"{path}: train.slow_motion_fraction must be in [0, 1], "
                         f"not {train['slow_motion_fraction']!r}")
    bad = TEST_WEEKS & (set(train["weeks"]) | set(train["val_weeks"]))
    if bad:
        raise ValueError(f"{path}: weeks {sorted(bad)} are held out for the final test and may "
                         f"not be used for training or validation")
    return {"model": ModelConfig.from_dict(cfg["model"]), "train": train}


def curriculum(train: dict, progress: float):
    """Initial-rotation range and fastest speed for the fraction `progress` of the run."""
    f = min(1.0, progress / max(1e-9, train["curriculum_fraction"]))
    init = train["init_range_start_deg"] + f * (train["init_range_end_deg"] - train["init_range_start_deg"])
    speed_max = int(round(train["speed_max_start"] + f * (8 - train["speed_max_start"])))
    return init, speed_max


def augment_intensity(img, mask, rng, train, size):
    """Contrast augmentation of one sequence's raw canvases (n, S, S) in place of a copy:
    gamma, bias field, monotone remap, noise (see DEFAULTS); zero outside the mask stays zero."""
    peak = float(img.max())
    if peak <= 0:
        return img
    x = img / peak
    if train["aug_gamma"] > 0:
        x = x ** math.exp(rng.uniform(-train["aug_gamma"], train["aug_gamma"]))
    if train["aug_remap"] > 0 and rng.uniform() < train["aug_remap"]:
        knots = np.concatenate([[0.0], np.sort(rng.uniform(0, 1, 3)), [1.0]])
        vals = np.concatenate([[0.0], np.sort(rng.uniform(0, 1, 3)), [1.0]])
        x = np.interp(x, knots, vals)
    if train["aug_bias"] > 0:
        g = (np.arange(size) + 0.5 - size / 2.0) / (size / 2.0)
        a, b, c = rng.uniform(-train["aug_bias"], train["aug_bias"], 3)
        x = x * np.exp(a * g[:, None] + b * g[None, :] + c * (g[:, None] ** 2 + g[None, :] ** 2))
    if train["aug_noise"] > 0:
        sd = rng.uniform(0, train["aug_noise"])
        x = x + rng.normal(0.0, sd, x.shape)
    return (x * mask).astype(np.float32)


def make_batch(volumes, rng, n, size, train, init_range, speed_max, centring="brain_centre",
               augment=False):
    slices, poses, speeds = [], [], []
    for _ in range(n):
        vol = volumes[int(rng.integers(len(volumes)))]
        k = min(draw_speed(rng), speed_max)
        lost = tuple(int(t) for t in rng.choice(train["n_est"], train["lost_per_sequence"], replace=False))
        scale = 1.0
        if augment and train["aug_scale"] > 0:
            scale = float(rng.uniform(1 - train["aug_scale"], 1 + train["aug_scale"]))
        motion_range = MOTION_RANGE_DEG
        # training batches only: validation keeps the full motion, comparable over the run
        if augment and train["slow_motion_fraction"] > 0 and rng.random() < train["slow_motion_fraction"]:
            motion_range = MOTION_RANGE_DEG * float(rng.uniform(0.0, 1.0))
        seq = simulate_sequence(vol, rng, size=size, n_est=train["n_est"], n_pred=train["n_pred"],
                                speed=k, init_range_deg=init_range, lost=lost, centring=centring,
                                scale=scale, motion_range_deg=motion_range)
        img = seq.slices
        if augment:
            mask = seq.masks if seq.masks is not None else img > 0
            img = augment_intensity(img, mask, rng, train, size)
        slices.append(img)
        poses.append(seq.poses)
        speeds.append(k)
    return (whiten_stack(np.stack(slices)).astype(np.float32), np.stack(poses).astype(np.float32),
            np.asarray(speeds))


_WORKER = {}


def _worker_init(weeks, size, train, centring):
    _WORKER.update(volumes=[atlas_volume(w) for w in weeks], size=size, train=train,
                   centring=centring)


def _worker_batch(job):
    """Batch `index` of the run, from its own seed: independent of which worker makes it."""
    index, init_range, speed_max = job
    w = _WORKER
    rng = np.random.default_rng([w["train"]["seed"], index])
    return make_batch(w["volumes"], rng, w["train"]["batch"], w["size"], w["train"], init_range,
                      speed_max, w["centring"], augment=True)


def rotvec_to_quat(r):
    """Angle-axis vectors (..., 3) -> unit quaternions (..., 4) (w, x, y, z), differentiable
    at 0 (sin(t/2)/t by its series there)."""
    theta2 = (r * r).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2.clamp(min=1e-12))
    small = theta2 < 1e-6
    half_sinc = torch.where(small, 0.5 - theta2 / 48.0, torch.sin(theta / 2) / theta)
    w = torch.where(small, 1.0 - theta2 / 8.0, torch.cos(theta / 2))
    return torch.cat([w, r * half_sinc], dim=-1)


def rotation_loss(pred, true, kind):
    """Per-pose rotation loss (...,): "mse": mean squared angle-axis component difference
    (radians^2, the paper's training loss); "geodesic": 4 sin^2(theta / 2) = 4 (1 - <q, q'>^2)
    of the geodesic angle theta between the rotations (smooth, about theta^2 for small
    angles), the paper's fine-tuning target."""
    if kind == "geodesic":
        dot = (rotvec_to_quat(pred) * rotvec_to_quat(true)).sum(-1)
        return 4.0 * (1.0 - dot * dot) / 3.0   # / 3: the scale of the component MSE for small angles
    return ((pred - true) ** 2).mean(dim=-1)


def pose_loss(pred, true, z_scale, weights, rot_kind="mse"):
    rot = rotation_loss(pred[..., :3], true[..., :3], rot_kind).mean(dim=-1)
    z = (((pred[..., 3] - true[..., 3]) / z_scale) ** 2).mean(dim=-1)
    return ((rot + z) * weights).sum() / weights.sum()


def prefix_targets(poses, n, horizon):
    """(B, n + horizon, 4) poses -> (B, n, horizon, 4): row t holds poses t + 1 .. t + horizon."""
    idx = torch.arange(n, device=poses.device)[:, None] + 1 + torch.arange(horizon, device=poses.device)[None]
    return poses[:, idx]


def prefix_pose_loss(pred, true, z_scale, weights, rot_kind, full_weight):
    """pose_loss over every prefix (pred, true: (B, n, horizon, 4)), the prefixes weighted 1 each
    and the full window full_weight."""
    n = pred.shape[1]
    rot = rotation_loss(pred[..., :3], true[..., :3], rot_kind).mean(dim=-1)  # (B, n)
    z = (((pred[..., 3] - true[..., 3]) / z_scale) ** 2).mean(dim=-1)
    pw = torch.ones(n, device=pred.device)
    pw[-1] = full_weight
    per = ((rot + z) * pw).sum(dim=1) / pw.sum()
    return (per * weights).sum() / weights.sum()


def evaluate(net, val, n_pred, device="cpu"):
    """Validation figures; osp_prefix_deg[t] is the one-step error after t + 1 slices."""
    slices, poses = val
    net.eval()
    with torch.no_grad():
        est, pred = net.forward_prefixes(torch.from_numpy(slices).to(device), horizon=n_pred)
    net.train()
    est, pred = est.cpu().numpy(), pred.cpu().numpy()
    n = slices.shape[1]
    e = rotvec_geodesic_deg(est[..., :3], poses[:, :n, :3])
    p = rotvec_geodesic_deg(pred[:, -1, :, :3], poses[:, n:, :3])
    tgt = prefix_targets(torch.from_numpy(poses), n, n_pred).numpy()
    pp = rotvec_geodesic_deg(pred[..., 0, :3], tgt[..., 0, :3])  # (B, n)
    return {"est_deg": float(e.mean()), "osp_deg": float(p[:, 0].mean()), "msp_deg": float(p.mean()),
            "z_mae_mm": float(np.abs(est[..., 3] - poses[:, :n, 3]).mean()),
            "osp_prefix_deg": [round(float(v), 2) for v in pp.mean(axis=0)]}


def _phases(train):
    """The run's learning-rate phases, oldest first: (start, peak, end) in sequences."""
    restarts = [(int(r["at"]), r.get("lr"), int(r["until"])) for r in train.get("restarts") or []]
    if int(train["restart_at"]) > 0:
        restarts.append((int(train["restart_at"]), train.get("restart_lr"), int(train["total_sequences"])))
    elif restarts:
        raise ValueError("train.restarts records earlier restarts; restart_at must name the latest")
    if not restarts:
        return [(0, float(train["lr"]), int(train["total_sequences"]))]
    phases = [(0, float(train["lr"]), restarts[0][0])]
    for at, peak, until in restarts:
        if at <= phases[-1][0] or until <= at:
            raise ValueError(f"train.restarts: a restart at {at} (until {until}) does not follow the "
                             f"phase starting at {phases[-1][0]}")
        phases.append((at, float(train["lr"] if peak is None else peak), until))
    return phases


def rot_loss_at(train, seen):
    """The rotation loss in force after `seen` sequences (see geodesic_from)."""
    g = train.get("geodesic_from")
    return "geodesic" if g is not None and seen >= g else train["rot_loss"]


def lr_at(train, seen):
    if train.get("schedule", "cosine") == "constant":
        return train["lr"]
    start, peak, end = next(p for p in reversed(_phases(train)) if seen >= p[0])
    progress = (seen - start) / max(1, end - start)
    return train["lr_min"] + 0.5 * (peak - train["lr_min"]) * (1 + math.cos(math.pi * min(1.0, progress)))


class AuxHead(torch.nn.Module):
    """Training-only per-slice pose head on the spatial encoder's features (not exported)."""

    def __init__(self, features: int, hidden: int):
        super().__init__()
        self.hidden = torch.nn.Linear(features, hidden)
        self.out = torch.nn.Linear(hidden, 4)
        with torch.no_grad():
            self.out.bias[3] = 64.0 + 20.0

    def forward(self, f):
        return self.out(torch.tanh(self.hidden(f)))


def cpu_has_avx512_bf16() -> bool:
    """Whether this CPU runs bf16 natively (the avx512_bf16 flag of /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512_bf16" in line.split()
    except OSError:
        pass
    return False


def save_checkpoint(path, state):
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def run(config_path: str, out: str, max_minutes: float | None, device: str = "cpu") -> int:
    cfg = load_config(config_path)
    mcfg, train = cfg["model"], cfg["train"]
    # SIGTERM / SIGINT stop the run after the current step, with a checkpoint: nothing lost.
    import signal
    stop = {"signal": None}

    def _on_signal(signum, frame):
        stop["signal"] = signum
    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return _run(cfg, out, max_minutes, device, stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _run(cfg, out, max_minutes, device, stop):
    mcfg, train = cfg["model"], cfg["train"]
    os.makedirs(out, exist_ok=True)
    torch.set_num_threads(int(train["threads"]))
    ckpt_path = os.path.join(out, "checkpoint.pt")
    log_path = os.path.join(out, "log.jsonl")
    print(f"[train] loading atlas weeks {train['weeks']} (validation {train['val_weeks']})", flush=True)
    volumes = [atlas_volume(w) for w in train["weeks"]]
    val_volumes = [atlas_volume(w) for w in train["val_weeks"]]
    size = mcfg.input_size

    net = DpmtNet(mcfg)
    with torch.no_grad():  # start the z heads near the mean slice position
        net.enc_heads.pos_z.bias.fill_(64.0 + 20.0)
        # a residual decoder's z is an increment: start it at no change
        net.dec_heads.pos_z.bias.fill_(0.0 if mcfg.decoder_residual else 64.0 + 20.0)
    net.to(device)
    aux = AuxHead(mcfg.feature_size(), mcfg.hidden).to(device) if train["aux_loss_weight"] > 0 else None
    params = list(net.parameters()) + (list(aux.parameters()) if aux is not None else [])
    opt_cls = {"adam": torch.optim.Adam, "rmsprop": torch.optim.RMSprop}[train["optimizer"]]
    opt = opt_cls(params, lr=train["lr"], weight_decay=train["weight_decay"])
    centring = mcfg.centring
    amp = bool(train["amp_bf16"])
    if amp and not str(device).startswith("cuda") and not cpu_has_avx512_bf16():
        # Without native bf16 autocast converts in software: no faster, often slower (measured
        # 4 against 7.5 sequences/s on an Ice Lake). Train in fp32 instead, and say so.
        print("[train] warning: amp_bf16 is set but this CPU has no AVX512-BF16; training in fp32", flush=True)
        amp = False
    print(f"[train] centring {centring}, decoder {'residual' if mcfg.decoder_residual else 'absolute'}, "
          f"bf16 autocast {'on' if amp else 'off'}, aux loss {train['aux_loss_weight']}", flush=True)
    state = {"seen": 0, "elapsed_s": 0.0, "best_val": None, "history": []}
    rng = np.random.default_rng(train["seed"])
    if os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location=device)
        net.load_state_dict(ck["model"])
        if aux is not None and "aux_head" in ck:
            aux.load_state_dict(ck["aux_head"])
        opt.load_state_dict(ck["optimizer"])
        state = ck["state"]
        rng.bit_generator.state = ck["rng"]
        print(f"[train] resumed at {state['seen']} sequences, {state['elapsed_s'] / 60:.1f} min "
              f"of training so far", flush=True)
    vrng = np.random.default_rng(12345)
    val = make_batch(val_volumes, vrng, train["val_sequences"], size, train,
                     train["init_range_end_deg"], 8, centring)[:2]

    def checkpoint(final=False):
        ck = {"config": mcfg.to_dict(), "model": {k: v.cpu() for k, v in net.state_dict().items()},
              "optimizer": opt.state_dict(),
              "aux_head": ({k: v.cpu() for k, v in aux.state_dict().items()} if aux is not None else None),
              "state": state, "rng": rng.bit_generator.state,
              "training_config": {"train": train, "seen": state["seen"],
                                  "training_minutes": round(state["elapsed_s"] / 60, 1)}}
        save_checkpoint(ckpt_path, ck)
        if final:
            print(f"[train] checkpoint {ckpt_path} ({state['seen']} sequences)", flush=True)

    total = int(train["total_sequences"])
    t_start = time.time()
    t_last_ckpt = t_start
    t_seg = t_start
    seen_seg = state["seen"]
    step = 0
    net.train()
    logf = open(log_path, "a")
    pool, pending = None, []
    if train["data_workers"] > 0:
        # Simulation is the bottleneck next to a GPU: worker processes make batches ahead.
        import multiprocessing as mp
        pool = mp.get_context("fork").Pool(train["data_workers"], _worker_init,
                                            (train["weeks"], size, train, centring))
    while state["seen"] < total:
        if stop["signal"] is not None:
            print(f"[train] signal {stop['signal']}: stopping with a checkpoint", flush=True)
            break
        if max_minutes is not None and time.time() - t_start > max_minutes * 60:
            print(f"[train] stopping after {max_minutes} min for this invocation", flush=True)
            break
        progress = state["seen"] / total
        init_range, speed_max = curriculum(train, progress)
        for g in opt.param_groups:
            g["lr"] = lr_at(train, state["seen"])
        t0 = time.time()
        if pool is None:
            x, y, k = make_batch(volumes, rng, train["batch"], size, train, init_range, speed_max,
                                 centring, augment=True)
        else:
            index = state["seen"] // train["batch"]
            while len(pending) < 2 * train["data_workers"]:
                ahead = index + len(pending)
                p_ahead = ahead * train["batch"] / total
                pending.append(pool.apply_async(_worker_batch, ((ahead,) + curriculum(train, p_ahead),)))
            x, y, k = pending.pop(0).get()
        t_data = time.time() - t0
        n = train["n_est"]
        w = torch.from_numpy(1.0 + train["fast_motion_weight"] * (k - 4) / 4.0).float().to(device)
        with torch.autocast("cuda" if str(device).startswith("cuda") else "cpu", dtype=torch.bfloat16,
                            enabled=amp):
            forward = net.forward_prefixes if train["prefix_loss"] else net
            est, pred, feats = forward(torch.from_numpy(x).to(device), horizon=train["n_pred"],
                                       return_features=True)
            aux_out = aux(feats) if aux is not None else None
        est, pred = est.float(), pred.float()
        yt = torch.from_numpy(y).to(device)
        rot_kind = rot_loss_at(train, state["seen"])
        loss_e = pose_loss(est, yt[:, :n], train["z_loss_scale_mm"], w, rot_kind)
        if train["prefix_loss"]:
            loss_p = prefix_pose_loss(pred, prefix_targets(yt, n, train["n_pred"]), train["z_loss_scale_mm"], w,
                                      rot_kind, train["prefix_full_weight"])
        else:
            loss_p = pose_loss(pred, yt[:, n:], train["z_loss_scale_mm"], w, rot_kind)
        loss = loss_e + train["pred_loss_weight"] * loss_p
        loss_a = None
        if aux_out is not None:
            # lost slices (all zero) carry no pose information: leave them out of the aux loss
            seen_t = torch.from_numpy((np.abs(x).reshape(x.shape[0], n, -1).max(axis=2) > 0)
                                      .astype(np.float32)).to(device)
            a = aux_out.float()
            per = (((a[..., :3] - yt[:, :n, :3]) ** 2).mean(-1)
                   + ((a[..., 3] - yt[:, :n, 3]) / train["z_loss_scale_mm"]) ** 2)
            loss_a = ((per * seen_t).sum(1) / seen_t.sum(1).clamp(min=1) * w).sum() / w.sum()
            loss = loss + train["aux_loss_weight"] * loss_a
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, train["grad_clip"])
        opt.step()
        now = time.time()
        state["elapsed_s"] += now - t0
        state["seen"] += train["batch"]
        step += 1
        if step % train["log_every"] == 0:
            rate = (state["seen"] - seen_seg) / max(1e-9, now - t_seg)
            eta = (total - state["seen"]) / max(rate, 1e-9) / 60
            rec = {"seen": state["seen"], "loss_est": float(loss_e), "loss_pred": float(loss_p),
                   "loss_aux": None if loss_a is None else float(loss_a),
                   "lr": opt.param_groups[0]["lr"], "rot_loss": rot_kind, "init_range": init_range, "speed_max": speed_max,
                   "seq_per_s": rate, "data_share": t_data / max(1e-9, now - t0),
                   "minutes": state["elapsed_s"] / 60}
            logf.write(json.dumps(rec) + "\n")
            logf.flush()
            print(f"[train] {state['seen']:>7}/{total} seq  loss est {float(loss_e):.4f} pred "
                  f"{float(loss_p):.4f}  lr {rec['lr']:.2e}  init +-{init_range:.0f} K<={speed_max}  "
                  f"{rate:.1f} seq/s  {rec['minutes']:.1f} min  ETA {eta:.0f} min", flush=True)
        if state["seen"] // train["val_every_sequences"] != (state["seen"] - train["batch"]) // train["val_every_sequences"]:
            m = evaluate(net, val, train["n_pred"], device)
            m.update(seen=state["seen"], minutes=round(state["elapsed_s"] / 60, 1))
            state["history"].append(m)
            logf.write(json.dumps({"val": m}) + "\n")
            logf.flush()
            print(f"[train] validation (weeks {train['val_weeks']}): est {m['est_deg']:.2f} deg  "
                  f"OSP {m['osp_deg']:.2f}  MSP {m['msp_deg']:.2f}  z {m['z_mae_mm']:.2f} mm\n"
                  f"[train]   one-step by slices seen 1..{len(m['osp_prefix_deg'])}: "
                  f"{' '.join(f'{v:.1f}' for v in m['osp_prefix_deg'])}", flush=True)
        if now - t_last_ckpt > train["checkpoint_minutes"] * 60:
            checkpoint()
            t_last_ckpt = now
    checkpoint(final=True)
    logf.close()
    if pool is not None:
        pool.terminate()
    return 0 if state["seen"] >= total else 3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, help="training config JSON ({'model':..., 'train':...})")
    ap.add_argument("--out", required=True, help="run directory (checkpoint.pt, log.jsonl)")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="stop this invocation after this many minutes (resume later)")
    ap.add_argument("--device", default="cpu", help="torch device (cpu, cuda); data is simulated on the CPU")
    ap.add_argument("--resume-from", metavar="CHECKPOINT", default=None,
                    help="when the run directory has no checkpoint yet, start from this one (e.g. a "
                         "shipped models/NAME/checkpoint.pt, to continue its training on a fresh machine)")
    args = ap.parse_args(argv)
    try:
        if args.resume_from:
            import shutil
            dst = os.path.join(args.out, "checkpoint.pt")
            if not os.path.isfile(args.resume_from):
                raise ValueError(f"--resume-from {args.resume_from}: no such file")
            if not os.path.exists(dst):
                os.makedirs(args.out, exist_ok=True)
                shutil.copyfile(args.resume_from, dst + ".tmp")
                os.replace(dst + ".tmp", dst)
                # the run's log so far travels with it (a shipped model keeps it beside the
                # checkpoint as training_log.jsonl), so that the log stays whole
                log = os.path.join(os.path.dirname(os.path.abspath(args.resume_from)), "training_log.jsonl")
                if os.path.isfile(log) and not os.path.exists(os.path.join(args.out, "log.jsonl")):
                    shutil.copyfile(log, os.path.join(args.out, "log.jsonl"))
                print(f"[train] starting from {args.resume_from}", flush=True)
        rc = run(args.config, args.out, args.max_minutes, args.device)
    except (ValueError, OSError) as e:
        print(f"dpmt train: error: {e}", file=sys.stderr)
        return 2
    return 0 if rc in (0, 3) else rc


if __name__ == "__main__":
    sys.exit(main())
