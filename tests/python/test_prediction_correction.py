# SPDX-License-Identifier: Apache-2.0
"""The prediction correction (dpmt_ref.prediction_correction; schema PredictionCorrection): the
engine applies exactly the reference's map, a fit recovers a map that generated its targets, and
bad corrections are refused by the converter."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "reference"))
sys.path.insert(0, str(REPO / "weights_converter"))

import dpmt  # noqa: E402
from dpmt_ref import prediction_correction as pc  # noqa: E402
from dpmt_ref.geometry import matrix_to_rotvec, rotvec_to_matrix  # noqa: E402

CONVERT = [sys.executable, str(REPO / "weights_converter" / "dpmt_convert.py")]


def random_correction(window, horizon, seed):
    rng = np.random.default_rng(seed)
    coef = []
    for n in range(1, window + 1):
        for k in range(horizon):
            a = rng.normal(0.0, 0.05, n + k)
            a[n - 1 + k] += 0.8          # mostly the decoder's own prediction k
            coef.extend(a.tolist())
    return {"window": window, "horizon": horizon, "coefficients": coef, "fit": {"test": seed}}


@pytest.fixture(scope="module")
def corrected(tmp_path_factory):
    """The small random model with a random correction (window 10, horizon 6), and that correction."""
    d = tmp_path_factory.mktemp("corrected")
    corr = random_correction(10, 6, 3)
    (d / "corr.json").write_text(json.dumps(corr))
    out = d / "small_corrected.dpmt"
    r = subprocess.run(CONVERT + ["--random-init", "small", "-o", str(out), "--prediction-correction", str(d / "corr.json")],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    return dpmt.Model(str(out)), corr


def test_sizes_match_the_converter():
    from dpmt_convert import correction_size
    for w, m in [(1, 1), (3, 7), (10, 10), (64, 64)]:
        assert pc.size(w, m) == correction_size(w, m) == sum(n + k for n in range(1, w + 1) for k in range(m))


@pytest.mark.parametrize("horizon", [10, 6, 3])
def test_engine_applies_the_reference_map(corrected, horizon):
    model, corr = corrected
    assert model.info["correction_window"] == 10 and model.info["correction_horizon"] == 6
    rng = np.random.default_rng(horizon)
    moved = 0.0
    for n in range(1, 11):
        x = rng.standard_normal((n, 64, 64)).astype(np.float32)
        e, p = _window(model, x, horizon, raw=False)
        e0, p0 = _window(model, x, horizon, raw=True)
        np.testing.assert_array_equal(e, e0)                      # estimates untouched
        want = pc.apply(corr, e0, p0)
        np.testing.assert_allclose(p, want, atol=2e-6)            # the engine's map is the reference's
        np.testing.assert_array_equal(p[:, 3], p0[:, 3])          # z untouched
        if horizon > 6:
            np.testing.assert_array_equal(p[6:], p0[6:])          # beyond the correction's horizon
        moved = max(moved, float(np.abs(p - p0).max()))
    assert moved > 1e-3                                          # it did change the predictions


def _window(model, x, horizon, raw):
    with model.session(10, horizon, raw_predictions=raw) as s:   # a streaming window of n < 10 slices
        return s.run_window(x, horizon)


def test_fit_recovers_a_generating_map():
    """Targets made by a known correction from random windows: the fit reproduces them."""
    rng = np.random.default_rng(0)
    W, M, N = 4, 3, 200
    truth_corr = random_correction(W, M, 9)
    windows, truth = {}, np.zeros((N, W + M, 4))
    full_est = rng.normal(0, 0.4, (N, W, 4))
    for n in range(1, W + 1):
        est = full_est[:, :n]
        pred = rng.normal(0, 0.4, (N, M, 4))
        windows[n] = (est, pred)
    # one truth per acquisition cannot serve every prefix: fit each prefix on its own truth
    for n in range(1, W + 1):
        est, pred = windows[n]
        t = np.zeros((N, W + M + n, 4))
        t[:, n:n + M] = np.array([pc.apply(truth_corr, e, p) for e, p in zip(est, pred)])
        got = pc.fit({m: windows[m] for m in range(1, n + 1)}, t, horizon=M, lambdas=(1e-9,))
        o = pc.offset(n, 0, M)
        np.testing.assert_allclose(got["coefficients"][o:o + pc.offset(n + 1, 0, M) - o],
                                   truth_corr["coefficients"][o:pc.offset(n + 1, 0, M)], atol=1e-4)
        assert got["fit"]["held_out_fifth"][n - 1]["corrected_osp_deg"] < 1e-2


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["coefficients"].pop(), "coefficients"),
    (lambda c: c.update(window=0), "window 0"),
    (lambda c: c["coefficients"].__setitem__(2, float("nan")), "finite"),
    (lambda c: c.pop("horizon"), "not a prediction correction"),
])
def test_converter_refuses_a_bad_correction(tmp_path, edit, message):
    corr = random_correction(3, 2, 1)
    edit(corr)
    (tmp_path / "c.json").write_text(json.dumps(corr))
    r = subprocess.run(CONVERT + ["--random-init", "small", "-o", str(tmp_path / "m.dpmt"), "--prediction-correction",
                                  str(tmp_path / "c.json")], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 1 and message in r.stderr, r.stderr
    assert not (tmp_path / "m.dpmt").exists()


def test_cli_refuses_held_out_weeks(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dpmt_ref.prediction_correction", "--model", "x.dpmt", "--out",
                        str(tmp_path / "c.json"), "--weeks", "24", "26"], capture_output=True, text=True,
                       cwd=REPO / "reference")
    assert r.returncode == 2 and "held out" in r.stderr, r.stderr
