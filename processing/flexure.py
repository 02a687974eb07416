"""Wing-flexure Kalman filter (Foster & Chan 2012, section 5, Eqs. 43-58) as a chain stage.

The probe's accelerometer triad (40 Hz, probe frame) is reconciled with the IMU's specific
force (body frame) through the flexing-wing kinematics of Eq. 50::

    a2 = eta + (I + mu) C21(v0 + dv) [f1 + d'' n + 2 w x (d' n)
                                      + w' x (r12 + d n) + w x w x (r12 + d n)]

where ``f1`` is the IMU's specific force (it stands for ``C1e r0'' - g C1e e3``), ``n`` the
upward unit normal of the starboard wing plane (body axes, ``(0, -sin 6.5 deg, -cos 6.5 deg)``
for the reference dihedral; the wind stage uses the same vector), ``r12`` the probe position
and ``C21`` the roll of Eq. 52 (``processing.frames.roll_matrix``).

State (Eq. 53), in this order::

    0 d      tip displacement along n (m, positive up)
    1 d'     its rate (m/s)
    2 d''    its acceleration (m/s^2)
    3 dv     probe roll deflection (rad, Eq. 47)
    4 gamma  dv per metre of d (rad/m, Eq. 57)
    5-7      eta, the probe accelerometer biases relative to the IMU (m/s^2, Eq. 49)
    8-13     the cross-axis angles of mu in the order of Eq. 26 / filter 1:
             dpsi1, dtheta1, dpsi2, dphi2, dtheta3, dphi3 (rad)

Transition: Eqs. 54-58. The accelerometers report the mean over the 25 ms before each
sample, so d'' at step n is the mean tip acceleration over (t_{n-1}, t_n]: the process noise
therefore enters d'' before it is integrated into d and d' (the discrete Wiener-process
acceleration model, noise gain G = [dt^2/2, dt, 1]), which leaves d' free of the half-sample
lag a post-integration noise would give. The noise on d'' is sized for the 4 Hz bending
mode: a sinusoid of RMS acceleration ``sigma_a`` at ``mode_hz`` changes by about
``2 pi mode_hz sigma_a dt`` per step, so the jerk density is ``q = (2 pi f sigma_a)^2 dt_nom``.
With the defaults (6 m/s^2 at 4 Hz, about the tip acceleration in strong turbulence) the
per-step change allowed, 3.8 m/s^2, is two orders above the accelerometer noise: the filter
follows the measured tip acceleration within a sample and leaves the low frequencies to the
virtual measurement. A damped-oscillator process model was not adopted: the measured
acceleration already pins d'' every sample, so a mode model adds only a dependence on a
frequency and damping that real wings change with fuel and speed.

Measurements (section 5.2): the three probe accelerometers (EKF, linearised about the
predicted state) and the virtual measurement ``d = 0`` with standard deviation
``virtual_sigma_m``; its size (default 0.05 m) was set by experiment on the simulator's
strongly turbulent leg (seed 7, truth navigation): at 0.05 m the mean displacement is
0.4 mm and the estimated/true displacement amplitude is 1.04 (0.05-0.5 Hz), 0.98
(0.5-2 Hz) and 0.96 (2-8 Hz), i.e. no damping of real motion down to about 0.07 Hz; at
0.2-0.5 m the low band wanders (ratio 1.5-2.2, mean -2 to -9 mm) because a small bias
error is then integrated into d for longer. Quasi-static deflections (a turn's load factor
held for tens of seconds) are pulled to zero, as the paper's d = 0 intends.

Angular rate ``w`` is the navigation product's body rate (``p_rads q_rads r_rads``, w_nb) when
it exists, else the IMU gyros (which include the earth rate, 15 deg/h, negligible in these
lever-arm terms). ``w'`` over each accelerometer window is the difference of the
instantaneous rate at its two ends divided by the window: the exact window mean of w',
which for window-averaged gyros is a central difference, followed by an optional
Savitzky-Golay smoothing (``wdot_smoothing`` samples).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from numba import njit
from scipy import interpolate, signal

from processing import frames, stage_health
from processing.inertial_samples import inertial_stream
from processing.kalman import quad, scalar_update
from processing.navigation.inputs import regularise_imu_times
from processing.stage_health import StageHealth
from processing.wind_product import probe_position_m, wing_normal_body

N_STATES = 15
STATE_NAMES = ("d_m", "ddot_ms", "d2dot_ms2", "delta_v_rad", "gamma", "eta_x_ms2",
               "eta_y_ms2", "eta_z_ms2", "dpsi1_rad", "dtheta1_rad", "dpsi2_rad",
               "dphi2_rad", "dtheta3_rad", "dphi3_rad", "k_load_m_per_g")
CROSS_AXIS_NAMES = STATE_NAMES[8:14]
#: Standard gravity, the unit of the load factor (m/s^2).
G0_MS2 = 9.80665
ACCEL_PERIOD_S = 1.0 / 40.0
ACCEL_FULL_SCALE_MS2 = 32767 * 0.002  # ADP_ACCEL: int16 at 0.002 m/s^2 (spec, 0x302)


@dataclass
class FlexOptions:
    """Tuning of the flexure filter (SI units; see the module docstring for the choices)."""

    mode_hz: float | None = None  # bending mode the d'' noise is sized for; None: from data
    sigma_a_ms2: float | None = None  # RMS tip acceleration the d'' noise allows; None: data
    sigma_a_margin: float = 2.0  # data-sized sigma_a = margin x measured tip accel RMS
    load_factor_model: bool = True  # virtual measurement d = K (n - 1), K a state (m/g)
    k_load_sigma0_m_per_g: float = 1.0
    k_load_rw_m_per_g_sqrt_s: float = 1e-4
    virtual_sigma_m: float = 0.05  # std of the virtual measurement d = 0
    accel_sigma_ms2: tuple = (0.05, 0.05, 0.05)  # probe accel noise incl. w' noise (x, y, z)
    bias_sigma0_ms2: float = 0.1  # initial std of eta (10 mg: MEMS triad and IMU together)
    bias_rw_ms2_sqrt_s: float = 1e-5  # bias drift
    cross_sigma0_rad: float = 5e-3
    cross_rw_rad_sqrt_s: float = 1e-7
    dv_sigma0_rad: float = 1e-3  # an offset of dv is a y bias until the aircraft manoeuvres
    dv_rw_rad_sqrt_s: float = 1e-4  # torsion the model leaves out
    gamma0_rad_m: float | None = None  # None: -1.5 / semi-span, a cantilever's tip slope
    gamma_sigma0_rad_m: float = 0.05  # a third of the reference value (0.16 rad/m)
    gamma_rw_rad_m_sqrt_s: float = 1e-5
    wdot_smoothing: int = 1  # Savitzky-Golay window (samples, odd) on w'; 1 = none
    #: IMU force and rates over each probe window from their running integrals
    #: (``WindowIntegral``): exact, as the probe residual streams need. The filter keeps
    #: the interpolated means (False), whose smoothing it prefers to the exact w' noise:
    #: short flight, seed 475, displacement error 4.9 mm RMS against 8.4 mm exact.
    integral_means: bool = False
    #: with integral_means, w' over one more window (``WindowIntegral.mean_derivative``)
    integral_wdot_smoothed: bool = False
    match_noise: bool = True  # second pass with accel noise matched to the innovations
    accel_sigma_floor_ms2: float = 0.01
    nominal_rate_hz: float = 40.0

    def q_jerk(self, mode_hz: float, sigma_a_ms2: float) -> float:
        """Jerk noise density (m^2/s^5): the per-step change of a mode_hz sinusoid."""
        w = 2.0 * np.pi * mode_hz
        return (w * sigma_a_ms2) ** 2 / self.nominal_rate_hz


# ------------------------------------------------------------------ the compiled filter


@njit(cache=True)
def _cross(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True)
def _f_rows(m, dt, gam, dd):
    """m <- F m for the transition Jacobian of Eqs. 54-57 (rows 3, 0, 1 change)."""
    h = 0.5 * dt * dt
    n = m.shape[1]
    for j in range(n):
        m1, m2 = m[1, j], m[2, j]
        m[3, j] = m[3, j] + gam * dt * m1 + gam * h * m2 + dd * m[4, j]
        m[0, j] = m[0, j] + dt * m1 + h * m2
        m[1, j] = m1 + dt * m2


@njit(cache=True)
def _f_cols(m, dt, gam, dd):
    """m <- m F^T (columns 3, 0, 1 change)."""
    h = 0.5 * dt * dt
    n = m.shape[0]
    for i in range(n):
        m1, m2 = m[i, 1], m[i, 2]
        m[i, 3] = m[i, 3] + gam * dt * m1 + gam * h * m2 + dd * m[i, 4]
        m[i, 0] = m[i, 0] + dt * m1 + h * m2
        m[i, 1] = m1 + dt * m2


@njit(cache=True)
def predict(x, p, dt, q_jerk, q_rw):
    """Eqs. 54-58 on the state and the covariance (EKF), noise entering d'' first."""
    gam = x[4]
    dd = x[1] * dt + 0.5 * x[2] * dt * dt
    _f_rows(p, dt, gam, dd)
    _f_cols(p, dt, gam, dd)
    x[0] += dd
    x[1] += x[2] * dt
    x[3] += gam * dd
    g = np.zeros(x.size)
    g[0] = 0.5 * dt * dt
    g[1] = dt
    g[2] = 1.0
    g[3] = gam * g[0]
    qj = q_jerk * dt
    for i in range(4):
        for j in range(4):
            p[i, j] += qj * g[i] * g[j]
    for i in range(3, x.size):
        p[i, i] += q_rw[i] * dt


@njit(cache=True)
def measurement(x, f1, w, wd, r, nv, v0, h):
    """Predicted probe accelerometer output (Eq. 50) and its Jacobian ``h`` (3 x 14)."""
    d, d1, d2 = x[0], x[1], x[2]
    rr = r + d * nv
    wxn = np.empty(3)
    wxrr = np.empty(3)
    t1 = np.empty(3)
    t2 = np.empty(3)
    _cross(w, nv, wxn)
    _cross(w, rr, wxrr)
    _cross(wd, rr, t1)
    _cross(w, wxrr, t2)
    u = f1 + d2 * nv + 2.0 * d1 * wxn + t1 + t2
    _cross(wd, nv, t1)
    _cross(w, wxn, t2)
    du_d = t1 + t2
    ang = v0 + x[3]
    c, s = np.cos(ang), np.sin(ang)
    mu = np.zeros((3, 3))
    mu[0, 1], mu[0, 2] = x[8], -x[9]
    mu[1, 0], mu[1, 2] = -x[10], x[11]
    mu[2, 0], mu[2, 1] = x[12], -x[13]
    b = np.array([u[0], c * u[1] + s * u[2], -s * u[1] + c * u[2]])
    cols = np.empty((4, 3))
    for k in range(3):
        src = du_d if k == 0 else (2.0 * wxn if k == 1 else nv)
        cols[k, 0] = src[0]
        cols[k, 1] = c * src[1] + s * src[2]
        cols[k, 2] = -s * src[1] + c * src[2]
    cols[3, 0] = 0.0
    cols[3, 1] = -s * u[1] + c * u[2]
    cols[3, 2] = -c * u[1] - s * u[2]
    h[:, :] = 0.0
    for k in range(4):
        for i in range(3):
            acc = cols[k, i]
            for j in range(3):
                acc += mu[i, j] * cols[k, j]
            h[i, k] = acc
    a = x[5:8] + b + mu @ b
    for i in range(3):
        h[i, 5 + i] = 1.0
    h[0, 8], h[0, 9] = b[1], -b[2]
    h[1, 10], h[1, 11] = -b[0], b[2]
    h[2, 12], h[2, 13] = b[0], -b[1]
    return a


@njit(cache=True)
def run_filter(t, z, ok, f1, w, wd, dn, r, nv, v0, x0, p0, q_jerk, q_rw, r_acc, r_virt):
    """The forward EKF over all samples (the per-sample loop of section 5).

    ``dn`` is the load factor less one (g) of the virtual measurement ``d = K dn``.
    Returns (states (N, 15), state std (N, 15), innovations (N, 4) of the x, y, z probe
    accelerometers and the virtual measurement, their predicted std (N, 4), final P).
    The vector measurement is processed as sequential scalar updates linearised once at
    the predicted state, which is the batch EKF update; innovations and their std are
    the batch ones (before any of the step's updates).
    """
    n = t.size
    m = x0.size
    x = x0.copy()
    p = p0.copy()
    xs = np.empty((n, m))
    sd = np.empty((n, m))
    nu_out = np.full((n, 4), np.nan)
    std_out = np.full((n, 4), np.nan)
    h = np.zeros((3, m))
    hv = np.zeros(m)
    hv[0] = 1.0
    ph = np.empty(m)
    xp = np.empty(m)
    started = False
    for k in range(n):
        if started:
            predict(x, p, t[k] - t[k - 1], q_jerk, q_rw)
        elif ok[k]:
            # The filter starts at its first measured sample: coasting from an earlier one
            # (a runway) would start it with metres of uncertainty in d and d'.
            started = True
        if ok[k]:
            xp[:] = x
            a = measurement(x, f1[k], w[k], wd[k], r, nv, v0, h)
            for i in range(3):
                nu_out[k, i] = z[k, i] - a[i]
                std_out[k, i] = np.sqrt(quad(p, h[i], ph) + r_acc[i])
            hv[14] = -dn[k]
            nu_out[k, 3] = x[14] * dn[k] - x[0]
            std_out[k, 3] = np.sqrt(quad(p, hv, ph) + r_virt)
            for i in range(3):
                nu = nu_out[k, i]
                for j in range(m):
                    nu -= h[i, j] * (x[j] - xp[j])
                scalar_update(x, p, h[i], nu, r_acc[i], ph)
            scalar_update(x, p, hv, x[14] * dn[k] - x[0], r_virt, ph)
            for i in range(m):
                for j in range(i + 1, m):
                    v = 0.5 * (p[i, j] + p[j, i])
                    p[i, j] = v
                    p[j, i] = v
        xs[k] = x
        for i in range(m):
            sd[k, i] = np.sqrt(max(p[i, i], 0.0))
    return xs, sd, nu_out, std_out, p


# ------------------------------------------------------------------ inputs


@dataclass
class FlexInputs:
    """Per-accelerometer-sample inputs of the filter (SI, body axes unless stated)."""

    t: np.ndarray  # sample time: GPS time of the stamp less the known ADP offset (s)
    z: np.ndarray  # probe accelerometers, probe frame (m/s^2)
    ok: np.ndarray  # sample usable
    f1: np.ndarray  # IMU specific force at t (window mean, m/s^2)
    w: np.ndarray  # body rate over the window (rad/s)
    wd: np.ndarray  # window mean of the angular acceleration (rad/s^2)
    rate_source: str
    r: np.ndarray  # probe position, body axes (m)
    v0: float  # probe accelerometer roll at rest (rad, Eq. 47)
    nv: np.ndarray  # upward normal of the starboard wing plane, body axes (Eq. 44)
    gamma0_rad_m: float  # prior tip roll per metre of bending: -1.5 / semi-span (cantilever)
    dn: np.ndarray  # load factor less one, -f1_z / g0 - 1 (g); lift bends the wing
    airborne: np.ndarray  # impact pressure above the probe's minimum airspeed


def saturated(z: np.ndarray, full_scale_ms2: float = ACCEL_FULL_SCALE_MS2) -> np.ndarray:
    """Samples with any axis at the frame's full scale (int16 x 0.002 m/s^2): clipped."""
    return np.any(np.abs(z) >= full_scale_ms2 - 0.002, axis=1)


def _rate_at(ts: np.ndarray, ws: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, ts, ws[:, i]) for i in range(3)])


def window_rates(ts: np.ndarray, ws: np.ndarray, t: np.ndarray, period: float,
                 smoothing: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Mean rate and mean angular acceleration over each window (t - period, t], from
    instantaneous rates ``ws`` at ``ts`` (rad/s) joined by straight lines.

    The window mean of w' is exactly (w(t) - w(t - period)) / period, the smoothing
    differentiator of section 5; the straight lines and the mean of the two ends smooth
    the rate once more (``integral_window_rates`` does not).
    """
    w_end = _rate_at(ts, ws, t)
    w_start = _rate_at(ts, ws, t - period)
    wd = (w_end - w_start) / period
    if smoothing > 1 and t.size > smoothing:
        wd = signal.savgol_filter(wd, smoothing, 2, axis=0)
    return 0.5 * (w_end + w_start), wd


class WindowIntegral:
    """The running integral of a window-averaged signal, as a cubic spline in time.

    Sample k is the mean over (t_k-1, t_k] (an averaging sensor, or the navigation's
    interval means): the integral at t_k is the sum of the means times their windows,
    exact at every sample instant whatever the signal's frequency. A window mean at any
    other instant is then a difference of the spline, accurate to the fourth power of the
    sample interval, where interpolating the means themselves smooths the signal a second
    time: 0.6-1.2 % of the angular acceleration lost at 0.1-2 Hz, 10 % at 2-8 Hz.
    Times are taken from a whole second near the start, as GPS seconds near 1.3e9 carry
    only 0.24 us.
    """

    def __init__(self, t_end: np.ndarray, means: np.ndarray):
        t_end = np.asarray(t_end, float)
        self.t0 = float(np.floor(t_end[0]))
        tr = t_end - self.t0
        steps = np.diff(tr)[:, None] * np.asarray(means, float)[1:]
        cum = np.vstack([np.zeros((1, steps.shape[1])), np.cumsum(steps, axis=0)])
        self.spline = interpolate.CubicSpline(tr, cum, axis=0)
        self.rate = self.spline.derivative()

    @classmethod
    def of_samples(cls, ts: np.ndarray, values: np.ndarray) -> WindowIntegral:
        """From instantaneous samples (a smooth signal through them, integrated)."""
        out = cls.__new__(cls)
        out.t0 = float(np.floor(ts[0]))
        out.rate = interpolate.CubicSpline(np.asarray(ts, float) - out.t0, values, axis=0)
        out.spline = out.rate.antiderivative()
        return out

    def mean(self, t: np.ndarray, period: float) -> np.ndarray:
        """Mean over (t - period, t]."""
        tr = np.asarray(t, float) - self.t0
        return (self.spline(tr) - self.spline(tr - period)) / period

    def mean_derivative(self, t: np.ndarray, period: float, smoothed: bool = False
                        ) -> np.ndarray:
        """Mean of the signal's derivative over (t - period, t]: the difference of the
        spline's slopes at the window's ends, exact, with the samples' noise at twice the
        power of interpolated means. ``smoothed``: over one more window, the difference of
        the means over the windows half a period after and before (a second difference of
        the integral): 0.4 % lost at 2 Hz, and about half the noise's excess."""
        if smoothed:
            t = np.asarray(t, float)
            return (self.mean(t + 0.5 * period, period) - self.mean(t - 0.5 * period, period)) \
                / period
        tr = np.asarray(t, float) - self.t0
        return (self.rate(tr) - self.rate(tr - period)) / period


def navigation_interval_means(nav: pd.DataFrame) -> np.ndarray:
    """The navigation's body-rate interval means (rad/s), recovered from its sample rates.

    ``filter1.sample_rates`` writes w(t_k) = (m_k + m_k+1) / 2 and w'(t_k) = (m_k+1 - m_k)
    / span_k, so m_k = w(t_k) - w'(t_k) span_k / 2, and the last sample is its own mean.
    """
    t = nav["gps_time_s"].to_numpy(float)
    w = nav[["p_rads", "q_rads", "r_rads"]].to_numpy(float)
    wd = nav[["wdot_x_rads2", "wdot_y_rads2", "wdot_z_rads2"]].to_numpy(float)
    span = np.empty(t.size)
    span[1:-1] = 0.5 * (t[2:] - t[:-2])
    span[0] = t[1] - t[0]
    m = w - 0.5 * span[:, None] * wd
    m[-1] = w[-1]
    return m


def integral_window_rates(rates: WindowIntegral, t: np.ndarray, period: float,
                          smoothing: int = 1, smoothed_derivative: bool = False
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Mean rate and mean angular acceleration over each window (t - period, t] from the
    rate's running integral (``WindowIntegral``): neither smoothed by interpolation
    (``smoothed_derivative``: w' over one more window, ``WindowIntegral.mean_derivative``)."""
    wd = rates.mean_derivative(t, period, smoothed_derivative)
    if smoothing > 1 and t.size > smoothing:
        wd = signal.savgol_filter(wd, smoothing, 2, axis=0)
    return rates.mean(t, period), wd


def _filled(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``x`` with its non-finite samples interpolated in time (a running integral would
    carry one NaN to the end of the flight)."""
    bad = ~np.isfinite(x)
    if not bad.any():
        return x
    x = np.array(x, float)
    for j in range(x.shape[1]):
        b = bad[:, j]
        x[b, j] = np.interp(t[b], t[~b], x[~b, j]) if (~b).any() else 0.0
    return x


def _sample_times(stream: pd.DataFrame) -> np.ndarray:
    """A stream's GPS times regularised to its sample count (``seq``), jitter removed (s)."""
    t = stream["gps_time_s"].to_numpy(float)
    seq = stream["seq"].to_numpy() if "seq" in stream else None
    if t.size < 3 or np.any(np.diff(t) <= 0.0):
        return t
    return regularise_imu_times(t, seq)[0]


def _known_ms(config, effect: str, key: str) -> float:
    k = config.known(effect)
    return float(k.get(key, 0.0)) if k else 0.0


def flex_inputs(state, opts: FlexOptions) -> FlexInputs:
    """Probe accelerometers, IMU specific force and body rates at the probe sample times."""
    convention = state.config.inertial_samples
    acc = inertial_stream(state.flight.streams, "adp_accel", convention)
    imu = inertial_stream(state.flight.streams, "imu", convention)
    # Both boards sample on steady oscillators; their frames' arrival stamps carry the bus's
    # jitter (a few ms at worst), which at the bending mode's tip acceleration (tens of
    # m/s^2 at 4 Hz) would be metres per second squared of error.
    t = _sample_times(acc) - _known_ms(state.config, "adp_time_offset", "ms") / 1000.0
    z = acc[["ax_ms2", "ay_ms2", "az_ms2"]].to_numpy(float)
    ok = np.all(np.isfinite(z), axis=1) & ~saturated(z)
    if "status" in acc:
        # The spec defines only bit 0 (valid) of ADP_ACCEL's status in common with its other
        # frames; bit 1 means "heater on" to some probes and "saturated" to others, so
        # saturation is read from the values themselves (see saturated()).
        ok &= (acc["status"].to_numpy().astype(np.int64) & 1) != 0
    ti = _sample_times(imu)
    fi = imu[["ax_ms2", "ay_ms2", "az_ms2"]].to_numpy(float)
    nav = state.products.get("navigation")
    if nav is not None and all(f"accel_bias_{a}_ms2" in nav for a in "xyz"):
        tn = nav["gps_time_s"].to_numpy(float)
        fi = fi - np.column_stack([np.interp(ti, tn, nav[f"accel_bias_{a}_ms2"]) for a in "xyz"])
    # Both triads' samples stand for means over the 25 ms before their stamps (as given, or
    # made so by processing.inertial_samples): the IMU's means over each probe window
    # compare like with like.
    has_nav_rates = nav is not None and all(c in nav for c in ("p_rads", "q_rads", "r_rads"))
    if has_nav_rates:
        ts = nav["gps_time_s"].to_numpy(float)
        ws = nav[["p_rads", "q_rads", "r_rads"]].to_numpy(float)
        source = "navigation w_nb"
    else:
        # Gyro window means belong to the middle of their window.
        ts = ti - 0.5 * ACCEL_PERIOD_S
        ws = np.radians(imu[["p_dps", "q_dps", "r_dps"]].to_numpy(float))
        source = "imu gyros"
    if opts.integral_means:
        f1 = WindowIntegral(ti, _filled(ti, fi)).mean(t, ACCEL_PERIOD_S)
        if not has_nav_rates:
            rates = WindowIntegral(ti, _filled(ti, ws))
        elif all(f"wdot_{a}_rads2" in nav for a in "xyz"):
            rates = WindowIntegral(ts, _filled(ts, navigation_interval_means(nav)))
        else:  # instantaneous rates (a navigation made elsewhere)
            rates = WindowIntegral.of_samples(ts, _filled(ts, ws))
        w, wd = integral_window_rates(rates, t, ACCEL_PERIOD_S, opts.wdot_smoothing,
                                      opts.integral_wdot_smoothed)
        source += ", window integrals"
    else:
        f1 = _rate_at(ti, fi, t)
        w, wd = window_rates(ts, ws, t, ACCEL_PERIOD_S, opts.wdot_smoothing)
    ok &= (t >= ti[0]) & (t <= ti[-1]) & (t - ACCEL_PERIOD_S >= ts[0]) & (t <= ts[-1])
    airborne = _airborne(state, t)
    # On the ground the wheels, not the lift, carry the weight: the wing's load is not the
    # specific force there, so the filter runs on the airborne samples only.
    ok &= airborne
    return FlexInputs(t, z, ok, f1, w, wd, source, probe_position_m(state.config),
                      float(np.radians(state.config.probe.accel_roll_deg)),
                      wing_normal_body(state.config.wing.dihedral_deg),
                      -1.5 / state.config.wing.semi_span_m, -f1[:, 2] / G0_MS2 - 1.0,
                      airborne)


def _airborne(state, t: np.ndarray) -> np.ndarray:
    """Samples where the impact pressure says the aircraft flies (above ``tas_min_ms``) and
    the wheels are off the runway (:func:`_off_runway`).

    Sea-level density makes the threshold conservative: at altitude the same impact
    pressure means a higher airspeed.
    """
    adp = state.flight.streams.get("adp")
    if adp is None or "q_pa" not in adp or len(adp) < 2:
        return np.ones(t.size, bool)
    q_min = 0.5 * 1.225 * state.config.tas_min_ms**2
    q = np.interp(t, adp["gps_time_s"].to_numpy(float), adp["q_pa"].to_numpy(float))
    return (np.nan_to_num(q) >= q_min) & _off_runway(state, t, q_min)


#: the wheels are taken to be on the runway until the height has left it by this much (m)
RUNWAY_MARGIN_M = 3.0
#: a record that starts (or ends) below this impact pressure x the flying one is on a runway
RUNWAY_Q_FACTOR = 2.0


def _off_runway(state, t: np.ndarray, q_min: float) -> np.ndarray:
    """False on the take-off roll and the landing roll above flying speed.

    Fast on the runway the impact pressure is a flying one while the wheels still carry
    part of the weight (and pass on the runway's bumps): the wing's load is not the
    specific force, and the bending filter, told so, drifts by metres. A record that starts
    slow (the DIO logs from taxi speed) is on the runway until the navigation's height has
    risen ``RUNWAY_MARGIN_M`` above its first value; one that ends slow, from the last time
    the height was that far above its last value.
    """
    out = np.ones(t.size, bool)
    nav = state.products.get("navigation")
    adp = state.flight.streams.get("adp")
    if nav is None or "alt_m" not in nav or len(nav) < 2:
        return out
    tn, h = nav["gps_time_s"].to_numpy(float), nav["alt_m"].to_numpy(float)
    q = np.interp(tn[[0, -1]], adp["gps_time_s"].to_numpy(float), adp["q_pa"].to_numpy(float))
    away = np.abs(h - h[0]) > RUNWAY_MARGIN_M
    if q[0] < RUNWAY_Q_FACTOR * q_min and away.any():
        out &= t >= tn[np.argmax(away)]
    away = np.abs(h - h[-1]) > RUNWAY_MARGIN_M
    if q[1] < RUNWAY_Q_FACTOR * q_min and away.any():
        out &= t <= tn[len(away) - 1 - np.argmax(away[::-1])]
    return out


# ------------------------------------------------------------------ running it


def matched_noise(nu: np.ndarray, nu_std: np.ndarray, r_acc: np.ndarray,
                  floor_ms2: float) -> np.ndarray:
    """Accelerometer noise variances from the innovations of a first pass (m^2/s^4).

    Covariance matching: the innovation variance is H P H^T + R, so R = var(nu) - H P H^T.
    Noisy body rates (filter-1 or raw gyros) put their w' noise times the 8.9 m lever arm
    into these channels, which a fixed R cannot know; the first 10 s are left out while
    the biases settle.
    """
    skip = min(400, nu.shape[0] // 4)
    v = nu[skip:]
    hph = nu_std[skip:] ** 2 - r_acc[None, :]
    est = np.nanmean(v**2, axis=0) - np.nanmean(hph, axis=0)
    # Only ever raised: where the bending mode dominates an axis, H P H^T is mostly the d''
    # process noise, and lowering R below the sensor's own noise there makes the filter
    # over-trust that axis (NIS of 6 on a real wing).
    return np.maximum(est, np.maximum(r_acc, floor_ms2**2))


def initial_state(inp: FlexInputs, r: np.ndarray, nv: np.ndarray, v0: float,
                  opts: FlexOptions) -> tuple[np.ndarray, np.ndarray]:
    """x0 (eta from the first second, so the start does not ring) and diagonal P0."""
    x0 = np.zeros(N_STATES)
    x0[4] = inp.gamma0_rad_m if opts.gamma0_rad_m is None else opts.gamma0_rad_m
    good = np.flatnonzero(inp.ok)[:40]  # the first second in the air
    if good.size:
        h = np.zeros((3, N_STATES))
        resid = [inp.z[k] - measurement(x0, inp.f1[k], inp.w[k], inp.wd[k], r, nv, v0, h)
                 for k in good]
        x0[5:8] = np.mean(resid, axis=0)
    sig = np.zeros(N_STATES)
    sig[0], sig[1], sig[2] = 0.2, 0.5, 10.0
    sig[3] = opts.dv_sigma0_rad
    sig[4] = opts.gamma_sigma0_rad_m
    sig[5:8] = opts.bias_sigma0_ms2
    sig[8:14] = opts.cross_sigma0_rad
    sig[14] = opts.k_load_sigma0_m_per_g if opts.load_factor_model else 0.0
    return x0, np.diag(sig**2)


def random_walk_densities(opts: FlexOptions) -> np.ndarray:
    """Per-second variance growth of the slowly varying states (Eq. 58 with noise)."""
    q = np.zeros(N_STATES)
    q[3] = opts.dv_rw_rad_sqrt_s**2
    q[4] = opts.gamma_rw_rad_m_sqrt_s**2
    q[5:8] = opts.bias_rw_ms2_sqrt_s**2
    q[8:14] = opts.cross_rw_rad_sqrt_s**2
    q[14] = opts.k_load_rw_m_per_g_sqrt_s**2 if opts.load_factor_model else 0.0
    return q


@dataclass
class FlexResult:
    table: pd.DataFrame
    innovations: pd.DataFrame
    report: dict


def stuck_windows(z: np.ndarray, window: int = 400, floor_ms2: float = 0.0098) -> dict:
    """Per axis, the fraction of 10 s windows whose samples vary by less than 1 mg (std):
    an airborne accelerometer always sees the airframe's vibration and the gusts."""
    n = z.shape[0] // window
    if n == 0:
        return {ax: 0.0 for ax in "xyz"}
    sd = z[: n * window].reshape(n, window, 3).std(axis=1)
    return {ax: float(np.mean(sd[:, i] < floor_ms2)) for i, ax in enumerate("xyz")}


def process_noise(inp: FlexInputs, opts: FlexOptions) -> tuple[float, float, str]:
    """(mode_hz, sigma_a_ms2, source) of the d'' noise: configured, or sized from the data.

    The tip acceleration is what the probe senses beyond a rigid wing along the wing
    normal; its RMS in 1-15 Hz (times ``sigma_a_margin``, for the peaks of a narrow-band
    mode) and its spectral peak there set how fast d'' may change between samples. A stiff
    wing gets a small noise, a soft one a large noise, with no value tied to one airframe.
    """
    if opts.mode_hz is not None and opts.sigma_a_ms2 is not None:
        return float(opts.mode_hz), float(opts.sigma_a_ms2), "configured"
    ok = inp.ok
    if ok.sum() < 1024:
        return opts.mode_hz or 4.0, opts.sigma_a_ms2 or 6.0, "default (too few samples)"
    n2 = frames.roll_matrix(inp.v0) @ inp.nv
    resid = (inp.z - rigid_probe_accel(inp, inp.r, inp.v0))[ok] @ n2
    fs = 1.0 / ACCEL_PERIOD_S
    b, a = signal.butter(2, [1.0, 15.0], btype="band", fs=fs)
    tip = signal.filtfilt(b, a, resid - resid.mean())
    sigma = max(opts.sigma_a_margin * float(np.std(tip)), 1.0)
    f, pxx = signal.welch(tip, fs=fs, nperseg=1024)
    sel = (f >= 1.5) & (f <= 15.0)
    mode = float(f[sel][np.argmax(pxx[sel])])
    return (float(opts.mode_hz or mode), float(opts.sigma_a_ms2 or sigma), "data")


def estimate_flex(state, opts: FlexOptions | None = None) -> FlexResult:
    """Run the flexure filter on a flight (see the module docstring)."""
    opts = opts or FlexOptions()
    inp = flex_inputs(state, opts)
    r, v0 = inp.r, inp.v0
    nv = inp.nv
    x0, p0 = initial_state(inp, r, nv, v0, opts)
    noise = process_noise(inp, opts)
    r_acc = np.asarray(opts.accel_sigma_ms2, float) ** 2
    dn = inp.dn if opts.load_factor_model else np.zeros_like(inp.dn)
    args = (inp.t, inp.z, inp.ok, inp.f1, inp.w, inp.wd, dn, r, nv, v0, x0, p0,
            opts.q_jerk(noise[0], noise[1]), random_walk_densities(opts))
    xs, sd, nu, nu_std, _ = run_filter(*args, r_acc, opts.virtual_sigma_m**2)
    if opts.match_noise and inp.ok.sum() > 400:
        r_acc = matched_noise(nu[inp.ok, :3], nu_std[inp.ok, :3], r_acc,
                              opts.accel_sigma_floor_ms2)
        xs, sd, nu, nu_std, _ = run_filter(*args, r_acc, opts.virtual_sigma_m**2)
    # No estimate where the filter does not measure the wing: on the ground (before the
    # first sample, on a runway, after the last), where it would only coast.
    run = (np.cumsum(inp.ok) > 0) & (np.cumsum(inp.ok[::-1])[::-1] > 0) & inp.airborne
    table = pd.DataFrame({"gps_time_s": inp.t})
    for i, name in enumerate(STATE_NAMES[:8]):
        table[name] = np.where(run, xs[:, i], np.nan)
    table["d_std_m"] = sd[:, 0]
    table["ddot_std_ms"] = sd[:, 1]
    table["airborne"] = inp.airborne
    innov = pd.DataFrame({"gps_time_s": inp.t})
    for i, ax in enumerate(("x", "y", "z", "d")):
        innov[f"innovation_{ax}"] = nu[:, i]
        innov[f"innovation_std_{ax}"] = nu_std[:, i]
    innov = innov[inp.ok].reset_index(drop=True)
    return FlexResult(table, innov, flex_report(table, innov, xs, sd, inp, opts, r_acc, noise))


def mode_frequency_hz(t: np.ndarray, d: np.ndarray, band=(1.0, 15.0)) -> float | None:
    """Frequency of the largest peak of the d spectrum inside ``band`` (Welch, Hz)."""
    if d.size < 512:
        return None
    fs = 1.0 / np.median(np.diff(t))
    f, p = signal.welch(d - np.mean(d), fs=fs, nperseg=min(1024, d.size))
    sel = (f >= band[0]) & (f <= band[1])
    return float(f[sel][np.argmax(p[sel])]) if sel.any() else None


def rigid_probe_accel(inp: FlexInputs, r: np.ndarray, v0: float) -> np.ndarray:
    """Eq. 50 with d = 0 and no sensor errors: what a rigid wing's probe would sense."""
    wx = frames.skew(inp.w)
    u = inp.f1 + frames.mat_vec(frames.skew(inp.wd), np.broadcast_to(r, inp.w.shape)) + \
        frames.mat_vec(wx, frames.mat_vec(wx, np.broadcast_to(r, inp.w.shape)))
    return frames.mat_vec(frames.roll_matrix(np.full(inp.t.size, v0)), u)


def bent_probe_accel(inp: FlexInputs, flex: pd.DataFrame) -> np.ndarray:
    """Eq. 50 with the flexure product's bending and no sensor errors: what the probe senses
    on the wing as it bends (``d``, ``d'``, ``d''`` and the tip roll ``delta_v``), so that
    what is left of the probe's own triad is its timing and position, not the wing."""
    tf = flex["gps_time_s"].to_numpy()

    def at(col: str) -> np.ndarray:
        if col not in flex:
            return np.zeros(inp.t.size)
        return np.nan_to_num(np.interp(inp.t, tf, flex[col].to_numpy(), left=0.0, right=0.0))

    d, d1, d2, dv = at("d_m"), at("ddot_ms"), at("d2dot_ms2"), at("delta_v_rad")
    rr = inp.r[None, :] + d[:, None] * inp.nv[None, :]
    w = inp.w
    u = (inp.f1 + d2[:, None] * inp.nv[None, :]
         + 2.0 * d1[:, None] * np.cross(w, np.broadcast_to(inp.nv, w.shape))
         + np.cross(inp.wd, rr) + np.cross(w, np.cross(w, rr)))
    return frames.mat_vec(frames.roll_matrix(inp.v0 + dv), u)


def apparent_bias_1g(xs: np.ndarray, inp: FlexInputs) -> np.ndarray:
    """What the filter attributes to the probe triad at the mean specific force (m/s^2).

    In level flight eta, the cross-axis angles times f and a roll offset dv times g are
    one offset per channel; their sum eta + mu C21 f + dv dC21/dv f is what the data fix.
    """
    f = np.mean(inp.f1[inp.ok], axis=0)
    dv = float(np.mean(xs[inp.ok, 3]))
    c = frames.roll_matrix(inp.v0)
    s_, c_ = np.sin(inp.v0), np.cos(inp.v0)
    dc = np.array([[0.0, 0.0, 0.0], [0.0, -s_, c_], [0.0, -c_, -s_]])
    return xs[-1, 5:8] + frames.cross_axis_matrix(xs[-1, 8:14]) @ c @ f + dv * (dc @ f)


def flex_report(table, innov, xs, sd, inp: FlexInputs, opts: FlexOptions,
                r_acc: np.ndarray, noise: tuple) -> dict:
    """Summary for the flight report: displacement and velocity RMS, mode, biases."""
    d = table["d_m"].to_numpy()[inp.ok]
    dd = table["ddot_ms"].to_numpy()[inp.ok]
    last = xs[-1]
    rigid = inp.z - rigid_probe_accel(inp, inp.r, inp.v0) - last[5:8]
    nis = {}
    for ax in ("x", "y", "z", "d"):
        v = (innov[f"innovation_{ax}"] / innov[f"innovation_std_{ax}"]).to_numpy()
        nis[ax] = float(np.nanmean(v**2)) if v.size else None
    return {
        "modelled": True,
        "samples": int(table.shape[0]),
        "rate_source": inp.rate_source,
        "tip_displacement_rms_m": float(np.sqrt(np.mean(d**2))),
        "tip_displacement_mean_m": float(np.mean(d)),
        "tip_velocity_rms_ms": float(np.sqrt(np.mean(dd**2))),
        "probe_minus_rigid_rms_ms2": [float(v) for v in np.sqrt(np.mean(rigid[inp.ok]**2,
                                                                          axis=0))],
        "mode_frequency_hz": mode_frequency_hz(inp.t[inp.ok], d),
        "gamma_rad_per_m": float(last[4]),
        "gamma_std_rad_per_m": float(sd[-1, 4]),
        "accel_bias_ms2": [float(v) for v in last[5:8]],
        "accel_bias_std_ms2": [float(v) for v in sd[-1, 5:8]],
        "apparent_bias_1g_ms2": [float(v) for v in apparent_bias_1g(xs, inp)],
        "cross_axis_rad": {n: float(v) for n, v in zip(CROSS_AXIS_NAMES, last[8:14],
                                                       strict=True)},
        "stuck_window_fraction": stuck_windows(inp.z[inp.ok]),
        "k_load_m_per_g": float(last[14]),
        "k_load_std_m_per_g": float(sd[-1, 14]),
        "airborne_samples": int(inp.ok.sum()),
        "process_noise": {"mode_hz": noise[0], "sigma_a_ms2": noise[1],
                          "source": noise[2]},
        "normalised_innovation_squared": nis,
        "accel_sigma_used_ms2": [float(v) for v in np.sqrt(r_acc)],
        "options": {"virtual_sigma_m": opts.virtual_sigma_m,
                    "load_factor_model": opts.load_factor_model,
                    "accel_sigma_ms2": list(opts.accel_sigma_ms2),
                    "wdot_smoothing": opts.wdot_smoothing,
                    "integral_means": opts.integral_means, "rate_source": inp.rate_source},
    }


def flex_health(res: FlexResult, inp_semi_span_m: float) -> StageHealth:
    """The flexure filter's verdict on itself: consistency, physical ranges, covariance.

    Windowed NIS (10 s windows) of each accelerometer axis and of the virtual measurement
    against the chi-square band; the states inside what a wing can do (|d| and |K| under
    15 % of the semi-span, |d'| under 5 m/s, probe-triad biases under 1 m/s^2, |gamma|
    under 1 rad/m); the displacement's std in the air under half a metre.
    """
    h = StageHealth()
    innov, table, rep = res.innovations, res.table, res.report
    for ax in ("x", "y", "z", "d"):
        nis = (innov[f"innovation_{ax}"] / innov[f"innovation_std_{ax}"]).to_numpy() ** 2
        chk = stage_health.windowed_nis(nis, 1, 400)
        h.checks[f"nis_{ax}"] = chk
        if chk["windows"] and (chk["fraction_over"] > 0.25 or chk["median_mean"] > 3.0):
            h.degrade(f"probe accelerometer {ax} innovations inconsistent "
                      f"(median windowed NIS {chk['median_mean']:.1f}, "
                      f"{100 * chk['fraction_over']:.0f} % of 10 s windows over 5)"
                      if ax != "d" else
                      f"tip displacement pulled away from the load-factor model "
                      f"(median windowed NIS {chk['median_mean']:.1f})")
    for ax, frac in res.report["stuck_window_fraction"].items():
        h.checks[f"stuck_{ax}"] = {"fraction_of_windows": frac, "limit": 0.5}
        if frac > 0.5:
            h.degrade(f"probe accelerometer {ax} does not vary (under 1 mg in {100 * frac:.0f} "
                      "% of 10 s windows in the air): stuck")
    air = table["airborne"].to_numpy()
    d = np.abs(table["d_m"].to_numpy()[air])
    dd = np.abs(table["ddot_ms"].to_numpy()[air])
    limits = {"max_abs_d_m": (np.nanmax(d) if d.size else 0.0, 0.15 * inp_semi_span_m),
              "max_abs_ddot_ms": (np.nanmax(dd) if dd.size else 0.0, 5.0),
              "max_abs_bias_ms2": (float(np.max(np.abs(rep["accel_bias_ms2"]))), 1.0),
              "abs_gamma_rad_per_m": (abs(rep["gamma_rad_per_m"]), 1.0),
              "abs_k_load_m_per_g": (abs(rep["k_load_m_per_g"]), 0.15 * inp_semi_span_m),
              # In the air only: after landing the filter has no updates and its
              # covariance grows without meaning anything.
              "max_airborne_d_std_m": (float(np.nanmax(table["d_std_m"].to_numpy()[air]))
                                       if air.any() else 0.0, 0.5)}
    for name, (value, limit) in limits.items():
        h.checks[name] = {"value": float(value), "limit": float(limit)}
        if not np.isfinite(value) or value > limit:
            h.degrade(f"{name} = {value:.3g} beyond {limit:.3g}")
    return h


def flex_stage(state, opts: FlexOptions | None = None) -> None:
    """Chain stage: ``state.products['flex']``, ``residuals['flex_innovations']``, report.

    Switched by ``[model] wing_flex``: when the configuration does not model it, no product
    is made (the wind stage then flags ``no_flex_correction``). A filter that fails its
    own checks (:func:`flex_health`) makes no product either: the wind falls back to the
    rigid wing, and the stage is ``degraded`` with the reasons.
    """
    streams = state.flight.streams
    if not state.config.models("wing_flex"):
        state.report["flex"] = {"modelled": False}
        stage_health.skipped(state.report, "flexure", "wing_flex not modelled in [model]")
        return
    if streams.get("adp_accel") is None or streams.get("imu") is None or \
            len(streams["adp_accel"]) < 2:
        state.report["flex"] = {"modelled": True, "skipped": "no probe accelerometer or IMU"}
        stage_health.skipped(state.report, "flexure", "no probe accelerometer or IMU")
        return
    res = estimate_flex(state, opts)
    health = flex_health(res, state.config.wing.semi_span_m)
    state.residuals["flex_innovations"] = res.innovations
    state.report["flex"] = res.report
    if health.status == "ok":
        state.products["flex"] = res.table
    else:
        health.reasons.append("flex product withheld: the wind uses the rigid wing")
        state.report["flex"]["fallback"] = "rigid wing"
    stage_health.record(state.report, "flexure", health)
