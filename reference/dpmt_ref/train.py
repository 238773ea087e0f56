# SPDX-License-Identifier: Apache-2.0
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
import os
import sys
import time

import numpy as np
import torch

from .model import DpmtNet, ModelConfig
from .weight_average import WeightAverage
from .training_data import (MOTION_RANGE_DEG, _worker_batch, _worker_init, augment_intensity, curriculum,  # noqa: F401
                            make_batch, training_volumes)
from .training_losses import (_phases, evaluate, lr_at, pose_loss, prefix_pose_loss, prefix_targets,  # noqa: F401
                              rot_loss_at, rotation_loss, rotvec_to_quat)

TEST_WEEKS = {26, 27, 28, 36, 37}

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
    # Your own data instead of the atlas (reference/TRAINING.md, "Training on your own data"):
    # lists of {"image": NIfTI, "mask": NIfTI} (paths relative to the config file's folder),
    # checked before training starts (dpmt_ref.own_volumes). With volumes, val_volumes is
    # required and weeks / val_weeks may not be given.
    "volumes": None,
    "val_volumes": None,
    # Exponential moving average of the weights, updated after every step with this decay
    # (0: off). With it on, validation scores the averaged weights and the checkpoint holds
    # them as "ema_model" beside the training weights; the converter takes the averaged ones.
    "ema_decay": 0.0,
}


def _check_own_volumes(path: str, given: dict, train: dict) -> None:
    for key in ("volumes", "val_volumes"):
        v = train[key]
        if v is not None and (not isinstance(v, list) or not v):
            raise ValueError(f"{path}: train.{key} must be a non-empty list of {{\"image\": PATH, \"mask\": PATH}}")
    if train["volumes"]:
        if not train["val_volumes"]:
            raise ValueError(f"{path}: train.volumes needs train.val_volumes too (volumes of your own, not "
                             f"trained on, for the validation during training)")
        both = [k for k in ("weeks", "val_weeks") if k in given]
        if both:
            raise ValueError(f"{path}: train.volumes replaces the atlas weeks; remove {', '.join('train.' + k for k in both)}")
    elif train["val_volumes"]:
        raise ValueError(f"{path}: train.val_volumes without train.volumes; validation volumes of your own "
                         f"go with training volumes of your own")


def load_config(path: str, volumes=None, val_volumes=None) -> dict:
    """The config at ``path``; ``volumes`` / ``val_volumes`` (lists of (image, mask) pairs, e.g.
    from --volume) replace the config's train.volumes / train.val_volumes."""
    with open(path) as f:
        cfg = json.load(f)
    if "model" not in cfg:
        raise ValueError(f"{path}: needs a 'model' section")
    train = dict(DEFAULTS)
    given = dict(cfg.get("train", {}))
    unknown = set(given) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"{path}: unknown train keys {sorted(unknown)}")
    train.update(given)
    base_dir = os.path.dirname(os.path.abspath(path))
    for key, pairs in (("volumes", volumes), ("val_volumes", val_volumes)):
        if pairs:  # given on the command line: relative to the current folder
            train[key] = [{"image": os.path.abspath(i), "mask": os.path.abspath(m)} for i, m in pairs]
    _check_own_volumes(path, given, train)
    if train["rot_loss"] not in ("mse", "geodesic"):
        raise ValueError(f"{path}: train.rot_loss must be mse or geodesic, not {train['rot_loss']!r}")
    if train["geodesic_from"] is not None and (not isinstance(train["geodesic_from"], int)
                                               or train["geodesic_from"] < 0):
        raise ValueError(f"{path}: train.geodesic_from must be null or a sequence count >= 0, "
                         f"not {train['geodesic_from']!r}")
    if not 0.0 <= float(train["slow_motion_fraction"]) <= 1.0:
        raise ValueError(f"{path}: train.slow_motion_fraction must be in [0, 1], "
                         f"not {train['slow_motion_fraction']!r}")
    bad = TEST_WEEKS & (set(train["weeks"]) | set(train["val_weeks"])) if not train["volumes"] else set()
    if bad:
        raise ValueError(f"{path}: weeks {sorted(bad)} are held out for the final test and may "
                         f"not be used for training or validation")
    return {"model": ModelConfig.from_dict(cfg["model"]), "train": train, "base_dir": base_dir}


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


def run(config_path: str, out: str, max_minutes: float | None, device: str = "cpu", volumes=None,
        val_volumes=None) -> int:
    cfg = load_config(config_path, volumes, val_volumes)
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


class Trainer:
    """One training run in its steps: set-up (data, network, optimiser, resume), a batch, one
    optimisation step, the log line, the validation and the checkpoint; :meth:`loop` runs them
    until the schedule ends, a signal arrives or the invocation's minutes are spent."""

    def __init__(self, cfg, out, device, stop):
        self.mcfg, self.train = cfg["model"], cfg["train"]
        self.device, self.stop = device, stop
        train = self.train
        os.makedirs(out, exist_ok=True)
        torch.set_num_threads(int(train["threads"]))
        self.ckpt_path = os.path.join(out, "checkpoint.pt")
        self.log_path = os.path.join(out, "log.jsonl")
        self.base_dir = cfg.get("base_dir")
        if train["volumes"]:
            print(f"[train] loading {len(train['volumes'])} volumes of your own (validation "
                  f"{len(train['val_volumes'])}), checking each", flush=True)
        else:
            print(f"[train] loading atlas weeks {train['weeks']} (validation {train['val_weeks']})", flush=True)
        self.volumes = training_volumes(train, self.base_dir)
        val_volumes = training_volumes(train, self.base_dir, validation=True)
        self.size = self.mcfg.input_size
        self._build_network()
        self.centring = self.mcfg.centring
        self.amp = self._autocast()
        print(f"[train] centring {self.centring}, decoder {'residual' if self.mcfg.decoder_residual else 'absolute'}, "
              f"bf16 autocast {'on' if self.amp else 'off'}, aux loss {train['aux_loss_weight']}", flush=True)
        self.state = {"seen": 0, "elapsed_s": 0.0, "best_val": None, "history": []}
        self.rng = np.random.default_rng(train["seed"])
        self.ema = None  # WeightAverage with ema_decay
        self._resume()
        if float(train["ema_decay"]) > 0 and self.ema is None:
            self.ema = WeightAverage(self.net, train["ema_decay"])
            print(f"[train] weight average (ema_decay {train['ema_decay']}) starts from the current weights", flush=True)
        vrng = np.random.default_rng(12345)
        self.val = make_batch(val_volumes, vrng, train["val_sequences"], self.size, train,
                              train["init_range_end_deg"], 8, self.centring)[:2]
        self.total = int(train["total_sequences"])
        self.pool, self.pending = None, []

    def _build_network(self):
        mcfg, train = self.mcfg, self.train
        self.net = DpmtNet(mcfg)
        with torch.no_grad():  # start the z heads near the mean slice position
            self.net.enc_heads.pos_z.bias.fill_(64.0 + 20.0)
            # a residual decoder's z is an increment: start it at no change
            self.net.dec_heads.pos_z.bias.fill_(0.0 if mcfg.decoder_residual else 64.0 + 20.0)
        self.net.to(self.device)
        self.aux = AuxHead(mcfg.feature_size(), mcfg.hidden).to(self.device) if train["aux_loss_weight"] > 0 else None
        self.params = list(self.net.parameters()) + (list(self.aux.parameters()) if self.aux is not None else [])
        opt_cls = {"adam": torch.optim.Adam, "rmsprop": torch.optim.RMSprop}[train["optimizer"]]
        self.opt = opt_cls(self.params, lr=train["lr"], weight_decay=train["weight_decay"])

    def _autocast(self) -> bool:
        amp = bool(self.train["amp_bf16"])
        if amp and not str(self.device).startswith("cuda") and not cpu_has_avx512_bf16():
            # Without native bf16 autocast converts in software: no faster, often slower (measured
            # 4 against 7.5 sequences/s on an Ice Lake). Train in fp32 instead, and say so.
            print("[train] warning: amp_bf16 is set but this CPU has no AVX512-BF16; training in fp32", flush=True)
            amp = False
        return amp

    def _resume(self):
        if not os.path.exists(self.ckpt_path):
            return
        ck = torch.load(self.ckpt_path, map_location=self.device)
        self.net.load_state_dict(ck["model"])
        if self.aux is not None and "aux_head" in ck:
            self.aux.load_state_dict(ck["aux_head"])
        self.opt.load_state_dict(ck["optimizer"])
        self.state = ck["state"]
        self.rng.bit_generator.state = ck["rng"]
        if ck.get("ema_model") is not None and float(self.train["ema_decay"]) > 0:
            self.ema = WeightAverage(self.net, self.train["ema_decay"],
                                     {k: v.to(self.device) for k, v in ck["ema_model"].items()})
        print(f"[train] resumed at {self.state['seen']} sequences, {self.state['elapsed_s'] / 60:.1f} min "
              f"of training so far", flush=True)

    def checkpoint(self, final=False):
        net, aux, state = self.net, self.aux, self.state
        ck = {"config": self.mcfg.to_dict(), "model": {k: v.cpu() for k, v in net.state_dict().items()},
              "ema_model": self.ema.cpu_state() if self.ema is not None else None,
              "optimizer": self.opt.state_dict(),
              "aux_head": ({k: v.cpu() for k, v in aux.state_dict().items()} if aux is not None else None),
              "state": state, "rng": self.rng.bit_generator.state,
              "training_config": {"train": self.train, "seen": state["seen"],
                                  "training_minutes": round(state["elapsed_s"] / 60, 1)}}
        save_checkpoint(self.ckpt_path, ck)
        if final:
            print(f"[train] checkpoint {self.ckpt_path} ({state['seen']} sequences)", flush=True)

    def _start_workers(self):
        train = self.train
        if train["data_workers"] > 0:
            # Simulation is the bottleneck next to a GPU: worker processes make batches ahead.
            import multiprocessing as mp
            self.pool = mp.get_context("fork").Pool(train["data_workers"], _worker_init,
                                                    (self.base_dir, self.size, train, self.centring))

    def batch(self, init_range, speed_max):
        """(images, poses, speeds) of the next batch: simulated here, or by the workers ahead."""
        train = self.train
        if self.pool is None:
            return make_batch(self.volumes, self.rng, train["batch"], self.size, train, init_range, speed_max,
                              self.centring, augment=True)
        index = self.state["seen"] // train["batch"]
        while len(self.pending) < 2 * train["data_workers"]:
            ahead = index + len(self.pending)
            p_ahead = ahead * train["batch"] / self.total
            self.pending.append(self.pool.apply_async(_worker_batch, ((ahead,) + curriculum(train, p_ahead),)))
        return self.pending.pop(0).get()

    def _aux_loss(self, aux_out, x, yt, w):
        # lost slices (all zero) carry no pose information: leave them out of the aux loss
        train, n = self.train, self.train["n_est"]
        seen_t = torch.from_numpy((np.abs(x).reshape(x.shape[0], n, -1).max(axis=2) > 0)
                                  .astype(np.float32)).to(self.device)
        a = aux_out.float()
        per = (((a[..., :3] - yt[:, :n, :3]) ** 2).mean(-1)
               + ((a[..., 3] - yt[:, :n, 3]) / train["z_loss_scale_mm"]) ** 2)
        return ((per * seen_t).sum(1) / seen_t.sum(1).clamp(min=1) * w).sum() / w.sum()

    def step(self, x, y, k):
        """One optimisation step on a batch; returns (estimation loss, prediction loss, aux loss or
        None, the rotation loss kind)."""
        train, device, n = self.train, self.device, self.train["n_est"]
        w = torch.from_numpy(1.0 + train["fast_motion_weight"] * (k - 4) / 4.0).float().to(device)
        with torch.autocast("cuda" if str(device).startswith("cuda") else "cpu", dtype=torch.bfloat16,
                            enabled=self.amp):
            forward = self.net.forward_prefixes if train["prefix_loss"] else self.net
            est, pred, feats = forward(torch.from_numpy(x).to(device), horizon=train["n_pred"], return_features=True)
            aux_out = self.aux(feats) if self.aux is not None else None
        est, pred = est.float(), pred.float()
        yt = torch.from_numpy(y).to(device)
        rot_kind = rot_loss_at(train, self.state["seen"])
        loss_e = pose_loss(est, yt[:, :n], train["z_loss_scale_mm"], w, rot_kind)
        if train["prefix_loss"]:
            loss_p = prefix_pose_loss(pred, prefix_targets(yt, n, train["n_pred"]), train["z_loss_scale_mm"], w,
                                      rot_kind, train["prefix_full_weight"])
        else:
            loss_p = pose_loss(pred, yt[:, n:], train["z_loss_scale_mm"], w, rot_kind)
        loss = loss_e + train["pred_loss_weight"] * loss_p
        loss_a = None
        if aux_out is not None:
            loss_a = self._aux_loss(aux_out, x, yt, w)
            loss = loss + train["aux_loss_weight"] * loss_a
        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, train["grad_clip"])
        self.opt.step()
        if self.ema is not None:
            self.ema.update(self.net)
        return loss_e, loss_p, loss_a, rot_kind

    def log(self, logf, losses, init_range, speed_max, rate, data_share):
        loss_e, loss_p, loss_a, rot_kind = losses
        state = self.state
        eta = (self.total - state["seen"]) / max(rate, 1e-9) / 60
        rec = {"seen": state["seen"], "loss_est": float(loss_e), "loss_pred": float(loss_p),
               "loss_aux": None if loss_a is None else float(loss_a),
               "lr": self.opt.param_groups[0]["lr"], "rot_loss": rot_kind, "init_range": init_range,
               "speed_max": speed_max, "seq_per_s": rate, "data_share": data_share,
               "minutes": state["elapsed_s"] / 60}
        logf.write(json.dumps(rec) + "\n")
        logf.flush()
        print(f"[train] {state['seen']:>7}/{self.total} seq  loss est {float(loss_e):.4f} pred "
              f"{float(loss_p):.4f}  lr {rec['lr']:.2e}  init +-{init_range:.0f} K<={speed_max}  "
              f"{rate:.1f} seq/s  {rec['minutes']:.1f} min  ETA {eta:.0f} min", flush=True)

    def validate(self, logf):
        train, state = self.train, self.state
        # the averaged weights, when there are: the ones the converter ships
        net = self.ema.network() if self.ema is not None else self.net
        m = evaluate(net, self.val, train["n_pred"], self.device)
        if self.ema is not None:
            m["weights"] = "ema"
        m.update(seen=state["seen"], minutes=round(state["elapsed_s"] / 60, 1))
        state["history"].append(m)
        logf.write(json.dumps({"val": m}) + "\n")
        logf.flush()
        where = f"{len(train['val_volumes'])} volumes of your own" if train["volumes"] else f"weeks {train['val_weeks']}"
        print(f"[train] validation ({where}): est {m['est_deg']:.2f} deg  "
              f"OSP {m['osp_deg']:.2f}  MSP {m['msp_deg']:.2f}  z {m['z_mae_mm']:.2f} mm\n"
              f"[train]   one-step by slices seen 1..{len(m['osp_prefix_deg'])}: "
              f"{' '.join(f'{v:.1f}' for v in m['osp_prefix_deg'])}", flush=True)

    def _should_stop(self, t_start, max_minutes) -> bool:
        if self.stop["signal"] is not None:
            print(f"[train] signal {self.stop['signal']}: stopping with a checkpoint", flush=True)
            return True
        if max_minutes is not None and time.time() - t_start > max_minutes * 60:
            print(f"[train] stopping after {max_minutes} min for this invocation", flush=True)
            return True
        return False

    def loop(self, max_minutes) -> int:
        train, state = self.train, self.state
        if state["seen"] >= self.total:
            print(f"[train] the schedule is complete ({state['seen']} of {self.total} sequences): nothing to train; "
                  f"raise total_sequences (and add a restart) in the config to continue", flush=True)
            return 0
        t_start = t_last_ckpt = t_seg = time.time()
        seen_seg, step = state["seen"], 0
        self.net.train()
        logf = open(self.log_path, "a")
        self._start_workers()
        while state["seen"] < self.total and not self._should_stop(t_start, max_minutes):
            init_range, speed_max = curriculum(train, state["seen"] / self.total)
            for g in self.opt.param_groups:
                g["lr"] = lr_at(train, state["seen"])
            t0 = time.time()
            x, y, k = self.batch(init_range, speed_max)
            t_data = time.time() - t0
            losses = self.step(x, y, k)
            now = time.time()
            state["elapsed_s"] += now - t0
            state["seen"] += train["batch"]
            step += 1
            if step % train["log_every"] == 0 or step == 1:  # the first step too: a sign of life
                self.log(logf, losses, init_range, speed_max, (state["seen"] - seen_seg) / max(1e-9, now - t_seg),
                         t_data / max(1e-9, now - t0))
            if state["seen"] // train["val_every_sequences"] != (state["seen"] - train["batch"]) // train["val_every_sequences"]:
                self.validate(logf)
            if now - t_last_ckpt > train["checkpoint_minutes"] * 60:
                self.checkpoint()
                t_last_ckpt = now
        self.checkpoint(final=True)
        logf.close()
        if self.pool is not None:
            self.pool.terminate()
        return 0 if state["seen"] >= self.total else 3


def _run(cfg, out, max_minutes, device, stop):
    return Trainer(cfg, out, device, stop).loop(max_minutes)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, help="training config JSON ({'model':..., 'train':...})")
    ap.add_argument("--out", required=True, help="run directory (checkpoint.pt, log.jsonl)")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="stop this invocation after this many minutes (resume later)")
    ap.add_argument("--device", default="cpu", help="torch device (cpu, cuda); data is simulated on the CPU")
    ap.add_argument("--volume", nargs=2, action="append", metavar=("IMAGE", "MASK"), default=None,
                    help="train on this brain volume and its mask (NIfTI) instead of the atlas; repeat for "
                         "more; replaces the config's train.volumes (reference/TRAINING.md)")
    ap.add_argument("--val-volume", nargs=2, action="append", metavar=("IMAGE", "MASK"), default=None,
                    help="validate on this volume and mask (needed with --volume); repeat for more")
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
        rc = run(args.config, args.out, args.max_minutes, args.device, args.volume, args.val_volume)
    except (ValueError, OSError) as e:
        print(f"dpmt train: error: {e}", file=sys.stderr)
        return 2
    return 0 if rc in (0, 3) else rc


if __name__ == "__main__":
    sys.exit(main())
