"""Wind: probe inertial velocity minus the air-relative velocity rotated to the earth frame.

Frames and signs are those of :mod:`processing.frames` (NED earth frame, body x forward,
y starboard, z down, ``v_n = C_nb v_b``). Arrays are ``(N, 3)`` vectors and ``(N, 3, 3)``
matrices; lever arms are ``(3,)`` in metres in body axes at the IMU.

The rigid-body relation used throughout: a point at ``r`` (body) moves relative to the IMU,
as seen in the earth frame, with ``d/dt (C_nb r) = C_nb (w_nb x r)``, ``w_nb`` being the
body's rate relative to the NED frame in body axes (gyro rate minus earth and transport
rate; the difference is ~1e-4 rad/s and negligible over a few metres).

Two formulations are provided and are equal for the same inputs (see the tests):

* :func:`wind_ned`: the vector form of the chain (probe velocity from the IMU velocity,
  the body rates and the probe lever arm, plus an optional wing-flex velocity).
* :func:`wind_from_euler`: NCAR/RAF's classic Lenschow equations as coded in nimbus
  ``gust.c`` (relative wind from TAS, attack, sideslip, pitch, roll, heading; the "boom"
  correction from pitch and heading rates for a probe on the longitudinal axis).
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from processing.frames import mat_vec

# ------------------------------------------------------------------ rigid-body kinematics


def lever_arm_velocity_ned(c_nb: np.ndarray, w_nb_body: np.ndarray,
                           r_body: np.ndarray) -> np.ndarray:
    """Velocity (m/s, NED) of a point at ``r_body`` relative to the IMU: C_nb (w_nb x r)."""
    w = np.asarray(w_nb_body, dtype=float)
    r = np.broadcast_to(np.asarray(r_body, dtype=float), w.shape)
    return mat_vec(c_nb, np.cross(w, r))


def probe_velocity_ned(v_imu_ned, c_nb, w_nb_body, r_probe_body,
                       flex_velocity_body=None) -> np.ndarray:
    """Probe inertial velocity (m/s, NED): v_imu + C_nb (w_nb x r_probe + v_flex).

    ``flex_velocity_body`` is the probe's velocity from wing bending relative to its rigid
    position (body axes, Eqs. 43-58 of the paper); None for a rigid mounting.
    """
    rel_body = np.cross(np.asarray(w_nb_body, dtype=float),
                        np.broadcast_to(np.asarray(r_probe_body, dtype=float),
                                        np.shape(w_nb_body)))
    if flex_velocity_body is not None:
        rel_body = rel_body + np.asarray(flex_velocity_body, dtype=float)
    return np.asarray(v_imu_ned, dtype=float) + mat_vec(c_nb, rel_body)


def wind_ned(v_imu_ned, c_nb, w_nb_body, r_probe_body, v_rel_body,
             flex_velocity_body=None) -> np.ndarray:
    """Wind vector (m/s, NED) = probe inertial velocity - C_nb v_rel.

    ``v_rel_body`` is the aircraft's velocity relative to the air at the probe, in body
    axes (:func:`processing.airdata.air_velocity_body`).
    """
    v_probe = probe_velocity_ned(v_imu_ned, c_nb, w_nb_body, r_probe_body, flex_velocity_body)
    return v_probe - mat_vec(c_nb, np.asarray(v_rel_body, dtype=float))


def body_rates_from_euler_rates(roll_rad, pitch_rad, roll_rate_rads, pitch_rate_rads,
                                heading_rate_rads) -> np.ndarray:
    """w_nb in body axes (rad/s) from Euler 3-2-1 angle rates.

    ``p = phi' - psi' sin(theta)``, ``q = theta' cos(phi) + psi' sin(phi) cos(theta)``,
    ``r = -theta' sin(phi) + psi' cos(phi) cos(theta)``.
    """
    sr, cr = np.sin(roll_rad), np.cos(roll_rad)
    sp, cp = np.sin(pitch_rad), np.cos(pitch_rad)
    p = roll_rate_rads - heading_rate_rads * sp
    q = pitch_rate_rads * cr + heading_rate_rads * sr * cp
    r = -pitch_rate_rads * sr + heading_rate_rads * cr * cp
    return np.stack(np.broadcast_arrays(p, q, r), axis=-1)


# ------------------------------------------------------------------ GPS antenna lever arm


def gps_rate_of_climb_at_imu(vd_gps, c_nb, w_nb_body, r_antenna_body) -> np.ndarray:
    """Rate of climb (m/s, up positive) of the IMU from a GPS antenna's down velocity.

    The antenna moves relative to the IMU with ``C_nb (w_nb x r_antenna)`` (NCAR memo,
    Cooper 2016): ``ROC_imu = -(vd_gps - [C_nb (w_nb x r_antenna)]_down)``. For an antenna
    behind the IMU (x < 0) and the nose pitching up, the antenna climbs more slowly than
    the IMU, so the correction to the GPS rate of climb is positive.
    """
    rel = lever_arm_velocity_ned(c_nb, w_nb_body, r_antenna_body)
    return -(np.asarray(vd_gps, dtype=float) - rel[..., 2])


def boomgps_rate_of_climb_at_ins(vspd_gps_ms, pitch_rad, pitch_rate_rads,
                                 boomgps_m) -> np.ndarray:
    """The memo's Euler-angle form for an antenna on the longitudinal axis (m/s, up).

    Memo convention: ``boomgps`` is the antenna's longitudinal distance from the INS,
    **negative when the antenna is behind the INS** (GV: -4.30 m), like ``boomln`` is
    positive for the radome ahead. A point at ``(x, 0, 0)`` climbs relative to the INS at
    ``x theta' cos(theta)`` exactly, so ``ROC_ins = GGVSPD - boomgps theta' cos(theta)``.
    Note: the memo's proposed gust.c line ``t = wp3 + (boomln + boomgps) thedot ch`` (and its
    wording "a negative correction is needed to wp3") applies this term with the opposite
    sign; rigid-body kinematics, the memo's own statement that the antenna "is moving upward
    more slowly than the INS", and Ranadu's ``WindProcessor`` (``GGVSPD - LG * Pdot``,
    "positive contribution for Pdot positive") give the sign used here.
    """
    return (np.asarray(vspd_gps_ms, dtype=float)
            - boomgps_m * np.asarray(pitch_rate_rads, dtype=float) * np.cos(pitch_rad))


# ------------------------------------------------------------------ NCAR / Lenschow form


def wind_from_euler(tas_ms, attack_rad, sslip_rad, pitch_rad, roll_rad, heading_rad,
                    vn_ms, ve_ms, rate_of_climb_ms, pitch_rate_rads=0.0,
                    heading_rate_rads=0.0, boom_m=0.0, boomgps_m=0.0) -> np.ndarray:
    """Wind (m/s, NED) by the Lenschow equations as in nimbus ``gust.c``.

    ``vn_ms, ve_ms`` are the ground-speed components of the INS (NCAR: VNSC/VEWC, INS
    complementary-filtered to GPS); ``rate_of_climb_ms`` the aircraft's rate of climb
    (NCAR: GGVSPD, at the GPS antenna when ``boomgps_m`` != 0, at the INS otherwise).
    ``boom_m`` (nimbus ``boomln``) is the distance of the flow sensor ahead of the INS.
    gust.c's terms (``tas_dab``, ``e f h p ab``, ``bvns bvew``, ``t``)::

        U = TAS / sqrt(1 + tan^2 a + tan^2 b)
        u_east  = -U (sin psi cos th + h + tan a p) + ve - bvew
        v_north = -U (cos psi cos th + e + tan a f) + vn - bvns
        w_up    = -U (sin th - tan b cos th sin phi - tan a cos th cos phi) + ROC_ins
                  + boomln theta' cos th

    with ``ROC_ins`` from :func:`boomgps_rate_of_climb_at_ins`. Returns (N, 3) NED.
    """
    ta, tb = np.tan(attack_rad), np.tan(sslip_rad)
    cs, ss = np.cos(heading_rad), np.sin(heading_rad)
    ch, sh = np.cos(pitch_rad), np.sin(pitch_rad)
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    tas_dab = -np.asarray(tas_ms, dtype=float) / np.sqrt(1.0 + ta**2 + tb**2)
    e = -tb * (ss * cr - cs * sh * sr)
    f = cs * sh * cr + ss * sr
    h = tb * (cs * cr + ss * sh * sr)
    p = ss * sh * cr - cs * sr
    ab = sh - tb * ch * sr - ta * ch * cr
    # boom terms: minus the probe's velocity relative to the INS (north, east)
    bvns = boom_m * (heading_rate_rads * ss * ch + pitch_rate_rads * cs * sh)
    bvew = boom_m * (pitch_rate_rads * sh * ss - heading_rate_rads * cs * ch)
    roc_ins = boomgps_rate_of_climb_at_ins(rate_of_climb_ms, pitch_rad, pitch_rate_rads,
                                           boomgps_m)
    u_east = tas_dab * (ss * ch + h + ta * p) + (ve_ms - bvew)
    v_north = tas_dab * (cs * ch + e + ta * f) + (vn_ms - bvns)
    w_up = tas_dab * ab + roc_ins + boom_m * pitch_rate_rads * ch
    return np.stack(np.broadcast_arrays(v_north, u_east, -w_up), axis=-1)


def complementary_velocity(v_ins_ms, v_gps_ms, sample_rate_hz, tau_s, order=3) -> np.ndarray:
    """INS velocity with its low frequencies replaced by GPS: v_ins + LP(v_gps - v_ins).

    The low-pass is a Butterworth of ``order`` with cut-off period ``tau_s`` (NCAR's
    ``GPS_TAU`` is 120-150 s), run forward and backward (zero phase) because a
    post-processor sees the whole flight. Works along axis 0.
    """
    v_ins = np.asarray(v_ins_ms, dtype=float)
    diff = np.asarray(v_gps_ms, dtype=float) - v_ins
    sos = signal.butter(order, 1.0 / tau_s, btype="low", fs=sample_rate_hz, output="sos")
    return v_ins + signal.sosfiltfilt(sos, diff, axis=0)


# ------------------------------------------------------------------ products


def ned_to_uvw(wind_ned_ms: np.ndarray) -> np.ndarray:
    """(u towards east, v towards north, w up), m/s, from a NED wind, shape (..., 3)."""
    w = np.asarray(wind_ned_ms, dtype=float)
    return np.stack([w[..., 1], w[..., 0], -w[..., 2]], axis=-1)


def speed_direction(u_east_ms, v_north_ms) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal speed (m/s) and meteorological direction the wind blows FROM (deg, [0, 360))."""
    u = np.asarray(u_east_ms, dtype=float)
    v = np.asarray(v_north_ms, dtype=float)
    direction = np.mod(np.degrees(np.arctan2(-u, -v)), 360.0)
    return np.hypot(u, v), direction


def uv_from_speed_direction(speed_ms, direction_from_deg) -> tuple[np.ndarray, np.ndarray]:
    """(u east, v north), m/s, from speed and the direction the wind blows from (deg)."""
    d = np.radians(direction_from_deg)
    s = np.asarray(speed_ms, dtype=float)
    return -s * np.sin(d), -s * np.cos(d)


def direction_difference_deg(a_deg, b_deg) -> np.ndarray:
    """a - b wrapped into [-180, 180) degrees."""
    return np.mod(np.asarray(a_deg, dtype=float) - b_deg + 180.0, 360.0) - 180.0
