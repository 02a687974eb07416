"""Kalman filter 1: IMU/GPS velocity matching on the rotating WGS-84 earth (sections 2.1, 3).

An error-state (indirect, closed-loop) Kalman filter runs on top of the strapdown of
:mod:`processing.navigation.strapdown`. The nominal navigation state is integrated at the
IMU rate from corrected sensor data; the filter estimates the errors of that state and of the
sensor model, and after every measurement epoch the estimates are fed back into the nominal
and reset to zero.

Error state (each block switchable; ``delta = estimate - truth``):

======================  ====  ==========================================================
block                   size  meaning
======================  ====  ==========================================================
attitude ``psi``        3     NED rotation error, ``C_nb,true = (I + [psi x]) C_nb,est``
velocity                3     NED velocity error (m/s)
position (optional)     3     NED position error (m)
``gyro_bias``           3     P0, Q0, R0 of Eq. 14 (rad/s)
``gyro_cross_axis``     6     the Eq. 14 angles (dpsi1, dtheta1, dpsi2, dphi2, dtheta3, dphi3)
``accel_bias``          3     eta of Eq. 25 (m/s^2)
``accel_cross_axis``    6     the Eq. 26 angles of mu, same order
``gps_lag``             1     dt_g of Eq. 28 (s)
======================  ====  ==========================================================

Sensor model (Eqs. 14, 25-26): ``w_meas = (I + M_g) w + b_g``, ``f_meas = (I + mu) f + eta``;
the nominal corrects with its estimates, ``w = (I + M_g)^-1 (w_meas - b_g)``.

Error dynamics: the psi-angle model on NED (Titterton & Weston, 2nd ed., Sect. 12.3.1; Groves
2013, Sect. 14.2.4), which adds to the paper's flat-earth Eqs. 11-13 the earth rate, the
transport rate and Coriolis::

    psi'  = -w_in x psi + dw_in - C_nb dw_ib
    dv'   =  f_n x psi + C_nb df_b - (2 w_ie + w_en) x dv - (2 dw_ie + dw_en) x v + dg
    dp'   =  dv

with ``dw_ib = -db_g - G(w) dM_g``, ``df_b = -deta - G(f) dmu`` (Eqs. 14, 27), ``dw_en`` from
the velocity (and latitude) error, ``dw_ie`` from the latitude error and ``dg_D = 2 g / R
dp_D``. The transition matrix of each epoch interval is the product of ``I + F dt`` over its
IMU steps, so it carries the second-order couplings (gyro bias -> attitude -> velocity)
within the 200 ms interval.

Measurements at each GPS epoch t_n (processed at the first IMU sample t_k >= t_n):

* velocity, Eq. 28 with the lag as a state: the GPS velocity is that of the antenna at
  ``t_n - dt_g``; the IMU velocity there is ``v(t_k) - a L + 1/2 j L^2`` with
  ``L = dt_g + (t_k - t_n)`` (so the 25 ms IMU granularity the paper mentions is removed),
  ``a`` and ``j`` the value at t_k and the slope of the least-squares line through the
  NED accelerations of the last eight IMU cycles. (The paper's Eq. 28 writes ``-1/2 j dt_g^2``
  with a_n the eight-cycle mean, i.e. referred to the middle of the window; the Taylor
  expansion about t_k used here gives ``+1/2 j L^2`` with ``a`` evaluated at t_k.)
  Three ways of using the two antennas (``MEAS_MODES``):

  - ``average``: the old method, the mean of the two antenna velocities taken as the IMU's;
  - ``rigid``: Eqs. 29-33 as the paper solves them: roll and yaw rate from the difference of
    the antenna velocities, pitch rate from the IMU, then the IMU velocity;
  - ``dual``: both antennas as separate measurements, each predicted as
    ``v_imu + C_nb (w_nb x r_ant)`` at the lagged time (Eqs. 30-33) with the lever arm's
    attitude and gyro-bias sensitivities in H. The wing bends both tips alike, so the two
    vertical rows are replaced by their half-sum (which carries the flexure variance) and
    half-difference (which does not), keeping the scalar updates exact.

  ``dual`` is the default: ``rigid`` takes roll and yaw rate from a few cm/s of GPS noise
  over an 18 m baseline (about 0.1 deg/s per epoch) where the gyros are a hundred times
  better, and it needs both boards at every epoch; ``dual`` uses the gyro rates and keeps
  working on one antenna when the other is masked in a turn. ``python -m
  validation.navigation`` prints the three side by side.

* position (optional, 1 Hz): the mean antenna position less the mean lever arm. Its metre-
  level errors are correlated over minutes, so it is given the variance of white noise with
  the same low-frequency spectrum (``2 sigma^2 tau / interval``, ``tau`` the declared
  ``position_corr_time_s``): it ties the position (and the height of the product) to GPS
  without pretending to more; ``validation.navigation`` prints the errors with and without.
* attitude fixes from filter 2 (optional): roll and heading at the epoch.

Measurement noise: the receiver's own speed accuracy ``sacc_ms`` (floored), vertical times
``vertical_factor``; epochs with fix < 3 are skipped and innovations beyond a chi-square gate
rejected (both counted). After ``max_consecutive_rejects`` rejected epochs in a row the next
one is accepted whatever its size, so a filter that has lost lock re-acquires.

The per-sample loop is compiled by numba (``@njit(cache=True)``); its inputs and outputs are
named records (``KernelParams``, ``KernelImu``, ``KernelEpochs``, ``KernelNavOut``,
``KernelEpochOut``, ``KernelRecord``: typing.NamedTuple, which numba compiles as tuples
with named fields), so a field is read by its name, never by a position.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import NamedTuple

import numpy as np
import pandas as pd
from numba import njit
from scipy.stats import chi2

from processing import frames
from processing.config import AircraftConfig, ConfigError
from processing.kalman import scalar_update
from processing.navigation import strapdown as sd
from processing.navigation.inputs import FilterInputs, NavigationInputError

_OMEGA = frames.EARTH_RATE_RADS
_EQUAL_INTERVAL_TOL = 1e-3
_DEG = np.pi / 180.0
_DEG_PER_H = _DEG / 3600.0
_MG = 9.80665e-3

#: State blocks in layout order: (name, size).
BLOCKS = (("att", 3), ("vel", 3), ("pos", 3), ("gyro_bias", 3), ("gyro_cross_axis", 6),
          ("accel_bias", 3), ("accel_cross_axis", 6), ("gps_lag", 1))
_B = {name: i for i, (name, _) in enumerate(BLOCKS)}
MEAS_MODES = {"average": 0, "rigid": 1, "dual": 2}
#: Epoch flag bits (innovation table column ``flags``).
FLAG_VEL_USED = 1
FLAG_VEL_REJECTED = 2
FLAG_VEL_MISSING = 4
FLAG_POS_USED = 8
FLAG_FIX_USED = 16
FLAG_FIX_REJECTED = 32
FLAG_FORCED = 64
FLAG_NOT_RUN = 128
#: Ring buffer of recent IMU samples for the lagged lever-arm terms (25 ms each).
_NBUF = 32
_MAX_ROWS = 11  # 6 velocity + 3 position + 2 attitude-fix rows per epoch


#: Initial heading uncertainty when the GPS track stands in for it in the air (crab).
AIRBORNE_TRACK_SIGMA_DEG = 25.0

@dataclass
class Filter1Options:
    """Switches and tuning of filter 1 (units in the names); every field is a setting of
    the aircraft's ``[imu]`` table.

    The extension switches follow the effect names of spec/interface.md; build them from an
    aircraft configuration with :meth:`from_config`. The noise defaults are what a user of
    the equipment class declares from its data sheets and the paper, not a simulator's
    processes:

    * gyro angle random walk 0.3 deg/sqrt(h), the data-sheet figure of the MEMS IMUs of this
      class (0.2-0.3 deg/sqrt(h)); a larger value lets the attitude wander between the
      manoeuvres that observe it. Velocity random walk 0.1 m/s/sqrt(h) (data sheets
      0.03-0.1; the airframe's vibration adds to it).
    * turn-on biases 60 deg/h and 6 mg (1 sigma, data-sheet turn-on and temperature ranges
      of 10-100 deg/h and 1-10 mg); in-run drift as random walks of 0.3 deg/h/sqrt(s) and
      2e-3 mg/sqrt(s) (bias instability of some deg/h and tenths of a mg over an hour);
      cross-axis 2 mrad (uncalibrated triads are aligned to about 0.1 deg).
    * GPS velocity lag (Eq. 28): prior 70 +- 50 ms (the paper's Fig. 8: mean 70 ms, range
      40-120 ms); a random walk of 1.3e-3 s/sqrt(s) lets it move about 10 ms in a minute,
      which the receiver's filtering can do with the dynamics.
    * GPS velocity noise: the receiver's reported speed accuracy, floored at 2 cm/s, the
      vertical twice the horizontal (a GPS geometry ratio of 1.5-2).
    * GPS position errors correlated over ``position_corr_time_s`` = 600 s: stand-alone
      position errors (ionosphere, troposphere, orbits and clocks) decorrelate over ten
      minutes to an hour; the longer time is the cautious choice (it weights the position
      less); the vertical accuracy 1.7 x the reported horizontal.
    * wing flexure at the antennas, when the wing's flex is modelled: the half-sum vertical
      row carries ``wing_flex_vertical_sigma_ms`` = 0.25 m/s, the flex vertical velocity the
      paper removes at the wing tip (section 8).
    """

    gyro_bias: bool = True
    gyro_cross_axis: bool = True
    accel_bias: bool = True
    accel_cross_axis: bool = True
    gps_lag: bool = True
    antenna_lever_arm: bool = True
    position: bool = True
    meas_mode: str = "dual"  # used when antenna_lever_arm; 'average' otherwise
    fixed_gps_lag_s: float = 0.0  # lag applied (not estimated) when gps_lag is off
    initial_gps_lag_s: float = 0.07
    initial_gps_lag_sigma_s: float = 0.05
    gps_lag_rw_s_per_sqrt_s: float = 1.3e-3
    gyro_arw_deg_sqrt_h: float = 0.3
    accel_vrw_ms_sqrt_h: float = 0.1
    gyro_bias_sigma_deg_h: float = 60.0
    gyro_bias_rw_deg_h_sqrt_s: float = 0.3
    gyro_cross_sigma_mrad: float = 2.0
    gyro_cross_rw_mrad_sqrt_s: float = 1e-4
    accel_bias_sigma_mg: float = 6.0
    accel_bias_rw_mg_sqrt_s: float = 2e-3
    accel_cross_sigma_mrad: float = 2.0
    accel_cross_rw_mrad_sqrt_s: float = 1e-4
    #: prior of the accelerometer triad's rotation about body y (the part of the Eq. 26
    #: angles dtheta_a1 = dtheta_a3); see :func:`initial_covariance`
    accel_pitch_rotation_sigma_mrad: float = 0.1
    position_rw_m_sqrt_s: float = 0.01
    unmodelled_bias_time_s: float = 1.0
    init_tilt_sigma_deg: float = 2.0
    init_heading_sigma_deg: float = 5.0
    init_velocity_sigma_ms: float = 0.5
    init_position_sigma_m: float = 5.0
    vel_sigma_floor_ms: float = 0.02
    vertical_factor: float = 2.0
    #: flexure variance of the vertical rows actually used (set by from_config)
    flex_vertical_sigma_ms: float = 0.0
    wing_flex_vertical_sigma_ms: float = 0.25
    #: pass 2: the antennas' bending velocity (from the probe's accelerometers) removed
    #: from the GPS velocities (processing.navigation.antenna_flex)
    antenna_flex_correction: bool = True
    position_interval_s: float = 1.0
    position_corr_time_s: float = 600.0
    vertical_position_factor: float = 1.7
    gate_probability: float = 1e-4
    max_consecutive_rejects: int = 5
    align_speed_ms: float = 15.0
    align_window_s: float = 2.0
    record: bool = False  # keep per-epoch H, R, innovation, Q for the filterpy cross-check

    @classmethod
    def from_config(cls, config: AircraftConfig, **overrides) -> Filter1Options:
        """Switches from ``config.models(effect)``; a known lag (``gps_lag = {ms = ..}``) is
        applied fixed; overrides are field=value."""
        opts = cls(
            gyro_bias=config.models("gyro_bias"),
            gyro_cross_axis=config.models("gyro_cross_axis"),
            accel_bias=config.models("accel_bias"),
            accel_cross_axis=config.models("accel_cross_axis"),
            gps_lag=config.models("gps_lag"),
            antenna_lever_arm=config.models("antenna_lever_arm"),
        )
        # An aircraft's own IMU grade (an [imu] table of option names) replaces the defaults.
        unknown = set(config.imu) - {f.name for f in fields(cls)}
        if unknown:
            raise ConfigError(f"{config.source}: [imu] has unknown option(s) "
                              f"{', '.join(sorted(unknown))}")
        opts = replace(opts, **config.imu)
        if "flex_vertical_sigma_ms" not in config.imu:
            opts = replace(opts, flex_vertical_sigma_ms=opts.wing_flex_vertical_sigma_ms
                           if config.models("wing_flex") else 0.0)
        known = config.known("gps_lag")
        if known and "ms" in known:
            opts = replace(opts, gps_lag=False, fixed_gps_lag_s=float(known["ms"]) / 1e3)
        return replace(opts, **overrides)

    def extensions(self) -> dict:
        """Which extensions are on (for the report)."""
        return {
            "gyro_bias": self.gyro_bias, "gyro_cross_axis": self.gyro_cross_axis,
            "accel_bias": self.accel_bias, "accel_cross_axis": self.accel_cross_axis,
            "gps_lag": self.gps_lag, "antenna_lever_arm": self.antenna_lever_arm,
            "position_states": self.position, "measurement": self.effective_mode(),
            "fixed_gps_lag_ms": None if self.gps_lag else self.fixed_gps_lag_s * 1e3,
        }

    def effective_mode(self) -> str:
        return self.meas_mode if self.antenna_lever_arm else "average"


@dataclass
class Filter1Result:
    """What a filter-1 run gives (forward pass, or smoothed by ``smoother.smooth``).

    ``table`` (40 Hz, one row per IMU sample from the alignment on): ``gps_time_s lat_deg
    lon_deg alt_m`` (ellipsoidal height of the IMU) ``vn_ms ve_ms vd_ms roll_deg pitch_deg
    heading_deg roll_rad pitch_rad heading_rad`` (Euler 3-2-1 of C_nb, heading in [0, 2 pi)),
    ``p_rads q_rads r_rads`` (bias-corrected body rate w_nb at the sample time) and
    ``wdot_x_rads2 wdot_y_rads2 wdot_z_rads2`` (its time derivative, body axes).

    ``epochs`` (5 Hz, one row per GPS epoch processed): ``gps_time_s`` (epoch time), the
    attitude at the epoch (``roll_rad pitch_rad heading_rad``) with its covariance
    (``roll_std_rad pitch_std_rad heading_std_rad`` and ``cov_roll_pitch cov_roll_heading
    cov_pitch_heading`` in rad^2), body rates ``p_rads q_rads r_rads`` with the standard
    deviation of their bias correction (``p_std_rads ...``), velocity std (``vn_std_ms ...``),
    the sensor-model estimates (``gyro_bias_x_rads ... accel_bias_z_ms2``, ``gps_lag_s``,
    ``gps_lag_std_s``). Covariances are those after the epoch's update (forward) or smoothed.

    ``innovations``: the residual table (see ``stage``); ``report``: the summary dict;
    ``store``: what the smoother needs (arrays, see ``smoother``).
    """

    table: pd.DataFrame
    epochs: pd.DataFrame
    innovations: pd.DataFrame
    report: dict
    store: dict = field(default_factory=dict, repr=False)
    smoothed: bool = False


# ----------------------------------------------------------------------------- layout
def state_layout(opts: Filter1Options) -> tuple[np.ndarray, int]:
    """Start index of each block of BLOCKS (-1 when off) and the state size."""
    on = {"att": True, "vel": True, "pos": opts.position, "gyro_bias": opts.gyro_bias,
          "gyro_cross_axis": opts.gyro_cross_axis, "accel_bias": opts.accel_bias,
          "accel_cross_axis": opts.accel_cross_axis, "gps_lag": opts.gps_lag}
    ix = np.full(len(BLOCKS), -1, dtype=np.int64)
    n = 0
    for i, (name, size) in enumerate(BLOCKS):
        if on[name]:
            ix[i] = n
            n += size
    return ix, n


def _diag_blocks(opts: Filter1Options, ix: np.ndarray, n: int, values: dict) -> np.ndarray:
    out = np.zeros(n)
    for i, (name, size) in enumerate(BLOCKS):
        if ix[i] >= 0:
            out[ix[i]:ix[i] + size] = values[name]
    return out


def initial_covariance(opts: Filter1Options, ix, n, heading_sigma_deg: float) -> np.ndarray:
    """P0 (SI units squared): diagonal but for the accelerometers' x-z angles.

    A common rotation of the accelerometer triad about body y cannot be told from pitch:
    velocity matching sees the accelerometers' tilt, the carrier-phase baseline lies along y
    and fixes roll and heading only, and the gyro cross-axis angles absorb what the rotation
    does to the rates. Left at the cross-axis prior, that direction is set by the priors and
    the flight's few turns, and the pitch wanders with it by tenths of a degree. So the
    accelerometer triad is the pitch reference: dtheta_a1 and dtheta_a3 keep their
    non-orthogonal part (dtheta_a1 = -dtheta_a3) at the cross-axis prior, and their rotation
    part (dtheta_a1 = dtheta_a3) gets ``accel_pitch_rotation_sigma_mrad``."""
    tilt = opts.init_tilt_sigma_deg * _DEG
    sig = {
        "att": np.array([tilt, tilt, heading_sigma_deg * _DEG]),
        "vel": opts.init_velocity_sigma_ms,
        "pos": opts.init_position_sigma_m,
        "gyro_bias": opts.gyro_bias_sigma_deg_h * _DEG_PER_H,
        "gyro_cross_axis": opts.gyro_cross_sigma_mrad * 1e-3,
        "accel_bias": opts.accel_bias_sigma_mg * _MG,
        "accel_cross_axis": opts.accel_cross_sigma_mrad * 1e-3,
        "gps_lag": opts.initial_gps_lag_sigma_s,
    }
    p0 = np.diag(_diag_blocks(opts, ix, n, sig) ** 2)
    k = ix[_B["accel_cross_axis"]]
    if k >= 0:
        sym, rot = opts.accel_cross_sigma_mrad * 1e-3, opts.accel_pitch_rotation_sigma_mrad * 1e-3
        i, j = k + 1, k + 4  # dtheta_a1, dtheta_a3
        # a1 = s + r, a3 = -s + r with s ~ sym, r ~ rot
        p0[i, i] = p0[j, j] = sym**2 + rot**2
        p0[i, j] = p0[j, i] = rot**2 - sym**2
    return p0


def process_noise(opts: Filter1Options, ix, n) -> np.ndarray:
    """Diagonal continuous-time process noise spectral densities (per second).

    A sensor bias that is not a state still acts: it is booked as white noise of its
    prior size over ``unmodelled_bias_time_s`` on the channel it drives (attitude for the
    gyro, velocity for the accelerometer), so the reduced filter follows it instead of
    gating the GPS out."""
    tau = opts.unmodelled_bias_time_s
    att = np.hypot(opts.gyro_arw_deg_sqrt_h * _DEG / 60.0,
                   0.0 if opts.gyro_bias else opts.gyro_bias_sigma_deg_h * _DEG_PER_H
                   * np.sqrt(tau))
    vel = np.hypot(opts.accel_vrw_ms_sqrt_h / 60.0,
                   0.0 if opts.accel_bias else opts.accel_bias_sigma_mg * _MG * np.sqrt(tau))
    q = {
        "att": att,
        "vel": vel,
        "pos": opts.position_rw_m_sqrt_s,
        "gyro_bias": opts.gyro_bias_rw_deg_h_sqrt_s * _DEG_PER_H,
        "gyro_cross_axis": opts.gyro_cross_rw_mrad_sqrt_s * 1e-3,
        "accel_bias": opts.accel_bias_rw_mg_sqrt_s * _MG,
        "accel_cross_axis": opts.accel_cross_rw_mrad_sqrt_s * 1e-3,
        "gps_lag": opts.gps_lag_rw_s_per_sqrt_s,
    }
    return _diag_blocks(opts, ix, n, q) ** 2


# ----------------------------------------------------------------------------- kernel records
class KernelParams(NamedTuple):
    """Scalar settings of the kernel (from :class:`Filter1Options`)."""

    meas_mode: int  # MEAS_MODES value
    record: bool
    fixed_gps_lag_s: float
    vel_sigma_floor_ms: float
    vertical_factor: float
    flex_vertical_sigma_ms: float
    position_interval_s: float
    position_corr_time_s: float
    max_consecutive_rejects: int


class KernelImu(NamedTuple):
    """IMU samples: times (s), gyro rates (rad/s) and specific force (m/s^2), (N, 3)."""

    t_s: np.ndarray
    gyro_rads: np.ndarray
    accel_ms2: np.ndarray


class KernelEpochs(NamedTuple):
    """GPS epochs and attitude fixes (M epochs, 2 boards), from ``_epoch_arrays``."""

    t_s: np.ndarray  # (M,)
    vel_ms: np.ndarray  # (2, M, 3) antenna velocity, NED
    vel_sigma_ms: np.ndarray  # (2, M, 3) its reported accuracy
    vel_ok: np.ndarray  # (2, M) bool
    pos: np.ndarray  # (M, 3) mean antenna lat (rad), lon (rad), height (m)
    pos_sigma_m: np.ndarray  # (M, 3) NED
    pos_ok: np.ndarray  # (M,) bool
    pos_lever_m: np.ndarray  # (M, 3) mean lever arm of the boards used, body
    fix_z: np.ndarray  # (M, 4) roll, heading, filter 2's pitch, d heading / d pitch (rad)
    fix_sigma: np.ndarray  # (M, 2) rad
    fix_ok: np.ndarray  # (M,) bool
    antenna_m: np.ndarray  # (2, 3) antenna positions, body


class KernelNavOut(NamedTuple):
    """Per IMU sample: nominal position, velocity, quaternion and rates (filled)."""

    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    v: np.ndarray
    q: np.ndarray
    wib: np.ndarray
    wnb: np.ndarray


class KernelEpochOut(NamedTuple):
    """Per epoch: what the smoother, the tables and the report read (filled)."""

    k: np.ndarray
    x: np.ndarray
    p: np.ndarray
    dt: np.ndarray
    qx: np.ndarray
    phi: np.ndarray
    nom: np.ndarray
    nu: np.ndarray
    sd: np.ndarray
    nis: np.ndarray
    dof: np.ndarray
    flag: np.ndarray
    acc: np.ndarray
    att: np.ndarray
    rate: np.ndarray


class KernelRecord(NamedTuple):
    """Per epoch H, R, innovation, row count and Q_d (``record``; one dummy row otherwise)."""

    h: np.ndarray
    r: np.ndarray
    z: np.ndarray
    m: np.ndarray
    q: np.ndarray


def _epoch_out(mep: int, n: int) -> KernelEpochOut:
    return KernelEpochOut(
        k=np.full(mep, -1, np.int64), x=np.zeros((mep, n)), p=np.zeros((mep, n, n)),
        dt=np.zeros(mep), qx=np.zeros((mep, 3)), phi=np.zeros((mep, n, n)),
        nom=np.zeros((mep, 19)), nu=np.full((mep, 11), np.nan), sd=np.full((mep, 5), np.nan),
        nis=np.zeros(mep), dof=np.zeros(mep, np.int64), flag=np.zeros(mep, np.int64),
        acc=np.zeros((mep, 3)), att=np.zeros((mep, 3)), rate=np.zeros((mep, 3)))


# ----------------------------------------------------------------------------- kernel parts
@njit(cache=True)
def _dcm(q, c):
    """Fill c (3, 3) with C_nb of the unit quaternion q."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    c[0, 0] = w * w + x * x - y * y - z * z
    c[0, 1] = 2.0 * (x * y - w * z)
    c[0, 2] = 2.0 * (x * z + w * y)
    c[1, 0] = 2.0 * (x * y + w * z)
    c[1, 1] = w * w - x * x + y * y - z * z
    c[1, 2] = 2.0 * (y * z - w * x)
    c[2, 0] = 2.0 * (x * z - w * y)
    c[2, 1] = 2.0 * (y * z + w * x)
    c[2, 2] = w * w - x * x - y * y + z * z


@njit(cache=True)
def _cross_g(w, g):
    """Fill g (3, 6) with d(M w)/d(angles) for the cross-axis matrix of Eqs. 14, 26."""
    g[:, :] = 0.0
    g[0, 0] = w[1]
    g[0, 1] = -w[2]
    g[1, 2] = -w[0]
    g[1, 3] = w[2]
    g[2, 4] = w[0]
    g[2, 5] = -w[1]


@njit(cache=True)
def _cross_matrix(a, m):
    """Fill m (3, 3) with I + M of the six angles ``a`` (Eqs. 14, 26)."""
    m[0, 0], m[0, 1], m[0, 2] = 1.0, a[0], -a[1]
    m[1, 0], m[1, 1], m[1, 2] = -a[2], 1.0, a[3]
    m[2, 0], m[2, 1], m[2, 2] = a[4], -a[5], 1.0


@njit(cache=True)
def _skew_into(v, s, r0, c0, scale):
    """Add scale * [v x] into s at (r0, c0)."""
    s[r0, c0 + 1] += -v[2] * scale
    s[r0, c0 + 2] += v[1] * scale
    s[r0 + 1, c0] += v[2] * scale
    s[r0 + 1, c0 + 2] += -v[0] * scale
    s[r0 + 2, c0] += -v[1] * scale
    s[r0 + 2, c0 + 1] += v[0] * scale


@njit(cache=True)
def _mech_step(dt, dth, dv, dth_prev, dv_prev, dt_prev, lat, lon, h, vel, qnb):
    """One strapdown interval, the algorithm of ``strapdown._kernel`` (same equations and
    order of operations, so an uncorrected run reproduces ``strapdown.integrate``)."""
    dv_b = sd._add(dv, sd._scale(sd._cross(dth, dv), 0.5))
    phi = dth
    if abs(dt - dt_prev) <= _EQUAL_INTERVAL_TOL * dt:
        phi = sd._add(phi, sd._scale(sd._cross(dth_prev, dth), 1.0 / 12.0))
        dv_b = sd._add(dv_b, sd._scale(sd._add(sd._cross(dth_prev, dv),
                                               sd._cross(dv_prev, dth)), 1.0 / 12.0))
    dv_n0 = sd._quat_rotate(qnb, dv_b)
    lat_m, h_m, v_m = lat, h, vel
    v_new = vel
    zeta = (0.0, 0.0, 0.0)
    rm, rn = sd._radii(lat_m)
    for _ in range(2):
        rm, rn = sd._radii(lat_m)
        w_ie = (_OMEGA * np.cos(lat_m), 0.0, -_OMEGA * np.sin(lat_m))
        w_en = (v_m[1] / (rn + h_m), -v_m[0] / (rm + h_m), -v_m[1] * np.tan(lat_m) / (rn + h_m))
        w_in = sd._add(w_ie, w_en)
        zeta = sd._scale(w_in, dt)
        dv_sf = sd._add(dv_n0, sd._scale(sd._cross(zeta, dv_n0), -0.5))
        cor = sd._cross(sd._add(w_in, w_ie), v_m)
        g = sd._normal_gravity(lat_m, h_m)
        v_new = sd._add(sd._add(vel, dv_sf), (-cor[0] * dt, -cor[1] * dt, (g - cor[2]) * dt))
        v_m = sd._scale(sd._add(vel, v_new), 0.5)
        lat_m = lat + 0.5 * dt * v_m[0] / (rm + h_m)
        h_m = h - 0.5 * dt * v_m[2]
    rm, rn = sd._radii(lat_m)
    lat_n = lat + dt * v_m[0] / (rm + h_m)
    lon_n = lon + dt * v_m[1] / ((rn + h_m) * np.cos(lat_m))
    h_n = h - dt * v_m[2]
    qn = sd._quat_mul(sd._quat_mul(sd._rotvec_quat(sd._scale(zeta, -1.0)), qnb),
                      sd._rotvec_quat(phi))
    norm = np.sqrt(qn[0] ** 2 + qn[1] ** 2 + qn[2] ** 2 + qn[3] ** 2)
    q_n = (qn[0] / norm, qn[1] / norm, qn[2] / norm, qn[3] / norm)
    return lat_n, lon_n, h_n, v_new, q_n


@njit(cache=True)
def _fill_f(fm, ix, c, w_ib, f_b, vel, lat, h):
    """Continuous error dynamics F: its non-zero rows (attitude, velocity, position) into
    ``fm`` (top, n), at the nominal state. Scalar arithmetic: this runs at the IMU rate."""
    fm[:, :] = 0.0
    rm, rn = sd._radii(lat)
    sl, cl = np.sin(lat), np.cos(lat)
    tl = sl / cl
    rnh, rmh = rn + h, rm + h
    vn, ve, vd = vel[0], vel[1], vel[2]
    wie_n, wie_d = _OMEGA * cl, -_OMEGA * sl
    win = (wie_n + ve / rnh, -vn / rmh, wie_d - ve * tl / rnh)
    wcor = (2.0 * wie_n + ve / rnh, -vn / rmh, 2.0 * wie_d - ve * tl / rnh)
    fn = (c[0, 0] * f_b[0] + c[0, 1] * f_b[1] + c[0, 2] * f_b[2],
          c[1, 0] * f_b[0] + c[1, 1] * f_b[1] + c[1, 2] * f_b[2],
          c[2, 0] * f_b[0] + c[2, 1] * f_b[1] + c[2, 2] * f_b[2])
    ia, iv, ip = ix[0], ix[1], ix[2]
    # attitude rows: psi' = -w_in x psi + dw_in + C db + C G(w) dM
    _skew_into(win, fm, ia, ia, -1.0)
    fm[ia, iv + 1] += 1.0 / rnh  # d(w_en)/d(dv)
    fm[ia + 1, iv] += -1.0 / rmh
    fm[ia + 2, iv + 1] += -tl / rnh
    # velocity rows: dv' = f_n x psi - (2 w_ie + w_en) x dv + v x (2 dw_ie + dw_en) + ...
    _skew_into(fn, fm, iv, ia, 1.0)
    _skew_into(wcor, fm, iv, iv, -1.0)
    # v x dw_en(dv) with dw_en = (dve / rnh, -dvn / rmh, -dve tan(lat) / rnh)
    fm[iv, iv] += vd / rmh
    fm[iv, iv + 1] += -ve * tl / rnh
    fm[iv + 1, iv + 1] += (vd + vn * tl) / rnh
    fm[iv + 2, iv] += -vn / rmh
    fm[iv + 2, iv + 1] += -ve / rnh
    if ip >= 0:
        # latitude error dL = dp_N / (M + h): earth rate and the transport rate's tan(lat)
        dn = -_OMEGA * sl / rmh
        dd = (-_OMEGA * cl - ve / (rnh * cl * cl)) / rmh
        fm[ia, ip] += dn
        fm[ia + 2, ip] += dd
        # v x (2 dw_ie + dw_en) for the latitude part: d = (2 dn', 0, 2 dd_ie + dd_en)
        d_n = 2.0 * dn
        d_d = 2.0 * (-_OMEGA * cl / rmh) - ve / (rnh * cl * cl) / rmh
        fm[iv, ip] += ve * d_d
        fm[iv + 1, ip] += vd * d_n - vn * d_d
        fm[iv + 2, ip] += -ve * d_n
        fm[iv + 2, ip + 2] += 2.0 * sd._normal_gravity(lat, h) / np.sqrt(rm * rn)
        for i in range(3):
            fm[ip + i, iv + i] = 1.0
    if ix[3] >= 0:
        for i in range(3):
            for j in range(3):
                fm[ia + i, ix[3] + j] += c[i, j]
    if ix[4] >= 0:
        _add_c_g(fm, ia, ix[4], c, w_ib, 1.0)
    if ix[5] >= 0:
        for i in range(3):
            for j in range(3):
                fm[iv + i, ix[5] + j] -= c[i, j]
    if ix[6] >= 0:
        _add_c_g(fm, iv, ix[6], c, f_b, -1.0)


@njit(cache=True)
def _apply(minv, meas, bias):
    """(I + M)^-1 (meas - bias): a sensor reading corrected per Eqs. 14 and 25."""
    out = np.empty(3)
    for i in range(3):
        out[i] = (minv[i, 0] * (meas[0] - bias[0]) + minv[i, 1] * (meas[1] - bias[1])
                  + minv[i, 2] * (meas[2] - bias[2]))
    return out


@njit(cache=True)
def _phi_step(phi, fm, top, dt, tmp):
    """Phi <- (I + F dt) Phi for F with non-zero rows only above ``top`` and Phi's lower
    rows [0 I] (random-walk sensor states): only the upper rows change."""
    n = phi.shape[1]
    for i in range(top):
        for a in range(n):
            acc = fm[i, a] if a >= top else 0.0
            for l in range(top):
                acc += fm[i, l] * phi[l, a]
            tmp[i, a] = acc
    for i in range(top):
        for a in range(n):
            phi[i, a] += dt * tmp[i, a]


@njit(cache=True)
def _add_c_g(fm, r0, c0, c, w, sign):
    """Add sign * C G(w) at (r0, c0), G of ``_cross_g`` (columns are C's columns scaled)."""
    for i in range(3):
        fm[r0 + i, c0 + 0] += sign * c[i, 0] * w[1]
        fm[r0 + i, c0 + 1] += -sign * c[i, 0] * w[2]
        fm[r0 + i, c0 + 2] += -sign * c[i, 1] * w[0]
        fm[r0 + i, c0 + 3] += sign * c[i, 1] * w[2]
        fm[r0 + i, c0 + 4] += sign * c[i, 2] * w[0]
        fm[r0 + i, c0 + 5] += -sign * c[i, 2] * w[1]


@njit(cache=True)
def _buf_interp(bt, bv, head, count, tau, out):
    """Linear interpolation at time tau of a ring buffer (bt times, bv rows); clamps."""
    m = bv.shape[1]
    newest = (head - 1) % _NBUF
    if count == 0:
        out[:] = 0.0
        return
    if tau >= bt[newest]:
        out[:] = bv[newest]
        return
    j = newest
    for _ in range(count - 1):
        i = (j - 1) % _NBUF
        if bt[i] <= tau:
            w = (tau - bt[i]) / (bt[j] - bt[i])
            for a in range(m):
                out[a] = bv[i, a] + w * (bv[j, a] - bv[i, a])
            return
        j = i
    out[:] = bv[j]


@njit(cache=True)
def _lever_velocity(b_tc, b_c, b_ta, b_w, head, count, tau, r, tmp9, tmp6):
    """C_nb (w_nb x r) at time tau from the ring buffers (Eqs. 30-33), NED m/s."""
    _buf_interp(b_tc, b_c, head, count, tau, tmp9)
    cm = tmp9.reshape(3, 3).copy()
    _buf_interp(b_ta, b_w, head, count, tau, tmp6)
    w = tmp6[:3].copy()
    return cm @ np.cross(w, r)


@njit(cache=True)
def _scalar_update(x, p, hrow, r, nu, u):
    """Scalar update for the measured value ``nu`` (innovation nu - h x) in place."""
    hx = 0.0
    for i in range(x.size):
        hx += hrow[i] * x[i]
    scalar_update(x, p, hrow, nu - hx, r, u)


@njit(cache=True)
def _nis(hm, rv, nu, p, m, sdiag):
    """Innovation covariance S = H P H' + R of the first m rows, its diagonal, and the NIS."""
    if m == 0:
        return 0.0
    hp = hm[:m] @ p
    s = hp @ hm[:m].T
    for i in range(m):
        s[i, i] += rv[i]
        sdiag[i] = s[i, i]
    y = np.linalg.solve(s, nu[:m])
    return float(np.dot(nu[:m], y))


@njit(cache=True)
def process_noise_discrete(phi, qc, dt):
    """Q_d = (Phi Q_c Phi' + Q_c) dt / 2 (trapezoid over the epoch interval), diagonal Q_c."""
    pq = phi * np.sqrt(qc)
    return 0.5 * (pq @ pq.T + np.diag(qc)) * dt


@njit(cache=True)
def prior_covariance(phi, p, qd):
    """P- = Phi P+ Phi' + Q_d, symmetrised."""
    pm = phi @ p @ phi.T + qd
    return 0.5 * (pm + pm.T)


@njit(cache=True)
def _row_std(hrow, r, p):
    """sqrt(h P h' + r) of one measurement row."""
    return np.sqrt(hrow @ p @ hrow + r)


@njit(cache=True)
def _dual_rows(hm, rv, nu, m, flex_sig, pm, e_nu, e_sd, j):
    """Two antennas as measurements: the flexure moves both tips alike, so it is common to
    their vertical rows. Those two rows become their half-sum (carrying the flexure variance)
    and half-difference (free of it), which are uncorrelated for equal receiver noise, so the
    sequential scalar update stays exact. Also stores the innovation of the mean of the two
    antennas (the velocity at the IMU) and its predicted std for the residual table."""
    if m == 3:
        rv[2] += flex_sig * flex_sig
        for a in range(3):
            e_nu[j, a] = nu[a]
            e_sd[j, a] = _row_std(hm[a], rv[a], pm)
        return
    n = hm.shape[1]
    havg = np.empty(n)
    for a in range(3):
        for i in range(n):
            havg[i] = 0.5 * (hm[a, i] + hm[3 + a, i])
        ravg = 0.25 * (rv[a] + rv[3 + a]) + (flex_sig * flex_sig if a == 2 else 0.0)
        e_nu[j, a] = 0.5 * (nu[a] + nu[3 + a])
        e_sd[j, a] = _row_std(havg, ravg, pm)
    r2, r5 = rv[2], rv[5]
    for i in range(n):
        s_, d_ = 0.5 * (hm[2, i] + hm[5, i]), 0.5 * (hm[2, i] - hm[5, i])
        hm[2, i], hm[5, i] = s_, d_
    nu[2], nu[5] = 0.5 * (nu[2] + nu[5]), 0.5 * (nu[2] - nu[5])
    rv[2] = 0.25 * (r2 + r5) + flex_sig * flex_sig
    rv[5] = 0.25 * (r2 + r5)


@njit(cache=True)
def _euler(c):
    roll = np.arctan2(c[2, 1], c[2, 2])
    pitch = -np.arcsin(min(max(c[2, 0], -1.0), 1.0))
    heading = np.arctan2(c[1, 0], c[0, 0])
    return roll, pitch, heading


@njit(cache=True)
def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@njit(cache=True)
def _kernel(imu, k0, init, p0, qc, ix, par, gate, ep, o, e, r):
    """The filter loop over IMU samples k0..N-1 (see the module docstring).

    ``imu`` (:class:`KernelImu`), ``ep`` (:class:`KernelEpochs`) and ``par``
    (:class:`KernelParams`) are the inputs; ``o`` (:class:`KernelNavOut`), ``e``
    (:class:`KernelEpochOut`) and ``r`` (:class:`KernelRecord`) are filled in place;
    ``init``: lat, lon, h, vn, ve, vd, q0..q3, lag.
    """
    t, gyro, accel = imu.t_s, imu.gyro_rads, imu.accel_ms2
    ep_t, ep_v, ep_sv, ep_vok = ep.t_s, ep.vel_ms, ep.vel_sigma_ms, ep.vel_ok
    ep_pos, ep_psig, ep_pok, ep_pr = ep.pos, ep.pos_sigma_m, ep.pos_ok, ep.pos_lever_m
    fx_z, fx_sig, fx_ok, r_ant = ep.fix_z, ep.fix_sigma, ep.fix_ok, ep.antenna_m
    o_lat, o_lon, o_h, o_v, o_q, o_wib, o_wnb = o.lat, o.lon, o.h, o.v, o.q, o.wib, o.wnb
    e_k, e_x, e_p, e_dt, e_qx, e_phi, e_nom = e.k, e.x, e.p, e.dt, e.qx, e.phi, e.nom
    e_nu, e_sd, e_nis, e_dof, e_flag = e.nu, e.sd, e.nis, e.dof, e.flag
    e_acc, e_att, e_rate = e.acc, e.att, e.rate
    r_h, r_r, r_z, r_m, r_q = r.h, r.r, r.z, r.m, r.q
    n = p0.shape[0]
    ia, iv, ip, ibg, img, iba, ima, il = ix[0], ix[1], ix[2], ix[3], ix[4], ix[5], ix[6], ix[7]
    mode, record = par.meas_mode, par.record
    fixed_lag, floor, vfac = par.fixed_gps_lag_s, par.vel_sigma_floor_ms, par.vertical_factor
    flex_sig, pos_dt = par.flex_vertical_sigma_ms, par.position_interval_s
    pos_tau, max_rej = par.position_corr_time_s, par.max_consecutive_rejects
    lat, lon, h = init[0], init[1], init[2]
    vel = (init[3], init[4], init[5])
    qnb = (init[6], init[7], init[8], init[9])
    lag = init[10] if il >= 0 else fixed_lag
    bg = np.zeros(3)
    mg = np.zeros(6)
    ba = np.zeros(3)
    ma = np.zeros(6)
    mgi = np.eye(3)  # (I + M_g)^-1
    mai = np.eye(3)
    tmp33 = np.zeros((3, 3))
    p = p0.copy()
    phi = np.eye(n)
    top = ip + 3 if ip >= 0 else iv + 3  # rows of F that are not zero
    fm = np.zeros((top, n))
    ptmp = np.zeros((top, n))
    gw = np.zeros((3, 6))
    c = np.zeros((3, 3))
    x = np.zeros(n)
    u = np.zeros(n)
    hm = np.zeros((_MAX_ROWS, n))
    rv = np.zeros(_MAX_ROWS)
    nu = np.zeros(_MAX_ROWS)
    sdiag = np.zeros(_MAX_ROWS)
    # ring buffers: time, accel (NED dv/dt at interval mid-time), C (9) at sample time,
    # w_nb (3) and w_ib (3) at interval mid-time
    b_ta = np.zeros(_NBUF)
    b_a = np.zeros((_NBUF, 3))
    b_tc = np.zeros(_NBUF)
    b_c = np.zeros((_NBUF, 9))
    b_w = np.zeros((_NBUF, 6))
    head, count = 0, 0
    tmp9 = np.zeros(9)
    tmp6 = np.zeros(6)
    dth_prev = (0.0, 0.0, 0.0)
    dv_prev = (0.0, 0.0, 0.0)
    dt_prev = -1.0
    t_last = t[k0]
    t_last_pos = -1e300
    nrej = 0
    j = 0
    m_ep = ep_t.size
    while j < m_ep and ep_t[j] < t[k0]:
        e_flag[j] = FLAG_NOT_RUN
        j += 1
    o_lat[k0], o_lon[k0], o_h[k0] = lat, lon, h
    for a in range(3):
        o_v[k0, a] = vel[a]
    for a in range(4):
        o_q[k0, a] = qnb[a]
    for k in range(k0 + 1, t.size):
        dt = t[k] - t[k - 1]
        w_ib = _apply(mgi, gyro[k], bg)
        f_b = _apply(mai, accel[k], ba)
        dth = (w_ib[0] * dt, w_ib[1] * dt, w_ib[2] * dt)
        dvb = (f_b[0] * dt, f_b[1] * dt, f_b[2] * dt)
        v_old = vel
        lat, lon, h, vel, qnb = _mech_step(dt, dth, dvb, dth_prev, dv_prev, dt_prev,
                                           lat, lon, h, vel, qnb)
        dth_prev, dv_prev, dt_prev = dth, dvb, dt
        _dcm(qnb, c)
        # error dynamics over this step: Phi_top <- Phi_top + dt (F_tt Phi_top + [0 F_tb])
        _fill_f(fm, ix, c, w_ib, f_b, vel, lat, h)
        _phi_step(phi, fm, top, dt, ptmp)
        # body rate relative to NED, buffers for Eq. 28 and the lever arms
        rm, rn = sd._radii(lat)
        w_in = (_OMEGA * np.cos(lat) + vel[1] / (rn + h), -vel[0] / (rm + h),
                -_OMEGA * np.sin(lat) - vel[1] * np.tan(lat) / (rn + h))
        w_nb = np.empty(3)
        for a in range(3):
            w_nb[a] = w_ib[a] - (c[0, a] * w_in[0] + c[1, a] * w_in[1] + c[2, a] * w_in[2])
        slot = head
        b_ta[slot] = t[k] - 0.5 * dt
        b_tc[slot] = t[k]
        for a in range(3):
            b_a[slot, a] = (vel[a] - v_old[a]) / dt
            b_w[slot, a] = w_nb[a]
            b_w[slot, 3 + a] = w_ib[a]
        for a in range(9):
            b_c[slot, a] = c[a // 3, a % 3]
        head = (head + 1) % _NBUF
        count = min(count + 1, _NBUF)
        while j < m_ep and ep_t[j] <= t[k]:
            # ---- epoch j: predict the covariance over the interval since the last epoch
            dtq = t[k] - t_last
            qd = process_noise_discrete(phi, qc, dtq)
            pm = prior_covariance(phi, p, qd)
            e_dt[j] = dtq
            e_phi[j] = phi
            if record:
                r_q[j] = qd
            p = pm.copy()
            x[:] = 0.0
            e_k[j] = k
            flag = 0
            delta = t[k] - ep_t[j]
            leff = lag + delta
            # Eq. 28 acceleration and jerk: least-squares line over the last eight cycles
            acc = np.zeros(3)
            jerk = np.zeros(3)
            nl = min(count, 8)
            if nl >= 2:
                tm = 0.0
                for s in range(nl):
                    tm += b_ta[(head - 1 - s) % _NBUF]
                tm /= nl
                am = np.zeros(3)
                for s in range(nl):
                    am += b_a[(head - 1 - s) % _NBUF]
                am /= nl
                sxx = 0.0
                sxy = np.zeros(3)
                for s in range(nl):
                    i_ = (head - 1 - s) % _NBUF
                    d_ = b_ta[i_] - tm
                    sxx += d_ * d_
                    sxy += d_ * (b_a[i_] - am)
                jerk = sxy / sxx
                acc = am + jerk * (t[k] - tm)
            for a in range(3):
                e_acc[j, a] = acc[a]
            vpred = np.zeros(3)
            hlag = np.zeros(3)
            for a in range(3):
                vpred[a] = vel[a] - acc[a] * leff + 0.5 * jerk[a] * leff * leff
                hlag[a] = acc[a] - jerk[a] * leff
            tau = ep_t[j] - lag
            _buf_interp(b_tc, b_c, head, count, tau, tmp9)
            cl_ = tmp9.reshape(3, 3).copy()
            _buf_interp(b_ta, b_w, head, count, tau, tmp6)
            wl = tmp6[:3].copy()
            wil = tmp6[3:].copy()
            ok1, ok2 = ep_vok[0, j], ep_vok[1, j]
            m = 0
            hm[:, :] = 0.0
            if (ok1 or ok2) and mode == 2:
                for b in range(2):
                    if not ep_vok[b, j]:
                        continue
                    r_b = r_ant[b]
                    ub = _lever_velocity(b_tc, b_c, b_ta, b_w, head, count, tau, r_b, tmp9, tmp6)
                    up = _lever_velocity(b_tc, b_c, b_ta, b_w, head, count, tau + 0.0125, r_b,
                                         tmp9, tmp6)
                    um = _lever_velocity(b_tc, b_c, b_ta, b_w, head, count, tau - 0.0125, r_b,
                                         tmp9, tmp6)
                    udot = (up - um) / 0.025
                    rx = np.zeros((3, 3))
                    _skew_into(r_b, rx, 0, 0, 1.0)
                    crx = cl_ @ rx
                    _cross_g(wil, gw)
                    crg = crx @ gw
                    for a in range(3):
                        row = m + a
                        hm[row, iv + a] = -1.0
                        nu[row] = ep_v[b, j, a] - (vpred[a] + ub[a])
                        sig = max(ep_sv[b, j, a], floor) * (vfac if a == 2 else 1.0)
                        rv[row] = sig * sig
                        e_nu[j, 3 + 3 * b + a] = nu[row]
                        if il >= 0:
                            hm[row, il] = hlag[a] + udot[a]  # d/dL u(t_n - L) = -du/dt
                    # attitude: -[u x]; gyro bias: -C [r x]; gyro cross-axis: -C [r x] G
                    _skew_into(ub, hm, m, ia, -1.0)
                    if ibg >= 0:
                        for a in range(3):
                            for bb in range(3):
                                hm[m + a, ibg + bb] = -crx[a, bb]
                    if img >= 0:
                        for a in range(3):
                            for bb in range(6):
                                hm[m + a, img + bb] = -crg[a, bb]
                    m += 3
                _dual_rows(hm, rv, nu, m, flex_sig, pm, e_nu, e_sd, j)
            elif ok1 or ok2:
                zv = np.zeros(3)
                rz = np.zeros(3)
                nb = 0
                for b in range(2):
                    if ep_vok[b, j]:
                        nb += 1
                        for a in range(3):
                            zv[a] += ep_v[b, j, a]
                            sig = max(ep_sv[b, j, a], floor) * (vfac if a == 2 else 1.0)
                            rz[a] += sig * sig
                zv /= nb
                rz /= nb * nb
                # the wing bends both tips alike: averaging does not reduce the flexure
                rz[2] += flex_sig * flex_sig
                if mode == 1:
                    if nb == 2:
                        # Eqs. 32-33: w x (r2 - r1) = C' (v2 - v1); w_y from the IMU
                        bl = r_ant[1] - r_ant[0]
                        d = cl_.T @ (ep_v[1, j] - ep_v[0, j])
                        bx = np.zeros((3, 3))
                        _skew_into(bl, bx, 0, 0, -1.0)  # w x b = -[b x] w
                        rhs = d - bx[:, 1] * wl[1]
                        amat = np.empty((3, 2))
                        amat[:, 0] = bx[:, 0]
                        amat[:, 1] = bx[:, 2]
                        sol = np.linalg.lstsq(amat, rhs)[0]
                        wg = np.array([sol[0], wl[1], sol[1]])
                        rmid = 0.5 * (r_ant[0] + r_ant[1])
                        zv = zv - cl_ @ np.cross(wg, rmid)
                        lever = np.sqrt(rmid[0] ** 2 + rmid[2] ** 2) / np.sqrt(
                            bl[0] ** 2 + bl[1] ** 2 + bl[2] ** 2)
                        rz += lever * lever * 4.0 * rz
                    else:
                        b1 = 0 if ok1 else 1
                        zv = zv - cl_ @ np.cross(wl, r_ant[b1])
                for a in range(3):
                    hm[a, iv + a] = -1.0
                    nu[a] = zv[a] - vpred[a]
                    rv[a] = rz[a]
                    if il >= 0:
                        hm[a, il] = hlag[a]
                m = 3
                for a in range(3):
                    e_nu[j, a] = nu[a]
                    e_sd[j, a] = _row_std(hm[a], rv[a], pm)
            else:
                flag |= FLAG_VEL_MISSING
            mv = m
            nis = 0.0
            if mv > 0:
                nis = _nis(hm, rv, nu, pm, mv, sdiag)
                if nis > gate[mv] and nrej < max_rej:
                    flag |= FLAG_VEL_REJECTED
                    nrej += 1
                    m = 0
                else:
                    if nis > gate[mv]:
                        # re-acquisition after a streak of rejections: the model has lost
                        # the velocity, so its uncertainty is widened to the innovation
                        # (booked as extra process noise, so the smoother sees it too)
                        flag |= FLAG_FORCED
                        for a in range(3):
                            extra = e_nu[j, a] * e_nu[j, a]
                            p[iv + a, iv + a] += extra
                            e_qx[j, a] = extra
                            if record:
                                r_q[j, iv + a, iv + a] += extra
                        nis = _nis(hm, rv, nu, p, mv, sdiag)
                    flag |= FLAG_VEL_USED
                    nrej = 0
            e_nis[j] = nis
            e_dof[j] = mv
            if m > 0:
                for a in range(m):
                    _scalar_update(x, p, hm[a], rv[a], nu[a], u)
            # ---- position, every pos_dt seconds
            if ip >= 0 and ep_pok[j] and ep_t[j] - t_last_pos >= pos_dt - 1e-6:
                t_last_pos = ep_t[j]
                cr = c @ ep_pr[j]
                rm, rn = sd._radii(lat)
                dpos = np.array([(ep_pos[j, 0] - lat) * (rm + h),
                                 (ep_pos[j, 1] - lon) * (rn + h) * np.cos(lat),
                                 -(ep_pos[j, 2] - h)])
                base = m
                for a in range(3):
                    row = base + a
                    hm[row, :] = 0.0
                    hm[row, ip + a] = -1.0
                    nu[row] = dpos[a] + vel[a] * delta - cr[a]
                    sig = ep_psig[j, a]
                    rv[row] = 2.0 * sig * sig * pos_tau / pos_dt
                _skew_into(cr, hm, base, ia, -1.0)
                for a in range(3):
                    _scalar_update(x, p, hm[base + a], rv[base + a], nu[base + a], u)
                m += 3
                flag |= FLAG_POS_USED
            # ---- attitude fix from filter 2 (roll, heading at the epoch)
            if fx_ok[j]:
                roll, pitch, hdg = _euler(c)
                sr, cr_, tp = np.sin(roll), np.cos(roll), np.tan(pitch)
                rdot = w_nb[0] + (w_nb[1] * sr + w_nb[2] * cr_) * tp
                hdot = (w_nb[1] * sr + w_nb[2] * cr_) / np.cos(pitch)
                ch, sh, cp = np.cos(hdg), np.sin(hdg), np.cos(pitch)
                base = m
                hm[base, :] = 0.0
                hm[base + 1, :] = 0.0
                # Euler_true - Euler_est = A^-1 psi (rows roll and heading)
                hm[base, ia] = ch / cp
                hm[base, ia + 1] = sh / cp
                # heading fix as a function of pitch, psi = z + slope (theta - theta_f):
                # it leaves pitch to this filter (slope 0: a plain heading measurement)
                slope = fx_z[j, 3]
                pdot = w_nb[1] * cr_ - w_nb[2] * sr
                hm[base + 1, ia] = ch * tp + slope * sh
                hm[base + 1, ia + 1] = sh * tp - slope * ch
                hm[base + 1, ia + 2] = 1.0
                nu[base] = _wrap(fx_z[j, 0] - (roll - rdot * delta))
                nu[base + 1] = _wrap(fx_z[j, 1] + slope * ((pitch - pdot * delta) - fx_z[j, 2])
                                     - (hdg - hdot * delta))
                rv[base] = fx_sig[j, 0] ** 2
                rv[base + 1] = fx_sig[j, 1] ** 2
                hx0 = 0.0
                hx1 = 0.0
                for a in range(n):
                    hx0 += hm[base, a] * x[a]
                    hx1 += hm[base + 1, a] * x[a]
                nfix = np.array([nu[base] - hx0, nu[base + 1] - hx1])
                sfx = hm[base:base + 2] @ p @ hm[base:base + 2].T
                sfx[0, 0] += rv[base]
                sfx[1, 1] += rv[base + 1]
                nis2 = float(np.dot(nfix, np.linalg.solve(sfx, nfix)))
                for a in range(2):
                    e_nu[j, 9 + a] = nfix[a]
                    e_sd[j, 3 + a] = np.sqrt(sfx[a, a])
                if nis2 <= gate[2]:
                    for a in range(2):
                        _scalar_update(x, p, hm[base + a], rv[base + a], nu[base + a], u)
                    m += 2
                    flag |= FLAG_FIX_USED
                else:
                    flag |= FLAG_FIX_REJECTED
            if record:
                r_m[j] = m
                for a in range(m):
                    r_h[j, a] = hm[a]
                    r_r[j, a] = rv[a]
                    r_z[j, a] = nu[a]
            p = 0.5 * (p + p.T)
            e_p[j] = p
            e_x[j] = x
            e_flag[j] = flag
            # ---- feedback: correct the nominal with the estimate and reset it
            rm, rn = sd._radii(lat)
            psi = (x[ia], x[ia + 1], x[ia + 2])
            qn = sd._quat_mul(sd._rotvec_quat(psi), qnb)
            norm = np.sqrt(qn[0] ** 2 + qn[1] ** 2 + qn[2] ** 2 + qn[3] ** 2)
            qnb = (qn[0] / norm, qn[1] / norm, qn[2] / norm, qn[3] / norm)
            vel = (vel[0] - x[iv], vel[1] - x[iv + 1], vel[2] - x[iv + 2])
            if ip >= 0:
                lat -= x[ip] / (rm + h)
                lon -= x[ip + 1] / ((rn + h) * np.cos(lat))
                h += x[ip + 2]
            if ibg >= 0:
                bg -= x[ibg:ibg + 3]
            if img >= 0:
                mg -= x[img:img + 6]
                _cross_matrix(mg, tmp33)
                mgi = np.linalg.inv(tmp33)
            if iba >= 0:
                ba -= x[iba:iba + 3]
            if ima >= 0:
                ma -= x[ima:ima + 6]
                _cross_matrix(ma, tmp33)
                mai = np.linalg.inv(tmp33)
            if il >= 0:
                lag -= x[il]
            _dcm(qnb, c)
            e_nom[j, 0:3] = bg
            e_nom[j, 3:9] = mg
            e_nom[j, 9:12] = ba
            e_nom[j, 12:18] = ma
            e_nom[j, 18] = lag
            r0, p0_, h0 = _euler(c)
            e_att[j, 0] = r0 - (w_nb[0] + (w_nb[1] * np.sin(r0) + w_nb[2] * np.cos(r0))
                                * np.tan(p0_)) * delta
            e_att[j, 1] = p0_ - (w_nb[1] * np.cos(r0) - w_nb[2] * np.sin(r0)) * delta
            e_att[j, 2] = h0 - (w_nb[1] * np.sin(r0) + w_nb[2] * np.cos(r0)) / np.cos(p0_) \
                * delta
            for a in range(3):
                e_rate[j, a] = w_nb[a]
            phi[:, :] = 0.0
            for a in range(n):
                phi[a, a] = 1.0
            t_last = t[k]
            j += 1
        o_lat[k], o_lon[k], o_h[k] = lat, lon, h
        for a in range(3):
            o_v[k, a] = vel[a]
            o_wib[k, a] = w_ib[a]
            o_wnb[k, a] = w_nb[a]
        for a in range(4):
            o_q[k, a] = qnb[a]
    while j < m_ep:
        e_flag[j] = FLAG_NOT_RUN
        j += 1


# ----------------------------------------------------------------------------- alignment
@dataclass
class Alignment:
    """Initial nominal state: IMU sample index ``k0`` and the state at ``t_s[k0]``."""

    k0: int
    lat_rad: float
    lon_rad: float
    height_m: float
    v_ned: np.ndarray
    c_nb: np.ndarray
    heading_sigma_deg: float
    report: dict


def _mean_antenna_velocity(gps) -> tuple[np.ndarray, np.ndarray]:
    """Mean velocity over the boards with a 3-D fix, and whether any board had one."""
    ok = (gps.fix >= 3) & np.all(np.isfinite(gps.vel_ned), axis=2)
    w = ok[..., None].astype(float)
    num = np.nansum(np.where(ok[..., None], gps.vel_ned, 0.0) * w, axis=0)
    den = np.sum(w, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den, np.any(ok, axis=0)


def _triad(f_b, f_n, x_b, x_n) -> np.ndarray:
    """C_nb from a primary (specific force) and a secondary (forward axis) vector pair."""
    def frame(a, b):
        t1 = a / np.linalg.norm(a)
        t2 = np.cross(t1, b)
        t2 /= np.linalg.norm(t2)
        return np.column_stack([t1, t2, np.cross(t1, t2)])
    return frame(f_n, x_n) @ frame(f_b, x_b).T


def _ned_offset(lat0, lon0, h0, lat, lon, h) -> np.ndarray:
    m, n = frames.radii_of_curvature(lat0)
    return np.stack([(lat - lat0) * (m + h0), (lon - lon0) * (n + h0) * np.cos(lat0),
                     -(h - h0)], axis=-1)


def align(inputs: FilterInputs, opts: Filter1Options) -> Alignment:
    """Initial attitude, velocity and position, in motion (the DIO logs from 20 m/s).

    The first window of ``align_window_s`` in which the GPS ground speed exceeds
    ``align_speed_ms`` gives the NED acceleration (least-squares slope of the GPS velocity)
    and the mean specific force of the IMU over the same window. Attitude is the TRIAD
    solution of the pair (f_b <-> f_n = a_n - g_n), which fixes roll and pitch whatever the
    acceleration, and a forward-axis pair that fixes heading: on the ground (vertical speed
    under 1 m/s) body x points along the GPS track of the take-off roll, since a rolling
    aircraft does not crab; in the air (a flight whose log starts airborne) the track is off
    by the crab angle, so the heading of the two-antenna position baseline is used instead,
    with a larger initial uncertainty. Velocity is the GPS velocity advanced by the assumed
    lag; position the mean antenna position less the lever arm.
    """
    imu, gps = inputs.imu, inputs.gps
    v_mean, ok = _mean_antenna_velocity(gps)
    speed = np.hypot(v_mean[:, 0], v_mean[:, 1])
    good = ok & (speed >= opts.align_speed_ms)
    t0 = max(imu.t_s[0], gps.t_s[0])
    # Count epochs from the receiver's own interval (5 Hz here, 1 Hz on small UAVs).
    interval = float(np.median(np.diff(gps.t_s))) if gps.t_s.size > 1 else 0.2
    window = max(opts.align_window_s, 3.0 * interval)
    need = max(int(0.8 * window / interval), 3)
    for e0 in np.flatnonzero(good & (gps.t_s >= t0)):
        win = good & (gps.t_s >= gps.t_s[e0]) & (gps.t_s <= gps.t_s[e0] + window)
        if np.sum(win) >= need:
            break
    else:
        raise NavigationInputError(
            f"no {opts.align_window_s:.0f} s window with GPS ground speed above "
            f"{opts.align_speed_ms:.0f} m/s: filter 1 cannot align")
    te = gps.t_s[win]
    ve = v_mean[win]
    coef = np.polyfit(te - te[0], ve, 1)  # (2, 3): slope, intercept
    a_n = coef[0]
    sel = (imu.t_s > te[0]) & (imu.t_s <= te[-1])
    f_b = imu.accel_ms2[sel].mean(axis=0)
    lat0 = float(np.nanmean(gps.lat_rad[:, e0]))
    h0 = float(np.nanmean(gps.height_m[:, e0]))
    f_n = a_n - frames.gravity_ned(lat0, h0)
    on_ground = abs(float(np.mean(ve[:, 2]))) < 1.0
    both = np.all(gps.fix[:, win] >= 3, axis=0)
    rb = inputs.antenna_m[1] - inputs.antenna_m[0]
    # One antenna (or two at one place) has no baseline: the track is the heading then,
    # off by the crab angle in the air, hence the wider initial uncertainty.
    single = np.linalg.norm(rb[:2]) < 1.0
    if on_ground or single or not np.any(both):
        track = np.arctan2(np.mean(ve[:, 1]), np.mean(ve[:, 0]))
        heading_sigma = opts.init_heading_sigma_deg if on_ground else \
            max(opts.init_heading_sigma_deg, AIRBORNE_TRACK_SIGMA_DEG)
        source = "gps_track" if on_ground else "gps_track_airborne"
    else:
        idx = np.flatnonzero(win)[both]
        base = _ned_offset(gps.lat_rad[0, idx], gps.lon_rad[0, idx], gps.height_m[0, idx],
                           gps.lat_rad[1, idx], gps.lon_rad[1, idx], gps.height_m[1, idx])
        b = base.mean(axis=0)
        track = np.arctan2(b[1], b[0]) - np.arctan2(rb[1], rb[0])
        heading_sigma = max(opts.init_heading_sigma_deg,
                            np.rad2deg(3.0 / np.linalg.norm(rb[:2])))
        source = "antenna_baseline"
    c_nb = _triad(f_b, f_n, np.array([1.0, 0.0, 0.0]),
                  np.array([np.cos(track), np.sin(track), 0.0]))
    k0 = int(np.searchsorted(imu.t_s, te[0]))
    lag0 = opts.initial_gps_lag_s if opts.gps_lag else opts.fixed_gps_lag_s
    v0 = coef[1] + a_n * (imu.t_s[k0] - te[0] + lag0)
    lat_a = np.nanmean(gps.lat_rad[:, e0])
    lon_a = np.nanmean(gps.lon_rad[:, e0])
    r_mid = inputs.antenna_m.mean(axis=0)
    off = c_nb @ r_mid - v0 * (imu.t_s[k0] - gps.t_s[e0])
    m, n = frames.radii_of_curvature(lat_a)
    lat_i = lat_a - off[0] / (m + h0)
    lon_i = lon_a - off[1] / ((n + h0) * np.cos(lat_a))
    roll, pitch, heading = frames.dcm_to_euler(c_nb)
    report = {
        "gps_time_s": float(imu.t_s[k0]), "heading_source": source,
        "imu_samples_before_alignment": k0,
        "roll_deg": float(np.rad2deg(roll)), "pitch_deg": float(np.rad2deg(pitch)),
        "heading_deg": float(np.rad2deg(heading)), "ground_speed_ms": float(speed[e0]),
    }
    return Alignment(k0, float(lat_i), float(lon_i), h0 + off[2], v0, c_nb, heading_sigma,
                     report)


# ----------------------------------------------------------------------------- epochs
def _epoch_arrays(inputs: FilterInputs, opts: Filter1Options, attitude_fix):
    """Kernel record of the GPS epochs (and attitude fixes aligned to them)."""
    gps = inputs.gps
    mep = gps.t_s.size
    vok = (gps.fix >= 3) & np.all(np.isfinite(gps.vel_ned), axis=2)
    vel = np.where(vok[..., None], gps.vel_ned, 0.0)
    sacc = np.where(np.isfinite(gps.sacc_ms), gps.sacc_ms, opts.vel_sigma_floor_ms)
    sv = np.repeat(sacc[..., None], 3, axis=2)
    pok_b = vok & np.isfinite(gps.lat_rad) & np.isfinite(gps.height_m)
    w = pok_b.astype(float)
    den = np.maximum(w.sum(axis=0), 1.0)
    pos = np.stack([np.sum(np.where(pok_b, a, 0.0), axis=0) / den
                    for a in (gps.lat_rad, gps.lon_rad, gps.height_m)], axis=1)
    pr = (w[:, :, None] * inputs.antenna_m[:, None, :]).sum(axis=0) / den[:, None]
    hacc = np.where(np.isfinite(gps.hacc_m), gps.hacc_m, 2.0)
    hacc = np.sum(np.where(pok_b, hacc, 0.0), axis=0) / den
    psig = np.column_stack([hacc, hacc, opts.vertical_position_factor * hacc])
    pok = np.any(pok_b, axis=0)
    fz = np.zeros((mep, 4))  # roll, heading, filter 2's pitch, d heading / d pitch
    fsig = np.ones((mep, 2))
    fok = np.zeros(mep, dtype=np.bool_)
    n_fix = 0
    if attitude_fix is not None and len(attitude_fix):
        fx = attitude_fix[attitude_fix["valid"].astype(bool)]
        tf = fx["gps_time_s"].to_numpy(float)
        i = np.clip(np.searchsorted(gps.t_s, tf), 0, mep - 1)
        i0 = np.clip(i - 1, 0, mep - 1)
        i = np.where(np.abs(gps.t_s[i0] - tf) < np.abs(gps.t_s[i] - tf), i0, i)
        near = np.abs(gps.t_s[i] - tf) < 0.005
        ii = i[near]
        fz[ii, 0] = fx["roll_rad"].to_numpy(float)[near]
        fz[ii, 1] = fx["heading_rad"].to_numpy(float)[near]
        fsig[ii, 0] = fx["roll_std_rad"].to_numpy(float)[near]
        fsig[ii, 1] = fx["heading_std_rad"].to_numpy(float)[near]
        cond = ("pitch_rad", "heading_pitch_slope", "heading_std_given_pitch_rad")
        if all(col in fx for col in cond):
            slope = fx["heading_pitch_slope"].to_numpy(float)[near]
            given = fx["heading_std_given_pitch_rad"].to_numpy(float)[near]
            pf = fx["pitch_rad"].to_numpy(float)[near]
            use = np.isfinite(slope) & np.isfinite(given) & np.isfinite(pf) & (given > 0)
            fz[ii[use], 2], fz[ii[use], 3] = pf[use], slope[use]
            fsig[ii[use], 1] = given[use]
        fok[ii] = np.all(np.isfinite(fz[ii]), axis=1) & np.all(fsig[ii] > 0, axis=1)
        n_fix = int(fok.sum())
    c = np.ascontiguousarray
    return KernelEpochs(gps.t_s.astype(float), c(vel), c(sv), c(vok), c(pos), c(psig), pok,
                        c(pr), fz, fsig, fok, c(inputs.antenna_m, dtype=float)), n_fix


# ----------------------------------------------------------------------------- outputs
def euler_jacobian(roll, pitch, heading) -> np.ndarray:
    """A^-1 of (..., 3, 3): Euler-angle increments of a small NED rotation vector psi
    (Euler_true - Euler_est = A^-1 psi for C_true = (I + [psi x]) C_est), Eqs. 4-6."""
    del roll
    ch, sh = np.cos(heading), np.sin(heading)
    cp, tp = np.cos(pitch), np.tan(pitch)
    j = np.zeros(np.shape(heading) + (3, 3))
    j[..., 0, 0], j[..., 0, 1] = ch / cp, sh / cp
    j[..., 1, 0], j[..., 1, 1] = -sh, ch
    j[..., 2, 0], j[..., 2, 1], j[..., 2, 2] = ch * tp, sh * tp, 1.0
    return j


def sample_rates(t: np.ndarray, w_mean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rate at each sample time and its derivative from interval means (each sample is the
    mean over the interval ending at it): w(t_k) = (w_k + w_k+1)/2, dw/dt(t_k) = (w_k+1 -
    w_k) / ((t_k+1 - t_k-1) / 2)."""
    w = w_mean.copy()
    wd = np.zeros_like(w)
    if t.size >= 3:
        w[:-1] = 0.5 * (w_mean[:-1] + w_mean[1:])
        span = np.empty(t.size)
        span[1:-1] = 0.5 * (t[2:] - t[:-2])
        span[0], span[-1] = t[1] - t[0], t[-1] - t[-2]
        wd[:-1] = (w_mean[1:] - w_mean[:-1]) / span[:-1, None]
        wd[-1] = wd[-2]
    return w, wd


def sample_sensor_model(nom: np.ndarray, ep_k: np.ndarray, k0: int, n_samples: int,
                        lag0: float) -> np.ndarray:
    """Per-sample (from k0) nominal sensor model (the 19 columns of ``e_nom``): the values
    after the last update at or before each sample; the initial model before the first."""
    idx = np.searchsorted(ep_k, np.arange(k0, n_samples), side="right") - 1
    out = np.zeros((n_samples - k0, nom.shape[1]))
    out[:, 18] = lag0
    ok = idx >= 0
    out[ok] = nom[idx[ok]]
    return out


def nav_table(t, lat, lon, h, v, q, w_nb_mean, model) -> pd.DataFrame:
    """The 40 Hz navigation table (Filter1Result.table columns); ``model`` the per-sample
    sensor model (``sample_sensor_model``) for the bias columns."""
    c = sd.quaternion_to_dcm(q)
    roll, pitch, heading = frames.dcm_to_euler(c)
    w, wd = sample_rates(t, w_nb_mean)
    return pd.DataFrame({
        "gps_time_s": t, "lat_deg": np.rad2deg(lat), "lon_deg": np.rad2deg(lon), "alt_m": h,
        "vn_ms": v[:, 0], "ve_ms": v[:, 1], "vd_ms": v[:, 2],
        "roll_deg": np.rad2deg(roll), "pitch_deg": np.rad2deg(pitch),
        "heading_deg": np.rad2deg(heading),
        "roll_rad": roll, "pitch_rad": pitch, "heading_rad": heading,
        "p_rads": w[:, 0], "q_rads": w[:, 1], "r_rads": w[:, 2],
        "wdot_x_rads2": wd[:, 0], "wdot_y_rads2": wd[:, 1], "wdot_z_rads2": wd[:, 2],
        "gyro_bias_x_rads": model[:, 0], "gyro_bias_y_rads": model[:, 1],
        "gyro_bias_z_rads": model[:, 2], "accel_bias_x_ms2": model[:, 9],
        "accel_bias_y_ms2": model[:, 10], "accel_bias_z_ms2": model[:, 11],
        "gps_lag_s": model[:, 18],
    })


def epoch_table(t, att, rates, cov, ix, nom) -> pd.DataFrame:
    """The 5 Hz table of attitude, rates and sensor model with covariances."""
    jac = euler_jacobian(att[:, 0], att[:, 1], att[:, 2])
    ia, iv = ix[0], ix[1]
    pe = jac @ cov[:, ia:ia + 3, ia:ia + 3] @ np.swapaxes(jac, 1, 2)
    out = {"gps_time_s": t, "roll_rad": att[:, 0], "pitch_rad": att[:, 1],
           "heading_rad": np.mod(att[:, 2], 2 * np.pi)}
    for i, name in enumerate(("roll", "pitch", "heading")):
        out[f"{name}_std_rad"] = np.sqrt(pe[:, i, i])
    out["cov_roll_pitch"], out["cov_roll_heading"] = pe[:, 0, 1], pe[:, 0, 2]
    out["cov_pitch_heading"] = pe[:, 1, 2]
    for i, name in enumerate(("p", "q", "r")):
        out[f"{name}_rads"] = rates[:, i]
        out[f"{name}_std_rads"] = (np.sqrt(cov[:, ix[3] + i, ix[3] + i]) if ix[3] >= 0
                                   else np.zeros(t.size))
    for i, ax in enumerate("ned"):
        out[f"v{ax}_std_ms"] = np.sqrt(cov[:, iv + i, iv + i])
    def state_std(block: int, i: int) -> np.ndarray:
        k = ix[block]
        return np.sqrt(cov[:, k + i, k + i]) if k >= 0 else np.zeros(t.size)

    for i, ax in enumerate("xyz"):
        out[f"gyro_bias_{ax}_rads"] = nom[:, i]
        out[f"accel_bias_{ax}_ms2"] = nom[:, 9 + i]
        out[f"accel_bias_{ax}_std_ms2"] = state_std(5, i)
    for i, name in enumerate(("dpsi1", "dtheta1", "dpsi2", "dphi2", "dtheta3", "dphi3")):
        out[f"gyro_cross_{name}_rad"] = nom[:, 3 + i]
        out[f"accel_cross_{name}_rad"] = nom[:, 12 + i]
        out[f"gyro_cross_{name}_std_rad"] = state_std(4, i)
        out[f"accel_cross_{name}_std_rad"] = state_std(6, i)
    out["gps_lag_s"] = nom[:, 18]
    out["gps_lag_std_s"] = (np.sqrt(cov[:, ix[7], ix[7]]) if ix[7] >= 0
                            else np.zeros(t.size))
    return pd.DataFrame(out)


def innovation_table(ep_t, e, mode) -> pd.DataFrame:
    """Residual table: per epoch and axis the velocity innovation at the IMU (m/s), its
    predicted std sqrt(H P H' + R), the NIS with its degrees of freedom, and context."""
    nu, std, flag = e["nu"], e["sd"], e["flag"]
    has = (flag & (FLAG_VEL_USED | FLAG_VEL_REJECTED)) != 0
    avg = np.where(has[:, None], nu[:, :3], np.nan)
    fix_nu, fix_std = nu[:, 9:11], std[:, 3:5]
    std = np.where(has[:, None], std[:, :3], np.nan)
    acc = e["acc"]
    out = {"gps_time_s": ep_t}
    for i, ax in enumerate("ned"):
        out[f"innovation_{ax}_ms"] = avg[:, i]
    for i, ax in enumerate("ned"):
        out[f"predicted_std_{ax}_ms"] = std[:, i]
    out["nis"] = np.where(has, e["nis"], np.nan)
    out["nis_dof"] = e["dof"]
    if mode == 2:
        for b in range(2):
            for i, ax in enumerate("ned"):
                out[f"innovation{b + 1}_{ax}_ms"] = np.where(has, nu[:, 3 + 3 * b + i], np.nan)
    # Filter 2's attitude fixes (roll, heading given pitch) against the prediction, rad.
    for i, ax in enumerate(("roll", "heading")):
        out[f"fix_innovation_{ax}_rad"] = fix_nu[:, i]
        out[f"fix_predicted_std_{ax}_rad"] = fix_std[:, i]
    out["fix_used"] = (flag & FLAG_FIX_USED) != 0
    out["used"] = (flag & FLAG_VEL_USED) != 0
    out["rejected"] = (flag & FLAG_VEL_REJECTED) != 0
    out["flags"] = flag.astype(np.int64)
    out["roll_deg"] = np.rad2deg(e["att"][:, 0])
    out["heading_deg"] = np.rad2deg(np.mod(e["att"][:, 2], 2 * np.pi))
    out["yaw_rate_dps"] = np.rad2deg(e["rate"][:, 2])
    out["accel_ms2"] = np.linalg.norm(acc, axis=1)
    out["gps_lag_s"] = e["nom"][:, 18]
    return pd.DataFrame(out)


# ----------------------------------------------------------------------------- driver
def _gates(p: float) -> np.ndarray:
    return np.array([np.inf] + [float(chi2.isf(p, m)) for m in range(1, _MAX_ROWS + 1)])


def run_filter1(inputs: FilterInputs, config: AircraftConfig,
                attitude_fix: pd.DataFrame | None = None,
                options: Filter1Options | None = None) -> Filter1Result:
    """Forward pass of filter 1 over a flight (module docstring).

    ``attitude_fix``: optional filter-2 table with ``gps_time_s roll_rad heading_rad
    roll_std_rad heading_std_rad valid`` at GPS epochs (matched to within 5 ms); valid rows
    are used as roll and heading measurements. If it also has ``pitch_rad
    heading_pitch_slope heading_std_given_pitch_rad``, the heading is used as a function of
    pitch (psi = heading + slope (theta - pitch)) with the conditional std, so filter 2's own
    pitch (which is filter 1's, fed back) is not counted twice. Returns a
    :class:`Filter1Result` whose ``store`` feeds ``smoother.smooth``.
    """
    opts = options or Filter1Options.from_config(config)
    if opts.meas_mode not in MEAS_MODES:
        raise ValueError(f"meas_mode must be one of {sorted(MEAS_MODES)}")
    ix, n = state_layout(opts)
    al = align(inputs, opts)
    imu = inputs.imu
    ep, n_fix = _epoch_arrays(inputs, opts, attitude_fix)
    nt, mep = imu.t_s.size, ep.t_s.size
    lag0 = opts.initial_gps_lag_s if opts.gps_lag else opts.fixed_gps_lag_s
    init = np.concatenate([[al.lat_rad, al.lon_rad, al.height_m], al.v_ned,
                           sd.dcm_to_quaternion(al.c_nb), [lag0]])
    p0 = initial_covariance(opts, ix, n, al.heading_sigma_deg)
    qc = process_noise(opts, ix, n)
    mode = MEAS_MODES[opts.effective_mode()]
    par = KernelParams(mode, bool(opts.record), float(opts.fixed_gps_lag_s),
                       float(opts.vel_sigma_floor_ms), float(opts.vertical_factor),
                       float(opts.flex_vertical_sigma_ms), float(opts.position_interval_s),
                       float(opts.position_corr_time_s), int(opts.max_consecutive_rejects))
    o = KernelNavOut(np.full(nt, np.nan), np.full(nt, np.nan), np.full(nt, np.nan),
                     np.full((nt, 3), np.nan), np.full((nt, 4), np.nan),
                     np.full((nt, 3), np.nan), np.full((nt, 3), np.nan))
    eo = _epoch_out(mep, n)
    nr = mep if opts.record else 1
    ro = KernelRecord(np.zeros((nr, _MAX_ROWS, n)), np.zeros((nr, _MAX_ROWS)),
                      np.zeros((nr, _MAX_ROWS)), np.zeros(nr, np.int64), np.zeros((nr, n, n)))
    imu_rec = KernelImu(imu.t_s, imu.gyro_rads, imu.accel_ms2)
    _kernel(imu_rec, al.k0, init, p0, qc, ix, par, _gates(opts.gate_probability), ep, o, eo, ro)
    o, e, r = o._asdict(), eo._asdict(), ro._asdict()
    k0 = al.k0
    # the first sample carries no interval: give it the rates of the first interval
    for key in ("wib", "wnb"):
        o[key][k0] = o[key][min(k0 + 1, nt - 1)]
    used = e["k"] >= 0
    if not used.all():
        # keep the processed epochs only, one array at a time (the big ones are n x n each)
        for key in list(e):
            e[key] = e[key][used]
        if opts.record:
            r = {key: val[used] for key, val in r.items()}
    ep_t = ep.t_s[used]
    model = sample_sensor_model(e["nom"], e["k"], k0, nt, lag0)
    table = nav_table(imu.t_s[k0:], o["lat"][k0:], o["lon"][k0:], o["h"][k0:], o["v"][k0:],
                      o["q"][k0:], o["wnb"][k0:], model)
    epochs = epoch_table(ep_t, e["att"], e["rate"], e["p"], ix, e["nom"])
    innov = innovation_table(ep_t, e, mode)
    report = _report(opts, al, e, innov, epochs, n_fix, inputs)
    store = {"ix": ix, "n": n, "k0": k0, "t": imu.t_s, "o": o, "e": e, "ep_t": ep_t,
             "qc": qc, "options": opts, "model": model}
    if opts.record:
        store["record"] = r
        store["p0"] = p0
    return Filter1Result(table, epochs, innov, report, store)


def _report(opts, al, e, innov, epochs, n_fix, inputs) -> dict:
    """The summary of a filter-1 run (report['navigation'])."""
    flag = e["flag"]
    conv = innov["gps_time_s"] > innov["gps_time_s"].iloc[0] + 60.0 if len(innov) else []
    inn = innov[conv & innov["used"]] if len(innov) else innov
    rep = {
        "extensions": opts.extensions(),
        "alignment": al.report,
        "epochs": int(flag.size),
        "epochs_velocity_used": int(np.sum((flag & FLAG_VEL_USED) != 0)),
        "epochs_rejected_gate": int(np.sum((flag & FLAG_VEL_REJECTED) != 0)),
        "epochs_forced_accept": int(np.sum((flag & FLAG_FORCED) != 0)),
        "epochs_no_3d_fix": int(np.sum((flag & FLAG_VEL_MISSING) != 0)),
        "epochs_position_used": int(np.sum((flag & FLAG_POS_USED) != 0)),
        "attitude_fixes_given": n_fix,
        "attitude_fixes_used": int(np.sum((flag & FLAG_FIX_USED) != 0)),
        "attitude_fixes_rejected": int(np.sum((flag & FLAG_FIX_REJECTED) != 0)),
        "innovation_rms_ms": {ax: float(np.sqrt(np.nanmean(inn[f"innovation_{ax}_ms"] ** 2)))
                              for ax in "ned"} if len(inn) else {},
        "nis_mean": float(np.nanmean(inn["nis"])) if len(inn) else None,
        "nis_dof": int(np.median(inn["nis_dof"])) if len(inn) else None,
        "inputs": inputs.report,
    }
    rep.update(sensor_model_summary(epochs, std_factor=innovation_colour_factor(innov)))
    return rep


#: block (s) of the batch means that read the innovations' colour: past the correlation
#: time of GPS velocity noise (a second or so) and short of a flight's manoeuvres
COLOUR_BLOCK_S = 10.0


def innovation_colour_factor(innov: pd.DataFrame, block_s: float = COLOUR_BLOCK_S) -> float:
    """How much wider than the filter's own the sensor-error states' std is: the square
    root of the long-run variance of the normalised GPS velocity innovations over their
    variance (batch means over ``block_s``; the largest of N, E, D, and at least 1).

    The filter takes the GPS velocity errors as white; a coloured error informs the
    states less than it says, in this ratio. Calibration flight, seed 100, both triads'
    cross-axis angles as states: 1.1 on the simulator's white noise; 1.6 on its mismatch
    variant, whose errors in units of the filter's std had an RMS of 2.2-3.0.
    """
    if not len(innov) or "used" not in innov:
        return 1.0
    inn = innov[innov["used"].to_numpy(bool)]
    t = inn["gps_time_s"].to_numpy(float)
    if t.size < 20:
        return 1.0
    b = max(int(round(block_s / float(np.median(np.diff(t))))), 1)
    m = t.size // b
    if m < 10:
        return 1.0
    ratios = [1.0]
    for ax in "ned":
        z = (inn[f"innovation_{ax}_ms"] / inn[f"predicted_std_{ax}_ms"]).to_numpy(float)
        z = z[np.isfinite(z)]
        m = z.size // b
        if m < 10 or np.var(z) <= 0.0:
            continue
        means = z[: m * b].reshape(m, b).mean(axis=1)
        ratios.append(b * float(np.var(means)) / float(np.var(z)))
    return float(np.sqrt(max(ratios)))


def sensor_model_summary(epochs: pd.DataFrame, prefix: str = "", over_flight: bool = False,
                         std_factor: float = 1.0) -> dict:
    """Sensor-model estimates, their standard deviations (``*_std_*``: the filter's own, zero
    for a state not in the model) and the GPS-lag statistics after the first minute.

    Biases in deg/h and mg, cross-axis angles in mrad (order of CROSS_AXIS_ANGLES), lag in
    ms; the lag mean/std skip the first 60 s, where the estimate is still converging. The
    forward pass reports its last epoch; ``over_flight`` (the smoother's track) reports the
    mean after the first minute, the mean of the track's std, and ``*_spread_*``, how far
    the track moves over the flight (its std in time): a bias that drifts faster than the
    filter's random walk lets it is found as its flight mean, while the track's value at
    any one epoch lags the drift (calibration flight, 200 deg/h with the simulator's 30 %
    drift: the mean within 0.3-2.6 deg/h, the last epoch 17-30 deg/h off, std 2.4).
    ``std_factor`` widens the stds (``innovation_colour_factor``; ``*_filter_std_*`` keep
    the filter's own), and is reported as ``std_colour_factor``."""
    if not len(epochs):
        return {}
    names = ("dpsi1", "dtheta1", "dpsi2", "dphi2", "dtheta3", "dphi3")
    lag = epochs["gps_lag_s"].to_numpy()
    late = (epochs["gps_time_s"] > epochs["gps_time_s"].iloc[0] + 60.0).to_numpy().copy()
    if not late.any():
        late[:] = True
    rows = epochs[late] if over_flight else epochs.iloc[[-1]]

    def value(col: str, scale: float) -> float:
        return float(rows[col].mean() / scale) if col in rows else float("nan")

    groups = {
        ("gyro_bias", "deg_h"): [(f"gyro_bias_{a}_rads", f"{b}_std_rads", _DEG_PER_H)
                                 for a, b in zip("xyz", "pqr", strict=True)],
        ("accel_bias", "mg"): [(f"accel_bias_{a}_ms2", f"accel_bias_{a}_std_ms2", _MG)
                               for a in "xyz"],
        ("gyro_cross_axis", "mrad"): [(f"gyro_cross_{a}_rad", f"gyro_cross_{a}_std_rad", 1e-3)
                                      for a in names],
        ("accel_cross_axis", "mrad"): [
            (f"accel_cross_{a}_rad", f"accel_cross_{a}_std_rad", 1e-3) for a in names],
    }
    out = {}
    for (name, unit), cols in groups.items():
        out[f"{prefix}{name}_{unit}"] = [value(c, sc) for c, _, sc in cols]
        own = [value(sd, sc) for _, sd, sc in cols]
        out[f"{prefix}{name}_filter_std_{unit}"] = own
        out[f"{prefix}{name}_std_{unit}"] = [v * std_factor for v in own]
        if over_flight:
            out[f"{prefix}{name}_spread_{unit}"] = [
                float(rows[c].std(ddof=0) / sc) if c in rows else float("nan")
                for c, _, sc in cols]
    return {
        **out,
        f"{prefix}std_colour_factor": float(std_factor),
        f"{prefix}gps_lag_ms": {"mean": float(np.mean(lag[late]) * 1e3),
                                "std": float(np.std(lag[late]) * 1e3),
                                "final": float(lag[-1] * 1e3)},
    }
