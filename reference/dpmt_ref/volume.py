# SPDX-License-Identifier: Apache-2.0
"""Brain volumes for the simulator (:mod:`simulator`, whose module doc gives the frames): a
volume in RAS world mm sampled through its affine, the slice planes' axes, and the CRL fetal
atlas and Colin27 loaders.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy import ndimage

from .sampling import trilinear

COLIN27_PATH = "/usr/share/mricron/templates/ch2bet.nii.gz"

_E = np.eye(3)
#: normal name -> (n, e_u, e_v) unit vectors in world RAS.
PLANES = {
    "coronal": (_E[1], _E[0], _E[2]),
    "axial": (_E[2], _E[0], _E[1]),
    "sagittal": (_E[0], _E[1], _E[2]),
}


def plane_axes(normal: str = "coronal") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, e_u, e_v) for a normal name ('coronal', 'axial' or 'sagittal')."""
    try:
        n, eu, ev = PLANES[normal]
    except KeyError:
        raise ValueError(f"unknown slice normal {normal!r}; use one of {sorted(PLANES)}") from None
    return n.copy(), eu.copy(), ev.copy()


#: A T2-like remap of a T1-weighted adult brain (Colin27) for :meth:`Volume.remapped`: on T1
#: CSF is dark, grey matter mid and white matter bright; on fetal T2 CSF is brightest, the
#: cortex dark and the (unmyelinated) white matter bright. Knots on intensities normalised to
#: the brain's 1st-99th percentiles.
T2LIKE_KNOTS = ((0.0, 0.25, 0.45, 0.6, 0.8, 1.0), (1.0, 0.85, 0.35, 0.45, 0.7, 0.75))

# --------------------------------------------------------------------------- volumes

class Volume:
    """A brain volume in RAS world mm, sampled trilinearly through its affine.

    ``data``: 3-D float32 array; ``affine``: 4x4 voxel -> world (mm);
    ``mask``: brain mask (bool array, same shape) or None for ``data > 0``.
    The mask is only used for the centre ``centre`` (centroid, world mm) and the
    extents along the world axes (``extent``); it is not kept.
    """

    def __init__(self, data, affine, mask=None, name: str = ""):
        data = np.asarray(data, dtype=np.float32)
        if data.ndim == 4 and data.shape[3] == 1:
            data = data[..., 0]
        if data.ndim != 3:
            raise ValueError(f"{name or 'volume'}: expected a 3-D image, got shape {data.shape}")
        if not np.all(np.isfinite(data)):
            raise ValueError(f"{name or 'volume'}: image has non-finite voxels")
        affine = np.asarray(affine, dtype=np.float64)
        if affine.shape != (4, 4) or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
            raise ValueError(f"{name or 'volume'}: invalid affine {affine!r}")
        if mask is None:
            mask = data > 0
        else:
            mask = np.asarray(mask)
            if mask.ndim == 4 and mask.shape[3] == 1:
                mask = mask[..., 0]
            if mask.shape != data.shape:
                raise ValueError(f"{name or 'volume'}: mask shape {mask.shape} != image shape {data.shape}")
            mask = mask.astype(bool)
        if not mask.any():
            raise ValueError(f"{name or 'volume'}: brain mask is empty")
        self.name = name
        self.data = np.ascontiguousarray(data)
        self.affine = affine
        self.inv_affine = np.linalg.inv(affine)
        idx = np.argwhere(mask).astype(np.float64)            # (N, 3) voxel indices
        world = idx @ affine[:3, :3].T + affine[:3, 3]
        self.centre = world.mean(axis=0)
        rel = world - self.centre
        self._lo = rel.min(axis=0)
        self._hi = rel.max(axis=0)
        self.mask_voxels = int(idx.shape[0])
        # The brain mask, kept for per-slice mask rendering (render_centred): a scanner's
        # per-slice brain extraction gives each slice's mask, and the canvas is centred on it.
        self.mask = np.ascontiguousarray(mask.astype(np.float32))
        # Support radius: every point farther than this from the centre samples 0
        # (farthest non-zero voxel + one voxel diagonal for the trilinear support).
        # Rotations about the centre keep distances, so render_slices skips such
        # pixels without changing any value.
        nz = np.argwhere(self.data != 0).astype(np.float64)
        if nz.shape[0]:
            d2 = np.sum((nz @ affine[:3, :3].T + affine[:3, 3] - self.centre) ** 2, axis=1)
            self.support_radius = float(np.sqrt(d2.max()) + np.linalg.norm(affine[:3, :3], 'fro'))
        else:
            self.support_radius = 0.0

    @classmethod
    def load(cls, image_path, mask_path=None) -> "Volume":
        """Load a NIfTI image (and optional mask, binarised at > 0.5) via nibabel,
        reoriented with ``nib.as_closest_canonical``.  No mask: ``data > 0``."""
        import nibabel as nib
        image_path = Path(image_path)
        if not image_path.is_file():
            raise FileNotFoundError(f"image file not found: {image_path}")
        try:
            img = nib.as_closest_canonical(nib.load(str(image_path)))
            data = img.get_fdata(dtype=np.float32)
        except Exception as e:  # nibabel raises several types
            raise ValueError(f"cannot read image {image_path}: {e}") from e
        mask = None
        if mask_path is not None:
            mask_path = Path(mask_path)
            if not mask_path.is_file():
                raise FileNotFoundError(f"mask file not found: {mask_path}")
            try:
                mimg = nib.as_closest_canonical(nib.load(str(mask_path)))
                mdata = mimg.get_fdata(dtype=np.float32)
            except Exception as e:
                raise ValueError(f"cannot read mask {mask_path}: {e}") from e
            if not np.allclose(mimg.affine, img.affine, atol=1e-3):
                raise ValueError(f"mask {mask_path} is not on the same grid as {image_path}")
            mask = mdata > 0.5
        return cls(data, img.affine, mask, name=image_path.name)

    def rescaled(self, scale: float) -> "Volume":
        """The same anatomy scaled by ``scale`` about its centre (same voxels, scaled affine)."""
        if not scale > 0:
            raise ValueError(f"scale must be positive, got {scale}")
        aff = self.affine.copy()
        aff[:3, :3] *= scale
        aff[:3, 3] = self.centre + scale * (self.affine[:3, 3] - self.centre)
        v = Volume(self.data, aff, self.mask > 0.5, name=f"{self.name} x{scale:g}")
        return v

    def remapped(self, knots_in, knots_out) -> "Volume":
        """Intensities inside the mask mapped piecewise-linearly: values are first normalised to
        the mask's 1st-99th percentile range [0, 1], then mapped through (knots_in -> knots_out)
        (e.g. :data:`T2LIKE_KNOTS`); zero outside the mask."""
        m = self.mask > 0.5
        lo, hi = np.percentile(self.data[m], [1, 99])
        x = np.clip((self.data - lo) / max(hi - lo, 1e-12), 0, 1)
        y = np.where(m, np.interp(x, knots_in, knots_out), 0.0).astype(np.float32)
        v = Volume(y, self.affine, m, name=f"{self.name} remapped")
        return v

    def canvas_volume(self, pixel_mm: float) -> "Volume":
        """This volume prepared for rendering canvases of ``pixel_mm`` pixels: when the
        voxels are finer than the pixels by 2.5x or more, Gaussian low-pass filtered
        (sigma 0.85 voxel per halving) and decimated by an integer factor, image and mask
        alike (the mask as a float fraction, thresholded at 0.5 when rendered). Sampling a
        fine volume at coarse pixels aliases; the filtered volume is closer to what the
        engine's anti-aliased resampling of a fine scanner slice gives, and 4-8x smaller,
        which makes rendering about 2x faster. Cached per pixel size."""
        voxel = float(np.min(np.linalg.norm(self.affine[:3, :3], axis=0)))
        factor = max(1, int(pixel_mm / (voxel * 1.25)))
        cache = self.__dict__.setdefault("_canvas_cache", {})
        if factor not in cache:
            if factor == 1:
                cache[factor] = self
            else:
                sigma = 0.85 * (factor / 2.0)
                data = ndimage.gaussian_filter(self.data, sigma)[::factor, ::factor, ::factor]
                mask = ndimage.gaussian_filter(self.mask, sigma)[::factor, ::factor, ::factor]
                aff = self.affine.copy()
                aff[:3, :3] *= factor
                v = Volume(data, aff, mask > 0.5, name=f"{self.name} (/{factor})")
                v.mask = np.ascontiguousarray(mask, dtype=np.float32)
                v.centre = self.centre.copy()   # the centre of the full-resolution mask
                cache[factor] = v
        return cache[factor]

    def extent(self, normal: str = "coronal") -> tuple[float, float]:
        """(lo, hi): extent of the brain mask (voxel centres) along the plane
        normal, relative to the centre, in mm (unrotated anatomy)."""
        n, _, _ = plane_axes(normal)
        k = int(np.argmax(n))
        return float(self._lo[k]), float(self._hi[k])

    def world_to_voxel(self, points) -> np.ndarray:
        """World points (..., 3) mm -> voxel coordinates (..., 3)."""
        p = np.asarray(points, np.float64)
        return p @ self.inv_affine[:3, :3].T + self.inv_affine[:3, 3]

    def channels(self) -> np.ndarray:
        """The image and the mask fraction stacked (2, X, Y, Z) float32, for sampling both at
        once (:func:`sampling.trilinear`). Made once and kept."""
        made = getattr(self, "_channels", None)
        if made is None or made[1] is not self.data or made[2] is not self.mask:
            made = self._channels = (np.stack([self.data, self.mask]).astype(np.float32), self.data, self.mask)
        return made[0]

    def sample(self, points) -> np.ndarray:
        """Trilinear values at world points (..., 3); zero outside (float32)."""
        return trilinear(self.data, self.world_to_voxel(points))[0]

    def __repr__(self) -> str:
        return (f"Volume({self.name!r}, shape={self.data.shape}, "
                f"centre={np.round(self.centre, 2).tolist()})")


def default_atlas_dir() -> Path:
    """``$DPMT_ATLAS_DIR`` if set, else ``<repo>/../shared/data/crl-fetal-atlas``."""
    env = os.environ.get("DPMT_ATLAS_DIR")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[2]
    return repo.parent / "shared" / "data" / "crl-fetal-atlas"


def atlas_volume(week: int, atlas_dir=None) -> Volume:
    """The CRL fetal atlas template of gestational week ``week`` (21..37):
    ``STA{week}.nii.gz`` with ``STA{week}_mask.nii.gz``."""
    d = Path(atlas_dir) if atlas_dir is not None else default_atlas_dir()
    img = d / f"STA{int(week)}.nii.gz"
    mask = d / f"STA{int(week)}_mask.nii.gz"
    if not img.is_file():
        raise FileNotFoundError(f"atlas week {week} not found: {img} (atlas weeks are 21-37)")
    return Volume.load(img, mask if mask.is_file() else None)


def colin27_volume(path=None) -> Volume:
    """Debian's brain-extracted Colin27 template (mricron-data), mask = data > 0."""
    p = Path(path) if path is not None else Path(os.environ.get("DPMT_COLIN27", COLIN27_PATH))
    if not p.is_file():
        raise FileNotFoundError(f"Colin27 template not found: {p} (install Debian package mricron-data)")
    return Volume.load(p, None)
