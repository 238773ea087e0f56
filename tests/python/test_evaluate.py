# SPDX-License-Identifier: Apache-2.0
"""Evaluation harness checks (reference/dpmt_ref/evaluate.py, reference/EVALUATION.md):
metrics on constructed inputs, the baselines, the batched sequence generator, and
end-to-end --quick runs through the C engine (synthetic and recorded motion)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ATLAS_DIR, REPO
from dpmt_ref import evaluate as ev
from dpmt_ref import simulator as sim
from dpmt_ref.geometry import matrix_to_rotvec, rotvec_to_matrix

LIB = REPO / "build" / "libdpmt.so"
CONVERTER = REPO / "weights_converter" / "dpmt_convert.py"
TRAIN_CONFIG = REPO / "models" / "dpmt-fetal64" / "train_config.json"
REQUIRED_KEYS = ["est_deg", "osp_deg", "msp_deg", "est_mse_deg2", "osp_mse_deg2", "msp_mse_deg2",
                 "z_mae_mm", "zero_velocity_osp_deg", "zero_velocity_msp_deg", "ar_osp_deg",
                 "ar_msp_deg", "n_sequences", "per_timestep", "per_speed", "per_week",
                 "lost_slice_probe", "model", "seed", "wall_time_s"]


def random_poses(rng, n=20):
    p = np.zeros((n, 4))
    p[:, :3] = matrix_to_rotvec(rotvec_to_matrix(rng.normal(0, 0.8, (n, 3))))
    p[:, 3] = 40 + 5 * np.arange(n)
    return p


def summarize_one(est, pred, truth):
    g, m, z = ev.sequence_errors(est, pred, truth)
    n = est.shape[0]
    zv, ar = ev.zero_velocity_forecast(est, len(pred)), ev.ar_forecast(est, len(pred))
    tp = truth[n:]
    return ev.summarize(g[None], m[None], z[None],
                        ev.rotation_error_deg(zv, tp)[None], ev.component_mse_deg2(zv, tp)[None],
                        ev.rotation_error_deg(ar, tp)[None], ev.component_mse_deg2(ar, tp)[None],
                        n_est=n)


# ----------------------------------------------------------------- metrics

def test_perfect_estimates_give_zero_error():
    truth = random_poses(np.random.default_rng(0))
    s = summarize_one(truth[:10], truth[10:], truth)
    for k in ("est_deg", "osp_deg", "msp_deg", "est_mse_deg2", "osp_mse_deg2", "msp_mse_deg2",
              "z_mae_mm", "z_pred_mae_mm"):
        assert s[k] == pytest.approx(0.0, abs=1e-6), k
    assert s["n_sequences"] == 1


def test_constant_rotation_offset_gives_its_geodesic_angle():
    rng = np.random.default_rng(1)
    truth = random_poses(rng)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    for angle in (2.5, 7.0, 40.0):
        off = rotvec_to_matrix(np.radians(angle) * axis)
        y = truth.copy()
        # left (world-frame) and right (anatomy-frame) offsets both have that geodesic angle
        y[:10, :3] = matrix_to_rotvec(off @ rotvec_to_matrix(truth[:10, :3]))
        y[10:, :3] = matrix_to_rotvec(rotvec_to_matrix(truth[10:, :3]) @ off.T)
        y[:, 3] += 1.5
        g, m, z = ev.sequence_errors(y[:10], y[10:], truth)
        np.testing.assert_allclose(g, angle, atol=1e-6)
        np.testing.assert_allclose(z, 1.5, atol=1e-9)
        s = summarize_one(y[:10], y[10:], truth)
        assert s["est_deg"] == pytest.approx(angle, abs=1e-6)
        assert s["osp_deg"] == pytest.approx(angle, abs=1e-6)
        assert s["msp_deg"] == pytest.approx(angle, abs=1e-6)
        assert s["z_mae_mm"] == pytest.approx(1.5)
    # the paper's component MSE on a hand-made case: components off by 1, 2, 3 degrees
    a = np.zeros((1, 4))
    b = a.copy()
    b[0, :3] = np.radians([1.0, 2.0, 3.0])
    assert ev.component_mse_deg2(b, a)[0] == pytest.approx((1 + 4 + 9) / 3)


def test_zero_velocity_holds_the_last_estimate():
    est = random_poses(np.random.default_rng(2), 10)
    zv = ev.zero_velocity_forecast(est, 10)
    assert zv.shape == (10, 4)
    np.testing.assert_array_equal(zv, np.repeat(est[-1:], 10, axis=0))
    truth = random_poses(np.random.default_rng(3))
    s = summarize_one(est, truth[10:], truth)
    expect = ev.rotation_error_deg(np.repeat(est[-1:], 10, 0), truth[10:])
    assert s["zero_velocity_osp_deg"] == pytest.approx(expect[0])
    assert s["zero_velocity_msp_deg"] == pytest.approx(expect.mean())


def ramp(n=20, deg_per_step=3.0, seed=4):
    """Constant angular velocity about a fixed world axis after an initial rotation, and
    z stepping by the 5 mm gap: a linear ramp in the motion."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R0 = rotvec_to_matrix(rng.normal(0, 0.6, 3))
    t = np.arange(n)
    R = rotvec_to_matrix(np.radians(deg_per_step) * t[:, None] * axis) @ R0
    p = np.zeros((n, 4))
    p[:, :3] = matrix_to_rotvec(R)
    p[:, 3] = 30 + 5 * t
    return p


@pytest.mark.parametrize("speed", [0.0, 1.0, 3.0, 6.0])
def test_ar_extrapolates_a_linear_ramp(speed):
    truth = ramp(deg_per_step=speed)
    pred = ev.ar_forecast(truth[:10], 10)
    np.testing.assert_allclose(ev.rotation_error_deg(pred, truth[10:]), 0.0, atol=1e-5)
    np.testing.assert_allclose(pred[:, 3], truth[10:, 3], atol=1e-6)
    if speed > 0:   # zero velocity does not
        assert ev.rotation_error_deg(ev.zero_velocity_forecast(truth[:10], 10), truth[10:])[-1] > speed * 9


def test_ar_fit_details():
    # a per-component scalar ramp is reproduced exactly by the recursion
    c, a = ev.fit_ar(0.2 + 0.05 * np.arange(10))
    x = list(0.2 + 0.05 * np.arange(10))
    for _ in range(5):
        x.append(c + a[0] * x[-1] + a[1] * x[-2])
    np.testing.assert_allclose(x[10:], 0.2 + 0.05 * np.arange(10, 15), atol=1e-9)
    # an explosive fit is rejected (the caller then holds the last value)
    assert ev.fit_ar(1.7 ** np.arange(10)) is None
    # a damped oscillation, exactly AR(2) with intercept, is recovered
    t = np.arange(10)
    y = 0.3 + 0.8 ** t * np.cos(0.7 * t)
    c, a = ev.fit_ar(y)
    yy = list(y)
    for _ in range(10):
        yy.append(c + a[0] * yy[-1] + a[1] * yy[-2])
    t2 = np.arange(10, 20)
    np.testing.assert_allclose(yy[10:], 0.3 + 0.8 ** t2 * np.cos(0.7 * t2), atol=1e-8)


def assert_public(truth, poses):
    """truth is the simulator's poses (the network's z: offset + 64 mm) in the engine's public
    convention (z: the plain offset): rotations bit for bit, z to float32 rounding."""
    np.testing.assert_array_equal(truth[:, :3], poses[:, :3])
    np.testing.assert_allclose(truth[:, 3], poses[:, 3] - sim.Z_OFFSET_MM, rtol=0, atol=1e-5)


def test_draw_batch_matches_simulate_sequence(phantom_volume, tmp_path):
    """The evaluation's acquisitions are the simulator's, their truth in the engine's convention."""
    specs = [ev.SequenceSpec(30, str(k), i, (7, 0, 30, k, i), k) for k, i in [(4, 0), (8, 3)]]
    raw, truth = ev.draw_batch(phantom_volume, specs, size=32)
    for j, sp in enumerate(specs):
        seq = sim.simulate_sequence(phantom_volume, np.random.default_rng(list(sp.seed)),
                                    size=32, speed=sp.speed)
        np.testing.assert_array_equal(raw[j], seq.slices)
        assert_public(truth[j], seq.poses)
    traj = sim.Trajectory(rotvecs=np.radians(5) * np.sin(np.arange(40)[:, None] / np.array([3., 5., 7.])),
                          t=np.arange(40.0))
    sp = ev.SequenceSpec(30, "f.csv", 1, (7, 1, 30, 99, 1))
    raw, truth = ev.draw_batch(phantom_volume, [sp], size=32, trajectory=traj, amplitude=0.5)
    seq = sim.simulate_sequence(phantom_volume, np.random.default_rng(list(sp.seed)), size=32,
                                trajectory=traj, trajectory_start=None, amplitude=0.5)
    np.testing.assert_array_equal(raw[0], seq.slices)
    assert_public(truth[0], seq.poses)


def test_missing_model_is_one_line_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dpmt_ref.evaluate", "--model", str(tmp_path / "no.dpmt"),
                        "--out", str(tmp_path / "o"), "--quick"], cwd=REPO / "reference",
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dpmt-evaluate: error:") and "no.dpmt" in lines[0]


# ----------------------------------------------------------------- end to end (engine)

def random_model(tmp_path_factory, name, **overrides):
    """The shipped CPU configuration with random weights (and `overrides`), as a .dpmt file."""
    if not LIB.exists():
        pytest.skip(f"engine library {LIB} not built (cmake --build build --target dpmt)")
    if not (ATLAS_DIR / "STA26.nii.gz").is_file():
        pytest.skip(f"CRL fetal atlas not found at {ATLAS_DIR}")
    d = tmp_path_factory.mktemp(name)
    cfg = json.loads(TRAIN_CONFIG.read_text())["model"]
    cfg.update(overrides)
    (d / "cfg.json").write_text(json.dumps(cfg))
    out = d / f"{name}.dpmt"
    r = subprocess.run([sys.executable, str(CONVERTER), "--random-init", str(d / "cfg.json"), "-o", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def dev_model(tmp_path_factory):
    return random_model(tmp_path_factory, "dev")


@pytest.fixture(scope="module")
def mask_model(tmp_path_factory):
    """Marked (by its file) as trained for mask centring, with a residual decoder."""
    return random_model(tmp_path_factory, "mask", centring="slice_mask", decoder_residual=True)


def run_main(args, capsys):
    rc = ev.main([str(a) for a in args])
    return rc, capsys.readouterr().err


def test_quick_run_through_engine(dev_model, tmp_path, capsys):
    out = tmp_path / "eval"
    rc, err = run_main(["--model", dev_model, "--out", out, "--quick", "--weeks", 26, 36], capsys)
    assert rc == 0, err
    assert "10/10 sequences" in err and "wall time" in err
    for f in ("metrics.json", "report.md", "error_per_timestep.png", "trajectory.png", "sequences.csv"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    m = json.loads((out / "metrics.json").read_text())
    for k in REQUIRED_KEYS:
        assert k in m, k
    assert m["n_sequences"] == 10 and m["config"]["weeks"] == [26]
    assert set(m["per_speed"]) == {"4", "5", "6", "7", "8"} and set(m["per_week"]) == {"26"}
    assert len(m["per_timestep"]["model_deg"]) == 20
    assert set(m["lost_slice_probe"]) == {"none"} | {str(p) for p in range(1, 11)}
    assert m["model"]["input_size"] == 64
    for k in REQUIRED_KEYS[:11]:
        assert np.isfinite(m[k]) and m[k] >= 0, k
    # the timestep means agree with the headline numbers
    pt = m["per_timestep"]
    assert np.mean(pt["model_deg"][:10]) == pytest.approx(m["est_deg"])
    assert pt["model_deg"][10] == pytest.approx(m["osp_deg"])
    assert np.mean(pt["zero_velocity_deg"][10:]) == pytest.approx(m["zero_velocity_msp_deg"])
    # the probe's "none" row is the main set's first sequence of each speed
    rows = (out / "sequences.csv").read_text().splitlines()[1:]
    first = [r.split(",") for r in rows if r.split(",")[2] == "0"]
    assert len(first) == 5
    assert m["lost_slice_probe"]["none"]["est_deg"] == pytest.approx(
        np.mean([float(r[3]) for r in first]), abs=1e-3)
    report = (out / "report.md").read_text()
    for word in ("Targets", "Per speed", "Per week", "Lost-slice probe", "Baselines", "zero velocity"):
        assert word in report
    assert "met" in report
    # the estimates came from the C engine: rerun the example sequence through engine.Model
    from dpmt_ref import engine
    from dpmt_ref.preprocess import whiten_stack
    ex = m["example_sequence"]
    k = int(ex["group"])
    raw, truth = ev.draw_batch(sim.atlas_volume(ex["week"]),
                               [ev.SequenceSpec(ex["week"], ex["group"], ex["index"], tuple(ex["seed"]), k)],
                               size=64)
    est, pred = engine.Model(str(dev_model)).run_window(whiten_stack(raw[0]), 10)
    np.testing.assert_allclose(est, ex["est"], atol=1e-6)
    np.testing.assert_allclose(pred, ex["pred"], atol=1e-6)
    np.testing.assert_allclose(truth[0], ex["truth"], atol=1e-6)
    # reproducible: the same seed gives the same numbers
    rc, err = run_main(["--model", dev_model, "--out", tmp_path / "again", "--quick",
                        "--probe-per-speed", 0], capsys)
    assert rc == 0, err
    m2 = json.loads((tmp_path / "again" / "metrics.json").read_text())
    assert m2["est_deg"] == m["est_deg"] and m2["msp_deg"] == m["msp_deg"]
    assert m2["lost_slice_probe"] == {}


def test_linear_predictor_is_fitted_and_beats_zero_velocity():
    lin = ev.LinearPredictor(trajectories=600, seed=1)
    assert lin.A.shape == (10, 10) and lin.Az.shape == (10, 10)
    # the z ramp of a fixed slice plan is extrapolated exactly (the rotation map is fitted to
    # spline motion, which turns back: it is not a constant-velocity extrapolator)
    t = np.arange(20)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    from dpmt_ref.geometry import euler_to_matrix
    R0 = euler_to_matrix(np.array([20.0, -10.0, 35.0]))
    poses = np.empty((20, 4))
    poses[:, :3] = matrix_to_rotvec(rotvec_to_matrix(np.outer(t * np.radians(1.5), axis)) @ R0)
    poses[:, 3] = 40 + 5 * t
    pred = lin.predict(poses[:10])
    np.testing.assert_allclose(pred[:, 3], poses[10:, 3], atol=1e-6)
    # on held-out simulated motion it beats holding the last pose
    rng = np.random.default_rng(99)
    e_l, e_z = [], []
    for _ in range(50):
        R, _ = sim.synthetic_motion(rng, 20)
        p = np.zeros((20, 4))
        p[:, :3] = matrix_to_rotvec(R)
        e_l.append(ev.rotation_error_deg(lin.predict(p[:10]), p[10:]).mean())
        e_z.append(ev.rotation_error_deg(ev.zero_velocity_forecast(p[:10], 10), p[10:]).mean())
    assert np.mean(e_l) < 0.9 * np.mean(e_z), (np.mean(e_l), np.mean(e_z))   # measured 0.75-0.8
    with pytest.raises(ValueError, match="past poses"):
        lin.predict(poses[:5])


def test_mask_model_evaluation_and_physical_input(mask_model, tmp_path, capsys):
    """A slice_mask model is evaluated on mask-centred canvases; --input-pixel-mm pushes physical
    slices with their masks through the engine's preprocessing; the lin_* keys are there."""
    out = tmp_path / "eval"
    rc, err = run_main(["--model", mask_model, "--out", out, "--quick", "--weeks", 26,
                        "--probe-per-speed", 0], capsys)
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["config"]["centring"] == "slice_mask"
    for k in ("lin_osp_deg", "lin_msp_deg", "lin_truth_msp_deg", "msp_zero_velocity_fraction"):
        assert np.isfinite(m[k]), k
    assert m["lin_truth_msp_deg"] < m["baselines_on_truth"]["zero_velocity_msp_deg"]
    rc, err = run_main(["--model", mask_model, "--out", tmp_path / "fine", "--quick", "--weeks", 26,
                        "--probe-per-speed", 0, "--input-pixel-mm", 1.0], capsys)
    assert rc == 0, err
    m1 = json.loads((tmp_path / "fine" / "metrics.json").read_text())
    assert m1["config"]["input_pixel_mm"] == 1.0 and m1["n_sequences"] == m["n_sequences"]
    rc, err = run_main(["--model", mask_model, "--out", tmp_path / "bad", "--quick",
                        "--input-pixel-mm", 0], capsys)
    assert rc != 0 and "--input-pixel-mm" in err


def write_trajectory(path, n=60):
    t = np.arange(n)
    r = np.column_stack([0.05 * np.sin(t / 4.0), 0.08 * np.sin(t / 6.0 + 1), 0.03 * np.cos(t / 5.0)])
    with open(path, "w") as f:
        f.write("t,rx,ry,rz,extra\n")
        for i in range(n):
            f.write(f"{i * 1.5},{r[i, 0]:.6f},{r[i, 1]:.6f},{r[i, 2]:.6f},0\n")


def test_trajectories_mode(dev_model, tmp_path, capsys):
    tdir = tmp_path / "traj"
    tdir.mkdir()
    write_trajectory(tdir / "volunteer_a.csv")
    write_trajectory(tdir / "volunteer_b.csv", n=25)
    out = tmp_path / "eval"
    rc, err = run_main(["--model", dev_model, "--out", out, "--quick", "--trajectories", tdir,
                        "--amplitude", 0.5], capsys)
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    for k in REQUIRED_KEYS:
        assert k in m, k
    assert m["config"]["mode"] == "recorded" and m["config"]["amplitude"] == 0.5
    assert set(m["per_speed"]) == {"volunteer_a.csv", "volunteer_b.csv"}
    assert m["n_sequences"] == 4
    assert (out / "trajectory.png").is_file() and (out / "error_per_timestep.png").is_file()
    assert "Per trajectory file" in (out / "report.md").read_text()


def test_clear_errors(dev_model, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        (["--trajectories", empty], "no *.csv"),
        (["--atlas-dir", empty], "atlas week"),
        (["--amplitude", 2.0], "--trajectories"),
    ]
    short = tmp_path / "short"
    short.mkdir()
    write_trajectory(short / "s.csv", n=12)
    cases.append((["--trajectories", short], "needs at least 20"))
    for extra, text in cases:
        rc, err = run_main(["--model", dev_model, "--out", tmp_path / "o", "--quick"] + extra, capsys)
        lines = err.strip().splitlines()
        assert rc == 1 and len(lines) == 1 and lines[0].startswith("dpmt-evaluate: error:"), (extra, err)
        assert text in lines[0], (extra, err)


def test_recorded_motion_file_is_converted_and_scaled(tmp_path):
    from dpmt_ref import recorded_motion as rm
    rng = np.random.default_rng(0)
    par = np.column_stack([0.004 * np.sin(np.arange(40) / 5.0)[:, None] * [1, -0.5, 0.3],
                           rng.normal(0, 0.1, (40, 3))])
    np.savetxt(tmp_path / "run.par", par)
    assert rm.main(["--out", str(tmp_path / "t"), "--movpar", str(tmp_path / "run.par")]) == 0
    tr = sim.load_trajectory(tmp_path / "t" / "mcflirt_peak30.csv")
    assert len(tr) == 40
    peak = np.degrees(np.linalg.norm(tr.rotvecs, axis=1)).max()
    assert peak == pytest.approx(30.0, rel=1e-6)
    r, p = tr.rotvecs[1:], par[1:, :3]    # row 0 has no rotation
    np.testing.assert_allclose(r / np.linalg.norm(r, axis=1, keepdims=True),
                               p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-6)
    (tmp_path / "short.par").write_text("0 0 0 0 0 0\n")
    assert rm.main(["--out", str(tmp_path / "t2"), "--movpar", str(tmp_path / "short.par")]) == 1


def test_a_shipped_report_is_not_replaced_without_force(tmp_path, monkeypatch):
    """--out defaults to out/eval/<model>; a folder under models/ with a report needs --force."""
    from dpmt_ref import evaluate as ev
    repo = Path(ev.__file__).resolve().parents[2]
    shipped = repo / "models" / "dpmt-fetal64m" / "eval"
    assert (shipped / "metrics.json").exists()
    before = (shipped / "metrics.json").read_bytes()
    rc = ev.main(["--model", str(repo / "models" / "dpmt-fetal64m" / "dpmt-fetal64m.dpmt"),
                  "--out", str(shipped), "--quick"])
    assert rc == 1 and (shipped / "metrics.json").read_bytes() == before
    args = ev.build_parser().parse_args(["--model", "x/m.dpmt"])
    assert ev._output_folder(args) == str(repo / "out" / "eval" / "m")


@pytest.mark.skipif(not LIB.exists(), reason="engine library not built (scripts/build.sh)")
@pytest.mark.skipif(not ATLAS_DIR.exists(), reason=f"the fetal atlas is not at {ATLAS_DIR}")
def test_streaming_eval_scores_every_prefix_through_the_engine(capsys):
    """dpmt_ref.streaming_eval: one-step error per number of slices seen (1 .. n), the full-window
    column equal to the main evaluation's one-step figure on the same acquisitions, and a table."""
    from dpmt_ref import streaming_eval as se
    model = REPO / "models" / "dpmt-fetal64m" / "dpmt-fetal64m.dpmt"
    r = se.prefix_errors(str(model), weeks=[26], per_speed=1, progress=False)
    assert r["n_sequences"] == len(ev.SPEEDS)
    assert len(r["osp_by_prefix_deg"]) == 10 and len(r["zero_velocity_by_prefix_deg"]) == 10
    assert all(0 <= v < 180 for v in r["osp_by_prefix_deg"])
    full = ev.evaluate(str(model), weeks=[26], per_speed=1, probe_per_speed=0, progress=False)
    assert abs(full.metrics["osp_deg"] - r["osp_by_prefix_deg"][-1]) < 0.01
