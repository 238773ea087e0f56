# SPDX-License-Identifier: Apache-2.0
"""The trainer's losses, its validation figures and its learning-rate schedule (reference/TRAINING.md).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .geometry import rotvec_geodesic_deg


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
