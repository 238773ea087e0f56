# SPDX-License-Identifier: Apache-2.0
"""What the trainer feeds the network (reference/TRAINING.md): the curriculum, simulated batches
with their augmentation, and the worker processes that make batches ahead.
"""
from __future__ import annotations

import math

import numpy as np

from .preprocess import whiten_stack
from .simulator import atlas_volume, draw_speed, simulate_sequence

MOTION_RANGE_DEG = 30.0   # the protocol's spline control range (simulator default)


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
        x = x + np.float32(sd) * rng.standard_normal(x.shape, dtype=np.float32)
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


def training_volumes(train, base_dir=None, validation=False):
    """The run's training (or validation) volumes: the user's own (train["volumes"] /
    train["val_volumes"], checked by own_volumes.load_volumes, paths relative to the config's
    folder) when the config lists them, else the atlas weeks (train["weeks"] / ["val_weeks"])."""
    from .own_volumes import load_volumes
    key = "val_volumes" if validation else "volumes"
    if train.get(key):
        return load_volumes(train[key], base_dir, what=f"train.{key}")
    return [atlas_volume(w) for w in train["val_weeks" if validation else "weeks"]]


def _worker_init(base_dir, size, train, centring):
    _WORKER.update(volumes=training_volumes(train, base_dir), size=size, train=train, centring=centring)


def _worker_batch(job):
    """Batch `index` of the run, from its own seed: independent of which worker makes it."""
    index, init_range, speed_max = job
    w = _WORKER
    rng = np.random.default_rng([w["train"]["seed"], index])
    return make_batch(w["volumes"], rng, w["train"]["batch"], w["size"], w["train"], init_range,
                      speed_max, w["centring"], augment=True)
