"""Kalman filter 2: attitude from double-differenced L1 carrier phase (Foster & Chan 2012).

State (section 2.2, Eqs. 19-24): ``[phi, theta, psi, phi', theta', psi']`` (Euler 3-2-1,
rad, rad/s), propagated at the 5 Hz GPS epochs with constant rates; with
``second_order_attitude`` modelled, the angular accelerations join the state and the
propagation is Eqs. 34-42.  Optionally a baseline scale ``eps`` (random walk) absorbs the
symmetric wing flexure, which changes the antenna separation but not its direction.

Measurements at each epoch (the paper: "attitude angles and attitude rates and the set of
the latest GPS carrier-phase differences"), stacked in one update:

* the prior's (filter 1's) Euler angles, with its standard deviations;
* the Euler rates from filter 1's body rates w_nb (by default their mean over the coming
  interval, integrated from its 40 Hz gyro rates; never its attitude change, which carries
  its own corrections);
* the double differences against a reference satellite k (Eqs. 15-18)::

      DD_jk = (1 + eps) (s_j - s_k)^T C_nb(phi, theta, psi) r_b / lambda + (b_j - b_k)

  with ``r_b = r_gps2 - r_gps1`` and SD noise common to the reference (full DD covariance).

Phase sign: the receivers' (``[gps] phase_sign``, found from the data by
:func:`carrier_phase.phase_sign_evidence`); single differences of the RINEX sign are negated
into the model's.  The run's verdict (:func:`assess_health`) goes with its report.

Ambiguities: one integer ``b_j`` per satellite and SD arc, defined up to one common datum,
so a change of reference satellite needs no transformation.  At (re)initialisation they are
found by a search over roll and heading inside the prior's uncertainty box (each grid point
rounds the DDs to a candidate integer vector; each distinct candidate gets a Gauss-Newton
attitude and baseline-scale fit with their priors as pseudo-measurements; the best is
accepted on a ratio test and a chi-square check) and then verified over several epochs.
A satellite joining later, or one whose arc broke (lock counter, or an unflagged slip found by
:func:`carrier_phase.detect_unflagged_slips`), is re-resolved by rounding once its predicted
DD is certain to a small fraction of a cycle.  Innovation outliers on a minority of DDs drop
those ambiguities; on a majority, or with too few satellites for too long, the filter is
shut down and re-initialised from filter 1's attitude (section 2), which filter 1 never sees.

A single baseline fixes two degrees of freedom: the direction of the baseline.  In banked
flight the pitch and heading move that direction alike (d psi = d theta tan phi), so the
heading of a fix in a turn is only as good as the prior's pitch; the reported heading
standard deviation includes that term.

The epoch loop is compiled by numba; with ``NUMBA_DISABLE_JIT=1`` it runs as Python.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from numba import njit
from scipy import integrate, stats

from processing import frames
from processing.kalman import kf_predict, kf_update  # noqa: F401 (also the module API)
from processing.navigation import carrier_phase as cp
from processing.stage_health import StageHealth

log = logging.getLogger(__name__)

RATE_SOURCES = ("gyro", "interval", "epoch")
STATE_NAMES = {0: "unresolved", 1: "float", 2: "fixed", 3: "coast", 4: "reinit"}
_COUNTERS = ("reinitialisations", "searches", "searches_accepted", "fixes_verified",
             "verification_failures", "ambiguities_rounded", "innovation_slips",
             "arc_breaks", "reinit_majority_outliers", "reinit_too_few_satellites")
_DEG = np.pi / 180.0


@dataclass
class Filter2Options:
    """Tuning of filter 2 (SI units unless named); defaults for a 3 mm phase, 18 m baseline."""

    phase_sigma_m: float = 0.0035  # per board and satellite; LOS quantisation and flex ride on
    second_order: bool | None = None  # None: config.models("second_order_attitude")
    detect_unflagged: bool | None = None  # None: config.models("cycle_slips")
    estimate_baseline_scale: bool = True
    #: The rate measurement at epoch n.  "gyro": the mean Euler rate over (t_n, t_n+1] from
    #: the body rates of ``run_filter2``'s ``rates`` table (filter 1's 40 Hz gyro rates,
    #: integrated; a post-processor may look ahead);
    #: "interval": the same mean from the prior's attitude change, which also carries
    #: filter 1's own corrections at its updates (tenths of a degree while it converges),
    #: so it suits only a prior without them; "epoch": the IMU rate at t_n, as in the paper.
    rate_source: str = "gyro"
    accel_psd: float = (2.0 * _DEG) ** 2  # rad^2/s^3, white angular acceleration (Eqs. 19-24)
    jerk_psd: float = (30.0 * _DEG) ** 2  # rad^2/s^5, white angular jerk (Eqs. 34-42)
    #: error of one 200 ms increment (mean-rate modes); None: 0.01 deg (gyro: its noise and
    #: bias-correction error over 200 ms), 0.003 deg (interval)
    increment_sigma_rad: float | None = None
    rate_walk_psd: float = (10.0 * _DEG) ** 2  # interval mode: rad^2/s^3, mean-rate changes
    accel_walk_psd: float = (50.0 * _DEG) ** 2  # interval mode, second order: rad^2/s^5
    scale_psd: float = (2e-4) ** 2  # 1/s, baseline scale random walk
    rate_sigma_rads: float | None = None  # None: 0.02 deg/s (gyro, interval), 0.05 (epoch)
    #: The prior's roll and heading errors are correlated over minutes, not white at 5 Hz:
    #: as a measurement their standard deviation is multiplied by this, so the DDs decide
    #: roll and heading and filter 1's errors do not leak back into its own measurement.
    #: Pitch, which the DDs cannot see, keeps the prior's standard deviation.
    prior_inflation: float = 10.0
    accel_sigma0: float = 5.0 * _DEG  # rad/s^2, initial angular acceleration
    scale_sigma0: float = 2e-3
    ratio_min: float = 3.0
    search_sigmas: float = 4.0
    search_max_rad: float = 3.0 * _DEG
    round_max_std_cycles: float = 0.12
    round_max_frac_cycles: float = 0.25
    outlier_sigmas: float = 5.0
    outlier_min_cycles: float = 0.25
    min_sats: int = 4
    min_sats_search: int = 5
    verify_epochs: int = 5
    verify_nis_max: float = 4.0  # mean NIS per DD while verifying
    coast_max_epochs: int = 5
    max_gap_s: float = 1.0
    slip_threshold_cycles: float = 0.4
    #: Find the receivers' phase sign from the data (False: the declared sign, or the
    #: model's, -1, when "auto"); a declared sign the data contradict is overruled.
    detect_phase_sign: bool = True
    phase_sign_test: cp.PhaseSignOptions = field(default_factory=cp.PhaseSignOptions)
    #: Health: the fewest valid fixes per epoch, and the windowed DD NIS (epochs per
    #: window, chi-square tail probability of the band, most windows allowed above it).
    min_fix_fraction: float = 0.5
    nis_window_epochs: int = 150
    nis_band_p: float = 1e-3
    nis_max_fraction_above: float = 0.1
    #: The band's upper edge is multiplied by this before a window counts as inconsistent:
    #: unmodelled wing motion in turbulence raises the mean NIS per DD to 2-3 with sound
    #: fixes, while one wrong integer among ~9 DDs of 0.05 cycle raises it to ~40.
    nis_tolerance: float = 3.0

    @property
    def interval(self) -> bool:
        """Whether the rate measurement is a mean over the coming interval."""
        if self.rate_source not in RATE_SOURCES:
            raise ValueError(f"rate_source must be one of {', '.join(RATE_SOURCES)}, not "
                             f"{self.rate_source!r}")
        return self.rate_source != "epoch"

    def increment_sigma(self) -> float:
        if self.increment_sigma_rad is not None:
            return self.increment_sigma_rad
        return (0.01 if self.rate_source == "gyro" else 0.003) * _DEG

    def rate_sigma(self) -> float:
        if self.rate_sigma_rads is not None:
            return self.rate_sigma_rads
        return (0.02 if self.interval else 0.05) * _DEG

    def noise_params(self, second_order: bool) -> np.ndarray:
        """(mode, q, angle variance per step, q_rate, q_scale) for :func:`_process_noise`."""
        if self.interval:
            q = self.accel_walk_psd
            return np.array([1.0, q, self.increment_sigma() ** 2, self.rate_walk_psd,
                             self.scale_psd])
        q = self.jerk_psd if second_order else self.accel_psd
        return np.array([0.0, q, 0.0, 0.0, self.scale_psd])

    def params(self) -> np.ndarray:
        """The float parameters in the order the compiled loop reads them."""
        return np.array([
            np.sqrt(2.0) * self.phase_sigma_m / frames.L1_WAVELENGTH_M, 0.0,
            0.0, 0.0, self.rate_sigma(), self.accel_sigma0,
            self.scale_sigma0, self.ratio_min, self.search_sigmas, self.search_max_rad,
            self.round_max_std_cycles, self.round_max_frac_cycles, self.outlier_sigmas,
            self.outlier_min_cycles, self.min_sats, self.min_sats_search, self.verify_epochs,
            self.coast_max_epochs, self.max_gap_s, self.verify_nis_max,
        ], dtype=float)


@dataclass
class Filter2Result:
    """``attitude_fix`` at the GPS epochs, ``innovations`` per epoch and DD, ``report``."""

    attitude_fix: pd.DataFrame
    innovations: pd.DataFrame
    report: dict = field(default_factory=dict)
    single_differences: pd.DataFrame | None = None
    health: StageHealth = field(default_factory=StageHealth)


# ------------------------------------------------------------------ model (compiled pieces)
@njit(cache=True)
def dcm_and_partials(roll, pitch, heading):
    """C_nb (as processing.frames.euler_to_dcm) and dC/d(roll, pitch, heading), (4, 3, 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cq, sq = np.cos(pitch), np.sin(pitch)
    ch, sh = np.cos(heading), np.sin(heading)
    out = np.zeros((4, 3, 3))
    c = out[0]
    c[0, 0] = cq * ch
    c[0, 1] = sr * sq * ch - cr * sh
    c[0, 2] = cr * sq * ch + sr * sh
    c[1, 0] = cq * sh
    c[1, 1] = sr * sq * sh + cr * ch
    c[1, 2] = cr * sq * sh - sr * ch
    c[2, 0] = -sq
    c[2, 1] = sr * cq
    c[2, 2] = cr * cq
    d = out[1]
    d[0, 1] = cr * sq * ch + sr * sh
    d[0, 2] = -sr * sq * ch + cr * sh
    d[1, 1] = cr * sq * sh - sr * ch
    d[1, 2] = -sr * sq * sh - cr * ch
    d[2, 1] = cr * cq
    d[2, 2] = -sr * cq
    d = out[2]
    d[0, 0] = -sq * ch
    d[0, 1] = sr * cq * ch
    d[0, 2] = cr * cq * ch
    d[1, 0] = -sq * sh
    d[1, 1] = sr * cq * sh
    d[1, 2] = cr * cq * sh
    d[2, 0] = -cq
    d[2, 1] = -sr * sq
    d[2, 2] = -cr * sq
    d = out[3]
    d[0, 0] = -cq * sh
    d[0, 1] = -sr * sq * sh - cr * ch
    d[0, 2] = -cr * sq * sh + sr * ch
    d[1, 0] = cq * ch
    d[1, 1] = sr * sq * ch - cr * sh
    d[1, 2] = cr * sq * ch + sr * sh
    return out


@njit(cache=True)
def _baseline_ned(ang, r_b):
    """(4, 3): C_nb r_b and its partials by roll, pitch, heading (m, m/rad)."""
    m = dcm_and_partials(ang[0], ang[1], ang[2])
    out = np.zeros((4, 3))
    for k in range(4):
        for i in range(3):
            out[k, i] = m[k, i, 0] * r_b[0] + m[k, i, 1] * r_b[1] + m[k, i, 2] * r_b[2]
    return out


@njit(cache=True)
def dd_geometry(ang, scale, dlos, r_b, lam):
    """Eqs. 15-18: predicted geometric DDs (cycles) and their Jacobian (m, 4) by
    (roll, pitch, heading, baseline scale)."""
    g = _baseline_ned(ang, r_b)
    m = dlos.shape[0]
    h = np.zeros(m)
    jac = np.zeros((m, 4))
    for j in range(m):
        base = 0.0
        for i in range(3):
            base += dlos[j, i] * g[0, i]
        h[j] = (1.0 + scale) * base / lam
        jac[j, 3] = base / lam
        for k in range(3):
            s = 0.0
            for i in range(3):
                s += dlos[j, i] * g[k + 1, i]
            jac[j, k] = (1.0 + scale) * s / lam
    return h, jac


@njit(cache=True)
def dd_covariance(m, sigma_sd):
    """Covariance of m DDs sharing one reference SD: sigma_sd^2 (I + 1 1^T), cycles^2."""
    r = np.full((m, m), sigma_sd * sigma_sd)
    for j in range(m):
        r[j, j] = 2.0 * sigma_sd * sigma_sd
    return r


def transition_matrix(dt: float, second_order: bool, scale_state: bool) -> np.ndarray:
    """F of Eqs. 19-24 (first order) or Eqs. 34-42 (second order), plus the scale."""
    return _transition(dt, second_order, scale_state)


def process_noise(dt: float, options: Filter2Options, second_order: bool,
                  scale_state: bool) -> np.ndarray:
    """Q of one step (see :func:`_process_noise`)."""
    return _process_noise(dt, options.noise_params(second_order), second_order, scale_state)


@njit(cache=True)
def _n_states(second_order, scale_state):
    return (9 if second_order else 6) + (1 if scale_state else 0)


@njit(cache=True)
def _transition(dt, second_order, scale_state):
    n = _n_states(second_order, scale_state)
    f = np.eye(n)
    for a in range(3):
        f[a, 3 + a] = dt
        if second_order:
            f[a, 6 + a] = 0.5 * dt * dt
            f[3 + a, 6 + a] = dt
    return f


@njit(cache=True)
def _process_noise(dt, qp, second_order, scale_state):
    """Q per axis.  Epoch rates (``qp[0] == 0``): the kinematic Q of white angular
    acceleration (first order) or jerk (second order), PSD ``qp[1]``.  Interval rates: the
    step is fixed by the measured mean rate, so the angle gets only the increment error
    ``qp[2]`` and the rate (and acceleration) random walks ``qp[3]`` (``qp[1]``)."""
    n = _n_states(second_order, scale_state)
    qm = np.zeros((n, n))
    q = qp[1]
    for a in range(3):
        i, j = a, 3 + a
        if qp[0] > 0.5:
            qm[i, i] = qp[2]
            qm[j, j] = qp[3] * dt
            if second_order:
                qm[6 + a, 6 + a] = q * dt
        elif second_order:
            k = 6 + a
            qm[i, i] = q * dt**5 / 20.0
            qm[i, j] = qm[j, i] = q * dt**4 / 8.0
            qm[i, k] = qm[k, i] = q * dt**3 / 6.0
            qm[j, j] = q * dt**3 / 3.0
            qm[j, k] = qm[k, j] = q * dt**2 / 2.0
            qm[k, k] = q * dt
        else:
            qm[i, i] = q * dt**3 / 3.0
            qm[i, j] = qm[j, i] = q * dt**2 / 2.0
            qm[j, j] = q * dt
    if scale_state:
        qm[n - 1, n - 1] = qp[4] * dt
    return qm


@njit(cache=True)
def measurement_model(x, prior_ang, prior_rate, prior_std, rate_sigma, rate_lead, y, dlos,
                      r_b, lam, sigma_sd, second_order, scale_state):
    """Stacked innovation, H and R of one epoch: prior angles, Euler rates, DDs.

    ``y`` are the DDs with their integers removed (cycles); the heading innovation of the
    prior is wrapped to [-pi, pi).  A mean rate over the coming interval of length dt
    measures ``rate + acc dt / 2`` (``rate_lead`` = dt / 2; 0 for the rate at the epoch).
    """
    n = x.size
    m = y.size
    nu = np.zeros(6 + m)
    h = np.zeros((6 + m, n))
    r = np.zeros((6 + m, 6 + m))
    for a in range(3):
        nu[a] = prior_ang[a] - x[a]
        h[a, a] = 1.0
        r[a, a] = prior_std[a] ** 2
        h[3 + a, 3 + a] = 1.0
        nu[3 + a] = prior_rate[a] - x[3 + a]
        if second_order:
            h[3 + a, 6 + a] = rate_lead
            nu[3 + a] -= rate_lead * x[6 + a]
        r[3 + a, 3 + a] = rate_sigma**2
    nu[2] = (nu[2] + np.pi) % (2.0 * np.pi) - np.pi
    if m > 0:
        scale = x[n - 1] if scale_state else 0.0
        pred, jac = dd_geometry(x[:3], scale, dlos, r_b, lam)
        for j in range(m):
            nu[6 + j] = y[j] - pred[j]
            for k in range(3):
                h[6 + j, k] = jac[j, k]
            if scale_state:
                h[6 + j, n - 1] = jac[j, 3]
        r[6:, 6:] = dd_covariance(m, sigma_sd)
    return nu, h, r


# ------------------------------------------------------------------ ambiguity search
@njit(cache=True)
def _fit_attitude(y, dlos, rinv, ang0, pinv, start, scale0, scale_w, r_b, lam):
    """Gauss-Newton attitude and baseline scale for fixed integers (y already integer-free),
    each with its prior as pseudo-measurement (``scale_w``: the scale prior's inverse
    variance; 0 holds the scale at ``scale0``); returns (angles, scale, DD chi-square,
    total cost)."""
    a = start.copy()
    s = scale0
    k = 4 if scale_w > 0.0 else 3
    for _ in range(4):
        pred, jac = dd_geometry(a, s, dlos, r_b, lam)
        res = y - pred
        jk = np.ascontiguousarray(jac[:, :k])
        nmat = jk.T @ rinv @ jk
        rhs = jk.T @ rinv @ res
        nmat[:3, :3] += pinv
        rhs[:3] -= pinv @ (a - ang0)
        if k == 4:
            nmat[3, 3] += scale_w
            rhs[3] -= scale_w * (s - scale0)
        step = np.linalg.solve(nmat, rhs)
        a = a + step[:3]
        if k == 4:
            s = s + step[3]
    pred, jac = dd_geometry(a, s, dlos, r_b, lam)
    res = y - pred
    chi = res @ rinv @ res
    da = a - ang0
    return a, s, chi, chi + da @ pinv @ da + scale_w * (s - scale0) ** 2


@njit(cache=True)
def search_ambiguities(y, dlos, ang0, sig, scale, r_b, lam, sigma_sd, k_box, max_box,
                       ratio_min, scale_sigma=0.0):
    """Integer DDs from a roll-heading grid inside the prior box (see module docstring).

    Each candidate's fit takes the baseline scale too, within its prior ``scale_sigma``
    (0: held at ``scale``): antennas surveyed to 1-2 cm per axis leave the declared 18 m
    baseline some centimetres long or short, 0.1-0.2 cycles on a DD, and with the scale held
    no candidate passes the chi-square check (seed 608 of the turbulence leg: 3.3 cm short,
    best chi-square 96-155 for 8 DDs with the scale held, 3-6 with it fitted).
    Returns (accepted, integers (m,), angles (3,), ratio second/best cost, best chi2,
    scale).
    """
    m = y.size
    rcov = dd_covariance(m, sigma_sd)
    rinv = np.linalg.inv(rcov)
    pinv = np.zeros((3, 3))
    for a in range(3):
        pinv[a, a] = 1.0 / sig[a] ** 2
    norm_r = np.sqrt(r_b[0] ** 2 + r_b[1] ** 2 + r_b[2] ** 2)
    # Adjacent grid points change no DD by more than a quarter cycle, so every integer
    # vector consistent with an attitude in the box is met at some grid point.
    step = 0.25 * lam / (2.0 * norm_r * (1.0 + abs(scale)))
    half_r = min(k_box * sig[0], max_box)
    half_h = min(k_box * sig[2], max_box)
    nr = int(np.ceil(half_r / step))
    nh = int(np.ceil(half_h / step))
    max_c = 512
    cand = np.zeros((max_c, m))
    cand_ang = np.zeros((max_c, 3))
    n_c = 0
    g = ang0.copy()
    for i in range(-nr, nr + 1):
        for k in range(-nh, nh + 1):
            g[0] = ang0[0] + i * step
            g[2] = ang0[2] + k * step
            pred, _ = dd_geometry(g, scale, dlos, r_b, lam)
            nvec = np.floor(y - pred + 0.5)
            seen = False
            for c in range(n_c):
                same = True
                for j in range(m):
                    if cand[c, j] != nvec[j]:
                        same = False
                        break
                if same:
                    seen = True
                    break
            if not seen and n_c < max_c:
                cand[n_c] = nvec
                cand_ang[n_c] = g
                n_c += 1
    best, second = np.inf, np.inf
    best_c = -1
    best_ang = ang0.copy()
    best_chi = np.inf
    best_scale = scale
    scale_w = 1.0 / scale_sigma**2 if scale_sigma > 0.0 else 0.0
    for c in range(n_c):
        a, sc, chi, cost = _fit_attitude(y - cand[c], dlos, rinv, ang0, pinv, cand_ang[c],
                                         scale, scale_w, r_b, lam)
        if cost < best:
            second = best
            best, best_c, best_ang, best_chi, best_scale = cost, c, a, chi, sc
        elif cost < second:
            second = cost
    if best_c < 0:
        return False, np.zeros(m), ang0.copy(), 0.0, np.inf, scale
    ratio = second / max(best, 1e-9)
    chi_max = m + 5.0 * np.sqrt(2.0 * m)
    ok = ratio >= ratio_min and best_chi <= chi_max
    return ok, cand[best_c].copy(), best_ang, ratio, best_chi, best_scale


# ------------------------------------------------------------------ the epoch loop
@njit(cache=True)
def _initial(prior_ang, prior_rate, prior_std, n, second_order, scale_state, scale,
             rate_sigma, acc_sigma0, scale_sigma0):
    x = np.zeros(n)
    p = np.zeros((n, n))
    for a in range(3):
        x[a] = prior_ang[a]
        x[3 + a] = prior_rate[a]
        p[a, a] = prior_std[a] ** 2
        p[3 + a, 3 + a] = rate_sigma**2
        if second_order:
            p[6 + a, 6 + a] = acc_sigma0**2
    if scale_state:
        x[n - 1] = scale
        p[n - 1, n - 1] = scale_sigma0**2
    return x, p


@njit(cache=True)
def _run(t, sd, arc, los, el, prior_ang, prior_rate, rate_lead, prior_std, meas_std, r_b_ep, lam,
         par, qp, second_order, scale_state):
    t_n, s_n = sd.shape
    n = _n_states(second_order, scale_state)
    sigma_sd, rate_sigma = par[0], par[4]
    acc_sigma0, scale_sigma0, ratio_min, k_box, max_box = par[5], par[6], par[7], par[8], par[9]
    round_std, round_frac, out_k, out_min = par[10], par[11], par[12], par[13]
    min_sats, min_sats_search, n_verify = int(par[14]), int(par[15]), int(par[16])
    coast_max, max_gap, verify_nis = int(par[17]), par[18], par[19]

    x_out = np.full((t_n, n), np.nan)
    p_out = np.full((t_n, 3, 3), np.nan)
    xpred_out = np.full((t_n, 3), np.nan)
    state_out = np.zeros(t_n, dtype=np.int64)
    valid_out = np.zeros(t_n, dtype=np.bool_)
    nsat_out = np.zeros(t_n, dtype=np.int64)
    ref_out = np.full(t_n, -1, dtype=np.int64)
    nu_out = np.full((t_n, s_n), np.nan)
    std_out = np.full((t_n, s_n), np.nan)
    used_out = np.zeros((t_n, s_n), dtype=np.bool_)
    nis_out = np.full(t_n, np.nan)
    counters = np.zeros(10, dtype=np.int64)

    known = np.zeros(s_n, dtype=np.bool_)
    amb = np.zeros(s_n)
    amb_arc = np.full(s_n, -1, dtype=np.int64)
    fresh = np.zeros(s_n, dtype=np.bool_)
    ref = -1
    mode = 0
    verify_count = 0
    coast = 0
    x = np.zeros(n)
    p = np.eye(n)
    scale = 0.0
    for e in range(t_n):
        reinit = e == 0 or t[e] - t[e - 1] > max_gap or mode == -1
        if reinit:
            if scale_state and e > 0:
                scale = x[n - 1]
            x, p = _initial(prior_ang[e], prior_rate[e], prior_std[e], n, second_order,
                            scale_state, scale, rate_sigma, acc_sigma0, scale_sigma0)
            known[:] = False
            ref = -1
            mode = 0
            verify_count = 0
            coast = 0
            if e > 0:
                counters[0] += 1
            state_out[e] = 4
        else:
            dt = t[e] - t[e - 1]
            x, p = kf_predict(x, p, _transition(dt, second_order, scale_state),
                              _process_noise(dt, qp, second_order, scale_state))
        xpred_out[e] = x[:3]
        avail = np.isfinite(sd[e])
        for s in range(s_n):
            fresh[s] = False
            if known[s] and (not avail[s] or arc[e, s] != amb_arc[s]):
                if avail[s]:
                    counters[7] += 1
                known[s] = False
        n_avail = int(avail.sum())
        scale_now = x[n - 1] if scale_state else 0.0
        # Reference: keep it while its ambiguity holds, else the highest known satellite.
        if ref >= 0 and not (avail[ref] and known[ref]):
            ref = -1
        if ref < 0:
            best_el = -10.0
            for s in range(s_n):
                if avail[s] and known[s] and el[e, s] > best_el:
                    best_el, ref = el[e, s], s
        if mode == 0 and n_avail >= min_sats_search:
            ref = -1
            best_el = -10.0
            for s in range(s_n):
                if avail[s] and el[e, s] > best_el:
                    best_el, ref = el[e, s], s
            idx = np.zeros(n_avail - 1, dtype=np.int64)
            c = 0
            for s in range(s_n):
                if avail[s] and s != ref:
                    idx[c] = s
                    c += 1
            y = sd[e, idx] - sd[e, ref]
            dlos = los[e, idx] - los[e, ref]
            sig = np.sqrt(np.array([p[0, 0], p[1, 1], p[2, 2]]))
            counters[1] += 1
            ok, nint, ang, _, _, fitted = search_ambiguities(
                y, dlos, x[:3].copy(), sig, scale_now, r_b_ep[e], lam, sigma_sd, k_box,
                max_box, ratio_min, np.sqrt(p[n - 1, n - 1]) if scale_state else 0.0)
            if ok:
                counters[2] += 1
                mode = 1
                verify_count = 0
                known[ref] = True
                amb[ref] = 0.0
                amb_arc[ref] = arc[e, ref]
                for c in range(idx.size):
                    s = idx[c]
                    known[s] = True
                    amb[s] = nint[c]
                    amb_arc[s] = arc[e, s]
                x[:3] = ang
                if scale_state:
                    x[n - 1] = fitted
            else:
                ref = -1
        elif mode > 0 and ref < 0 and n_avail > 0:
            # Every known satellite is gone: a new datum on the highest one, the others
            # re-resolved by rounding below while the predicted DDs are still certain.
            best_el = -10.0
            for s in range(s_n):
                if avail[s] and el[e, s] > best_el:
                    best_el, ref = el[e, s], s
            known[ref] = True
            amb[ref] = 0.0
            amb_arc[ref] = arc[e, ref]
            fresh[ref] = True
        # Round new or broken ambiguities against the reference when the prediction is sure.
        if mode > 0 and ref >= 0:
            for s in range(s_n):
                if avail[s] and not known[s]:
                    dl = np.zeros((1, 3))
                    dl[0] = los[e, s] - los[e, ref]
                    pred, jac = dd_geometry(x[:3], scale_now, dl, r_b_ep[e], lam)
                    hrow = np.zeros(n)
                    hrow[:3] = jac[0, :3]
                    if scale_state:
                        hrow[n - 1] = jac[0, 3]
                    var = hrow @ p @ hrow + 2.0 * sigma_sd**2
                    f = sd[e, s] - sd[e, ref] - pred[0]
                    ni = np.floor(f + 0.5)
                    if np.sqrt(var) < round_std and abs(f - ni) < round_frac:
                        known[s] = True
                        fresh[s] = True
                        amb[s] = amb[ref] + ni
                        amb_arc[s] = arc[e, s]
                        counters[5] += 1
        # Double differences of the known satellites (a just-rounded one waits an epoch).
        use = np.zeros(s_n, dtype=np.bool_)
        if mode > 0 and ref >= 0 and not fresh[ref]:
            for s in range(s_n):
                use[s] = avail[s] and known[s] and not fresh[s] and s != ref
        m = int(use.sum())
        for _attempt in range(2):
            idx = np.flatnonzero(use)
            m = idx.size
            y = np.zeros(m)
            dlos = np.zeros((m, 3))
            for c in range(m):
                s = idx[c]
                y[c] = sd[e, s] - sd[e, ref] - (amb[s] - amb[ref])
                dlos[c] = los[e, s] - los[e, ref]
            nu, h, r = measurement_model(x, prior_ang[e], prior_rate[e], meas_std[e],
                                         rate_sigma, rate_lead[e], y, dlos, r_b_ep[e], lam,
                                         sigma_sd, second_order, scale_state)
            s_mat = h @ p @ h.T + r
            n_out = 0
            for c in range(m):
                sd_c = np.sqrt(s_mat[6 + c, 6 + c])
                nu_out[e, idx[c]] = nu[6 + c]
                std_out[e, idx[c]] = sd_c
                if abs(nu[6 + c]) > max(out_k * sd_c, out_min):
                    n_out += 1
            if n_out == 0:
                break
            if mode == 1 or 2 * n_out > m:
                # A wrong fix, a slipped reference or a broken prediction: start again.
                if mode == 1:
                    counters[4] += 1
                else:
                    counters[8] += 1
                mode = -1
                m = 0
                use[:] = False
                break
            for c in range(m):
                if abs(nu[6 + c]) > max(out_k * np.sqrt(s_mat[6 + c, 6 + c]), out_min):
                    known[idx[c]] = False
                    use[idx[c]] = False
                    counters[6] += 1
        if mode == -1:
            nu, h, r = measurement_model(x, prior_ang[e], prior_rate[e], meas_std[e],
                                         rate_sigma, rate_lead[e], np.zeros(0),
                                         np.zeros((0, 3)), r_b_ep[e], lam, sigma_sd, second_order,
                                         scale_state)
            idx = np.zeros(0, dtype=np.int64)
            m = 0
        if m > 0:
            s_dd = (h @ p @ h.T + r)[6:, 6:]
            nis_out[e] = nu[6:] @ np.linalg.solve(s_dd, nu[6:])
        x, p = kf_update(x, p, nu, h, r)
        for c in range(m):
            used_out[e, idx[c]] = True
        n_used = m + 1 if m > 0 else 0
        nsat_out[e] = n_used
        ref_out[e] = ref if m > 0 else -1
        if mode == 1:
            if m + 1 >= min_sats and nis_out[e] <= verify_nis * m:
                verify_count += 1
                if verify_count >= n_verify:
                    mode = 2
                    counters[3] += 1
            elif m + 1 >= min_sats:
                counters[4] += 1
                mode = -1
        if mode > 0:
            if n_used < min_sats:
                coast += 1
                if coast > coast_max:
                    counters[9] += 1
                    mode = -1
            else:
                coast = 0
        valid_out[e] = mode == 2 and n_used >= min_sats
        if state_out[e] != 4:
            if mode == 2:
                state_out[e] = 2 if n_used >= min_sats else 3
            elif mode == 1:
                state_out[e] = 1
            else:
                state_out[e] = 0
        x_out[e] = x
        p_out[e] = p[:3, :3]
    return (x_out, p_out, xpred_out, state_out, valid_out, nsat_out, ref_out, nu_out,
            std_out, used_out, nis_out, counters)


# ------------------------------------------------------------------ public entry point
def _options_for(config, options: Filter2Options | None) -> Filter2Options:
    opt = options or Filter2Options()
    models = getattr(config, "models", None)
    if opt.second_order is None or opt.detect_unflagged is None:
        so = opt.second_order
        du = opt.detect_unflagged
        if so is None:
            so = bool(models("second_order_attitude")) if models else True
        if du is None:
            du = bool(models("cycle_slips")) if models else True
        opt = Filter2Options(**{**opt.__dict__, "second_order": so, "detect_unflagged": du})
    return opt


def _epoch_grid(phase1: pd.DataFrame, phase2: pd.DataFrame) -> np.ndarray:
    return np.union1d(phase1["epoch_gps_time_s"].to_numpy(float),
                      phase2["epoch_gps_time_s"].to_numpy(float))


def run_filter2(phase1: pd.DataFrame, phase2: pd.DataFrame, prior: pd.DataFrame,
                baseline_body_m: np.ndarray, config=None,
                options: Filter2Options | None = None,
                rates: pd.DataFrame | None = None, baseline_body_at=None) -> Filter2Result:
    """Filter 2 over a flight (module docstring).

    ``phase1``/``phase2``: ingested ``gps1_phase``/``gps2_phase`` tables; ``prior``: filter
    1's attitude (``gps_time_s roll_rad pitch_rad heading_rad p_rads q_rads r_rads`` with
    optional ``*_std_rad``; 0.2 deg where absent) at any rate; ``baseline_body_m``: gps2 minus
    gps1 antenna position, body axes (m); ``config``: an AircraftConfig (its ``[model]``
    switches ``second_order_attitude`` and ``cycle_slips``, and ``phase_sign``) or None;
    ``rates``: body rates ``gps_time_s roll_rad pitch_rad p_rads q_rads r_rads`` at any rate
    (filter 1's 40 Hz table) for the "gyro" rate measurements; None: the prior's;
    ``baseline_body_at``: the baseline as the wing bends, a function of the epochs' GPS times
    giving (n, 3) body vectors (m); None: ``baseline_body_m`` throughout.
    """
    opt = _options_for(config, options)
    r_b = np.asarray(baseline_body_m, dtype=float).reshape(3)
    epochs = _epoch_grid(phase1, phase2)
    pri = cp.prior_at_epochs(prior, epochs)
    keep = pri.covered
    epochs = epochs[keep]
    pri = cp.PriorAtEpochs(t=epochs, angles=pri.angles[keep], body_rates=pri.body_rates[keep],
                           angle_std=pri.angle_std[keep], covered=pri.covered[keep])
    sd = cp.single_differences(phase1, phase2)
    sd = sd[np.isin(sd["epoch_gps_time_s"].to_numpy(float), epochs)].reset_index(drop=True)
    sign = resolve_phase_sign(sd, pri, r_b, getattr(config, "phase_sign", "auto"), opt)
    sd = cp.to_model_sign(sd, sign["used"])
    if opt.detect_unflagged:
        sd = cp.detect_unflagged_slips(sd, pri, r_b, opt.slip_threshold_cycles)
    arrays = cp.epoch_arrays(sd, epochs)
    rates, lead = rate_measurements(pri, opt.rate_source if opt.interval else "epoch",
                                    opt.max_gap_s, prior if rates is None else rates)
    r_b_ep = np.ascontiguousarray(np.broadcast_to(r_b, (epochs.size, 3)) if
                                  baseline_body_at is None else baseline_body_at(epochs),
                                  dtype=float)
    out = _run(epochs, arrays.sd, arrays.arc, arrays.los, arrays.elevation,
               np.ascontiguousarray(pri.angles), np.ascontiguousarray(rates), lead,
               np.ascontiguousarray(pri.angle_std), _measurement_std(pri.angle_std, opt), r_b_ep,
               frames.L1_WAVELENGTH_M, opt.params(),
               opt.noise_params(bool(opt.second_order)), bool(opt.second_order),
               bool(opt.estimate_baseline_scale))
    fix = _attitude_table(epochs, pri, out)
    innov = _innovation_table(epochs, arrays.prn, out)
    report = _report(sd, fix, out[-1], opt)
    report["phase_sign"] = sign
    health = assess_health(report, arrays, out, opt)
    report["why_few_fixes"] = health.checks["fix_fraction"]["why_few"]
    return Filter2Result(attitude_fix=fix, innovations=innov, report=report,
                         single_differences=sd, health=health)


def _sign_text(ev: dict) -> str:
    frac = ev["fraction_rinex"]
    if frac is None:
        return f"{ev['pairs']} changes of at least {ev['min_change_cycles']} cycle"
    agree = max(frac, 1.0 - frac)
    return (f"{agree:.1%} of {ev['pairs']} {ev['lag_s']:g}-s phase changes agree with "
            f"{'+1' if frac > 0.5 else '-1'}, slope {ev['slope']:+.3f}")


def resolve_phase_sign(sd: pd.DataFrame, pri: cp.PriorAtEpochs, r_b: np.ndarray, declared,
                       opt: Filter2Options) -> dict:
    """The phase sign filter 2 uses, with its evidence (``report["phase_sign"]``).

    The data's sign (:func:`carrier_phase.phase_sign_evidence`) when they decide; else the
    declared ``[gps] phase_sign``; else (``"auto"``) the model's, -1.  A declared sign the
    data contradict gives a ``warning`` and the data's sign is used.
    """
    if declared not in ("auto", cp.PHASE_SIGN_RINEX, cp.PHASE_SIGN_DOPPLER):
        raise ValueError(f"phase_sign must be 'auto', 1 or -1, not {declared!r}")
    ev = cp.phase_sign_evidence(sd, pri, r_b, opt.phase_sign_test) \
        if opt.detect_phase_sign else None
    detected = ev["sign"] if ev else None
    out = {"declared": declared, "detected": detected, "used": None, "source": None,
           "warning": None, "evidence": ev}
    if detected is not None:
        out["used"], out["source"] = detected, "data"
        if declared != "auto" and declared != detected:
            out["warning"] = (f"declared [gps] phase_sign = {declared:+d} is contradicted by "
                              f"the data ({_sign_text(ev)}); {detected:+d} used")
            log.warning("phase sign contradicts the declaration",
                        extra={"declared": declared, "detected": detected,
                               "pairs": ev["pairs"], "fraction_rinex": ev["fraction_rinex"]})
    elif declared != "auto":
        out["used"], out["source"] = declared, "declared"
    else:
        out["used"], out["source"] = cp.MODEL_PHASE_SIGN, "assumed"
    log.info("phase sign", extra={k: out[k] for k in ("declared", "detected", "used",
                                                      "source")})
    return out


def windowed_dd_nis(nis: np.ndarray, n_dd: np.ndarray, window: int, p_band: float,
                    tolerance: float = 1.0) -> dict:
    """Windowed NIS of the DDs against its chi-square band (the DD count varies per epoch).

    ``nis``/``n_dd``: per epoch, NaN/0 where no DDs were used.  Each window of ``window``
    such epochs has sum(NIS) ~ chi2(sum(n_dd)) for a consistent filter; the band holds
    ``1 - p_band`` of it.  Returns the fraction of windows above/below it, above
    ``tolerance`` times its upper edge, and the mean NIS per DD (median and worst window).
    """
    sel = np.isfinite(nis) & (n_dd > 0)
    nis, dof = nis[sel], n_dd[sel].astype(float)
    n_win = nis.size // window
    out = {"windows": int(n_win), "window_epochs": window, "p_band": p_band}
    if n_win == 0:
        return out
    s = nis[: n_win * window].reshape(n_win, window).sum(axis=1)
    d = dof[: n_win * window].reshape(n_win, window).sum(axis=1)
    mean = s / d
    hi = stats.chi2.isf(p_band / 2, d)
    out.update({"fraction_above": float(np.mean(s > hi)),
                "tolerance": tolerance,
                "fraction_above_tolerated": float(np.mean(s > tolerance * hi)),
                "fraction_below": float(np.mean(s < stats.chi2.ppf(p_band / 2, d))),
                "median_mean_per_dd": float(np.median(mean)),
                "worst_mean_per_dd": float(mean.max())})
    return out


def assess_health(report: dict, arrays: cp.EpochArrays, out, opt: Filter2Options
                  ) -> StageHealth:
    """Filter 2's verdict: ``degraded`` when fixes are too few (with why) or the fixed DDs'
    NIS leaves its chi-square band; a declared phase sign the data contradict is a
    warning (the data's sign is used)."""
    health = StageHealth()
    n, frac = report["epochs"], report["valid_fraction"]
    common = np.isfinite(arrays.sd).sum(axis=1) if n else np.zeros(0, dtype=int)
    nis, used, valid = out[10], out[9], out[4]
    health.checks.update({
        "fix_fraction": {"value": frac, "min": opt.min_fix_fraction, "epochs": n,
                         "epochs_valid": report["epochs_valid"]},
        "common_satellites": {
            "median": float(np.median(common)) if n else 0.0,
            "fraction_below_min_sats": float(np.mean(common < opt.min_sats)) if n else 1.0,
            "fraction_below_search": float(np.mean(common < opt.min_sats_search))
            if n else 1.0,
            "min_sats": opt.min_sats, "min_sats_search": opt.min_sats_search},
        "phase_sign": {k: report["phase_sign"][k] for k in ("declared", "detected", "used",
                                                            "source")},
        "nis": windowed_dd_nis(np.where(valid, nis, np.nan), used.sum(axis=1),
                               opt.nis_window_epochs, opt.nis_band_p, opt.nis_tolerance),
    })
    if report["phase_sign"]["warning"]:
        # The data's sign is used, so the fixes are sound: a warning, not a degradation.
        health.warn(report["phase_sign"]["warning"])
    why = _why_few_fixes(report, health.checks, opt) if frac < opt.min_fix_fraction else []
    health.checks["fix_fraction"]["why_few"] = why
    if why:
        health.degrade(f"attitude fixes on {frac:.0%} of {n} epochs (fewer than "
                       f"{opt.min_fix_fraction:.0%}): {'; '.join(why)}")
    nis_check = health.checks["nis"]
    above = nis_check.get("fraction_above_tolerated", 0.0)
    if nis_check["windows"] and above > opt.nis_max_fraction_above:
        health.degrade(f"DD innovations more than {opt.nis_tolerance:g} times their chi-square "
                       f"band in {above:.0%} of {nis_check['windows']} windows of "
                       f"{opt.nis_window_epochs} epochs (mean NIS per DD "
                       f"{nis_check['median_mean_per_dd']:.2f}, median)")
    return health


def _why_few_fixes(report: dict, checks: dict, opt: Filter2Options) -> list[str]:
    """The causes of few fixes the run's counters and checks show, most basic first."""
    why = []
    sats = checks["common_satellites"]
    sign = report["phase_sign"]
    if report["epochs"] == 0 or sats["median"] == 0:
        why.append("no satellite tracked by both boards (no common lock)")
    if sign["source"] != "data":
        ev = sign["evidence"]
        detail = _sign_text(ev) if ev else "detection switched off"
        why.append(f"phase sign {sign['used']:+d} {sign['source']}, not confirmed by the data "
                   f"({detail})")
    if sats["fraction_below_search"] > 0.5:
        why.append(f"too few common satellites: fewer than {opt.min_sats_search} on "
                   f"{sats['fraction_below_search']:.0%} of epochs")
    if report["searches"] and not report["searches_accepted"]:
        why.append(f"ambiguities not resolved: none of {report['searches']} searches passed "
                   "the ratio and chi-square tests")
    if report["searches_accepted"] and not report["fixes_verified"]:
        why.append(f"ambiguities not verified: {report['verification_failures']} of "
                   f"{report['searches_accepted']} accepted searches failed verification")
    if report["reinit_too_few_satellites"]:
        why.append(f"fixes lost for too few satellites {report['reinit_too_few_satellites']} "
                   "times")
    if report["reinit_majority_outliers"]:
        why.append(f"fixes lost to outliers on most DDs {report['reinit_majority_outliers']} "
                   "times")
    return why or ["no single cause in the counters"]


def _measurement_std(angle_std: np.ndarray, opt: Filter2Options) -> np.ndarray:
    out = np.array(angle_std, dtype=float, copy=True)
    out[:, [0, 2]] *= opt.prior_inflation
    return out


def rate_measurements(pri: cp.PriorAtEpochs, source: str, max_gap_s: float,
                      rates_table: pd.DataFrame | None = None):
    """Euler-rate measurements (rad/s) and their lead (s) at the epochs.

    ``source`` (:attr:`Filter2Options.rate_source`): "gyro", the mean over the interval to
    the next epoch of the Euler rates from ``rates_table``'s body rates
    (:func:`gyro_interval_rates`); "interval", the prior's attitude change to the next
    epoch over the interval; for both, where the next epoch is missing or far, the rate at
    the epoch.  "epoch": the rate at the epoch.
    """
    rates = cp.euler_rates(pri.angles, pri.body_rates)
    lead = np.zeros(pri.t.size)
    if source == "epoch" or pri.t.size < 2:
        return rates, lead
    dt = np.diff(pri.t)
    ok = dt <= max_gap_s
    if source == "gyro":
        if rates_table is None:
            raise ValueError("gyro rate measurements need a table of body rates")
        mean, covered = gyro_interval_rates(rates_table, pri.t)
        ok &= covered
    else:
        d_ang = np.diff(pri.angles, axis=0)
        d_ang[:, 2] = frames.wrap_pi(d_ang[:, 2])
        mean = d_ang / dt[:, None]
    rates[:-1][ok] = mean[ok]
    lead[:-1][ok] = 0.5 * dt[ok]
    return rates, lead


_RATE_COLUMNS = ("gps_time_s", "roll_rad", "pitch_rad", "p_rads", "q_rads", "r_rads")


def gyro_interval_rates(table: pd.DataFrame, epochs: np.ndarray):
    """Mean Euler rates (rad/s) over each interval (t_n, t_n+1] of ``epochs``: the trapezoid
    integral of the Euler rates from the table's body rates (any rate; 40 Hz integrates the
    IMU), and whether the table spans the interval.  Returns ((T-1, 3), (T-1,))."""
    missing = [c for c in _RATE_COLUMNS if c not in table]
    if missing:
        raise ValueError(f"filter 2's rate table lacks column(s) {', '.join(missing)}")
    tab = table.sort_values("gps_time_s", kind="stable")
    t = tab["gps_time_s"].to_numpy(float)
    ang = np.column_stack([tab["roll_rad"].to_numpy(float), tab["pitch_rad"].to_numpy(float),
                           np.zeros(t.size)])
    w = tab[["p_rads", "q_rads", "r_rads"]].to_numpy(float)
    integral = integrate.cumulative_trapezoid(cp.euler_rates(ang, w), t, axis=0, initial=0)
    at = np.column_stack([np.interp(epochs, t, integral[:, a]) for a in range(3)])
    covered = (epochs[:-1] >= t[0]) & (epochs[1:] <= t[-1])
    return np.diff(at, axis=0) / np.diff(epochs)[:, None], covered


def _attitude_table(epochs, pri: cp.PriorAtEpochs, out) -> pd.DataFrame:
    """attitude_fix: NaN roll/heading where the fix is not valid (never a stale value)."""
    x, p, xpred, state, valid, nsat = out[:6]
    roll, pitch, heading = x[:, 0], x[:, 1], x[:, 2]
    # Pitch the DDs cannot see comes from the prior; its error turns into heading in a bank
    # (d psi = d theta tan phi), which the filter's white-prior covariance understates.
    pitch_gap = np.maximum(pri.angle_std[:, 1] ** 2 - p[:, 1, 1], 0.0)
    heading_var = p[:, 2, 2] + np.tan(roll) ** 2 * pitch_gap
    nan = np.where(valid, 1.0, np.nan)
    return pd.DataFrame({
        "gps_time_s": epochs,
        "roll_rad": roll * nan,
        "heading_rad": np.mod(heading, 2.0 * np.pi) * nan,
        "pitch_rad": pitch,
        "roll_std_rad": np.sqrt(p[:, 0, 0]) * nan,
        "heading_std_rad": np.sqrt(heading_var) * nan,
        "pitch_std_rad": np.sqrt(p[:, 1, 1]),
        "roll_heading_cov_rad2": p[:, 0, 2] * nan,
        # The fix's heading as a function of the true pitch: psi(theta) = heading_rad +
        # heading_pitch_slope (theta - pitch_rad), about tan(roll) in a bank; with it filter 1
        # can use the fix without trusting filter 2's (its own) pitch.
        "heading_pitch_slope": p[:, 2, 1] / p[:, 1, 1] * nan,
        "heading_std_given_pitch_rad": np.sqrt(np.maximum(
            p[:, 2, 2] - p[:, 2, 1] ** 2 / p[:, 1, 1], 0.0)) * nan,
        "valid": valid,
        "n_sats": nsat,
        "ambiguity_state": np.array([STATE_NAMES[int(s)] for s in range(5)])[state],
        "roll_pred_rad": xpred[:, 0],
        "heading_pred_rad": np.mod(xpred[:, 2], 2.0 * np.pi),
    })


def _innovation_table(epochs, prn, out) -> pd.DataFrame:
    ref, nu, std, used, nis = out[6], out[7], out[8], out[9], out[10]
    ei, si = np.nonzero(np.isfinite(nu))
    ref_prn = np.where(ref >= 0, prn[np.maximum(ref, 0)], -1)
    return pd.DataFrame({
        "gps_time_s": epochs[ei],
        "prn": prn[si],
        "reference_prn": ref_prn[ei],
        "innovation_cycles": nu[ei, si],
        "predicted_std_cycles": std[ei, si],
        "used": used[ei, si],
        "nis": nis[ei],
        "n_dd": used.sum(axis=1)[ei],
    })


def _report(sd: pd.DataFrame, fix: pd.DataFrame, counters: np.ndarray,
            opt: Filter2Options) -> dict:
    c = {name: int(v) for name, v in zip(_COUNTERS, counters, strict=True)}
    n = len(fix)
    searches = c["searches_accepted"]
    return {
        "epochs": n,
        "epochs_valid": int(fix["valid"].sum()),
        "valid_fraction": float(fix["valid"].mean()) if n else 0.0,
        "slips_flagged": int(sd["flagged_slip"].sum()),
        "slips_unflagged": int(sd["unflagged_slip"].sum()),
        "ambiguity_success": (c["fixes_verified"] / searches) if searches else 0.0,
        "second_order": bool(opt.second_order),
        "unflagged_detection": bool(opt.detect_unflagged),
        **c,
    }
