# SPDX-License-Identifier: Apache-2.0
"""Head motion for the simulator (:mod:`simulator`, whose module doc gives the conventions):
synthetic spline motion with the paper's speed distribution, and recorded trajectories from
CSV files.
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from scipy.interpolate import CubicSpline

from .geometry import euler_to_matrix, rotvec_to_matrix


def draw_speed(rng: np.random.Generator, mean: float = 6.4, sd: float = 1.36,
               lo: int = 4, hi: int = 8) -> int:
    """Number of spline control points K as in the paper: round(N(6.4, 1.36)),
    clipped to [4, 8]."""
    return int(np.clip(np.rint(rng.normal(mean, sd)), lo, hi))


def _check_speed(speed: int, n_steps: int) -> int:
    k = int(speed)
    if k != speed or k < 2 or k > n_steps:
        raise ValueError(f"speed (control points K) must be an integer in 2..{n_steps}, got {speed}")
    return k


def synthetic_motion(rng: np.random.Generator, n_steps: int = 20, speed: Optional[int] = None,
                     init_range_deg: float = 60.0, motion_range_deg: float = 30.0):
    """Draw ``R_t = R_mov(t) @ R_init`` for t = 0..n_steps-1 (see module doc).

    Returns ``(rotations (T, 3, 3), info)`` with info keys ``speed``,
    ``init_euler_deg`` (3,), ``control_deg`` (K, 3), ``euler_deg`` (T, 3)."""
    if speed is None:
        speed = draw_speed(rng)
    k = _check_speed(speed, n_steps)
    init = rng.uniform(-init_range_deg, init_range_deg, size=3)
    ctrl = rng.uniform(-motion_range_deg, motion_range_deg, size=(k, 3))
    knots = np.linspace(0.0, n_steps - 1.0, k)
    euler = CubicSpline(knots, ctrl, axis=0)(np.arange(n_steps, dtype=np.float64))
    R = euler_to_matrix(euler) @ euler_to_matrix(init)
    return R, {"speed": k, "init_euler_deg": init, "control_deg": ctrl, "euler_deg": euler}


@dataclass
class Trajectory:
    """A recorded trajectory: per-row angle-axis vectors (radians)."""
    rotvecs: np.ndarray          # (N, 3) float64
    t: np.ndarray                # (N,) the file's t column
    source: str = "<array>"

    def __len__(self) -> int:
        return int(self.rotvecs.shape[0])


def load_trajectory(path) -> Trajectory:
    """Read a CSV with header containing ``t,rx,ry,rz`` (angle-axis radians per
    timestep, one row per timestep in file order; extra columns ignored).
    Raises ``ValueError`` naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path}")
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"trajectory {path}: file is empty (needs header t,rx,ry,rz)")
    header = [h.strip().lower() for h in rows[0]]
    need = ["t", "rx", "ry", "rz"]
    missing = [c for c in need if c not in header]
    if missing:
        raise ValueError(f"trajectory {path}: header {rows[0]} lacks column(s) "
                         f"{', '.join(missing)} (needs t,rx,ry,rz)")
    cols = [header.index(c) for c in need]
    vals = np.empty((len(rows) - 1, 4))
    for i, row in enumerate(rows[1:]):
        for j, c in enumerate(cols):
            try:
                vals[i, j] = float(row[c])
            except (IndexError, ValueError):
                cell = row[c] if c < len(row) else "<missing>"
                raise ValueError(f"trajectory {path}: line {i + 2}, column {need[j]}: "
                                 f"not a number: {cell!r}") from None
            if not math.isfinite(vals[i, j]):
                raise ValueError(f"trajectory {path}: line {i + 2}, column {need[j]}: non-finite value")
    if vals.shape[0] == 0:
        raise ValueError(f"trajectory {path}: no data rows after the header")
    return Trajectory(rotvecs=vals[:, 1:4].copy(), t=vals[:, 0].copy(), source=str(path))


def _as_trajectory(trajectory) -> Trajectory:
    if isinstance(trajectory, Trajectory):
        return trajectory
    if isinstance(trajectory, (str, os.PathLike)):
        return load_trajectory(trajectory)
    r = np.asarray(trajectory, np.float64)
    if r.ndim != 2 or r.shape[1] != 3:
        raise ValueError(f"trajectory array must have shape (N, 3), got {r.shape}")
    return Trajectory(rotvecs=r, t=np.arange(r.shape[0], dtype=np.float64))


def recorded_motion(trajectory, rng: np.random.Generator, n_steps: int = 20,
                    start: Optional[int] = 0, amplitude: float = 1.0,
                    init_range_deg: float = 60.0):
    """``R_t = R(amplitude * r[start + t]) @ R_init``; ``start=None`` draws a
    uniform start row.  Returns ``(rotations (T, 3, 3), info)``."""
    traj = _as_trajectory(trajectory)
    n = len(traj)
    if n < n_steps:
        raise ValueError(f"trajectory {traj.source}: has {n} rows, needs at least {n_steps} "
                         f"(one per timestep)")
    init = rng.uniform(-init_range_deg, init_range_deg, size=3)
    if start is None:
        start = int(rng.integers(0, n - n_steps + 1))
    start = int(start)
    if start < 0 or start + n_steps > n:
        raise ValueError(f"trajectory {traj.source}: start row {start} + {n_steps} timesteps "
                         f"exceeds its {n} rows")
    r = amplitude * traj.rotvecs[start:start + n_steps]
    R = rotvec_to_matrix(r) @ euler_to_matrix(init)
    return R, {"speed": None, "init_euler_deg": init, "trajectory_start": start}
