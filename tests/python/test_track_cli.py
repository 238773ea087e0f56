# SPDX-License-Identifier: Apache-2.0
"""`dpmt track` (cli/track.cpp, docs/DESIGN.md section 6): NIfTI stacks in, long-format pose CSV out.

Runs the built binary (<repo>/build/dpmt) on small random-init models (64 px input) and on
stacks written with nibabel, and checks the CSV layout, the acquisition orders, agreement with
the engine driven through the Python binding, the summary and every error path.
"""
import csv
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
DPMT = REPO / "build" / "dpmt"
LIB = Path(os.environ.get("DPMT_LIB") or REPO / "build" / "libdpmt.so")
COLIN27 = Path("/usr/share/mricron/templates/ch2bet.nii.gz")
HEADER = ["t", "slice", "horizon", "target_slice", "lost", "time_s", "rx", "ry", "rz", "z", "wrx", "wry", "wrz", "cx", "cy", "cz",
          "px", "py", "pz", "nx", "ny", "nz", "ux", "uy", "uz", "steered"]
POSE_COLUMNS = ["t", "slice", "horizon", "rx", "ry", "rz", "z"]

pytestmark = pytest.mark.skipif(
    not DPMT.exists(), reason=f"dpmt binary not built at {DPMT} (cmake -S . -B build && cmake --build build)")


# ------------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def model(small_random_model):
    return small_random_model


def coronal_affine(zooms):
    """Voxel (i, j, k) -> RAS: i to the right, j superior, k anterior (the training slices')."""
    A = np.zeros((4, 4))
    A[0, 0], A[2, 1], A[1, 2], A[3, 3] = zooms[0], zooms[1], zooms[2], 1.0
    return A


def save_stack(path, data, zooms=(2.0, 2.0, 5.0), dtype=None, header_fn=None):
    data = np.asarray(data)
    img = nib.Nifti1Image(data if dtype is None else data.astype(dtype), coronal_affine(zooms))
    z = list(zooms) + [1.0] * max(0, data.ndim - len(zooms))
    img.header.set_zooms(tuple(z[:data.ndim]))
    img.header.set_xyzt_units("mm", "sec")
    if header_fn:
        header_fn(img)
    nib.save(img, str(path))
    return path


def random_stack(n=12, size=64, seed=0):
    rng = np.random.default_rng(seed)
    return (100.0 * rng.random((size, size, n))).astype(np.float32)


def smooth_stack(n=6, size=128, seed=1):
    """Blobs on a centred field of view; pixel centre (a + 0.5 - size/2) * 128/size mm."""
    rng = np.random.default_rng(seed)
    d = 128.0 / size
    u = (np.arange(size) + 0.5 - size / 2) * d
    U, V = np.meshgrid(u, u, indexing="ij")
    out = np.zeros((size, size, n), np.float32)
    for t in range(n):
        img = np.zeros_like(U)
        for _ in range(6):
            cu, cv = rng.uniform(-35, 35, 2)
            s = rng.uniform(6, 15)
            img += rng.uniform(0.3, 1.0) * np.exp(-((U - cu) ** 2 + (V - cv) ** 2) / (2 * s * s))
        img *= (U ** 2 + V ** 2) < 55.0 ** 2
        out[:, :, t] = 100 * img
    return out


def track(model, stack, out, *args, check=True, summary=True):
    """dpmt track; the summary on stdout (--summary -) unless the arguments name one or
    summary is False."""
    if summary and "--summary" not in args:
        args = (*args, "--summary", "-")
    cmd = [str(DPMT), "track", "--model", str(model), "--input", str(stack), "--output", str(out), *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    if check:
        assert r.returncode == 0, f"{cmd}\nstdout: {r.stdout}\nstderr: {r.stderr}"
    return r


def read_csv(path):
    """The columns t, slice, horizon, rx, ry, rz, z as an array (selected by name)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == HEADER
    idx = [HEADER.index(c) for c in POSE_COLUMNS]
    body = np.array([[float(row[i]) for i in idx] for row in rows[1:]])
    return body


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def check_layout(body, order, m):
    n = len(order)
    assert body.shape == (n * (m + 1), 7)
    t = np.repeat(np.arange(n), m + 1)
    h = np.tile(np.arange(m + 1), n)
    np.testing.assert_array_equal(body[:, 0], t)
    np.testing.assert_array_equal(body[:, 1], np.repeat(order, m + 1))
    np.testing.assert_array_equal(body[:, 2], h)
    assert np.all(np.isfinite(body[:, 3:]))


def poses(body, m):
    """(n, m+1, 4): [t, h] = pose of row (t, h)."""
    return body[:, 3:].reshape(-1, m + 1, 4)


def binding_run(model, data, order, window, horizon, spacing=(2.0, 2.0)):
    """The engine through reference/dpmt_ref/engine.py on the same slices, same order."""
    from dpmt_ref import engine
    if not LIB.exists():
        pytest.skip(f"engine library not built at {LIB}")
    mdl = engine.Model(str(model))
    out = np.zeros((len(order), horizon + 1, 4))
    with mdl.session(window, horizon) as s:
        for t, k in enumerate(order):
            r = s.push(np.ascontiguousarray(data[:, :, k]), spacing)  # pixels[a, b]
            est, pred = r.estimates, r.predictions
            out[t, 0] = est[-1]
            out[t, 1:] = pred
            s.advance()
    return out


# ------------------------------------------------------------------------------- success paths
def test_help():
    r = subprocess.run([str(DPMT), "track", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    for word in ("--model", "--input", "--output", "--order", "--window", "--horizon", "--summary",
                 "--quiet", "slice_code", "interleaved", "t,slice,horizon,target_slice,lost,time_s,rx,ry,rz,z,wrx,wry,wrz,cx,cy,cz,px,py,pz,nx,ny,nz,ux,uy,uz,steered",
                 "--gate", "--persistence",
                 "--version"):
        assert word in r.stdout


def test_stored_order_matches_binding(model, tmp_path):
    data = random_stack(12)
    stack = save_stack(tmp_path / "s.nii.gz", data)
    out = tmp_path / "p.csv"
    quiet = track(model, stack, out, "--horizon", "4", "--window", "5", summary=False)
    assert quiet.returncode == 0 and quiet.stdout == ""  # no --summary: none, and nothing on stdout
    r = track(model, stack, out, "--horizon", "4", "--window", "5", "--summary", "-")
    body = read_csv(out)
    check_layout(body, list(range(12)), 4)
    summary = json.loads(r.stdout)  # --summary -: JSON on stdout
    assert summary["slices"] == 12 and summary["lost_slices"] == 0
    assert summary["order"] == "stored" and summary["window"] == 5 and summary["horizon"] == 4
    assert summary["output"] == str(out) and summary["input"] == str(stack)
    assert summary["model"] == str(model)
    lat = summary["push_latency_ms"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert "12/12 slices" in r.stderr and "ms/push" in r.stderr
    ref = binding_run(model, data, list(range(12)), 5, 4)
    np.testing.assert_allclose(poses(body, 4), ref, atol=1e-5, rtol=0)
    assert not [p for p in tmp_path.iterdir() if ".tmp." in p.name]


def test_interleaved_order_and_summary_file(model, tmp_path):
    data = random_stack(9, seed=3)
    stack = save_stack(tmp_path / "s.nii", data)  # uncompressed
    out, summ = tmp_path / "p.csv", tmp_path / "summary.json"
    r = track(model, stack, out, "--order", "interleaved", "--horizon", "3", "--summary", str(summ), "--quiet")
    assert r.stdout == "" and r.stderr == ""
    order = [0, 2, 4, 6, 8, 1, 3, 5, 7]
    body = read_csv(out)
    check_layout(body, order, 3)
    s = json.loads(summ.read_text())
    assert s["order"] == "interleaved" and s["acquisition_order"] == order and s["slices"] == 9
    for key in ("p50", "p99", "max"):
        assert s["push_latency_ms"][key] > 0
    np.testing.assert_allclose(poses(body, 3), binding_run(model, data, order, 10, 3), atol=1e-5, rtol=0)


def test_order_file_subset(model, tmp_path):
    data = random_stack(10, seed=4)
    stack = save_stack(tmp_path / "s.nii.gz", data)
    order_file = tmp_path / "order.txt"
    order_file.write_text("# acquisition order\n7, 3 9\n0\n\n5,1   # trailing comment\n")
    order = [7, 3, 9, 0, 5, 1]
    out = tmp_path / "p.csv"
    r = track(model, stack, out, "--order", str(order_file), "--horizon", "2", "--window", "3")
    body = read_csv(out)
    check_layout(body, order, 2)
    assert json.loads(r.stdout)["acquisition_order"] == order
    np.testing.assert_allclose(poses(body, 2), binding_run(model, data, order, 3, 2), atol=1e-5, rtol=0)


def test_horizon_zero(model, tmp_path):
    stack = save_stack(tmp_path / "s.nii.gz", random_stack(5))
    out = tmp_path / "p.csv"
    track(model, stack, out, "--horizon", "0", "--quiet")
    check_layout(read_csv(out), list(range(5)), 0)


SLICE_CODES = {1: "sequential increasing", 2: "sequential decreasing", 3: "alternating increasing",
               4: "alternating decreasing", 5: "alternating increasing 2", 6: "alternating decreasing 2"}


@pytest.mark.parametrize("code", sorted(SLICE_CODES))
@pytest.mark.parametrize("padded", [False, True])
def test_slice_code_order(model, tmp_path, code, padded):
    n = 9
    data = random_stack(n, seed=code)

    def set_code(img):
        h = img.header
        h.set_dim_info(slice=2)
        h["slice_code"] = code
        if padded:
            h["slice_start"], h["slice_end"] = 1, n - 2
        h.set_slice_duration(0.1)

    stack = save_stack(tmp_path / "s.nii.gz", data, header_fn=set_code)
    # expected: nibabel's slice timing, slices sorted by acquisition time (padding slices excluded)
    times = nib.load(str(stack)).header.get_slice_times()
    timed = [(tm, k) for k, tm in enumerate(times) if tm is not None]
    expected = [k for tm, k in sorted(timed)]
    assert len(expected) == (n - 2 if padded else n)
    out = tmp_path / "p.csv"
    r = track(model, stack, out, "--order", "slice_code", "--horizon", "2", "--quiet")
    check_layout(read_csv(out), expected, 2)
    assert json.loads(r.stdout)["order"].startswith(f"slice_code {code}")
    # without --order the header's slice_code is used, and stderr says so
    out2 = tmp_path / "p2.csv"
    r2 = track(model, stack, out2, "--horizon", "2")
    assert "slice_code" in r2.stderr
    check_layout(read_csv(out2), expected, 2)


def test_slice_code_for_another_axis_is_ignored_by_default(model, tmp_path):
    def set_code(img):
        img.header.set_dim_info(slice=0)
        img.header["slice_code"] = 3

    stack = save_stack(tmp_path / "s.nii.gz", random_stack(6), header_fn=set_code)
    out = tmp_path / "p.csv"
    r = track(model, stack, out, "--horizon", "1")
    check_layout(read_csv(out), list(range(6)), 1)
    assert json.loads(r.stdout)["order"] == "stored"
    r = track(model, stack, out, "--order", "slice_code", check=False)
    assert r.returncode != 0 and "dpmt track: error:" in r.stderr


def test_lost_slice_counted(model, tmp_path):
    data = random_stack(8, seed=5)
    data[:, :, 2] = 0
    data[:, :, 6] = 0
    stack = save_stack(tmp_path / "s.nii.gz", data)
    out = tmp_path / "p.csv"
    r = track(model, stack, out, "--horizon", "2", "--quiet")
    assert json.loads(r.stdout)["lost_slices"] == 2
    body = read_csv(out)
    check_layout(body, list(range(8)), 2)
    np.testing.assert_allclose(poses(body, 2), binding_run(model, data, list(range(8)), 10, 2), atol=1e-5, rtol=0)


def test_4d_with_one_volume(model, tmp_path):
    data = random_stack(6)[..., None]
    stack = save_stack(tmp_path / "s.nii.gz", data, zooms=(2.0, 2.0, 5.0, 1.0))
    out = tmp_path / "p.csv"
    track(model, stack, out, "--horizon", "1", "--quiet")
    check_layout(read_csv(out), list(range(6)), 1)


def test_datatypes_scaling_and_units(model, tmp_path):
    """int16 with scl_slope/scl_inter equals the scaled float32 stack; micron units are mm/1000."""
    rng = np.random.default_rng(6)
    raw = rng.integers(0, 3000, size=(64, 64, 5)).astype(np.int16)
    slope, inter = 0.5, 3.0
    ref = save_stack(tmp_path / "f.nii.gz", (raw * slope + inter).astype(np.float32))

    def scaled(img):
        img.header.set_slope_inter(slope, inter)

    img = nib.Nifti1Image(raw, np.diag([2.0, 2.0, 5.0, 1.0]))
    img.header.set_data_dtype(np.int16)
    img.header.set_slope_inter(slope, inter)
    img.header.set_xyzt_units("mm", "sec")
    i16 = tmp_path / "i16.nii.gz"
    nib.save(img, str(i16))
    assert nib.load(str(i16)).get_data_dtype() == np.int16

    um = nib.Nifti1Image((raw * slope + inter).astype(np.float64), np.diag([2000.0, 2000.0, 5000.0, 1.0]))
    um.header.set_xyzt_units("micron", "sec")
    f64um = tmp_path / "f64um.nii.gz"
    nib.save(um, str(f64um))

    u8 = save_stack(tmp_path / "u8.nii.gz", np.clip(raw // 12, 0, 255), dtype=np.uint8)
    i32 = save_stack(tmp_path / "i32.nii.gz", np.clip(raw // 12, 0, 255), dtype=np.int32)

    outs = {}
    for name, path in [("ref", ref), ("i16", i16), ("f64um", f64um), ("u8", u8), ("i32", i32)]:
        outs[name] = tmp_path / f"{name}.csv"
        r = track(model, path, outs[name], "--horizon", "2", "--quiet")
        if name == "f64um":
            assert json.loads(r.stdout)["pixel_spacing_mm"] == [2, 2]
    base = read_csv(outs["ref"])
    np.testing.assert_array_equal(read_csv(outs["i16"]), base)
    np.testing.assert_allclose(read_csv(outs["f64um"]), base, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(read_csv(outs["u8"]), read_csv(outs["i32"]))


def test_big_endian_and_file_pair(model, tmp_path):
    """Byte-swapped data and a .hdr/.img pair read the same as a native single file."""
    data = random_stack(5, seed=8)
    ref = save_stack(tmp_path / "ref.nii.gz", data)
    be_hdr = nib.Nifti1Header(endianness=">")
    be = nib.Nifti1Image(data, np.diag([2.0, 2.0, 5.0, 1.0]), be_hdr)
    be.header.set_xyzt_units("mm", "sec")
    be_path = tmp_path / "be.nii"
    nib.save(be, str(be_path))
    assert be_path.read_bytes()[:4] == (348).to_bytes(4, "big")
    pair = nib.Nifti1Pair(data, np.diag([2.0, 2.0, 5.0, 1.0]))
    pair.header.set_xyzt_units("mm", "sec")
    pair_path = tmp_path / "pair.hdr"
    nib.save(pair, str(pair_path))
    assert (tmp_path / "pair.img").exists()
    outs = [tmp_path / f"{k}.csv" for k in ("ref", "be", "pair")]
    for path, out in zip([ref, be_path, pair_path], outs):
        track(model, path, out, "--horizon", "2", "--quiet")
    base = read_csv(outs[0])
    for out in outs[1:]:
        np.testing.assert_array_equal(read_csv(out), base)


def test_resampled_stack(model, tmp_path):
    """A 128 x 128 stack at 1 mm gives the results of the same content at 2 mm (64 x 64): the
    canvas pixel centres fall midway between four 1 mm pixels, so the engine's bilinear
    resampling is the 2 x 2 block mean."""
    fine = smooth_stack(6, 128)
    coarse = fine.reshape(64, 2, 64, 2, 6).mean(axis=(1, 3)).astype(np.float32)
    s1 = save_stack(tmp_path / "fine.nii.gz", fine, zooms=(1.0, 1.0, 5.0))
    s2 = save_stack(tmp_path / "coarse.nii.gz", coarse, zooms=(2.0, 2.0, 5.0))
    o1, o2 = tmp_path / "fine.csv", tmp_path / "coarse.csv"
    track(model, s1, o1, "--horizon", "3", "--quiet")
    track(model, s2, o2, "--horizon", "3", "--quiet")
    b1, b2 = read_csv(o1), read_csv(o2)
    check_layout(b1, list(range(6)), 3)
    np.testing.assert_allclose(b1, b2, atol=1e-3, rtol=0)


def test_colin27_simulated_acquisition(model, tmp_path):
    if not COLIN27.exists():
        pytest.skip(f"Colin27 template {COLIN27} not installed (Debian package mricron-data)")
    acq = tmp_path / "acq"
    r = subprocess.run([sys.executable, "-m", "dpmt_ref.simulate", "--colin27", "--out", str(acq),
                        "--size", "64", "--slices", "12", "--seed", "2"],
                       capture_output=True, text=True, cwd=REPO / "reference", timeout=120)
    assert r.returncode == 0, r.stderr
    stack = acq / "stack.nii.gz"
    out = tmp_path / "p.csv"
    r = track(model, stack, out, "--horizon", "10", "--quiet")
    body = read_csv(out)
    check_layout(body, list(range(12)), 10)
    s = json.loads(r.stdout)
    assert s["slices"] == 12 and s["stack_size"] == [64, 64, 12] and s["pixel_spacing_mm"] == [2, 2]
    data = np.asarray(nib.load(str(stack)).dataobj, dtype=np.float32)
    np.testing.assert_allclose(poses(body, 10), binding_run(model, data, list(range(12)), 10, 10),
                               atol=1e-5, rtol=0)


# ------------------------------------------------------------------------------- error paths
@pytest.fixture()
def good_stack(tmp_path):
    return save_stack(tmp_path / "good.nii.gz", random_stack(6))


def expect_error(r, out, words=()):
    assert r.returncode not in (0, None) and 0 < r.returncode < 128, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    err = [ln for ln in lines if ln.startswith("dpmt track: error:")]
    assert len(err) == 1, r.stderr
    assert "Traceback" not in r.stderr and "terminate" not in r.stderr
    for w in words:
        assert w in err[0], (w, err[0])
    assert not Path(out).exists()
    assert not [p for p in Path(out).parent.iterdir() if ".tmp." in p.name] if Path(out).parent.exists() else True
    return err[0]


def test_error_missing_model(tmp_path, good_stack):
    out = tmp_path / "p.csv"
    expect_error(track(tmp_path / "nope.dpmt", good_stack, out, "--quiet", check=False), out, ["nope.dpmt"])


def test_error_corrupt_model(tmp_path, good_stack):
    bad = tmp_path / "bad.dpmt"
    bad.write_bytes(b"this is not a model" * 10)
    out = tmp_path / "p.csv"
    line = expect_error(track(bad, good_stack, out, "--quiet", check=False), out, ["cannot load model"])
    assert "DPMT_ERR" in line  # the engine's status and dpmt_last_error text


def test_error_missing_input(model, tmp_path):
    out = tmp_path / "p.csv"
    expect_error(track(model, tmp_path / "none.nii.gz", out, check=False), out, ["none.nii.gz", "does not exist"])


@pytest.mark.parametrize("name,content", [("text.nii", b"hello, not an image\n" * 40),
                                          ("short.nii.gz", b"x"),
                                          ("garbage.nii.gz", bytes(range(256)) * 8),
                                          ("stack.txt", b"0 1 2\n")])
def test_error_not_nifti(model, tmp_path, name, content):
    p = tmp_path / name
    p.write_bytes(content)
    out = tmp_path / "p.csv"
    expect_error(track(model, p, out, check=False), out, ["NIfTI"])


def test_error_truncated_data(model, tmp_path, good_stack):
    raw = tmp_path / "s.nii"
    save_stack(raw, random_stack(6))
    trunc = tmp_path / "trunc.nii"
    trunc.write_bytes(raw.read_bytes()[:5000])
    out = tmp_path / "p.csv"
    expect_error(track(model, trunc, out, check=False), out)


@pytest.mark.parametrize("shape,dims", [((64, 64), "2D"), ((64, 64, 4, 3), "4D"), ((64, 64, 4, 1, 2), "5D")])
def test_error_dimensions(model, tmp_path, shape, dims):
    p = tmp_path / "s.nii.gz"
    nib.save(nib.Nifti1Image(np.ones(shape, np.float32), np.eye(4)), str(p))
    out = tmp_path / "p.csv"
    line = expect_error(track(model, p, out, check=False), out, [dims])
    assert " x ".join(str(s) for s in shape) in line


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_error_non_finite(model, tmp_path, bad):
    data = random_stack(6)
    data[10, 20, 4] = bad
    p = save_stack(tmp_path / "s.nii.gz", data)
    out = tmp_path / "p.csv"
    expect_error(track(model, p, out, "--quiet", check=False), out, ["slice 4"])
    # in interleaved order slice 4 is acquisition 2
    expect_error(track(model, p, out, "--quiet", "--order", "interleaved", check=False), out,
                 ["slice 4 (acquisition 2)"])


def test_error_non_finite_float64(model, tmp_path):
    data = random_stack(4).astype(np.float64)
    data[1, 2, 1] = np.nan
    p = tmp_path / "d.nii.gz"
    nib.save(nib.Nifti1Image(data, np.diag([2.0, 2.0, 5.0, 1.0])), str(p))
    out = tmp_path / "p.csv"
    expect_error(track(model, p, out, check=False), out, ["slice 1", "not finite"])


def test_error_complex_datatype(model, tmp_path):
    p = tmp_path / "c.nii.gz"
    nib.save(nib.Nifti1Image(np.ones((64, 64, 3), np.complex64), np.eye(4)), str(p))
    out = tmp_path / "p.csv"
    expect_error(track(model, p, out, check=False), out, ["datatype"])


def test_error_order_values(model, tmp_path, good_stack):
    out = tmp_path / "p.csv"
    expect_error(track(model, good_stack, out, "--order", "random", check=False), out, ["random"])
    expect_error(track(model, good_stack, out, "--order", str(tmp_path), check=False), out)  # a directory
    cases = {"range.txt": ("0 1 6", ["6", "out of range"]),
             "neg.txt": ("2,-1", ["-1"]),
             "repeat.txt": ("0 1 2 1", ["1", "twice"]),
             "word.txt": ("0 one 2", ["one"]),
             "float.txt": ("0 1.5", ["1.5"]),
             "empty.txt": ("# nothing\n", ["no slice indices"])}
    for name, (text, words) in cases.items():
        f = tmp_path / name
        f.write_text(text)
        expect_error(track(model, good_stack, out, "--order", str(f), check=False), out, words)
    if os.geteuid() != 0:  # root reads anything
        f = tmp_path / "locked.txt"
        f.write_text("0 1")
        f.chmod(0)
        expect_error(track(model, good_stack, out, "--order", str(f), check=False), out, ["locked.txt"])


def test_error_slice_code_unknown(model, tmp_path, good_stack):
    out = tmp_path / "p.csv"
    expect_error(track(model, good_stack, out, "--order", "slice_code", check=False), out, ["slice_code"])

    def bad_range(img):
        img.header.set_dim_info(slice=2)
        img.header["slice_code"] = 1
        img.header["slice_start"], img.header["slice_end"] = 2, 9

    p = save_stack(tmp_path / "r.nii.gz", random_stack(6), header_fn=bad_range)
    expect_error(track(model, p, out, "--order", "slice_code", check=False), out, ["slice_end"])


@pytest.mark.parametrize("args", [["--window", "0"], ["--window", "-3"], ["--window", "ten"],
                                  ["--window", "100000"], ["--horizon", "-1"], ["--horizon", "2x"],
                                  ["--horizon", "99999"], ["--window="], ["--threads", "0"]])
def test_error_bad_numbers(model, tmp_path, good_stack, args):
    out = tmp_path / "p.csv"
    expect_error(track(model, good_stack, out, *args, check=False), out, [args[0].split("=")[0]])


@pytest.mark.parametrize("drop", ["--model", "--input", "--output"])
def test_error_missing_required(model, tmp_path, good_stack, drop):
    out = tmp_path / "p.csv"
    opts = {"--model": str(model), "--input": str(good_stack), "--output": str(out)}
    del opts[drop]
    cmd = [str(DPMT), "track"] + [x for kv in opts.items() for x in kv]
    expect_error(subprocess.run(cmd, capture_output=True, text=True), out, [drop])


def test_error_unknown_option_and_stray_argument(model, tmp_path, good_stack):
    out = tmp_path / "p.csv"
    expect_error(track(model, good_stack, out, "--speed", "3", check=False), out, ["--speed"])
    expect_error(track(model, good_stack, out, "extra", check=False), out, ["extra"])
    expect_error(track(model, good_stack, out, "--horizon", check=False), out, ["--horizon"])


def test_error_unwritable_output(model, tmp_path, good_stack):
    out = tmp_path / "no" / "such" / "dir" / "p.csv"
    expect_error(track(model, good_stack, out, check=False), out, ["cannot write"])
    expect_error(track(model, good_stack, tmp_path, check=False), tmp_path / "x.csv", ["directory"])


def test_error_keeps_previous_output(model, tmp_path, good_stack):
    """A failed run neither truncates nor replaces an existing output file."""
    out = tmp_path / "p.csv"
    out.write_text("previous\n")
    data = random_stack(6)
    data[0, 0, 5] = np.nan
    p = save_stack(tmp_path / "nan.nii.gz", data)
    r = track(model, p, out, "--quiet", check=False)
    assert r.returncode != 0 and "dpmt track: error:" in r.stderr
    assert out.read_text() == "previous\n"
    assert not [q for q in tmp_path.iterdir() if ".tmp." in q.name]


# ------------------------------------------------------------------------------- --mask
@pytest.fixture(scope="module")
def mask_model(tmp_path_factory):
    """The small random configuration, marked as trained for slice_mask centring, with a
    residual decoder."""
    d = tmp_path_factory.mktemp("mask_model")
    cfg = d / "cfg.json"
    from dpmt_ref.model import small_config
    c = small_config(centring="slice_mask", decoder_residual=True).to_dict()
    cfg.write_text(json.dumps(c))
    out = d / "mask.dpmt"
    r = subprocess.run([sys.executable, str(REPO / "weights_converter" / "dpmt_convert.py"), "--random-init",
                        str(cfg), "-o", str(out)], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    return out


def blob_stack(n=6, size=96, seed=3):
    """Textured discs off the slice centre with their masks (pixel 1.5 mm), one empty mask."""
    rng = np.random.default_rng(seed)
    u = (np.arange(size) + 0.5 - size / 2) * 1.5
    U, V = np.meshgrid(u, u, indexing="ij")
    data = np.zeros((size, size, n), np.float32)
    mask = np.zeros((size, size, n), np.uint8)
    for t in range(n):
        ca, cb = rng.uniform(-15, 15, 2)
        r = np.hypot(U - ca, (V - cb) * 1.2)
        mask[:, :, t] = r < 35
        data[:, :, t] = (100 + 30 * np.sin(U / 4 + t) * np.cos(V / 6)) * (r < 40) + rng.random(U.shape)
    mask[:, :, 2] = 0   # this slice's brain extraction found nothing: a lost slice
    return data, mask


def test_mask_track_matches_binding(mask_model, tmp_path):
    data, mask = blob_stack()
    stack = save_stack(tmp_path / "s.nii.gz", data, zooms=(1.5, 1.5, 5.0))
    msk = save_stack(tmp_path / "m.nii.gz", mask, zooms=(1.5, 1.5, 5.0))
    out = tmp_path / "p.csv"
    r = track(mask_model, stack, out, "--mask", msk, "--horizon", "4", "--quiet")
    s = json.loads(r.stdout)
    assert s["centring"] == "slice_mask" and s["lost_slices"] == 1 and s["lost_slice_indices"] == [2]
    body = read_csv(out)
    check_layout(body, list(range(6)), 4)
    from dpmt_ref import engine
    mdl = engine.Model(str(mask_model))
    want = np.zeros((6, 5, 4))
    with mdl.session(10, 4) as sess:
        for t in range(6):
            r = sess.push(data[:, :, t], (1.5, 1.5), mask=mask[:, :, t])
            est, pred = r.estimates, r.predictions
            want[t, 0], want[t, 1:] = est[-1], pred
            sess.advance()
    np.testing.assert_allclose(poses(body, 4), want, atol=1e-5, rtol=0)


def test_mask_errors(mask_model, model, tmp_path):
    data, mask = blob_stack(n=3)
    stack = save_stack(tmp_path / "s.nii.gz", data, zooms=(1.5, 1.5, 5.0))
    msk = save_stack(tmp_path / "m.nii.gz", mask, zooms=(1.5, 1.5, 5.0))
    out = tmp_path / "p.csv"
    r = track(mask_model, stack, out, check=False)
    assert r.returncode == 2 and "--mask" in r.stderr and "slice_mask" in r.stderr
    r = track(model, stack, out, "--mask", msk, check=False)
    assert r.returncode == 2 and "brain_centre" in r.stderr
    small = save_stack(tmp_path / "small.nii.gz", mask[:48], zooms=(1.5, 1.5, 5.0))
    r = track(mask_model, stack, out, "--mask", small, check=False)
    assert r.returncode == 1 and "same grid" in r.stderr
    r = track(mask_model, stack, out, "--mask", tmp_path / "none.nii.gz", check=False)
    assert r.returncode == 1 and "does not exist" in r.stderr
    assert not out.exists()


def test_target_slice_lost_and_time_columns(model, tmp_path):
    """target_slice is the stack index of acquisition t + h (empty beyond the end); lost marks
    acquisition t's lost slice; time_s comes from the header's slice_duration (in ms here)."""
    data = random_stack(8)
    data[:, :, 2] = 0  # stack index 2 is lost

    def timing(img):
        img.header["slice_duration"] = 250.0
        img.header.set_xyzt_units("mm", "msec")

    p = save_stack(tmp_path / "s.nii.gz", data, header_fn=timing)
    out, summ = tmp_path / "p.csv", tmp_path / "s.json"
    r = track(model, p, out, "--order", "interleaved", "--horizon", "3", "--summary", str(summ), "--quiet")
    order = [0, 2, 4, 6, 1, 3, 5, 7]
    rows = read_rows(out)
    assert len(rows) == 8 * 4
    for row in rows:
        t, h = int(row["t"]), int(row["horizon"])
        assert int(row["slice"]) == order[t]
        assert row["target_slice"] == (str(order[t + h]) if t + h < 8 else "")
        assert row["lost"] == ("1" if order[t] == 2 else "0")
        assert float(row["time_s"]) == pytest.approx(0.25 * (t + h))
    s = json.loads(summ.read_text())
    assert s["lost_slice_indices"] == [2] and s["slice_duration_s"] == pytest.approx(0.25)
    assert set(HEADER) <= set(",".join(s["columns"]).split(","))
    # without timing in the header the column is empty
    q = save_stack(tmp_path / "q.nii.gz", random_stack(4))
    track(model, q, out, "--horizon", "1", "--quiet")
    assert {row["time_s"] for row in read_rows(out)} == {""}


def test_a_window_other_than_the_training_window_is_a_warning(model, tmp_path):
    p = save_stack(tmp_path / "s.nii.gz", random_stack(12))
    out, summ = tmp_path / "p.csv", tmp_path / "s.json"
    r = track(model, p, out, "--window", "30", "--summary", str(summ))
    assert "warning: --window 30 differs from the model's training window 10" in r.stderr
    s = json.loads(summ.read_text())
    assert s["window"] == 30 and s["training_window"] == 10 and len(s["warnings"]) == 1
    track(model, p, out, "--summary", str(summ), "--quiet")
    s = json.loads(summ.read_text())
    assert s["window"] == 10 and s["warnings"] == []


@pytest.mark.parametrize("args,out_words", [
    (["--version"], ["dpmt 0."]), (["-V"], ["dpmt 0."]), (["help"], ["usage: dpmt"]),
    (["help", "track"], ["--model"]), (["info", "--help"], ["MODEL"]), (["track", "--version"], ["dpmt 0."]),
    (["verify", "--help"], ["self-tests"]),
])
def test_help_and_version_everywhere(args, out_words):
    r = subprocess.run([str(DPMT), *args], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for w in out_words:
        assert w in r.stdout, (args, r.stdout[:300])


def test_docs_name_every_kernel_of_the_table(model):
    """The kernel names a user reads (dpmt.h, cli/README.md, the README) are the engine's table:
    `dpmt info` prints it (dpmt_conv_kernel_name), and each name appears in each document."""
    out = subprocess.run([str(DPMT), "info", str(model)], capture_output=True, text=True, check=True).stdout
    line = next(l for l in out.splitlines() if l.startswith("conv kernels"))
    names = [n.strip() for n in line.split("(")[0][len("conv kernels"):].split(">")]
    assert names[-1] == "reference" and "direct" in names and len(names) >= 3, line
    runs_as = [l.split()[-1] for l in out.splitlines() if l[:1] == " " and l.split()[0].isdigit()]
    assert runs_as and all(r in names or (r.endswith("-phase") and r[:-6] in names) for r in runs_as), runs_as
    for doc in ("include/dpmt/dpmt.h", "cli/README.md", "README.md", "docs/DESIGN.md"):
        text = (REPO / doc).read_text()
        missing = [n for n in names if f'"{n}"' not in text and f"`{n}`" not in text and n not in text.split()]
        assert not missing, f"{doc} does not name the kernels {missing}"


def test_dpmt_isa_caps_the_instruction_set_and_a_bad_value_is_refused(model):
    """DPMT_ISA caps the engine's instruction set (as a CPU without the higher ones would); `dpmt info`
    prints the set in use and the precisions; an unknown value is a clear error, not a fallback."""
    def info(isa):
        env = dict(os.environ, DPMT_ISA=isa)
        return subprocess.run([str(DPMT), "info", str(model)], capture_output=True, text=True, env=env)
    ref = info("reference")
    assert ref.returncode == 0, ref.stderr
    assert re.search(r"^kernels +reference ", ref.stdout, re.M), ref.stdout
    assert re.search(r"^conv kernels +reference ", ref.stdout, re.M)
    assert re.search(r"^precisions +fp32, bf16w, int8w  \(", ref.stdout, re.M), ref.stdout  # no bf16 on the reference set
    best = info("")
    assert best.returncode == 0
    assert re.search(r"^kernels +(avx512|avx2|neon|reference) ", best.stdout, re.M)
    # "avx512" caps below AVX512-BF16 (what an Ice Lake runs); "avx512-bf16" is the set with it.
    def line(out, key):
        return re.search(rf"^{key} +(.*)$", out, re.M).group(1)
    if line(best.stdout, "kernels").startswith("avx512 "):
        capped, full = info("avx512"), info("avx512-bf16")
        assert capped.returncode == 0 and full.returncode == 0, capped.stderr + full.stderr
        assert line(capped.stdout, "kernels").startswith("avx512 (bf16 sessions not available")
        assert re.search(r"^precisions +fp32, bf16w, int8w  \(", capped.stdout, re.M), capped.stdout
        assert line(full.stdout, "precisions") == line(best.stdout, "precisions")
        assert line(full.stdout, "kernels") == line(best.stdout, "kernels")
    bad = info("sse9")
    assert bad.returncode != 0
    assert "DPMT_ISA=sse9 is not one of" in bad.stderr and "reference" in bad.stderr
    assert "avx512-bf16, avx512" in bad.stderr or "avx512" not in line(best.stdout, "kernels")
    refused = info("reference-bf16")  # a set without bf16 variants has no "-bf16" level
    assert refused.returncode != 0 and "DPMT_ISA=reference-bf16 is not one of" in refused.stderr


def test_every_command_reports_a_bad_model_the_same_way(tmp_path):
    """One error convention (cli/error.h): one line 'dpmt COMMAND: error: ...' and exit status 1 for a
    model that cannot be loaded, whichever command loads it (info and verify exited 2 before)."""
    bad = tmp_path / "bad.dpmt"
    bad.write_bytes(b"not a model at all" * 10)
    stack = save_stack(tmp_path / "s.nii.gz", random_stack(4))
    for cmd in (["info", str(bad)], ["verify", str(bad)],
                ["track", "--model", str(bad), "--input", str(stack), "--output", str(tmp_path / "p.csv")]):
        r = subprocess.run([str(DPMT), *cmd], capture_output=True, text=True)
        lines = r.stderr.splitlines()
        assert r.returncode == 1, (cmd, r.returncode, r.stderr)
        assert len(lines) == 1 and lines[0].startswith(f"dpmt {cmd[0]}: error: cannot load model {bad}"), r.stderr
    r = subprocess.run([str(DPMT), "info", "--window", "0", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.startswith("dpmt info: error: --window"), r.stderr


def readme_columns():
    text = (REPO / "cli" / "README.md").read_text()
    table = text[text.index("| column | meaning | unit |"):].split("\n\n")[0].splitlines()[2:]
    out = {}
    for line in table:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        out[cells[0].strip("`")] = {"meaning": cells[1].replace("`", ""), "unit": cells[2]}
    return out


def test_the_column_descriptions_are_written_once(model, tmp_path):
    """The CSV header, the summary's `columns`, `dpmt track --help` and cli/README.md's table all come
    from one table (cli/columns.cpp)."""
    p = save_stack(tmp_path / "s.nii.gz", random_stack(4))
    out, summ = tmp_path / "p.csv", tmp_path / "s.json"
    r = track(model, p, out, "--summary", str(summ), "--quiet")
    assert r.returncode == 0, r.stderr
    columns = json.loads(summ.read_text())["columns"]
    assert ",".join(columns) == out.read_text().splitlines()[0]
    assert readme_columns() == columns
    help_text = " ".join(subprocess.run([str(DPMT), "track", "--help"], capture_output=True, text=True).stdout.split())
    for names, c in columns.items():
        assert f"{names} {c['meaning']}" in help_text, names
