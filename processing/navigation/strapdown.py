"""Strapdown inertial navigation on the rotating WGS-84 earth.

This is Eqs. (1)-(8) of Foster & Chan (2012) generalised from a flat, non-rotating earth
to the frames of :mod:`processing.frames`: the attitude C_nb is propagated with the gyro
rate w_ib less the rotation of the local NED frame (earth rate w_ie plus transport rate
w_en), and the velocity with the full equation

    dv_n/dt = C_nb f_b - (2 w_ie + w_en) x v_n + g_n

(normal gravity g_n). Position is integrated as geodetic latitude, longitude and
ellipsoidal height.

Input semantics: sample k of ``gyro_rads`` and ``accel_ms2`` is the MEAN angular rate and
the MEAN specific force over the interval (t[k-1], t[k]] that ends at t[k], i.e. an IMU's
delta-theta and delta-v divided by the interval. Sample 0 carries no interval; its
values are not used and the output at t[0] is the initial state. Any sample rate works;
intervals may vary (a gap is integrated as one long interval).

Algorithm per interval (Savage's two-speed form reduced to one speed):

* increments dtheta = w dt, dv = f dt;
* coning and sculling corrections from the previous interval's increments,
  dtheta x dtheta_prev / 12 and (dtheta_prev x dv + dv_prev x dtheta) / 12, applied only
  when the two intervals have the same length (they assume a rate linear in time);
* rotation compensation dv + dtheta x dv / 2 in the body frame, then resolution in the
  navigation frame with the half-interval rotation of the NED frame;
* gravity, Coriolis, earth and transport rates at the mid-interval state, found by one
  predictor-corrector pass;
* attitude quaternion q_nb <- q(-zeta) * q_nb * q(phi), zeta = (w_ie + w_en) dt;
* position by the trapezoid rule on the velocity.

The per-sample kernel is plain Python compiled by numba (``@njit``); with the environment
variable ``NUMBA_DISABLE_JIT=1`` it runs as ordinary Python with the same results.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from processing import frames

_OMEGA = frames.EARTH_RATE_RADS
_A = frames.WGS84_A_M
_F = frames.WGS84_F
_E2 = frames.WGS84_E2
_GAMMA_E = frames.GAMMA_EQUATOR_MS2
_K = frames.SOMIGLIANA_K
_M = frames.GRAVITY_M
#: Coning/sculling corrections need consecutive intervals of equal length (relative).
_EQUAL_INTERVAL_TOL = 1e-3


@njit(cache=True)
def _radii(lat):
    """Meridian and prime-vertical radii (m) at geodetic latitude ``lat`` (rad)."""
    s2 = np.sin(lat) ** 2
    w = np.sqrt(1.0 - _E2 * s2)
    return _A * (1.0 - _E2) / w**3, _A / w


@njit(cache=True)
def _normal_gravity(lat, h):
    """WGS-84 normal gravity (m/s^2), same formula as ``frames.normal_gravity``."""
    s2 = np.sin(lat) ** 2
    g0 = _GAMMA_E * (1.0 + _K * s2) / np.sqrt(1.0 - _E2 * s2)
    return g0 * (1.0 - 2.0 / _A * (1.0 + _F + _M - 2.0 * _F * s2) * h + 3.0 * h * h / (_A * _A))


# Small vectors are tuples inside the kernel: numba keeps them in registers, no allocation.
@njit(cache=True)
def _add(a, b):
    """a + b for 3-tuples."""
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(cache=True)
def _scale(a, s):
    """s a for a 3-tuple."""
    return (a[0] * s, a[1] * s, a[2] * s)


@njit(cache=True)
def _cross(a, b):
    """a x b for 3-tuples."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True)
def _quat_mul(p, q):
    """Hamilton product p * q of quaternions (w, x, y, z)."""
    return (
        p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
        p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
        p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
        p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0],
    )


@njit(cache=True)
def _rotvec_quat(v):
    """Quaternion of the rotation vector ``v`` (rad); series form for small angles."""
    a2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    if a2 < 1e-8:
        # Taylor terms to a^4: the truncation error is far below double precision.
        c = 1.0 - a2 / 8.0 + a2 * a2 / 384.0
        s = 0.5 - a2 / 48.0 + a2 * a2 / 3840.0
    else:
        a = np.sqrt(a2)
        c = np.cos(0.5 * a)
        s = np.sin(0.5 * a) / a
    return (c, s * v[0], s * v[1], s * v[2])


@njit(cache=True)
def _quat_rotate(q, v):
    """C(q) v: a body vector resolved in NED by the unit quaternion q_nb."""
    w, x, y, z = q
    return (
        (w * w + x * x - y * y - z * z) * v[0]
        + 2.0 * (x * y - w * z) * v[1]
        + 2.0 * (x * z + w * y) * v[2],
        2.0 * (x * y + w * z) * v[0]
        + (w * w - x * x + y * y - z * z) * v[1]
        + 2.0 * (y * z - w * x) * v[2],
        2.0 * (x * z - w * y) * v[0]
        + 2.0 * (y * z + w * x) * v[1]
        + (w * w - x * x - y * y + z * z) * v[2],
    )


@njit(cache=True)
def _kernel(t, gyro, accel, lat0, lon0, h0, v0, q0, lat, lon, h, v, q):
    """Fill the output arrays lat, lon, h (N,), v (N, 3) and q (N, 4) from sample 0 on."""
    lat[0], lon[0], h[0] = lat0, lon0, h0
    vel = (v0[0], v0[1], v0[2])
    qnb = (q0[0], q0[1], q0[2], q0[3])
    v[0] = v0
    q[0] = q0
    dth_prev = (0.0, 0.0, 0.0)
    dv_prev = (0.0, 0.0, 0.0)
    dt_prev = -1.0
    for k in range(1, t.size):
        dt = t[k] - t[k - 1]
        dth = (gyro[k, 0] * dt, gyro[k, 1] * dt, gyro[k, 2] * dt)
        dv = (accel[k, 0] * dt, accel[k, 1] * dt, accel[k, 2] * dt)
        dv_b = _add(dv, _scale(_cross(dth, dv), 0.5))
        phi = dth
        if abs(dt - dt_prev) <= _EQUAL_INTERVAL_TOL * dt:
            phi = _add(phi, _scale(_cross(dth_prev, dth), 1.0 / 12.0))
            dv_b = _add(dv_b, _scale(_add(_cross(dth_prev, dv), _cross(dv_prev, dth)), 1.0 / 12.0))
        dv_n0 = _quat_rotate(qnb, dv_b)
        lat_m, h_m, v_m = lat[k - 1], h[k - 1], vel
        v_new = vel
        zeta = (0.0, 0.0, 0.0)
        for _ in range(2):  # pass 0 at the start state, pass 1 at the predicted mid state
            rm, rn = _radii(lat_m)
            w_ie = (_OMEGA * np.cos(lat_m), 0.0, -_OMEGA * np.sin(lat_m))
            w_en = (v_m[1] / (rn + h_m), -v_m[0] / (rm + h_m), -v_m[1] * np.tan(lat_m) / (rn + h_m))
            w_in = _add(w_ie, w_en)
            zeta = _scale(w_in, dt)
            dv_sf = _add(dv_n0, _scale(_cross(zeta, dv_n0), -0.5))
            cor = _cross(_add(w_in, w_ie), v_m)
            g = _normal_gravity(lat_m, h_m)
            v_new = _add(_add(vel, dv_sf), (-cor[0] * dt, -cor[1] * dt, (g - cor[2]) * dt))
            v_m = _scale(_add(vel, v_new), 0.5)
            lat_m = lat[k - 1] + 0.5 * dt * v_m[0] / (rm + h_m)
            h_m = h[k - 1] - 0.5 * dt * v_m[2]
        rm, rn = _radii(lat_m)
        lat[k] = lat[k - 1] + dt * v_m[0] / (rm + h_m)
        lon[k] = lon[k - 1] + dt * v_m[1] / ((rn + h_m) * np.cos(lat_m))
        h[k] = h[k - 1] - dt * v_m[2]
        vel = v_new
        qn = _quat_mul(_quat_mul(_rotvec_quat(_scale(zeta, -1.0)), qnb), _rotvec_quat(phi))
        norm = np.sqrt(qn[0] ** 2 + qn[1] ** 2 + qn[2] ** 2 + qn[3] ** 2)
        qnb = (qn[0] / norm, qn[1] / norm, qn[2] / norm, qn[3] / norm)
        for i in range(3):
            v[k, i] = vel[i]
        for i in range(4):
            q[k, i] = qnb[i]
        dth_prev, dv_prev, dt_prev = dth, dv, dt


def dcm_to_quaternion(c_nb: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a single C_nb (Shepperd's method, w >= 0)."""
    c = np.asarray(c_nb, dtype=float)
    tr = np.trace(c)
    cand = np.array([tr, c[0, 0], c[1, 1], c[2, 2]])
    i = int(np.argmax(cand))
    if i == 0:
        w = 0.5 * np.sqrt(1.0 + tr)
        q = np.array(
            [
                w,
                (c[2, 1] - c[1, 2]) / (4 * w),
                (c[0, 2] - c[2, 0]) / (4 * w),
                (c[1, 0] - c[0, 1]) / (4 * w),
            ]
        )
    elif i == 1:
        x = 0.5 * np.sqrt(1.0 + 2 * c[0, 0] - tr)
        q = np.array(
            [
                (c[2, 1] - c[1, 2]) / (4 * x),
                x,
                (c[0, 1] + c[1, 0]) / (4 * x),
                (c[0, 2] + c[2, 0]) / (4 * x),
            ]
        )
    elif i == 2:
        y = 0.5 * np.sqrt(1.0 + 2 * c[1, 1] - tr)
        q = np.array(
            [
                (c[0, 2] - c[2, 0]) / (4 * y),
                (c[0, 1] + c[1, 0]) / (4 * y),
                y,
                (c[1, 2] + c[2, 1]) / (4 * y),
            ]
        )
    else:
        z = 0.5 * np.sqrt(1.0 + 2 * c[2, 2] - tr)
        q = np.array(
            [
                (c[1, 0] - c[0, 1]) / (4 * z),
                (c[0, 2] + c[2, 0]) / (4 * z),
                (c[1, 2] + c[2, 1]) / (4 * z),
                z,
            ]
        )
    q = q if q[0] >= 0 else -q
    return q / np.linalg.norm(q)


def quaternion_to_dcm(q: np.ndarray) -> np.ndarray:
    """C_nb of quaternions (..., 4) as (..., 3, 3)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    c = np.empty(np.shape(w) + (3, 3))
    c[..., 0, 0] = w * w + x * x - y * y - z * z
    c[..., 0, 1] = 2.0 * (x * y - w * z)
    c[..., 0, 2] = 2.0 * (x * z + w * y)
    c[..., 1, 0] = 2.0 * (x * y + w * z)
    c[..., 1, 1] = w * w - x * x + y * y - z * z
    c[..., 1, 2] = 2.0 * (y * z - w * x)
    c[..., 2, 0] = 2.0 * (x * z - w * y)
    c[..., 2, 1] = 2.0 * (y * z + w * x)
    c[..., 2, 2] = w * w - x * x - y * y + z * z
    return c


def integrate(t_s, gyro_rads, accel_ms2, init: dict) -> dict:
    """Integrate mean gyro rates (rad/s, body) and mean specific forces (m/s^2, body).

    ``init``: ``lat_rad``, ``lon_rad``, ``height_m`` (ellipsoidal), ``v_ned`` (3,) m/s and
    ``c_nb`` (3, 3) at t_s[0]. Returns arrays of length N: ``lat_rad``, ``lon_rad``,
    ``height_m``, ``v_ned`` (N, 3), ``q_nb`` (N, 4), ``c_nb`` (N, 3, 3), ``roll_rad``,
    ``pitch_rad``, ``heading_rad`` (Euler 3-2-1, heading in [0, 2 pi)).
    """
    t = np.ascontiguousarray(t_s, dtype=float)
    gyro = np.ascontiguousarray(gyro_rads, dtype=float)
    accel = np.ascontiguousarray(accel_ms2, dtype=float)
    n = t.size
    if gyro.shape != (n, 3) or accel.shape != (n, 3):
        raise ValueError("gyro_rads and accel_ms2 must have shape (len(t_s), 3)")
    if n > 1 and np.any(np.diff(t) <= 0.0):
        raise ValueError("t_s must be strictly increasing")
    lat, lon, h = np.empty(n), np.empty(n), np.empty(n)
    v = np.empty((n, 3))
    q = np.empty((n, 4))
    _kernel(
        t,
        gyro,
        accel,
        float(init["lat_rad"]),
        float(init["lon_rad"]),
        float(init["height_m"]),
        np.asarray(init["v_ned"], dtype=float).reshape(3),
        dcm_to_quaternion(init["c_nb"]),
        lat,
        lon,
        h,
        v,
        q,
    )
    c_nb = quaternion_to_dcm(q)
    roll, pitch, heading = frames.dcm_to_euler(c_nb)
    return {
        "lat_rad": lat,
        "lon_rad": lon,
        "height_m": h,
        "v_ned": v,
        "q_nb": q,
        "c_nb": c_nb,
        "roll_rad": roll,
        "pitch_rad": pitch,
        "heading_rad": heading,
    }
