# SPDX-License-Identifier: Apache-2.0
"""The dpmt Python package (dpmt/): importable from the repository root and installable with pip
into a virtual environment without a package index; numpy in, numpy out; typed errors; shape
and dtype checks; the ctypes structs checked against the library's layout; the README's
example runs."""
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
LIB = Path(os.environ.get("DPMT_LIB") or REPO / "build" / "libdpmt.so")
TEST_MODELS = REPO / "build" / "test_models"

pytestmark = pytest.mark.skipif(not LIB.exists(), reason=f"engine library not built at {LIB} (scripts/build.sh)")

sys.path.insert(0, str(REPO))
import dpmt  # noqa: E402


@pytest.fixture(scope="module")
def model_path(small_random_model):
    return small_random_model


def test_import_from_the_repository_root():
    r = subprocess.run([sys.executable, "-c", "import dpmt; print(dpmt.__version__, dpmt.library_path)"],
                       cwd=REPO, capture_output=True, text=True, env={k: v for k, v in os.environ.items()
                                                                       if k != "PYTHONPATH"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("0.") and "libdpmt.so" in r.stdout


def test_pip_install_into_a_venv_without_an_index(tmp_path, model_path):
    venv = tmp_path / "venv"
    subprocess.run(["/usr/bin/python3", "-m", "venv", "--system-site-packages", str(venv)], check=True)
    r = subprocess.run([str(venv / "bin" / "pip"), "install", "--no-build-isolation", "--no-index", "-q", str(REPO)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    code = (f"import dpmt, numpy as np; m = dpmt.Model({str(model_path)!r}); s = m.session(horizon=2); "
            f"r = s.push(np.ones((64, 64)), spacing_mm=2.0); print(dpmt.library_path, r.predictions.shape)")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "DPMT_LIB")}
    r = subprocess.run([str(venv / "bin" / "python"), "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert str(venv) in r.stdout and "(2, 4)" in r.stdout  # the package's own copy of the library
    r = subprocess.run([str(venv / "bin" / "dpmt-py"), "info", str(model_path)], capture_output=True, text=True,
                       env=env, cwd=tmp_path)
    assert r.returncode == 0 and "training_window" in r.stdout, r.stderr  # the console script


def test_the_wheel_is_platform_tagged_and_carries_the_library(tmp_path):
    """A wheel that holds libdpmt.so says which platform it is for (py3-none-<platform>), and
    carries the library, py.typed and python -m dpmt."""
    import zipfile
    r = subprocess.run(["/usr/bin/python3", "-m", "pip", "wheel", "--no-build-isolation", "--no-index", "--no-deps",
                        "-q", "-w", str(tmp_path), str(REPO)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    wheels = list(tmp_path.glob("dpmt-*.whl"))
    assert len(wheels) == 1 and wheels[0].name.endswith("-py3-none-linux_" + os.uname().machine + ".whl"), wheels
    names = zipfile.ZipFile(wheels[0]).namelist()
    for f in ("libdpmt.so", "py.typed", "__main__.py", "stack.py", "errors.py"):
        assert any(n.endswith("dpmt/" + f) for n in names), f


def test_push_returns_numpy_results(model_path):
    m = dpmt.Model(model_path)
    assert m.input_size == 64 and m.centring == "brain_centre" and m.training_window == 10
    with m.session(horizon=3) as s:
        rng = np.random.default_rng(0)
        for t in range(4):
            r = s.push(rng.random((64, 64)) * 100, spacing_mm=(2.0, 2.0))
            assert r.estimate.shape == (4,) and r.estimates.shape == (t + 1, 4) and r.predictions.shape == (3, 4)
            assert r.slice_index == t and np.array_equal(r.estimate, r.estimates[-1])
            s.advance()
        lost = s.push_lost()
        assert lost.slice_index == 4
        s.reset()
        assert s.push(np.ones((32, 48), np.int16), spacing_mm=4.0).slice_index == 0


def test_inputs_are_checked(model_path):
    m = dpmt.Model(model_path)
    s = m.session()
    with pytest.raises(TypeError, match="spacing_mm is required"):
        s.push(np.ones((64, 64)), None)
    with pytest.raises(TypeError):
        s.push(np.ones((64, 64)))  # spacing is not optional
    with pytest.raises(ValueError, match="2-D"):
        s.push(np.ones((64, 64, 3)), 2.0)
    with pytest.raises(TypeError, match="real numbers"):
        s.push(np.ones((64, 64), bool), 2.0)
    with pytest.raises(TypeError, match="real numbers"):
        s.push(np.ones((64, 64), complex), 2.0)
    with pytest.raises(ValueError, match="one number or two"):
        s.push(np.ones((64, 64)), (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="mask shape"):
        s.push(np.ones((64, 64)), 2.0, mask=np.ones((32, 32)))
    with pytest.raises(ValueError, match="canvases"):
        s.run_window(np.ones((3, 32, 32)), 2)
    with pytest.raises(TypeError, match="window must be an integer"):
        m.session(window=2.5)


def test_engine_errors_are_typed_and_carry_the_message(model_path, tmp_path):
    m = dpmt.Model(model_path)
    s = m.session()
    nan = np.ones((64, 64))
    nan[3, 4] = np.nan
    with pytest.raises(dpmt.BadInput, match="non-finite|not finite") as e:
        s.push(nan, 2.0)
    assert e.value.status == 6 and e.value.name == "DPMT_ERR_BAD_INPUT"
    with pytest.raises(dpmt.InvalidArgument, match=r"\[0.001, 1000\) mm"):
        s.push(np.ones((64, 64)), 1e6)
    with pytest.raises(dpmt.InvalidArgument, match="centring slice_mask|brain_centre"):
        s.push(np.ones((64, 64)), 2.0, mask=np.ones((64, 64)))
    junk = tmp_path / "junk.dpmt"
    junk.write_bytes(b"\0" * 100)
    with pytest.raises(dpmt.BadModel):
        dpmt.Model(junk)
    with pytest.raises(dpmt.FileError) as e:
        dpmt.Model(tmp_path / "missing.dpmt")
    assert isinstance(e.value, OSError) and dpmt.IOError_ is dpmt.FileError  # the old name still works
    with pytest.raises(dpmt.InvalidArgument, match="window"):
        m.session(window=100000)
    with pytest.raises(dpmt.StateError, match="session"):  # destroy the model with a live session
        m.close()
    s.close()
    with pytest.raises(dpmt.StateError):
        s.push(np.ones((64, 64)), 2.0)


def test_struct_layouts_are_checked_against_the_library(monkeypatch):
    import ctypes as C
    from dpmt import _capi
    _capi.check_layout(_capi.library())  # the real ones agree

    class Shifted(C.Structure):  # a binding out of step: mask one field early
        _fields_ = [(n, t) for n, t in _capi.Slice._fields_ if n != "spacing_b_mm"] + [("spacing_b_mm", C.c_float)]

    monkeypatch.setitem(_capi.STRUCTS, "dpmt_slice", Shifted)
    with pytest.raises(ImportError, match=r"dpmt_slice(\.| is )"):
        _capi.check_layout(_capi.library())


def test_the_readme_example_tracks_a_nifti_stack(tmp_path):
    """The README's example, run as written (with the shipped model) on a stack and mask made here."""
    import nibabel as nib
    text = (REPO / "README.md").read_text()
    block = re.search(r"<!-- python-example -->\s*```python\n(.*?)```", text, re.S)
    assert block, "README.md has no python example block"
    code = block.group(1)
    assert len(code.strip().splitlines()) <= 12
    rng = np.random.default_rng(1)
    data = (rng.random((64, 64, 6)) * 100).astype(np.float32)
    u = np.arange(64) - 31.5
    disc = (u[:, None] ** 2 + u[None, :] ** 2 < 20 ** 2).astype(np.uint8)
    nib.save(nib.Nifti1Image(data, np.diag([2.0, 2.0, 4.0, 1.0])), str(tmp_path / "stack.nii.gz"))
    nib.save(nib.Nifti1Image(np.repeat(disc[:, :, None], 6, 2), np.diag([2.0, 2.0, 4.0, 1.0])),
             str(tmp_path / "mask.nii.gz"))
    shipped = "models/dpmt-fetal64m/dpmt-fetal64m.dpmt"
    assert shipped in code
    code = code.replace(shipped, str(REPO / shipped))
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.strip().splitlines()) == 6


def test_bf16_stored_weights_run_everywhere_close_to_fp32(model_path):
    """precision="bf16w" (bf16-stored matrices, fp32 sums) runs on any CPU, differs from fp32
    only by the weights' bf16 rounding, and gives the same bits run to run."""
    m = dpmt.Model(model_path)
    rng = np.random.default_rng(3)
    slices = [rng.random((64, 64)) * 100 for _ in range(6)]

    def run(precision):
        with m.session(horizon=3, precision=precision) as s:
            for x in slices:
                r = s.push(x, spacing_mm=2.0)
            return np.concatenate([r.estimates.ravel(), r.predictions.ravel()])

    fp32, w16, again = run("fp32"), run("bf16w"), run("bf16w")
    assert np.array_equal(w16, again)
    assert not np.array_equal(w16, fp32) and np.max(np.abs(w16 - fp32)) < 0.05
    w8, again8 = run("int8w"), run("int8w")  # int8-stored decoder matrices: likewise
    assert np.array_equal(w8, again8)
    assert not np.array_equal(w8, w16) and np.max(np.abs(w8 - fp32)) < 0.05
    with pytest.raises(ValueError, match="precision must be one of"):
        m.session(precision="int8")


def test_python_validation_gaps_are_closed(model_path, tmp_path):
    """Values the C API would silently truncate or misread are refused in Python: a window past
    the int range, a path with a NUL byte, a NaN mask pixel; copying a handle object is refused
    (a copy's collection would destroy the original's engine object)."""
    import copy
    m = dpmt.Model(model_path)
    for bad in (2**32 + 3, 2**31, -2**31 - 1):
        with pytest.raises(ValueError, match="window"):
            m.session(window=bad)
    with pytest.raises(ValueError, match="NUL"):
        dpmt.Model(str(model_path) + "\0junk")
    s = m.session(horizon=2)
    for obj in (s, m):
        with pytest.raises(TypeError, match="cannot be copied"):
            copy.copy(obj)
        with pytest.raises(TypeError, match="cannot be copied"):
            copy.deepcopy(obj)
    s.push(np.ones((64, 64)), spacing_mm=2.0)  # the original still works
    mask = np.ones((64, 64))
    mask[3, 4] = np.nan
    with pytest.raises(ValueError, match="mask"):
        dpmt._as_slice(np.ones((64, 64)), 2.0, mask, None)
    s.close()


def test_the_code_is_apache_2_and_every_source_file_says_so():
    """LICENSE holds the Apache License 2.0, and every tracked source file (C/C++, Python, shell,
    CMake, FlatBuffers schema, scripts) names it in an SPDX line near its top; the shipped
    models' READMEs state the atlas's terms instead."""
    import shutil
    import subprocess
    text = (REPO / "LICENSE").read_text()
    assert "Apache License" in text and "Version 2.0, January 2004" in text
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: the list of tracked files is unknown")
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    source_ext = {".c", ".cc", ".cpp", ".h", ".hpp", ".fbs", ".py", ".sh", ".cmake"}
    missing = []
    for f in files:
        p = REPO / f
        if f.startswith("fuzz/corpus/") or not p.is_file():
            continue
        head = p.read_bytes()[:400]
        script = p.suffix == "" and head.startswith(b"#!")
        if p.suffix in source_ext or p.name == "CMakeLists.txt" or script:
            if b"SPDX-License-Identifier: Apache-2.0" not in head:
                missing.append(f)
    assert not missing, f"source files without an SPDX line: {missing}"
    for readme in sorted((REPO / "models").glob("*/README.md")):
        assert "non-commercial" in readme.read_text(), readme


def test_python_warns_where_the_cli_warns_and_at_absurd_spacings():
    """dpmt.TrainingMismatchWarning for an axial stack, a slice gap other than the training gap
    and another window (the CLI's warnings); dpmt.SpacingWarning for a pixel size in metres."""
    import warnings
    model = dpmt.Model(str(REPO / "models" / "dpmt-fetal64s" / "dpmt-fetal64s.dpmt"))
    gap = float(model.info["training_gap_mm"])
    coronal = np.array([[2.0, 0, 0, 0], [0, 0, gap, 0], [0, 2.0, 0, 0], [0, 0, 0, 1]])  # j superior, k anterior
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the training geometry: no warning
        model.stack_layout(coronal, (64, 64))
        model.session().close()
    axial = np.diag([2.0, 2.0, gap, 1.0])  # k superior: the normal 90 degrees from coronal
    with pytest.warns(dpmt.TrainingMismatchWarning, match="90.0 degrees from the model's training slice normal"):
        model.stack_layout(axial, (64, 64))
    wide = coronal.copy()
    wide[1, 2] = 2 * gap
    with pytest.warns(dpmt.TrainingMismatchWarning, match="mm apart, the model was trained with"):
        model.stack_layout(wide, (64, 64))
    with pytest.warns(dpmt.TrainingMismatchWarning, match="window 5 differs"):
        model.session(window=5).close()
    assert issubclass(dpmt.TrainingMismatchWarning, UserWarning) and issubclass(dpmt.SpacingWarning, UserWarning)
    with model.session() as s:
        with pytest.warns(dpmt.SpacingWarning, match="outside 0.05..20 mm"):
            s.push(np.ones((64, 64), np.float32), 0.002, mask=np.ones((64, 64)))
        with pytest.warns(dpmt.SpacingWarning, match="outside 0.05..20 mm"):
            s.push(np.ones((64, 64), np.float32), (2.0, 25.0), mask=np.ones((64, 64)))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            s.push(np.ones((64, 64), np.float32), 2.0, mask=np.ones((64, 64)))


def test_python_m_dpmt_info_verify_and_track(tmp_path):
    """python -m dpmt: info and verify as the built tool prints them, track through
    dpmt.track_stack (one row per acquisition), and one-line errors with exit status 1/2."""
    import csv
    import nibabel as nib
    env = dict(os.environ, PYTHONPATH=str(REPO))
    model = REPO / "models" / "dpmt-fetal64s" / "dpmt-fetal64s.dpmt"
    run = lambda *a: subprocess.run([sys.executable, "-m", "dpmt", *map(str, a)], capture_output=True, text=True,  # noqa: E731
                                    env=env, cwd=tmp_path, timeout=300)
    r = run("info", model)
    assert r.returncode == 0 and "training_window" in r.stdout and "slice_mask" in r.stdout, r.stderr
    r = run("verify", model)
    assert r.returncode == 0 and "all self-tests passed" in r.stdout and r.stdout.count("PASS") >= 1, r.stderr
    # a small coronal stack with a disc mask, slices 5 mm apart
    rng = np.random.default_rng(2)
    data = (100 * rng.random((64, 64, 6))).astype(np.float32)
    yy, xx = np.mgrid[:64, :64]
    mask = np.repeat((((yy - 30) ** 2 + (xx - 34) ** 2) < 20 ** 2)[..., None], 6, axis=2).astype(np.uint8)
    A = np.array([[2.0, 0, 0, -64], [0, 0, 5.0, -10], [0, 2.0, 0, -64], [0, 0, 0, 1]])
    nib.save(nib.Nifti1Image(data, A), str(tmp_path / "s.nii.gz"))
    nib.save(nib.Nifti1Image(mask, A), str(tmp_path / "m.nii.gz"))
    r = run("track", "--model", model, "--input", "s.nii.gz", "--mask", "m.nii.gz", "--output", "p.csv")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(tmp_path / "p.csv")))
    assert len(rows) == 6 and rows[0]["slice"] == "0" and rows[-1]["px"] == "" and rows[0]["px"] != ""
    m = dpmt.Model(str(model))
    t = dpmt.track_stack(m, tmp_path / "s.nii.gz", tmp_path / "m.nii.gz")
    assert [float(v) for v in (rows[3]["rx"], rows[3]["z"])] == [float(f"{t.estimates[3][0]:.9g}"),
                                                                 float(f"{t.estimates[3][3]:.9g}")]
    r = run("track", "--model", model, "--input", "missing.nii.gz", "--mask", "m.nii.gz", "--output", "q.csv")
    assert r.returncode == 1 and r.stderr.startswith("python -m dpmt track: error:") and len(r.stderr.splitlines()) == 1
    assert run("frobnicate").returncode == 2


def test_python_messages_name_python_arguments():
    """A missing or unwanted mask is said in the binding's terms (mask=, centre_mm=), not the C
    struct's field names."""
    mask_model = dpmt.Model(str(REPO / "models" / "dpmt-fetal64s" / "dpmt-fetal64s.dpmt"))
    with mask_model.session() as s:
        with pytest.raises(dpmt.InvalidArgument, match=r"mask=") as e:
            s.push(np.ones((64, 64), np.float32), 2.0)
        assert "dpmt_slice" not in str(e.value)
    with dpmt.Tracker(mask_model) as t, pytest.raises(dpmt.InvalidArgument, match=r"mask="):
        t.push(np.ones((64, 64), np.float32), 2.0, frame=dpmt.SliceFrame([0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]))


def test_weight_bytes_count_the_stored_forms(model_path):
    """info["weight_bytes"] is the model's weights in every form it keeps (fp32, the kernels'
    packing, bf16- and int8-stored matrices): more than the fp32 parameters alone."""
    m = dpmt.Model(model_path)
    fp32 = m.info["parameters"] * 4
    assert fp32 < m.info["weight_bytes"] < 4 * fp32
