"""ctypes binding of the dpmt C engine (include/dpmt/dpmt.h) for evaluation and tests.

The shared library is found at $DPMT_LIB, else <repo>/build/libdpmt.so (built by
`scripts/build.sh`).
"""
from __future__ import annotations

import ctypes as C
import os
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


class EngineError(RuntimeError):
    def __init__(self, status: int, name: str, message: str):
        super().__init__(f"{name}: {message}")
        self.status = status
        self.name = name


class _Info(C.Structure):
    _fields_ = [("input_size", C.c_int), ("field_of_view_mm", C.c_float), ("num_blocks", C.c_int),
                ("feature_size", C.c_int), ("hidden_size", C.c_int), ("gate_hard_sigmoid", C.c_int),
                ("split_heads", C.c_int), ("training_window", C.c_int), ("num_self_tests", C.c_int),
                ("parameters", C.c_int64), ("conv_macs_per_slice", C.c_int64),
                ("encoder_step_macs", C.c_int64), ("decoder_step_macs", C.c_int64),
                ("kernels", C.c_char_p), ("bf16_available", C.c_int), ("centring", C.c_int),
                ("decoder_residual", C.c_int)]

CENTRINGS = {0: "brain_centre", 1: "slice_mask"}


class _Config(C.Structure):
    _fields_ = [("window", C.c_int), ("horizon", C.c_int), ("threads", C.c_int), ("precision", C.c_int)]


class _Slice(C.Structure):
    _fields_ = [("pixels", C.POINTER(C.c_float)), ("size_a", C.c_int), ("size_b", C.c_int),
                ("stride_a", C.c_ssize_t), ("stride_b", C.c_ssize_t),
                ("spacing_a_mm", C.c_float), ("spacing_b_mm", C.c_float),
                ("mask", C.POINTER(C.c_uint8)), ("mask_stride_a", C.c_ssize_t),
                ("mask_stride_b", C.c_ssize_t), ("centre_a_mm", C.c_float), ("centre_b_mm", C.c_float)]


def _make_slice(pixels, spacing_mm, mask, centre_mm):
    """(the _Slice, the arrays it points into, which must stay alive while it is used)."""
    a = np.ascontiguousarray(pixels, dtype=np.float32)
    if a.ndim != 2:
        raise ValueError(f"a slice is a 2-D array, got shape {a.shape}")
    sp = np.broadcast_to(np.asarray(spacing_mm, np.float64), (2,))
    keep = [a]
    mptr = None
    if mask is not None:
        m = np.ascontiguousarray(np.asarray(mask) != 0, dtype=np.uint8)
        if m.shape != a.shape:
            raise ValueError(f"mask shape {m.shape} differs from the slice's {a.shape}")
        keep.append(m)
        mptr = m.ctypes.data_as(C.POINTER(C.c_uint8))
    c = (0.0, 0.0) if centre_mm is None else centre_mm
    sl = _Slice(_fptr(a), a.shape[0], a.shape[1], a.shape[1], 1, float(sp[0]), float(sp[1]),
                mptr, 0, 0, float(c[0]), float(c[1]))
    return sl, keep


class _Result(C.Structure):
    _fields_ = [("slice_index", C.c_int64), ("window_count", C.c_int),
                ("estimates", C.POINTER(C.c_float)), ("newest", C.POINTER(C.c_float)),
                ("horizon", C.c_int), ("predictions", C.POINTER(C.c_float))]


_lib = None
PRECISIONS = {"fp32": 0, "bf16": 1}


def library(path: str | None = None):
    global _lib
    if _lib is not None:
        return _lib
    path = path or os.environ.get("DPMT_LIB") or str(REPO / "build" / "libdpmt.so")
    if not os.path.exists(path):
        raise FileNotFoundError(f"dpmt engine library not found at {path}: build it with "
                                f"scripts/build.sh or set DPMT_LIB")
    lib = C.CDLL(path)
    P, I, F = C.c_void_p, C.c_int, C.POINTER(C.c_float)
    lib.dpmt_status_name.restype = C.c_char_p
    lib.dpmt_status_name.argtypes = [I]
    lib.dpmt_last_error.restype = C.c_char_p
    lib.dpmt_model_load_file.argtypes = [C.c_char_p, C.POINTER(P)]
    lib.dpmt_model_destroy.argtypes = [C.POINTER(P)]
    lib.dpmt_model_get_info.argtypes = [P, C.POINTER(_Info)]
    lib.dpmt_session_create.argtypes = [P, C.POINTER(_Config), P, C.c_size_t, C.POINTER(P)]
    lib.dpmt_session_destroy.argtypes = [C.POINTER(P)]
    lib.dpmt_session_reset.argtypes = [P]
    lib.dpmt_session_push.argtypes = [P, C.POINTER(_Slice), C.POINTER(_Result)]
    lib.dpmt_session_push_lost.argtypes = [P, C.POINTER(_Result)]
    lib.dpmt_session_advance.argtypes = [P]
    lib.dpmt_session_run_window.argtypes = [P, F, I, I, F, F]
    lib.dpmt_model_preprocess.argtypes = [P, C.POINTER(_Slice), F, C.POINTER(I)]
    for fn in ("dpmt_model_load_file", "dpmt_model_destroy", "dpmt_model_get_info",
               "dpmt_session_create", "dpmt_session_destroy", "dpmt_session_reset",
               "dpmt_session_push", "dpmt_session_push_lost", "dpmt_session_advance",
               "dpmt_session_run_window", "dpmt_model_preprocess"):
        getattr(lib, fn).restype = I
    _lib = lib
    return lib


def _check(status: int):
    if status != 0:
        lib = library()
        raise EngineError(status, lib.dpmt_status_name(status).decode(),
                          lib.dpmt_last_error().decode(errors="replace"))


def _fptr(a: np.ndarray):
    return a.ctypes.data_as(C.POINTER(C.c_float))


class Model:
    """A loaded .dpmt model (read-only, shareable by sessions)."""

    def __init__(self, path: str):
        self._lib = library()
        self._h = C.c_void_p()
        _check(self._lib.dpmt_model_load_file(str(path).encode(), C.byref(self._h)))
        info = _Info()
        _check(self._lib.dpmt_model_get_info(self._h, C.byref(info)))
        self.info = {f: getattr(info, f) for f, _ in _Info._fields_}
        self.info["kernels"] = self.info["kernels"].decode()
        self.centring = CENTRINGS.get(info.centring, str(info.centring))
        self.info["centring"] = self.centring
        self.input_size = info.input_size
        self.pixel_mm = info.field_of_view_mm / info.input_size

    def close(self):
        if self._h:
            _check(self._lib.dpmt_model_destroy(C.byref(self._h)))

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def session(self, window: int = 0, horizon: int = 10, precision: str = "fp32", threads: int = 1) -> "Session":
        return Session(self, window, horizon, precision, threads)

    def run_window(self, slices: np.ndarray, horizon: int = 10, precision: str = "fp32"):
        """slices (n, S, S) network inputs -> (estimates (n, 4), predictions (horizon, 4))."""
        s = np.ascontiguousarray(slices, dtype=np.float32)
        with self.session(max(1, s.shape[0]), horizon, precision) as sess:
            return sess.run_window(s, horizon)

    def preprocess(self, pixels: np.ndarray, spacing_mm=(1.0, 1.0), mask=None, centre_mm=None):
        out = np.empty((self.input_size, self.input_size), np.float32)
        sl, _keep = _make_slice(pixels, spacing_mm, mask, centre_mm)
        lost = C.c_int()
        _check(self._lib.dpmt_model_preprocess(self._h, C.byref(sl), _fptr(out), C.byref(lost)))
        return out, bool(lost.value)


class Session:
    def __init__(self, model: Model, window: int = 0, horizon: int = 10, precision: str = "fp32",
                 threads: int = 1):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}")
        self._lib = model._lib
        self.model = model  # keeps the model alive
        self._h = C.c_void_p()
        cfg = _Config(window, horizon, threads, PRECISIONS[precision])
        _check(self._lib.dpmt_session_create(model._h, C.byref(cfg), None, 0, C.byref(self._h)))
        self.horizon = horizon

    def close(self):
        if self._h:
            _check(self._lib.dpmt_session_destroy(C.byref(self._h)))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    @staticmethod
    def _result(r: _Result):
        est = np.ctypeslib.as_array(r.estimates, shape=(r.window_count, 4)).copy()
        pred = (np.ctypeslib.as_array(r.predictions, shape=(r.horizon, 4)).copy()
                if r.horizon else np.zeros((0, 4), np.float32))
        return est, pred

    def push(self, pixels: np.ndarray, spacing_mm=(1.0, 1.0), mask=None, centre_mm=None):
        """pixels[a, b] (numpy C order) -> (window estimates (k, 4), predictions (m, 4)).
        ``mask`` (same shape, nonzero = brain) for slice_mask models; ``centre_mm`` (brain
        centre offset from the slice's centre) for brain_centre models."""
        sl, _keep = _make_slice(pixels, spacing_mm, mask, centre_mm)
        r = _Result()
        _check(self._lib.dpmt_session_push(self._h, C.byref(sl), C.byref(r)))
        return self._result(r)

    def push_lost(self):
        r = _Result()
        _check(self._lib.dpmt_session_push_lost(self._h, C.byref(r)))
        return self._result(r)

    def advance(self):
        _check(self._lib.dpmt_session_advance(self._h))

    def reset(self):
        _check(self._lib.dpmt_session_reset(self._h))

    def run_window(self, slices: np.ndarray, horizon: int):
        s = np.ascontiguousarray(slices, dtype=np.float32)
        est = np.empty((s.shape[0], 4), np.float32)
        pred = np.empty((max(horizon, 1), 4), np.float32)
        _check(self._lib.dpmt_session_run_window(self._h, _fptr(s), s.shape[0], horizon, _fptr(est),
                                                 _fptr(pred)))
        return est, pred[:horizon]
