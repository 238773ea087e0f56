# SPDX-License-Identifier: Apache-2.0
"""dpmt: deep predictive motion tracking for fetal MRI, the C engine from Python (numpy in,
numpy out).

    import dpmt
    model = dpmt.Model("models/dpmt-fetal64m/dpmt-fetal64m.dpmt")
    with model.session(horizon=10) as session:
        r = session.push(pixels, spacing_mm=(2.0, 2.0), mask=brain)  # pixels[a, b], mm per pixel
        r.estimate       # (4,) pose of this slice: rx, ry, rz (angle-axis, rad), z (mm from the brain centre)
        r.predictions    # (horizon, 4) poses of the next acquisitions
        session.advance()  # between slices: precompute the window's prefix

Runs under Debian's /usr/bin/python3 (numpy from python3-numpy). The engine library is
found at $DPMT_LIB, inside the installed package, at <repo>/build/libdpmt.so, or on the
system library path; its struct layouts are checked against this binding at import.
Errors raise dpmt.Error subclasses carrying the engine's status and message.
"""
from __future__ import annotations

import ctypes as C
import os
import warnings
from dataclasses import dataclass

try:
    import numpy as np
except ModuleNotFoundError as e:  # the python3 first on some PATHs does not see Debian's packages
    raise ImportError("dpmt needs numpy: run it with Debian's /usr/bin/python3 (package python3-numpy), or "
                      "in a venv made with /usr/bin/python3 -m venv --system-site-packages") from e

from . import _capi

__all__ = ["Model", "Session", "Result", "Tracker", "TrackerResult", "track_stack", "StackTrack", "SliceFrame", "StackLayout", "pose_to_world", "prescribe", "slice_to_reference", "Error", "InvalidArgument", "FileError", "IOError_", "BadModel", "Unsupported",
           "OutOfMemory", "BadInput", "StateError", "SelfTestFailed", "InternalError", "library_path",
           "TrainingMismatchWarning", "SpacingWarning", "__version__"]

_lib = _capi.library()
__version__ = _lib.dpmt_version().decode()
library_path = _lib.path

# bf16w, int8w: bf16- and int8-stored matrices (int8 with a scale per row and integer sums), any CPU
PRECISIONS = {"fp32": 0, "bf16": 1, "bf16w": 2, "int8w": 3}
CENTRINGS = {0: "brain_centre", 1: "slice_mask"}
SLICE_NORMALS = {0: "coronal", 1: "axial", 2: "sagittal"}
WORLD_FRAMES = {"RAS": 0, "LPS": 1}


# ------------------------------------------------------------------ errors and warnings (dpmt/errors.py)
from .errors import (_ERRORS, GAP_WARNING_FRACTION, NORMAL_WARNING_DEG, SPACING_RANGE_MM,  # noqa: E402,F401
                     BadInput, BadModel, Error, FileError, InternalError, InvalidArgument, IOError_, OutOfMemory,
                     SelfTestFailed, SpacingWarning, StateError, TrainingMismatchWarning, Unsupported, _mismatch)


def _check(status: int) -> None:
    if status != 0:
        cls = _ERRORS.get(status, Error)
        raise cls(status, _lib.dpmt_status_name(status).decode(), _lib.dpmt_last_error().decode(errors="replace"))


# ------------------------------------------------------------------ inputs
def _check_centring(model, mask) -> None:
    """The mask a model's centring needs, said in Python's terms (the engine's message names the
    C struct's field)."""
    if model.centring == "slice_mask" and mask is None:
        raise InvalidArgument(1, "DPMT_ERR_INVALID_ARGUMENT",
                              "this model centres each slice on its brain mask (centring slice_mask): pass the "
                              "slice's brain mask as mask= (same shape, nonzero = brain)")
    if model.centring == "brain_centre" and mask is not None:
        raise InvalidArgument(1, "DPMT_ERR_INVALID_ARGUMENT",
                              "this model was trained on slices centred on the brain centre (centring "
                              "brain_centre): pass centre_mm= (the brain centre's offset from the slice centre, "
                              "mm), not mask=")


def _as_slice(pixels, spacing_mm, mask, centre_mm):
    """(the C slice, the arrays it points into, to keep alive while it is used)."""
    a = np.asarray(pixels)
    if a.ndim != 2:
        raise ValueError(f"a slice is a 2-D array pixels[a, b], got shape {a.shape}"
                         + (" (a colour or multi-channel image?)" if a.ndim == 3 else ""))
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise TypeError(f"slice pixels must be real numbers (integer or float), got dtype {a.dtype}")
    if a.size == 0:
        raise ValueError(f"the slice is empty (shape {a.shape})")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if spacing_mm is None:
        raise TypeError("spacing_mm is required: the slice's pixel size in mm, a number or (along a, along b)")
    sp = np.asarray(spacing_mm, dtype=np.float64).reshape(-1)
    if sp.size == 1:
        sp = np.repeat(sp, 2)
    if sp.size != 2:
        raise ValueError(f"spacing_mm must be one number or two (along a, along b), got {spacing_mm!r}")
    lo, hi = SPACING_RANGE_MM
    if np.all(np.isfinite(sp)) and np.all(sp > 0) and (np.any(sp < lo) or np.any(sp > hi)):
        warnings.warn(f"spacing_mm {tuple(float(v) for v in sp)} is outside {lo:g}..{hi:g} mm per pixel, which no "
                      f"MR slice has (a pixel size in metres or cm?)", SpacingWarning, stacklevel=3)
    keep = [a]
    mptr = None
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != a.shape:
            raise ValueError(f"mask shape {m.shape} differs from the slice's {a.shape}")
        if m.dtype.kind in "fc" and not np.all(np.isfinite(m)):
            bad = np.argwhere(~np.isfinite(m))[0]
            raise ValueError(f"mask pixel {tuple(int(v) for v in bad)} is not finite (a NaN is neither brain nor "
                             f"background)")
        m = np.ascontiguousarray(m != 0, dtype=np.uint8)
        keep.append(m)
        mptr = m.ctypes.data_as(C.POINTER(C.c_uint8))
    c = (0.0, 0.0) if centre_mm is None else tuple(float(v) for v in centre_mm)
    if len(c) != 2:
        raise ValueError(f"centre_mm must be two numbers (along a, along b), got {centre_mm!r}")
    sl = _capi.Slice(a.ctypes.data_as(C.POINTER(C.c_float)), a.shape[0], a.shape[1], a.shape[1], 1,
                     float(sp[0]), float(sp[1]), mptr, 0, 0, c[0], c[1])
    return sl, keep


def _fptr(a: np.ndarray):
    return a.ctypes.data_as(C.POINTER(C.c_float))


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class Result:
    """What one push returns (copies; the arrays stay valid).

    estimate:    (4,) the pose of the slice just pushed: rx, ry, rz (angle-axis, radians, the
                 model's frame) and z (slice offset from the brain centre in mm)
    estimates:   (k, 4) the poses of the k slices in the window, oldest first (the last is
                 ``estimate``)
    predictions: (horizon, 4) the predicted poses of the next ``horizon`` acquisitions
    slice_index: acquisitions pushed since the session was created or reset, minus one
    """
    estimate: np.ndarray
    estimates: np.ndarray
    predictions: np.ndarray
    slice_index: int


def _result(r: _capi.Result) -> Result:
    est = np.ctypeslib.as_array(r.estimates, shape=(r.window_count, 4)).copy()
    pred = (np.ctypeslib.as_array(r.predictions, shape=(r.horizon, 4)).copy()
            if r.horizon else np.zeros((0, 4), np.float32))
    return Result(est[-1].copy(), est, pred, int(r.slice_index))


# ------------------------------------------------------------------ geometry
@dataclass(frozen=True)
class SliceFrame:
    """A slice's place in world coordinates (the stack affine's frame; NIfTI: RAS+ mm):
    ``centre_mm`` (3,) the slice centre, ``e_u``, ``e_v`` (3,) the unit directions of the canvas
    axes a and b, ``e_n`` = e_v x e_u the normal. ``matrix`` is F = [e_u, e_n, e_v] (columns)."""
    centre_mm: np.ndarray
    e_u: np.ndarray
    e_n: np.ndarray
    e_v: np.ndarray

    @property
    def matrix(self) -> np.ndarray:
        return np.stack([self.e_u, self.e_n, self.e_v], axis=1)

    def _c(self) -> _capi.SliceFrame:
        f = _capi.SliceFrame()
        for name in ("centre_mm", "e_u", "e_n", "e_v"):
            v = np.asarray(getattr(self, name), np.float64).reshape(-1)
            if v.size != 3:
                raise ValueError(f"SliceFrame.{name} must have 3 components, got {v.size}")
            getattr(f, name)[:] = [float(x) for x in v]
        return f


def _frame(f: _capi.SliceFrame) -> SliceFrame:
    return SliceFrame(*(np.array(getattr(f, n)[:], np.float64) for n in ("centre_mm", "e_u", "e_n", "e_v")))


@dataclass(frozen=True)
class StackLayout:
    """How to show the model the slices of a stored stack (Model.stack_layout): which in-plane
    swap and flips bring them to the model's training orientation, the pixel sizes along the
    canvas axes and the world frame of every slice."""
    swap_ij: bool
    flip_a: bool
    flip_b: bool
    spacing_mm: tuple
    slice_spacing_mm: float
    slice_step_mm: np.ndarray
    normal_angle_deg: float
    slice0: SliceFrame

    def orient(self, stored) -> np.ndarray:
        """A stored slice data[i, j] (NIfTI order) as the canvas-oriented pixels[a, b] to push
        (a view: transposed and flipped, never resampled)."""
        a = np.asarray(stored)
        if a.ndim != 2:
            raise ValueError(f"a stored slice is a 2-D array data[i, j], got shape {a.shape}")
        if self.swap_ij:
            a = a.T
        if self.flip_a:
            a = a[::-1, :]
        if self.flip_b:
            a = a[:, ::-1]
        return a

    def frame(self, k: float) -> SliceFrame:
        """The world frame of stack slice k (its centre moves by k slice steps)."""
        f = self.slice0
        return SliceFrame(f.centre_mm + float(k) * self.slice_step_mm, f.e_u, f.e_n, f.e_v)


def pose_to_world(frame: SliceFrame, canvas_centre_mm, pose):
    """A model pose on a slice of ``frame`` whose canvas was centred at ``canvas_centre_mm``
    (Session.newest_canvas) -> (rotation (3,): angle-axis radians of F R, the anatomy's rotation
    from its canonical frame to world; brain centre (3,) in world mm)."""
    c = np.ascontiguousarray(np.asarray(canvas_centre_mm, np.float32).reshape(-1))
    p = np.ascontiguousarray(np.asarray(pose, np.float32).reshape(-1))
    if c.size != 2 or p.size != 4:
        raise ValueError(f"pose_to_world takes a canvas centre of 2 and a pose of 4 numbers, got {c.size}, {p.size}")
    rot, centre = np.empty(3, np.float64), np.empty(3, np.float64)
    f = frame._c()
    dp = C.POINTER(C.c_double)
    _check(_lib.dpmt_pose_to_world(C.byref(f), _fptr(c), _fptr(p), rot.ctypes.data_as(dp),
                                   centre.ctypes.data_as(dp)))
    return rot, centre


def _d3(v, what):
    a = np.ascontiguousarray(np.asarray(v, np.float64).reshape(-1))
    if a.size != 3:
        raise ValueError(f"{what} must have 3 components, got {a.size}")
    return a


def prescribe(planned: SliceFrame, reference_rotation_world, predicted_rotation_world, brain_centre_mm) -> SliceFrame:
    """The plane to excite so that the acquisition imaging ``planned`` at the reference pose
    images the same anatomical slice at the predicted pose (dpmt_prescribe): rotations are the
    world angle-axis vectors of pose_to_world, the centre the reference's brain centre."""
    r0, r1, c = (_d3(reference_rotation_world, "reference_rotation_world"),
                 _d3(predicted_rotation_world, "predicted_rotation_world"), _d3(brain_centre_mm, "brain_centre_mm"))
    dp = C.POINTER(C.c_double)
    f = planned._c()
    out = _capi.SliceFrame()
    _check(_lib.dpmt_prescribe(C.byref(f), r0.ctypes.data_as(dp), r1.ctypes.data_as(dp), c.ctypes.data_as(dp),
                               C.byref(out)))
    return _frame(out)


def slice_to_reference(reference_rotation_world, slice_rotation_world, brain_centre_mm):
    """The rigid transform from a slice as acquired to its anatomy at the reference pose
    (dpmt_slice_to_reference): -> (R (3, 3), t (3,)) with T(x) = R x + t."""
    r0, r1, c = (_d3(reference_rotation_world, "reference_rotation_world"),
                 _d3(slice_rotation_world, "slice_rotation_world"), _d3(brain_centre_mm, "brain_centre_mm"))
    R, t = np.empty(9, np.float64), np.empty(3, np.float64)
    dp = C.POINTER(C.c_double)
    _check(_lib.dpmt_slice_to_reference(r0.ctypes.data_as(dp), r1.ctypes.data_as(dp), c.ctypes.data_as(dp),
                                        R.ctypes.data_as(dp), t.ctypes.data_as(dp)))
    return R.reshape(3, 3), t


# ------------------------------------------------------------------ model and session
class _Handle:
    """An engine handle released by close(), by leaving a with-block, or when collected.
    Subclasses set ``_h`` and name their destroy function in ``_destroy``."""
    _destroy = ""
    _h = None

    def close(self) -> None:
        """Releases the engine object (a model's sessions must be closed first)."""
        if self._h:
            _check(getattr(_lib, self._destroy)(C.byref(self._h)))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # A copy would share the engine handle, and the first copy collected would destroy the
    # engine object under the others.
    def __copy__(self):
        raise TypeError(f"{type(self).__name__} objects cannot be copied (they own an engine handle); "
                        f"share the object, or create another")

    def __deepcopy__(self, memo):
        self.__copy__()


class Model(_Handle):
    """A loaded, verified .dpmt model; read-only and shared by any number of sessions.

    ``info`` holds dpmt_model_info as a dict (input_size, field_of_view_mm, training_window,
    centring, ...). ``centring`` is "slice_mask" (every push needs the slice's brain mask) or
    "brain_centre" (pushes take the brain centre offset, centre_mm)."""

    _destroy = "dpmt_model_destroy"

    def __init__(self, path):
        self._h = C.c_void_p()
        if "\0" in str(path):
            raise ValueError(f"model path contains a NUL byte: {str(path)!r}")
        _check(_lib.dpmt_model_load_file(os.fsencode(str(path)), C.byref(self._h)))
        info = _capi.ModelInfo()
        _check(_lib.dpmt_model_get_info(self._h, C.byref(info)))
        self.path = str(path)
        self.info = {f: getattr(info, f) for f, _ in _capi.ModelInfo._fields_}
        self.info["kernels"] = self.info["kernels"].decode()
        weight_bytes = C.c_size_t()
        _check(_lib.dpmt_model_weight_bytes(self._h, C.byref(weight_bytes)))
        self.info["weight_bytes"] = weight_bytes.value  # every stored form, shared by the sessions
        self.centring = CENTRINGS.get(info.centring, str(info.centring))
        self.info["centring"] = self.centring
        self.input_size = info.input_size
        self.training_window = info.training_window
        self.info["training_slice_normal"] = SLICE_NORMALS.get(info.training_slice_normal,
                                                               str(info.training_slice_normal))
        self.pixel_mm = info.field_of_view_mm / info.input_size

    def __repr__(self):
        return (f"dpmt.Model({self.path!r}: {self.input_size} px canvas, centring {self.centring}, "
                f"training window {self.training_window})")

    def self_test(self, index: int, precision: str = "fp32") -> dict:
        """Runs the model's embedded self-test ``index`` (PyTorch outputs recorded by the
        converter) in a session of ``precision``: a dict of window, horizon, the largest errors of
        the estimates and predictions, the tolerance and passed (what `dpmt verify` prints)."""
        _check_config(precision, index=index)
        r = _capi.SelfTestResult()
        st = _lib.dpmt_model_run_self_test_precision(self._h, int(index), PRECISIONS[precision], C.byref(r))
        if st not in (0, 8):  # 8: DPMT_ERR_SELF_TEST, a failed comparison (reported in the result)
            _check(st)
        return {"window": r.window, "horizon": r.horizon, "max_abs_error_estimates": r.max_abs_error_estimates,
                "max_abs_error_predictions": r.max_abs_error_predictions, "tolerance": r.tolerance,
                "passed": bool(r.passed)}

    def session(self, window: int = 0, horizon: int = 10, threads: int = 1, precision: str = "fp32",
                raw_outputs: bool = False) -> "Session":
        """A streaming session: ``window`` slices kept (0 = the model's training window),
        ``horizon`` predictions per push, ``threads`` for one push, ``precision`` "fp32",
        "bf16w" (bf16-stored matrices, fp32 arithmetic, any CPU), "int8w" (int8-stored matrices
        with a scale per row, fp32 arithmetic, any CPU) or "bf16" (AVX512-BF16).
        ``raw_outputs``: the network's own estimates and predictions, without the model's
        output correction (``info["correction_window"]`` > 0 when the file has one)."""
        return Session(self, window=window, horizon=horizon, threads=threads, precision=precision,
                       raw_outputs=raw_outputs)

    def run_window(self, slices, horizon: int = 10, precision: str = "fp32", raw_outputs: bool = False):
        """Network inputs ``slices`` (n, S, S) (already canvases) -> (estimates (n, 4),
        predictions (horizon, 4)), as one window from a fresh state."""
        s = np.ascontiguousarray(slices, dtype=np.float32)
        if s.ndim != 3 or s.shape[1:] != (self.input_size, self.input_size):
            raise ValueError(f"run_window takes (n, {self.input_size}, {self.input_size}) canvases, got {s.shape}")
        with self.session(max(1, s.shape[0]), horizon, precision=precision, raw_outputs=raw_outputs) as sess:
            return sess.run_window(s, horizon)

    def stack_layout(self, affine, shape, world: str = "RAS") -> StackLayout:
        """The layout of a stack with voxel-to-world ``affine`` (4 x 4, mm; nibabel's
        ``img.affine``) and in-plane ``shape`` (size_i, size_j) for this model: see
        dpmt_stack_layout_from_affine. ``world``: "RAS" (NIfTI) or "LPS" (ISMRMRD, DICOM).
        Raises BadInput for a singular or sheared affine."""
        if world not in WORLD_FRAMES:
            raise ValueError(f"world must be one of {sorted(WORLD_FRAMES)}, got {world!r}")
        A = np.ascontiguousarray(np.asarray(affine, np.float64))
        if A.shape != (4, 4):
            raise ValueError(f"affine must be 4 x 4, got shape {A.shape}")
        if len(shape) < 2:
            raise ValueError(f"shape must give the stack's in-plane size (size_i, size_j), got {shape!r}")
        L = _capi.StackLayout()
        _check(_lib.dpmt_stack_layout_from_affine(self._h, A.ctypes.data_as(C.POINTER(C.c_double)),
                                                  WORLD_FRAMES[world], int(shape[0]), int(shape[1]), C.byref(L)))
        layout = StackLayout(bool(L.swap_ij), bool(L.flip_a), bool(L.flip_b), (L.spacing_a_mm, L.spacing_b_mm),
                             float(L.slice_spacing_mm), np.array(L.slice_step_mm[:], np.float64),
                             float(L.normal_angle_deg), _frame(L.slice0))
        normal, gap = self.info["training_slice_normal"], float(self.info["training_gap_mm"])
        if layout.normal_angle_deg > NORMAL_WARNING_DEG:
            _mismatch(f"the slice normal is {layout.normal_angle_deg:.1f} degrees from the model's training slice "
                      f"normal ({normal}): the model was trained on {normal} slices only")
        if gap > 0 and abs(layout.slice_spacing_mm - gap) > GAP_WARNING_FRACTION * gap:
            _mismatch(f"the stack's slices are {layout.slice_spacing_mm:.3g} mm apart, the model was trained with "
                      f"{gap:.3g} mm between consecutive acquisitions (an interleaved order changes the step: "
                      f"dpmt track --order)")
        return layout

    def preprocess(self, pixels, spacing_mm, mask=None, centre_mm=None):
        """The engine's preprocessing of one slice (centring, masking, resampling, whitening)
        -> (canvas (S, S) float32, lost)."""
        out = np.empty((self.input_size, self.input_size), np.float32)
        sl, _keep = _as_slice(pixels, spacing_mm, mask, centre_mm)
        lost = C.c_int()
        _check(_lib.dpmt_model_preprocess(self._h, C.byref(sl), _fptr(out), C.byref(lost)))
        return out, bool(lost.value)


def _check_config(precision: str, **ints) -> None:
    """A precision name and C int arguments, checked before they reach ctypes (which would wrap an
    out-of-range value into another valid-looking one)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
    for name, v in ints.items():
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
            raise TypeError(f"{name} must be an integer, got {v!r}")
        if not -2**31 <= int(v) < 2**31:
            raise ValueError(f"{name} {int(v)} is outside the C int range")


class Session(_Handle):
    """One tracked acquisition (see Model.session). Not for concurrent use: a call while
    another thread is inside a call on the same session raises StateError."""

    _destroy = "dpmt_session_destroy"

    def __init__(self, model: Model, window: int = 0, horizon: int = 10, threads: int = 1, precision: str = "fp32",
                 raw_outputs: bool = False):
        _check_config(precision, window=window, horizon=horizon, threads=threads)
        self.model = model  # keeps the model alive
        self._h = C.c_void_p()
        cfg = _capi.SessionConfig(int(window), int(horizon), int(threads), PRECISIONS[precision],
                                  int(bool(raw_outputs)))
        _check(_lib.dpmt_session_create(model._h, C.byref(cfg), None, 0, C.byref(self._h)))
        self.window = int(window) or model.training_window
        if self.window != model.training_window:
            _mismatch(f"window {self.window} differs from the model's training window {model.training_window}: "
                      f"the model has not been trained or evaluated for it")
        self.horizon = int(horizon)

    def push(self, pixels, spacing_mm, mask=None, centre_mm=None) -> Result:
        """Pushes one acquired slice and returns its Result.

        pixels:     2-D array pixels[a, b] of any real dtype (converted to float32)
        spacing_mm: pixel size in mm, one number or (along a, along b); required
        mask:       same shape, nonzero = brain; required by slice_mask models, refused by
                    brain_centre models
        centre_mm:  brain_centre models: the brain centre's offset (along a, along b) in mm
                    from the slice's centre
        An all-zero slice or an empty mask is a lost slice. Non-finite pixels raise BadInput."""
        sl, _keep = _as_slice(pixels, spacing_mm, mask, centre_mm)
        _check_centring(self.model, mask)
        r = _capi.Result()
        _check(_lib.dpmt_session_push(self._h, C.byref(sl), C.byref(r)))
        return _result(r)

    def newest_canvas(self):
        """Where the last pushed slice's canvas was centred: (centre_mm (2,), offsets along a
        and b from the slice centre; lost). StateError before the first push."""
        c = np.empty(2, np.float32)
        lost = C.c_int()
        _check(_lib.dpmt_session_newest_canvas(self._h, _fptr(c), C.byref(lost)))
        return c, bool(lost.value)

    def push_lost(self) -> Result:
        """Records a lost acquisition (no usable slice) and returns the Result."""
        r = _capi.Result()
        _check(_lib.dpmt_session_push_lost(self._h, C.byref(r)))
        return _result(r)

    def advance(self) -> None:
        """Between slices: precomputes the window's prefix so that the next push does only
        the critical-path work. Optional; results are the same with or without it."""
        _check(_lib.dpmt_session_advance(self._h))

    def reset(self) -> None:
        """Forgets all slices: the next push starts a new acquisition."""
        _check(_lib.dpmt_session_reset(self._h))

    def run_window(self, slices, horizon: int):
        """Resets and runs ``slices`` (n, S, S) canvases (n <= window) as one window:
        -> (estimates (n, 4), predictions (horizon, 4)). For evaluation; a scanner pushes."""
        s = np.ascontiguousarray(slices, dtype=np.float32)
        S = self.model.input_size
        if s.ndim != 3 or s.shape[1:] != (S, S):
            raise ValueError(f"run_window takes (n, {S}, {S}) canvases, got {s.shape}")
        est = np.empty((s.shape[0], 4), np.float32)
        pred = np.empty((max(horizon, 1), 4), np.float32)
        _check(_lib.dpmt_session_run_window(self._h, _fptr(s), s.shape[0], horizon, _fptr(est), _fptr(pred)))
        return est, pred[:horizon]


# ------------------------------------------------------------------ steering (dpmt/tracker.py)
from .tracker import DEFAULT_GATE_DEG, DEFAULT_PERSISTENCE, DEFAULT_GATE_ANCHORS, DEFAULT_RAMP_DEG, Tracker, TrackerResult  # noqa: E402,F401
from .stack import StackTrack, track_stack  # noqa: E402,F401
