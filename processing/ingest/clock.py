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
from scipy.optimize import least_squares


class ClockError(ValueError):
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


def fit_clock(
    logger_s: np.ndarray,
    epoch_gps_s: np.ndarray,
    min_latency_s: float = 0.022,
    window_s: float | None = None,
    piecewise_above_s: float = 0.002,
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
        window_s = float(np.clip((e.max() - e.min()) / 20.0, 30.0, 300.0))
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

    if env_e.size >= 2:
        p0 = np.polyfit(x, env_d, 1) if env_e.size >= 3 else [env_d.mean(), 0.0]
        sol = least_squares(resid, [p0[1], p0[0]], loss="soft_l1", f_scale=0.001)
        a, b = sol.x
    else:
        a, b = float(env_d[0]), 0.0
    r = resid([a, b])
    rms = float(np.sqrt(np.mean(r**2)))
    latency = d - (a + b * (e - ref)) + min_latency_s
    cmap = ClockMap(offset_s=a - min_latency_s, drift=float(b), ref_gps_s=ref)
    if rms > piecewise_above_s and env_e.size >= 4:
        # Non-linear drift: follow the (lightly smoothed) envelope itself.
        smooth = np.convolve(np.pad(env_d, 1, mode="edge"), np.ones(3) / 3, mode="valid")
        knots_gps = env_e
        cmap.knots_logger_s = knots_gps + smooth - min_latency_s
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
