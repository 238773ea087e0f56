#!/usr/bin/python3
# SPDX-License-Identifier: Apache-2.0
"""Writes the fuzzers' seed corpora (committed; small files only): tiny model files made by the
real converter, small NIfTI files in every layout the reader takes, and byte seeds for the
structure-aware ISMRMRD fuzzer. Rerun to regenerate:
    /usr/bin/python3 fuzz/make_corpus.py"""
import gzip
import json
import os
import subprocess
import sys
import tempfile

import nibabel as nib
import numpy as np

here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(here)
conv = [sys.executable, os.path.join(repo, "weights_converter", "dpmt_convert.py")]

# Models: 16 px canvases and a handful of channels, so one fuzz iteration (load, verify, a
# push) takes well under a millisecond.
tiny = {"input_size": 16, "channels": [2, 2, 4, 4, 4], "kernels": [3, 3, 3, 3, 3],
        "strides": [1, 1, 1, 1, 1], "paddings": ["same", "same", "same", "same", "same"],
        "pools": [False, True, False, True, False], "hidden": 4}
models = {
    "tiny": tiny,
    "tiny_mask": dict(tiny, centring="slice_mask", decoder_residual=True),
    "tiny_hard": dict(tiny, gate_activation="hard_sigmoid", head_variant="single", padding_style="torch"),
}
with tempfile.TemporaryDirectory() as tmp:
    for name, cfg in models.items():
        spec = os.path.join(tmp, name + ".json")
        with open(spec, "w") as f:
            json.dump(cfg, f)
        subprocess.run(conv + ["--random-init", spec, "-o", os.path.join(here, "corpus", "model", name + ".dpmt"),
                               "--seed", "3"], check=True, stdout=subprocess.DEVNULL)
    # the tiny model with an output correction (window 10, horizon 3): every map slightly off the
    # identity, so a push runs the whole correction
    corr = os.path.join(tmp, "correction.json")
    with open(corr, "w") as f:
        json.dump({"window": 10, "horizon": 3,
                   "estimates": [0.01] * sum(n * (n - 1) for n in range(1, 11)),
                   "predictions": [0.9 if i == n - 1 + k else 0.01 for n in range(1, 11) for k in range(3)
                                   for i in range(n + k)]}, f)
    subprocess.run(conv + ["--random-init", os.path.join(tmp, "tiny.json"), "-o",
                           os.path.join(here, "corpus", "model", "tiny_corrected.dpmt"), "--seed", "3",
                           "--correction", corr], check=True, stdout=subprocess.DEVNULL)

# NIfTI: single-file images (the in-memory reader takes no .hdr/.img pairs).
rng = np.random.default_rng(1)
nd = os.path.join(here, "corpus", "nifti")
for name, cls, dtype, endian in [("n1_i16", nib.Nifti1Image, np.int16, "<"),
                                 ("n1_f32_be", nib.Nifti1Image, np.float32, ">"),
                                 ("n2_u8", nib.Nifti2Image, np.uint8, "<"),
                                 ("n2_f64_be", nib.Nifti2Image, np.float64, ">")]:
    data = (rng.random((5, 4, 3)) * 100).astype(dtype)
    img = cls(data, np.diag([2.0, 2.0, 4.0, 1.0]), header=cls.header_class(endianness=endian))
    img.header.set_xyzt_units("mm")
    if name == "n1_i16":
        img.header.set_slope_inter(0.5, 3.0)
    path = os.path.join(nd, name + ".nii")
    img.to_filename(path)
    with open(path, "rb") as f:
        raw = f.read()
    with open(path + ".gz", "wb") as f:
        f.write(gzip.compress(raw, mtime=0))
# ISMRMRD: fuzz_ismrmrd builds its HDF5 files from the input's bytes (it never parses them as
# a file), so any bytes are a valid seed. The first byte picks one of the attack shapes
# (fuzz_ismrmrd.cpp, enum Shape): one seed per shape, then a few free ones of growing length.
SHAPES = ["free", "matrix_smaller", "matrix_larger", "header_rank2", "scalar_header", "data_group",
          "attributes", "unwritten_chunks", "many_tiny_images"]
idir = os.path.join(here, "corpus", "ismrmrd")
os.makedirs(idir, exist_ok=True)
for old in os.listdir(idir):
    os.remove(os.path.join(idir, old))
seed_rng = np.random.default_rng(1)
for i, name in enumerate(SHAPES):
    with open(os.path.join(idir, f"shape_{name}"), "wb") as f:
        f.write(bytes([i]) + seed_rng.integers(0, 256, 255, dtype=np.uint8).tobytes())
for i in range(4):
    with open(os.path.join(idir, f"free{i}"), "wb") as f:
        f.write(bytes([0]) + seed_rng.integers(0, 256, 128 * (i + 1), dtype=np.uint8).tobytes())
print("corpora in", os.path.join(here, "corpus"))
