# SPDX-License-Identifier: Apache-2.0
"""The C engine against the PyTorch reference model on random weights (non-trivial batch-norm
statistics and PReLU slopes): every estimate and prediction within 1e-4. The network's z is
the slice offset plus 64 mm; the engine publishes the plain offset (`public`)."""
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(REPO, "weights_converter"))

import dpmt_convert  # noqa: E402
from dpmt_ref.model import DpmtNet, ModelConfig, randomize_for_test, small_config  # noqa: E402
from dpmt_ref.simulator import Z_OFFSET_MM  # noqa: E402

LIB = os.environ.get("DPMT_LIB", os.path.join(REPO, "build", "libdpmt.so"))
pytestmark = pytest.mark.skipif(not os.path.exists(LIB), reason=f"engine library {LIB} not built "
                                "(run scripts/build.sh)")

CONFIGS = {
    "paper": lambda: ModelConfig.paper(),
    "small": lambda: small_config(),
    # Keras-style asymmetric padding is the default; this one pads symmetrically (PyTorch),
    # with hard_sigmoid gates and the single-head variant.
    "small_torchpad_hard_single": lambda: small_config(padding_style="torch", gate_activation="hard_sigmoid",
                                                       head_variant="single", channels=(12, 8, 20, 16, 24),
                                                       hidden=40),
    "small_96px_keras": lambda: small_config(input_size=96, channels=(8, 8, 8, 16, 16, 32),
                                             kernels=(7, 3, 3, 3, 3, 3), strides=(2, 1, 1, 1, 1, 1),
                                             paddings=("same", "valid", "same", "same", "same", "same"),
                                             pools=(False, True, True, True, True, True), hidden=24),
    # A residual decoder (each prediction = its input + the heads' increment, no ReLU on z) on
    # a mask-centred model (the centring does not change run_window's inputs).
    "small_residual_mask": lambda: small_config(decoder_residual=True, centring="slice_mask"),
    # Layout corner cases of the direct kernels: a stride-1 first block (reads the canvas), an
    # unpooled direct block feeding another, a 5x5 stride-2 block after a pool (phase split
    # away from the canvas), odd channel counts, and a last block with too many pixels for the
    # channel-major kernel (no batched run_window).
    "odd_layouts": lambda: small_config(input_size=48, channels=(5, 7, 9, 11), kernels=(3, 3, 5, 3),
                                        strides=(1, 1, 2, 1), paddings=("same", "same", "same", "valid"),
                                        pools=(True, False, False, False), hidden=20),
    # A strided block whose phase split would be too sparse for the direct kernel (3 x 3 output,
    # 16 channels): it must run on its own shape and weights (channel-major), not the split's.
    "strided_small_output": lambda: small_config(input_size=24, channels=(8, 8, 16), kernels=(3, 3, 5),
                                                 strides=(1, 1, 2), paddings=("same", "same", "same"),
                                                 pools=(True, True, False), hidden=16),
}


def public(poses):
    """PyTorch's poses as the engine publishes them: z less the model's offset (64 mm)."""
    out = np.array(poses, np.float32, copy=True)
    out[..., 3] -= Z_OFFSET_MM
    return out


def make_model(tmp_path, name, seed=3):
    cfg = CONFIGS[name]()
    torch.manual_seed(seed)
    net = randomize_for_test(DpmtNet(cfg), seed)
    ck = tmp_path / f"{name}.pt"
    torch.save({"config": cfg.to_dict(), "model": net.state_dict()}, ck)
    out = tmp_path / f"{name}.dpmt"
    dpmt_convert.convert(str(ck), str(out))
    return net, out


@pytest.mark.parametrize("name", list(CONFIGS))
def test_engine_matches_pytorch(tmp_path, name):
    from dpmt_ref.engine import Model
    net, path = make_model(tmp_path, name)
    eng = Model(str(path))
    s = net.config.input_size
    rng = np.random.default_rng(5)
    worst = 0.0
    for n in (1, 5, 10):
        for lost in ([None] if n == 1 else [int(rng.integers(0, n))]) + ([0] if n == 1 else []):
            x = rng.standard_normal((n, s, s)).astype(np.float32)
            if lost is not None:
                x[lost] = 0.0
            for m in (1, 10, 15):
                with torch.no_grad():
                    est_t, pred_t = net(torch.from_numpy(x)[None], horizon=m)
                est_e, pred_e = eng.run_window(x, m)
                err_e = np.abs(est_e - public(est_t[0].numpy())).max()
                err_p = np.abs(pred_e - public(pred_t[0].numpy())).max()
                assert err_e <= 1e-4, f"{name} n={n} m={m} lost={lost}: estimate error {err_e}"
                assert err_p <= 1e-4, f"{name} n={n} m={m} lost={lost}: prediction error {err_p}"
                worst = max(worst, err_e, err_p)
    # The outputs are not trivially constant (the comparison would then prove little).
    assert np.ptp(est_e[:, :3]) > 1e-3
    print(f"{name}: worst max-abs error {worst:.2e}")


@pytest.mark.parametrize("name", [n for n in CONFIGS if n != "paper"])
def test_bf16_close_to_fp32_and_two_threads_exact(tmp_path, name):
    """bf16 (all kernel layouts, odd channel counts included) stays near fp32 on random weights,
    and 2 threads reproduce 1 thread bit for bit."""
    from dpmt_ref.engine import Model
    net, path = make_model(tmp_path, name)
    eng = Model(str(path))
    try:
        with eng.session(10, 10, precision="bf16") as _:
            pass
    except Exception as e:  # no AVX512-BF16 here
        pytest.skip(f"bf16 unavailable: {e}")
    s = net.config.input_size
    x = np.random.default_rng(9).standard_normal((10, s, s)).astype(np.float32)
    est32, pred32 = eng.run_window(x, 10)
    outs = []
    for threads in (1, 2):
        with eng.session(10, 10, threads=threads, precision="bf16") as sess:
            outs.append(sess.run_window(x, 10))
    for a, b in zip(outs[0], outs[1]):
        assert np.array_equal(a, b), f"{name}: bf16 with 2 threads differs from 1 thread"
    err = max(np.abs(outs[0][0] - est32).max(), np.abs(outs[0][1] - pred32).max())
    assert 0.0 < err < 0.1, f"{name}: bf16 vs fp32 max error {err}"


def test_streaming_session_matches_pytorch(tmp_path):
    """Raw slices pushed one by one (with whitening in the engine) equal PyTorch on the
    whitened window."""
    from dpmt_ref.engine import Model
    from dpmt_ref.preprocess import whiten_stack
    net, path = make_model(tmp_path, "small")
    eng = Model(str(path))
    s = net.config.input_size
    rng = np.random.default_rng(8)
    raw = (rng.random((14, s, s)) * 200).astype(np.float32)
    raw[4] = 0.0
    with eng.session(10, 10) as sess:
        for t in range(14):
            r = sess.push(raw[t], spacing_mm=(128 / s, 128 / s))
            est, pred = r.estimates, r.predictions
            win = raw[max(0, t - 9):t + 1]
            with torch.no_grad():
                et, pt = net(torch.from_numpy(whiten_stack(win))[None], horizon=10)
            assert np.abs(est - public(et[0].numpy())).max() <= 1e-4
            assert np.abs(pred - public(pt[0].numpy())).max() <= 1e-4
            if t % 3 == 0:
                sess.advance()


def test_converter_names_shape_problems(tmp_path):
    cfg = small_config()
    sd = DpmtNet(cfg).state_dict()
    sd["cnn.1.conv.weight"] = torch.zeros(9, 8, 3, 3)
    del sd["dec_heads.pos_z.bias"]
    sd["extra.weight"] = torch.zeros(3)
    with pytest.raises(dpmt_convert.ConversionError) as e:
        dpmt_convert.check_state_dict(sd, cfg)
    msg = str(e.value)
    assert "tensor 'cnn.1.conv.weight' has shape [9, 8, 3, 3], the architecture needs [8, 8, 3, 3]" in msg
    assert "missing tensor 'dec_heads.pos_z.bias'" in msg
    assert "unexpected tensor 'extra.weight'" in msg


def test_converter_cli_errors(tmp_path):
    conv = [sys.executable, os.path.join(REPO, "weights_converter", "dpmt_convert.py")]
    sd_path = tmp_path / "plain.pt"
    torch.save(DpmtNet(small_config()).state_dict(), sd_path)
    r = subprocess.run(conv + [str(sd_path), "-o", str(tmp_path / "x.dpmt")], capture_output=True, text=True)
    assert r.returncode == 1 and "--config" in r.stderr
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    r = subprocess.run(conv + [str(tmp_path / "junk.pt"), "-o", str(tmp_path / "y.dpmt")], capture_output=True, text=True)
    assert r.returncode == 1 and "cannot be read" in r.stderr
    assert not (tmp_path / "y.dpmt").exists()
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(small_config().to_json())
    r = subprocess.run(conv + [str(sd_path), "--config", str(cfg_path), "-o", str(tmp_path / "z.dpmt")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "z.dpmt").stat().st_size > 1000


def test_streaming_masked_pushes_match_pytorch_on_reference_canvases(tmp_path):
    """Mask-centred model, residual decoder: physical slices (1 mm, off-centre brains) pushed
    with their masks equal PyTorch on the reference preprocessing of the same slices."""
    from dpmt_ref.engine import Model
    from dpmt_ref.preprocess import preprocess_slice
    net, path = make_model(tmp_path, "small_residual_mask")
    eng = Model(str(path))
    s = net.config.input_size
    rng = np.random.default_rng(11)
    n_px = 150
    u = (np.arange(n_px) + 0.5 - n_px / 2)
    raws, masks = [], []
    for t in range(12):
        ca, cb = rng.uniform(-20, 20, 2)
        r = np.hypot(u[:, None] - ca, u[None, :] - cb)
        masks.append(r < 35 + t)
        raws.append(((100 + 50 * np.sin(u[:, None] / 5 + t)) * (r < 45) + rng.random((n_px, n_px))).astype(np.float32))
    masks[3] = np.zeros_like(masks[3])     # a lost slice (empty mask)
    canv = np.stack([preprocess_slice(raws[t], 1.0, s, mask=masks[t], centring="slice_mask")[0]
                     for t in range(12)])
    with eng.session(10, 6) as sess:
        for t in range(12):
            r = sess.push(raws[t], (1.0, 1.0), mask=masks[t])
            est, pred = r.estimates, r.predictions
            with torch.no_grad():
                et, pt = net(torch.from_numpy(canv[max(0, t - 9):t + 1])[None], horizon=6)
            assert np.abs(est - public(et[0].numpy())).max() <= 1e-4, t
            assert np.abs(pred - public(pt[0].numpy())).max() <= 1e-4, t
            sess.advance()
