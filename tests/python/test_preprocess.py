# SPDX-License-Identifier: Apache-2.0
"""The engine's slice preprocessing (mask centring, box-prefiltered resampling, whitening)
against the reference definition dpmt_ref.preprocess.preprocess_slice, and its errors."""
import os
import sys

import numpy as np
import pytest
import torch

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(REPO, "weights_converter"))

import dpmt_convert  # noqa: E402
from dpmt_ref.model import DpmtNet, randomize_for_test, small_config  # noqa: E402
from dpmt_ref.preprocess import preprocess_slice  # noqa: E402

LIB = os.environ.get("DPMT_LIB", os.path.join(REPO, "build", "libdpmt.so"))
pytestmark = pytest.mark.skipif(not os.path.exists(LIB), reason=f"engine library {LIB} not built "
                                "(run scripts/build.sh)")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    from dpmt_ref.engine import Model
    out = {}
    d = tmp_path_factory.mktemp("pre")
    for centring in ("slice_mask", "brain_centre"):
        cfg = small_config(centring=centring)
        net = randomize_for_test(DpmtNet(cfg), 1)
        ck = d / f"{centring}.pt"
        torch.save({"config": cfg.to_dict(), "model": net.state_dict()}, ck)
        dpmt_convert.convert(str(ck), str(d / f"{centring}.dpmt"))
        out[centring] = Model(str(d / f"{centring}.dpmt"))
    return out


def blob(shape, spacing, centre_mm, radius_mm, rng):
    """A textured elliptical 'brain' with its mask, off the slice's centre."""
    a = (np.arange(shape[0]) + 0.5 - shape[0] / 2) * spacing[0] - centre_mm[0]
    b = (np.arange(shape[1]) + 0.5 - shape[1] / 2) * spacing[1] - centre_mm[1]
    r = np.sqrt((a[:, None] / radius_mm) ** 2 + (b[None, :] / (0.8 * radius_mm)) ** 2)
    mask = r < 1.0
    tex = 100 + 40 * np.sin(a[:, None] / 3.0) * np.cos(b[None, :] / 5.0)
    img = np.where(r < 1.2, tex, 0.0) + rng.random(shape) * 5   # tissue outside the mask too
    return img.astype(np.float32), mask


@pytest.mark.parametrize("shape,spacing", [((32, 32), (2.0, 2.0)), ((128, 128), (1.0, 1.0)),
                                           ((256, 200), (0.5, 0.6)), ((40, 48), (3.0, 2.5)),
                                           ((64, 64), (2.0, 2.0))])
def test_mask_centring_matches_reference(models, shape, spacing):
    rng = np.random.default_rng(3)
    img, mask = blob(shape, spacing, (7.3, -4.1), 30.0, rng)
    got, lost = models["slice_mask"].preprocess(img, spacing, mask=mask)
    want, lost_ref = preprocess_slice(img, spacing, 64, mask=mask, centring="slice_mask")
    assert not lost and not lost_ref
    assert np.abs(got - want).max() <= 1e-5
    # the canvas is centred on the mask: its brain pixels' centroid is near the canvas centre
    nz = np.argwhere(got != got[0, 0])
    assert np.abs(nz.mean(axis=0) - 31.5).max() < 1.5
    # pixels outside the mask are zero before whitening: the corners are all one value
    assert got[0, 0] == got[-1, -1] == got[0, -1]


def test_brain_centre_offset_matches_reference(models):
    rng = np.random.default_rng(4)
    img, _ = blob((128, 128), (1.0, 1.0), (5.0, 3.0), 30.0, rng)
    got, _ = models["brain_centre"].preprocess(img, (1.0, 1.0), centre_mm=(5.0, 3.0))
    want, _ = preprocess_slice(img, (1.0, 1.0), 64, centre_mm=(5.0, 3.0))
    assert np.abs(got - want).max() <= 1e-5


def test_box_prefilter_reduces_aliasing(models):
    """Stripes of 1.5 mm period (beyond the 2 mm canvas's Nyquist limit) at 0.5 mm pixels: one
    bilinear sample per canvas pixel aliases them into a strong 6 mm pattern; the engine's box
    prefilter (4 x 4 samples per pixel) leaves half of it here (a box's response at this
    frequency; the single sample's half-pixel bilinear weights happen to halve it too)."""
    a = np.arange(256)
    stripes = ((100 + 50 * np.cos(2 * np.pi * a / 3.0))[:, None] * np.ones((1, 256))).astype(np.float32)
    ramp = np.linspace(0, 30, 256)[None, :].astype(np.float32)   # keeps the canvas from being flat
    img = stripes + ramp
    mask = np.ones((256, 256), bool)
    got, _ = models["slice_mask"].preprocess(img, (0.5, 0.5), mask=mask)
    naive, _ = preprocess_slice(img, (0.5, 0.5), 64, mask=mask, centring="slice_mask", prefilter=False)
    want, _ = preprocess_slice(img, (0.5, 0.5), 64, mask=mask, centring="slice_mask")
    assert np.abs(got - want).max() <= 1e-5

    def stripe_power(c):   # variation along a (the stripes) relative to the ramp along b
        inner = c[8:-8, 8:-8]
        cols = inner.mean(axis=0, keepdims=True)
        return float(np.std(inner - cols) / np.std(cols))
    assert stripe_power(got) < 0.6 * stripe_power(naive), (stripe_power(got), stripe_power(naive))


def test_empty_mask_is_lost(models):
    img = np.ones((64, 64), np.float32)
    canvas, lost = models["slice_mask"].preprocess(img, (2.0, 2.0), mask=np.zeros((64, 64), bool))
    assert lost and not canvas.any()


def test_centring_mismatch_is_an_error(models):
    from dpmt_ref.engine import EngineError
    img = np.ones((64, 64), np.float32)
    with pytest.raises(EngineError, match="needs its mask"):
        models["slice_mask"].preprocess(img, (2.0, 2.0))
    with pytest.raises(EngineError, match="not a mask"):
        models["brain_centre"].preprocess(img, (2.0, 2.0), mask=np.ones((64, 64), bool))
    with pytest.raises(ValueError, match="mask shape"):
        models["slice_mask"].preprocess(img, (2.0, 2.0), mask=np.ones((32, 32), bool))
    assert models["slice_mask"].info["centring"] == "slice_mask"
    assert models["brain_centre"].info["centring"] == "brain_centre"


def test_simulator_canvas_is_a_fixed_point(models, phantom_volume):
    """A canvas from the simulator's mask-centred rendering, pushed with its own mask at the
    canvas pixel size, comes back as the same whitened canvas (the centroid of its mask is
    already at the centre to within a fraction of a pixel)."""
    from dpmt_ref import simulator as sim
    from dpmt_ref.preprocess import whiten
    seq = sim.simulate_sequence(phantom_volume, np.random.default_rng(2), size=64,
                                centring="slice_mask", init_range_deg=20)
    t = 4
    got, _ = models["slice_mask"].preprocess(seq.slices[t], (2.0, 2.0), mask=seq.masks[t])
    ref = whiten(seq.slices[t])
    assert np.corrcoef(got.ravel(), ref.ravel())[0, 1] > 0.97


@pytest.mark.parametrize("spacing", [(0.001, 2.0), (0.01, 0.013), (999.0, 0.5)])
def test_extreme_spacings_are_bounded_and_match(models, spacing):
    """The finest accepted pixels: at most 16 x 16 samples per canvas pixel (bounded time, no
    int overflow); coarse ones: plain bilinear. Same result as the reference."""
    rng = np.random.default_rng(6)
    img = rng.random((40, 50)).astype(np.float32) + 1
    mask = np.ones((40, 50), bool)
    got, lost = models["slice_mask"].preprocess(img, spacing, mask=mask)   # uncapped: a hang
    want, lost_ref = preprocess_slice(img, spacing, 64, mask=mask, centring="slice_mask")
    assert lost == lost_ref
    assert np.abs(got - want).max() <= 1e-5


@pytest.mark.parametrize("spacing", [(1e-6, 2.0), (2.0, 1000.0), (0.0, 1.0)])
def test_spacings_outside_the_range_are_refused(models, spacing):
    from dpmt_ref.engine import EngineError
    img = np.ones((40, 50), np.float32)
    with pytest.raises(EngineError, match=r"outside the supported range \[0.001, 1000\) mm"):
        models["slice_mask"].preprocess(img, spacing, mask=np.ones((40, 50), bool))
