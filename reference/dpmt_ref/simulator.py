# SPDX-License-Identifier: Apache-2.0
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

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from .geometry import matrix_to_rotvec
from .sampling import trilinear, trilinear_planes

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
# --------------------------------------------------------------------------- volumes (volume.py)
from .volume import (COLIN27_PATH, PLANES, T2LIKE_KNOTS, Volume, atlas_volume, colin27_volume,  # noqa: E402,F401
                     default_atlas_dir, plane_axes)

# --------------------------------------------------------------------------- motion (motion.py)
from .motion import Trajectory, draw_speed, load_trajectory, recorded_motion, synthetic_motion  # noqa: E402,F401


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
    anatomy about its centre). One sampling call for all slices."""
    R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    s = np.asarray(offsets, np.float64).reshape(-1)
    if R.shape[0] != s.shape[0]:
        raise ValueError(f"{R.shape[0]} rotations but {s.shape[0]} offsets")
    return _sample_planes(volume, volume.data[None], R, s, size, normal, fov_mm,
                          np.zeros((R.shape[0], 2)), scale)[0]


#: Canvas centring conventions (docs/DESIGN.md section 3): "slice_mask" centres each slice's canvas on
#: the centroid of its own brain-mask cross-section and zeroes the pixels outside the mask
#: (what a scanner's per-slice brain extraction gives); "brain_centre" centres every canvas
#: on the projection of the 3-D brain centre (the earlier convention, which needs that centre).
CENTRINGS = ("brain_centre", "slice_mask")


def _sample_planes(volume: Volume, channels: np.ndarray, R: np.ndarray, s: np.ndarray, size: int,
                   normal: str, fov_mm: float, shift_uv: np.ndarray, scale: float) -> np.ndarray:
    """Trilinear samples (C, T, S, S) float32 of ``channels`` (C arrays on ``volume``'s voxel
    grid) on the S x S planes of :func:`render_slices`, plane t moved in-plane by
    ``shift_uv[t]`` (mm along e_u, e_v), for an anatomy scaled by ``scale``. Pixels farther
    from the brain centre than the volume's support radius are 0 for any rotation
    (``|R^T q| = |q|``) and are not sampled: same values, faster."""
    n, eu, ev = plane_axes(normal)
    g = _grid(size, fov_mm)
    Minv = volume.inv_affine[:3, :3]
    b = Minv @ volume.centre + volume.inv_affine[:3, 3]
    A = Minv[None] @ np.swapaxes(R, 1, 2) / scale              # world offset -> voxel offset
    limit = volume.support_radius * scale
    return trilinear_planes(channels, b[None] + s[:, None] * (A @ n), A @ eu, A @ ev,
                            g[None] + shift_uv[:, 0:1], g[None] + shift_uv[:, 1:2], s * s, limit * limit)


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
    vol = volume.canvas_volume(fov_mm / size)
    channels = vol.channels()                                    # (image, mask)
    m0 = _sample_planes(vol, channels[1:], R, s, size, normal, fov_mm, np.zeros((T, 2)), scale)[0] > 0.5
    cnt = m0.sum(axis=(1, 2))
    cu = np.where(cnt > 0, (m0.sum(axis=2) * g[None, :]).sum(axis=1) / np.maximum(cnt, 1), 0.0)
    cv = np.where(cnt > 0, (m0.sum(axis=1) * g[None, :]).sum(axis=1) / np.maximum(cnt, 1), 0.0)
    shift = np.stack([cu, cv], axis=1)
    img, frac = _sample_planes(vol, channels, R, s, size, normal, fov_mm, shift, scale)
    mask = frac > 0.5
    mask[cnt == 0] = False
    img = np.where(mask, img, np.float32(0.0))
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
    shift = np.zeros((len(s), 2)) + np.asarray(shift_mm, np.float64).reshape(1, 2)
    vol = volume.canvas_volume(pixel_mm)
    img, frac = _sample_planes(vol, vol.channels(), R, s, n, normal, n * pixel_mm, shift, 1.0)
    return img, frac > 0.5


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
    img, frac = trilinear(vol.channels(), vol.world_to_voxel(anatomy))
    return img, frac > 0.5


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
