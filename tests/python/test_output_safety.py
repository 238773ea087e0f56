# SPDX-License-Identifier: Apache-2.0
"""`dpmt track` never loses a file: a run replaces all of its outputs or none, never an input or
something that is not a regular file, and leaves no temporary file behind on any exit it
controls (errors, SIGINT, SIGTERM, SIGHUP, SIGQUIT, SIGXFSZ), export directories included."""
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from test_track_cli import DPMT, random_stack, save_stack

pytestmark = pytest.mark.skipif(not DPMT.exists(), reason=f"dpmt binary not built at {DPMT}")

PREVIOUS = "previous contents\n"


@pytest.fixture(scope="module")
def model(small_random_model):
    return small_random_model


@pytest.fixture()
def stack(tmp_path):
    return save_stack(tmp_path / "stack.nii.gz", random_stack(12))


def track(model, stack, out, *args, preexec=None):
    cmd = [str(DPMT), "track", "--model", str(model), "--input", str(stack), "--output", str(out), "--quiet", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, preexec_fn=preexec)


def refused(r, *words):
    assert 0 < r.returncode < 128, (r.returncode, r.stderr)
    err = [l for l in r.stderr.splitlines() if l.startswith("dpmt track: error:")]
    assert len(err) == 1, r.stderr
    for w in words:
        assert w in err[0], (w, err[0])
    return err[0]


def no_temps(d):
    left = [p.name for p in Path(d).iterdir() if ".tmp." in p.name or ".bak." in p.name]
    assert not left, left


def test_summary_naming_the_output_is_refused(model, stack, tmp_path):
    out = tmp_path / "p.csv"
    out.write_text(PREVIOUS)
    refused(track(model, stack, out, "--summary", str(out)), "same file")
    refused(track(model, stack, out, "--summary", str(tmp_path / "." / "p.csv")), "same file")
    os.link(out, tmp_path / "hard.csv")
    refused(track(model, stack, out, "--summary", str(tmp_path / "hard.csv")), "same file")
    assert out.read_text() == PREVIOUS
    no_temps(tmp_path)


def test_an_output_naming_an_input_is_refused(model, stack, tmp_path):
    before = stack.read_bytes()
    refused(track(model, stack, stack), "same file as the --input")
    os.link(stack, tmp_path / "alias.nii.gz")
    refused(track(model, stack, tmp_path / "alias.nii.gz"), "same file as the --input")
    refused(track(model, stack, tmp_path / "p.csv", "--summary", str(model)), "same file as the --model")
    assert stack.read_bytes() == before
    no_temps(tmp_path)


def test_an_output_naming_the_image_file_of_a_pair_is_refused(model, tmp_path):
    import nibabel as nib
    img = nib.Nifti1Pair(random_stack(6), np.diag([2.0, 2.0, 5.0, 1.0]))
    img.to_filename(str(tmp_path / "pair.hdr"))
    before = (tmp_path / "pair.img").read_bytes()
    refused(track(model, tmp_path / "pair.hdr", tmp_path / "pair.img"), "same file as the --input image")
    assert (tmp_path / "pair.img").read_bytes() == before


def test_non_regular_and_read_only_outputs_are_refused(model, stack, tmp_path):
    target = tmp_path / "target.csv"
    target.write_text(PREVIOUS)
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    refused(track(model, stack, link), "symbolic link")
    assert link.is_symlink() and target.read_text() == PREVIOUS
    refused(track(model, stack, "/dev/null"), "not a regular file")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    refused(track(model, stack, tmp_path / "p.csv", "--summary", str(fifo)), "not a regular file")
    ro = tmp_path / "ro.csv"
    ro.write_text(PREVIOUS)
    ro.chmod(0o444)
    refused(track(model, stack, ro), "read-only")
    assert ro.read_text() == PREVIOUS
    refused(track(model, stack, tmp_path), "directory")
    assert not (tmp_path / "p.csv").exists()
    no_temps(tmp_path)


def test_a_failing_summary_replaces_neither_output(model, stack, tmp_path):
    """The CSV is written, the summary fails (file size limit): both old files stay."""
    out, summ = tmp_path / "p.csv", tmp_path / "s.json"
    out.write_text(PREVIOUS)
    summ.write_text(PREVIOUS)
    ok = track(model, stack, tmp_path / "size.csv", "--summary", str(tmp_path / "size.json"), "--horizon", "0")
    assert ok.returncode == 0, ok.stderr
    csv_bytes = (tmp_path / "size.csv").stat().st_size
    json_bytes = (tmp_path / "size.json").stat().st_size
    assert json_bytes > csv_bytes, "the test needs a summary larger than the CSV"
    limit = (csv_bytes + json_bytes) // 2

    def small_files():
        import resource
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = track(model, stack, out, "--summary", str(summ), "--horizon", "0", preexec=small_files)
    refused(r, "cannot write", "s.json")
    assert out.read_text() == PREVIOUS and summ.read_text() == PREVIOUS
    no_temps(tmp_path)


def test_a_successful_run_replaces_both_outputs(model, stack, tmp_path):
    out, summ = tmp_path / "p.csv", tmp_path / "s.json"
    out.write_text(PREVIOUS)
    summ.write_text(PREVIOUS)
    r = track(model, stack, out, "--summary", str(summ))
    assert r.returncode == 0, r.stderr
    assert out.read_text().startswith("t,slice,horizon") and summ.read_text().startswith("{")
    no_temps(tmp_path)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGXFSZ])
def test_a_signal_leaves_no_temporary_file(model, tmp_path, sig):
    # a long stack (uint8, small slices, resampled to the canvas) so that the run is still going
    stack = save_stack(tmp_path / "long.nii", (random_stack(3000, size=16) * 2.5).astype(np.uint8),
                       zooms=(8.0, 8.0, 5.0))
    out = tmp_path / "p.csv"
    out.write_text(PREVIOUS)
    cmd = [str(DPMT), "track", "--model", str(model), "--input", str(stack), "--output", str(out),
           "--summary", str(tmp_path / "s.json"), "--export-dof", str(tmp_path / "dof")]
    # The child starts with the signal's default action: a shell that runs the tests in the
    # background (nohup, `&`) hands SIGHUP, SIGINT and SIGQUIT down as ignored, and dpmt keeps an
    # inherited "ignore" (it is the caller's choice).
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(sig, signal.SIG_DFL))
    for line in p.stderr:  # the first progress line: the pushes (and the temporary files) have started
        if re.match(r"dpmt track: \d+/\d+ slices", line):
            break
    else:
        raise AssertionError("no progress line on stderr")
    assert [q for q in tmp_path.iterdir() if ".tmp." in q.name], "expected the temporary outputs to exist"
    p.send_signal(sig)
    p.communicate(timeout=60)
    assert p.returncode == -sig, (p.returncode, "the run ended before the signal; make the stack longer")
    assert out.read_text() == PREVIOUS
    assert not (tmp_path / "s.json").exists() and not (tmp_path / "dof").exists()
    no_temps(tmp_path)  # the export's temporary directory too
