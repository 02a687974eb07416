"""How far a fore-aft antenna lever-arm error and the GPS lag look alike on one flight.

The GPS velocity is the antenna's, taken ``lag`` before its epoch (Eq. 28). A lag error
``dt`` leaves ``-a dt`` in the velocity innovation (``a`` the NED acceleration); a fore-aft
error ``dx`` of the antennas leaves ``C_nb (w x dx e_x) = C_nb (0, r, -q) dx``. In a steady
turn both are lateral and proportional to the turn rate (``a = V r`` sideways), so
``dx = V dt``: only accelerations along the track (speed changes) and the pitch rate's
vertical term tell them apart. When the lag is a filter state, the filter takes up part of a
lever-arm error as lag, turn by turn; the loop's estimate of the lever arm then carries that
confounding, and the report says how strong it is on this flight and which manoeuvres
separate the two best.

Frames: NED, body x forward, y starboard, z down (``docs/frames.md``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from processing import frames

#: smoothing of the navigation's acceleration (s): the manoeuvre, not the vibration
ACCEL_SMOOTH_S = 1.0


def _at(nav: pd.DataFrame, t: np.ndarray, col: str) -> np.ndarray:
    return np.interp(t, nav["gps_time_s"].to_numpy(), nav[col].to_numpy())


def signatures(nav: pd.DataFrame, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per epoch (rows of ``t``): the innovation of a 1 ms lag error and of a 1 m fore-aft
    antenna error (NED, m/s), from the navigation product."""
    tn = nav["gps_time_s"].to_numpy()
    v = nav[["vn_ms", "ve_ms", "vd_ms"]].to_numpy()
    acc = np.gradient(v, tn, axis=0)
    k = max(int(round(ACCEL_SMOOTH_S / max(float(np.median(np.diff(tn))), 1e-3))), 1)
    acc = np.column_stack([np.convolve(acc[:, j], np.ones(k) / k, mode="same")
                           for j in range(3)])
    a = np.column_stack([np.interp(t, tn, acc[:, j]) for j in range(3)])
    heading = np.interp(t, tn, np.unwrap(np.radians(nav["heading_deg"].to_numpy())))
    c_nb = frames.euler_to_dcm(np.radians(_at(nav, t, "roll_deg")),
                               np.radians(_at(nav, t, "pitch_deg")), heading)
    q, r = _at(nav, t, "q_rads"), _at(nav, t, "r_rads")
    lever = frames.mat_vec(c_nb, np.column_stack([np.zeros_like(q), r, -q]))
    return -1e-3 * a, lever


def _correlation(x: np.ndarray, y: np.ndarray) -> float:
    """|cos| of the angle between two signatures: 0 where only one of them lives."""
    nx, ny = float(np.sum(x * x)), float(np.sum(y * y))
    if nx <= 0.0 and ny <= 0.0:
        return float("nan")
    if nx <= 0.0 or ny <= 0.0:
        return 0.0
    return float(abs(np.sum(x * y)) / np.sqrt(nx * ny))


def dx_std_beside_walking_lag(g_lag: np.ndarray, g_dx: np.ndarray, t: np.ndarray,
                              walk_ms_per_sqrt_s: float) -> float:
    """Std (m) of a constant fore-aft error estimated beside a lag that is a random walk of
    ``walk_ms_per_sqrt_s``, from the weighted signatures per epoch (rows: epochs, columns:
    N/E/D; unit noise after weighting) by a two-state Kalman filter over the epochs.

    For a constant the filter's last covariance is the smoothed one. With no walk it is the
    constant lag's bound. The loop in pure floats: a 4-hour flight's 72000 epochs take a
    fraction of a second.
    """
    a = np.sum(g_lag * g_lag, axis=1)
    b = np.sum(g_lag * g_dx, axis=1)
    c = np.sum(g_dx * g_dx, axis=1)
    q = walk_ms_per_sqrt_s**2 * np.diff(t, prepend=t[0])
    p00, p01, p11 = 1e6, 0.0, 1e4  # diffuse: 1 s of lag, 100 m
    for ak, bk, ck, qk in zip(a.tolist(), b.tolist(), c.tolist(), q.tolist(), strict=True):
        p00 += qk
        det = p00 * p11 - p01 * p01
        y00, y01, y11 = p11 / det + ak, -p01 / det + bk, p00 / det + ck
        det = y00 * y11 - y01 * y01
        p00, p01, p11 = y11 / det, -y01 / det, y00 / det
    return float(np.sqrt(p11))


def lag_lever_confounding(stream, nav: pd.DataFrame | None, size_m: float = 0.1,
                          lag_walk_ms_per_sqrt_s: float = 0.0) -> dict | None:
    """The confounding on the GPS-velocity stream's epochs, weighed by their predicted std.

    Returns the correlation of the two signatures (1: indistinguishable), the lag in ms that
    a 1 m fore-aft error looks like (its projection), the lever arm's standard deviation
    with the lag known, with a constant lag free beside it, and with the lag wandering as
    the filter lets it (``lag_walk_ms_per_sqrt_s``, its random walk; white innovations, so
    each a lower bound), whether the last is within ``size_m`` (the flight separates them),
    the manoeuvre classes where they are least alike and a sentence saying so; None without
    a navigation.
    """
    if stream is None or nav is None or not len(nav) or stream.time_s.size < 10:
        return None
    g_lag, g_dx = signatures(nav, stream.time_s)
    w = 1.0 / np.where(np.isfinite(stream.std) & (stream.std > 0), stream.std, np.inf)
    g_lag, g_dx = g_lag * w, g_dx * w
    corr = _correlation(g_lag, g_dx)
    lag_ms_per_m = float(np.sum(g_lag * g_dx) / max(float(np.sum(g_lag * g_lag)), 1e-300))
    info = float(np.sum(g_dx * g_dx))
    std_known = 1.0 / np.sqrt(info) if info > 0 else float("inf")
    std_free = std_known / np.sqrt(max(1.0 - corr**2, 1e-12)) if np.isfinite(corr) \
        else float("inf")
    std_walk = dx_std_beside_walking_lag(g_lag, g_dx, stream.time_s, lag_walk_ms_per_sqrt_s) \
        if lag_walk_ms_per_sqrt_s > 0 else std_free
    per = []
    ctx = stream.context
    if ctx is not None and "manoeuvre" in ctx:
        man = ctx["manoeuvre"].to_numpy()
        for m in np.unique(man):
            sel = man == m
            c = _correlation(g_lag[sel], g_dx[sel])
            if sel.sum() >= 20 and np.isfinite(c):
                per.append({"manoeuvre": str(m), "correlation": c, "epochs": int(sel.sum())})
    per.sort(key=lambda d: (d["correlation"], -d["epochs"]))
    out = {"with_state": "gps_lag", "correlation": corr, "lag_ms_per_m": lag_ms_per_m,
           "dx_std_lag_known_m": float(std_known), "dx_std_lag_free_m": float(std_free),
           "lag_walk_ms_per_sqrt_s": float(lag_walk_ms_per_sqrt_s),
           "dx_std_lag_walk_m": float(std_walk),
           "size_m": size_m, "separable": bool(std_walk <= size_m),
           "separating_manoeuvres": per[:3]}
    out["description"] = describe(out)
    return out


def describe(c: dict) -> str:
    """One sentence for the report."""
    where = ", ".join(f"{m['manoeuvre']} ({m['correlation']:.2f})"
                      for m in c["separating_manoeuvres"])
    head = (f"confounded with the GPS lag the filter estimates: correlation "
            f"{c['correlation']:.3f}, a 1 m fore-aft error looks like "
            f"{abs(c['lag_ms_per_m']):.1f} ms of lag; with the lag free the flight fixes "
            f"the lever arm to +- {c['dx_std_lag_free_m']:.2g} m at best "
            f"(+- {c['dx_std_lag_known_m']:.2g} with it known")
    if c.get("lag_walk_ms_per_sqrt_s"):
        head += (f", +- {c['dx_std_lag_walk_m']:.2g} with the lag wandering as the filter "
                 f"lets it, {c['lag_walk_ms_per_sqrt_s']:.2g} ms/sqrt(s)")
    head += ")"
    verdict = ("" if c["separable"] else
               f"; this flight's manoeuvres cannot separate them to {c['size_m']:g} m (turns "
               "at one speed, too few speed changes, or a lag that may wander between "
               "them): the lag state takes up part of the lever-arm error")
    return head + verdict + (f"; least alike in {where}" if where else "")
