# SPDX-License-Identifier: Apache-2.0
"""Slice preprocessing (docs/DESIGN.md section 4), the definition the engine matches.

1. The slice is brought onto the 128 mm x 128 mm, S x S canvas: :func:`preprocess_slice` is the
   engine's definition for an acquired slice (centred on its brain mask's centroid and zeroed
   outside the mask for ``slice_mask`` models, on a given brain centre for ``brain_centre``
   models; box-prefiltered bilinear resampling). :func:`resample_to_canvas` is the plain
   bilinear resampling of a brain-centred slice (kept for comparisons). Slices from the
   simulator's canvas renderers are already on the canvas.
2. :func:`whiten`: subtract the mean and divide by the standard deviation, both
   over all S*S pixels (population std, ddof=0), computed in float64, output
   float32.

Special cases (exact, so the C++ engine can reproduce them bit for bit in
intent): a slice whose pixels are all equal (``max == min``; this includes the
all-zero "lost" slice and any constant non-zero slice, whose std is 0) becomes
all zeros.  Any NaN or infinity raises ``ValueError``.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

__all__ = ["whiten", "whiten_stack", "resample_to_canvas", "preprocess_slice", "mask_centroid_mm",
           "FOV_MM"]

FOV_MM = 128.0
MAX_BOX_SAMPLES = 16   # box-prefilter samples per canvas pixel and axis, at most


def _check_finite(a: np.ndarray, what: str) -> None:
    if not np.all(np.isfinite(a)):
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise ValueError(f"{what} has {bad} non-finite pixel(s) (NaN or inf)")


def _slice_and_spacing(slice2d, pixel_mm):
    """A checked 2-D float32 slice (finite pixels) and its pixel size as a positive pair."""
    a = np.asarray(slice2d, dtype=np.float32)
    if a.ndim != 2:
        raise ValueError(f"expected a 2-D slice, got shape {a.shape}")
    _check_finite(a, "slice")
    p = np.broadcast_to(np.asarray(pixel_mm, np.float64), (2,))
    if np.any(p <= 0):
        raise ValueError(f"pixel size must be positive, got {pixel_mm}")
    return a, p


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
    a, p = _slice_and_spacing(slice2d, pixel_mm)
    d = fov_mm / size
    u = (np.arange(size) + 0.5 - size / 2.0) * d
    ci = u / p[0] + a.shape[0] / 2.0 - 0.5
    cj = u / p[1] + a.shape[1] / 2.0 - 0.5
    if a.shape == (size, size) and np.allclose(p, d):
        return a.copy()
    coords = np.stack(np.meshgrid(ci, cj, indexing="ij"))
    return ndimage.map_coordinates(a, coords, order=1, mode="constant", cval=0.0,
                                   output=np.float32)


def mask_centroid_mm(mask, pixel_mm):
    """Centroid of a 2-D mask's nonzero pixels, in mm from the slice's centre along its two
    axes (pixel (a, b) lies at ((a + 0.5 - N/2) p0, (b + 0.5 - M/2) p1)); None when empty."""
    m = np.asarray(mask) != 0
    if not m.any():
        return None
    p = np.broadcast_to(np.asarray(pixel_mm, np.float64), (2,))
    a, b = np.nonzero(m)
    return ((a.mean() + 0.5 - m.shape[0] / 2.0) * p[0], (b.mean() + 0.5 - m.shape[1] / 2.0) * p[1])


def _bilinear(img: np.ndarray, fa: np.ndarray, fb: np.ndarray) -> np.ndarray:
    a0 = np.floor(fa).astype(np.int64)
    b0 = np.floor(fb).astype(np.int64)
    wa, wb = fa - a0, fb - b0
    pad = np.pad(img.astype(np.float64), 1)          # zero outside the slice

    def at(a, b):
        a = np.clip(a + 1, 0, pad.shape[0] - 1)
        b = np.clip(b + 1, 0, pad.shape[1] - 1)
        return pad[a, b]
    return ((1 - wa) * ((1 - wb) * at(a0, b0) + wb * at(a0, b0 + 1))
            + wa * ((1 - wb) * at(a0 + 1, b0) + wb * at(a0 + 1, b0 + 1)))


def preprocess_slice(pixels, pixel_mm, size: int, fov_mm: float = FOV_MM, *, mask=None,
                     centre_mm=(0.0, 0.0), centring: str = "brain_centre", prefilter: bool = True):
    """The engine's preprocessing of one acquired slice (``dpmt_slice``, include/dpmt/dpmt.h):
    returns ``(canvas (S, S) float32, whitened; lost)``.

    ``centring="slice_mask"``: ``mask`` (same shape, nonzero = brain) is required; the canvas
    is centred on the mask's centroid and pixels outside the mask are zero; an empty mask (or
    no brain pixel above zero) is a lost slice. ``"brain_centre"``: the canvas is centred at
    ``centre_mm`` from the slice's centre; no mask. Resampling: canvas pixel (i, j) is the mean
    of ka x kb bilinear samples on an even grid over its d x d footprint, ka = ceil(d / p0)
    (at least 1: plain bilinear when the slice is as coarse as the canvas; at most
    ``MAX_BOX_SAMPLES``), zero outside the
    slice; with a mask, the same mean of the mask's samples must reach 0.5 or the pixel is 0.
    A canvas-sized slice at the canvas pixel size and centre 0 (brain_centre) is copied.
    ``prefilter=False`` (for comparisons only; the engine always filters) samples once per
    canvas pixel."""
    a, p = _slice_and_spacing(pixels, pixel_mm)
    by_mask = centring == "slice_mask"
    if centring not in ("slice_mask", "brain_centre"):
        raise ValueError(f"centring must be slice_mask or brain_centre, got {centring!r}")
    if by_mask:
        if mask is None:
            raise ValueError("slice_mask centring needs the slice's brain mask")
        m = np.asarray(mask) != 0
        if m.shape != a.shape:
            raise ValueError(f"mask shape {m.shape} differs from the slice's {a.shape}")
        c = mask_centroid_mm(m, p)
        q = np.where(m, a, 0.0).astype(np.float64)
        if c is None or not np.any(q != 0):
            return np.zeros((size, size), np.float32), True
    else:
        if mask is not None:
            raise ValueError("brain_centre centring takes a centre, not a mask")
        c = (float(centre_mm[0]), float(centre_mm[1]))
        q = a.astype(np.float64)
        if not np.any(q != 0):
            return np.zeros((size, size), np.float32), True
    d = fov_mm / size
    if not by_mask and a.shape == (size, size) and np.all(p == np.float32(d)) and c == (0.0, 0.0):
        return whiten(a), False
    def samples(pixel):   # at most MAX_BOX_SAMPLES per axis, as in the engine
        r = d / pixel
        return MAX_BOX_SAMPLES if r >= MAX_BOX_SAMPLES else max(1, int(math.ceil(r - 1e-3)))
    ka = samples(p[0]) if prefilter else 1
    kb = samples(p[1]) if prefilter else 1
    g = (np.arange(size) + 0.5 - size / 2.0) * d
    su = g[:, None] + c[0] + ((np.arange(ka) + 0.5) / ka - 0.5) * d          # (S, ka) mm
    sv = g[:, None] + c[1] + ((np.arange(kb) + 0.5) / kb - 0.5) * d          # (S, kb)
    fa = np.clip(su / p[0] + a.shape[0] / 2.0 - 0.5, -4.0, a.shape[0] + 4.0)
    fb = np.clip(sv / p[1] + a.shape[1] / 2.0 - 0.5, -4.0, a.shape[1] + 4.0)
    FA = np.broadcast_to(fa[:, None, :, None], (size, size, ka, kb))
    FB = np.broadcast_to(fb[None, :, None, :], (size, size, ka, kb))
    out = _bilinear(q, FA, FB).mean(axis=(2, 3))
    if by_mask:
        cover = _bilinear(m.astype(np.float64), FA, FB).mean(axis=(2, 3))
        out = np.where(cover < 0.5, 0.0, out)
    return whiten(out.astype(np.float32)), False
