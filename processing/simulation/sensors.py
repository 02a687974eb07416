"""Sensor models of the simulator: a Truth becomes the physical sensor streams of the bus.

``simulate_sensors(truth, cfg)`` returns one table per CAN message (columns: ``bus_time_s``,
the true GPS time at which the frame reaches the logger, then exactly the DBC signal names in
the DBC units, unquantised; the bus writer applies the logger clock and quantises), the 5 Hz
TXT table of the in-flight solution, and truth tables of every true per-sensor quantity.

Models (equation numbers from Foster & Chan 2012; frames per ``processing.frames``):

* IMU, 40 Hz: mean rate / mean specific force over the 25 ms ending at each sample (exact
  integral of a cubic spline through the truth), plus bias with Gauss-Markov drift,
  cross-axis (Eqs. 14, 25-26) and white noise.
* GPS, two boards, epochs every 200 ms of GPS time: antenna velocity
  ``v + C_nb (w_nb x (r + d n) + d' n)`` with the TRUE antenna position and the flexure along
  the wing normal n (Eqs. 30, 45), taken at ``epoch - lag(t)``; antenna position with
  correlated metre-level errors; per-satellite accumulated carrier phase from the exact range
  to each antenna (falling as the range grows, or growing with ``SensorConfig.phase_sign =
  +1``), a per-board clock, an integer ambiguity per lock, wing masking and
  undetected slips.  Frames arrive 22 ms + U(0, 100) ms after the epoch.  The lag is one
  series shared by both boards (same receiver and firmware) and applies to the velocity only:
  the position is that of the epoch (the paper's lag is the velocity's, section 3.2).
* Air-data probe: pressures at 20 Hz from the air-relative velocity at the probe head
  (compressible impact pressure, linear flow-angle calibration with the TRUE A0/B0);
  thermistor by the sensor + housing model of Eqs. 59-62 (exact discretisation, lfilter);
  probe accelerometers at 40 Hz per Eqs. 46-52.  ADP samples lag their stamps by
  ``adp_time_offset``.
* CPM_* frames and the TXT table: ``cpm_emulation``.

With a model-mismatch configuration (``SensorConfig.mismatch``, ``mismatch.py``) the GPS
velocity and probe pressure noise are partly Gauss-Markov, the lag has steps, and the boards
report the nominal accuracy rather than the drawn one; each from its own random stream, so
the nominal draws are unchanged.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.interpolate import CubicSpline
from scipy.signal import cont2discrete, lfilter, lfilter_zi, ss2tf

from processing import airdata, frames
from processing.simulation import constellation as cst
from processing.simulation.cpm_emulation import emulate_cpm
from processing.simulation.effects import SensorConfig
from processing.simulation.truth import Truth

#: Time one 8-byte CAN frame occupies on a 500 kbit/s bus (about 125 bits with stuffing).
FRAME_GAP_S = 0.00025
GPS_EPOCH_MS = 200
#: Truth kept unused at each end so lags and offsets up to this never leave it (s).
GPS_LAG_MARGIN_S = 0.25
ADP_OFFSET_MARGIN_S = 0.10
GAMMA_AIR = 1.4
R_AIR_JKGK = 287.05
PHASE_MODULUS_CYCLES = 2.0**24
SPEED_OF_LIGHT_MS = 299_792_458.0

#: DBC ranges (physical units) of the fields whose saturation a status bit reports.
RATE_RANGE_DPS = (-163.84, 163.835)
ACCEL_RANGE_MS2 = (-65.536, 65.534)

STATUS_VALID = 0x01
STATUS_SATURATED = 0x02
STATUS_HEATER = 0x02


@dataclass
class SensorStreams:
    """What the sensors put on the bus, plus the truth behind it.

    ``messages``: DBC message name -> DataFrame (``bus_time_s`` + the DBC signal names, DBC
    units).  ``txt``: the 5 Hz TXT table (``TIME LAT LON ALT TEMP RH PSTAT TAS U V W ROLL
    PITCH HDG VN VE VD`` + ``bus_time_s``).  ``truth_extra``: true per-sensor values
    (``gps_lag``, ``imu_errors``, ``gps_antennas``, ``gps_phase``, ``gps_clock``,
    ``cycle_slips``, ``adp``, ``adp_accel``, ``cpm_errors``, ``parameters``).
    """

    messages: dict[str, pd.DataFrame]
    txt: pd.DataFrame
    truth_extra: dict[str, pd.DataFrame]
    config: SensorConfig


def _rng(cfg: SensorConfig, stream: str) -> np.random.Generator:
    """An independent generator per random stream, so switching one effect keeps the rest."""
    return np.random.default_rng([cfg.seed, zlib.crc32(stream.encode()), 0x5E5])


def gauss_markov(rng: np.random.Generator, n: int, dt_s: float, sigma, tau_s: float, k: int = 1):
    """Stationary first-order Gauss-Markov samples, shape (n, k), via lfilter."""
    phi = np.exp(-dt_s / tau_s)
    e = rng.standard_normal((n, k))
    x0 = rng.standard_normal((1, k))
    gain = np.sqrt(1.0 - phi**2)
    out = lfilter([gain], [1.0, -phi], e, axis=0, zi=phi * x0)[0]
    return out * np.asarray(sigma, dtype=float)


def thermistor_response(dt_s: float, t_in, lambda_s: float, lambda_e: float, alpha: float):
    """Thermistor output of Eqs. 59-62 for an input sampled every ``dt_s`` (any units).

    States (T, T_E): dT/dt = -lambda_s (T - (1-alpha) T_A - alpha T_E),
    dT_E/dt = -lambda_e (T_E - T_A).  Discretised exactly for an input that is linear between
    samples (first-order hold), started in equilibrium with the first input.
    """
    t_in = np.asarray(t_in, dtype=float)
    if lambda_e == 0.0:
        # A housing that never changes temperature holds T_E at its start value; only the
        # thermistor pole is left (lfilter_zi cannot start a pole at z = 1).
        y = _lfilter_equilibrium(np.array([[-lambda_s]]), np.array([[lambda_s]]), dt_s, t_in)
        return (1.0 - alpha) * y + alpha * t_in[0]
    a = np.array([[-lambda_s, alpha * lambda_s], [0.0, -lambda_e]])
    b = np.array([[(1.0 - alpha) * lambda_s], [lambda_e]])
    return _lfilter_equilibrium(a, b, dt_s, t_in)


def _lfilter_equilibrium(a, b, dt_s, u):
    """Output x[0] of dx/dt = a x + b u, FOH-discretised, started in equilibrium with u[0]."""
    c = np.zeros((1, a.shape[0]))
    c[0, 0] = 1.0
    ad, bd, cd, dd, _ = cont2discrete((a, b, c, np.zeros((1, 1))), dt_s, method="foh")
    num, den = ss2tf(ad, bd, cd, dd)
    num = np.atleast_1d(np.squeeze(num))
    zi = lfilter_zi(num, den) * u[0]
    return lfilter(num, den, u, zi=zi)[0]


class _Kinematics:
    """Truth arrays on the truth grid and the kinematics of points on the airframe."""

    def __init__(self, truth: Truth, cfg: SensorConfig):
        tab = truth.table
        gps_t = tab["gps_time_s"].to_numpy(float)
        self.dt = 1.0 / float(truth.rate_hz)
        # Internal times are seconds since a whole GPS second: GPS seconds near 1.3e9 carry
        # only 0.24 us resolution, enough to spoil 25 ms differences of an integral at 1e-5.
        self.t_ref = float(np.floor(gps_t[0]))
        rel = gps_t - self.t_ref
        uniform = rel[0] + np.arange(rel.size) * self.dt
        self.t = uniform if np.max(np.abs(rel - uniform)) < 1e-6 else rel
        self.roll = tab["roll_rad"].to_numpy(float)
        self.pitch = tab["pitch_rad"].to_numpy(float)
        self.heading = tab["heading_rad"].to_numpy(float)
        self.c_nb = frames.euler_to_dcm(self.roll, self.pitch, self.heading)
        self.lat = tab["lat_rad"].to_numpy(float)
        self.lon = tab["lon_rad"].to_numpy(float)
        self.h = tab["height_m"].to_numpy(float)
        self.v = _cols(tab, "vn_ms", "ve_ms", "vd_ms")
        self.a = _cols(tab, "an_ms2", "ae_ms2", "ad_ms2")
        self.w_nb = _cols(tab, "wnb_x_rads", "wnb_y_rads", "wnb_z_rads")
        self.w_ib = _cols(tab, "p_rads", "q_rads", "r_rads")
        self.wdot_nb = _cols(tab, "wdot_x_rads2", "wdot_y_rads2", "wdot_z_rads2")
        # The earth and transport part of w_ib changes slowly; its derivative is taken
        # numerically so the lever-arm terms use the inertial angular acceleration.
        self.wdot_ib = self.wdot_nb + np.gradient(self.w_ib - self.w_nb, self.t, axis=0)
        self.f = _cols(tab, "fx_ms2", "fy_ms2", "fz_ms2")
        self.wind = _cols(tab, "wind_n_ms", "wind_e_ms", "wind_d_ms")
        self.p = tab["static_pressure_pa"].to_numpy(float)
        self.temp_k = tab["static_temperature_k"].to_numpy(float)
        self.rh = tab["rh_pct"].to_numpy(float)
        g = cfg.flex_gain
        self.d = g * tab["flex_d_m"].to_numpy(float)
        self.dd = g * tab["flex_ddot_ms"].to_numpy(float)
        self.ddd = g * tab["flex_dddot_ms2"].to_numpy(float)
        self.n_port, self.n_stbd = cst.wing_up_normals_body(cfg.dihedral_deg)

    def spline(self, y) -> CubicSpline:
        """Cubic spline through a truth-grid array (first axis = time)."""
        return CubicSpline(self.t, y, axis=0)

    def point_offset_body(self, r_b, n_b) -> np.ndarray:
        """Position of a wing point relative to the IMU, body axes (Eqs. 43-44)."""
        return r_b[None, :] + self.d[:, None] * n_b[None, :]

    def point_velocity_ned(self, r_b, n_b) -> np.ndarray:
        """Earth-relative velocity of a flexing wing point (Eq. 45), NED m/s."""
        rel = np.cross(self.w_nb, self.point_offset_body(r_b, n_b))
        rel += self.dd[:, None] * n_b[None, :]
        return self.v + frames.mat_vec(self.c_nb, rel)

    def point_specific_force_body(self, r_b, n_b) -> np.ndarray:
        """Specific force at a flexing wing point in body axes (Eqs. 46, 48), m/s^2."""
        r = self.point_offset_body(r_b, n_b)
        w = self.w_ib
        flex_v = self.dd[:, None] * n_b[None, :]
        return (
            self.f
            + np.cross(self.wdot_ib, r)
            + np.cross(w, np.cross(w, r))
            + self.ddd[:, None] * n_b[None, :]
            + 2.0 * np.cross(w, flex_v)
        )

    def point_ned_offset(self, r_b, n_b) -> np.ndarray:
        """NED vector from the IMU to a wing point, m."""
        return frames.mat_vec(self.c_nb, self.point_offset_body(r_b, n_b))


def _cols(tab: pd.DataFrame, *names: str) -> np.ndarray:
    return np.column_stack([tab[n].to_numpy(float) for n in names])


def window_mean(spline: CubicSpline, t_end, width_s: float) -> np.ndarray:
    """Mean of a splined signal over [t_end - width, t_end] (what an averaging sensor reports)."""
    anti = spline.antiderivative()
    return (anti(t_end) - anti(np.asarray(t_end) - width_s)) / width_s


def _grid(t_first: float, t_last: float, period_s: float, phase_s: float) -> np.ndarray:
    """Instants phase + k period (GPS seconds) inside [t_first, t_last]."""
    k0 = np.ceil((t_first - phase_s) / period_s)
    k1 = np.floor((t_last - phase_s) / period_s)
    return phase_s + np.arange(k0, k1 + 1) * period_s


def _status(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Valid bit always set; saturated bit where any channel is outside the field's range."""
    sat = np.any((values < lo) | (values > hi), axis=1)
    return (STATUS_VALID | np.where(sat, STATUS_SATURATED, 0)).astype(float)


def _seq(n: int, start: int) -> np.ndarray:
    return ((start + np.arange(n)) % 256).astype(float)


# --------------------------------------------------------------------------------- IMU


def _imu(k: _Kinematics, cfg: SensorConfig):
    """IMU_RATE, IMU_ACCEL (40 Hz) and IMU_STATUS (1 Hz) with their true errors."""
    rng = _rng(cfg, "imu")
    period = 1.0 / cfg.imu_rate_hz
    t = _grid(k.t[0] + period, k.t[-1], period, rng.uniform(0.0, period))
    n = t.size
    w = window_mean(k.spline(k.w_ib), t, period)
    f = window_mean(k.spline(k.f), t, period)
    drift = gauss_markov(rng, n, period, cfg.gyro_drift_sigma_rads, cfg.gyro_drift_tau_s, 3)
    bias_g = cfg.gyro_bias_rads[None, :] + drift
    w_meas = w + bias_g + w @ cfg.gyro_cross_axis.T
    w_meas += cfg.gyro_noise_rads * rng.standard_normal((n, 3))
    f_meas = f + cfg.accel_bias_ms2[None, :] + f @ cfg.accel_cross_axis.T
    f_meas += cfg.accel_noise_ms2 * rng.standard_normal((n, 3))
    rate_dps = np.rad2deg(w_meas)
    seq = _seq(n, int(rng.integers(0, 256)))
    t_abs = k.t_ref + t
    rate = pd.DataFrame(
        {
            "bus_time_s": t_abs + FRAME_GAP_S,
            "seq": seq,
            "status": _status(rate_dps, *RATE_RANGE_DPS),
            "P": np.clip(rate_dps[:, 0], *RATE_RANGE_DPS),
            "Q": np.clip(rate_dps[:, 1], *RATE_RANGE_DPS),
            "R": np.clip(rate_dps[:, 2], *RATE_RANGE_DPS),
        }
    )
    accel = pd.DataFrame(
        {
            "bus_time_s": t_abs + 2.0 * FRAME_GAP_S,
            "seq": seq,
            "status": _status(f_meas, *ACCEL_RANGE_MS2),
            "ax": np.clip(f_meas[:, 0], *ACCEL_RANGE_MS2),
            "ay": np.clip(f_meas[:, 1], *ACCEL_RANGE_MS2),
            "az": np.clip(f_meas[:, 2], *ACCEL_RANGE_MS2),
        }
    )
    counter = int(rng.integers(0, 2**20)) + np.arange(n)
    every = int(round(cfg.imu_rate_hz))
    pick = counter % every == 0
    tc = t[pick] - t[0]
    status = pd.DataFrame(
        {
            "bus_time_s": t_abs[pick] + 3.0 * FRAME_GAP_S,
            "temperature": 28.0
            + 6.0 * (1.0 - np.exp(-tc / 1800.0))
            + 0.05 * rng.standard_normal(tc.size),
            "bit_flags": np.zeros(tc.size),
            "cycle_counter": counter[pick].astype(float),
        }
    )
    errors = pd.DataFrame(
        {
            "gps_time_s": t_abs,
            "gyro_bias_x_rads": bias_g[:, 0],
            "gyro_bias_y_rads": bias_g[:, 1],
            "gyro_bias_z_rads": bias_g[:, 2],
            "accel_bias_x_ms2": np.full(n, cfg.accel_bias_ms2[0]),
            "accel_bias_y_ms2": np.full(n, cfg.accel_bias_ms2[1]),
            "accel_bias_z_ms2": np.full(n, cfg.accel_bias_ms2[2]),
            "true_p_rads": w[:, 0],
            "true_q_rads": w[:, 1],
            "true_r_rads": w[:, 2],
            "true_fx_ms2": f[:, 0],
            "true_fy_ms2": f[:, 1],
            "true_fz_ms2": f[:, 2],
        }
    )
    return {"IMU_RATE": rate, "IMU_ACCEL": accel, "IMU_STATUS": status}, errors


# --------------------------------------------------------------------------------- GPS


def _gps_epochs(k: _Kinematics, cfg: SensorConfig) -> np.ndarray:
    """Epoch times (integer ms of GPS time) for which the lagged velocity lies in the truth.

    ``t_ref`` is a whole second, so epochs relative to it stay multiples of 200 ms.
    """
    # A fixed margin keeps the epochs (and so every random draw) the same whatever the lag.
    margin_ms = 1000.0 * max(GPS_LAG_MARGIN_S, cfg.gps_lag_max_s) + 1.0
    ref_ms = int(k.t_ref) * 1000
    first = int(np.ceil((k.t[0] * 1000.0 + margin_ms) / GPS_EPOCH_MS))
    last = int(np.floor(k.t[-1] * 1000.0 / GPS_EPOCH_MS))
    return ref_ms + np.arange(first, last + 1, dtype=np.int64) * GPS_EPOCH_MS


def _gps_lag(cfg: SensorConfig, n: int) -> np.ndarray:
    """Lag of the GPS velocity at each epoch (s): OU around the mean, plus steps of random
    sign at random epochs (``gps_lag_steps_per_h``, 0 by default), clipped to its range."""
    if cfg.gps_lag_mean_s == 0.0:
        return np.zeros(n)
    dt = GPS_EPOCH_MS / 1000.0
    rng = _rng(cfg, "gps_lag")
    wander = gauss_markov(rng, n, dt, cfg.gps_lag_sigma_s, cfg.gps_lag_tau_s)[:, 0]
    if cfg.gps_lag_steps_per_h > 0.0:
        srng = _rng(cfg, "gps_lag_steps")
        step = srng.random(n) < cfg.gps_lag_steps_per_h * dt / 3600.0
        wander = wander + np.cumsum(step * srng.choice([-1.0, 1.0], n)) * cfg.gps_lag_step_s
    return np.clip(cfg.gps_lag_mean_s + wander, cfg.gps_lag_min_s, cfg.gps_lag_max_s)


def coloured_noise(white: np.ndarray, sigma, rng: np.random.Generator, dt_s: float,
                   tau_s: float, fraction: float) -> np.ndarray:
    """Noise of std ``sigma`` from ``white`` (standard normals times sigma, shape (n, k)),
    of which ``fraction`` of the variance is first-order Gauss-Markov with ``tau_s`` (drawn
    from ``rng``); fraction 0 returns ``white`` itself, so the nominal draws stay."""
    if fraction <= 0.0:
        return white
    n, k = white.shape
    gm = gauss_markov(rng, n, dt_s, sigma, tau_s, k)
    return np.sqrt(1.0 - fraction) * white + np.sqrt(fraction) * gm


def _position_errors(cfg: SensorConfig, n: int) -> list[np.ndarray]:
    """(N, E, D) position errors (m) of the two boards: mostly common, partly independent."""
    dt = GPS_EPOCH_MS / 1000.0
    sig = np.array([cfg.gps_pos_sigma_h_m, cfg.gps_pos_sigma_h_m, cfg.gps_pos_sigma_v_m])
    c = cfg.gps_pos_common_fraction
    common = gauss_markov(_rng(cfg, "gps_pos_common"), n, dt, sig, cfg.gps_pos_tau_s, 3)
    out = []
    for board in (1, 2):
        own = gauss_markov(_rng(cfg, f"gps_pos_{board}"), n, dt, sig, cfg.gps_pos_tau_s, 3)
        out.append(np.sqrt(c) * common + np.sqrt(1.0 - c) * own)
    return out


def _ned_to_geodetic(lat, lon, h, d_ned):
    """Geodetic position of a point at a small NED offset (m) from (lat, lon, h)."""
    m, n = frames.radii_of_curvature(lat)
    return (
        lat + d_ned[:, 0] / (m + h),
        lon + d_ned[:, 1] / ((n + h) * np.cos(lat)),
        h - d_ned[:, 2],
    )


def _clock_cycles(cfg: SensorConfig, board: int, t_s: np.ndarray) -> np.ndarray:
    """Receiver clock term of one board in cycles: offset + drifting frequency error."""
    rng = _rng(cfg, f"gps_clock_{board}")
    dt = np.diff(t_s, prepend=t_s[0])
    freq = rng.normal(0.0, 5e-8) + np.cumsum(rng.normal(0.0, 2e-11, t_s.size))
    bias_s = np.cumsum(freq * dt)
    return rng.uniform(0.0, PHASE_MODULUS_CYCLES) + bias_s * SPEED_OF_LIGHT_MS / (
        frames.L1_WAVELENGTH_M
    )


def _lock_segments(tracked: np.ndarray):
    """Per (epoch, sat): lock-start flags and lock segment index (0 before the first lock)."""
    prev = np.vstack([np.zeros((1, tracked.shape[1]), bool), tracked[:-1]])
    start = tracked & ~prev
    return start, np.cumsum(start, axis=0)


def _undetected_slips(cfg, board, tracked, banked) -> np.ndarray:
    """Integer jumps (cycles) per (epoch, sat) at the configured rate in banked flight."""
    rng = _rng(cfg, f"cycle_slips_{board}")
    t_n, s_n = tracked.shape
    jumps = np.zeros((t_n, s_n))
    p = cfg.cycle_slip_rate_per_min * (GPS_EPOCH_MS / 1000.0) / 60.0
    counts = tracked.sum(axis=1)
    event = banked & (counts > 0) & (rng.random(t_n) < p)
    rows = np.flatnonzero(event)
    if rows.size == 0:
        return jumps
    # Pick the k-th tracked satellite of each event row, k uniform over the tracked ones.
    pick = np.floor(rng.random(rows.size) * counts[rows]).astype(int)
    rank = np.cumsum(tracked[rows], axis=1) - 1
    cols = np.argmax((rank == pick[:, None]) & tracked[rows], axis=1)
    size = rng.choice(np.array([-2.0, -1.0, 1.0, 2.0]), size=rows.size)
    jumps[rows, cols] = size
    return jumps


@dataclass
class _EpochGeometry:
    """What both boards share at the GPS epochs: times, the sky, the IMU's pose."""

    epoch_ms: np.ndarray
    te: np.ndarray  # internal seconds (relative to the truth's t_ref)
    te_abs: np.ndarray  # GPS seconds
    lag_s: np.ndarray
    prn: np.ndarray
    sat_ecef: np.ndarray
    los: np.ndarray
    el: np.ndarray
    az: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    rx_ecef: np.ndarray
    c_en: np.ndarray
    c_nb: np.ndarray
    banked: np.ndarray

    @property
    def tow_ms(self) -> np.ndarray:
        return np.mod(self.epoch_ms, int(frames.SECONDS_PER_WEEK * 1000))

    @property
    def week(self) -> np.ndarray:
        return self.epoch_ms // int(frames.SECONDS_PER_WEEK * 1000)

    @property
    def tag(self) -> np.ndarray:
        """Epoch tag of the SV and PHASE frames: low 8 bits of TOW / 200 ms."""
        return ((self.tow_ms // GPS_EPOCH_MS) & 0xFF).astype(float)


def _epoch_geometry(k: _Kinematics, cfg: SensorConfig) -> _EpochGeometry:
    epoch_ms = _gps_epochs(k, cfg)
    te = (epoch_ms - int(k.t_ref) * 1000) / 1000.0
    sky = cst.Constellation(cfg.seed)
    # Satellite positions from the exact integer time of week (GPS seconds lose precision).
    sat = sky.positions_ecef(np.mod(epoch_ms, int(frames.SECONDS_PER_WEEK * 1000)) / 1000.0)
    lat, lon, h = (np.interp(te, k.t, x) for x in (k.lat, k.lon, k.h))
    rx_ecef = cst.geodetic_to_ecef(lat, lon, h)
    los, el, az, _ = cst.line_of_sight(sat, rx_ecef, lat, lon)
    roll = np.interp(te, k.t, k.roll)
    return _EpochGeometry(
        epoch_ms=epoch_ms,
        te=te,
        te_abs=epoch_ms / 1000.0,
        lag_s=_gps_lag(cfg, te.size),
        prn=sky.prn,
        sat_ecef=sat,
        los=los,
        el=el,
        az=az,
        lat=lat,
        lon=lon,
        h=h,
        rx_ecef=rx_ecef,
        c_en=cst.ned_to_ecef_matrix(lat, lon),
        c_nb=k.spline(k.c_nb.reshape(-1, 9))(te).reshape(-1, 3, 3),
        banked=np.abs(roll) > np.deg2rad(cfg.banked_roll_deg),
    )


def _board_navigation(k, cfg, geo: _EpochGeometry, r_b, n_b, pos_err, rng, board: int) -> dict:
    """Reported (lagged, noisy) velocity and position of one antenna, with their truth."""
    n_ep = geo.te.size
    v_spline = k.spline(k.point_velocity_ned(r_b, n_b))
    v_lagged = v_spline(geo.te - geo.lag_s)
    sigma = np.array([cfg.gps_vel_noise_h_ms, cfg.gps_vel_noise_h_ms, cfg.gps_vel_noise_v_ms])
    white = rng.standard_normal((n_ep, 3)) * sigma
    v_err = coloured_noise(white, sigma, _rng(cfg, f"gps_vel_colour_{board}"),
                           GPS_EPOCH_MS / 1000.0, cfg.gps_vel_tau_s,
                           cfg.gps_vel_coloured_fraction)
    offset = k.spline(k.point_ned_offset(r_b, n_b))(geo.te)
    a_lat, a_lon, a_h = _ned_to_geodetic(geo.lat, geo.lon, geo.h, offset)
    r_lat, r_lon, r_h = _ned_to_geodetic(a_lat, a_lon, a_h, pos_err)
    return {
        "v_true": v_spline(geo.te),
        "v_lagged": v_lagged,
        "v_rep": v_lagged + v_err,
        "offset": offset,
        "antenna": (a_lat, a_lon, a_h),
        "reported": (r_lat, r_lon, r_h),
        "pos_err": pos_err,
    }


def _board_phase(cfg, board, geo: _EpochGeometry, n_b, offset, rng) -> dict:
    """Tracking, lock counts, ambiguities, slips and accumulated phase of one board."""
    n_ep, n_sat = geo.el.shape
    up_ned = frames.mat_vec(geo.c_nb, np.broadcast_to(n_b, (n_ep, 3)))
    wing_el = cst.elevation_above_plane(geo.los, up_ned)
    tracked = cst.tracked_mask(geo.el, wing_el, cfg.elevation_mask_deg, cfg.wing_mask_deg)
    ant_ecef = geo.rx_ecef + frames.mat_vec(geo.c_en, offset)
    rho = np.linalg.norm(geo.sat_ecef - ant_ecef[:, None, :], axis=-1)
    start, segment = _lock_segments(tracked)
    lock_count = np.mod(rng.integers(0, 256, size=n_sat)[None, :] + segment, 256)
    table = rng.integers(-(2**23), 2**23, size=(n_ep + 1, n_sat))
    ambiguity = np.take_along_axis(table, segment, axis=0).astype(float)
    jumps = _undetected_slips(cfg, board, tracked, geo.banked)
    slip_total = np.cumsum(jumps, axis=0)
    clock = _clock_cycles(cfg, board, geo.te)
    lam = frames.L1_WAVELENGTH_M
    if cfg.phase_sign not in (1, -1):
        raise ValueError(f"SensorConfig.phase_sign must be +1 or -1, not {cfg.phase_sign!r}")
    geometric = cfg.phase_sign * rho / lam
    noise = rng.standard_normal(rho.shape) * cfg.phase_noise_m / lam
    total = geometric + clock[:, None] + ambiguity + slip_total + noise
    cn0 = 37.0 + 11.0 * np.sin(wing_el) + 0.7 * rng.standard_normal(wing_el.shape)
    return {
        "tracked": tracked,
        "wing_el": wing_el,
        "geometric": geometric,
        "start": start,
        "lock_count": lock_count,
        "ambiguity": ambiguity,
        "jumps": jumps,
        "slip_total": slip_total,
        "clock": clock,
        "phase": np.mod(total, PHASE_MODULUS_CYCLES),
        "cn0": np.clip(cn0, 20.0, 55.0),
    }


def _board_frames(cfg, board, geo: _EpochGeometry, nav: dict, ph: dict, rng) -> dict:
    """The board's frames in the spec's order: TIME, VEL, POS1, POS2, then SV/PHASE pairs."""
    n_ep = geo.te.size
    prefix = f"GPS{board}_"
    delay = cfg.gps_serial_delay_s + rng.uniform(0.0, cfg.gps_processing_delay_max_s, n_ep)
    arrival = geo.te_abs + delay
    tracked = ph["tracked"]
    n_used = tracked.sum(axis=1).astype(float)
    gap = FRAME_GAP_S
    v, (lat, lon, h) = nav["v_rep"], nav["reported"]
    out = {
        prefix + "TIME": pd.DataFrame(
            {
                "bus_time_s": arrival,
                "week": geo.week.astype(float),
                "tow_ms": geo.tow_ms.astype(float),
                "sats_used": n_used,
                "fix": np.where(n_used >= 4, 3.0, 0.0),
            }
        ),
        prefix + "VEL": pd.DataFrame(
            {"bus_time_s": arrival + gap, "vn": v[:, 0], "ve": v[:, 1], "vd": v[:, 2]}
        ),
        prefix + "POS1": pd.DataFrame(
            {"bus_time_s": arrival + 2 * gap, "lat": np.rad2deg(lat), "lon": np.rad2deg(lon)}
        ),
        prefix + "POS2": pd.DataFrame(
            {
                "bus_time_s": arrival + 3 * gap,
                "height": h,
                "hacc": np.full(n_ep, cfg.gps_reported_hacc_m or cfg.gps_pos_sigma_h_m),
                "sacc": np.full(n_ep, cfg.gps_reported_sacc_ms or 1.2 * cfg.gps_vel_noise_h_ms),
            }
        ),
    }
    ei, si = np.nonzero(tracked)
    rank = (np.cumsum(tracked, axis=1) - 1)[ei, si]
    prn = geo.prn[si].astype(float)
    out[prefix + "SV"] = pd.DataFrame(
        {
            "bus_time_s": arrival[ei] + (4 + 2 * rank) * gap,
            "prn": prn,
            "epoch_tag": geo.tag[ei],
            "los_n": geo.los[ei, si, 0],
            "los_e": geo.los[ei, si, 1],
            "los_d": geo.los[ei, si, 2],
        }
    )
    out[prefix + "PHASE"] = pd.DataFrame(
        {
            "bus_time_s": arrival[ei] + (5 + 2 * rank) * gap,
            "prn": prn,
            "epoch_tag": geo.tag[ei],
            "lock_count": ph["lock_count"][ei, si].astype(float),
            "cn0": ph["cn0"][ei, si],
            "phase": ph["phase"][ei, si],
        }
    )
    return out


def _board_truth(board, geo: _EpochGeometry, nav: dict, ph: dict) -> dict:
    """Truth tables of one board: antenna, per-satellite phase terms, clock, slips."""
    a_lat, a_lon, a_h = nav["antenna"]
    cols = {"epoch_gps_time_s": geo.te_abs, "board": board}
    for i, ax in enumerate("ned"):
        cols[f"v{ax}_true_ms"] = nav["v_true"][:, i]
        cols[f"v{ax}_lagged_ms"] = nav["v_lagged"][:, i]
        cols[f"pos_err_{ax}_m"] = nav["pos_err"][:, i]
        cols[f"offset_{ax}_m"] = nav["offset"][:, i]
    cols.update({"lat_rad": a_lat, "lon_rad": a_lon, "height_m": a_h})
    ei, si = np.nonzero(ph["tracked"])
    phase = pd.DataFrame(
        {
            "epoch_gps_time_s": geo.te_abs[ei],
            "board": board,
            "prn": geo.prn[si],
            "geometric_cycles": ph["geometric"][ei, si],
            "ambiguity_cycles": ph["ambiguity"][ei, si],
            "slip_total_cycles": ph["slip_total"][ei, si],
            "lock_start": ph["start"][ei, si],
            "elevation_deg": np.rad2deg(geo.el[ei, si]),
            "azimuth_deg": np.rad2deg(geo.az[ei, si]),
            "wing_elevation_deg": np.rad2deg(ph["wing_el"][ei, si]),
        }
    )
    je, js = np.nonzero(ph["jumps"])
    return {
        "gps_antennas": pd.DataFrame(cols),
        "gps_phase": phase,
        "gps_clock": pd.DataFrame(
            {"epoch_gps_time_s": geo.te_abs, "board": board, "clock_cycles": ph["clock"]}
        ),
        "cycle_slips": pd.DataFrame(
            {
                "epoch_gps_time_s": geo.te_abs[je],
                "board": board,
                "prn": geo.prn[js],
                "jump_cycles": ph["jumps"][je, js],
            }
        ),
    }


def _gps(k: _Kinematics, cfg: SensorConfig):
    """All GPS1_* and GPS2_* frames, the truth behind them, and the epochs (internal s)."""
    geo = _epoch_geometry(k, cfg)
    pos_err = _position_errors(cfg, geo.te.size)
    messages, parts = {}, []
    boards = ((1, cfg.gps1_pos_m, k.n_port), (2, cfg.gps2_pos_m, k.n_stbd))
    for board, r_b, n_b in boards:
        rng = _rng(cfg, f"gps_board_{board}")
        nav = _board_navigation(k, cfg, geo, r_b, n_b, pos_err[board - 1], rng, board)
        ph = _board_phase(cfg, board, geo, n_b, nav["offset"], rng)
        messages.update(_board_frames(cfg, board, geo, nav, ph, rng))
        parts.append(_board_truth(board, geo, nav, ph))
    extra = {"gps_lag": pd.DataFrame({"epoch_gps_time_s": geo.te_abs, "lag_s": geo.lag_s})}
    for name in parts[0]:
        extra[name] = pd.concat([p[name] for p in parts], ignore_index=True)
    return messages, extra, geo.te


# --------------------------------------------------------------------------------- ADP


def impact_pressure(p_pa, mach, gamma=GAMMA_AIR):
    """Compressible (subsonic) impact pressure p((1 + (g-1)/2 M^2)^(g/(g-1)) - 1), Pa."""
    return p_pa * ((1.0 + 0.5 * (gamma - 1.0) * mach**2) ** (gamma / (gamma - 1.0)) - 1.0)


def _adp_air(k: _Kinematics, cfg: SensorConfig, ts: np.ndarray):
    """TAS (m/s), alpha, beta (rad) at the probe head and true static state at times ts."""
    v_probe = k.point_velocity_ned(cfg.probe_pos_m, k.n_stbd)
    air_b = frames.mat_t_vec(k.c_nb, v_probe - k.wind)
    air = k.spline(air_b)(ts)
    tas = np.linalg.norm(air, axis=1)
    alpha = np.arctan2(air[:, 2], air[:, 0])
    beta = np.arctan2(air[:, 1], air[:, 0])
    # Dynamic heating in the humid air's own c_p (1 % of water vapour raises it by ~0.9 %).
    cp = airdata.moist_air_from_rh(k.rh, k.temp_k, k.p).cp_j_kg_k
    recovery_k = k.temp_k + cfg.recovery * np.linalg.norm(air_b, axis=1) ** 2 / (2.0 * cp)
    return tas, alpha, beta, recovery_k


def _adp(k: _Kinematics, cfg: SensorConfig):
    """ADP_PRESS, ADP_MET (20 Hz), ADP_ACCEL (40 Hz) and their truth."""
    rng = _rng(cfg, "adp")
    period = 1.0 / cfg.adp_accel_rate_hz
    per_met = int(round(cfg.adp_accel_rate_hz / cfg.adp_rate_hz))
    # Fixed margins keep the sample grid the same whatever the offset (same random draws).
    first = k.t[0] + period + max(cfg.adp_time_offset_s, ADP_OFFSET_MARGIN_S)
    last = k.t[-1] - max(-cfg.adp_time_offset_s, ADP_OFFSET_MARGIN_S)
    tc = _grid(first, last, period, rng.uniform(0, period))
    ts = tc - cfg.adp_time_offset_s
    is_met = np.arange(tc.size) % per_met == 0
    tm, tsm = tc[is_met], ts[is_met]
    n_m = tm.size
    tas, alpha, beta, rec_grid = _adp_air(k, cfg, tsm)
    p_true = np.interp(tsm, k.t, k.p)
    temp_true = np.interp(tsm, k.t, k.temp_k)
    # Moist air: the speed of sound and the pitot relation use the humid gas constants.
    moist = airdata.moist_air_from_rh(np.interp(tsm, k.t, k.rh), temp_true, p_true)
    mach = tas / np.sqrt(moist.gamma * moist.r_j_kg_k * temp_true)
    q_true = impact_pressure(p_true, mach, moist.gamma)
    alpha_deg, beta_deg = np.rad2deg(alpha), np.rad2deg(beta)
    crng, dt_m = _rng(cfg, "adp_colour"), 1.0 / cfg.adp_rate_hz
    tau_p, frac_p = cfg.pressure_tau_s, cfg.pressure_coloured_fraction

    def noise(sigma: float) -> np.ndarray:
        white = sigma * rng.standard_normal(n_m)
        return coloured_noise(white[:, None], sigma, crng, dt_m, tau_p, frac_p)[:, 0]

    q = q_true + noise(cfg.q_noise_pa)
    p_alpha = q_true * (alpha_deg - cfg.a0_deg) / cfg.a1_deg
    p_beta = q_true * (beta_deg - cfg.b0_deg) / cfg.b1_deg
    p_alpha += noise(cfg.p_flow_noise_pa)
    p_beta += noise(cfg.p_flow_noise_pa)
    therm_grid = thermistor_response(k.dt, rec_grid, cfg.lambda_s, cfg.lambda_e, cfg.alpha_housing)
    therm_true_k = k.spline(therm_grid)(tsm)
    therm_c = therm_true_k - 273.15 + cfg.thermistor_noise_c * rng.standard_normal(n_m)
    rh = np.clip(np.interp(tsm, k.t, k.rh) + cfg.rh_noise_pct * rng.standard_normal(n_m), 0, 100)
    static = p_true + noise(cfg.static_noise_pa)
    heater = np.where(temp_true < 278.15, STATUS_HEATER, 0)
    seq_m = _seq(n_m, int(rng.integers(0, 256)))
    press = pd.DataFrame(
        {
            "bus_time_s": k.t_ref + tm + FRAME_GAP_S,
            "seq": seq_m,
            "status": (STATUS_VALID | heater).astype(float),
            "q": q,
            "p_alpha": p_alpha,
            "p_beta": p_beta,
        }
    )
    met = pd.DataFrame(
        {
            "bus_time_s": k.t_ref + tm + 2 * FRAME_GAP_S,
            "static_pressure": static,
            "thermistor": therm_c,
            "rh": rh,
            "seq": seq_m,
        }
    )
    accel, accel_truth = _adp_accel(k, cfg, rng, tc, ts, period)
    truth = pd.DataFrame(
        {
            "sample_gps_time_s": k.t_ref + tsm,
            "tas_probe_ms": tas,
            "alpha_probe_deg": alpha_deg,
            "beta_probe_deg": beta_deg,
            "q_true_pa": q_true,
            "mach": mach,
            "static_pressure_pa": p_true,
            "static_temperature_k": temp_true,
            "thermistor_input_k": k.spline(rec_grid)(tsm),
            "thermistor_true_k": therm_true_k,
        }
    )
    return {"ADP_PRESS": press, "ADP_MET": met, "ADP_ACCEL": accel}, truth, accel_truth


def _adp_accel(k, cfg, rng, tc, ts, period):
    """ADP_ACCEL: probe specific force in the rolled probe frame (Eqs. 46-52)."""
    f_body = k.point_specific_force_body(cfg.probe_pos_m, k.n_stbd)
    roll = np.deg2rad(cfg.accel_roll_deg) + cfg.flex_roll_gain_rad_per_m * k.d
    f_probe = frames.mat_vec(frames.roll_matrix(roll), f_body)
    a2 = window_mean(k.spline(f_probe), ts, period)
    n = ts.size
    meas = cfg.adp_accel_bias_ms2[None, :] + a2 + a2 @ cfg.adp_accel_cross_axis.T
    meas += cfg.adp_accel_noise_ms2 * rng.standard_normal((n, 3))
    frame = pd.DataFrame(
        {
            "bus_time_s": k.t_ref + tc + 3 * FRAME_GAP_S,
            "seq": _seq(n, int(rng.integers(0, 256))),
            "status": _status(meas, *ACCEL_RANGE_MS2),
            "ax": np.clip(meas[:, 0], *ACCEL_RANGE_MS2),
            "ay": np.clip(meas[:, 1], *ACCEL_RANGE_MS2),
            "az": np.clip(meas[:, 2], *ACCEL_RANGE_MS2),
        }
    )
    truth = pd.DataFrame(
        {
            "sample_gps_time_s": k.t_ref + ts,
            "true_ax_ms2": a2[:, 0],
            "true_ay_ms2": a2[:, 1],
            "true_az_ms2": a2[:, 2],
            "flex_d_m": np.interp(ts, k.t, k.d),
            "probe_roll_rad": np.interp(ts, k.t, roll),
        }
    )
    return frame, truth


# --------------------------------------------------------------------------------- all


def _parameters(cfg: SensorConfig) -> pd.DataFrame:
    """The constant true parameters as a long table (name, value, unit)."""
    rows = [("gps_lag_mean_s", cfg.gps_lag_mean_s, "s")]
    for name, vec, unit in (
        ("gyro_bias0", cfg.gyro_bias_rads, "rad/s"),
        ("accel_bias", cfg.accel_bias_ms2, "m/s^2"),
        ("adp_accel_bias", cfg.adp_accel_bias_ms2, "m/s^2"),
        ("gps1_pos", cfg.gps1_pos_m, "m"),
        ("gps2_pos", cfg.gps2_pos_m, "m"),
        ("probe_pos", cfg.probe_pos_m, "m"),
    ):
        rows += [(f"{name}_{ax}", float(v), unit) for ax, v in zip("xyz", vec, strict=True)]
    for name, mat in (
        ("gyro_cross_axis", cfg.gyro_cross_axis),
        ("accel_cross_axis", cfg.accel_cross_axis),
        ("adp_accel_cross_axis", cfg.adp_accel_cross_axis),
    ):
        rows += [(f"{name}_{i}{j}", float(mat[i, j]), "rad") for i in range(3) for j in range(3)]
    rows += [
        ("a0_deg", cfg.a0_deg, "deg"),
        ("a1_deg", cfg.a1_deg, "deg"),
        ("b0_deg", cfg.b0_deg, "deg"),
        ("b1_deg", cfg.b1_deg, "deg"),
        ("adp_time_offset_s", cfg.adp_time_offset_s, "s"),
        ("lambda_s", cfg.lambda_s, "1/s"),
        ("lambda_e", cfg.lambda_e, "1/s"),
        ("alpha_housing", cfg.alpha_housing, "-"),
        ("recovery", cfg.recovery, "-"),
        ("flex_gain", cfg.flex_gain, "-"),
        ("flex_roll_gain_rad_per_m", cfg.flex_roll_gain_rad_per_m, "rad/m"),
        ("cycle_slip_rate_per_min", cfg.cycle_slip_rate_per_min, "1/min"),
        ("logger_drift_ppm", cfg.logger_drift_ppm, "ppm"),
    ]
    return pd.DataFrame(rows, columns=["name", "value", "unit"])


def _nav_at(k: _Kinematics, t_s: np.ndarray) -> dict[str, np.ndarray]:
    """True navigation quantities at internal times ``t_s``, for the CPM emulation."""
    c = k.spline(k.c_nb.reshape(-1, 9))(t_s).reshape(-1, 3, 3)
    roll, pitch, heading = frames.dcm_to_euler(c)
    return {
        "gps_time_s": k.t_ref + t_s,
        "v_ned": k.spline(k.v)(t_s),
        "a_ned": k.spline(k.a)(t_s),
        "f_body": k.spline(k.f)(t_s),
        "w_nb": k.spline(k.w_nb)(t_s),
        "roll": roll,
        "pitch": pitch,
        "heading": heading,
        "lat": np.interp(t_s, k.t, k.lat),
        "lon": np.interp(t_s, k.t, k.lon),
        "height": np.interp(t_s, k.t, k.h),
        "flex_ddot": np.interp(t_s, k.t, k.dd),
    }


def simulate_sensors(truth: Truth, cfg: SensorConfig) -> SensorStreams:
    """Physical sensor streams for one flight (see the module docstring)."""
    k = _Kinematics(truth, cfg)
    messages, imu_err = _imu(k, cfg)
    gps_msgs, gps_extra, epochs = _gps(k, cfg)
    messages.update(gps_msgs)
    adp_msgs, adp_truth, adp_accel_truth = _adp(k, cfg)
    messages.update(adp_msgs)
    lag = gps_extra["gps_lag"]
    nav = _nav_at(k, epochs)
    cpm_msgs, txt, cpm_err = emulate_cpm(
        nav, lag["lag_s"].to_numpy(), messages, cfg, _rng(cfg, "cpm")
    )
    messages.update(cpm_msgs)
    extra = {
        "imu_errors": imu_err,
        **gps_extra,
        "adp": adp_truth,
        "adp_accel": adp_accel_truth,
        "cpm_errors": cpm_err,
        "parameters": _parameters(cfg),
    }
    return SensorStreams(messages=messages, txt=txt, truth_extra=extra, config=cfg)
