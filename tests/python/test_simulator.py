# SPDX-License-Identifier: Apache-2.0
"""Simulator, preprocessing and CLI checks (docs/DESIGN.md sections 2, 3, 4, 6)."""
import csv
import json
import subprocess
import sys

import nibabel as nib
import numpy as np
import pytest
from scipy import ndimage

from conftest import ATLAS_DIR, COLIN27, REPO, make_phantom
from dpmt_ref import preprocess as P
from dpmt_ref import simulate as cli
from dpmt_ref import simulator as sim
from dpmt_ref.geometry import euler_to_matrix, geodesic_deg, rotvec_to_matrix
from test_geometry import rodrigues, rot_axis


# ----------------------------------------------------------------- helpers

def rotate_volume(vol, R, order=1):
    """Independent method: resample the whole volume rotated by R about c, so
    that V_rot(x) = V(c + R^T (x - c)), with ndimage.affine_transform in voxel space."""
    A = vol.affine
    M, t = A[:3, :3], A[:3, 3]
    Minv = np.linalg.inv(M)
    c = vol.centre
    matrix = Minv @ R.T @ M
    offset = Minv @ (c + R.T @ (t - c) - t)
    return ndimage.affine_transform(vol.data, matrix, offset=offset, order=order,
                                    mode="constant", cval=0.0, output=np.float32)


def marker_volume(p_rel, shape=(84, 98, 74), sigma=2.0):
    """Phantom with the brain mask of make_phantom but the data a single small
    Gaussian marker at centre + p_rel (world mm)."""
    data, A, mask = make_phantom(shape)
    c = sim.Volume(data, A, mask).centre
    from conftest import world_grid
    X = world_grid(shape, A)
    d2 = np.sum((X - c - np.asarray(p_rel, float)) ** 2, -1)
    m = np.exp(-d2 / (2 * sigma ** 2)).astype(np.float32)
    m[m < 1e-6] = 0
    vol = sim.Volume(m, A, mask)
    np.testing.assert_allclose(vol.centre, c)
    return vol


def assert_marker_at(img, a0, b0):
    """The marker's peak pixel is (a0, b0) (within one pixel) and its
    intensity-weighted centre is within a quarter pixel of it."""
    a, b = np.unravel_index(np.argmax(img), img.shape)
    assert abs(a - a0) <= 1 and abs(b - b0) <= 1, (a, b)
    w = np.where(img > 0.2 * img.max(), img, 0).astype(np.float64)
    ia, ib = np.meshgrid(np.arange(img.shape[0]), np.arange(img.shape[1]), indexing="ij")
    com = (float((w * ia).sum() / w.sum()), float((w * ib).sum() / w.sum()))
    assert abs(com[0] - a0) < 0.25 and abs(com[1] - b0) < 0.25, com
    assert img.max() > 0.5


def corr(a, b):
    a, b = a.ravel() - a.mean(), b.ravel() - b.mean()
    return float(a @ b / np.sqrt((a @ a) * (b @ b)))


def write_traj(path, rows, header="t,rx,ry,rz,extra"):
    with open(path, "w") as f:
        f.write(header + "\n")
        for i, r in enumerate(rows):
            f.write(f"{i}," + ",".join(f"{x:.17g}" for x in r) + ",999\n")
    return path


# ----------------------------------------------------------------- rendering geometry

@pytest.mark.parametrize("rotvec", [[0.5, -0.7, 0.3], [0.0, 1.2, 0.0], [-1.4, 0.2, 0.9]])
def test_slice_matches_rotated_volume_phantom(phantom_volume, rotvec):
    vol = phantom_volume
    R = rodrigues(rotvec)
    offsets = np.array([-20.0, -7.5, 0.0, 12.0, 25.0])
    direct = sim.render_slices(vol, np.repeat(R[None], len(offsets), 0), offsets, size=64)
    rot = sim.Volume(rotate_volume(vol, R, order=3), vol.affine, None)
    rot.centre = vol.centre.copy()                       # same rotation centre
    rot.support_radius = 1e9                             # sample everything
    ref = sim.render_slices(rot, np.repeat(np.eye(3)[None], len(offsets), 0), offsets, size=64)
    assert direct.max() > 50
    for t in range(len(offsets)):
        assert corr(direct[t], ref[t]) > 0.995, t
    err = np.abs(direct - ref)
    assert np.percentile(err, 99) < 0.03 * direct.max()
    # the identity is no fixed point here: rotation visibly changes the slice
    plain = sim.render_slices(vol, np.repeat(np.eye(3)[None], len(offsets), 0), offsets, size=64)
    assert corr(plain[2], direct[2]) < 0.98


def test_support_radius_skip_is_exact(phantom_volume):
    vol = phantom_volume
    R = rodrigues([0.4, 0.9, -0.6])
    offsets = np.linspace(-60, 60, 7)
    fast = sim.render_slices(vol, np.repeat(R[None], 7, 0), offsets, size=48)
    pts = sim.plane_points(vol.centre, offsets, size=48)
    full = vol.sample(vol.centre + (pts - vol.centre) @ R)   # row-vector form of R^T (x - c)
    np.testing.assert_array_equal(fast, full)


def test_sampler_equals_scipy_trilinear_everywhere():
    """The compiled sampler is scipy's order-1 map_coordinates with zero padding
    (mode 'grid-constant'), bit for bit in value, on points inside, across and beyond every
    face of an anisotropic random array, for each of two channels sampled together."""
    from dpmt_ref.sampling import trilinear, trilinear_planes
    rng = np.random.default_rng(3)
    a = rng.normal(size=(9, 13, 7)).astype(np.float32) + 2.0        # non-zero up to every face
    b = rng.uniform(size=a.shape).astype(np.float32)
    pts = rng.uniform(-2.5, np.array(a.shape) + 1.5, size=(5000, 3))
    pts[:40] = np.floor(pts[:40])                                    # exact voxel and edge points
    got = trilinear(np.stack([a, b]), pts)
    for k, arr in enumerate((a, b)):
        want = ndimage.map_coordinates(arr, pts.T, order=1, mode="grid-constant", cval=0.0,
                                       output=np.float64, prefilter=False)
        np.testing.assert_allclose(got[k], want, rtol=0, atol=2e-6)
    # the plane form: the same points written as origin + u step_u + v step_v
    o, su, sv = np.array([[-1.0, 2.0, 0.5]]), np.array([[0.7, 0.1, 0.2]]), np.array([[0.05, 0.9, 0.3]])
    gu, gv = np.linspace(-3, 16, 23)[None], np.linspace(-2, 9, 17)[None]
    planes = trilinear_planes(a, o, su, sv, gu, gv, np.zeros(1), 1e9)[0, 0]
    grid = o[0] + gu[0][:, None, None] * su[0] + gv[0][None, :, None] * sv[0]
    np.testing.assert_allclose(planes, trilinear(a, grid)[0], rtol=0, atol=0)
    with pytest.raises(ValueError, match="coordinates must end in 3"):
        trilinear(a, pts[:, :2])
    with pytest.raises(ValueError, match="channels"):
        trilinear(a[0], pts)


@pytest.mark.skipif(not (ATLAS_DIR / "STA30.nii.gz").is_file(),
                    reason=f"CRL fetal atlas not found at {ATLAS_DIR} (licensed data, not shipped)")
def test_slice_matches_rotated_volume_atlas():
    vol = sim.atlas_volume(30, ATLAS_DIR)
    R = rodrigues([0.35, -0.5, 0.6])
    offsets = np.array([-10.0, 0.0, 10.0])
    direct = sim.render_slices(vol, np.repeat(R[None], 3, 0), offsets, size=64)
    rot = sim.Volume(rotate_volume(vol, R, order=1), vol.affine, None)
    rot.centre = vol.centre.copy()
    rot.support_radius = 1e9
    ref = sim.render_slices(rot, np.repeat(np.eye(3)[None], 3, 0), offsets, size=64)
    for t in range(3):
        assert corr(direct[t], ref[t]) > 0.99


def test_z_convention_marker_identity():
    """Marker at c + (u, s, v): seen in slice t with s_t = s, at pixel (a, b)."""
    S, d = 128, 1.0
    a0, b0 = 84, 40
    u, v = (a0 + 0.5 - S / 2) * d, (b0 + 0.5 - S / 2) * d
    s_mark = 12.0
    vol = marker_volume([u, s_mark, v])
    t_mark = 3
    seq = sim.simulate_sequence(vol, np.random.default_rng(0), size=S, init_range_deg=0,
                                motion_range_deg=0, s0=s_mark - t_mark * 5.0)
    np.testing.assert_allclose(seq.poses[:, :3], 0, atol=1e-7)
    np.testing.assert_allclose(seq.poses[:, 3], s_mark - 15.0 + 64.0 + 5.0 * np.arange(20), atol=1e-4)
    assert_marker_at(seq.slices[t_mark], a0, b0)
    peak = seq.slices[t_mark].max()
    for t in range(10):
        if t != t_mark:
            assert seq.slices[t].max() < 0.1 * peak


@pytest.mark.parametrize("normal,axes", [("axial", (0, 1, 2)), ("sagittal", (1, 2, 0))])
def test_marker_other_normals(normal, axes):
    # axial: a along x, b along y, n = z; sagittal: a along y, b along z, n = x
    S = 64
    d = 128.0 / S
    a0, b0, s_mark = 20, 45, -8.0
    u, v = (a0 + 0.5 - S / 2) * d, (b0 + 0.5 - S / 2) * d
    p = np.zeros(3)
    p[axes[0]], p[axes[1]], p[axes[2]] = u, v, s_mark
    vol = marker_volume(p, sigma=2.0)
    seq = sim.simulate_sequence(vol, np.random.default_rng(0), size=S, init_range_deg=0,
                                motion_range_deg=0, s0=s_mark, normal=normal)
    assert_marker_at(seq.slices[0], a0, b0)
    assert seq.slices[1].max() < 0.1 * seq.slices[0].max()


@pytest.mark.parametrize("rotvec,p_rel", [
    ([0.0, np.pi / 2, 0.0], [20.5, 6.0, -10.5]),       # in-plane (about the coronal normal)
    ([np.pi / 2, 0.0, 0.0], [20.5, 7.5, 15.5]),        # moves the marker out of its plane
])
def test_anatomy_rotation_direction(rotvec, p_rel, tmp_path):
    """Anatomy point p appears at c + R (p - c): constant recorded trajectory, no R_init."""
    S = 128
    vol = marker_volume(p_rel)
    w = rodrigues(rotvec) @ np.asarray(p_rel)          # where the marker is seen, relative to c
    traj = write_traj(tmp_path / "const.csv", [rotvec] * 20)
    t_mark = 2
    seq = sim.simulate_sequence(vol, np.random.default_rng(1), size=S, trajectory=traj,
                                init_range_deg=0, s0=w[1] - t_mark * 5.0)
    a, b = round(w[0] + S / 2 - 0.5), round(w[2] + S / 2 - 0.5)
    assert_marker_at(seq.slices[t_mark], a, b)
    np.testing.assert_allclose(seq.poses[:, :3], np.tile(rotvec, (20, 1)), atol=1e-6)
    # the stack written by the CLI writer maps that voxel to the world point c + R(p - c)
    paths = cli.write_acquisition(seq, tmp_path / "acq", volume=vol)
    # the marker is in the written stack too, at the same voxel
    assert_marker_at(np.asarray(nib.load(str(paths["stack"])).dataobj)[:, :, t_mark], a, b)
    img = nib.load(str(paths["stack"]))
    world = img.affine @ np.array([a, b, t_mark, 1.0])
    np.testing.assert_allclose(world[:3], vol.centre + w, atol=0.51)


def test_load_reorients_to_canonical(phantom, tmp_path):
    """A file stored with flipped axes (LPI) gives the same volume in world space."""
    data, _, mask = phantom
    A = np.diag([1.5, 1.2, 1.7, 1.0])
    A[:3, 3] = [-60, -60, -60]
    shape = np.array(data.shape)
    # voxel i' = n-1-i: A' = A @ [[-1, n-1], ...]
    F = np.eye(4)
    F[:3, :3] = -np.eye(3)
    F[:3, 3] = shape - 1
    A2 = A @ F
    nib.save(nib.Nifti1Image(data[::-1, ::-1, ::-1].copy(), A2), str(tmp_path / "img.nii.gz"))
    nib.save(nib.Nifti1Image(mask[::-1, ::-1, ::-1].astype(np.uint8), A2), str(tmp_path / "m.nii.gz"))
    assert nib.aff2axcodes(A2) == ("L", "P", "I")
    v1 = sim.Volume(data, A, mask)
    v2 = sim.Volume.load(tmp_path / "img.nii.gz", tmp_path / "m.nii.gz")
    assert nib.aff2axcodes(v2.affine) == ("R", "A", "S")
    np.testing.assert_allclose(v2.centre, v1.centre, atol=1e-4)  # header affine is float32
    R = rodrigues([0.2, 0.3, -0.4])
    s1 = sim.render_slices(v1, R[None], [5.0], size=32)
    s2 = sim.render_slices(v2, R[None], [5.0], size=32)
    np.testing.assert_allclose(s1, s2, atol=1e-3)
    with pytest.raises(FileNotFoundError):
        sim.Volume.load(tmp_path / "nope.nii.gz")


# ----------------------------------------------------------------- sequences

def test_sequence_shapes_and_offsets(phantom_volume):
    seq = sim.simulate_sequence(phantom_volume, np.random.default_rng(7), size=64, render_pred=True)
    assert seq.slices.shape == (10, 64, 64) and seq.slices.dtype == np.float32
    assert seq.pred_slices.shape == (10, 64, 64)
    assert seq.poses.shape == (20, 4) and seq.poses.dtype == np.float32
    np.testing.assert_allclose(np.diff(seq.poses[:, 3]), 5.0, atol=1e-4)
    np.testing.assert_allclose(seq.poses[0, 3], seq.s0 + 64, atol=1e-4)
    assert 4 <= seq.speed <= 8
    assert np.all(np.linalg.norm(seq.poses[:, :3], axis=1) <= np.pi + 1e-6)
    np.testing.assert_allclose(rotvec_to_matrix(seq.poses[:, :3]), seq.rotations, atol=1e-5)


def test_s0_rule(phantom_volume):
    lo, hi = phantom_volume.extent("coronal")
    e = hi - lo
    rng = np.random.default_rng(11)
    mids = []
    for _ in range(300):
        s0 = sim.draw_s0(rng, phantom_volume, "coronal", 10, 5.0)
        mids.append(s0 + 22.5)
        assert s0 + 64 >= 0
    mids = np.array(mids)
    assert mids.min() >= lo + 0.4 * e - 1e-9 and mids.max() <= lo + 0.6 * e + 1e-9
    assert mids.max() - mids.min() > 0.15 * e          # actually spread over the band
    with pytest.raises(ValueError):
        sim.simulate_sequence(phantom_volume, rng, size=16, s0=-70.0)


def test_lost_slices_exactly_zero(phantom_volume):
    seq = sim.simulate_sequence(phantom_volume, np.random.default_rng(3), size=64,
                                lost=[0, 4, 9, 12], render_pred=True, s0=-20.0)
    assert seq.lost == (0, 4, 9, 12)
    for t in range(10):
        if t in (0, 4, 9):
            assert not np.any(seq.slices[t])
        else:
            assert np.count_nonzero(seq.slices[t]) > 100
    assert not np.any(seq.pred_slices[2])
    assert np.count_nonzero(seq.pred_slices[0]) > 100
    with pytest.raises(ValueError):
        sim.simulate_sequence(phantom_volume, np.random.default_rng(3), size=16, lost=[20])


def test_seeded_reproducibility(phantom_volume):
    a = sim.simulate_sequence(phantom_volume, np.random.default_rng(42), size=32)
    b = sim.simulate_sequence(phantom_volume, np.random.default_rng(42), size=32)
    c = sim.simulate_sequence(phantom_volume, np.random.default_rng(43), size=32)
    np.testing.assert_array_equal(a.slices, b.slices)
    np.testing.assert_array_equal(a.poses, b.poses)
    assert a.s0 == b.s0 and a.speed == b.speed
    assert not np.array_equal(a.poses, c.poses)
    ba = sim.simulate_batch([phantom_volume], np.random.default_rng(5), 3, size=32, lost_per_sequence=1)
    bb = sim.simulate_batch([phantom_volume], np.random.default_rng(5), 3, size=32, lost_per_sequence=1)
    np.testing.assert_array_equal(ba.slices, bb.slices)
    np.testing.assert_array_equal(ba.poses, bb.poses)


def test_synthetic_motion_definition():
    rng = np.random.default_rng(9)
    R, info = sim.synthetic_motion(rng, 20, speed=5, init_range_deg=60, motion_range_deg=30)
    assert info["control_deg"].shape == (5, 3)
    assert np.all(np.abs(info["init_euler_deg"]) <= 60) and np.all(np.abs(info["control_deg"]) <= 30)
    R_init = rot_axis("z", info["init_euler_deg"][2]) @ rot_axis("y", info["init_euler_deg"][1]) \
        @ rot_axis("x", info["init_euler_deg"][0])
    # the spline interpolates the control points; the end points are knots (t = 0, T-1)
    for t, k in ((0, 0), (19, 4)):
        e = info["control_deg"][k]
        R_mov = rot_axis("z", e[2]) @ rot_axis("y", e[1]) @ rot_axis("x", e[0])
        assert geodesic_deg(R[t], R_mov @ R_init) < 1e-8
    # zero ranges: no motion at all
    R0, _ = sim.synthetic_motion(rng, 20, speed=6, init_range_deg=0, motion_range_deg=0)
    np.testing.assert_allclose(R0, np.broadcast_to(np.eye(3), R0.shape), atol=1e-12)
    with pytest.raises(ValueError):
        sim.synthetic_motion(rng, 20, speed=1)


def test_speed_changes_smoothness():
    def mean_velocity(k):
        rng = np.random.default_rng(100 + k)
        v = []
        for _ in range(300):
            R, _ = sim.synthetic_motion(rng, 20, speed=k)
            v.append(geodesic_deg(R[1:], R[:-1]).mean())
        return float(np.mean(v))
    v4, v6, v8 = mean_velocity(4), mean_velocity(6), mean_velocity(8)
    assert v4 < v6 < v8
    assert v8 > 1.5 * v4


def test_draw_speed_like_paper():
    rng = np.random.default_rng(0)
    k = np.array([sim.draw_speed(rng) for _ in range(4000)])
    assert k.min() == 4 and k.max() == 8
    assert set(np.unique(k)) == {4, 5, 6, 7, 8}
    assert abs(k.mean() - 6.4) < 0.1


def test_simulate_batch(phantom_volume):
    vols = [phantom_volume, sim.Volume(*make_phantom((60, 70, 60)))]
    b = sim.simulate_batch(vols, np.random.default_rng(2), 6, size=32, lost_per_sequence=1,
                           whiten=True, motion_range_deg=10, init_range_deg=20)
    assert b.slices.shape == (6, 10, 32, 32) and b.poses.shape == (6, 20, 4)
    assert b.lost.shape == (6, 20) and np.all(b.lost[:, :10].sum(1) == 1) and not b.lost[:, 10:].any()
    assert set(b.volume_index.tolist()) <= {0, 1}
    for i in range(6):
        for t in range(10):
            if b.lost[i, t]:
                assert not np.any(b.slices[i, t])
            else:
                assert abs(b.slices[i, t].mean()) < 1e-4 and abs(b.slices[i, t].std() - 1) < 1e-3


# ----------------------------------------------------------------- recorded trajectories

def test_trajectory_constant_rotation_radians(phantom_volume, tmp_path):
    path = write_traj(tmp_path / "tr.csv", [[0.1, 0.0, 0.0]] * 25)
    seq = sim.simulate_sequence(phantom_volume, np.random.default_rng(5), size=16, trajectory=path)
    assert seq.speed is None
    init = np.random.default_rng(5).uniform(-60, 60, 3)     # first draw of recorded mode
    np.testing.assert_allclose(seq.init_euler_deg, init)
    R_init = rot_axis("z", init[2]) @ rot_axis("y", init[1]) @ rot_axis("x", init[0])
    expect = rodrigues([0.1, 0, 0]) @ R_init
    got = rotvec_to_matrix(seq.poses[:, :3].astype(np.float64))
    assert np.all(geodesic_deg(got, expect) < 1e-4)
    # amplitude scales the rotation vector
    seq2 = sim.simulate_sequence(phantom_volume, np.random.default_rng(5), size=16, trajectory=path,
                                 amplitude=2.0)
    got2 = rotvec_to_matrix(seq2.poses[:, :3].astype(np.float64))
    assert np.all(geodesic_deg(got2, rodrigues([0.2, 0, 0]) @ R_init) < 1e-4)


def test_trajectory_start_row(tmp_path):
    rows = [[0.01 * i, -0.02 * i, 0.0] for i in range(30)]
    path = write_traj(tmp_path / "ramp.csv", rows)
    R, info = sim.recorded_motion(path, np.random.default_rng(0), 20, start=3, init_range_deg=0)
    for t in (0, 7, 19):
        assert geodesic_deg(R[t], rodrigues(rows[3 + t])) < 1e-8
    R, info = sim.recorded_motion(path, np.random.default_rng(0), 20, start=None, init_range_deg=0)
    assert 0 <= info["trajectory_start"] <= 10
    with pytest.raises(ValueError, match="exceeds"):
        sim.recorded_motion(path, np.random.default_rng(0), 20, start=11)


@pytest.mark.parametrize("content,match", [
    ("t,rx,ry\n0,0,0\n", "rz"),
    ("0,0.1,0,0\n1,0.1,0,0\n", "header"),
    ("t,rx,ry,rz\n0,0.1,abc,0\n", "line 2.*ry.*not a number"),
    ("t,rx,ry,rz\n0,0.1,0\n", "line 2.*rz"),
    ("t,rx,ry,rz\n0,nan,0,0\n", "non-finite"),
    ("t,rx,ry,rz\n", "no data rows"),
    ("", "empty"),
])
def test_trajectory_bad_files(tmp_path, content, match):
    p = tmp_path / "bad.csv"
    p.write_text(content)
    with pytest.raises(ValueError, match=match) as e:
        sim.load_trajectory(p)
    assert "bad.csv" in str(e.value)


def test_trajectory_too_short_and_missing(tmp_path, phantom_volume):
    p = write_traj(tmp_path / "short.csv", [[0.0, 0.0, 0.0]] * 5)
    with pytest.raises(ValueError, match=r"short\.csv.*5 rows.*20"):
        sim.simulate_sequence(phantom_volume, np.random.default_rng(0), size=16, trajectory=p)
    with pytest.raises(FileNotFoundError):
        sim.load_trajectory(tmp_path / "missing.csv")
    t = sim.load_trajectory(write_traj(tmp_path / "ok.csv", [[0.1, 0.2, 0.3]] * 3))
    assert len(t) == 3 and np.allclose(t.rotvecs[2], [0.1, 0.2, 0.3]) and np.allclose(t.t, [0, 1, 2])


# ----------------------------------------------------------------- preprocessing

def test_whiten():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 5.0, size=(128, 128))
    w = P.whiten(x)
    assert w.dtype == np.float32 and w.shape == x.shape
    assert abs(float(w.astype(np.float64).mean())) < 1e-6
    assert abs(float(w.astype(np.float64).std()) - 1.0) < 1e-5
    np.testing.assert_allclose(w, (x - x.mean()) / x.std(), atol=1e-5)
    z = P.whiten(np.zeros((64, 64), np.float32))
    assert z.dtype == np.float32 and not np.any(z)
    assert not np.any(P.whiten(np.full((8, 8), 7.0)))          # constant: std 0 -> zeros
    stack = rng.normal(size=(3, 4, 16, 16))
    stack[1, 2] = 0
    ws = P.whiten_stack(stack)
    np.testing.assert_array_equal(ws[0, 1], P.whiten(stack[0, 1]))
    assert not np.any(ws[1, 2])
    for bad in (np.nan, np.inf, -np.inf):
        y = x.copy()
        y[5, 7] = bad
        with pytest.raises(ValueError, match="non-finite"):
            P.whiten(y)
    with pytest.raises(ValueError):
        P.whiten(np.zeros((2, 3, 4)))


def test_resample_to_canvas():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(128, 128)).astype(np.float32)
    np.testing.assert_array_equal(P.resample_to_canvas(x, 1.0, 128), x)
    # 64 x 64 at 2 mm covers the same 128 mm: canvas pixel centres of a 64 canvas coincide
    y = rng.normal(size=(64, 64)).astype(np.float32)
    np.testing.assert_allclose(P.resample_to_canvas(y, 2.0, 64), y)
    # 1 mm input onto a 64 canvas (2 mm pixels): pixel centres fall between input pixels
    out = P.resample_to_canvas(x, 1.0, 64)
    np.testing.assert_allclose(out[10, 20], x[20:22, 40:42].mean(), atol=1e-5)


# ----------------------------------------------------------------- CLI

def test_cli_on_phantom(phantom, tmp_path, capsys):
    data, A, mask = phantom
    nib.save(nib.Nifti1Image(data, A), str(tmp_path / "ph.nii.gz"))
    nib.save(nib.Nifti1Image(mask.astype(np.uint8), A), str(tmp_path / "ph_mask.nii.gz"))
    out = tmp_path / "acq"
    rc = cli.main(["--volume", str(tmp_path / "ph.nii.gz"), "--mask", str(tmp_path / "ph_mask.nii.gz"),
                   "--out", str(out), "--seed", "4", "--size", "64", "--slices", "8",
                   "--horizon", "5", "--lost", "3", "--lost", "6", "--speed", "5"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "stack.nii.gz" in printed and "truth.csv" in printed
    img = nib.load(str(out / "stack.nii.gz"))
    assert img.shape == (64, 64, 8) and img.get_data_dtype() == np.float32
    np.testing.assert_allclose(img.header.get_zooms(), (2.0, 2.0, 5.0))
    assert b"dpmt" in img.header["descrip"].tobytes()
    stack = np.asarray(img.dataobj)
    assert not np.any(stack[:, :, 3]) and not np.any(stack[:, :, 6]) and np.any(stack[:, :, 0])
    with open(out / "truth.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["t", "rx", "ry", "rz", "z"]
    assert len(rows) == 1 + 13 and [int(r[0]) for r in rows[1:]] == list(range(13))
    truth = np.array(rows[1:], float)
    np.testing.assert_allclose(np.diff(truth[:, 4]), 5.0, atol=1e-4)
    # same as the library with the same seed
    vol = sim.Volume.load(tmp_path / "ph.nii.gz", tmp_path / "ph_mask.nii.gz")
    seq = sim.simulate_sequence(vol, np.random.default_rng(4), size=64, n_est=8, n_pred=5,
                                lost=[3, 6], speed=5)
    # truth.csv is in dpmt track's convention: z is the plain offset (the network's z less 64)
    np.testing.assert_allclose(truth[:, 1:4], seq.poses[:, :3], atol=1e-6)
    np.testing.assert_allclose(truth[:, 4], seq.poses[:, 3] - sim.Z_OFFSET_MM, atol=1e-5)
    np.testing.assert_array_equal(stack, np.transpose(seq.slices, (1, 2, 0)))


def test_cli_errors(tmp_path, capsys):
    assert cli.main(["--volume", str(tmp_path / "none.nii.gz"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("dpmt-simulate: error:") and "none.nii.gz" in err and "\n" not in err
    data, A, mask = make_phantom((30, 30, 30))
    nib.save(nib.Nifti1Image(data, A), str(tmp_path / "v.nii.gz"))
    bad = tmp_path / "bad.csv"
    bad.write_text("t,rx\n0,1\n")
    assert cli.main(["--volume", str(tmp_path / "v.nii.gz"), "--out", str(tmp_path / "o"),
                     "--trajectory", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "bad.csv" in err and "ry" in err
    assert cli.main(["--volume", str(tmp_path / "v.nii.gz"), "--out", str(tmp_path / "o"),
                     "--size", "16", "--lost", "25"]) == 1
    assert "lost timestep 25" in capsys.readouterr().err
    assert cli.main(["--volume", str(tmp_path / "v.nii.gz"), "--out", str(tmp_path / "o"),
                     "--mask", str(tmp_path / "nomask.nii.gz")]) == 1
    assert "nomask.nii.gz" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["--out", str(tmp_path / "o")])                    # no volume source


@pytest.mark.skipif(not COLIN27.is_file(), reason=f"Colin27 template {COLIN27} not installed (mricron-data)")
def test_cli_subprocess_colin27(tmp_path):
    out = tmp_path / "c27"
    r = subprocess.run([sys.executable, "-m", "dpmt_ref.simulate", "--colin27", "--out", str(out),
                        "--size", "32", "--seed", "1"], cwd=REPO / "reference",
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert str(out / "stack.nii.gz") in r.stdout
    img = nib.load(str(out / "stack.nii.gz"))
    assert img.shape == (32, 32, 10)
    lines = (out / "truth.csv").read_text().splitlines()
    assert lines[0] == "t,rx,ry,rz,z" and len(lines) == 21
    assert -sim.Z_OFFSET_MM <= float(lines[1].split(",")[4]) < 0  # plain mm: seed 1 starts before the brain centre


# ----------------------------------------------------------------- mask centring (slice_mask)

def test_render_centred_centres_each_slice_on_its_mask(phantom_volume):
    R = np.repeat(np.eye(3)[None], 3, 0)
    offsets = np.array([-6.0, 0.0, 8.0])
    img, mask, shift = sim.render_centred(phantom_volume, R, offsets, size=64)
    assert img.shape == mask.shape == (3, 64, 64) and shift.shape == (3, 2)
    g = (np.arange(64) + 0.5 - 32) * 2.0
    for t in range(3):
        assert mask[t].any() and not np.any(img[t][~mask[t]])     # zero outside the mask
        a, b = np.nonzero(mask[t])
        # the canvas's own mask is centred to within a pixel
        assert abs(g[a].mean()) < 2.0 and abs(g[b].mean()) < 2.0
    # a plane outside the brain: empty mask, all-zero (lost) slice
    img2, mask2, _ = sim.render_centred(phantom_volume, R[:1], np.array([120.0]), size=32)
    assert not mask2.any() and not img2.any()


def test_render_centred_scale_and_sequence_fields(phantom_volume):
    R = np.eye(3)[None]
    small = sim.render_centred(phantom_volume, R, [0.0], size=64, scale=0.8)[1].sum()
    big = sim.render_centred(phantom_volume, R, [0.0], size=64, scale=1.2)[1].sum()
    assert big > 1.8 * small          # area scales with scale^2 (1.5^2 = 2.25)
    seq = sim.simulate_sequence(phantom_volume, np.random.default_rng(1), size=32,
                                centring="slice_mask", lost=[2])
    assert seq.masks.shape == (10, 32, 32) and seq.centres_uv.shape == (10, 2)
    assert not seq.slices[2].any() and not seq.masks[2].any()
    with pytest.raises(ValueError, match="centring"):
        sim.simulate_sequence(phantom_volume, np.random.default_rng(1), size=16, centring="nose")


def test_volume_rescaled_and_remapped(phantom_volume):
    v = phantom_volume.rescaled(0.5)
    np.testing.assert_allclose(v.centre, phantom_volume.centre, atol=1e-6)
    lo, hi = phantom_volume.extent("coronal")
    lo2, hi2 = v.extent("coronal")
    assert hi2 - lo2 == pytest.approx(0.5 * (hi - lo), rel=1e-6)
    r = phantom_volume.remapped((0.0, 1.0), (1.0, 0.0))      # inverted contrast inside the mask
    m = phantom_volume.mask > 0.5
    assert np.all(r.data[~m] == 0) and r.data[m].max() <= 1.0
    with pytest.raises(ValueError):
        phantom_volume.rescaled(0.0)


def test_cli_writes_mask_and_physical_grid(phantom, tmp_path, capsys):
    data, A, mask = phantom
    nib.save(nib.Nifti1Image(data, A), str(tmp_path / "ph.nii.gz"))
    out = tmp_path / "acq"
    rc = cli.main(["--volume", str(tmp_path / "ph.nii.gz"), "--out", str(out), "--seed", "2",
                   "--pixel-mm", "1.0", "--fov", "96", "--slices", "5", "--horizon", "2", "--lost", "1"])
    assert rc == 0
    assert "mask.nii.gz" in capsys.readouterr().out
    img, msk = nib.load(str(out / "stack.nii.gz")), nib.load(str(out / "mask.nii.gz"))
    assert img.shape == msk.shape == (96, 96, 5)
    np.testing.assert_allclose(img.affine, msk.affine)
    np.testing.assert_allclose(img.header.get_zooms(), (1.0, 1.0, 5.0))
    m = np.asarray(msk.dataobj)
    assert m.dtype == np.uint8 and not m[:, :, 1].any() and m[:, :, 0].any()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["pixel_mm"] == 1.0 and meta["stack_pixels"] == 96
    assert cli.main(["--volume", str(tmp_path / "ph.nii.gz"), "--out", str(out), "--pixel-mm", "0"]) == 1
