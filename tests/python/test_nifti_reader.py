# SPDX-License-Identifier: Apache-2.0
"""dpmt's NIfTI reader (cli/nifti_stack.cpp), through the test tool build/tests/dpmt_read_stack.

Crafted files for each rule (a corrupt header, a truncated or damaged gzip stream, a header that
claims more voxels than the file holds) must give a clear one-line error; valid files in every
supported layout (NIfTI-1, NIfTI-2, single file or .hdr/.img pair, gzipped, either byte order)
and the nibabel test-data files must give exactly the voxels nibabel reads, or a clear error.
"""
import gzip
import json
import os
import resource
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
TOOL = REPO / "build" / "tests" / "dpmt_read_stack"
NIBABEL_DATA = Path(nib.__file__).parent / "tests" / "data"

pytestmark = pytest.mark.skipif(
    not TOOL.exists(), reason=f"{TOOL} not built (cmake --build build; needs libnifti2-dev)")

# NIfTI-1 header byte offsets (nifti1.h)
DIM, DATATYPE, BITPIX, PIXDIM, VOX_OFFSET, SCL_SLOPE, SCL_INTER, XYZT_UNITS = 40, 70, 72, 76, 108, 112, 116, 123


def read(path, voxels=True, memory_limit=None):
    """(returncode, info dict or None, voxels or None, stderr)."""
    out = Path(str(path) + ".f32")
    args = [str(TOOL), str(path)] + ([str(out)] if voxels else [])

    def limit():
        if memory_limit:
            resource.setrlimit(resource.RLIMIT_AS, (memory_limit, memory_limit))

    p = subprocess.run(args, capture_output=True, text=True, timeout=120, preexec_fn=limit)
    info = json.loads(p.stdout) if p.returncode == 0 else None
    vox = np.fromfile(out, np.float32) if (p.returncode == 0 and voxels) else None
    if out.exists():
        out.unlink()
    return p.returncode, info, vox, p.stderr


def expect_error(path, *needles, **kw):
    rc, _, _, err = read(path, **kw)
    assert rc == 1, f"{path}: expected a clear error (exit 1), got exit {rc}: {err}"
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], f"{lines[0]!r} should mention {n!r}"
    return lines[0]


def expect_same_as_nibabel(path, dtype=np.float32):
    rc, info, vox, err = read(path)
    assert rc == 0, err
    img = nib.load(str(path))
    want = np.asarray(img.dataobj, dtype=np.float64)
    want = want.reshape(want.shape[:3]).astype(np.float32)
    assert info["size"] == list(want.shape)
    np.testing.assert_array_equal(vox, want.ravel(order="F"))
    np.testing.assert_allclose(info["spacing_mm"][:2], img.header.get_zooms()[:2], rtol=1e-6)
    return info


def stack(shape=(6, 5, 4), dtype=np.int16, seed=0):
    rng = np.random.default_rng(seed)
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return rng.integers(max(info.min, -30000), min(info.max, 30000), size=shape, endpoint=True).astype(dtype)
    return (rng.standard_normal(shape) * 100).astype(dtype)


def write_n1(path, data, zooms=(1.5, 2.0, 4.0), cls=nib.Nifti1Image, scale=None):
    img = cls(data, np.diag(list(zooms) + [1.0]))
    img.header.set_zooms(zooms)
    img.header.set_xyzt_units("mm")
    if scale is not None:
        img.header.set_slope_inter(*scale)
    img.to_filename(str(path))
    return path


def patch(src, dst, offset, fmt, value):
    b = bytearray(Path(src).read_bytes())
    struct.pack_into(fmt, b, offset, value)
    Path(dst).write_bytes(bytes(b))
    return dst


@pytest.fixture()
def plain(tmp_path):
    return write_n1(tmp_path / "s.nii", stack())


# ------------------------------------------------------------------ valid layouts
@pytest.mark.parametrize("name,cls,dtype,fmt", [
    ("n1.nii", nib.Nifti1Image, np.int16, "NIfTI-1"),
    ("n1.nii.gz", nib.Nifti1Image, np.float32, "NIfTI-1"),
    ("n2.nii", nib.Nifti2Image, np.uint8, "NIfTI-2"),
    ("n2.nii.gz", nib.Nifti2Image, np.float64, "NIfTI-2"),
    ("pair1.hdr", nib.Nifti1Pair, np.int32, "NIfTI-1"),
    ("pair2.hdr", nib.Nifti2Pair, np.uint16, "NIfTI-2"),
    ("ana.hdr", nib.AnalyzeImage, np.int16, "ANALYZE 7.5"),
])
def test_valid_layouts_read_exactly_as_nibabel(tmp_path, name, cls, dtype, fmt):
    data = stack(dtype=dtype, seed=3)
    if cls is nib.AnalyzeImage:
        img = cls(data, np.diag([1.5, 2.0, 4.0, 1.0]))
        img.header.set_zooms((1.5, 2.0, 4.0))
        img.to_filename(str(tmp_path / name))
    else:
        write_n1(tmp_path / name, data, cls=cls)
    info = expect_same_as_nibabel(tmp_path / name)
    assert info["format"] == fmt


def test_big_endian_files_are_swapped(tmp_path):
    data = stack(dtype=np.int16, seed=5)
    for cls, name in ((nib.Nifti1Image, "be1.nii"), (nib.Nifti2Image, "be2.nii")):
        img = cls(data, np.eye(4), header=cls.header_class(endianness=">"))
        img.to_filename(str(tmp_path / name))
        assert Path(tmp_path / name).read_bytes()[:4] in (b"\x00\x00\x01\\", b"\x00\x00\x02\x1c")  # big-endian
        expect_same_as_nibabel(tmp_path / name)


def test_scaling_is_applied_and_overflow_is_an_error(tmp_path):
    data = stack(dtype=np.int16, seed=2)
    expect_same_as_nibabel(write_n1(tmp_path / "scaled.nii", data, scale=(0.5, 10.0)))
    # int16 32000 * 1e37 is beyond float: an error naming the scale, not "pixel is not finite"
    big = np.full((4, 4, 2), 32000, np.int16)
    p = write_n1(tmp_path / "ovf.nii", big)
    patch(p, p, SCL_SLOPE, "<f", 1e37)
    expect_error(p, "scl_slope", "beyond the range of float")
    patch(p, p, SCL_SLOPE, "<f", float("inf"))
    expect_error(p, "scl_slope is inf")


def test_multi_member_gzip_is_read_whole(tmp_path):
    raw = write_n1(tmp_path / "m.nii", stack(seed=8)).read_bytes()
    half = len(raw) // 2
    (tmp_path / "m.nii.gz").write_bytes(gzip.compress(raw[:half]) + gzip.compress(raw[half:]))
    rc, info, vox, err = read(tmp_path / "m.nii.gz")
    assert rc == 0, err
    np.testing.assert_array_equal(vox, np.asarray(nib.load(str(tmp_path / "m.nii")).dataobj, np.float32).ravel("F"))


# ------------------------------------------------------------------ corrupt headers
@pytest.mark.parametrize("what,offset,fmt,value,needle", [
    ("dim0 zero", DIM, "<h", 0, "dim[0] = 0"),
    ("dim0 eight", DIM, "<h", 8, "dim[0] = 8"),
    ("dim1 zero", DIM + 2, "<h", 0, "dim[1] = 0"),
    ("dim3 negative", DIM + 6, "<h", -3, "dim[3] = -3"),
    ("pixdim zero", PIXDIM + 4, "<f", 0.0, "pixdim[1] = 0"),
    ("pixdim nan", PIXDIM + 8, "<f", float("nan"), "pixdim[2] = nan"),
    ("pixdim negative", PIXDIM + 4, "<f", -2.0, "pixdim[1] = -2"),
    ("pixdim huge", PIXDIM + 4, "<f", 1e30, "pixdim[1]"),
    ("slice pixdim inf", PIXDIM + 12, "<f", float("inf"), "pixdim[3]"),
    ("bitpix", BITPIX, "<h", 8, "bitpix 8 does not match"),
    ("complex datatype", DATATYPE, "<h", 32, "cannot be read as real-valued"),
    ("vox_offset inside header", VOX_OFFSET, "<f", 0.0, "inside the header"),
    ("vox_offset 348", VOX_OFFSET, "<f", 348.0, "inside the header"),
    ("vox_offset fraction", VOX_OFFSET, "<f", 352.5, "not a byte offset"),
    ("vox_offset beyond file", VOX_OFFSET, "<f", 1e6, "truncated"),
    ("units", XYZT_UNITS, "<B", 5, "xyzt_units"),
    ("sizeof_hdr", 0, "<i", 349, "not a NIfTI"),
])
def test_corrupt_header_fields_are_refused(tmp_path, plain, what, offset, fmt, value, needle):
    bad = patch(plain, tmp_path / "bad.nii", offset, fmt, value)
    expect_error(bad, needle, "bad.nii")
    # libnifti alone would "repair" most of these and read on; the gzipped file is refused too
    (tmp_path / "bad.nii.gz").write_bytes(gzip.compress(bad.read_bytes()))
    expect_error(tmp_path / "bad.nii.gz", needle)


def test_a_small_file_claiming_a_huge_image_is_refused_before_allocation(tmp_path, plain):
    head = bytearray(Path(plain).read_bytes()[:352])
    struct.pack_into("<8h", head, DIM, 3, 8192, 8192, 40, 1, 1, 1, 1)
    struct.pack_into("<hh", head, DATATYPE, 16, 32)  # float32: 10 GiB
    struct.pack_into("<8h", head, DIM, 3, 8192, 8192, 15, 1, 1, 1, 1)  # 3.75 GiB, under the cap
    f = tmp_path / "huge.nii"
    f.write_bytes(bytes(head) + b"\0" * 64)  # 416 bytes
    limit = 512 << 20  # the reader must fail long before touching gigabytes
    expect_error(f, "truncated", "the file has 416 bytes", memory_limit=limit)
    (tmp_path / "huge.nii.gz").write_bytes(gzip.compress(f.read_bytes()))
    expect_error(tmp_path / "huge.nii.gz", "truncated", memory_limit=limit)
    struct.pack_into("<8h", head, DIM, 3, 8192, 8192, 40, 1, 1, 1, 1)
    f.write_bytes(bytes(head))
    expect_error(f, "GiB", memory_limit=limit)


# ------------------------------------------------------------------ damaged data
def test_truncated_plain_file(tmp_path, plain):
    raw = plain.read_bytes()
    (tmp_path / "cut.nii").write_bytes(raw[:-7])
    expect_error(tmp_path / "cut.nii", "truncated")


def test_damaged_gzip_streams_are_errors(tmp_path, plain):
    gz = gzip.compress(plain.read_bytes())
    cases = {
        "truncated": gz[:-12],
        "crc": gz[:-8] + bytes([gz[-8] ^ 0xFF]) + gz[-7:],
        "length": gz[:-4] + struct.pack("<I", (len(plain.read_bytes()) + 1) & 0xFFFFFFFF),
        "trailing": gz + b"garbage",
    }
    # a flipped bit in the deflate data: a bad block, or data that fails the CRC
    mid = bytearray(gz)
    mid[len(mid) // 2] ^= 0x10
    cases["bitflip"] = bytes(mid)
    for name, blob in cases.items():
        f = tmp_path / f"{name}.nii.gz"
        f.write_bytes(blob)
        msg = expect_error(f)
        assert "gzip" in msg or "truncated" in msg, (name, msg)
    assert "incorrect data check" in expect_error(tmp_path / "crc.nii.gz")
    assert "incorrect length check" in expect_error(tmp_path / "length.nii.gz")


def test_missing_image_file_of_a_pair(tmp_path):
    write_n1(tmp_path / "p.hdr", stack(), cls=nib.Nifti1Pair)
    (tmp_path / "p.img").unlink()
    expect_error(tmp_path / "p.hdr", "p.img is missing")


def test_not_a_file(tmp_path):
    expect_error(tmp_path, "directory")
    expect_error(tmp_path / "absent.nii", "does not exist")
    (tmp_path / "empty.nii").write_bytes(b"")
    expect_error(tmp_path / "empty.nii", "not a NIfTI")


# ------------------------------------------------------------------ corpus
CORPUS = sorted(p for p in NIBABEL_DATA.iterdir()
                if p.is_file() and not p.name.endswith((".py", ".pyc"))) if NIBABEL_DATA.exists() else []


@pytest.mark.skipif(not CORPUS, reason=f"nibabel test data not found at {NIBABEL_DATA} (python3-nibabel)")
def test_nibabel_test_data_is_read_correctly_or_refused_clearly():
    read_ok = 0
    for p in CORPUS:
        rc, info, vox, err = read(p)
        assert rc in (0, 1), f"{p.name}: exit {rc} ({err})"
        if rc == 1:
            lines = [l for l in err.splitlines() if l.strip()]
            assert len(lines) == 1 and lines[0].startswith("error: "), (p.name, err)
            continue
        img = nib.load(str(p))  # what dpmt accepts, nibabel must read the same way
        want = np.asarray(img.dataobj, np.float64)
        want = want.reshape(want.shape[:3]).astype(np.float32)
        np.testing.assert_array_equal(vox, want.ravel("F"), err_msg=p.name)
        read_ok += 1
    assert read_ok >= 4, "expected the 3D NIfTI files of nibabel's test data to be read"
