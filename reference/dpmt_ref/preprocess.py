"""Slice preprocessing (DESIGN.md section 4), the definition the engine matches.

1. The slice is brought onto the 128 mm x 128 mm, S x S canvas centred on the
   known brain centre (:func:`resample_to_canvas` when the pixel size differs;
   slices from the simulator are already on the canvas).
2. :func:`whiten`: subtract the mean and divide by the standard deviation, both
   over all S*S pixels (population std, ddof=0), computed in float64, output
   float32.

Special cases (exact, so the C++ engine can reproduce them bit for bit in
intent): a slice whose pixels are all equal (``max == min``; this includes the
all-zero "lost" slice and any constant non-zero slice, whose std is 0) becomes
all zeros.  Any NaN or infinity raises ``ValueError``.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["whiten", "whiten_stack", "resample_to_canvas", "FOV_MM"]

FOV_MM = 128.0


def _check_finite(a: np.ndarray, what: str) -> None:
    if not np.all(np.isfinite(a)):
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise ValueError(f"{what} has {bad} non-finite pixel(s) (NaN or inf)")


def whiten(slice2d) -> np.ndarray:
    """Whiten one 2-D slice: (x - mean) / std over all pixels, float32.

    All-equal slices (all zero, or constant: std 0) return zeros.  Raises
    ``ValueError`` for non-finite pixels or a non-2-D input."""
    a = np.asarray(slice2d)
    if a.ndim != 2:
        raise ValueError(f"whiten expects a 2-D slice, got shape {a.shape}")
    return whiten_stack(a)


def whiten_stack(slices) -> np.ndarray:
    """Whiten every 2-D slice of an array (..., H, W) independently (see :func:`whiten`)."""
    a = np.asarray(slices, dtype=np.float64)
    if a.ndim < 2:
        raise ValueError(f"expected (..., H, W), got shape {a.shape}")
    _check_finite(a, "slice")
    lead = a.shape[:-2]
    flat = a.reshape((-1, a.shape[-2] * a.shape[-1]))
    mean = flat.mean(axis=1, keepdims=True)
    std = flat.std(axis=1, keepdims=True)
    const = (flat.max(axis=1) == flat.min(axis=1))[:, None]
    out = np.where(const, 0.0, (flat - mean) / np.where(const, 1.0, std))
    return out.astype(np.float32).reshape(lead + a.shape[-2:])


def resample_to_canvas(slice2d, pixel_mm, size: int = 128, fov_mm: float = FOV_MM) -> np.ndarray:
    """Resample a centred slice to the S x S canvas of pixel size ``fov_mm / size``.

    Input pixel (i, j) of an N x M slice with pixel size (p0, p1) mm lies at
    in-plane offsets ((i + 0.5 - N/2) * p0, (j + 0.5 - M/2) * p1) from the brain
    centre's projection, the same convention as the canvas.  Bilinear, zero
    outside.  ``pixel_mm`` is a number or a pair."""
    a = np.asarray(slice2d, dtype=np.float32)
    if a.ndim != 2:
        raise ValueError(f"expected a 2-D slice, got shape {a.shape}")
    _check_finite(a, "slice")
    p = np.broadcast_to(np.asarray(pixel_mm, np.float64), (2,))
    if np.any(p <= 0):
        raise ValueError(f"pixel size must be positive, got {pixel_mm}")
    d = fov_mm / size
    u = (np.arange(size) + 0.5 - size / 2.0) * d
    ci = u / p[0] + a.shape[0] / 2.0 - 0.5
    cj = u / p[1] + a.shape[1] / 2.0 - 0.5
    if a.shape == (size, size) and np.allclose(p, d):
        return a.copy()
    coords = np.stack(np.meshgrid(ci, cj, indexing="ij"))
    return ndimage.map_coordinates(a, coords, order=1, mode="constant", cval=0.0,
                                   output=np.float32)
