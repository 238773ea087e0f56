# SPDX-License-Identifier: Apache-2.0
"""The output correction (dpmt_ref.correction; schema Correction): the engine applies exactly the
reference's maps, a fit recovers maps that generated its targets and keeps the identity where a
map does not help on the left-out weeks, and bad corrections are refused by the converter."""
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
from dpmt_ref import correction as oc  # noqa: E402

CONVERT = [sys.executable, str(REPO / "weights_converter" / "dpmt_convert.py")]


def random_correction(window, horizon, seed, scale=0.05):
    rng = np.random.default_rng(seed)
    est = rng.normal(0.0, scale, oc.est_offset(window + 1, 0))
    pred = []
    for n in range(1, window + 1):
        for k in range(horizon):
            a = rng.normal(0.0, scale, n + k)
            a[n - 1 + k] += 0.8          # mostly the network's own prediction k
            pred.extend(a.tolist())
    return {"window": window, "horizon": horizon, "estimates": est.tolist(), "predictions": pred,
            "fit": {"test": seed}}


@pytest.fixture(scope="module")
def corrected(tmp_path_factory):
    """The small random model with a random correction (window 10, horizon 6), and that correction."""
    d = tmp_path_factory.mktemp("corrected")
    corr = random_correction(10, 6, 3)
    (d / "corr.json").write_text(json.dumps(corr))
    out = d / "small_corrected.dpmt"
    r = subprocess.run(CONVERT + ["--random-init", "small", "-o", str(out), "--correction", str(d / "corr.json")],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    return dpmt.Model(str(out)), corr


def test_sizes_are_the_schemas():
    """n (n - 1) estimate floats per window n, n + k prediction floats per n and prediction k (the
    converter checks a file against these; the engine's own count: the C++ OutputCorrection tests)."""
    for w, m in [(1, 1), (3, 7), (10, 10), (64, 64)]:
        assert oc.sizes(w, m) == (sum(n * (n - 1) for n in range(1, w + 1)),
                                  sum(n + k for n in range(1, w + 1) for k in range(m)))
        assert oc.est_offset(w + 1, 0) == sum(n * (n - 1) for n in range(1, w + 1))


def _window(model, x, horizon, raw):
    with model.session(10, horizon, raw_outputs=raw) as s:   # a streaming window of n <= 10 slices
        return s.run_window(x, horizon)


@pytest.mark.parametrize("horizon", [10, 6, 3])
def test_engine_applies_the_reference_maps(corrected, horizon):
    model, corr = corrected
    assert model.info["correction_window"] == 10 and model.info["correction_horizon"] == 6
    rng = np.random.default_rng(horizon)
    moved = [0.0, 0.0]
    for n in range(1, 11):
        x = rng.standard_normal((n, 64, 64)).astype(np.float32)
        e, p = _window(model, x, horizon, raw=False)
        e0, p0 = _window(model, x, horizon, raw=True)
        want_e, want_p = oc.apply(corr, e0, p0)
        np.testing.assert_allclose(e, want_e, atol=2e-6)          # the engine's maps are the reference's
        np.testing.assert_allclose(p, want_p, atol=2e-6)
        np.testing.assert_array_equal(p[:, 3], p0[:, 3])          # z untouched
        np.testing.assert_array_equal(e[:, 3], e0[:, 3])
        if horizon > 6:
            np.testing.assert_array_equal(p[6:], p0[6:])          # beyond the correction's horizon
        moved = [max(moved[0], float(np.abs(e - e0).max())), max(moved[1], float(np.abs(p - p0).max()))]
    assert min(moved) > 1e-3                                     # it did change both


def _generated(corr, N, seed):
    """Random windows, and truths that `corr` makes of them (one acquisition per prefix length)."""
    rng = np.random.default_rng(seed)
    W, M = corr["window"], corr["horizon"]
    windows, truths = {}, {}
    for n in range(1, W + 1):
        est, pred = rng.normal(0, 0.4, (N, n, 4)), rng.normal(0, 0.4, (N, M, 4))
        t = np.zeros((N, W + M + 1, 4))
        for a, (e, p) in enumerate(zip(est, pred)):
            ce, cp = oc.apply(corr, e, p)
            t[a, :n], t[a, n:n + M] = ce, cp
        windows[n], truths[n] = (est, pred), t
    return windows, truths


def test_fit_recovers_generating_maps():
    W, M, N = 4, 3, 200
    truth_corr = random_correction(W, M, 9, scale=0.2)
    windows, truths = _generated(truth_corr, N, 0)
    groups = np.repeat([24, 25], N // 2)
    for n in range(1, W + 1):   # each prefix has its own truth: fit them one at a time
        got = oc.fit({m: windows[m] for m in range(1, n + 1)}, truths[n], groups, horizon=M, lambdas=(1e-9,))
        for name, off in (("estimates", oc.est_offset), ("predictions", lambda n, i: oc.pred_offset(n, i, M))):
            lo, hi = off(n, 0), off(n + 1, 0)
            np.testing.assert_allclose(got[name][lo:hi], truth_corr[name][lo:hi], atol=1e-4, err_msg=name)
        row = got["fit"]["left_out_weeks"][n - 1]
        assert row["predictions_kept"] == M and row["one_step_corrected_deg"] < 1e-2
        if n > 1:
            assert row["estimates_kept"] == n and row["estimate_corrected_deg"] < 1e-2


def test_fit_keeps_the_identity_where_nothing_helps():
    """Week 24's truths come from the identity plus a map, week 25's from the identity minus it:
    whatever one week teaches makes the other worse, so every map stays the identity."""
    W, M, N = 3, 2, 150
    delta = random_correction(W, M, 4, scale=0.3)
    ident_p = np.array([float(f == n - 1 + k) for n in range(1, W + 1) for k in range(M) for f in range(n + k)])
    dp = np.asarray(delta["predictions"]) - 0.8 * ident_p   # the random part alone
    plus = dict(delta, estimates=list(np.asarray(delta["estimates"])), predictions=list(ident_p + dp))
    minus = dict(delta, estimates=list(-np.asarray(delta["estimates"])), predictions=list(ident_p - dp))
    wp, tp = _generated(plus, N, 0)
    wm, tm = _generated(minus, N, 1)
    for n in range(1, W + 1):
        windows = {m: tuple(np.concatenate([a, b]) for a, b in zip(wp[m], wm[m])) for m in range(1, n + 1)}
        got = oc.fit(windows, np.concatenate([tp[n], tm[n]]), np.repeat([24, 25], N), horizon=M)
        row = got["fit"]["left_out_weeks"][n - 1]
        assert row["estimates_kept"] == 0 and row["predictions_kept"] == 0, row
        lo, hi = oc.pred_offset(n, 0, M), oc.pred_offset(n + 1, 0, M)
        np.testing.assert_array_equal(got["predictions"][lo:hi], ident_p[lo:hi])
        np.testing.assert_array_equal(got["estimates"][oc.est_offset(n, 0):oc.est_offset(n + 1, 0)], 0.0)


def test_fit_keeps_the_identity_where_it_would_hurt_one_regime():
    """Both weeks agree, but the slow regime's truths come from the opposite map: a map that
    helps the full-range windows and hurts the slow ones stays the identity."""
    W, M, N = 3, 2, 150
    delta = random_correction(W, M, 5, scale=0.3)
    ident_p = np.array([float(f == n - 1 + k) for n in range(1, W + 1) for k in range(M) for f in range(n + k)])
    dp = np.asarray(delta["predictions"]) - 0.8 * ident_p
    plus = dict(delta, predictions=list(ident_p + dp))
    minus = dict(delta, estimates=list(-np.asarray(delta["estimates"])), predictions=list(ident_p - 0.5 * dp))
    wp, tp = _generated(plus, 2 * N, 2)
    wm, tm = _generated(minus, N, 3)
    weeks = np.concatenate([np.repeat([24, 25], N), np.repeat([24, 25], N // 2)])
    regimes = np.concatenate([np.zeros(2 * N, int), np.ones(N, int)])
    n = W
    windows = {m: tuple(np.concatenate([a, b]) for a, b in zip(wp[m], wm[m])) for m in range(1, n + 1)}
    truth = np.concatenate([tp[n], tm[n]])
    one = oc.fit(windows, truth, weeks, horizon=M)                       # regimes pooled: maps kept
    both = oc.fit(windows, truth, weeks, horizon=M, regimes=regimes)     # per regime: dropped
    r1, r2 = one["fit"]["left_out_weeks"][n - 1], both["fit"]["left_out_weeks"][n - 1]
    assert r1["predictions_kept"] + r1["estimates_kept"] > 0, r1
    assert r2["predictions_kept"] == 0 and r2["estimates_kept"] == 0, r2


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["predictions"].pop(), "predictions coefficients"),
    (lambda c: c["estimates"].append(0.0), "estimates coefficients"),
    (lambda c: c.update(window=0), "window 0"),
    (lambda c: c["predictions"].__setitem__(2, float("nan")), "finite"),
    (lambda c: c.pop("horizon"), "not an output correction"),
])
def test_converter_refuses_a_bad_correction(tmp_path, edit, message):
    corr = random_correction(3, 2, 1)
    edit(corr)
    (tmp_path / "c.json").write_text(json.dumps(corr))
    r = subprocess.run(CONVERT + ["--random-init", "small", "-o", str(tmp_path / "m.dpmt"), "--correction",
                                  str(tmp_path / "c.json")], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 1 and message in r.stderr, r.stderr
    assert not (tmp_path / "m.dpmt").exists()


def test_cli_refuses_held_out_weeks(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dpmt_ref.correction", "--model", "x.dpmt", "--out",
                        str(tmp_path / "c.json"), "--weeks", "24", "26"], capture_output=True, text=True,
                       cwd=REPO / "reference")
    assert r.returncode == 2 and "held out" in r.stderr, r.stderr
