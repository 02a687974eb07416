"""Strapdown integrator alone: analytic motions on the rotating WGS-84 earth."""

from __future__ import annotations

import time

import numpy as np
import pytest

from processing import frames
from processing.navigation import strapdown

LAT = np.deg2rad(22.31)
LON = np.deg2rad(113.92)
RATE_HZ = 40.0


def _stationary_init(c_nb: np.ndarray) -> dict:
    return {"lat_rad": LAT, "lon_rad": LON, "height_m": 10.0, "v_ned": np.zeros(3), "c_nb": c_nb}


def _attitude_error_rad(c_true: np.ndarray, c_est: np.ndarray) -> np.ndarray:
    """Angle of the (small) rotation between two DCM histories, from its skew part."""
    d = np.einsum("nji,njk->nik", c_true, c_est)
    vee = np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]], -1)
    return np.arcsin(np.clip(0.5 * np.linalg.norm(vee, axis=1), 0.0, 1.0))


def _interval_means(fun, t: np.ndarray, nodes: int = 8) -> np.ndarray:
    """Mean of fun(t) (-> (M, 3)) over each interval (t[k-1], t[k]] by Gauss-Legendre."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    out = np.zeros((t.size, 3))
    a, b = t[:-1], t[1:]
    for xi, wi in zip(x, w, strict=True):
        out[1:] += 0.5 * wi * fun(0.5 * (b - a) * xi + 0.5 * (b + a))
    return out


def test_kernel_earth_model_matches_frames():
    lat = np.linspace(-1.5, 1.5, 7)
    for la in lat:
        m, n = frames.radii_of_curvature(la)
        assert strapdown._radii(la) == pytest.approx((m, n), rel=1e-14)
        for h in (0.0, 3000.0, 12000.0):
            assert strapdown._normal_gravity(la, h) == pytest.approx(
                float(frames.normal_gravity(la, h)), rel=1e-14
            )


def test_quaternion_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(50):
        r, p, h = rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), rng.uniform(0, 2 * np.pi)
        c = frames.euler_to_dcm(r, p, h)
        q = strapdown.dcm_to_quaternion(c)
        np.testing.assert_allclose(strapdown.quaternion_to_dcm(q), c, atol=1e-14)


def test_stationary_one_hour_stays_put():
    """At rest, gyro = C_bn w_ie and accel = -C_bn g_n: nothing may move in 1 h.

    The vertical channel is unstable (time constant ~570 s), so rounding errors grow by
    ~e^6 in an hour; 1 mm/s and 1 cm are still far above what that produces.
    """
    t = np.arange(0.0, 3600.0 + 1e-9, 1.0 / RATE_HZ)
    c_nb = frames.euler_to_dcm(np.deg2rad(2.0), np.deg2rad(-1.0), np.deg2rad(250.0))
    gyro = np.tile(c_nb.T @ frames.earth_rate_ned(LAT), (t.size, 1))
    accel = np.tile(-c_nb.T @ frames.gravity_ned(LAT, 10.0), (t.size, 1))
    out = strapdown.integrate(t, gyro, accel, _stationary_init(c_nb))
    assert np.abs(out["v_ned"]).max() < 1e-3
    assert abs(out["height_m"][-1] - 10.0) < 1e-2
    assert abs(out["lat_rad"][-1] - LAT) * 6.4e6 < 1e-2
    assert _attitude_error_rad(np.broadcast_to(c_nb, out["c_nb"].shape), out["c_nb"]).max() < 1e-9


def test_constant_yaw_rate_on_the_ground():
    """Level turntable at 10 deg/s for 10 min: heading = psi0 + w t, roll = pitch = 0.

    Gyro means are analytic (the earth rate rotates in body axes); the only approximation is
    the one-interval attitude algorithm, whose error for this motion is < 1e-9 rad.
    """
    w = np.deg2rad(10.0)
    psi0 = 0.3
    t = np.arange(0.0, 600.0 + 1e-9, 1.0 / RATE_HZ)
    w_n, _, w_d = frames.earth_rate_ned(LAT)
    gyro = np.zeros((t.size, 3))
    dt = np.diff(t)
    s1, s0 = np.sin(psi0 + w * t[1:]), np.sin(psi0 + w * t[:-1])
    c1, c0 = np.cos(psi0 + w * t[1:]), np.cos(psi0 + w * t[:-1])
    # body x = (cos psi, sin psi, 0) in NED, body y = (-sin psi, cos psi, 0): w_ie resolved.
    gyro[1:, 0] = w_n * (s1 - s0) / (w * dt)
    gyro[1:, 1] = w_n * (c1 - c0) / (w * dt)
    gyro[1:, 2] = w_d + w  # body z is NED down when level
    g = float(frames.normal_gravity(LAT, 10.0))
    accel = np.tile([0.0, 0.0, -g], (t.size, 1))
    out = strapdown.integrate(t, gyro, accel, _stationary_init(frames.euler_to_dcm(0.0, 0.0, psi0)))
    truth = frames.euler_to_dcm(np.zeros(t.size), np.zeros(t.size), psi0 + w * t)
    assert _attitude_error_rad(truth, out["c_nb"]).max() < 1e-8
    assert np.abs(out["v_ned"]).max() < 1e-4


def _coning_errors(rate_hz: float) -> tuple[float, float]:
    """Largest attitude (rad) and velocity (m/s) errors over 60 s of coning, at rest.

    Coning half-angle 1 deg at 2 Hz:

    C_nb(t) = exp(-[w_ie x] t) C_ib(t) with the coning quaternion
    q_ib = (cos(b/2), 0, sin(b/2) cos(W t), sin(b/2) sin(W t)), whose body rate is
    (-2 sin^2(b/2) W, -W sin b sin(W t), W sin b cos(W t)); the inputs are the exact interval
    means (Gauss-Legendre), the specific force is -C_bn g_n.
    """
    b, om = np.deg2rad(1.0), 2.0 * np.pi * 2.0
    c, s = np.cos(b / 2), np.sin(b / 2)
    w_ie = frames.earth_rate_ned(LAT)
    k = frames.skew(w_ie / np.linalg.norm(w_ie))
    g_n = frames.gravity_ned(LAT, 10.0)

    def c_nb(tt):
        q = np.stack(
            [np.full_like(tt, c), np.zeros_like(tt), s * np.cos(om * tt), s * np.sin(om * tt)], -1
        )
        ang = (np.linalg.norm(w_ie) * tt)[:, None, None]
        c_ni = np.eye(3) - np.sin(ang) * k + (1.0 - np.cos(ang)) * (k @ k)  # Rodrigues
        return c_ni @ strapdown.quaternion_to_dcm(q)

    def gyro_at(tt):
        return np.stack(
            [
                np.full_like(tt, -2 * s * s * om),
                -om * np.sin(b) * np.sin(om * tt),
                om * np.sin(b) * np.cos(om * tt),
            ],
            -1,
        )

    def accel_at(tt):
        return -np.einsum("nji,j->ni", c_nb(tt), g_n)

    t = np.arange(0.0, 60.0 + 1e-9, 1.0 / rate_hz)
    out = strapdown.integrate(
        t,
        _interval_means(gyro_at, t),
        _interval_means(accel_at, t),
        _stationary_init(c_nb(np.zeros(1))[0]),
    )
    att = float(_attitude_error_rad(c_nb(t), out["c_nb"]).max())
    return att, float(np.abs(out["v_ned"]).max())


def test_coning_motion_on_the_rotating_earth():
    """Coning at 2 Hz is a hard case for a 40 Hz update (W dt = 0.31 rad).

    Without a coning correction a one-interval algorithm drifts by about
    W b^2 / 2 (W dt)^2 / 6 = 3e-5 rad/s (2e-3 rad in the minute) and its error falls as
    dt^2. With the previous-interval correction the drift is 6e-7 rad/s (< 5e-5 rad in the
    minute) and the error falls as dt^4: doubling the rate must gain more than 10x. The
    velocity error is the tilt error times g integrated: < g x 5e-5 rad x 60 s / 2 = 0.015 m/s.
    """
    (att40, vel40), (att80, vel80) = _coning_errors(40.0), _coning_errors(80.0)
    assert att40 < 5e-5
    assert att80 < att40 / 10.0
    assert vel40 < 0.015
    assert vel80 < vel40 / 10.0


def test_input_validation():
    t = np.arange(5.0)
    with pytest.raises(ValueError):
        strapdown.integrate(t, np.zeros((4, 3)), np.zeros((5, 3)), _stationary_init(np.eye(3)))
    with pytest.raises(ValueError):
        strapdown.integrate(
            t[::-1], np.zeros((5, 3)), np.zeros((5, 3)), _stationary_init(np.eye(3))
        )


def test_four_hours_at_40_hz_under_two_seconds():
    """576k samples (4 h at 40 Hz) after compilation (``benchmarks/navigation.py`` prints
    the speed of the whole navigation chain)."""
    n = 576_000
    t = np.arange(n) / RATE_HZ
    gyro = np.tile(frames.earth_rate_ned(LAT), (n, 1))
    gyro[:, 2] += 0.01 * np.sin(0.1 * t)
    accel = np.tile([0.0, 0.0, -9.79], (n, 1))
    strapdown.integrate(t[:10], gyro[:10], accel[:10], _stationary_init(np.eye(3)))
    start = time.perf_counter()
    strapdown.integrate(t, gyro, accel, _stationary_init(np.eye(3)))
    assert time.perf_counter() - start < 2.0
