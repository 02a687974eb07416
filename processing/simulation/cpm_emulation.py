"""Emulation of the CPM's in-flight solution: the "before" of the CPM_* frames and TXT table.

Choice: the navigation part (velocity and attitude) is the truth plus the errors the old
filter makes, modelled from their causes; the air-data part is computed from the simulated
ADP and IMU frames by the old, simpler algorithm.  Running a full old-style Kalman filter
would add nothing a user of the "before" product could tell apart, and the error model keeps
each cause visible in ``truth_extra['cpm_errors']``.

Errors of the old algorithm (Foster & Chan 2012, sections 3 and 9):

* GPS lag fixed at 100 ms instead of the true, wandering lag: the GPS reference it matches is
  off by ``a (0.1 s - lag)``.
* The two antenna velocities are averaged (no lever arm): the reference is the velocity of
  the antenna mid-point ``C_nb (w_nb x r_mid)`` plus the mean flexure velocity.
* The velocity error the filter follows (time constant 1 s) tilts the attitude by its rate of
  change over g, and an uncalibrated accelerometer bias / cross-axis error is absorbed as a
  tilt (``eps x (C f) = C b``), both through the filter's 20 s attitude time constant.
* Heading wanders ~0.12 deg (Gauss-Markov, 300 s) with bursts of a few tenths of a degree in
  banked turns (Fig. 17: 0.13 deg RMS, bursts of a few tenths).
* Air data: declared nominal probe calibration and lever arm (rigid, no flex); temperature is
  the thermistor minus dynamic heating with recovery 0.70 and no housing-lag correction; TAS
  from q and p with that uncorrected temperature (three fixed-point passes).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.signal import lfilter

from processing import frames
from processing.simulation.constellation import wing_up_normals_body
from processing.simulation.effects import REFERENCE_INSTALLATION, SensorConfig

OLD_GPS_LAG_S = 0.100
EPOCH_S = 0.2
VELOCITY_TAU_S = 1.0
ATTITUDE_TAU_S = 20.0
HEADING_SIGMA_DEG = 0.12
HEADING_TAU_S = 300.0
TURN_BURST_SIGMA_DEG = 0.2
TURN_BURST_TAU_S = 20.0
CPM_PROCESSING_S = 0.005
GAMMA_AIR = 1.4
R_AIR_JKGK = 287.05
G0 = 9.80665
FRAME_GAP_S = 0.00025


def _lowpass(x: np.ndarray, tau_s: float) -> np.ndarray:
    """First-order low-pass along axis 0 at the epoch rate, started on the first sample."""
    phi = np.exp(-EPOCH_S / tau_s)
    return lfilter([1.0 - phi], [1.0, -phi], x, axis=0, zi=phi * x[:1])[0]


def _gauss_markov(rng, n, sigma, tau_s):
    phi = np.exp(-EPOCH_S / tau_s)
    e = rng.standard_normal(n) * sigma * np.sqrt(1.0 - phi**2)
    return lfilter([1.0], [1.0, -phi], e, zi=[phi * sigma * rng.standard_normal()])[0]


def _velocity_error(nav: dict, lag_s: np.ndarray, cfg: SensorConfig, rng) -> np.ndarray:
    """Velocity error (NED, m/s) the old filter inherits from its GPS reference."""
    r_mid = 0.5 * (cfg.gps1_pos_m + cfg.gps2_pos_m)
    n_port, n_stbd = wing_up_normals_body(cfg.dihedral_deg)
    n_mid = 0.5 * (n_port + n_stbd)
    lever = np.cross(nav["w_nb"], r_mid) + nav["flex_ddot"][:, None] * n_mid[None, :]
    raw = nav["a_ned"] * (OLD_GPS_LAG_S - lag_s)[:, None] + frames.mat_vec(nav["c_nb"], lever)
    noise = np.column_stack([_gauss_markov(rng, raw.shape[0], 0.02, 2.0) for _ in range(3)])
    return _lowpass(raw, VELOCITY_TAU_S) + noise


def _attitude_error(nav: dict, ev: np.ndarray, cfg: SensorConfig, rng) -> np.ndarray:
    """Small-angle attitude error eps (NED, rad) of the old filter."""
    da = np.gradient(ev, EPOCH_S, axis=0)
    f = nav["f_body"]
    bias_b = cfg.accel_bias_ms2[None, :] + f @ cfg.accel_cross_axis.T
    cb = frames.mat_vec(nav["c_nb"], bias_b)
    drive = da - cb
    eps = np.zeros_like(ev)
    eps[:, 0] = -drive[:, 1] / G0
    eps[:, 1] = drive[:, 0] / G0
    eps = _lowpass(eps, ATTITUDE_TAU_S)
    n = ev.shape[0]
    banked = (np.abs(nav["roll"]) > np.deg2rad(cfg.banked_roll_deg)).astype(float)
    burst = _lowpass(banked, TURN_BURST_TAU_S / 4.0)
    eps[:, 2] = np.deg2rad(
        _gauss_markov(rng, n, HEADING_SIGMA_DEG, HEADING_TAU_S)
        + burst * _gauss_markov(rng, n, TURN_BURST_SIGMA_DEG, TURN_BURST_TAU_S)
    )
    return eps


def _latest(bus_time: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the last frame that reached the bus by each time t (0 if none yet)."""
    return np.clip(np.searchsorted(bus_time, t, side="right") - 1, 0, bus_time.size - 1)


def _air_data(messages: dict, t_cpm: np.ndarray, cfg: SensorConfig):
    """Old-algorithm air data from the latest ADP frames: T (K), TAS, alpha, beta (rad)."""
    press, met = messages["ADP_PRESS"], messages["ADP_MET"]
    i = _latest(press["bus_time_s"].to_numpy(), t_cpm)
    q = np.maximum(press["q"].to_numpy()[i], 0.0)
    p_alpha = press["p_alpha"].to_numpy()[i]
    p_beta = press["p_beta"].to_numpy()[i]
    p = met["static_pressure"].to_numpy()[i]
    therm_k = met["thermistor"].to_numpy()[i] + 273.15
    ref = REFERENCE_INSTALLATION
    mach = np.sqrt(np.maximum(5.0 * ((q / p + 1.0) ** (2.0 / 7.0) - 1.0), 0.0))
    temp = therm_k
    for _ in range(3):
        tas = mach * np.sqrt(GAMMA_AIR * R_AIR_JKGK * temp)
        temp = therm_k - ref["recovery"] * tas**2 / (2.0 * cfg.cp_jkgk)
    tas = mach * np.sqrt(GAMMA_AIR * R_AIR_JKGK * temp)
    safe_q = np.where(q > 1.0, q, np.inf)
    alpha = np.deg2rad(ref["a0_deg"] + ref["a1_deg"] * p_alpha / safe_q)
    beta = np.deg2rad(ref["b0_deg"] + ref["b1_deg"] * p_beta / safe_q)
    rh = met["rh"].to_numpy()[i]
    return temp, tas, alpha, beta, p, rh


def _wind(v_ned, c_nb, w_meas, tas, alpha, beta):
    """Wind (NED) of the old algorithm: rigid nominal probe lever arm, no flex."""
    ta, tb = np.tan(alpha), np.tan(beta)
    air_b = tas[:, None] * np.column_stack([np.ones_like(ta), tb, ta])
    air_b /= np.sqrt(1.0 + ta**2 + tb**2)[:, None]
    r_probe = np.array(REFERENCE_INSTALLATION["probe_m"])
    v_probe = v_ned + frames.mat_vec(c_nb, np.cross(w_meas, r_probe))
    return v_probe - frames.mat_vec(c_nb, air_b)


def _broadcast_times(messages: dict) -> np.ndarray:
    """The CPM speaks once both boards' frames of the epoch are in, plus its processing."""
    last = []
    for board in (1, 2):
        tm = messages[f"GPS{board}_TIME"]
        frames_sent = 4 + 2 * tm["sats_used"].to_numpy()
        last.append(tm["bus_time_s"].to_numpy() + frames_sent * FRAME_GAP_S)
    return np.maximum(*last) + CPM_PROCESSING_S


def emulate_cpm(nav: dict, lag_s: np.ndarray, messages: dict, cfg: SensorConfig, rng):
    """CPM_ATT, CPM_WIND, CPM_MET frames, the TXT table and the emulated errors.

    ``nav`` holds true quantities at the GPS epochs (the solution times): ``gps_time_s``,
    ``v_ned``, ``a_ned``, ``f_body``, ``w_nb``, ``roll``, ``pitch``, ``heading``, ``lat``,
    ``lon``, ``height``, ``flex_ddot``; ``lag_s`` the true GPS lag at those epochs.
    """
    te = nav["gps_time_s"]
    nav = dict(nav, c_nb=frames.euler_to_dcm(nav["roll"], nav["pitch"], nav["heading"]))
    ev = _velocity_error(nav, lag_s, cfg, rng)
    eps = _attitude_error(nav, ev, cfg, rng)
    c_cpm = np.einsum("tij,tjk->tik", np.eye(3)[None] - frames.skew(eps), nav["c_nb"])
    roll, pitch, heading = frames.dcm_to_euler(c_cpm)
    v_cpm = nav["v_ned"] + ev
    t_cpm = _broadcast_times(messages)
    rate = messages["IMU_RATE"]
    j = _latest(rate["bus_time_s"].to_numpy(), te)
    w_meas = np.deg2rad(rate[["P", "Q", "R"]].to_numpy()[j])
    temp, tas, alpha, beta, p, rh = _air_data(messages, te, cfg)
    wind = _wind(v_cpm, c_cpm, w_meas, tas, alpha, beta)
    lat = 0.5 * (messages["GPS1_POS1"]["lat"].to_numpy() + messages["GPS2_POS1"]["lat"].to_numpy())
    lon = 0.5 * (messages["GPS1_POS1"]["lon"].to_numpy() + messages["GPS2_POS1"]["lon"].to_numpy())
    alt = 0.5 * (
        messages["GPS1_POS2"]["height"].to_numpy() + messages["GPS2_POS2"]["height"].to_numpy()
    )
    tow_ms = np.round(np.mod(te, frames.SECONDS_PER_WEEK) * 1000.0).astype(np.int64)
    out = {
        "CPM_ATT": pd.DataFrame(
            {
                "bus_time_s": t_cpm,
                "roll": np.rad2deg(roll),
                "pitch": np.rad2deg(pitch),
                "heading": np.rad2deg(heading),
                "tow_ms_low16": (tow_ms & 0xFFFF).astype(float),
            }
        ),
        "CPM_WIND": pd.DataFrame(
            {
                "bus_time_s": t_cpm + FRAME_GAP_S,
                "u": wind[:, 1],
                "v": wind[:, 0],
                "w": -wind[:, 2],
                "tas": tas,
            }
        ),
        "CPM_MET": pd.DataFrame(
            {
                "bus_time_s": t_cpm + 2 * FRAME_GAP_S,
                "temperature": temp - 273.15,
                "rh": rh,
                "static_pressure": p,
            }
        ),
    }
    txt = pd.DataFrame(
        {
            "TIME": np.mod(te, 86400.0),
            "LAT": lat,
            "LON": lon,
            "ALT": alt,
            "TEMP": temp - 273.15,
            "RH": rh,
            "PSTAT": p / 100.0,
            "TAS": tas,
            "U": wind[:, 1],
            "V": wind[:, 0],
            "W": -wind[:, 2],
            "ROLL": np.rad2deg(roll),
            "PITCH": np.rad2deg(pitch),
            "HDG": np.rad2deg(heading),
            "VN": v_cpm[:, 0],
            "VE": v_cpm[:, 1],
            "VD": v_cpm[:, 2],
            "bus_time_s": t_cpm + 2 * FRAME_GAP_S,
        }
    )
    errors = pd.DataFrame(
        {
            "epoch_gps_time_s": te,
            "roll_err_deg": np.rad2deg(frames.wrap_pi(roll - nav["roll"])),
            "pitch_err_deg": np.rad2deg(pitch - nav["pitch"]),
            "heading_err_deg": np.rad2deg(frames.wrap_pi(heading - nav["heading"])),
            "vn_err_ms": ev[:, 0],
            "ve_err_ms": ev[:, 1],
            "vd_err_ms": ev[:, 2],
            "tilt_n_rad": eps[:, 0],
            "tilt_e_rad": eps[:, 1],
            "tilt_d_rad": eps[:, 2],
        }
    )
    return out, txt, errors
