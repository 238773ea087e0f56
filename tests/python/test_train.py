# SPDX-License-Identifier: Apache-2.0
"""Trainer: config validation (held-out weeks refused), progress, resumable checkpoints."""
import json

import pytest
import torch

from conftest import ATLAS_DIR
from dpmt_ref import train

TINY = {"model": {"input_size": 32, "channels": [4, 4, 8, 8], "kernels": [7, 3, 3, 3],
                  "strides": [2, 1, 1, 1], "paddings": ["same", "valid", "same", "same"],
                  "pools": [False, True, True, True], "hidden": 8},
        "train": {"total_sequences": 32, "batch": 8, "log_every": 1, "val_every_sequences": 16,
                  "val_sequences": 4, "threads": 1, "weeks": [30], "val_weeks": [24]}}


def write(tmp_path, cfg):
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(cfg))
    return str(p)


@pytest.mark.parametrize("key,weeks", [("weeks", [29, 36]), ("val_weeks", [27])])
def test_held_out_weeks_are_refused(tmp_path, key, weeks):
    cfg = json.loads(json.dumps(TINY))
    cfg["train"][key] = weeks
    with pytest.raises(ValueError, match="held out"):
        train.load_config(write(tmp_path, cfg))


def test_unknown_keys_are_refused(tmp_path):
    cfg = json.loads(json.dumps(TINY))
    cfg["train"]["learning_rate"] = 1
    with pytest.raises(ValueError, match="unknown train keys"):
        train.load_config(write(tmp_path, cfg))


def test_curriculum_widens_to_the_protocol():
    t = dict(train.DEFAULTS)
    assert train.curriculum(t, 0.0) == (20.0, 4)
    assert train.curriculum(t, 1.0) == (60.0, 8)
    assert train.lr_at(t, 0) == pytest.approx(1e-3)
    assert train.lr_at(t, t["total_sequences"]) == pytest.approx(1e-5)
    # a restart runs a new cosine from restart_at to the (larger) total
    r = dict(t, restart_at=t["total_sequences"], total_sequences=2 * t["total_sequences"])
    assert train.lr_at(r, r["restart_at"]) == pytest.approx(1e-3)
    assert train.lr_at(r, r["total_sequences"]) == pytest.approx(1e-5)
    # a restart may start lower than the first phase's peak
    q = dict(r, restart_lr=4e-4)
    assert train.lr_at(q, q["restart_at"]) == pytest.approx(4e-4)
    assert train.lr_at(q, q["total_sequences"]) == pytest.approx(1e-5)
    # before the restart: the first phase, a cosine from lr that reaches lr_min at restart_at
    assert train.lr_at(q, 0) == pytest.approx(1e-3)
    assert train.lr_at(q, q["restart_at"] // 2) == pytest.approx(0.5 * (1e-3 + 1e-5))
    # a run restarted twice keeps its earlier restart in `restarts`; each phase has its own
    # cosine, and the earlier one may have been cut short (until beyond the next restart)
    n = t["total_sequences"]
    m = dict(t, restarts=[{"at": n, "lr": 5e-4, "until": 3 * n}], restart_at=2 * n,
             restart_lr=3e-4, total_sequences=4 * n)
    assert train.lr_at(m, n) == pytest.approx(5e-4)
    assert train.lr_at(m, 2 * n - 1) == pytest.approx(1e-5 + 0.5 * (5e-4 - 1e-5) * 1.0, rel=1e-3)
    assert train.lr_at(m, 2 * n) == pytest.approx(3e-4)
    assert train.lr_at(m, 4 * n) == pytest.approx(1e-5)
    with pytest.raises(ValueError, match="does not follow"):
        train.lr_at(dict(m, restart_at=n), 2 * n)
    with pytest.raises(ValueError, match="restart_at must name the latest"):
        train.lr_at(dict(m, restart_at=0), 0)


def test_geodesic_from_switches_the_rotation_loss(tmp_path):
    t = dict(train.DEFAULTS, geodesic_from=1000)
    assert train.rot_loss_at(t, 999) == "mse"
    assert train.rot_loss_at(t, 1000) == "geodesic"
    assert train.rot_loss_at(dict(train.DEFAULTS), 10 ** 9) == "mse"
    assert train.rot_loss_at(dict(train.DEFAULTS, rot_loss="geodesic"), 0) == "geodesic"
    cfg = json.loads(json.dumps(TINY))
    cfg["train"]["geodesic_from"] = -5
    with pytest.raises(ValueError, match="geodesic_from"):
        train.load_config(write(tmp_path, cfg))
    # the two losses agree for small angles and differ for large ones
    a = torch.tensor([[0.01, -0.02, 0.015]])
    b = torch.tensor([[0.0, 0.0, 0.0]])
    assert float(train.rotation_loss(a, b, "geodesic")) == pytest.approx(float(train.rotation_loss(a, b, "mse")), rel=1e-3)
    big = torch.tensor([[2.5, 0.0, 0.0]])
    assert float(train.rotation_loss(big, b, "geodesic")) < 0.8 * float(train.rotation_loss(big, b, "mse"))


@pytest.mark.skipif(not ATLAS_DIR.exists(), reason=f"fetal atlas not found at {ATLAS_DIR}")
def test_train_resumes_from_checkpoint(tmp_path, capsys):
    cfg = write(tmp_path, TINY)
    out = tmp_path / "run"
    train.run(cfg, str(out), max_minutes=0.0)  # stops at once, still checkpoints
    ck = torch.load(out / "checkpoint.pt")
    assert ck["state"]["seen"] == 0
    assert train.run(cfg, str(out), None) == 0
    ck = torch.load(out / "checkpoint.pt")
    assert ck["state"]["seen"] == 32
    assert ck["state"]["history"], "validation ran"
    printed = capsys.readouterr().out
    assert "resumed at 0 sequences" in printed and "validation" in printed
    # A finished run resumed again does nothing more.
    assert train.run(cfg, str(out), None) == 0
    assert torch.load(out / "checkpoint.pt")["state"]["seen"] == 32
    # A shipped run (checkpoint.pt + training_log.jsonl) continued in a fresh run directory
    # keeps its whole log.
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    (shipped / "checkpoint.pt").write_bytes((out / "checkpoint.pt").read_bytes())
    (shipped / "training_log.jsonl").write_bytes((out / "log.jsonl").read_bytes())
    before = (out / "log.jsonl").read_text().splitlines()
    assert train.main(["--config", cfg, "--out", str(tmp_path / "fresh"), "--resume-from",
                       str(shipped / "checkpoint.pt")]) == 0
    assert (tmp_path / "fresh" / "log.jsonl").read_text().splitlines()[:len(before)] == before


def test_augment_intensity_keeps_the_background_zero():
    import numpy as np
    rng = np.random.default_rng(0)
    t = dict(train.DEFAULTS, aug_gamma=0.3, aug_bias=0.2, aug_remap=1.0, aug_noise=0.05)
    img = np.zeros((3, 16, 16), np.float32)
    mask = np.zeros((3, 16, 16), bool)
    mask[:, 4:12, 4:12] = True
    img[mask] = rng.uniform(10, 100, mask.sum())
    out = train.augment_intensity(img, mask, rng, t, 16)
    assert out.dtype == np.float32 and np.all(np.isfinite(out))
    assert not out[~mask].any() and out[mask].std() > 0
    assert not train.augment_intensity(np.zeros_like(img), mask, rng, t, 16).any()


def test_slow_motion_fraction_slows_training_motion_only(phantom_volume, tmp_path):
    """slow_motion_fraction 1: every training sequence draws its spline range in +-30 u; the
    mean rotation change per timestep drops. Validation batches (augment off) keep the full
    range, so they are the same with or without it."""
    import numpy as np
    from dpmt_ref.geometry import rotvec_geodesic_deg
    t = dict(train.DEFAULTS)

    def step_deg(frac, augment, seed=5):
        rng = np.random.default_rng(seed)
        _, poses, _ = train.make_batch([phantom_volume], rng, 24, 16, dict(t, slow_motion_fraction=frac), 60.0, 8,
                                       "slice_mask", augment=augment)
        return float(rotvec_geodesic_deg(poses[:, 1:, :3], poses[:, :-1, :3]).mean()), poses

    fast, _ = step_deg(0.0, True)
    slow, _ = step_deg(1.0, True)
    assert slow < 0.7 * fast, (slow, fast)
    _, v0 = step_deg(0.0, False)
    _, v1 = step_deg(1.0, False)
    np.testing.assert_array_equal(v0, v1)
    with pytest.raises(ValueError, match="slow_motion_fraction"):
        train.load_config(write(tmp_path, {"model": TINY["model"], "train": {"slow_motion_fraction": 1.5}}))


@pytest.mark.skipif(not ATLAS_DIR.exists(), reason=f"fetal atlas not found at {ATLAS_DIR}")
def test_recipe_options_and_signal_stop(tmp_path, capsys):
    """bf16 autocast, the auxiliary per-slice loss, augmentation, mask centring and a residual
    decoder train; SIGTERM stops the run with a checkpoint that resumes."""
    import os
    import signal
    import threading
    cfg = json.loads(json.dumps(TINY))
    cfg["model"].update(centring="slice_mask", decoder_residual=True)
    cfg["train"].update(amp_bf16=True, aux_loss_weight=0.5, aug_scale=0.1, aug_gamma=0.2,
                        aug_bias=0.1, aug_remap=0.5, aug_noise=0.02, total_sequences=100000)
    path = write(tmp_path, cfg)
    out = tmp_path / "run"
    import time

    def stop_after_first_log():
        log = out / "log.jsonl"
        t0 = time.time()
        while time.time() - t0 < 50 and not (log.exists() and log.stat().st_size > 0):
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)
    killer = threading.Thread(target=stop_after_first_log, daemon=True)
    killer.start()
    rc = train.run(path, str(out), max_minutes=1.0)
    killer.join()
    assert rc == 3   # stopped before the end of the schedule
    printed = capsys.readouterr().out
    if train.cpu_has_avx512_bf16():
        assert "centring slice_mask, decoder residual, bf16 autocast on, aux loss 0.5" in printed
    else:  # no native bf16: autocast would only slow training down, so the trainer says so and runs fp32
        assert "amp_bf16 is set but this CPU has no AVX512-BF16" in printed
        assert "centring slice_mask, decoder residual, bf16 autocast off, aux loss 0.5" in printed
    ck = torch.load(out / "checkpoint.pt")
    assert ck["aux_head"] is not None and ck["state"]["seen"] > 0
    assert "signal" in printed
    # the converter takes the checkpoint (the aux head is not part of the model file)
    import subprocess
    import sys
    from conftest import REPO
    r = subprocess.run([sys.executable, str(REPO / "weights_converter" / "dpmt_convert.py"),
                        str(out / "checkpoint.pt"), "-o", str(tmp_path / "m.dpmt")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_geodesic_rotation_loss_matches_the_angle():
    import numpy as np
    from dpmt_ref.geometry import rotvec_geodesic_deg
    rng = np.random.default_rng(1)
    a = rng.normal(0, 1.0, (50, 3))
    b = a + rng.normal(0, 0.2, (50, 3))
    theta = np.radians(rotvec_geodesic_deg(a, b))
    got = train.rotation_loss(torch.tensor(a), torch.tensor(b), "geodesic").numpy()
    np.testing.assert_allclose(got, 4 * np.sin(theta / 2) ** 2 / 3, rtol=1e-6, atol=1e-9)
    # identical rotations (including the identity, where the series is used): zero, with finite gradients
    x = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    loss = train.rotation_loss(x, torch.zeros(2, 3, dtype=torch.float64), "geodesic").sum()
    loss.backward()
    assert float(loss) == 0.0 and torch.isfinite(x.grad).all()
    # the same rotation written as r and as r - 2 pi r/|r| is no error at all
    r = torch.tensor([[0.0, 0.0, 3.0]], dtype=torch.float64)
    r2 = r - 2 * np.pi * r / r.norm()
    assert float(train.rotation_loss(r, r2, "geodesic")) == pytest.approx(0.0, abs=1e-12)


def test_prefix_predictions_are_what_a_stream_predicts():
    """forward_prefixes row t equals forward on the first t + 1 slices (what a streaming session
    predicts after slice t), and its last row equals forward on the whole window."""
    from dpmt_ref.model import DpmtNet, small_config, randomize_for_test
    net = randomize_for_test(DpmtNet(small_config(input_size=32, channels=(4, 4, 8, 8), kernels=(7, 3, 3, 3),
                                                  strides=(2, 1, 1, 1), paddings=("same", "valid", "same", "same"),
                                                  pools=(False, True, True, True), hidden=8, decoder_residual=True)))
    x = torch.randn(2, 5, 32, 32)
    with torch.no_grad():
        est, pred = net.forward_prefixes(x, horizon=3)
        assert pred.shape == (2, 5, 3, 4)
        for t in range(5):
            e, p = net(x[:, :t + 1], horizon=3)
            torch.testing.assert_close(p, pred[:, t], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(e, est[:, :t + 1], rtol=1e-5, atol=1e-5)


def test_prefix_loss_trains_and_reports_one_step_by_prefix(tmp_path, capsys):
    cfg = json.loads(json.dumps(TINY))
    cfg["train"].update(prefix_loss=True, prefix_full_weight=2.0)
    out = tmp_path / "run"
    assert train.run(write(tmp_path, cfg), str(out), None) == 0
    hist = torch.load(out / "checkpoint.pt")["state"]["history"]
    assert hist and len(hist[-1]["osp_prefix_deg"]) == 10
    assert "one-step by slices seen 1..10" in capsys.readouterr().out


def test_prefix_targets_and_loss():
    poses = torch.arange(2 * 6 * 4, dtype=torch.float32).reshape(2, 6, 4)
    tgt = train.prefix_targets(poses, 3, 3)
    assert tgt.shape == (2, 3, 3, 4)
    assert torch.equal(tgt[:, 0], poses[:, 1:4]) and torch.equal(tgt[:, 2], poses[:, 3:6])
    w = torch.ones(2)
    assert float(train.prefix_pose_loss(tgt, tgt, 10.0, w, "mse", 1.0)) == 0.0
    # an error in the full window's prediction only counts full_weight / (n - 1 + full_weight)
    bad = tgt.clone()
    bad[:, -1, :, 3] += 10.0
    l1 = float(train.prefix_pose_loss(bad, tgt, 10.0, w, "mse", 1.0))
    l3 = float(train.prefix_pose_loss(bad, tgt, 10.0, w, "mse", 3.0))
    assert abs(l1 - 1.0 / 3.0) < 1e-6 and abs(l3 - 3.0 / 5.0) < 1e-6


# ------------------------------------------------------------------ training on your own data
def own_volume(tmp_path, name, phantom, scale=1.0, mask_fn=None, affine_fn=None):
    """A phantom 'reconstruction' of our own and its mask as NIfTI files (not the atlas)."""
    import nibabel as nib
    import numpy as np
    data, A, mask = phantom
    A = A.copy()
    A[:3, :3] *= scale
    if affine_fn:
        A = affine_fn(A)
    img, msk = tmp_path / f"{name}.nii.gz", tmp_path / f"{name}_mask.nii.gz"
    nib.save(nib.Nifti1Image(data, A), str(img))
    m = mask_fn(mask) if mask_fn else mask
    nib.save(nib.Nifti1Image(m.astype(np.uint8), A), str(msk))
    return str(img), str(msk)


def test_training_on_volumes_of_your_own(tmp_path, capsys, phantom):
    """A run on volumes the test made (config paths relative to the config's folder, and the
    --volume flags), then conversion and an evaluation on a held-out volume of our own."""
    import subprocess
    import sys
    from conftest import REPO
    a = own_volume(tmp_path, "subject_a", phantom)
    b = own_volume(tmp_path, "subject_b", phantom, scale=0.9)
    held = own_volume(tmp_path, "subject_c", phantom, scale=1.1)
    cfg = json.loads(json.dumps(TINY))
    del cfg["train"]["weeks"], cfg["train"]["val_weeks"]
    cfg["train"]["volumes"] = [{"image": "subject_a.nii.gz", "mask": "subject_a_mask.nii.gz"}]
    cfg["train"]["val_volumes"] = [{"image": "subject_b.nii.gz", "mask": "subject_b_mask.nii.gz"}]
    path = write(tmp_path, cfg)
    assert train.run(path, str(tmp_path / "run"), None) == 0
    printed = capsys.readouterr().out
    assert "1 volumes of your own (validation 1)" in printed and "atlas" not in printed
    assert "validation (1 volumes of your own)" in printed
    ck = torch.load(tmp_path / "run" / "checkpoint.pt")
    assert ck["state"]["seen"] == 32 and ck["state"]["history"]
    # the same from flags, replacing the config's lists
    assert train.main(["--config", path, "--out", str(tmp_path / "run2"), "--volume", *b, "--val-volume", *a]) == 0
    assert torch.load(tmp_path / "run2" / "checkpoint.pt")["training_config"]["train"]["volumes"][0]["image"] == b[0]
    # conversion, then the evaluation on the held-out volume
    model = tmp_path / "own.dpmt"
    r = subprocess.run([sys.executable, str(REPO / "weights_converter" / "dpmt_convert.py"),
                        str(tmp_path / "run" / "checkpoint.pt"), "-o", str(model)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "dpmt_ref.evaluate", "--model", str(model), "--out", str(tmp_path / "ev"),
                        "--volume", *held, "--ridge-volume", *b, "--quick"],
                       capture_output=True, text=True, cwd=REPO / "reference")
    assert r.returncode == 0, r.stderr
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics["own_volumes"] == {"1000": "subject_c.nii.gz", "2000": "subject_b.nii.gz"}
    assert metrics["n_sequences"] > 0 and "ridge_msp_deg" in metrics


def test_own_volumes_are_checked_with_clear_errors(tmp_path, phantom):
    import numpy as np
    from dpmt_ref.own_volumes import VolumeError, load_volume
    good = own_volume(tmp_path, "good", phantom)
    assert load_volume(*good).mask_voxels > 0
    with pytest.raises(VolumeError, match="no such file"):
        load_volume(good[0], str(tmp_path / "missing.nii.gz"))
    with pytest.raises(VolumeError, match="voxel sides .* metres"):
        load_volume(*own_volume(tmp_path, "metres", phantom, scale=0.001))
    with pytest.raises(VolumeError, match="sheared"):
        def shear(A):
            A[0, 1] += 0.5
            return A
        load_volume(*own_volume(tmp_path, "shear", phantom, affine_fn=shear))
    with pytest.raises(VolumeError, match="empty"):
        load_volume(*own_volume(tmp_path, "empty", phantom, mask_fn=lambda m: np.zeros_like(m)))
    with pytest.raises(VolumeError, match="brain spans"):
        def speck(m):
            out = np.zeros_like(m)
            out[40:42, 40:42, 40:42] = True
            return out
        load_volume(*own_volume(tmp_path, "speck", phantom, mask_fn=speck))
    import nibabel as nib
    img = nib.load(good[0])
    other = tmp_path / "other_grid_mask.nii.gz"
    A2 = img.affine.copy()
    A2[:3, 3] += 5.0
    nib.save(nib.Nifti1Image(np.asanyarray(nib.load(good[1]).dataobj), A2), str(other))
    with pytest.raises(VolumeError, match="not the same grid"):
        load_volume(good[0], str(other))
    small = tmp_path / "small_mask.nii.gz"
    nib.save(nib.Nifti1Image(np.ones((4, 4, 4), np.uint8), img.affine), str(small))
    with pytest.raises(VolumeError, match="shape"):
        load_volume(good[0], str(small))
    unoriented = tmp_path / "unoriented.nii.gz"
    u = nib.Nifti1Image(np.asanyarray(img.dataobj), img.affine)
    u.set_sform(None, code=0)
    u.set_qform(None, code=0)
    nib.save(u, str(unoriented))
    with pytest.raises(VolumeError, match="no orientation"):
        load_volume(str(unoriented), good[1])


def test_own_volume_config_mistakes_are_refused(tmp_path):
    cfg = json.loads(json.dumps(TINY))
    cfg["train"]["volumes"] = [{"image": "a.nii.gz", "mask": "a_mask.nii.gz"}]
    cfg["train"]["val_volumes"] = [{"image": "b.nii.gz", "mask": "b_mask.nii.gz"}]
    with pytest.raises(ValueError, match="replaces the atlas weeks; remove train.weeks, train.val_weeks"):
        train.load_config(write(tmp_path, cfg))
    del cfg["train"]["weeks"], cfg["train"]["val_weeks"]
    del cfg["train"]["val_volumes"]
    with pytest.raises(ValueError, match="needs train.val_volumes"):
        train.load_config(write(tmp_path, cfg))
    cfg["train"]["volumes"] = []
    with pytest.raises(ValueError, match="non-empty list"):
        train.load_config(write(tmp_path, cfg))


def test_weight_average_is_validated_kept_and_converted(tmp_path, capsys):
    """ema_decay: the average differs from the training weights, lags them by the decay, survives
    a resume, is what validation scores, and is what the converter ships."""
    import sys
    from conftest import REPO
    cfg = json.loads(json.dumps(TINY))
    cfg["train"].update(ema_decay=0.5, total_sequences=64)
    path = write(tmp_path, cfg)
    out = tmp_path / "run"
    train.run(path, str(out), max_minutes=0.0)
    ck0 = torch.load(out / "checkpoint.pt")
    assert all(torch.equal(ck0["ema_model"][k], v) for k, v in ck0["model"].items()), "starts at the weights"
    assert train.run(path, str(out), None) == 0
    ck = torch.load(out / "checkpoint.pt")
    w, a = ck["model"], ck["ema_model"]
    moved = [k for k, v in w.items() if v.dtype.is_floating_point and not torch.allclose(v, a[k])]
    assert moved, "the average lags the training weights"
    assert all(v["weights"] == "ema" for v in ck["state"]["history"])
    assert "weight average (ema_decay 0.5)" in capsys.readouterr().out
    sys.path.insert(0, str(REPO / "weights_converter"))
    import dpmt_convert
    _, state, _ = dpmt_convert.read_checkpoint(str(out / "checkpoint.pt"), None)
    assert all(torch.equal(state[k], a[k]) for k in a)
    # Off (the default): no average is kept and the training weights are converted.
    out2 = tmp_path / "plain"
    assert train.run(write(tmp_path, TINY), str(out2), None) == 0
    assert torch.load(out2 / "checkpoint.pt")["ema_model"] is None
