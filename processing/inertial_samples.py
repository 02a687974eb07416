"""What one 40 Hz inertial sample stands for: an instant, or the mean over the cycle before it.

The spec gives the IMU's and the probe accelerometers' values per cycle but not whether a
value is the sensor's reading at the cycle (an analog output digitised, as the paper
describes the IMU: "much shorter than the IMU refresh cycle") or its mean over the 25 ms
cycle that ends there (an integrating sensor). The chain's integrators (the strapdown,
the flexure filter) take each sample as the mean over the cycle before its stamp. Read as
such, instantaneous samples put everything integrated from them half a cycle (12.5 ms)
ahead of the samples themselves: the attitude ahead of the rates and of the air data, the
wing's bending velocity ahead of the probe's flow angles. At the bending mode's 0.4 m/s
that is 0.1 m/s of vertical wind.

``[clock] inertial_samples`` says which: ``"instantaneous"`` (the default) or
``"interval_mean"``. Instantaneous samples are turned into cycle means here, once, before
any integrator sees them: the mean over (t[k-1], t[k]] of the line through the two samples
(the trapezoid), the first sample after a gap left as it is.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

CONVENTIONS = ("instantaneous", "interval_mean")
DEFAULT = "instantaneous"
#: value columns of the two inertial streams
COLUMNS = {"imu": ("p_dps", "q_dps", "r_dps", "ax_ms2", "ay_ms2", "az_ms2"),
           "adp_accel": ("ax_ms2", "ay_ms2", "az_ms2")}
NOMINAL_PERIOD_S = 0.025


def consecutive(stream: pd.DataFrame, period_s: float = NOMINAL_PERIOD_S) -> np.ndarray:
    """True where a sample directly follows the one before it (no sample lost between)."""
    t = stream["gps_time_s"].to_numpy(float)
    out = np.zeros(t.size, dtype=bool)
    if t.size < 2:
        return out
    dt = np.diff(t)
    ok = (dt > 0.5 * period_s) & (dt < 1.5 * period_s)
    if "seq" in stream:
        seq = stream["seq"].to_numpy().astype(np.int64)
        ok &= (np.diff(seq) % 256) == 1
    out[1:] = ok
    return out


def as_interval_means(stream: pd.DataFrame, columns) -> pd.DataFrame:
    """A copy of ``stream`` whose instantaneous ``columns`` become cycle means."""
    out = stream.copy()
    follows = consecutive(stream)
    for c in columns:
        if c not in out:
            continue
        x = stream[c].to_numpy(float)
        prev = np.r_[x[:1], x[:-1]]
        out[c] = np.where(follows, 0.5 * (x + prev), x)
    return out


def inertial_stream(streams: dict, name: str, convention: str) -> pd.DataFrame | None:
    """The stream ``name`` ("imu" or "adp_accel") as the integrators read it."""
    s = streams.get(name)
    if s is None or convention == "interval_mean":
        return s
    return as_interval_means(s, COLUMNS[name])
