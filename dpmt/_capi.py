# SPDX-License-Identifier: Apache-2.0
"""ctypes declarations of the C API (include/dpmt/dpmt.h), checked against the library.

Every struct copied here is compared, field by field, with the layout the library reports
(dpmt_struct_size, dpmt_field_offset) when the library is loaded, so a binding out of step
with dpmt.h fails at import with the field named, never with corrupted calls.
"""
from __future__ import annotations

import ctypes as C
import ctypes.util
import os
from pathlib import Path

_HERE = Path(__file__).resolve().parent
_REPO = _HERE.parent


class ModelInfo(C.Structure):
    _fields_ = [("input_size", C.c_int), ("field_of_view_mm", C.c_float), ("num_blocks", C.c_int),
                ("feature_size", C.c_int), ("hidden_size", C.c_int), ("gate_hard_sigmoid", C.c_int),
                ("split_heads", C.c_int), ("training_window", C.c_int), ("num_self_tests", C.c_int),
                ("parameters", C.c_int64), ("conv_macs_per_slice", C.c_int64),
                ("encoder_step_macs", C.c_int64), ("decoder_step_macs", C.c_int64),
                ("kernels", C.c_char_p), ("bf16_available", C.c_int), ("centring", C.c_int),
                ("decoder_residual", C.c_int), ("training_slice_normal", C.c_int),
                ("training_gap_mm", C.c_float), ("correction_window", C.c_int), ("correction_horizon", C.c_int)]


class SessionConfig(C.Structure):
    _fields_ = [("window", C.c_int), ("horizon", C.c_int), ("threads", C.c_int), ("precision", C.c_int),
                ("raw_outputs", C.c_int)]


class Slice(C.Structure):
    _fields_ = [("pixels", C.POINTER(C.c_float)), ("size_a", C.c_int), ("size_b", C.c_int),
                ("stride_a", C.c_ssize_t), ("stride_b", C.c_ssize_t),
                ("spacing_a_mm", C.c_float), ("spacing_b_mm", C.c_float),
                ("mask", C.POINTER(C.c_uint8)), ("mask_stride_a", C.c_ssize_t),
                ("mask_stride_b", C.c_ssize_t), ("centre_a_mm", C.c_float), ("centre_b_mm", C.c_float)]


class Result(C.Structure):
    _fields_ = [("slice_index", C.c_int64), ("window_count", C.c_int),
                ("estimates", C.POINTER(C.c_float)), ("newest", C.POINTER(C.c_float)),
                ("horizon", C.c_int), ("predictions", C.POINTER(C.c_float))]


class SliceFrame(C.Structure):
    _fields_ = [("centre_mm", C.c_double * 3), ("e_u", C.c_double * 3), ("e_n", C.c_double * 3),
                ("e_v", C.c_double * 3)]


class StackLayout(C.Structure):
    _fields_ = [("swap_ij", C.c_int), ("flip_a", C.c_int), ("flip_b", C.c_int), ("size_a", C.c_int),
                ("size_b", C.c_int), ("offset", C.c_ssize_t), ("stride_a", C.c_ssize_t),
                ("stride_b", C.c_ssize_t), ("spacing_a_mm", C.c_float), ("spacing_b_mm", C.c_float),
                ("slice_spacing_mm", C.c_float), ("slice_step_mm", C.c_double * 3),
                ("normal_angle_deg", C.c_double), ("slice0", SliceFrame)]


class TrackerConfig(C.Structure):
    _fields_ = [("window", C.c_int), ("threads", C.c_int), ("precision", C.c_int), ("gate_deg", C.c_float),
                ("persistence", C.c_int), ("horizon", C.c_int), ("reference", C.c_int), ("ramp_deg", C.c_float),
                ("gate_anchors", C.c_int)]


class TrackerResult(C.Structure):
    _fields_ = [("slice_index", C.c_int64), ("lost", C.c_int), ("estimate", C.c_float * 4),
                ("rotation_world", C.c_double * 3), ("brain_centre_mm", C.c_double * 3),
                ("slice_centre_mm", C.c_double * 3),
                ("reference_slice", C.c_int), ("motion_deg", C.c_double), ("beyond_gate", C.c_int),
                ("canvas_centre_mm", C.c_float * 2), ("horizon", C.c_int), ("predictions", C.POINTER(C.c_float)),
                ("gate_motion_deg", C.c_double)]


class SelfTestResult(C.Structure):
    _fields_ = [("window", C.c_int), ("horizon", C.c_int), ("max_abs_error_estimates", C.c_float),
                ("max_abs_error_predictions", C.c_float), ("tolerance", C.c_float), ("passed", C.c_int)]


STRUCTS = {"dpmt_self_test_result": SelfTestResult, "dpmt_model_info": ModelInfo, "dpmt_session_config": SessionConfig, "dpmt_slice": Slice,
           "dpmt_result": Result, "dpmt_slice_frame": SliceFrame, "dpmt_stack_layout": StackLayout,
           "dpmt_tracker_config": TrackerConfig, "dpmt_tracker_result": TrackerResult}

_lib = None


def _candidates():
    env = os.environ.get("DPMT_LIB")
    if env:
        return [env]  # an explicit choice is the only one tried
    out = [str(_HERE / "libdpmt.so"),  # copied into an installed package
           str(_REPO / "build" / "libdpmt.so")]  # a source tree built with scripts/build.sh
    found = ctypes.util.find_library("dpmt")  # installed with cmake --install
    if found:
        out.append(found)
    return out


def check_layout(lib) -> None:
    """Raises ImportError naming the first struct or field whose layout differs from the library's."""
    for name, cls in STRUCTS.items():
        size = lib.dpmt_struct_size(name.encode())
        if size != C.sizeof(cls):
            raise ImportError(f"dpmt: the Python binding's {name} is {C.sizeof(cls)} bytes, the library's "
                              f"{size}: the binding and include/dpmt/dpmt.h are out of step")
        for field, _ in cls._fields_:
            off = lib.dpmt_field_offset(name.encode(), field.encode())
            if off != getattr(cls, field).offset:
                raise ImportError(f"dpmt: {name}.{field} is at offset {getattr(cls, field).offset} in the "
                                  f"Python binding, at {off} in the library: the binding and "
                                  f"include/dpmt/dpmt.h are out of step")


def library(path: str | None = None):
    """The loaded C library (found at $DPMT_LIB, in the package, in <repo>/build, or on the
    system library path), declared and checked. Raises ImportError when none is found."""
    global _lib
    if _lib is not None and path is None:
        return _lib
    tried = [path] if path else _candidates()
    chosen = next((p for p in tried if p and (os.path.exists(p) or not os.path.dirname(p))), None)
    if chosen is None:
        raise ImportError("dpmt: the engine library libdpmt.so was not found (tried "
                          + ", ".join(tried) + "); build it with scripts/build.sh, or set DPMT_LIB")
    lib = C.CDLL(chosen)
    P, I, F, S = C.c_void_p, C.c_int, C.POINTER(C.c_float), C.c_char_p
    lib.dpmt_struct_size.restype = C.c_size_t
    lib.dpmt_struct_size.argtypes = [S]
    lib.dpmt_field_offset.restype = C.c_ssize_t
    lib.dpmt_field_offset.argtypes = [S, S]
    lib.dpmt_version.restype = S
    lib.dpmt_status_name.restype = S
    lib.dpmt_status_name.argtypes = [I]
    lib.dpmt_last_error.restype = S
    lib.dpmt_model_load_file.argtypes = [S, C.POINTER(P)]
    lib.dpmt_model_destroy.argtypes = [C.POINTER(P)]
    lib.dpmt_model_get_info.argtypes = [P, C.POINTER(ModelInfo)]
    lib.dpmt_model_weight_bytes.argtypes = [P, C.POINTER(C.c_size_t)]
    lib.dpmt_model_run_self_test_precision.argtypes = [P, I, I, C.POINTER(SelfTestResult)]
    lib.dpmt_session_create.argtypes = [P, C.POINTER(SessionConfig), P, C.c_size_t, C.POINTER(P)]
    lib.dpmt_session_destroy.argtypes = [C.POINTER(P)]
    lib.dpmt_session_reset.argtypes = [P]
    lib.dpmt_session_push.argtypes = [P, C.POINTER(Slice), C.POINTER(Result)]
    lib.dpmt_session_push_lost.argtypes = [P, C.POINTER(Result)]
    lib.dpmt_session_advance.argtypes = [P]
    lib.dpmt_session_run_window.argtypes = [P, F, I, I, F, F]
    lib.dpmt_model_preprocess.argtypes = [P, C.POINTER(Slice), F, C.POINTER(I)]
    D = C.POINTER(C.c_double)
    lib.dpmt_session_newest_canvas.argtypes = [P, F, C.POINTER(I)]
    lib.dpmt_stack_layout_from_affine.argtypes = [P, D, I, I, I, C.POINTER(StackLayout)]
    lib.dpmt_pose_to_world.argtypes = [C.POINTER(SliceFrame), F, F, D, D]
    lib.dpmt_prescribe.argtypes = [C.POINTER(SliceFrame), D, D, D, C.POINTER(SliceFrame)]
    lib.dpmt_slice_to_reference.argtypes = [D, D, D, D, D]
    for fn in ("dpmt_model_load_file", "dpmt_model_destroy", "dpmt_model_get_info", "dpmt_model_weight_bytes",
               "dpmt_session_create",
               "dpmt_session_destroy", "dpmt_session_reset", "dpmt_session_push", "dpmt_session_push_lost",
               "dpmt_session_advance", "dpmt_session_run_window", "dpmt_model_preprocess",
               "dpmt_session_newest_canvas", "dpmt_stack_layout_from_affine", "dpmt_pose_to_world", "dpmt_prescribe",
               "dpmt_slice_to_reference"):
        getattr(lib, fn).restype = I
    check_layout(lib)
    lib.path = chosen
    if path is None:
        _lib = lib
    return lib
