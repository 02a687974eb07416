"""The logger's clock map checked against the carrier phase: how far the IMU's time axis is
from GPS time, and the products' time stamps corrected by it.

Ingest maps the DIO's stamps to GPS time from the GPS frames' arrival, assuming their
smallest latency (``[clock] gps_min_latency_ms``, :mod:`processing.ingest.clock`); a receiver
whose frames leave later or sooner than that puts every logger-stamped stream (IMU, air data,
probe accelerometers) off GPS time by the difference. Filter 1 cannot tell: its GPS-lag state
takes the sum of the receiver's own lag and this offset. The carrier phase can: filter 2's
attitude fixes hold at the epochs' exact GPS times, so against pass 1's attitude (on the IMU's
axis) they differ by ``-delta x attitude rate``, with ``delta`` the IMU axis less GPS time.

``delta`` comes from a weighted least-squares fit of the roll differences against the roll
rate (with an intercept: a baseline misalignment) over the valid fixes, against pass 1
smoothed (a forward filter's attitude lags in manoeuvres, which a fit to its rates would read
as a clock offset). Roll, not heading: the roll rate is large in turbulence and turns, and the
fixes' heading leans on the prior's pitch. It is applied when it is significant (over 4
standard deviations and over 2 ms) and plausible (under 150 ms): filter 1's second pass takes
the fixes at the IMU axis's instants of their epochs (:func:`on_imu_axis`), and the products
made from logger-stamped streams are stamped ``t - delta`` (``processing.pipeline``). The
report says by how much, and what offset is left between pass 2 and the moved fixes
(``residual_delta_s``, near zero when it worked). The GPS-lag estimate stays on the IMU's
axis: it reads as the receiver's own lag plus ``delta`` (docs/bus.md).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

MIN_SIGNIFICANCE = 4.0
MIN_OFFSET_S = 0.002
MAX_OFFSET_S = 0.150
MIN_FIXES = 200
ANGLES = ("roll_rad", "heading_rad")  # the first gives delta, the second a second opinion
#: products whose time axis is the logger's (the attitude fixes are at GPS epochs)
LOGGER_TIMED_PRODUCTS = ("navigation", "flex", "wind", "temperature")


def _rate(t: np.ndarray, angle: np.ndarray) -> np.ndarray:
    return np.gradient(angle, t)


def _fit(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Weighted least squares: coefficients, the last one's std, the residual scale."""
    good = np.isfinite(y) & np.isfinite(w) & np.all(np.isfinite(x), axis=1)
    x, y = x[good] * w[good, None], y[good] * w[good]
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    dof = max(y.size - x.shape[1], 1)
    scale = float(np.sqrt(np.sum((y - x @ coef) ** 2) / dof))  # honest if the stds are not
    cov = np.linalg.inv(x.T @ x) * scale**2
    return coef, float(np.sqrt(cov[-1, -1])), scale


def phase_time_offset(fixes: pd.DataFrame, table: pd.DataFrame) -> dict:
    """``delta`` (s), its std and the evidence, from attitude fixes against pass 1's attitude.

    ``fixes``: filter 2's ``attitude_fix`` (``gps_time_s roll_rad heading_rad roll_std_rad
    heading_std_rad``, NaN where not valid); ``table``: filter 1's smoothed 40 Hz table.
    """
    ok = fixes["roll_rad"].notna() & fixes["heading_rad"].notna()
    f = fixes[ok]
    tn = table["gps_time_s"].to_numpy()
    t = f["gps_time_s"].to_numpy()
    inside = (t > tn[0] + 1.0) & (t < tn[-1] - 1.0)
    f, t = f[inside], t[inside]
    if len(f) < MIN_FIXES:
        return {"applied": False, "reason": f"{len(f)} valid attitude fixes (fewer than "
                f"{MIN_FIXES})", "fixes": int(len(f))}
    rows, ys, ws = [], [], []
    for k, col in enumerate(ANGLES):
        ang = table[col].to_numpy()
        if col == "heading_rad":
            ang = np.unwrap(ang)
        a1 = np.interp(t, tn, ang)
        rate = np.interp(t, tn, _rate(tn, ang))
        diff = np.angle(np.exp(1j * (a1 - f[col].to_numpy())))
        sd = f[col.replace("_rad", "_std_rad")].to_numpy()
        x = np.zeros((t.size, 3))
        x[:, k], x[:, 2] = 1.0, -rate
        x = x[:, [k, 2]]
        rows.append(x)
        ys.append(diff)
        ws.append(1.0 / np.maximum(sd, 1e-5))
    coef, sd, scale = _fit(rows[0], ys[0], ws[0])
    delta = float(coef[1])
    # Heading alone, as a second opinion (not used: see the module docstring).
    coef_h = _fit(rows[1], ys[1], ws[1])[0]
    out = {"delta_s": delta, "delta_std_s": sd, "fixes": int(len(f)),
           "delta_from_heading_s": float(coef_h[1]),
           "roll_offset_deg": float(np.degrees(coef[0])),
           "heading_offset_deg": float(np.degrees(coef_h[0])),
           "normalised_residual_rms": scale}
    if abs(delta) > MAX_OFFSET_S:
        out.update(applied=False, reason=f"offset {1000 * delta:.1f} ms beyond "
                   f"{1000 * MAX_OFFSET_S:.0f} ms: not a clock map's error")
    elif abs(delta) < max(MIN_SIGNIFICANCE * sd, MIN_OFFSET_S):
        out.update(applied=False, reason=f"offset {1000 * delta:.1f} +- {1000 * sd:.1f} ms "
                   "not significant")
    else:
        out.update(applied=True)
    return out


def on_imu_axis(fixes: pd.DataFrame, table: pd.DataFrame, delta_s: float) -> pd.DataFrame:
    """Attitude fixes as they hold at the IMU axis's instants of their epochs.

    Filter 1 applies a fix at its epoch's time on the IMU's axis, which is ``delta`` away
    from the fix's own (GPS) instant: the fix's roll and heading are carried there with the
    navigation's rates, ``angle - delta x rate``.
    """
    out = fixes.copy()
    t = out["gps_time_s"].to_numpy()
    tn = table["gps_time_s"].to_numpy()
    for col in ("roll_rad", "heading_rad"):
        ang = table[col].to_numpy()
        if col == "heading_rad":
            ang = np.unwrap(ang)
        rate = np.interp(t, tn, _rate(tn, ang))
        out[col] = out[col].to_numpy() - delta_s * rate
    out["heading_rad"] = np.mod(out["heading_rad"].to_numpy(), 2.0 * np.pi)
    return out


def restamp(products: dict, clock: dict) -> None:
    """Products on the logger's axis stamped on GPS time: ``t - delta`` (in place)."""
    if not clock.get("applied"):
        return
    for name in LOGGER_TIMED_PRODUCTS:
        table = products.get(name)
        if table is not None and "gps_time_s" in table:
            table["gps_time_s"] = table["gps_time_s"].to_numpy() - clock["delta_s"]
