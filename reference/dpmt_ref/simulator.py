"""Simulated fetal-brain slice acquisitions (docs/DESIGN.md sections 2, 3 and 6).

World frame: the volume's RAS world frame in mm (``nib.as_closest_canonical``),
which doubles as the fixed scanner frame.  The brain centre ``c`` is the
centroid of the brain mask in world mm.

Motion: at timestep t the anatomy has rotation ``R_t`` about ``c``; anatomy
point a appears at ``c + R_t (a - c)``.  Slice planes are fixed in the world:

* plane t has normal ``n`` and offset ``s_t`` from ``c`` along ``n``;
* pixel (a, b) of an S x S slice (array index ``[a, b]``) lies at world point
  ``x = c + s_t n + u e_u + v e_v`` with ``u = (a + 0.5 - S/2) d``,
  ``v = (b + 0.5 - S/2) d`` and ``d = 128 / S`` mm;
* its value is ``V(c + R_t^T (x - c))``, trilinear, zero outside the volume.

======== =========== ================ ================
normal   n           e_u (array a)    e_v (array b)
======== =========== ================ ================
coronal  +y (ant.)   +x (right)       +z (superior)
axial    +z (sup.)   +x (right)       +y (anterior)
sagittal +x (right)  +y (anterior)    +z (superior)
======== =========== ================ ================

Pose of timestep t: ``[rx, ry, rz, z]`` with ``(rx, ry, rz)`` the angle-axis
vector of ``R_t`` (radians, norm in [0, pi]) and ``z = s_t + 64`` (mm).

Slice offsets: ``s_t = s_0 + t * gap`` (gap 5 mm) for all ``n_est + n_pred``
timesteps.  ``s_0`` rule (documented choice): let ``[lo, hi]`` be the extent of
the brain mask along ``n`` relative to ``c`` (unrotated anatomy) and
``E = hi - lo``.  The centre of the estimation window,
``s_0 + (n_est - 1) * gap / 2``, is drawn uniformly in
``[lo + 0.4 E, lo + 0.6 E]`` (``window_band``), then ``s_0`` is clamped to
``>= -64`` so every ``z`` is ``>= 0``.  (The paper kept slices in 40-90 % of
the extent; 10 slices x 5 mm = 45 mm do not fit in half of a 21-week brain,
so the window is centred on the middle band instead.)

Synthetic motion: ``R_t = R_mov(t) @ R_init``.  ``R_init`` = scipy
``Rotation.from_euler('xyz', angles, degrees=True)`` (lower case 'xyz' =
extrinsic, i.e. ``Rz @ Ry @ Rx``), each angle uniform in ``+-init_range_deg``.
``R_mov(t)`` = the same Euler convention applied to three
``scipy.interpolate.CubicSpline`` curves (default not-a-knot ends), each
interpolating K control values, uniform in ``+-motion_range_deg``, placed at
``numpy.linspace(0, T - 1, K)``; the spline is evaluated at t = 0 .. T-1.

Recorded motion: ``R_t = R(amplitude * r_traj[start + t]) @ R_init``.

Random draws, in this order, from one ``numpy.random.Generator``: speed K (when
not given, synthetic only), the 3 initial Euler angles, the K x 3 control
values (synthetic) or the start row (recorded, when ``trajectory_start`` is
None), the window centre (when ``s0`` is None).  Same seed -> identical output.
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np
from scipy import ndimage
from scipy.interpolate import CubicSpline

from .geometry import euler_to_matrix, matrix_to_rotvec, rotvec_to_matrix

__all__ = [
    "FOV_MM", "Z_OFFSET_MM", "DEFAULT_GAP_MM", "PLANES", "plane_axes",
    "Volume", "atlas_volume", "colin27_volume", "default_atlas_dir", "COLIN27_PATH",
    "draw_speed", "synthetic_motion", "Trajectory", "load_trajectory", "recorded_motion",
    "draw_s0", "render_slices", "render_centred", "render_acquisition", "plane_points", "CENTRINGS",
    "T2LIKE_KNOTS",
    "SimulatedSequence", "simulate_sequence", "SimulatedBatch", "simulate_batch",
]

FOV_MM = 128.0
Z_OFFSET_MM = 64.0
DEFAULT_GAP_MM = 5.0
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

    def sample(self, points) -> np.ndarray:
        """Trilinear values at world points (..., 3); zero outside (float32)."""
        v = self.world_to_voxel(points)
        coords = np.moveaxis(v, -1, 0).reshape(3, -1)
        out = ndimage.map_coordinates(self.data, coords, order=1, mode="constant", cval=0.0,
                                      output=np.float32, prefilter=False)
        return out.reshape(v.shape[:-1])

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


# --------------------------------------------------------------------------- motion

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


def draw_s0(rng: np.random.Generator, volume: Volume, normal: str = "coronal", n_est: int = 10,
            gap: float = DEFAULT_GAP_MM, window_band=(0.4, 0.6)) -> float:
    """Offset of the first slice (module doc rule): window centre uniform in
    ``[lo + band0 E, lo + band1 E]``, clamped so ``s_0 >= -64``."""
    lo, hi = volume.extent(normal)
    e = hi - lo
    m = rng.uniform(lo + window_band[0] * e, lo + window_band[1] * e)
    return float(max(m - (n_est - 1) * gap / 2.0, -Z_OFFSET_MM))


# --------------------------------------------------------------------------- rendering

def _grid(size: int, fov_mm: float = FOV_MM) -> np.ndarray:
    d = fov_mm / size
    return (np.arange(size, dtype=np.float64) + 0.5 - size / 2.0) * d


def plane_points(centre, offsets, size: int = 128, normal: str = "coronal",
                 fov_mm: float = FOV_MM) -> np.ndarray:
    """World points (T, S, S, 3) of the fixed slice planes with offsets (T,)."""
    n, eu, ev = plane_axes(normal)
    g = _grid(size, fov_mm)
    s = np.asarray(offsets, np.float64).reshape(-1)
    return (np.asarray(centre, np.float64)
            + s[:, None, None, None] * n
            + g[None, :, None, None] * eu
            + g[None, None, :, None] * ev)


def render_slices(volume: Volume, rotations, offsets, size: int = 128, normal: str = "coronal",
                  fov_mm: float = FOV_MM, scale: float = 1.0) -> np.ndarray:
    """Slices (T, S, S) float32: pixel [a, b] of slice t is
    ``V(c + R_t^T (x - c) / scale)`` at the plane point x (module doc; ``scale`` scales the
    anatomy about its centre). One ``map_coordinates`` call for all slices."""
    R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    s = np.asarray(offsets, np.float64).reshape(-1)
    if R.shape[0] != s.shape[0]:
        raise ValueError(f"{R.shape[0]} rotations but {s.shape[0]} offsets")
    zero = np.zeros((R.shape[0], 2))
    # Pixels farther from the centre than the volume's support radius are 0 for any rotation
    # (|R^T q| = |q|): only the others are sampled (same values, faster).
    return _trilinear(volume.data, _plane_voxel_coords(volume, R, s, size, normal, fov_mm, zero, scale),
                      _radius2(s, size, fov_mm, zero), (volume.support_radius * scale) ** 2)


#: Canvas centring conventions (docs/DESIGN.md section 3): "slice_mask" centres each slice's canvas on
#: the centroid of its own brain-mask cross-section and zeroes the pixels outside the mask
#: (what a scanner's per-slice brain extraction gives); "brain_centre" centres every canvas
#: on the projection of the 3-D brain centre (the earlier convention, which needs that centre).
CENTRINGS = ("brain_centre", "slice_mask")


def _plane_voxel_coords(volume: Volume, R: np.ndarray, s: np.ndarray, size: int, normal: str,
                        fov_mm: float, shift_uv: np.ndarray, scale: float) -> np.ndarray:
    """Voxel coordinates (T, S, S, 3) of the planes of :func:`render_slices`, each moved
    in-plane by ``shift_uv[t]`` (mm along e_u, e_v), for an anatomy scaled by ``scale``."""
    n, eu, ev = plane_axes(normal)
    g = _grid(size, fov_mm)
    Minv = volume.inv_affine[:3, :3]
    b = Minv @ volume.centre + volume.inv_affine[:3, 3]
    A = Minv[None] @ np.swapaxes(R, 1, 2) / scale              # world offset -> voxel offset
    gu = g[None, :] + shift_uv[:, 0:1]                           # (T, S)
    gv = g[None, :] + shift_uv[:, 1:2]
    return (b[None, None, None, :]
            + (s[:, None] * (A @ n))[:, None, None, :]
            + (A @ eu)[:, None, None, :] * gu[:, :, None, None]
            + (A @ ev)[:, None, None, :] * gv[:, None, :, None])


def _trilinear(array: np.ndarray, coords: np.ndarray, radius2: np.ndarray, limit2: float):
    """Trilinear samples of ``array`` at voxel coordinates (T, S, S, 3), zero outside; points
    with ``radius2`` (squared distance from the brain centre) above ``limit2`` are outside the
    support of any rotation of the volume and are 0 without sampling."""
    keep = radius2 <= limit2
    out = np.zeros(coords.shape[:-1], np.float32)
    if keep.any():
        out[keep] = ndimage.map_coordinates(array, np.ascontiguousarray(coords[keep].T), order=1, mode="constant",
                                            cval=0.0, output=np.float32, prefilter=False)
    return out


def _radius2(s, size, fov_mm, shift_uv):
    g = _grid(size, fov_mm)
    gu = g[None, :] + shift_uv[:, 0:1]
    gv = g[None, :] + shift_uv[:, 1:2]
    return (s * s)[:, None, None] + (gu * gu)[:, :, None] + (gv * gv)[:, None, :]


def render_centred(volume: Volume, rotations, offsets, size: int = 128, normal: str = "coronal",
                   fov_mm: float = FOV_MM, scale: float = 1.0):
    """Mask-centred canvases (docs/DESIGN.md sections 3-4, ``centring = "slice_mask"``).

    For each plane t the brain mask is first sampled on the plane's S x S grid centred on the
    projection of the brain centre; the canvas is then sampled again centred on the centroid
    of that cross-section (the mean in-plane position of its mask pixels), and pixels outside
    the mask are zero. Both are sampled trilinear from :meth:`Volume.canvas_volume` (the
    volume low-pass filtered and decimated for the canvas pixel size), the mask thresholded
    at 0.5. A plane whose cross-section is empty gives an all-zero
    slice (a lost slice). ``scale`` scales the anatomy about its centre (augmentation).

    Returns ``(slices (T, S, S) float32, masks (T, S, S) bool, centres_uv (T, 2) mm)``, the
    centroid offsets from the projection of the brain centre along (e_u, e_v)."""
    R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    s = np.asarray(offsets, np.float64).reshape(-1)
    if R.shape[0] != s.shape[0]:
        raise ValueError(f"{R.shape[0]} rotations but {s.shape[0]} offsets")
    if not scale > 0:
        raise ValueError(f"anatomy scale must be positive, got {scale}")
    T = R.shape[0]
    g = _grid(size, fov_mm)
    zero = np.zeros((T, 2))
    vol = volume.canvas_volume(fov_mm / size)
    lim2 = (vol.support_radius * scale) ** 2
    m0 = _trilinear(vol.mask, _plane_voxel_coords(vol, R, s, size, normal, fov_mm, zero, scale),
                    _radius2(s, size, fov_mm, zero), lim2) > 0.5
    cnt = m0.sum(axis=(1, 2))
    cu = np.where(cnt > 0, (m0.sum(axis=2) * g[None, :]).sum(axis=1) / np.maximum(cnt, 1), 0.0)
    cv = np.where(cnt > 0, (m0.sum(axis=1) * g[None, :]).sum(axis=1) / np.maximum(cnt, 1), 0.0)
    shift = np.stack([cu, cv], axis=1)
    coords = _plane_voxel_coords(vol, R, s, size, normal, fov_mm, shift, scale)
    r2 = _radius2(s, size, fov_mm, shift)
    mask = _trilinear(vol.mask, coords, r2, lim2) > 0.5
    mask[cnt == 0] = False
    img = np.where(mask, _trilinear(vol.data, coords, r2, lim2), 0.0).astype(np.float32)
    return img, mask, shift


def render_acquisition(volume: Volume, rotations, offsets, pixel_mm: float, fov_mm: float = 160.0,
                       normal: str = "coronal", shift_mm=(0.0, 0.0)):
    """Slices as a scanner acquires them: ``pixel_mm`` pixels over a ``fov_mm`` square field of
    view (rounded to whole pixels) on the fixed planes, centred on the projection of the brain
    centre moved by ``shift_mm`` (along e_u, e_v: an off-centre brain), with their brain masks
    (trilinear >= 0.5) and no centring or masking applied (the engine's preprocessing does
    both). Sampled from :meth:`Volume.canvas_volume` of the pixel size. Returns
    ``(slices (T, n, n) float32, masks (T, n, n) bool)``."""
    R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    s = np.asarray(offsets, np.float64).reshape(-1)
    if not (pixel_mm > 0 and fov_mm > 0):
        raise ValueError(f"pixel size and field of view must be positive, got {pixel_mm}, {fov_mm}")
    n = max(2, int(round(fov_mm / pixel_mm)))
    zero = np.zeros((len(s), 2)) + np.asarray(shift_mm, np.float64).reshape(1, 2)
    vol = volume.canvas_volume(pixel_mm)
    coords = _plane_voxel_coords(vol, R, s, n, normal, n * pixel_mm, zero, 1.0)
    r2 = _radius2(s, n, n * pixel_mm, zero)
    lim2 = vol.support_radius ** 2
    img = _trilinear(vol.data, coords, r2, lim2)
    mask = _trilinear(vol.mask, coords, r2, lim2) > 0.5
    return img, mask


def render_plane(volume: Volume, rotation, plane_centre, e_u, e_v, pixel_mm: float, n_pixels: int):
    """One slice on an arbitrary plane of the moving anatomy (closed-loop acquisition): pixel
    (a, b) lies at ``plane_centre + (a + 0.5 - n/2) d e_u + (b + 0.5 - n/2) d e_v`` (world mm)
    and samples the anatomy rotated by ``rotation`` about the brain centre, V(c + R^T (x - c)),
    from :meth:`Volume.canvas_volume` of the pixel size, as :func:`render_acquisition` does.
    Returns ``(slice (n, n) float32, mask (n, n) bool)``."""
    R = np.asarray(rotation, np.float64).reshape(3, 3)
    g = _grid(int(n_pixels), n_pixels * pixel_mm)
    x = (np.asarray(plane_centre, np.float64)[None, None, :] + g[:, None, None] * np.asarray(e_u, np.float64)
         + g[None, :, None] * np.asarray(e_v, np.float64))
    vol = volume.canvas_volume(pixel_mm)
    anatomy = volume.centre + (x - volume.centre) @ R          # c + R^T (x - c), row vectors
    coords = np.moveaxis(vol.world_to_voxel(anatomy), -1, 0).reshape(3, -1)
    sample = lambda a: ndimage.map_coordinates(a, coords, order=1, mode="constant", cval=0.0,  # noqa: E731
                                               output=np.float32, prefilter=False).reshape(x.shape[:2])
    return sample(vol.data), sample(vol.mask) > 0.5


# --------------------------------------------------------------------------- sequences

@dataclass
class SimulatedSequence:
    """One simulated acquisition.  ``poses[t] = [rx, ry, rz, z]`` for all
    ``n_est + n_pred`` timesteps; ``slices`` are the raw (not whitened)
    estimation slices; ``pred_slices`` the prediction-timestep slices when
    ``render_pred`` was set, else None."""
    slices: np.ndarray               # (n_est, S, S) float32
    poses: np.ndarray                # (T, 4) float32
    rotations: np.ndarray            # (T, 3, 3) float64
    offsets: np.ndarray              # (T,) s_t in mm
    s0: float
    speed: Optional[int]             # K, None for recorded motion
    init_euler_deg: np.ndarray       # (3,)
    lost: tuple
    centre: np.ndarray               # (3,) world mm
    normal: str
    size: int
    pixel_mm: float
    gap: float
    n_est: int
    n_pred: int
    trajectory_start: Optional[int] = None
    pred_slices: Optional[np.ndarray] = None
    info: dict = field(default_factory=dict)
    centring: str = "brain_centre"
    masks: Optional[np.ndarray] = None        # (n_render, S, S) bool, slice_mask centring
    centres_uv: Optional[np.ndarray] = None   # (n_render, 2) mm, canvas centre offsets


def _check_lost(lost, n_steps: int) -> tuple:
    out = []
    for t in lost:
        ti = int(t)
        if ti != t or not 0 <= ti < n_steps:
            raise ValueError(f"lost timestep {t} out of range 0..{n_steps - 1}")
        out.append(ti)
    return tuple(sorted(set(out)))


def simulate_sequence(volume: Volume, rng: np.random.Generator, *, size: int = 128,
                      n_est: int = 10, n_pred: int = 10, speed: Optional[int] = None,
                      init_range_deg: float = 60.0, motion_range_deg: float = 30.0,
                      lost: Sequence[int] = (), trajectory=None, trajectory_start: Optional[int] = 0,
                      amplitude: float = 1.0, normal: str = "coronal", gap: float = DEFAULT_GAP_MM,
                      s0: Optional[float] = None, window_band=(0.4, 0.6),
                      render_pred: bool = False, fov_mm: float = FOV_MM,
                      centring: str = "brain_centre", scale: float = 1.0) -> SimulatedSequence:
    """Simulate one acquisition of ``n_est`` slices with truth for
    ``n_est + n_pred`` timesteps (see module doc for every convention).

    ``trajectory``: None for synthetic motion, else a CSV path, a
    :class:`Trajectory` or an (N, 3) angle-axis array (recorded motion; ``speed``
    and ``motion_range_deg`` are then unused).  ``lost``: timesteps whose image
    is all zero.  ``s0``: fixed first offset (mm) instead of the drawn one.
    ``centring``: "brain_centre" (canvas on the projection of the brain centre, the earlier
    convention) or "slice_mask" (:func:`render_centred`: each canvas on its own mask
    cross-section, zero outside the mask; ``masks`` and ``centres_uv`` are then set).
    ``scale``: anatomy scale about the brain centre (augmentation; the poses do not change)."""
    if centring not in CENTRINGS:
        raise ValueError(f"centring must be one of {CENTRINGS}, got {centring!r}")
    if int(size) != size or size < 2:
        raise ValueError(f"size must be an integer >= 2, got {size}")
    if n_est < 1 or n_pred < 0:
        raise ValueError(f"need n_est >= 1 and n_pred >= 0, got {n_est}, {n_pred}")
    plane_axes(normal)
    T = n_est + n_pred
    lost_t = _check_lost(lost, T)
    if trajectory is None:
        R, info = synthetic_motion(rng, T, speed, init_range_deg, motion_range_deg)
    else:
        R, info = recorded_motion(trajectory, rng, T, trajectory_start, amplitude, init_range_deg)
    if s0 is None:
        s0 = draw_s0(rng, volume, normal, n_est, gap, window_band)
    s0 = float(s0)
    if s0 < -Z_OFFSET_MM:
        raise ValueError(f"s0 = {s0} mm gives z < 0; needs s0 >= {-Z_OFFSET_MM}")
    offsets = s0 + gap * np.arange(T, dtype=np.float64)
    n_render = T if render_pred else n_est
    masks = centres = None
    if centring == "slice_mask":
        imgs, masks, centres = render_centred(volume, R[:n_render], offsets[:n_render], size,
                                              normal, fov_mm, scale)
    else:
        imgs = render_slices(volume, R[:n_render], offsets[:n_render], size, normal, fov_mm, scale)
    for t in lost_t:
        if t < n_render:
            imgs[t] = 0.0
            if masks is not None:
                masks[t] = False
    poses = np.empty((T, 4), np.float32)
    poses[:, :3] = matrix_to_rotvec(R)
    poses[:, 3] = offsets + Z_OFFSET_MM
    return SimulatedSequence(
        slices=imgs[:n_est], poses=poses, rotations=R, offsets=offsets, s0=s0,
        speed=info["speed"], init_euler_deg=info["init_euler_deg"], lost=lost_t,
        centre=volume.centre.copy(), normal=normal, size=int(size), pixel_mm=fov_mm / size,
        gap=float(gap), n_est=n_est, n_pred=n_pred,
        trajectory_start=info.get("trajectory_start"),
        pred_slices=imgs[n_est:] if render_pred else None, info=info,
        centring=centring, masks=masks, centres_uv=centres)


@dataclass
class SimulatedBatch:
    slices: np.ndarray         # (B, n_est, S, S) float32 (whitened if requested)
    poses: np.ndarray          # (B, T, 4) float32
    lost: np.ndarray           # (B, T) bool
    volume_index: np.ndarray   # (B,) int
    speed: np.ndarray          # (B,) int, -1 for recorded motion


def simulate_batch(volumes: Sequence[Volume], rng: np.random.Generator, batch: int, *,
                   lost_per_sequence: int = 0, whiten: bool = False, **kw) -> SimulatedBatch:
    """``batch`` sequences for training on the fly, each from a volume picked
    uniformly from ``volumes``.  ``lost_per_sequence`` distinct random
    estimation timesteps per sequence are wiped (added to any ``lost`` in kw);
    ``whiten`` applies :func:`dpmt_ref.preprocess.whiten_stack`.  Other keyword
    arguments go to :func:`simulate_sequence` (e.g. init_range_deg,
    motion_range_deg for a curriculum).  Draw order per sequence: volume index,
    lost timesteps, then :func:`simulate_sequence`'s draws."""
    if isinstance(volumes, Volume):
        volumes = [volumes]
    if len(volumes) == 0:
        raise ValueError("simulate_batch needs at least one volume")
    n_est = kw.get("n_est", 10)
    if not 0 <= lost_per_sequence <= n_est:
        raise ValueError(f"lost_per_sequence must be in 0..{n_est}")
    base_lost = tuple(kw.pop("lost", ()))
    seqs, vidx, lost_masks = [], [], []
    for _ in range(batch):
        i = int(rng.integers(len(volumes)))
        extra = rng.choice(n_est, size=lost_per_sequence, replace=False) if lost_per_sequence else ()
        seq = simulate_sequence(volumes[i], rng, lost=base_lost + tuple(int(t) for t in extra), **kw)
        m = np.zeros(seq.poses.shape[0], bool)
        m[list(seq.lost)] = True
        seqs.append(seq)
        vidx.append(i)
        lost_masks.append(m)
    slices = np.stack([s.slices for s in seqs])
    if whiten:
        from .preprocess import whiten_stack
        slices = whiten_stack(slices)
    return SimulatedBatch(
        slices=slices, poses=np.stack([s.poses for s in seqs]), lost=np.stack(lost_masks),
        volume_index=np.asarray(vidx), speed=np.asarray([-1 if s.speed is None else s.speed
                                                          for s in seqs]))
