# SPDX-License-Identifier: Apache-2.0
"""The steering entry point of the Python package: dpmt.Tracker over dpmt_tracker_* (see the
package's docstring and include/dpmt/dpmt.h, "steering")."""
from __future__ import annotations

import ctypes as C
from dataclasses import dataclass

import numpy as np

from . import _capi
from . import PRECISIONS, Model, SliceFrame, _as_slice, _check, _check_centring, _check_config, _frame, _Handle, _lib

_lib.dpmt_tracker_default_config.restype = _capi.TrackerConfig
#: the tracker's default gate (degrees), persistence, ramp (degrees) and anchors:
#: DPMT_TRACKER_DEFAULT_GATE_DEG, _PERSISTENCE, _RAMP_DEG, _GATE_ANCHORS
DEFAULT_GATE_DEG = float(_lib.dpmt_tracker_default_config().gate_deg)
DEFAULT_PERSISTENCE = int(_lib.dpmt_tracker_default_config().persistence)
DEFAULT_RAMP_DEG = float(_lib.dpmt_tracker_default_config().ramp_deg)
DEFAULT_GATE_ANCHORS = int(_lib.dpmt_tracker_default_config().gate_anchors)


@dataclass
class TrackerResult:
    """What the tracker made of one pushed slice: the model's pose in the acquired frame, the
    anatomy's world rotation (angle-axis radians; for a lost slice the prediction), the
    tracker's brain centre (world mm: the mask-area-weighted mean of the last window's slice
    centres, about which planes are steered) and this slice's own centre (its mask's centroid
    plus the estimated through-plane offset), the reference's slice index (-1 while every slice
    was lost) and the estimated motion since the reference (degrees)."""
    slice_index: int
    lost: bool
    estimate: np.ndarray
    rotation_world: np.ndarray
    brain_centre_mm: np.ndarray
    slice_centre_mm: np.ndarray
    reference_slice: int
    motion_deg: float
    beyond_gate: int
    canvas_centre_mm: np.ndarray = None   # (2,) mm from the slice centre along a, b
    predictions: np.ndarray = None        # (horizon, 4) in the frame the slice was acquired on
    gate_motion_deg: float = 0.0          # what the gate measured: the mean rotation from the anchors


class Tracker(_Handle):
    """The steering entry point (dpmt_tracker_*): owns a streaming session, the reference pose,
    the world poses and the policy. For each slice t: ``plane = tracker.next_plane(planned[t])``
    (not needed for t = 0), acquire slice t on ``plane``, ``tracker.push(pixels, spacing_mm,
    mask=..., frame=plane)``. ``next_plane`` returns the planned plane itself while steering would
    not help (no reference yet, or the prediction or one of the last ``persistence`` estimates
    moved less than ``gate_deg``, each measured as its mean rotation from the first
    ``gate_anchors`` slices); ``last_steered`` says which it was. With ``ramp_deg`` > 0 the gate
    is soft: a prediction that moved m degrees is steered a fraction min(1, (m - gate_deg) /
    ramp_deg) of the way."""

    _destroy = "dpmt_tracker_destroy"

    def __init__(self, model: Model, window: int = 0, threads: int = 1, precision: str = "fp32",
                 gate_deg: float = DEFAULT_GATE_DEG, persistence: int = DEFAULT_PERSISTENCE, horizon: int = 1,
                 reference: int = -1, ramp_deg: float = DEFAULT_RAMP_DEG, gate_anchors: int = DEFAULT_GATE_ANCHORS):
        _check_config(precision, window=window, threads=threads, persistence=persistence, horizon=horizon,
                      reference=reference, gate_anchors=gate_anchors)
        self.model = model  # keeps the model alive
        self._h = C.c_void_p()
        cfg = _capi.TrackerConfig(int(window), int(threads), PRECISIONS[precision], float(gate_deg), int(persistence),
                                  int(horizon), int(reference), float(ramp_deg), int(gate_anchors))
        _check(_lib.dpmt_tracker_create(model._h, C.byref(cfg), C.byref(self._h)))
        self.gate_deg, self.persistence = float(gate_deg), int(persistence)
        self.ramp_deg, self.gate_anchors = float(ramp_deg), int(gate_anchors)
        self.last_steered = False

    def push(self, pixels, spacing_mm, mask=None, frame: SliceFrame = None) -> TrackerResult:
        """Pushes the slice acquired on ``frame`` (pixels None: a lost slice); see Session.push
        for pixels, spacing_mm and mask."""
        if frame is None:
            raise ValueError("Tracker.push needs the frame the slice was acquired on (frame=SliceFrame)")
        f = frame._c()
        r = _capi.TrackerResult()
        if pixels is None:
            _check(_lib.dpmt_tracker_push(self._h, None, C.byref(f), C.byref(r)))
        else:
            sl, _keep = _as_slice(pixels, spacing_mm, mask, None)
            _check_centring(self.model, mask)
            _check(_lib.dpmt_tracker_push(self._h, C.byref(sl), C.byref(f), C.byref(r)))
        return TrackerResult(int(r.slice_index), bool(r.lost), np.array(r.estimate[:], np.float32),
                             np.array(r.rotation_world[:], np.float64), np.array(r.brain_centre_mm[:], np.float64),
                             np.array(r.slice_centre_mm[:], np.float64), int(r.reference_slice), float(r.motion_deg),
                             int(r.beyond_gate), np.array(r.canvas_centre_mm[:], np.float32),
                             np.ctypeslib.as_array(r.predictions, (r.horizon, 4)).copy(), float(r.gate_motion_deg))

    def next_plane(self, planned: SliceFrame) -> SliceFrame:
        """The plane to excite for the next acquisition, planned on ``planned``."""
        f = planned._c()
        out = _capi.SliceFrame()
        steered = C.c_int()
        _check(_lib.dpmt_tracker_next_plane(self._h, C.byref(f), C.byref(out), C.byref(steered)))
        self.last_steered = bool(steered.value)
        return _frame(out)
