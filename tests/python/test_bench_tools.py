# SPDX-License-Identifier: Apache-2.0
"""The measurement tools behind the README's figures: bench/dpmt_latency and bench/compare.

These check that the tools run end to end and write every figure they promise (finite, in the
right relations to each other), on a small random-init model with few repetitions. No timing is
compared against a target here: benchmarks measure, tests check correctness.
"""
import json
import math
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LATENCY = REPO / "build" / "bench" / "dpmt_latency"
COMPARE = REPO / "bench" / "compare"

pytestmark = pytest.mark.skipif(
    not LATENCY.exists(), reason=f"dpmt_latency not built at {LATENCY} (cmake -S . -B build && cmake --build build)")


@pytest.fixture(scope="module")
def model(small_random_model):
    return small_random_model


def run_latency(model, *extra):
    r = subprocess.run([str(LATENCY), "--model", str(model), "--pushes", "40", "--full-runs", "5",
                        "--threads", "2", *extra], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, OMP_NUM_THREADS="2"))
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_latency_writes_every_figure_and_the_machine_jitter_probe(model):
    d = run_latency(model)
    for k in ("engine_full_p50_ms", "engine_full_p99_ms", "engine_stream_p50_ms", "engine_stream_p99_ms",
              "engine_stream_max_ms", "engine_first_push_p50_ms", "peak_gflops", "roofline_full_ms",
              "roofline_stream_ms", "read_gbps", "roofline_stream_mem_ms", "machine_jitter_p50_ms",
              "machine_jitter_p99_ms", "machine_jitter_max_ms", "machine_read_matrices_ms"):
        assert math.isfinite(d[k]) and d[k] > 0, (k, d[k])
    assert d["engine_stream_pushes"] == 40 and d["machine_jitter_reps"] == 40
    assert d["allocations_per_push"] == 0
    # Percentiles are ordered; the probe is sized to the streaming p50 (calibrated, so only
    # roughly: a factor of 3 either way would mean the calibration is broken), its reads alone
    # take part of it.
    assert d["engine_stream_p50_ms"] <= d["engine_stream_p99_ms"] <= d["engine_stream_max_ms"]
    assert d["machine_jitter_p50_ms"] <= d["machine_jitter_p99_ms"] <= d["machine_jitter_max_ms"]
    assert d["engine_stream_p50_ms"] / 3 < d["machine_jitter_p50_ms"] < 3 * d["engine_stream_p50_ms"]
    assert d["machine_read_matrices_ms"] < 1.5 * d["machine_jitter_p50_ms"]


def test_latency_without_probe_and_bad_arguments(model):
    d = run_latency(model, "--no-probe")
    assert "machine_jitter_p50_ms" not in d
    for bad in (["--pushes"], ["--pushes", "3"], ["--frobnicate"]):
        r = subprocess.run([str(LATENCY), "--model", str(model), *bad], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and r.stderr, bad
    r = subprocess.run([str(LATENCY), "--model", str(model) + ".missing"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "missing" in r.stderr


def test_latency_says_when_the_machine_was_not_steady(model):
    """machine_steady compares the sgemm rates at the start, middle and end; --steady-ratio
    below 1 makes any run unsteady, so the warning path is tested whatever the machine does."""
    r = subprocess.run([str(LATENCY), "--model", str(model), "--pushes", "20", "--full-runs", "5", "--no-probe",
                        "--steady-ratio", "0.5"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["machine_steady"] is False
    assert "warning: the sgemm rate moved" in r.stderr and "not steady" in r.stderr
    d = run_latency(model, "--no-probe", "--steady-ratio", "1000")
    assert d["machine_steady"] is True


def test_compare_writes_one_object_with_the_ratios(model, tmp_path):
    out = tmp_path / "c.json"
    r = subprocess.run(["/usr/bin/python3", str(COMPARE), "--json", str(out), "--model", str(model),
                        "--pushes", "40", "--full-runs", "5", "--torch-runs", "3", "--threads", "2"],
                       capture_output=True, text=True, cwd=REPO, timeout=600)
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    assert d["config"] == "small.dpmt" and d["threads"] == 2
    assert d["stream_p99_over_p50"] == pytest.approx(d["engine_stream_p99_ms"] / d["engine_stream_p50_ms"])
    assert d["machine_jitter_max_over_p50"] == pytest.approx(d["machine_jitter_max_ms"] / d["machine_jitter_p50_ms"])
    assert d["speedup_full_vs_pytorch"] == pytest.approx(d["pytorch_full_p50_ms"] / d["engine_full_p50_ms"])
    assert isinstance(d["machine_steady"], bool)
    if "engine_stream_p99_bf16_ms" in d:  # only where the CPU has AVX512-BF16
        assert d["bf16_stream_p99_over_fp32"] == pytest.approx(d["engine_stream_p99_bf16_ms"] / d["engine_stream_p99_ms"])
        assert "machine_jitter_p50_bf16_ms" in d
    # The README's Figures per CPU row, printed after the run and again from the file alone.
    row = [l for l in r.stderr.splitlines() if l.startswith("| ")]
    assert len(row) == 1, r.stderr
    cells = [c.strip() for c in row[0].strip("|").split("|")]
    assert len(cells) == 8 and cells[0].endswith(f"(`{d['kernels']}`)")
    assert cells[2] == f"{d['engine_stream_p50_ms']:.2f} / {d['engine_stream_p99_ms']:.2f} ms"
    assert cells[5] == f"{d['engine_stream_p50_int8w_ms']:.2f} / {d['engine_stream_p99_int8w_ms']:.2f} ms"
    again = subprocess.run(["/usr/bin/python3", str(COMPARE), "--row-from", str(out)], capture_output=True, text=True,
                           cwd=REPO, timeout=60)
    assert again.returncode == 0, again.stderr
    lines = again.stdout.splitlines()
    assert lines[0].split("|")[3:] == row[0].split("|")[3:]  # all but the file's name as given
    assert lines[1].startswith("stream p99 against the paper's 1.42 ms") and "int8w" in lines[1]
    missing = subprocess.run(["/usr/bin/python3", str(COMPARE)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert missing.returncode != 0 and "--json is required" in missing.stderr
