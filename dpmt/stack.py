# SPDX-License-Identifier: Apache-2.0
"""Tracking a whole NIfTI stack from Python, as `dpmt track` does from the command line:
``dpmt.track_stack(model, stack, mask=...)``."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .tracker import DEFAULT_GATE_ANCHORS, DEFAULT_GATE_DEG, DEFAULT_PERSISTENCE, DEFAULT_RAMP_DEG, Tracker


@dataclass
class StackTrack:
    """What ``track_stack`` made of a stack, one row per acquisition t (in ``order``):

    - ``order`` (N,): the stack slice index of each acquisition;
    - ``estimates`` (N, 4): each slice's pose in its own slice frame (rx, ry, rz radians, z);
    - ``predictions`` (N, horizon, 4): the poses predicted after t for t + 1 ..., in t's frame;
    - ``rotation_world`` (N, 3): the anatomy's world rotation (angle-axis, radians; NIfTI RAS+);
      for a lost slice the prediction made for it;
    - ``brain_centre_mm`` (N, 3): the tracker's brain centre after t (world mm);
    - ``lost`` (N,) bool;
    - ``next_planes``: for t < N - 1 the plane the tracker would excite for acquisition t + 1
      (a SliceFrame; the planned plane, the stack's own, when its gate holds), ``steered`` (N - 1,)
      whether it moved it;
    - ``reference``: the reference acquisition (-1 when every slice was lost)."""
    order: np.ndarray
    estimates: np.ndarray
    predictions: np.ndarray
    rotation_world: np.ndarray
    brain_centre_mm: np.ndarray
    lost: np.ndarray
    next_planes: list
    steered: np.ndarray
    reference: int


def _volume(x, what: str):
    """(data, affine) of a path or a nibabel image."""
    import nibabel as nib
    img = nib.load(str(x)) if not hasattr(x, "affine") else x
    data = np.asanyarray(img.dataobj)
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(f"{what}: expected a 3-D stack data[i, j, slice], got shape {data.shape}")
    return data, np.asarray(img.affine, np.float64)


def track_stack(model, stack, mask=None, *, order: Optional[Sequence[int]] = None, horizon: int = 10,
                gate_deg: float = DEFAULT_GATE_DEG, persistence: int = DEFAULT_PERSISTENCE, window: int = 0,
                threads: int = 1, precision: str = "fp32", ramp_deg: float = DEFAULT_RAMP_DEG,
                gate_anchors: int = DEFAULT_GATE_ANCHORS) -> StackTrack:
    """Tracks a stack (a NIfTI path or a nibabel image; slices on the third axis) with its brain
    mask (the same, on the same grid; required by mask-centred models) through a dpmt.Tracker,
    slice by slice in ``order`` (default: stored order), each slice turned to the model's
    orientation and placed by the affine. Warns (dpmt.TrainingMismatchWarning) where `dpmt track`
    warns. Returns a StackTrack."""
    data, affine = _volume(stack, "stack")
    m = None
    if mask is not None:
        mdata, maffine = _volume(mask, "mask")
        if mdata.shape != data.shape:
            raise ValueError(f"mask shape {mdata.shape} differs from the stack's {data.shape}")
        if np.max(np.abs(maffine - affine)) > 1e-3:
            raise ValueError("the mask's affine differs from the stack's: not the same grid")
        m = np.asarray(mdata) > 0.5
    elif model.centring == "slice_mask":
        raise ValueError("this model centres each slice on its brain mask (centring slice_mask): give mask=")
    layout = model.stack_layout(affine, data.shape)
    n = data.shape[2]
    order = np.arange(n) if order is None else np.asarray(order, np.int64)
    if order.ndim != 1 or len(order) == 0 or np.any(order < 0) or np.any(order >= n) or len(set(order.tolist())) != len(order):
        raise ValueError(f"order must list distinct slice indices in 0..{n - 1}")
    N = len(order)
    est, pred = np.zeros((N, 4), np.float32), np.zeros((N, horizon, 4), np.float32)
    rot, centre, lost = np.zeros((N, 3)), np.zeros((N, 3)), np.zeros(N, bool)
    planes, steered, reference = [], np.zeros(max(N - 1, 0), bool), -1
    with Tracker(model, window=window, threads=threads, precision=precision, gate_deg=gate_deg,
                 ramp_deg=ramp_deg, gate_anchors=gate_anchors,
                 persistence=persistence, horizon=max(1, horizon)) as tracker:
        for t, k in enumerate(order):
            px = layout.orient(np.asarray(data[:, :, k], np.float32))
            mk = layout.orient(m[:, :, k]) if m is not None else None
            r = tracker.push(px, layout.spacing_mm, mask=mk, frame=layout.frame(int(k)))
            est[t], pred[t] = r.estimate, r.predictions[:horizon]
            rot[t], centre[t], lost[t], reference = r.rotation_world, r.brain_centre_mm, r.lost, r.reference_slice
            if t + 1 < N:
                planes.append(tracker.next_plane(layout.frame(int(order[t + 1]))))
                steered[t] = tracker.last_steered
    return StackTrack(order, est, pred, rot, centre, lost, planes, steered, reference)
