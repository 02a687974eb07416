"""Housing-lag parameters from a calibration flight (Foster & Chan 2012, sections 6.2 and 10).

A calibration segment is level flight (height within +-25 m) with large airspeed changes,
starting long enough after the last height change that earlier lag effects have died out.
There the air temperature is constant and the housing sees only the dynamic heating, so the
lag-free thermistor temperature must follow the ideal signal of Eq. 78,

    T_i = T_0 + eta V_i^2 / (2 c_p),

with T_0 per segment and the heating efficiency eta (0.70 from the wind tunnel) either
fixed or fitted, shared by all segments (the temperature stage holds it at a recovery
factor the configuration declares and fits it where none is modelled; on a leg with few
speed changes a free eta takes up part of the lag). lambda_e and alpha minimise
the cost of Eq. 70, ``S = sum (T'_i - T_i)^2`` with T' the deconvolved thermistor record
(lambda_s fixed). T_0 and eta enter linearly and are solved for exactly at every
(lambda_e, alpha) (variable projection), so the search is over the two lag parameters only.

Two solvers:

* ``method='newton'``: the paper's Newton iteration on the normal equations G(X) = 0
  (Eqs. 71-76), dT'/dX and dG/dX by central finite differences, with step halving when a
  step leaves the admissible region or raises S.
* ``method='robust'`` (default): ``scipy.optimize.least_squares`` (trust region reflective,
  bounds 1e-4 <= lambda_e <= 1 1/s, 0 <= alpha <= 0.95) with a soft-L1 loss, so residual
  outliers (turbulent temperature structure, a spike) weigh less.

Both start from the best point of a coarse grid of S. Uncertainties are ``s^2 (J^T J)^-1``
with the residual variance s^2 inflated by the residuals' integrated autocorrelation time
(the residuals are low-passed and atmospheric, far from independent).

The deconvolution runs over the whole record (every block from its start), and only the
segment samples enter S: the enclosure state at a segment's start is then the model's own,
not an assumption.

Climbs and descents through the same heights (``find_profile_segments``) join S when given:
their ideal signal is one temperature profile in height that they share (cubic B-spline,
knots every ``PROFILE_KNOT_M``) plus the heating, so the lag, which makes an ascent read warm
and a descent cold, cannot hide in it. A level leg fixes the lag from a few speed changes
against the air's own wander along it; the hysteresis fixes the effective delay from the
whole profile. On indep101 (one leg, air wandering by 0.16 degC along it): lambda_e 0.0207
+- 0.0088 1/s and alpha 0.29 from the leg alone, 0.0170 +- 0.0054 and 0.347 with its climb
and descent (true 0.0155, 0.369); static temperature error in the air 0.113 -> 0.057 degC
(0.046 with the true constants).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd
from scipy import fft
from scipy.ndimage import uniform_filter1d
from scipy.optimize import least_squares

from processing.temperature.lag import (
    DEFAULT_CUTOFF_HZ,
    DEFAULT_ORDER,
    PAPER_ALPHA,
    PAPER_LAMBDA_E,
    PAPER_LAMBDA_S,
    LagParameters,
    air_from_ventilation,
    split_blocks,
    ventilation_temperature,
)

NAMES = ("lambda_e", "alpha")
LOWER = np.array([1e-4, 0.0])
UPPER = np.array([1.0, 0.95])


# --------------------------------------------------------------------------- segments


@dataclass
class CalibrationSegment:
    """A level stretch with speed changes (times in s, heights in m, speeds in m/s)."""

    start_s: float
    end_s: float
    level_since_s: float
    alt_mean_m: float
    alt_min_m: float
    alt_max_m: float
    tas_min_ms: float
    tas_max_ms: float

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last + 1) index pairs of the True runs of a boolean array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _bridged(runs: list[tuple[int, int]], t: np.ndarray, h: np.ndarray, gap_s: float,
             tolerance_m: float) -> list[tuple[int, int]]:
    """Runs joined across gaps shorter than ``gap_s`` whose heights stay within
    ``tolerance_m`` of the joined run's median height."""
    out: list[tuple[int, int]] = []
    for i0, i1 in runs:
        if out:
            j0, j1 = out[-1]
            if t[i0] - t[j1 - 1] < gap_s and np.all(
                    np.abs(h[j1:i0] - np.median(h[j0:j1])) <= tolerance_m):
                out[-1] = (j0, i1)
                continue
        out.append((i0, i1))
    return out


def vertical_rate_ms(time_s, alt_m, window_s: float = 10.0) -> np.ndarray:
    """d(alt)/dt (m/s) of the height smoothed by a ``window_s`` running mean."""
    t = np.asarray(time_s, dtype=float)
    h = np.asarray(alt_m, dtype=float)
    dt = float(np.median(np.diff(t)))
    h_s = uniform_filter1d(h, max(1, int(round(window_s / dt))), mode="nearest")
    return np.gradient(h_s, t)


def find_calibration_segments(time_s, alt_m, tas_ms, alt_tolerance_m: float = 25.0,
                              min_speed_change_ms: float = 15.0, settle_s: float = 200.0,
                              min_duration_s: float = 120.0, max_rate_ms: float = 1.0,
                              rate_window_s: float = 10.0, bridge_s: float = 30.0
                              ) -> list[CalibrationSegment]:
    """Level stretches (height within +-``alt_tolerance_m``) with TAS ranges of at least
    ``min_speed_change_ms``, starting ``settle_s`` after the height last changed.

    The default settling of 200 s is about 3/lambda_e for the paper's 0.0155 1/s (the paper's
    first manoeuvre began "more than 3 min" after reaching the height). A stretch is level
    where the smoothed vertical rate stays below ``max_rate_ms``; within it the longest run
    of samples within the tolerance of the stretch's median height is kept. A rate excursion
    shorter than ``bridge_s`` that leaves the height within the tolerance (a gust, the
    height hold's wander in turbulence) does not end a stretch: the height did not change,
    so the housing has nothing to settle from.
    """
    t = np.asarray(time_s, dtype=float)
    h = np.asarray(alt_m, dtype=float)
    v = np.asarray(tas_ms, dtype=float)
    ok = np.isfinite(t) & np.isfinite(h) & np.isfinite(v)
    if ok.sum() < 3:
        return []
    t, h, v = t[ok], h[ok], v[ok]
    level = np.abs(vertical_rate_ms(t, h, rate_window_s)) < max_rate_ms
    out = []
    for i0, i1 in _bridged(_runs(level), t, h, bridge_s, alt_tolerance_m):
        within = np.abs(h[i0:i1] - np.median(h[i0:i1])) <= alt_tolerance_m
        runs = _runs(within)
        j0, j1 = max(runs, key=lambda r: r[1] - r[0])
        j0, j1 = i0 + j0, i0 + j1
        seg = (t >= t[j0] + settle_s) & (np.arange(t.size) < j1) & (np.arange(t.size) >= j0)
        if not seg.any():
            continue
        ts, hs, vs = t[seg], h[seg], v[seg]
        if ts[-1] - ts[0] < min_duration_s or np.ptp(vs) < min_speed_change_ms:
            continue
        out.append(CalibrationSegment(float(ts[0]), float(ts[-1]), float(t[j0]),
                                      float(hs.mean()), float(hs.min()), float(hs.max()),
                                      float(vs.min()), float(vs.max())))
    return out


@dataclass
class ProfileSegment:
    """A sustained climb (direction +1) or descent (-1) (times in s, heights in m)."""

    start_s: float
    end_s: float
    direction: int
    alt_min_m: float
    alt_max_m: float


def find_profile_segments(time_s, alt_m, min_rate_ms: float = 2.0,
                          min_height_change_m: float = 300.0, rate_window_s: float = 10.0
                          ) -> list[ProfileSegment]:
    """Climbs and descents at a vertical rate of at least ``min_rate_ms`` through at least
    ``min_height_change_m``, kept only where an ascent and a descent cover the same heights.

    Through the same air an ascent reads warm and a descent cold by the lag's delay times
    the rate of temperature change (about 24 s x 0.04 K/s = 1 K for the paper's constants at
    7 m/s): the hysteresis fixes the effective delay ``alpha / lambda_e`` without any
    reference temperature, where a level leg in wandering air fixes it poorly.
    """
    t = np.asarray(time_s, dtype=float)
    h = np.asarray(alt_m, dtype=float)
    ok = np.isfinite(t) & np.isfinite(h)
    if ok.sum() < 3:
        return []
    t, h = t[ok], h[ok]
    rate = vertical_rate_ms(t, h, rate_window_s)
    out = []
    for direction in (1, -1):
        for i0, i1 in _runs(direction * rate >= min_rate_ms):
            if i1 - i0 < 2 or np.ptp(h[i0:i1]) < min_height_change_m:
                continue
            out.append(ProfileSegment(float(t[i0]), float(t[i1 - 1]), direction,
                                      float(h[i0:i1].min()), float(h[i0:i1].max())))
    if {p.direction for p in out} != {1, -1}:
        return []
    return sorted(out, key=lambda p: p.start_s)


def profile_band(profiles: list[ProfileSegment]) -> tuple[float, float] | None:
    """The heights (m) that both an ascent and a descent of ``profiles`` cover."""
    up = [p for p in profiles if p.direction > 0]
    down = [p for p in profiles if p.direction < 0]
    if not up or not down:
        return None
    lo = max(min(p.alt_min_m for p in up), min(p.alt_min_m for p in down))
    hi = min(max(p.alt_max_m for p in up), max(p.alt_max_m for p in down))
    return (lo, hi) if hi - lo >= PROFILE_KNOT_M * 2 else None


#: knot spacing (m) of the air's shared temperature profile along the climbs and descents
PROFILE_KNOT_M = 100.0


def _profile_columns(alt_m: np.ndarray, on_profile: np.ndarray, band) -> list:
    """Cubic B-spline columns in height for the profile samples: one temperature profile
    that the ascents and descents share, so their lag cannot be taken up by it."""
    from scipy.interpolate import BSpline

    lo, hi = band
    inner = np.linspace(lo, hi, max(int(round((hi - lo) / PROFILE_KNOT_M)), 1) + 1)[1:-1]
    knots = np.concatenate([[lo] * 4, inner, [hi] * 4])
    x = np.clip(alt_m[on_profile], lo, hi)
    basis = BSpline.design_matrix(x, knots, 3).toarray()
    cols = np.zeros((alt_m.size, basis.shape[1]))
    cols[on_profile] = basis
    return list(cols.T)


def ideal_temperature(tas_ms, cp_j_kg_k, t0, eta: float) -> np.ndarray:
    """Eq. 78: T_0 + eta V^2 / (2 c_p) (T_0's unit; V in m/s, c_p in J/(kg K))."""
    return t0 + eta * np.asarray(tas_ms, dtype=float) ** 2 / (2.0 * np.asarray(cp_j_kg_k))


# --------------------------------------------------------------------------- the cost


def _segment_columns(seg_id: np.ndarray, n_seg: int, alt_m: np.ndarray | None,
                     time_s: np.ndarray | None = None) -> list:
    """Design columns: one T_0 per segment, with heights one lapse term per segment, and
    with times one drift term per segment.

    The lapse term ``(h - mean h)`` takes up the temperature change of the +-25 m height
    wander that Eq. 78 leaves as error (0.0065 K/m x 25 m = 0.16 K, as large as the lag
    transients of a 15 m/s speed change). The drift term ``(t - mean t)`` takes up the air's
    own change along a leg: a 20-minute leg crosses 90 km, where a horizontal gradient of
    0.5 K/100 km or a few cm/s of mesoscale ascent moves the static temperature by
    hundredths of a kelvin, which a speed schedule that is not symmetric in time turns into
    an error of the recovery factor (seed 110 of the mismatch calibration flight: +0.0056
    from the air alone).
    """
    cols = [(seg_id == k).astype(float) for k in range(n_seg)]
    if alt_m is not None:
        for k in range(n_seg):
            m = seg_id == k
            if m.any() and np.all(np.isfinite(alt_m[m])):
                cols.append(np.where(m, alt_m - alt_m[m].mean(), 0.0))
    if time_s is not None:
        for k in range(n_seg):
            m = seg_id == k
            if m.sum() > 1:
                span = max(float(np.ptp(time_s[m])), 1.0)
                cols.append(np.where(m, (time_s - time_s[m].mean()) / span, 0.0))
    return cols



class _Problem:
    """S(lambda_e, alpha) on a record: T_v once (it depends on lambda_s only), the rest per call."""

    def __init__(self, time_s, measured, tas_ms, cp, segments, lambda_s, fit_eta, eta,
                 cutoff_hz, order, max_gap_s, fixed, alt_m=None, profiles=None,
                 drift=False):
        t = np.asarray(time_s, dtype=float)
        self.blocks = split_blocks(t, measured, max_gap_s)
        self.t_v = [ventilation_temperature(x, self.blocks.dt_s, lambda_s, cutoff_hz, order)
                    for x in self.blocks.values]
        self.lambda_s = lambda_s
        heating = np.asarray(tas_ms, dtype=float) ** 2 / (2.0 * np.asarray(cp, dtype=float))
        seg_id = np.full(t.size, -1)
        for k, s in enumerate(segments):
            seg_id[(t >= s.start_s) & (t <= s.end_s)] = k
        band = profile_band(profiles or []) if alt_m is not None else None
        if band is not None:
            h_all = np.asarray(alt_m, dtype=float)
            for j, p in enumerate(profiles):
                inside = ((t >= p.start_s) & (t <= p.end_s) & (h_all >= band[0])
                          & (h_all <= band[1]) & (seg_id < 0))
                seg_id[inside] = len(segments) + j
        self.band = band
        use = (seg_id >= 0) & (self.blocks.block >= 0) & np.isfinite(heating)
        self.use = np.flatnonzero(use)
        self.seg_id = seg_id[self.use]
        self.heating = heating[self.use]
        self.time_s = t[self.use]
        self.measured = np.asarray(measured, dtype=float)[self.use]
        alt_used = None if alt_m is None else np.asarray(alt_m, float)[self.use]
        cols = _segment_columns(self.seg_id, len(segments), alt_used,
                                self.time_s if drift else None)
        self.on_profile = self.seg_id >= len(segments)
        if band is not None and self.on_profile.any():
            cols += _profile_columns(alt_used, self.on_profile, band)
        self.n_t0 = len(segments)
        self.fit_eta = fit_eta
        self.eta = eta
        if fit_eta:
            cols.append(self.heating)
        design = np.column_stack(cols)
        keep = design.any(axis=0)
        self.design = design[:, keep]
        self.q, _ = np.linalg.qr(self.design)
        self.fixed = dict(fixed or {})
        self.free = [k for k, n in enumerate(NAMES) if n not in self.fixed]

    def full(self, x_free) -> np.ndarray:
        """(lambda_e, alpha) from the free parameters and the fixed ones."""
        x = np.array([self.fixed.get(n, np.nan) for n in NAMES], dtype=float)
        x[self.free] = x_free
        return x

    def deconvolved(self, x) -> np.ndarray:
        """T' at the used samples for (lambda_e, alpha) = x."""
        p = LagParameters(self.lambda_s, float(x[0]), float(x[1]))
        dt = self.blocks.dt_s
        out = self.blocks.to_samples([air_from_ventilation(tv, dt, p) for tv in self.t_v])
        return out[self.use]

    def target(self, t_prime) -> np.ndarray:
        """y of the linear fit: T' (eta fitted) or T' - eta V^2/(2 cp) (eta fixed)."""
        return t_prime if self.fit_eta else t_prime - self.eta * self.heating

    def residual(self, x_free) -> np.ndarray:
        """T' - T_ideal with T_0 (and eta) at their least-squares values (Eq. 70 terms)."""
        y = self.target(self.deconvolved(self.full(x_free)))
        return y - self.q @ (self.q.T @ y)

    def linear(self, x_free) -> tuple[np.ndarray, float]:
        """(T_0 per segment, eta) at the given lag parameters."""
        y = self.target(self.deconvolved(self.full(x_free)))
        coef, *_ = np.linalg.lstsq(self.design, y, rcond=None)
        eta = float(coef[-1]) if self.fit_eta else float(self.eta)
        return coef[: self.n_t0], eta

    def cost(self, x_free) -> float:
        r = self.residual(x_free)
        return float(0.5 * r @ r)


# --------------------------------------------------------------------------- solvers


@dataclass
class CalibrationFit:
    """Result of :func:`fit_housing_lag` (1/s, -, degC); sigma_* are 1-sigma uncertainties."""

    lambda_e: float
    alpha: float
    sigma_lambda_e: float
    sigma_alpha: float
    eta: float
    t0: list[float]
    cost: float
    rms_residual: float
    n_samples: int
    n_effective: float
    method: str
    iterations: int
    converged: bool
    fixed: dict = field(default_factory=dict)
    segments: list[dict] = field(default_factory=list)
    #: the climbs and descents that entered the cost (empty: level segments only)
    profiles: list[dict] = field(default_factory=list)
    residuals: pd.DataFrame | None = None
    #: std of eta with lambda_e and alpha free beside it (None: eta held, or none free)
    sigma_eta: float | None = None

    def summary(self) -> dict:
        """JSON-ready parameters, uncertainties and cost (no residual table)."""
        d = asdict(self)
        d.pop("residuals")
        return d

    @property
    def parameters(self) -> LagParameters:
        return LagParameters(PAPER_LAMBDA_S, self.lambda_e, self.alpha)


def _grid_start(prob: _Problem) -> np.ndarray:
    """Best point of a coarse (log lambda_e) x alpha grid of S, as the solvers' start."""
    axes = [np.geomspace(0.003, 0.2, 13), np.linspace(0.05, 0.9, 12)]
    free_axes = [axes[k] for k in prob.free]
    mesh = np.stack(np.meshgrid(*free_axes, indexing="ij"), -1).reshape(-1, len(prob.free))
    costs = np.array([prob.cost(x) for x in mesh])
    return mesh[int(np.argmin(costs))]


def _newton(prob: _Problem, x0: np.ndarray, max_iter: int = 50, rel_tol: float = 1e-7):
    """Eqs. 73-76: Newton on G(X) = J^T r with finite-difference dT'/dX and dG/dX."""
    lo, hi = LOWER[prob.free], UPPER[prob.free]

    def gradient(x):
        h = 1e-4 * np.maximum(np.abs(x), 1e-3)
        jac = np.column_stack([(prob.residual(x + e) - prob.residual(x - e)) / (2.0 * e[k])
                               for k, e in enumerate(np.diag(h))])
        return jac.T @ prob.residual(x)

    x = np.array(x0, dtype=float)
    s = prob.cost(x)
    for it in range(1, max_iter + 1):
        g = gradient(x)
        h = 1e-3 * np.maximum(np.abs(x), 1e-3)
        dg = np.column_stack([(gradient(x + e) - gradient(x - e)) / (2.0 * e[k])
                              for k, e in enumerate(np.diag(h))])
        try:
            step = -np.linalg.solve(dg, g)
        except np.linalg.LinAlgError:
            return x, it, False
        # step halving keeps the iteration inside the admissible region and downhill
        for _ in range(30):
            trial = x + step
            if np.all(trial > lo) and np.all(trial < hi) and prob.cost(trial) <= s:
                break
            step = 0.5 * step
        else:
            return x, it, bool(np.all(np.abs(step) <= rel_tol * np.abs(x)))
        x, s = trial, prob.cost(trial)
        if np.all(np.abs(step) <= rel_tol * np.abs(x)):
            return x, it, True
    return x, max_iter, False


def _robust(prob: _Problem, x0: np.ndarray, f_scale_c: float):
    res = least_squares(prob.residual, x0, bounds=(LOWER[prob.free], UPPER[prob.free]),
                        loss="soft_l1", f_scale=f_scale_c, x_scale=np.abs(x0) + 1e-3,
                        diff_step=1e-4, xtol=1e-10, ftol=1e-12, gtol=1e-12)
    return res.x, int(res.nfev), bool(res.success)


def integrated_autocorrelation(r: np.ndarray) -> float:
    """1 + 2 sum of the autocorrelation up to its first negative value (>= 1)."""
    r = np.asarray(r, dtype=float) - np.mean(r)
    n = r.size
    m = fft.next_fast_len(2 * n - 1, real=True)  # 2n may hold a large prime: slow
    spec = fft.rfft(r, m)
    acf = fft.irfft(spec * np.conj(spec), m)[:n]
    if acf[0] <= 0:
        return 1.0
    acf = acf / acf[0]
    neg = np.flatnonzero(acf < 0)
    stop = neg[0] if neg.size else n
    return float(max(1.0, 1.0 + 2.0 * acf[1:stop].sum()))


#: batch length (s) of the batch-means check on the residuals' correlation time: the air's
#: wander along a leg and the enclosure's 40 s response make them red on this scale
BATCH_S = 60.0


def batch_means_factor(r: np.ndarray, batch: int) -> float:
    """Variance inflation of a mean from batch means: ``batch`` var(batch means) / var(r)
    (>= 1; 1 with fewer than 8 batches)."""
    r = np.asarray(r, dtype=float) - np.mean(r)
    n_b = r.size // max(int(batch), 1)
    if n_b < 8 or not np.any(r):
        return 1.0
    means = r[: n_b * batch].reshape(n_b, batch).mean(axis=1)
    return float(max(1.0, batch * np.var(means) / np.var(r)))


def _covariance(prob: _Problem, x: np.ndarray) -> tuple[np.ndarray, float, float, float | None]:
    """(covariance of the free lag parameters, residual RMS, effective sample count, std of
    the fitted eta with the lag parameters free beside it: None where eta is held)."""
    r = prob.residual(x)
    h = 1e-4 * np.maximum(np.abs(x), 1e-3)
    jac = np.column_stack([(prob.residual(x + e) - prob.residual(x - e)) / (2.0 * e[k])
                           for k, e in enumerate(np.diag(h))])
    # The acf summed to its first negative value stops at the deconvolved noise's negative
    # lobe (under a second) on some flights and misses the red part: seed 101 of the
    # calibration flight read 8250 effective samples of 28221, against 36 on seed 100.
    tau = max(integrated_autocorrelation(r),
              batch_means_factor(r, int(round(BATCH_S / prob.blocks.dt_s))))
    n_par = x.size + prob.design.shape[1]
    s2 = float(r @ r) / max(r.size - n_par, 1) * tau
    try:
        cov = s2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        cov = np.full((x.size, x.size), np.inf)
    return cov, float(np.sqrt(np.mean(r**2))), r.size / tau, _eta_sigma(prob, x, s2)


def _eta_sigma(prob: _Problem, x: np.ndarray, s2: float) -> float | None:
    """Std of eta in the joint linearised fit: the target's change with the lag parameters
    beside the design's columns (T_0 per segment, the profile, eta last)."""
    if not prob.fit_eta or not prob.design.shape[1] or not np.any(prob.design[:, -1]):
        return None
    h = 1e-4 * np.maximum(np.abs(x), 1e-3)
    dy = [(prob.target(prob.deconvolved(prob.full(x + e)))
           - prob.target(prob.deconvolved(prob.full(x - e)))) / (2.0 * e[k])
          for k, e in enumerate(np.diag(h))]
    jac = np.column_stack([*dy, prob.design])
    try:
        cov = s2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return None
    analytic = float(np.sqrt(max(cov[-1, -1], 0.0)))
    return max(analytic, _jackknife_last(jac, prob.residual(x)))


#: contiguous blocks of the delete-a-block jackknife of eta
JACKKNIFE_BLOCKS = 20


def _jackknife_last(jac: np.ndarray, r: np.ndarray, blocks: int = JACKKNIFE_BLOCKS) -> float:
    """Delete-a-block jackknife std of the last parameter of the linearised fit ``r ~ jac d``.

    Blocks are contiguous in time (the rows are in time order within each segment), each
    longer than the residuals' correlation: air that wanders along a leg in step with the
    speed schedule moves the estimate when the blocks that carry it are left out, where a
    std read from the residual alone cannot see it (it is orthogonal to the fit's columns).
    """
    n = r.size
    if n < 4 * blocks:
        return 0.0
    edges = np.linspace(0, n, blocks + 1).astype(int)
    est = np.empty(blocks)
    for g in range(blocks):
        keep = np.ones(n, dtype=bool)
        keep[edges[g]:edges[g + 1]] = False
        est[g] = np.linalg.lstsq(jac[keep], r[keep], rcond=None)[0][-1]
    return float(np.sqrt((blocks - 1) / blocks * np.sum((est - est.mean()) ** 2)))


def fit_housing_lag(time_s, measured, tas_ms, cp_j_kg_k, segments: list[CalibrationSegment],
                    lambda_s: float = PAPER_LAMBDA_S, method: str = "robust",
                    fit_eta: bool = True, eta: float = 0.70,
                    cutoff_hz: float | None = DEFAULT_CUTOFF_HZ, order: int = DEFAULT_ORDER,
                    max_gap_s: float = 1.0, fixed: dict | None = None,
                    f_scale_c: float = 0.05, alt_m=None,
                    profiles: list[ProfileSegment] | None = None,
                    drift: bool = False) -> CalibrationFit:
    """lambda_e and alpha (Eqs. 70-76) from a thermistor record and its calibration segments.

    ``measured``: thermistor temperature (degC or K; T_0 comes out in the same unit);
    ``tas_ms``, ``cp_j_kg_k``: airspeed and specific heat at the same samples. ``fixed``
    holds parameters not to fit (``{'lambda_e': 0.0155}``). ``f_scale_c`` is the residual
    size (degC) above which the robust loss turns linear. With ``alt_m`` (m) the ideal signal
    gets a lapse term per segment (see :func:`_segment_columns`); without it Eq. 78 as
    printed. ``profiles`` (:func:`find_profile_segments`, with ``alt_m``): the climbs and
    descents join the cost where both cover the heights, their ideal signal a temperature
    profile in height they share (B-spline, ``PROFILE_KNOT_M``) plus the heating. ``drift``:
    each level segment also gets a temperature drift in time (:func:`_segment_columns`).
    Raises ValueError without segments.
    """
    if not segments:
        raise ValueError("no calibration segment: need level flight with speed changes")
    if method not in ("robust", "newton"):
        raise ValueError(f"method must be 'robust' or 'newton', not {method!r}")
    prob = _Problem(time_s, measured, tas_ms, cp_j_kg_k, segments, lambda_s, fit_eta, eta,
                    cutoff_hz, order, max_gap_s, fixed, alt_m, profiles, drift)
    if prob.use.size < 10:
        raise ValueError("calibration segments hold too few valid samples")
    if not prob.free:
        x = np.array([], dtype=float)
        iterations, converged = 0, True
    else:
        x0 = _grid_start(prob)
        if method == "newton":
            x, iterations, converged = _newton(prob, x0)
        else:
            x, iterations, converged = _robust(prob, x0, f_scale_c)
    full = prob.full(x)
    sigma = np.zeros(2)
    rms = float(np.sqrt(np.mean(prob.residual(x) ** 2)))
    n_eff = float(prob.use.size)
    sigma_eta = None
    if prob.free:
        cov, rms, n_eff, sigma_eta = _covariance(prob, x)
        sigma[prob.free] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    t0, eta_fit = prob.linear(x)
    resid = prob.residual(x)
    t_prime = prob.deconvolved(full)
    table = pd.DataFrame({
        "gps_time_s": prob.time_s,
        "segment": prob.seg_id.astype(np.int32),
        "measured": prob.measured,
        "deconvolved": t_prime,
        "ideal": t_prime - resid,
        "residual": resid,
    })
    return CalibrationFit(
        lambda_e=float(full[0]), alpha=float(full[1]),
        sigma_lambda_e=float(sigma[0]), sigma_alpha=float(sigma[1]),
        eta=eta_fit, sigma_eta=sigma_eta, t0=[float(v) for v in t0], cost=prob.cost(x),
        rms_residual=rms,
        n_samples=int(prob.use.size), n_effective=n_eff, method=method,
        iterations=iterations, converged=converged, fixed=dict(fixed or {}),
        segments=[{**asdict(s), "duration_s": s.duration_s} for s in segments],
        profiles=[asdict(p) for p in (profiles or [])] if prob.on_profile.any() else [],
        residuals=table,
    )


def calibration_residuals(time_s, temperature, tas_ms, cp_j_kg_k,
                          segments: list[CalibrationSegment], fit_eta: bool = True,
                          eta: float = 0.70, alt_m=None) -> pd.DataFrame:
    """Per-sample ``temperature - (T_0 + eta V^2/(2 cp))`` on the segments (T_0, eta fitted).

    For a temperature that is already lag-corrected (or deliberately not): what a correct
    model leaves is noise; a housing lag not corrected shows as a residual that follows
    d(V^2)/dt.
    """
    t = np.asarray(time_s, dtype=float)
    y_all = np.asarray(temperature, dtype=float)
    heat_all = np.asarray(tas_ms, dtype=float) ** 2 / (2.0 * np.asarray(cp_j_kg_k, dtype=float))
    seg_id = np.full(t.size, -1)
    for k, s in enumerate(segments):
        seg_id[(t >= s.start_s) & (t <= s.end_s)] = k
    use = (seg_id >= 0) & np.isfinite(y_all) & np.isfinite(heat_all)
    y, heat, sid = y_all[use], heat_all[use], seg_id[use]
    cols = _segment_columns(sid, len(segments),
                            None if alt_m is None else np.asarray(alt_m, float)[use])
    target = y if fit_eta else y - eta * heat
    if fit_eta:
        cols.append(heat)
    design = np.column_stack(cols) if cols else np.zeros((y.size, 0))
    design = design[:, design.any(axis=0)] if design.size else design
    fitted = design @ np.linalg.lstsq(design, target, rcond=None)[0] if y.size else target
    ideal = fitted if fit_eta else fitted + eta * heat
    return pd.DataFrame({"gps_time_s": t[use], "segment": sid.astype(np.int32),
                         "temperature": y, "ideal": ideal, "residual": y - ideal})


__all__ = [
    "PAPER_ALPHA",
    "PAPER_LAMBDA_E",
    "CalibrationFit",
    "CalibrationSegment",
    "calibration_residuals",
    "ProfileSegment",
    "find_calibration_segments",
    "find_profile_segments",
    "fit_housing_lag",
    "ideal_temperature",
    "integrated_autocorrelation",
    "vertical_rate_ms",
]
