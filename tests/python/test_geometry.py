# SPDX-License-Identifier: Apache-2.0
"""Rotation helpers, checked against independent formulas (Rodrigues, elementary matrices)."""
import numpy as np
import pytest

from dpmt_ref import geometry as G


def rodrigues(r):
    """Independent Rodrigues formula, one vector -> 3x3."""
    r = np.asarray(r, np.float64)
    th = np.linalg.norm(r)
    if th == 0:
        return np.eye(3)
    k = r / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def rot_axis(axis, deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def random_rotvecs(rng, n, max_angle=np.pi):
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * rng.uniform(0, max_angle, size=(n, 1))


def test_rotvec_to_matrix_matches_rodrigues():
    rng = np.random.default_rng(1)
    r = random_rotvecs(rng, 200)
    R = G.rotvec_to_matrix(r)
    assert R.shape == (200, 3, 3)
    for ri, Ri in zip(r, R):
        np.testing.assert_allclose(Ri, rodrigues(ri), atol=1e-12)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_round_trip_random_and_batched_shapes():
    rng = np.random.default_rng(2)
    r = random_rotvecs(rng, 60, max_angle=np.pi - 1e-3).reshape(4, 5, 3, 3)
    R = G.rotvec_to_matrix(r)
    assert R.shape == (4, 5, 3, 3, 3)
    back = G.matrix_to_rotvec(R)
    assert back.shape == r.shape
    np.testing.assert_allclose(back, r, atol=1e-10)
    # single vector / single matrix
    assert G.rotvec_to_matrix([0.1, 0.2, 0.3]).shape == (3, 3)
    assert G.matrix_to_rotvec(np.eye(3)).shape == (3,)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5])
def test_round_trip_near_zero(angle):
    u = np.array([0.3, -0.5, 0.81])
    r = u / np.linalg.norm(u) * angle
    R = G.rotvec_to_matrix(r)
    np.testing.assert_allclose(R, rodrigues(r), atol=1e-15)
    np.testing.assert_allclose(G.matrix_to_rotvec(R), r, atol=1e-14)


@pytest.mark.parametrize("eps", [0.0, 1e-9, 1e-6, 1e-3])
def test_round_trip_near_pi(eps):
    u = np.array([0.6, -0.48, 0.64])
    u /= np.linalg.norm(u)
    r = u * (np.pi - eps)
    R = rodrigues(r)
    back = G.matrix_to_rotvec(R)
    assert np.linalg.norm(back) <= np.pi + 1e-12
    # at pi, r and -r are the same rotation: compare matrices, and the vector up to sign
    np.testing.assert_allclose(rodrigues(back), R, atol=1e-9)
    assert min(np.linalg.norm(back - r), np.linalg.norm(back + r)) < 1e-6


def test_euler_xyz_is_extrinsic():
    rng = np.random.default_rng(3)
    for a, b, c in rng.uniform(-170, 170, size=(20, 3)):
        expect = rot_axis("z", c) @ rot_axis("y", b) @ rot_axis("x", a)
        np.testing.assert_allclose(G.euler_to_matrix([a, b, c]), expect, atol=1e-12)
    ang = rng.uniform(-80, 80, size=(7, 3))
    np.testing.assert_allclose(G.matrix_to_euler(G.euler_to_matrix(ang)), ang, atol=1e-9)
    np.testing.assert_allclose(G.euler_to_matrix(np.radians(ang), degrees=False),
                               G.euler_to_matrix(ang), atol=1e-12)


def test_geodesic_deg_known_angles_and_broadcast():
    rng = np.random.default_rng(4)
    Rb = G.rotvec_to_matrix(random_rotvecs(rng, 50))
    d = random_rotvecs(rng, 50)
    d[0] = 0.0
    d[1] *= np.pi / np.linalg.norm(d[1])          # exactly 180 degrees
    d[2] *= 1e-7 / np.linalg.norm(d[2])           # tiny angle (arccos would lose it)
    Ra = np.stack([rodrigues(x) for x in d]) @ Rb
    got = G.geodesic_deg(Ra, Rb)
    np.testing.assert_allclose(got, np.degrees(np.linalg.norm(d, axis=1)), atol=1e-7, rtol=1e-6)
    assert got[0] < 1e-6
    np.testing.assert_allclose(got, G.geodesic_deg(Rb, Ra), atol=1e-9)   # symmetric
    # broadcasting one matrix against a batch, and leading dims kept
    assert G.geodesic_deg(Ra.reshape(5, 10, 3, 3), np.eye(3)).shape == (5, 10)
    np.testing.assert_allclose(G.geodesic_deg(rot_axis("z", 37.0), np.eye(3)), 37.0, atol=1e-10)
    with pytest.raises(ValueError):
        G.geodesic_deg(np.eye(2), np.eye(3))


def test_rotvec_geodesic_compose_and_mse():
    r1 = np.array([0.2, 0.0, 0.0])
    r2 = np.array([0.3, 0.0, 0.0])
    np.testing.assert_allclose(G.rotvec_geodesic_deg(r1, r2), np.degrees(0.1), atol=1e-10)
    np.testing.assert_allclose(G.compose_rotvec(r1, r2), [0.5, 0, 0], atol=1e-12)
    a, b = np.array([0.1, -0.2, 0.3]), np.array([0.3, -0.2, -0.2])
    np.testing.assert_allclose(rodrigues(G.compose_rotvec(a, b)), rodrigues(a) @ rodrigues(b), atol=1e-12)
    est = np.zeros((2, 3))
    true = np.array([[np.radians(3.0), 0, 0], [0, 0, np.radians(6.0)]])
    np.testing.assert_allclose(G.rotvec_mse_deg2(est, true), (9 + 36) / 6.0)
    np.testing.assert_allclose(G.rotvec_mse_deg2(est, true, axis=-1), [3.0, 12.0])
