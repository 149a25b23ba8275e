"""dawn_data.geometry against independent references: scipy's Rotation and closed-form values."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dawn_data import geometry as g

RNG = np.random.default_rng(7)
ROTATIONS = Rotation.random(64, random_state=11)


def test_wxyz_and_xyzw_quaternions_give_scipys_matrices():
    xyzw = ROTATIONS.as_quat()  # scipy's order is (x, y, z, w)
    wxyz = xyzw[:, [3, 0, 1, 2]]
    expected = ROTATIONS.as_matrix()
    np.testing.assert_allclose(g.quaternion_xyzw_to_matrix(xyzw), expected, atol=1e-12)
    np.testing.assert_allclose(g.quaternion_wxyz_to_matrix(wxyz), expected, atol=1e-12)
    # unnormalised input is normalised first
    np.testing.assert_allclose(g.quaternion_wxyz_to_matrix(3.0 * wxyz[0]), expected[0], atol=1e-12)
    # the orders really differ: reading one as the other is wrong
    assert not np.allclose(g.quaternion_wxyz_to_matrix(xyzw), expected, atol=1e-3)


def test_matrix_to_quaternion_matches_scipy_up_to_sign():
    expected = ROTATIONS.as_quat()
    expected *= np.where(expected[:, 3:] < 0, -1.0, 1.0)  # w >= 0, as ours returns
    np.testing.assert_allclose(g.matrix_to_quaternion_xyzw(ROTATIONS.as_matrix()), expected, atol=1e-12)
    wxyz = g.matrix_to_quaternion_wxyz(ROTATIONS.as_matrix())
    np.testing.assert_allclose(wxyz, expected[:, [3, 0, 1, 2]], atol=1e-12)
    # every branch of Shepperd's method: rotations by ~pi about each axis and the identity
    for axis in np.eye(3):
        r = Rotation.from_rotvec(axis * (np.pi - 1e-3))
        q = g.matrix_to_quaternion_xyzw(r.as_matrix())
        assert Rotation.from_quat(q).approx_equal(r, atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_quaternion_wxyz(np.eye(3)), [1, 0, 0, 0])


def test_yaw_of_quaternions_and_matrices_is_scipys_zyx_first_angle():
    expected = ROTATIONS.as_euler("ZYX")[:, 0]  # intrinsic z-y-x: the first angle is the heading
    xyzw = ROTATIONS.as_quat()
    np.testing.assert_allclose(g.quaternion_xyzw_yaw(xyzw), expected, atol=1e-9)
    np.testing.assert_allclose(g.quaternion_wxyz_yaw(xyzw[:, [3, 0, 1, 2]]), expected, atol=1e-9)
    np.testing.assert_allclose(g.matrix_yaw(ROTATIONS.as_matrix()), expected, atol=1e-9)
    assert isinstance(g.quaternion_wxyz_yaw([1.0, 0.0, 0.0, 0.0]), float)


def test_yaw_to_quaternion_and_matrix_match_scipy():
    yaw = RNG.uniform(-4, 4, 20)
    r = Rotation.from_euler("z", yaw[:, None])
    np.testing.assert_allclose(g.yaw_matrix(yaw), r.as_matrix(), atol=1e-12)
    q = g.yaw_to_quaternion_xyzw(yaw)
    assert all(Rotation.from_quat(a).approx_equal(b, atol=1e-12) for a, b in zip(q, r))
    q = g.yaw_to_quaternion_wxyz(yaw)
    assert all(Rotation.from_quat(a[[1, 2, 3, 0]]).approx_equal(b, atol=1e-12) for a, b in zip(q, r))
    np.testing.assert_allclose(g.xyzw_from_wxyz(g.wxyz_from_xyzw(q)), q)


def test_ego_frame_transforms_invert_each_other_and_match_scipy():
    pts = RNG.normal(0, 50, (30, 2))
    ox, oy, oyaw = 12.0, -3.0, 2.2
    lx, ly = g.to_ego_frame(pts[:, 0], pts[:, 1], ox, oy, oyaw)
    # scipy: the ego frame's axes are the global ones rotated by oyaw, so local = R^T (p - o)
    r = Rotation.from_euler("z", oyaw)
    local = r.inv().apply(np.c_[pts - [ox, oy], np.zeros(len(pts))])[:, :2]
    np.testing.assert_allclose(np.c_[lx, ly], local, atol=1e-12)
    bx, by = g.from_ego_frame(lx, ly, ox, oy, oyaw)
    np.testing.assert_allclose(np.c_[bx, by], pts, atol=1e-9)
    vx, vy = g.rotate_from_ego(*g.rotate_to_ego(pts[:, 0], pts[:, 1], 0.7), 0.7)
    np.testing.assert_allclose(np.c_[vx, vy], pts, atol=1e-12)
    poses = g.poses_in_frame(pts[:, 0], pts[:, 1], np.full(30, oyaw + 0.5), ox, oy, oyaw)
    np.testing.assert_allclose(poses[:, :2], local, atol=1e-12)
    np.testing.assert_allclose(poses[:, 2], 0.5)


def test_transform_matrix_applies_rotation_then_translation():
    r = ROTATIONS[0]
    m = g.transform_matrix(r.as_matrix(), [1.0, 2.0, 3.0])
    p = RNG.normal(size=3)
    np.testing.assert_allclose((m @ np.r_[p, 1.0])[:3], r.apply(p) + [1.0, 2.0, 3.0], atol=1e-12)


def test_wrap_angle_is_half_open_at_minus_pi():
    a = np.array([np.pi, -np.pi, 0.0, 3 * np.pi, 7.0, -7.0, 1e-9 - np.pi])
    w = g.wrap_angle(a)
    assert np.all((w > -np.pi) & (w <= np.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert w[0] == np.pi and w[1] == np.pi


def test_box_corners_are_the_rotated_footprint():
    x, y, yaw, length, width = 5.0, -2.0, 0.4, 4.0, 2.0
    c = g.box_corners(x, y, yaw, length, width)
    local = np.array([[2.0, 1.0, 0], [-2.0, 1.0, 0], [-2.0, -1.0, 0], [2.0, -1.0, 0]])
    expected = Rotation.from_euler("z", yaw).apply(local)[:, :2] + [x, y]
    np.testing.assert_allclose(c, expected, atol=1e-12)
    # broadcasting: (3, 2) boxes of one size
    many = g.box_corners(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)), 4.0, 2.0)
    assert many.shape == (3, 2, 4, 2)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_causal_derivative_is_exact_for_polynomials_of_its_order(order):
    t = np.cumsum(RNG.uniform(0.05, 0.15, 40))
    coeffs = RNG.normal(size=order + 1)
    v = np.polyval(coeffs, t)
    d = g.causal_derivative(t, v, order=order)
    expected = np.polyval(np.polyder(coeffs), t)
    assert np.isnan(d[0])
    np.testing.assert_allclose(d[order:], expected[order:], rtol=1e-7, atol=1e-7)
    if order > 1:  # the first samples have less past: lower degree, not exact for this polynomial
        assert abs(d[1] - expected[1]) > 1e-6


def test_causal_derivative_reads_nothing_after_each_sample():
    t = np.arange(30) * 0.1
    v = np.sin(t)[:, None] * [1.0, 2.0]
    d = g.causal_derivative(t, v)
    for k in (1, 5, 17):
        changed = v.copy()
        changed[k + 1 :] = RNG.normal(size=changed[k + 1 :].shape)
        np.testing.assert_array_equal(g.causal_derivative(t, changed)[: k + 1], d[: k + 1])
        np.testing.assert_array_equal(g.causal_derivative(t[: k + 1], v[: k + 1]), d[: k + 1])


def test_causal_derivative_min_step_skips_near_coincident_samples_and_nan_ends_the_chain():
    t = np.array([0.0, 0.1, 0.2, 0.201, 0.3])
    v = 2.0 * t
    d = g.causal_derivative(t, v, order=2, min_step=0.05)
    np.testing.assert_allclose(d[1:], 2.0)
    # sample 3 (1 ms after sample 2) differentiates against samples 1 and 0, not sample 2
    noisy = v.copy()
    noisy[2] += 0.01
    assert g.causal_derivative(t, noisy, order=1, min_step=0.05)[3] == pytest.approx(2.0)
    with_nan = v.copy()
    with_nan[1] = np.nan
    out = g.causal_derivative(t, with_nan, order=2)
    assert np.isnan(out[0]) and np.isnan(out[1]) and np.isnan(out[2])
    assert out[3] == pytest.approx(2.0)
    with pytest.raises(ValueError):
        g.causal_derivative([0.0, 0.0], [1.0, 2.0])


def test_euler_zyx_matches_scipy():
    for r in ROTATIONS[:16]:
        yaw, pitch, roll = r.as_euler("ZYX")
        np.testing.assert_allclose(g.matrix_to_euler_zyx(r.as_matrix()), [roll, pitch, yaw], atol=1e-9)


def test_geodesy_round_trips_and_matches_closed_forms():
    # on the equator at longitude 0 the ECEF x axis carries the semi-major axis plus the altitude
    np.testing.assert_allclose(g.geodetic_to_ecef(0.0, 0.0, 100.0), [g.WGS84_A + 100.0, 0.0, 0.0])
    # a pole: z is the semi-minor axis b = a sqrt(1 - e2)
    pole = g.geodetic_to_ecef(np.pi / 2, 0.0)
    assert pole[2] == pytest.approx(g.WGS84_A * np.sqrt(1 - g.WGS84_E2)) and abs(pole[0]) < 1e-6
    for lat, lon in [(0.62, 2.43), (-0.9, -1.2), (1.2, 0.1)]:
        got = g.ecef_to_geodetic(g.geodetic_to_ecef(lat, lon, 40.0))
        np.testing.assert_allclose(got, [lat, lon], atol=1e-11)
        # NED at (lat, lon): down points along minus the ellipsoid normal, north towards the pole
        ned = g.ecef_from_ned(lat, lon)
        normal = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
        np.testing.assert_allclose(ned[:, 2], -normal, atol=1e-12)
        assert ned[2, 0] > 0 and np.allclose(ned.T @ ned, np.eye(3))
