# SPDX-License-Identifier: Apache-2.0
"""ISMRMRD image files (HDF5) written with h5py, for simulated acquisitions with their true
geometry (no ISMRMRD Python package is in Debian). The layout is libismrmrd 1.8's:
``/<group>/<variable>/header`` (the ImageHeader compound, one per image),
``/<group>/<variable>/data`` (N x channels x z x y x x), ``/<group>/<variable>/attributes``
(one string per image) and ``/<group>/xml``; `dpmt track --input FILE.h5` reads it with
libismrmrd, which is the check that it is right (tests/python/test_ismrmrd.py).

Geometry (ISMRMRD patient coordinates = DICOM LPS, mm): ``position`` is the image centre;
pixel (x, y) lies at position + (x + 0.5 - nx/2) fov_x/nx read_dir + (y + 0.5 - ny/2) fov_y/ny
phase_dir.
"""
from __future__ import annotations

import numpy as np

#: libismrmrd 1.8's ISMRMRD_ImageHeader, field by field (ismrmrd/ismrmrd.h)
IMAGE_HEADER = np.dtype([
    ("version", "<u2"), ("data_type", "<u2"), ("flags", "<u8"), ("measurement_uid", "<u4"),
    ("matrix_size", "<u2", (3,)), ("field_of_view", "<f4", (3,)), ("channels", "<u2"),
    ("position", "<f4", (3,)), ("read_dir", "<f4", (3,)), ("phase_dir", "<f4", (3,)),
    ("slice_dir", "<f4", (3,)), ("patient_table_position", "<f4", (3,)), ("average", "<u2"),
    ("slice", "<u2"), ("contrast", "<u2"), ("phase", "<u2"), ("repetition", "<u2"), ("set", "<u2"),
    ("acquisition_time_stamp", "<u4"), ("physiology_time_stamp", "<u4", (3,)), ("image_type", "<u2"),
    ("image_index", "<u2"), ("image_series_index", "<u2"), ("user_int", "<i4", (8,)),
    ("user_float", "<f4", (8,)), ("attribute_string_len", "<u4")])

ISMRMRD_FLOAT = 5
IMTYPE_MAGNITUDE = 1
RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0])

_XML = """<?xml version="1.0"?>
<ismrmrdHeader xmlns="http://www.ismrm.org/ISMRMRD">
  <version>1</version>
  <encoding>
    <encodedSpace><matrixSize><x>{nx}</x><y>{ny}</y><z>1</z></matrixSize>
      <fieldOfView_mm><x>{fx}</x><y>{fy}</y><z>{fz}</z></fieldOfView_mm></encodedSpace>
    <reconSpace><matrixSize><x>{nx}</x><y>{ny}</y><z>1</z></matrixSize>
      <fieldOfView_mm><x>{fx}</x><y>{fy}</y><z>{fz}</z></fieldOfView_mm></reconSpace>
    <encodingLimits></encodingLimits>
    <trajectory>cartesian</trajectory>
  </encoding>
</ismrmrdHeader>
"""


def write_stack(path, data, affine_ras, thickness_mm: float, *, time_stamps=None, file_order=None,
                group: str = "dataset", variable: str = "image_0", series_index: int = 0):
    """Write the slices of a NIfTI-like stack ``data[i, j, k]`` (i = read, j = phase) with its
    voxel-to-RAS ``affine_ras`` as ISMRMRD float images, one per slice k, in LPS.

    ``time_stamps`` (k,) acquisition_time_stamp per slice (default 1000 + 600 k: 1.5 s per slice
    in 2.5 ms ticks); ``file_order`` the order in which the slices are stored in the file
    (default k order; the time stamps, not the file order, give the acquisition order)."""
    import h5py
    data = np.asarray(data, np.float32)
    if data.ndim != 3:
        raise ValueError(f"data must be (nx, ny, slices), got {data.shape}")
    nx, ny, n = data.shape
    A = RAS_TO_LPS @ np.asarray(affine_ras, np.float64)[:3]
    d = np.linalg.norm(A[:, :3], axis=0)
    read, phase = A[:, 0] / d[0], A[:, 1] / d[1]
    normal = A[:, 2] / d[2]
    stamps = np.asarray(1000 + 600 * np.arange(n) if time_stamps is None else time_stamps, np.uint32)
    order = list(range(n)) if file_order is None else [int(k) for k in file_order]
    if sorted(order) != list(range(n)):
        raise ValueError("file_order must be a permutation of the slice indices")
    heads = np.zeros(n, IMAGE_HEADER)
    arr = np.zeros((n, 1, 1, ny, nx), np.float32)
    for row, k in enumerate(order):
        h = heads[row]
        h["version"] = 1
        h["data_type"] = ISMRMRD_FLOAT
        h["matrix_size"] = (nx, ny, 1)
        h["field_of_view"] = (nx * d[0], ny * d[1], thickness_mm)
        h["channels"] = 1
        h["position"] = A[:, :3] @ np.array([(nx - 1) / 2, (ny - 1) / 2, k]) + A[:, 3]
        h["read_dir"], h["phase_dir"], h["slice_dir"] = read, phase, normal
        h["slice"] = k
        h["acquisition_time_stamp"] = stamps[k]
        h["image_type"] = IMTYPE_MAGNITUDE
        h["image_index"] = row
        h["image_series_index"] = series_index
        arr[row, 0, 0] = data[:, :, k].T  # data[y][x]: x (read) fastest
    with h5py.File(str(path), "w") as f:
        g = f.require_group(group)
        strs = h5py.string_dtype("ascii")
        xml = _XML.format(nx=nx, ny=ny, fx=nx * d[0], fy=ny * d[1], fz=thickness_mm)
        g.create_dataset("xml", data=np.array([xml.encode()], dtype=object), dtype=strs, maxshape=(None,))
        v = g.create_group(variable)
        v.create_dataset("header", data=heads, maxshape=(None,))
        v.create_dataset("data", data=arr, maxshape=(None, 1, 1, ny, nx))
        v.create_dataset("attributes", data=np.array([b""] * n, dtype=object), dtype=strs, maxshape=(None,))
    return path
