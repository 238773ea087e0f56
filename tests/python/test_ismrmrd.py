# SPDX-License-Identifier: Apache-2.0
"""ISMRMRD image input (cli/ismrmrd_stack.cpp, `dpmt track --input FILE.h5`): images with
their own geometry, tracked in the order of their time stamps, poses in LPS.

The simulator writes the same acquisition as NIfTI and as ISMRMRD (dpmt_ref.ismrmrd_io, h5py);
both must give the same model-frame poses bit for bit, and world poses that differ exactly by
the RAS -> LPS change of axes. A file written by Debian's own ISMRMRD tools (libismrmrd 1.8:
ismrmrd_generate_cartesian_shepp_logan, then ismrmrd_recon_cartesian_2d) is read; it carries no
geometry (zero directions, no time stamps), which `dpmt track` names as the error it is.
"""
import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "reference"))
DPMT = REPO / "build" / "dpmt"
READER = REPO / "build" / "tests" / "dpmt_read_ismrmrd"
MODEL = REPO / "models" / "dpmt-fetal64m" / "dpmt-fetal64m.dpmt"
h5py = pytest.importorskip("h5py", reason="python3-h5py is not installed (scripts/install-deps.sh installs it)")

pytestmark = pytest.mark.skipif(not READER.exists(),
                                reason=f"{READER} not built: dpmt was configured without libismrmrd-dev")

from dpmt_ref import ismrmrd_io  # noqa: E402
from dpmt_ref import simulate as simw  # noqa: E402
from dpmt_ref import simulator as sim  # noqa: E402
from dpmt_ref.geometry import euler_to_matrix, rotvec_to_matrix  # noqa: E402

P = np.diag([-1.0, -1.0, 1.0])  # RAS -> LPS


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def col(rs, names):
    return np.array([[float(r[c]) if r[c] != "" else np.nan for c in names] for r in rs])


def track(inp, mask, out, *extra, check=True):
    r = subprocess.run([str(DPMT), "track", "--model", str(MODEL), "--input", str(inp), "--mask", str(mask),
                        "--output", str(out), "--quiet", *extra], capture_output=True, text=True)
    if check:
        assert r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="module")
def acq(phantom_volume, tmp_path_factory):
    d = tmp_path_factory.mktemp("ismrmrd")
    seq = sim.simulate_sequence(phantom_volume, np.random.default_rng(7), size=64, n_est=10, n_pred=10,
                                centring="slice_mask")
    simw.write_acquisition(seq, d, volume=phantom_volume, pixel_mm=1.0, storage="swap",
                           scene_rotation=euler_to_matrix(np.array([5.0, 12.0, -8.0])), ismrmrd=True)
    return d


def test_the_simulators_file_is_read_in_time_stamp_order(acq):
    r = subprocess.run([str(READER), str(acq / "stack.h5")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["variables"] == ["image_0"] and len(info["images"]) == 10
    assert all(im["geometry_ok"] for im in info["images"])
    stamps = [im["time_stamp"] for im in info["images"]]
    assert stamps == sorted(stamps, reverse=True)  # stored last acquisition first


def test_ismrmrd_and_nifti_give_the_same_poses_in_their_frames(acq, tmp_path):
    track(acq / "stack.nii.gz", acq / "mask.nii.gz", tmp_path / "n.csv")
    track(acq / "stack.h5", acq / "mask.h5", tmp_path / "i.csv", "--summary", str(tmp_path / "s.json"))
    n, i = rows(tmp_path / "n.csv"), rows(tmp_path / "i.csv")
    assert len(n) == len(i)
    model_cols = ["t", "horizon", "lost", "rx", "ry", "rz", "z"]
    assert [[r[c] for c in model_cols] for r in i] == [[r[c] for c in model_cols] for r in n]
    # the file holds the slices in reverse order: image index = 9 - stack index
    assert [int(r["slice"]) for r in i] == [9 - int(r["slice"]) for r in n]
    Wn, Wi = rotvec_to_matrix(col(n, ["wrx", "wry", "wrz"])), rotvec_to_matrix(col(i, ["wrx", "wry", "wrz"]))
    np.testing.assert_allclose(Wi, P[None] @ Wn, atol=2e-6)
    for cols, tol in ((["cx", "cy", "cz"], 1e-3), (["px", "py", "pz"], 1e-3), (["nx", "ny", "nz"], 1e-5),
                      (["ux", "uy", "uz"], 1e-5)):
        np.testing.assert_allclose(col(i, cols), col(n, cols) @ P.T, atol=tol, equal_nan=True)
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["format"] == "ISMRMRD" and "LPS" in s["frame"]["world"] and s["order"] == "acquisition_time_stamp"
    assert s["warnings"] == []


def edit(src, dst, fn, variable="image_0"):
    shutil.copyfile(src, dst)
    with h5py.File(str(dst), "r+") as f:
        h = f[f"dataset/{variable}/header"]
        heads = h[...]
        fn(heads)
        h[...] = heads
    return dst


@pytest.mark.parametrize("what,fn,message", [
    ("no time stamp", lambda h: h.__setitem__("acquisition_time_stamp", 0), "acquisition_time_stamp is 0"),
    ("same time stamp", lambda h: h["acquisition_time_stamp"].__setitem__(slice(0, 2), 5000),
     "the same acquisition_time_stamp"),
    ("zero read_dir", lambda h: h["read_dir"].__setitem__(slice(3, 4), 0.0), "image 3 of 'dataset/image_0': read_dir"),
    ("oblique phase", lambda h: h["phase_dir"].__setitem__(slice(None), h["read_dir"] * 0.6 + h["phase_dir"] * 0.8),
     "phase_dir is not orthogonal to read_dir"),
    ("bad fov", lambda h: h["field_of_view"].__setitem__(slice(0, 1), -1.0), "field_of_view"),
    ("3-D", lambda h: h["matrix_size"].__setitem__((slice(1, 2), 2), 4), "matrix_size"),
])
def test_bad_headers_name_the_image_and_the_field(acq, tmp_path, what, fn, message):
    bad = edit(acq / "stack.h5", tmp_path / "bad.h5", fn)
    r = track(bad, acq / "mask.h5", tmp_path / "p.csv", check=False)
    assert r.returncode == 1 and message in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "p.csv").exists()


def test_missing_images_and_mask_mismatch(acq, tmp_path):
    empty = tmp_path / "empty.h5"
    with h5py.File(str(empty), "w") as f:
        f.create_group("dataset").create_dataset("xml", data=np.array([b"<ismrmrdHeader/>"], dtype=object),
                                                 dtype=h5py.string_dtype("ascii"))
    r = track(empty, acq / "mask.h5", tmp_path / "p.csv", check=False)
    assert r.returncode == 1 and "holds no image data" in r.stderr, r.stderr
    r = track(acq / "stack.h5", acq / "mask.h5", tmp_path / "p.csv", "--ismrmrd-group", "nope", check=False)
    assert r.returncode == 1 and "has no group 'nope'" in r.stderr
    r = track(acq / "stack.h5", acq / "mask.nii.gz", tmp_path / "p.csv", check=False)
    assert r.returncode == 1 and "ISMRMRD file of the same images" in r.stderr
    moved = edit(acq / "mask.h5", tmp_path / "m.h5", lambda h: h["position"].__setitem__(slice(0, 1), h["position"][0] + 3))
    r = track(acq / "stack.h5", moved, tmp_path / "p.csv", check=False)
    assert r.returncode == 1 and "does not have the geometry of input image 0" in r.stderr
    # a NaN in the mask's position is no match (it used to be skipped by the comparison)
    nan = edit(acq / "mask.h5", tmp_path / "nan.h5", lambda h: h["position"].__setitem__((slice(0, 1), 0), np.nan))
    r = track(acq / "stack.h5", nan, tmp_path / "p.csv", check=False)
    assert r.returncode == 1 and "does not have the geometry of input image 0" in r.stderr, r.stderr
    r = track(acq / "stack.h5", acq / "mask.h5", tmp_path / "p.csv", "--order", "stored", check=False)
    assert r.returncode == 2 and "--order does not apply to ISMRMRD" in r.stderr


@pytest.mark.skipif(not shutil.which("ismrmrd_generate_cartesian_shepp_logan"),
                    reason="ismrmrd-tools not installed (scripts/install-deps.sh installs it)")
def test_a_file_from_debians_ismrmrd_tools_is_read(tmp_path):
    f = tmp_path / "sl.h5"
    subprocess.run(["ismrmrd_generate_cartesian_shepp_logan", "-m", "64", "-c", "2", "-o", str(f)], check=True,
                   capture_output=True, cwd=tmp_path)
    subprocess.run(["ismrmrd_recon_cartesian_2d", str(f)], check=True, capture_output=True, cwd=tmp_path)
    r = subprocess.run([str(READER), str(f), "--pixels", str(tmp_path / "px.f32")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["variable"] == "cpp" and info["images"][0]["size"] == [64, 64]
    with h5py.File(str(f), "r") as h:
        want = np.asarray(h["dataset/cpp/data"][0, 0, 0], np.float32)  # [y][x]
    got = np.fromfile(tmp_path / "px.f32", np.float32).reshape(64, 64)
    np.testing.assert_array_equal(got, want)
    assert want.max() > 0
    # the recon writes no geometry: tracking names the field instead of guessing
    assert not info["images"][0]["geometry_ok"]
    r = track(f, f, tmp_path / "p.csv", check=False)
    assert r.returncode == 1 and "read_dir is (0, 0, 0)" in r.stderr, r.stderr
    assert "ismrmrd_recon_cartesian_2d writes none" in r.stderr


def test_a_file_open_for_writing_elsewhere_is_named_as_locked(acq, tmp_path):
    """A writer's HDF5 file lock: the message says so (it used to say "cannot open as an HDF5
    file"); once the writer closes the file it reads."""
    f = tmp_path / "busy.h5"
    shutil.copyfile(acq / "stack.h5", f)
    writer = subprocess.Popen([sys.executable, "-c", "import h5py, sys, time\n"
                               "f = h5py.File(sys.argv[1], 'r+')\nprint('open', flush=True)\ntime.sleep(60)", str(f)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "open"
        r = _read(f)
        assert r.returncode != 0 and "another program has it open for writing" in r.stderr, r.stderr
    finally:
        writer.kill()
        writer.wait()
    assert _read(f).returncode == 0


def test_a_mask_file_made_from_the_image_file_tracks_alike(acq, tmp_path):
    """cli/README.md's recipe: the image file copied, its pixels replaced by the masks, gives the
    poses the simulator's own mask file gives."""
    with h5py.File(str(acq / "mask.h5"), "r") as f:
        masks = f["dataset/image_0/data"][:, 0, 0] > 0.5  # (images, ny, nx) in file order
    made = tmp_path / "mask.h5"
    shutil.copyfile(acq / "stack.h5", made)
    with h5py.File(str(made), "r+") as f:
        data = f["dataset/image_0/data"]
        data[...] = masks.reshape(data.shape).astype(data.dtype)
    track(acq / "stack.h5", acq / "mask.h5", tmp_path / "a.csv")
    track(acq / "stack.h5", made, tmp_path / "b.csv")
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()


def test_a_missing_mask_is_reported_after_the_input_is_checked(acq, tmp_path):
    base = [str(DPMT), "track", "--model", str(MODEL), "--output", str(tmp_path / "p.csv"), "--quiet"]
    r = subprocess.run(base + ["--input", str(acq / "stack.h5")], capture_output=True, text=True)
    assert r.returncode == 2 and "--mask MASK.h5 (an ISMRMRD file of the same images" in r.stderr, r.stderr
    r = subprocess.run(base + ["--input", str(acq / "stack.nii.gz")], capture_output=True, text=True)
    assert r.returncode == 2 and "--mask MASK.nii.gz (a NIfTI on the stack's grid" in r.stderr, r.stderr
    empty = tmp_path / "empty.h5"
    with h5py.File(str(empty), "w") as f:
        f.create_group("dataset")
    r = subprocess.run(base + ["--input", str(empty)], capture_output=True, text=True)
    assert r.returncode == 1 and "holds no image data" in r.stderr and "--mask" not in r.stderr, r.stderr


def _read(path):
    return subprocess.run([str(READER), str(path)], capture_output=True, text=True, timeout=60)


def _rewrite(src, dst, edit_fn):
    """A copy of src whose dataset/image_0 datasets edit_fn(group, header, data) rewrites."""
    with h5py.File(str(src), "r") as f:
        heads = f["dataset/image_0/header"][...]
        data = f["dataset/image_0/data"][...]
        xml = f["dataset/xml"][...]
    with h5py.File(str(dst), "w") as f:
        g = f.create_group("dataset")
        g.create_dataset("xml", data=xml, dtype=h5py.string_dtype("ascii"))
        edit_fn(g.create_group("image_0"), heads, data)
    return dst


def _plain(v, heads, data, attrs=True):
    v.create_dataset("header", data=heads)
    v.create_dataset("data", data=data)
    if attrs:
        v.create_dataset("attributes", data=np.array([b""] * len(heads), dtype=object),
                         dtype=h5py.string_dtype("ascii"))


def _smaller_header(v, heads, data):
    heads["matrix_size"][:, 0] = 16
    _plain(v, heads, data)


def _larger_header(v, heads, data):
    heads["matrix_size"][:, 0] = heads["matrix_size"][0, 0] + 20
    _plain(v, heads, data)


def _header_rank_2(v, heads, data):
    v.create_dataset("header", data=heads.reshape(len(heads), 1))
    v.create_dataset("data", data=data)


def _data_as_group(v, heads, data):
    v.create_dataset("header", data=heads)
    v.create_group("data").create_dataset("x", data=np.zeros(3))


def _scalar_header(v, heads, data):
    v.create_dataset("header", data=heads[0])
    v.create_dataset("data", data=data)


def _never_written(v, heads, data):
    heads = heads[:8].copy()
    heads["matrix_size"][:, :2] = 8192
    v.create_dataset("header", data=heads)
    v.create_dataset("data", shape=(8, 1, 1, 8192, 8192), dtype=np.float32, chunks=(1, 1, 1, 256, 256))


def _tiny_images(v, heads, data):
    heads = np.resize(heads, 4096)
    heads["matrix_size"][:, :2] = 1
    v.create_dataset("header", data=heads)
    v.create_dataset("data", data=np.ones((4096, 1, 1, 1, 1), np.float32))


def _real_header_complex_data(v, heads, data):
    v.create_dataset("header", data=heads)
    v.create_dataset("data", data=data.astype(np.complex64))


@pytest.mark.parametrize("what,fn,message", [
    ("header matrix smaller than the data", _smaller_header, "matrix_size is 16 x"),
    ("header matrix larger than the data", _larger_header, "but the data holds"),
    ("header of rank 2", _header_rank_2, "header has rank 2"),
    ("data as a group", _data_as_group, "data is not a dataset"),
    ("scalar header", _scalar_header, "header has rank 0"),
    ("chunked data never written", _never_written, "was not written in full"),
    ("1 x 1 images", _tiny_images, "pixels per image; each side must be in 4..8192"),
    ("complex data under a float header", _real_header_complex_data, "data_type is float, but the data holds complex"),
])
def test_crafted_ismrmrd_files_are_refused_before_anything_is_read(acq, tmp_path, what, fn, message):
    """Each shape that crashed libismrmrd's reader (heap overflow, stack smashing), read
    uninitialised memory, tracked unread buffer as pixels, or ran out of memory is refused with
    the image and the field named: the reader checks every dataset against the others first."""
    bad = _rewrite(acq / "stack.h5", tmp_path / "bad.h5", fn)
    r = _read(bad)
    assert r.returncode == 1, (what, r.returncode, r.stderr)
    assert message in r.stderr, (what, r.stderr)


@pytest.mark.parametrize("length", [1000, 2**32 - 1])
def test_attribute_lengths_are_never_trusted(acq, tmp_path, length):
    """attribute_string_len made libismrmrd over-read (1000) or crash (2^32 - 1); the attributes
    carry nothing dpmt needs, so they are not read and the images come out as written."""
    def fn(v, heads, data):
        heads["attribute_string_len"][:] = length
        _plain(v, heads, data)
    f = _rewrite(acq / "stack.h5", tmp_path / "attrs.h5", fn)
    r = subprocess.run([str(READER), str(f), "--pixels", str(tmp_path / "a.f32")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r0 = subprocess.run([str(READER), str(acq / "stack.h5"), "--pixels", str(tmp_path / "b.f32")],
                        capture_output=True, text=True)
    assert r0.returncode == 0
    assert (tmp_path / "a.f32").read_bytes() == (tmp_path / "b.f32").read_bytes()


def test_inputs_are_opened_read_only_and_never_change(acq, tmp_path):
    """Tracking an ISMRMRD input leaves it and its mask as they were (contents and mtime), and a
    writer holding the file open does not stop another reader from reading it."""
    inp, mask = tmp_path / "in.h5", tmp_path / "mask.h5"
    shutil.copyfile(acq / "stack.h5", inp)
    shutil.copyfile(acq / "mask.h5", mask)
    before = [(p.stat().st_mtime_ns, p.read_bytes()) for p in (inp, mask)]
    track(inp, mask, tmp_path / "p.csv")
    assert [(p.stat().st_mtime_ns, p.read_bytes()) for p in (inp, mask)] == before
    assert _read(inp).returncode == 0
