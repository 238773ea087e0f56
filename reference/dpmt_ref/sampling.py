# SPDX-License-Identifier: Apache-2.0
"""Trilinear sampling of volumes: the simulator's renderer, compiled with Numba.

A slice of the simulator is a grid of points on a plane through a rotated anatomy, and its
pixels are trilinear samples of the brain image and of its mask at those points. Sampling
was most of the simulator's time with ``scipy.ndimage.map_coordinates`` (about 35 ns per
point and channel, plus building a coordinate array of every point); PyTorch's 3-D
``grid_sample`` is no faster on a CPU. These loops compute each plane point from the plane's
origin and steps and sample all channels at it, which is several times faster
(reference/SIMULATOR.md, "Speed").

Convention: voxel ``i`` along an axis sits at coordinate ``i``; a point at ``x`` blends the
voxels ``floor(x)`` and ``floor(x) + 1``, each taken as 0 outside the array (scipy's
``mode="grid-constant"``). Arithmetic in float64, results float32.
"""
from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError as exc:          # pragma: no cover - the build scripts install it
    raise ImportError("dpmt_ref's simulator needs Numba: apt-get install python3-numba "
                      "(scripts/build.sh installs every dependency)") from exc


@numba.njit(cache=True, nogil=True, inline="always")
def _sample(ch, out, t, i, j, x, y, z):
    """Adds nothing outside: writes out[:, t, i, j] = trilinear samples of ch at (x, y, z)."""
    nc, nx, ny, nz = ch.shape
    x0 = int(np.floor(x))
    y0 = int(np.floor(y))
    z0 = int(np.floor(z))
    if x0 < -1 or y0 < -1 or z0 < -1 or x0 >= nx or y0 >= ny or z0 >= nz:
        return
    fx = x - x0
    fy = y - y0
    fz = z - z0
    for c in range(nc):
        acc = 0.0
        for a in range(2):
            xi = x0 + a
            if xi < 0 or xi >= nx:
                continue
            wa = fx if a == 1 else 1.0 - fx
            for b in range(2):
                yi = y0 + b
                if yi < 0 or yi >= ny:
                    continue
                wb = wa * (fy if b == 1 else 1.0 - fy)
                lo = ch[c, xi, yi, z0] if z0 >= 0 else 0.0
                hi = ch[c, xi, yi, z0 + 1] if z0 + 1 < nz else 0.0
                acc += wb * ((1.0 - fz) * lo + fz * hi)
        out[c, t, i, j] = acc


@numba.njit(cache=True, nogil=True)
def _planes(ch, origin, step_u, step_v, gu, gv, s2, limit2, out):
    """out[:, t, i, j] = samples at origin[t] + gu[t, i] step_u[t] + gv[t, j] step_v[t];
    points whose squared distance from the brain centre, s2[t] + gu^2 + gv^2, exceeds limit2
    are left 0."""
    for t in range(gu.shape[0]):
        for i in range(gu.shape[1]):
            u = gu[t, i]
            ru = s2[t] + u * u
            if ru > limit2:
                continue
            px = origin[t, 0] + u * step_u[t, 0]
            py = origin[t, 1] + u * step_u[t, 1]
            pz = origin[t, 2] + u * step_u[t, 2]
            for j in range(gv.shape[1]):
                v = gv[t, j]
                if ru + v * v > limit2:
                    continue
                _sample(ch, out, t, i, j, px + v * step_v[t, 0], py + v * step_v[t, 1], pz + v * step_v[t, 2])


@numba.njit(cache=True, nogil=True)
def _points(ch, coords, out):
    for k in range(coords.shape[0]):
        _sample(ch, out, 0, 0, k, coords[k, 0], coords[k, 1], coords[k, 2])


def _as_channels(channels) -> np.ndarray:
    ch = np.asarray(channels, np.float32)
    if ch.ndim == 3:
        ch = ch[None]
    if ch.ndim != 4 or ch.shape[0] == 0:
        raise ValueError(f"trilinear: expected (C, X, Y, Z) channels, got shape {ch.shape}")
    return np.ascontiguousarray(ch)


def trilinear(channels, coords) -> np.ndarray:
    """Samples (C, ...) float32 of ``channels`` (C, X, Y, Z; a 3-D array is one channel) at
    voxel coordinates ``coords`` (..., 3)."""
    ch = _as_channels(channels)
    coords = np.asarray(coords, np.float64)
    if coords.shape[-1:] != (3,):
        raise ValueError(f"trilinear: coordinates must end in 3, got shape {coords.shape}")
    flat = np.ascontiguousarray(coords.reshape(-1, 3))
    out = np.zeros((ch.shape[0], 1, 1, flat.shape[0]), np.float32)
    _points(ch, flat, out)
    return out.reshape((ch.shape[0],) + coords.shape[:-1])


def trilinear_planes(channels, origin, step_u, step_v, gu, gv, s2, limit2: float) -> np.ndarray:
    """Samples (C, T, U, V) float32 of ``channels`` on T plane grids: point (t, i, j) is at
    voxel coordinates ``origin[t] + gu[t, i] step_u[t] + gv[t, j] step_v[t]``, and is 0
    without sampling when ``s2[t] + gu[t, i]^2 + gv[t, j]^2 > limit2`` (outside the support
    sphere of the anatomy; ``gu``, ``gv`` and ``s2`` in mm from the brain centre)."""
    ch = _as_channels(channels)
    f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
    origin, step_u, step_v, gu, gv, s2 = map(f64, (origin, step_u, step_v, gu, gv, s2))
    T = gu.shape[0]
    if not (origin.shape == step_u.shape == step_v.shape == (T, 3) and gv.shape[0] == T and s2.shape == (T,)):
        raise ValueError("trilinear_planes: inconsistent plane arrays")
    out = np.zeros((ch.shape[0], T, gu.shape[1], gv.shape[1]), np.float32)
    _planes(ch, origin, step_u, step_v, gu, gv, s2, float(limit2), out)
    return out
