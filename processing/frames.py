"""Frames, rotations, earth model and sign conventions: the one place that owns them.

Conventions (fixed once for the whole project):

* Earth (navigation) frame ``n``: local-level North-East-Down (NED) at the vehicle.
* Body frame ``b``: origin at the IMU, x forward, y towards the starboard wing, z down.
* Attitude: Euler 3-2-1 (heading psi about z, then pitch theta about y, then roll phi
  about x), angles in radians inside the code, degrees only at the edges (columns ``*_deg``).
* ``C_nb`` rotates body coordinates into NED: ``v_n = C_nb @ v_b``.
* Gyros sense the body's rate relative to inertial space, ``w_ib_b``; accelerometers
  sense specific force ``f_b = C_bn (a_n - g_n)`` (Eq. 48 of Foster & Chan 2012): at rest
  and level ``f_b = (0, 0, -g)``.
* Velocity equation on the rotating WGS-84 earth::

      dv_n/dt = C_nb f_b - (2 w_ie_n + w_en_n) x v_n + g_n

  with ``g_n = (0, 0, gamma(lat, h))`` normal gravity (gravitation plus centrifugal).
* Wind products: ``u`` towards east, ``v`` towards north, ``w`` up (meteorological); inside
  the chain the wind vector is NED like every other vector.

All functions are vectorised: angle arguments may be scalars or arrays of shape ``(N,)``;
matrices come back with shape ``(..., 3, 3)``.
"""

from __future__ import annotations

import numpy as np

# GPS-UTC conversions live in processing.timescale (leap-second table); these names stay
# importable from here for the code that uses them.
from processing.timescale import GPS_EPOCH_UNIX_S, gps_seconds_to_utc  # noqa: F401
from processing.timescale import unix_to_gps as utc_unix_to_gps_seconds  # noqa: F401

# WGS-84 (NIMA TR8350.2)
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
EARTH_RATE_RADS = 7.292115e-5
GAMMA_EQUATOR_MS2 = 9.7803253359
SOMIGLIANA_K = 0.00193185265241
GRAVITY_M = 0.00344978650684  # omega^2 a^2 b / GM

# GPS (GPS epoch and GPS-UTC conversions with the leap-second table: processing.timescale)
SECONDS_PER_WEEK = 604800.0
L1_WAVELENGTH_M = 0.190294


def euler_to_dcm(roll, pitch, heading) -> np.ndarray:
    """C_nb (body to NED) from Euler 3-2-1 angles in radians."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    ch, sh = np.cos(heading), np.sin(heading)
    c = np.empty(np.broadcast(cr, cp, ch).shape + (3, 3))
    c[..., 0, 0] = cp * ch
    c[..., 0, 1] = sr * sp * ch - cr * sh
    c[..., 0, 2] = cr * sp * ch + sr * sh
    c[..., 1, 0] = cp * sh
    c[..., 1, 1] = sr * sp * sh + cr * ch
    c[..., 1, 2] = cr * sp * sh - sr * ch
    c[..., 2, 0] = -sp
    c[..., 2, 1] = sr * cp
    c[..., 2, 2] = cr * cp
    return c


def dcm_to_euler(c_nb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, heading) in radians from C_nb; heading in [0, 2 pi)."""
    roll = np.arctan2(c_nb[..., 2, 1], c_nb[..., 2, 2])
    pitch = -np.arcsin(np.clip(c_nb[..., 2, 0], -1.0, 1.0))
    heading = np.mod(np.arctan2(c_nb[..., 1, 0], c_nb[..., 0, 0]), 2.0 * np.pi)
    return roll, pitch, heading


def skew(w: np.ndarray) -> np.ndarray:
    """Cross-product matrix w^x (Eq. 31) of vectors with shape (..., 3)."""
    w = np.asarray(w, dtype=float)
    s = np.zeros(w.shape[:-1] + (3, 3))
    s[..., 0, 1] = -w[..., 2]
    s[..., 0, 2] = w[..., 1]
    s[..., 1, 0] = w[..., 2]
    s[..., 1, 2] = -w[..., 0]
    s[..., 2, 0] = -w[..., 1]
    s[..., 2, 1] = w[..., 0]
    return s


def roll_matrix(angle) -> np.ndarray:
    """C_21 of Eq. 52: a frame rolled about x by ``angle`` (rad), applied to frame-1 vectors."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.zeros(np.shape(angle) + (3, 3))
    m[..., 0, 0] = 1.0
    m[..., 1, 1] = c
    m[..., 1, 2] = s
    m[..., 2, 1] = -s
    m[..., 2, 2] = c
    return m


def mat_vec(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product: (..., 3, 3) @ (..., 3) -> (..., 3)."""
    return np.einsum("...ij,...j->...i", m, v)


def mat_t_vec(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched transposed product m^T v (e.g. NED to body with C_nb)."""
    return np.einsum("...ji,...j->...i", m, v)


def radii_of_curvature(lat_rad) -> tuple[np.ndarray, np.ndarray]:
    """(M, N): meridian and prime-vertical radii of curvature of WGS-84, metres."""
    s2 = np.sin(lat_rad) ** 2
    w = np.sqrt(1.0 - WGS84_E2 * s2)
    n = WGS84_A_M / w
    m = WGS84_A_M * (1.0 - WGS84_E2) / w**3
    return m, n


def normal_gravity(lat_rad, height_m) -> np.ndarray:
    """WGS-84 normal gravity magnitude (m/s^2) at geodetic latitude and ellipsoidal height."""
    s2 = np.sin(lat_rad) ** 2
    g0 = GAMMA_EQUATOR_MS2 * (1.0 + SOMIGLIANA_K * s2) / np.sqrt(1.0 - WGS84_E2 * s2)
    h = np.asarray(height_m, dtype=float)
    return g0 * (
        1.0
        - 2.0 / WGS84_A_M * (1.0 + WGS84_F + GRAVITY_M - 2.0 * WGS84_F * s2) * h
        + 3.0 * h**2 / WGS84_A_M**2
    )


def earth_rate_ned(lat_rad) -> np.ndarray:
    """w_ie in NED (rad/s), shape (..., 3)."""
    lat = np.asarray(lat_rad, dtype=float)
    out = np.zeros(lat.shape + (3,))
    out[..., 0] = EARTH_RATE_RADS * np.cos(lat)
    out[..., 2] = -EARTH_RATE_RADS * np.sin(lat)
    return out


def transport_rate_ned(lat_rad, height_m, v_ned: np.ndarray) -> np.ndarray:
    """w_en, the rotation of the NED frame over the ellipsoid (rad/s), shape (..., 3)."""
    m, n = radii_of_curvature(lat_rad)
    out = np.zeros(np.shape(v_ned))
    out[..., 0] = v_ned[..., 1] / (n + height_m)
    out[..., 1] = -v_ned[..., 0] / (m + height_m)
    out[..., 2] = -v_ned[..., 1] * np.tan(lat_rad) / (n + height_m)
    return out


def position_rates(lat_rad, height_m, v_ned: np.ndarray):
    """(dlat/dt, dlon/dt, dh/dt) in rad/s, rad/s, m/s from NED velocity."""
    m, n = radii_of_curvature(lat_rad)
    dlat = v_ned[..., 0] / (m + height_m)
    dlon = v_ned[..., 1] / ((n + height_m) * np.cos(lat_rad))
    return dlat, dlon, -v_ned[..., 2]


def gravity_ned(lat_rad, height_m) -> np.ndarray:
    """g_n = (0, 0, gamma) in m/s^2, shape (..., 3)."""
    g = normal_gravity(lat_rad, height_m)
    out = np.zeros(np.shape(g) + (3,))
    out[..., 2] = g
    return out


def cross_axis_matrix(angles_rad) -> np.ndarray:
    """The 3x3 sensor cross-axis matrix of Eqs. 14, 26 and 49 from the six angles
    (dpsi1, dtheta1, dpsi2, dphi2, dtheta3, dphi3), rad.

    Row i is sensor i's error from the other two axes: for the gyros ``dP = Q dpsi1 - R
    dtheta1``, ``dQ = -P dpsi2 + R dphi2``, ``dR = P dtheta3 - Q dphi3``; the accelerometers'
    mu has the same layout.
    """
    a = np.asarray(angles_rad, dtype=float)
    return np.array([[0.0, a[0], -a[1]], [-a[2], 0.0, a[3]], [a[4], -a[5], 0.0]])


def cross_axis_angles(m: np.ndarray) -> np.ndarray:
    """The six angles (rad) of a cross-axis matrix's off-diagonal (the inverse of
    :func:`cross_axis_matrix`)."""
    m = np.asarray(m, dtype=float)
    return np.array([m[0, 1], -m[0, 2], -m[1, 0], m[1, 2], m[2, 0], -m[2, 1]])


def cross_axis_in_rotated_frame(angles_rad, delta_rad) -> np.ndarray:
    """A triad's six cross-axis angles relative to a body frame turned by the small rotation
    ``delta`` (rad; a vector's coordinates there are ``x - delta x x``).

    The triad reads ``(I + M) x = (I + M + [delta x]) x'``, so each pair of angles that a
    rotation moves together (phi2/phi3 about x, theta1/theta3 about y, psi1/psi2 about z)
    moves by that component of ``-delta``.
    """
    return cross_axis_angles(cross_axis_matrix(angles_rad) + skew(np.asarray(delta_rad, float)))


def imu_reference_rotation(baseline_true_m, baseline_declared_m, accel_angles_rad) -> np.ndarray:
    """The rotation (rad) from a true body frame to the one filter 1 estimates the IMU in.

    The carrier-phase attitude puts the *declared* antenna baseline where the true one
    points, which turns the frame about the two axes across the baseline by the declared
    positions' error (1 cm across an 18 m baseline: 0.56 mrad). About the baseline itself
    (pitch, for wing-tip antennas) the accelerometer triad is the reference: its rotation
    part about that axis is zero in filter 1's frame (see docs/frames.md, "The pitch
    reference"). Cross-axis angles compare with a truth only in the same frame.
    """
    bt = np.asarray(baseline_true_m, float)
    bd = np.asarray(baseline_declared_m, float)
    u = bt / np.linalg.norm(bt)
    across = np.cross(bd - bt, bt) / float(np.dot(bt, bt))
    across -= u * float(np.dot(across, u))
    m = cross_axis_matrix(accel_angles_rad)
    w = 0.5 * np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return across - u * float(np.dot(w, u))


def wrap_pi(angle):
    """Wrap angles (rad) into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


