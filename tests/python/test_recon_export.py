# SPDX-License-Identifier: Apache-2.0
"""Reconstruction hand-off (`dpmt track --export-tfm DIR`, `--export-dof DIR`; cli/recon_export.cpp):
per-slice rigid transforms from the acquired slice to the anatomy at the reference pose,
T(x) = c + D^T (x - c) with D = W_slice W_ref^T about the reference's brain centre c.

- .tfm: ITK Euler3DTransform (R = Rz Rx Ry, itkEuler3DTransform.hxx ComputeMatrix), LPS, one
  file per tracked slice named <stack>_slice<k>.tfm (NiftyMIC's SliceTransformationDirectoryReader);
  read back here with an independent parser and, where Debian's ITK is installed, with ITK's
  own TransformFileReader (build/tests/dpmt_itk_tfm_map).
- .dof: MIRTK rigid (binary, big-endian: magic 815007, type 2, 6 DOFs; rotation (Rz Ry Rx)^T,
  angles in degrees, MIRTK Matrix.cc RigidParametersToMatrix), NIfTI world, one per stack slice
  named transformation<k>.dof (SVRTK Reconstruction::ReadTransformations).
"""
import csv
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "reference"))
DPMT = REPO / "build" / "dpmt"
ITK_MAP = REPO / "build" / "tests" / "dpmt_itk_tfm_map"
MODEL = REPO / "models" / "dpmt-fetal64m" / "dpmt-fetal64m.dpmt"
P = np.diag([-1.0, -1.0, 1.0])

pytestmark = pytest.mark.skipif(not DPMT.exists(), reason=f"dpmt binary not built at {DPMT}")

from dpmt_ref import simulate as simw  # noqa: E402
from dpmt_ref import simulator as sim  # noqa: E402
from dpmt_ref.geometry import euler_to_matrix, rotvec_to_matrix  # noqa: E402


def rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def read_tfm(path):
    lines = Path(path).read_text().splitlines()
    assert lines[0] == "#Insight Transform File V1.0" and lines[2] == "Transform: Euler3DTransform_double_3_3"
    p = [float(v) for v in lines[3].split(":")[1].split()]
    fixed = [float(v) for v in lines[4].split(":")[1].split()]
    assert len(p) == 6 and len(fixed) == 4 and fixed[3] == 0.0  # ComputeZYX off
    R = rz(p[2]) @ rx(p[0]) @ ry(p[1])
    c, t = np.array(fixed[:3]), np.array(p[3:])
    return lambda x: (np.asarray(x) - c) @ R.T + c + t


def read_dof(path):
    b = Path(path).read_bytes()
    magic, kind, n = struct.unpack(">III", b[:12])
    assert (magic, kind, n) == (815007, 2, 6) and len(b) == 12 + 48
    tx, ty, tz, ax, ay, az = struct.unpack(">6d", b[12:])
    ax, ay, az = np.radians([ax, ay, az])
    R = (rz(az) @ ry(ay) @ rx(ax)).T
    return lambda x: np.asarray(x) @ R.T + np.array([tx, ty, tz])


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def run(phantom_volume, tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    seq = sim.simulate_sequence(phantom_volume, np.random.default_rng(11), size=64, n_est=10, n_pred=10,
                                centring="slice_mask", lost=(4,))
    simw.write_acquisition(seq, d / "acq", volume=phantom_volume, pixel_mm=2.0,
                           scene_rotation=euler_to_matrix(np.array([10.0, 0.0, 25.0])))
    r = subprocess.run([str(DPMT), "track", "--model", str(MODEL), "--input", str(d / "acq" / "stack.nii.gz"),
                        "--mask", str(d / "acq" / "mask.nii.gz"), "--output", str(d / "p.csv"), "--quiet",
                        "--summary", str(d / "s.json"), "--export-tfm", str(d / "tfm"),
                        "--export-dof", str(d / "dof")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return d, rows(d / "p.csv"), json.loads((d / "s.json").read_text())


def expected(rows_, summary, k, lost_from_prediction=False):
    """T for stack slice k from the CSV's own world columns (RAS): c + D^T (x - c)."""
    ref = summary["prescription_reference"]
    Wr = rotvec_to_matrix(np.array(ref["rotation_world"]))
    c = np.array(ref["brain_centre_mm"])
    r = [r for r in rows_ if r["slice"] == str(k) and r["horizon"] == "0"][0]
    if lost_from_prediction:
        t = int(r["t"])
        r = [q for q in rows_ if q["t"] == str(t - 1) and q["horizon"] == "1"][0]
    W = rotvec_to_matrix(np.array([float(r[x]) for x in ("wrx", "wry", "wrz")]))
    D = W @ Wr.T
    return lambda x: (np.asarray(x) - c) @ D + c  # (D^T (x - c))^T = (x - c)^T D


def test_tfm_files_map_slices_to_the_reference_pose(run):
    d, rs, s = run
    names = sorted(os.listdir(d / "tfm"))
    assert names == sorted(f"stack_slice{k}.tfm" for k in range(10) if k != 4)  # the lost slice is left out
    assert s["export_tfm"]["files"] == 9
    pts = np.random.default_rng(0).normal(size=(5, 3)) * 40
    for k in (0, 3, 9):
        T = read_tfm(d / "tfm" / f"stack_slice{k}.tfm")
        want = expected(rs, s, k)
        np.testing.assert_allclose(T(pts @ P.T), want(pts) @ P.T, atol=1e-6)  # the file is in LPS


def test_dof_files_one_per_stack_slice_in_nifti_world(run):
    d, rs, s = run
    assert sorted(os.listdir(d / "dof")) == sorted(f"transformation{k}.dof" for k in range(10))
    pts = np.random.default_rng(1).normal(size=(5, 3)) * 40
    for k in (0, 3, 9):
        np.testing.assert_allclose(read_dof(d / "dof" / f"transformation{k}.dof")(pts), expected(rs, s, k)(pts),
                                   atol=1e-6)
    # the lost slice: the prediction made one acquisition before it
    np.testing.assert_allclose(read_dof(d / "dof" / "transformation4.dof")(pts),
                               expected(rs, s, 4, lost_from_prediction=True)(pts), atol=1e-6)
    # the reference slice maps to itself
    np.testing.assert_allclose(read_dof(d / "dof" / "transformation0.dof")(pts), pts, atol=1e-9)


@pytest.mark.skipif(not ITK_MAP.exists(), reason="Debian's ITK (libinsighttoolkit5-dev) is not installed: the .tfm "
                    "files are checked with the independent parser only")
def test_itk_reads_the_tfm_files_and_maps_points_as_dpmt_says(run):
    d, rs, s = run
    pts = np.random.default_rng(2).normal(size=(6, 3)) * 40
    for k in (1, 5, 8):
        r = subprocess.run([str(ITK_MAP), str(d / "tfm" / f"stack_slice{k}.tfm")], capture_output=True, text=True,
                           input="".join(f"{x} {y} {z}\n" for x, y, z in pts @ P.T))
        assert r.returncode == 0, r.stderr
        lines = r.stdout.splitlines()
        assert lines[0] == "Euler3DTransform"
        got = np.array([[float(v) for v in line.split()] for line in lines[1:]])
        np.testing.assert_allclose(got, expected(rs, s, k)(pts) @ P.T, atol=1e-6)


def test_export_directories_are_not_overwritten(run, tmp_path):
    d, _, _ = run
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    r = subprocess.run([str(DPMT), "track", "--model", str(MODEL), "--input", str(d / "acq" / "stack.nii.gz"),
                        "--mask", str(d / "acq" / "mask.nii.gz"), "--output", str(tmp_path / "p.csv"),
                        "--quiet", "--export-dof", str(busy)], capture_output=True, text=True)
    assert r.returncode == 1 and "is not empty" in r.stderr
    assert (busy / "keep.txt").read_text() == "mine" and not (tmp_path / "p.csv").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    r = subprocess.run([str(DPMT), "track", "--model", str(MODEL), "--input", str(d / "acq" / "stack.nii.gz"),
                        "--mask", str(d / "acq" / "mask.nii.gz"), "--output", str(tmp_path / "p.csv"),
                        "--quiet", "--export-dof", str(empty)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert len(os.listdir(empty)) == 10
    assert not [p for p in os.listdir(tmp_path) if ".tmp." in p]  # no temporary directory left behind


def test_euler_decompositions_round_trip_including_gimbal_lock():
    """The angle conventions themselves, through the files: random rotations and the
    +-90 degree cases of each convention."""
    import tempfile
    rng = np.random.default_rng(3)
    mats = [rotvec_to_matrix(rng.normal(size=3)) for _ in range(20)]
    mats += [rz(0.3) @ rx(np.pi / 2) @ ry(0.2), rz(0.1) @ rx(-np.pi / 2) @ ry(-0.4),
             (rz(0.2) @ ry(np.pi / 2) @ rx(0.5)).T, (rz(-0.6) @ ry(-np.pi / 2) @ rx(0.1)).T]
    tool = REPO / "build" / "tests" / "dpmt_export_roundtrip"
    if not tool.exists():
        pytest.skip(f"{tool} not built")
    with tempfile.TemporaryDirectory() as td:
        for i, R in enumerate(mats):
            c = rng.normal(size=3) * 10
            t = rng.normal(size=3) * 5
            r = subprocess.run([str(tool), td, str(i)] + [f"{v:.17g}" for v in list(R.ravel()) + list(c) + list(t)],
                               capture_output=True, text=True)
            assert r.returncode == 0, r.stderr
            pts = rng.normal(size=(4, 3)) * 30
            np.testing.assert_allclose(read_tfm(Path(td) / f"{i}.tfm")(pts), (pts - c) @ R.T + c + t, atol=1e-9)
            np.testing.assert_allclose(read_dof(Path(td) / f"{i}.dof")(pts), pts @ R.T + t, atol=1e-9)


# ---------------------------------------------------------------- exports join the commit
def track_export(d, out, *args, preexec=None):
    return subprocess.run([str(DPMT), "track", "--model", str(MODEL), "--input", str(d / "acq" / "stack.nii.gz"),
                           "--mask", str(d / "acq" / "mask.nii.gz"), "--output", str(out), "--quiet", *args],
                          capture_output=True, text=True, preexec_fn=preexec)


def temps(d):
    return [p for p in os.listdir(d) if ".tmp." in p or ".bak." in p]


def test_one_directory_for_both_exports_is_refused_before_any_work(run, tmp_path):
    d, _, _ = run
    r = track_export(d, tmp_path / "p.csv", "--export-tfm", str(tmp_path / "x"), "--export-dof", str(tmp_path / "x/"))
    assert r.returncode == 2 and "--export-dof and --export-tfm name the same path" in r.stderr, r.stderr
    assert not (tmp_path / "x").exists() and not (tmp_path / "p.csv").exists() and not temps(tmp_path)


def test_a_file_size_limit_on_the_csv_leaves_no_export_behind(run, tmp_path):
    """SIGXFSZ at its default action (the process is killed) while the CSV is written: the exports,
    written before, must not have been moved into place, and no temporary is left."""
    d, _, _ = run
    out = tmp_path / "p.csv"
    out.write_text("previous\n")
    biggest_export = max(os.path.getsize(p) for p in (d / "tfm").iterdir())
    limit = max(4096, 2 * biggest_export)
    assert os.path.getsize(d / "p.csv") > 2 * limit, "the test needs a CSV larger than the limit"

    def small_files():
        import resource
        import signal
        signal.signal(signal.SIGXFSZ, signal.SIG_DFL)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = track_export(d, out, "--export-tfm", str(tmp_path / "tfm"), "--export-dof", str(tmp_path / "dof"),
                     preexec=small_files)
    assert r.returncode == -25, (r.returncode, r.stderr)  # SIGXFSZ
    assert out.read_text() == "previous\n"
    assert not (tmp_path / "tfm").exists() and not (tmp_path / "dof").exists(), os.listdir(tmp_path)
    assert not temps(tmp_path), temps(tmp_path)


def test_an_existing_export_directory_keeps_its_mode_group_and_inode(run, tmp_path):
    d, _, _ = run
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o2775)  # set-group-ID, group-writable: shared with a reconstruction tool's user
    before = os.stat(shared)
    r = track_export(d, tmp_path / "p.csv", "--export-dof", str(shared))
    assert r.returncode == 0, r.stderr
    after = os.stat(shared)
    assert oct(after.st_mode & 0o7777) == oct(0o2775) and after.st_ino == before.st_ino
    assert after.st_gid == before.st_gid
    files = list(shared.iterdir())
    assert len(files) == 10 and all(os.stat(f).st_gid == before.st_gid for f in files)
    assert not temps(tmp_path)


def test_a_new_export_directory_gets_the_mode_mkdir_gives(run, tmp_path):
    d, _, _ = run
    old = os.umask(0o022)
    try:
        r = track_export(d, tmp_path / "p.csv", "--export-tfm", str(tmp_path / "new"))
    finally:
        os.umask(old)
    assert r.returncode == 0, r.stderr
    assert oct(os.stat(tmp_path / "new").st_mode & 0o777) == oct(0o755)


def test_a_symlinked_export_directory_is_named_as_a_link(run, tmp_path):
    d, _, _ = run
    (tmp_path / "real").mkdir()
    os.symlink(tmp_path / "real", tmp_path / "link")
    r = track_export(d, tmp_path / "p.csv", "--export-tfm", str(tmp_path / "link"))
    assert r.returncode == 1 and "is a symbolic link" in r.stderr, r.stderr
    assert not os.listdir(tmp_path / "real") and not (tmp_path / "p.csv").exists()
