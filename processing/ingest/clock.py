"""Logger clock to GPS time.

The DIO stamps each frame with its own clock on arrival; that clock starts anywhere and
runs up to 50 ppm fast or slow. GPS_TIME frames carry the GPS time of their epoch and
reach the logger a variable latency later (board processing plus 38.4 kbit/s serial plus
CAN: tens to over a hundred ms). For each epoch ``k`` of either board::

    logger_k - epoch_k = offset + drift * epoch_k + latency_k,   latency_k >= latency_min

What the map assumes, and what it leaves alone:

* The fastest GPS frames arrive ``min_latency_s`` after their epoch (default 22 ms: 20 ms
  of serial transfer and 2 ms of CAN, section 3.2 of Foster & Chan 2012). The map is fitted
  to the lower envelope of ``logger - epoch`` (minima over windows), not to its mean, so the
  variable part of the latency never shifts the time base.
* IMU and ADP frames reach the logger within a fraction of their 25/50 ms cycle, so their
  stamps mapped through this function are their sample times in GPS time.
* The GPS *solution* lag (the receiver's velocity referring to an instant before its epoch
  tag) is not a clock effect and is not in the map: the navigation filter estimates it
  (effect ``gps_lag``). So is any constant error of the ``min_latency_s`` assumption.
* Drift is linear over a file unless the envelope says otherwise: when the straight line
  leaves residuals above ``piecewise_above_s`` the map follows the envelope piecewise
  (effect ``logger_drift`` names a drift that is not linear).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares, linprog
from scipy.stats import f as f_dist

from processing.errors import BadInput


class ClockError(BadInput):
    """Not enough GPS time to align the logger clock."""


@dataclass
class ClockMap:
    """Logger seconds to GPS seconds: a line, or a piecewise-linear envelope."""

    offset_s: float  # logger - gps at gps time ``ref_gps_s``
    drift: float  # d(logger - gps)/d(gps), dimensionless (ppm * 1e-6)
    ref_gps_s: float
    knots_logger_s: np.ndarray | None = None
    knots_gps_s: np.ndarray | None = None
    stats: dict = field(default_factory=dict)

    def to_gps(self, logger_s: np.ndarray) -> np.ndarray:
        """GPS seconds for logger-clock seconds."""
        logger_s = np.asarray(logger_s, dtype=float)
        line = self.ref_gps_s + (logger_s - self.ref_gps_s - self.offset_s) / (1.0 + self.drift)
        if self.knots_logger_s is None:
            return line
        inside = np.interp(logger_s, self.knots_logger_s, self.knots_gps_s,
                           left=np.nan, right=np.nan)
        return np.where(np.isnan(inside), line, inside)


def _lower_hull_line(x: np.ndarray, d: np.ndarray) -> tuple[float, float]:
    """The line under every point that is highest at the mean x (linear programme).

    Its bias is the latency spread over the number of epochs, far below that of window
    minima, so short files align as well as long ones.
    """
    scale = max(float(np.ptp(x)), 1.0)
    xs = x / scale
    res = linprog(c=[-1.0, -float(xs.mean())], A_ub=np.column_stack([np.ones_like(xs), xs]),
                  b_ub=d, bounds=[(None, None), (None, None)], method="highs")
    if res.status != 0:
        raise ClockError(f"clock envelope fit failed: {res.message}")
    return float(res.x[0]), float(res.x[1] / scale)


def _drift_curve(x: np.ndarray, r: np.ndarray, above_s: float):
    """A cubic for the drift's departure from a line, or None when it stays under above_s.

    ``r`` are window minima above the line; their common bias (a window's minimum sits
    above the true envelope) is removed with their median, so only the shape is kept.
    """
    if x.size < 8:
        return None
    coef = np.polyfit(x, r, 3)
    dev = np.polyval(coef, x) - np.median(r)
    rss0 = float(np.sum((r - r.mean()) ** 2))
    rss1 = float(np.sum((r - np.polyval(coef, x)) ** 2))
    # The cubic must explain the minima beyond their own scatter (F test, p < 1e-3).
    f_stat = (rss0 - rss1) / 2.0 / max(rss1 / (x.size - 4), 1e-18)
    if np.max(np.abs(dev)) <= above_s or f_dist.sf(f_stat, 2, x.size - 4) > 1e-3:
        return None
    coef[-1] -= np.median(r)
    return np.poly1d(coef)


def fit_clock(
    logger_s: np.ndarray,
    epoch_gps_s: np.ndarray,
    min_latency_s: float = 0.022,
    window_s: float | None = None,
    piecewise_above_s: float = 0.003,
) -> ClockMap:
    """Fit the logger-to-GPS map to GPS_TIME arrival stamps (see module docstring)."""
    logger_s = np.asarray(logger_s, dtype=float)
    epoch_gps_s = np.asarray(epoch_gps_s, dtype=float)
    good = np.isfinite(logger_s) & np.isfinite(epoch_gps_s)
    logger_s, epoch_gps_s = logger_s[good], epoch_gps_s[good]
    if logger_s.size < 10:
        raise ClockError(f"only {logger_s.size} GPS time frames: cannot align the logger clock")
    ref = float(np.median(epoch_gps_s))
    d = logger_s - epoch_gps_s
    # Corrupt TOWs put d seconds away from the rest; latency spreads it by < 0.5 s.
    med = np.median(d)
    sane = np.abs(d - med) < 1.0
    outliers = int((~sane).sum())
    e, d = epoch_gps_s[sane], d[sane]
    if window_s is None:
        # Longer windows lower the bias of a window minimum (about the latency spread
        # divided by the epochs in a window); twenty windows still follow a drift change.
        window_s = float(np.clip((e.max() - e.min()) / 20.0, 5.0, 300.0))
    # The drift moves d by up to 15 ms in a 300 s window: take minima about a first line.
    trend = np.polyfit(e - ref, d, 1)
    detrended = d - np.polyval(trend, e - ref)
    win = np.floor((e - e.min()) / window_s).astype(np.int64)
    order = np.lexsort((detrended, win))
    first = np.r_[True, win[order][1:] != win[order][:-1]]
    counts = np.bincount(win)[win[order][first]]
    full = counts >= 0.5 * np.median(counts)
    env_e, env_d = e[order][first][full], d[order][first][full]
    x = env_e - ref

    def resid(p):
        return env_d - (p[0] + p[1] * x)

    if env_e.size >= 3:
        slope0, icept0 = np.polyfit(x, env_d, 1)
        sol = least_squares(resid, [icept0, slope0], loss="soft_l1", f_scale=0.001)
        a, b = sol.x
    else:
        a, b = float(env_d.min()), 0.0
    # Frames more than 10 ms below the window-minimum line are corrupt, not fast.
    glitch = d - (a + b * (e - ref)) < -0.010
    outliers += int(glitch.sum())
    # Only epochs near the floor can touch the hull: dropping the rest keeps the programme
    # small without changing its answer (they are more than 5 ms above a line under them).
    r0 = env_d - (a + b * x)
    near = ~glitch & (d - (a + b * (e - ref)) < 0.005 + r0.max())
    a, b = _lower_hull_line(e[near] - ref, d[near])
    r = env_d - (a + b * x)
    rms = float(np.sqrt(np.mean(r**2)))
    latency = d - (a + b * (e - ref)) + min_latency_s
    cmap = ClockMap(offset_s=a - min_latency_s, drift=float(b), ref_gps_s=ref)
    curve = _drift_curve(x, r, piecewise_above_s)
    if curve is not None:
        # Non-linear drift: the line plus a cubic through the window minima's residuals.
        knots_gps = np.linspace(e.min(), e.max(), 200)
        knots_logger = knots_gps + a + b * (knots_gps - ref) + curve(knots_gps - ref)
        cmap.knots_logger_s = knots_logger - min_latency_s
        cmap.knots_gps_s = knots_gps
    cmap.stats = {
        "epochs": int(logger_s.size),
        "outliers_rejected": outliers,
        "offset_s": float(a - min_latency_s),
        "drift_ppm": float(b * 1e6),
        "envelope_residual_rms_ms": rms * 1e3,
        "piecewise": cmap.knots_logger_s is not None,
        "min_latency_assumed_ms": min_latency_s * 1e3,
        "latency_ms": {
            "min": float(np.min(latency) * 1e3),
            "median": float(np.median(latency) * 1e3),
            "p95": float(np.percentile(latency, 95) * 1e3),
            "max": float(np.max(latency) * 1e3),
        },
    }
    return cmap
