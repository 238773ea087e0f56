# SPDX-License-Identifier: Apache-2.0
"""Rotation helpers shared by the simulator, the trainer and the checks.

Conventions (docs/DESIGN.md section 2):

* A rotation is stored as an angle-axis (rotation) vector ``r = theta * u`` in
  radians, ``theta`` in [0, pi].  Matrices act on column vectors: ``y = R @ x``.
* Euler angles use scipy's ``Rotation.from_euler`` convention.  The default
  sequence ``'xyz'`` (lower case) is *extrinsic*: rotate about the fixed world
  x axis by the first angle, then about world y, then world z, so
  ``R = Rz(c) @ Ry(b) @ Rx(a)``.
* Everything works on arrays with arbitrary leading dimensions:
  vectors ``(..., 3)``, matrices ``(..., 3, 3)``.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "euler_to_matrix",
    "matrix_to_euler",
    "compose_rotvec",
    "geodesic_deg",
    "rotvec_geodesic_deg",
    "rotvec_mse_deg2",
]


def _flat(a: np.ndarray, tail: tuple) -> tuple[np.ndarray, tuple]:
    a = np.asarray(a, dtype=np.float64)
    if a.shape[a.ndim - len(tail):] != tail:
        raise ValueError(f"expected an array of shape (..., {', '.join(map(str, tail))}), got {a.shape}")
    lead = a.shape[: a.ndim - len(tail)]
    return a.reshape((-1,) + tail), lead


def rotvec_to_matrix(rotvec) -> np.ndarray:
    """Angle-axis vectors (..., 3) in radians -> rotation matrices (..., 3, 3)."""
    r, lead = _flat(rotvec, (3,))
    return Rotation.from_rotvec(r).as_matrix().reshape(lead + (3, 3))


def matrix_to_rotvec(matrix) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> angle-axis vectors (..., 3), norm in [0, pi]."""
    m, lead = _flat(matrix, (3, 3))
    return Rotation.from_matrix(m).as_rotvec().reshape(lead + (3,))


def euler_to_matrix(angles, seq: str = "xyz", degrees: bool = True) -> np.ndarray:
    """Euler angles (..., 3) -> matrices (..., 3, 3), scipy convention (see module doc)."""
    a, lead = _flat(angles, (3,))
    return Rotation.from_euler(seq, a, degrees=degrees).as_matrix().reshape(lead + (3, 3))


def matrix_to_euler(matrix, seq: str = "xyz", degrees: bool = True) -> np.ndarray:
    """Matrices (..., 3, 3) -> Euler angles (..., 3), scipy convention."""
    m, lead = _flat(matrix, (3, 3))
    return Rotation.from_matrix(m).as_euler(seq, degrees=degrees).reshape(lead + (3,))


def compose_rotvec(r_a, r_b) -> np.ndarray:
    """Angle-axis of ``R(r_a) @ R(r_b)`` (apply r_b first), broadcast over (..., 3)."""
    a, b = np.broadcast_arrays(np.asarray(r_a, np.float64), np.asarray(r_b, np.float64))
    return matrix_to_rotvec(rotvec_to_matrix(a) @ rotvec_to_matrix(b))


def geodesic_deg(R_a, R_b) -> np.ndarray:
    """Geodesic angle of ``R_a @ R_b^T`` in degrees, broadcast over leading dims.

    Uses atan2(sin, cos) of the relative rotation, which is accurate at 0 and pi
    (arccos of the trace is not accurate near 0).
    """
    R_a = np.asarray(R_a, np.float64)
    R_b = np.asarray(R_b, np.float64)
    if R_a.shape[-2:] != (3, 3) or R_b.shape[-2:] != (3, 3):
        raise ValueError(f"expected (..., 3, 3) matrices, got {R_a.shape} and {R_b.shape}")
    D = R_a @ np.swapaxes(R_b, -1, -2)
    cos = (np.trace(D, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack([D[..., 2, 1] - D[..., 1, 2],
                  D[..., 0, 2] - D[..., 2, 0],
                  D[..., 1, 0] - D[..., 0, 1]], axis=-1)
    sin = np.linalg.norm(w, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def rotvec_geodesic_deg(r_a, r_b) -> np.ndarray:
    """:func:`geodesic_deg` for angle-axis inputs (..., 3)."""
    return geodesic_deg(rotvec_to_matrix(r_a), rotvec_to_matrix(r_b))


def rotvec_mse_deg2(r_est, r_true, axis=None) -> np.ndarray:
    """The paper's table metric: mean squared error of the three angle-axis
    components, converted to degrees, in degrees squared.  ``axis=None`` averages
    over everything; pass e.g. ``axis=-1`` to keep the leading dims."""
    d = np.degrees(np.asarray(r_est, np.float64) - np.asarray(r_true, np.float64))
    return np.mean(d * d, axis=axis)
