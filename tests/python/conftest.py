# SPDX-License-Identifier: Apache-2.0
"""pytest setup for the Python reference: makes <repo>/reference importable and
provides small synthetic phantoms (no atlas needed)."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "reference"))
# the test modules share helpers (phantoms, an independent Rodrigues formula) by import
sys.path.insert(0, str(Path(__file__).resolve().parent))

ATLAS_DIR = REPO.parent / "shared" / "data" / "crl-fetal-atlas"
COLIN27 = Path("/usr/share/mricron/templates/ch2bet.nii.gz")


def phantom_affine():
    """Anisotropic voxels (1.6, 1.4, 1.8 mm), slightly oblique, off-centre origin."""
    from scipy.spatial.transform import Rotation
    M = Rotation.from_euler("xyz", [4.0, -3.0, 6.0], degrees=True).as_matrix() @ np.diag([1.6, 1.4, 1.8])
    A = np.eye(4)
    A[:3, :3] = M
    A[:3, 3] = [-64.0, -68.0, -66.0]
    return A


def world_grid(shape, affine):
    idx = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64) for n in shape], indexing="ij"), -1)
    return idx @ affine[:3, :3].T + affine[:3, 3]


def make_phantom(shape=(84, 98, 74)):
    """Smooth, asymmetric ellipsoidal 'brain' with off-centre blobs of several widths.

    Returns (data float32, affine, mask bool)."""
    A = phantom_affine()
    X = world_grid(shape, A)
    c0 = np.array([2.0, 3.0, -1.0])
    q = (X - c0) / np.array([42.0, 52.0, 36.0])
    rr = np.sqrt(np.sum(q * q, -1))
    inside = 1.0 / (1.0 + np.exp((rr - 1.0) / 0.04))            # soft ellipsoid edge
    val = 0.6 + 0.25 * (X[..., 0] - c0[0]) / 42.0                # left-right gradient
    for centre, sigma, amp in [((15, 20, 8), 6.0, 1.0), ((-18, -10, 12), 9.0, 0.8),
                               ((5, -30, -15), 5.0, 1.2), ((-8, 25, -10), 7.0, -0.4),
                               ((25, -5, -5), 4.0, 0.9)]:
        d2 = np.sum((X - c0 - np.array(centre, float)) ** 2, -1)
        val = val + amp * np.exp(-d2 / (2 * sigma * sigma))
    data = (100.0 * inside * val).astype(np.float32)
    data[data < 1e-3] = 0.0
    mask = inside > 0.5
    return data, A, mask


@pytest.fixture(scope="session")
def phantom():
    return make_phantom()


@pytest.fixture(scope="session")
def phantom_volume(phantom):
    from dpmt_ref.simulator import Volume
    data, A, mask = phantom
    return Volume(data, A, mask, name="phantom")


@pytest.fixture(scope="session")
def small_random_model(tmp_path_factory):
    """A freshly initialised `small` configuration (64 px) converted to a .dpmt file (read-only:
    a test that corrupts a model works on a copy)."""
    out = tmp_path_factory.mktemp("small_model") / "small.dpmt"
    r = subprocess.run([sys.executable, str(REPO / "weights_converter" / "dpmt_convert.py"), "--random-init", "small",
                        "-o", str(out)], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    return out
