"""The wing's bending at the GPS antennas, removed from the GPS velocities before filter 1's
second pass.

The antennas sit on the wing tips (spec: y = -9.0 and +9.0 m), so each board's velocity is
the tip's: the IMU's velocity plus the lever-arm term plus the bending velocity ``d' n`` and
the bent position's turning with the aircraft, ``w x (d n)`` (Eq. 45). On a real wing the
bending velocity is tenths of a metre per second at the 4 Hz mode and the quasi-static
bending follows the load factor; a receiver samples it at its 5 Hz epochs, so it
aliases into the vertical velocity filter 1 matches and, unremoved, reads as IMU error (a
pitch error of tenths of a degree, a vertical wind bias of tenths of a m/s).

The probe's accelerometers measure the bending (:mod:`processing.flexure`); after pass 1
the flexure filter runs on pass 1's navigation, and its tip velocity, carried from the
probe's span station to each antenna's by the static shape of a cantilever under a tip load
(``phi(xi) = xi^2 (3 - xi) / 2``, ``xi`` = span station / semi-span; both wings bend
alike under symmetric lift), is subtracted from each board's velocity at the epoch less
pass 1's GPS lag (the time on the IMU's axis at which the board's velocity holds).

The turning term matters in turns: the load factor holds the wing bent (0.26 m in a
45-degree orbit) while the pitch rate ``q = omega sin(roll)`` is 0.1 rad/s, so each tip moves
aft at some cm/s, the same in both turn directions. Left out, filter 1 took it as an
accelerometer x bias (2.25 mg for a true 3.12, calibration flight, mismatch seed 102; 3.27
with it) and the antenna candidate asked for +0.08 m of fore-aft error on a flight whose
antennas were declared right (0.008 +- 0.016 m with it).

Frames: the bending velocity is ``d' n`` in body axes with ``n`` the upward wing normal
(starboard ``(0, -sin G, -cos G)``, port ``(0, sin G, -cos G)`` for dihedral ``G``), turned to
NED with pass 1's attitude at that time.
"""

from __future__ import annotations

import copy
import logging

import numpy as np
import pandas as pd

from processing import frames
from processing.navigation.inputs import FilterInputs

log = logging.getLogger(__name__)


def span_shape(y_m: float, semi_span_m: float) -> float:
    """Static cantilever shape under a tip load at span station |y| (tip = 1)."""
    xi = min(abs(float(y_m)) / semi_span_m, 1.0)
    return xi * xi * (3.0 - xi) / 2.0


def wing_normal(y_m: float, dihedral_deg: float) -> np.ndarray:
    """Upward unit normal of the wing that holds station y (body axes)."""
    g = np.radians(dihedral_deg)
    return np.array([0.0, -np.sign(y_m) * np.sin(g), -np.cos(g)])


def _attitude_at(table, t: np.ndarray) -> np.ndarray:
    """C_nb of a 40 Hz navigation table at times t."""
    tn = table["gps_time_s"].to_numpy()
    euler = np.column_stack([np.interp(t, tn, table[c].to_numpy())
                             for c in ("roll_rad", "pitch_rad")] +
                            [np.interp(t, tn, np.unwrap(table["heading_rad"].to_numpy()))])
    return frames.euler_to_dcm(euler[:, 0], euler[:, 1], euler[:, 2])


def _bending_body(d_probe: np.ndarray, pos, cfg, bend_probe_m=None, w_body=None) -> np.ndarray:
    """The bending velocity at an antenna (body axes, m/s) from the probe's ``d'``; with the
    probe's bending ``d`` and the body rates, also the bent position's turning with the
    aircraft, ``w x (d_ant n)`` (Eq. 45: some cm/s fore-aft in a steep turn)."""
    scale = span_shape(pos[1], cfg.wing.semi_span_m) / span_shape(cfg.probe_m[1],
                                                                   cfg.wing.semi_span_m)
    n = wing_normal(pos[1], cfg.wing.dihedral_deg)
    out = (scale * d_probe)[:, None] * n[None, :]
    if bend_probe_m is not None and w_body is not None:
        out = out + np.cross(w_body, (scale * bend_probe_m)[:, None] * n[None, :])
    return out


#: delays searched for the boards' view of the bending (s)
DELAYS_S = np.arange(-0.05, 0.3001, 0.005)
#: the bending explains at least this share of the boards' fast vertical residual to be used
MIN_EXPLAINED = 0.2


def bending_delay(inputs: FilterInputs, table, t_f, dd_f, cfg, lag_s) -> dict:
    """When the boards' vertical velocities hold the bending: the delay (s, GPS epoch less
    the IMU-axis time of the bending they show) that best explains their fast residual.

    The bending mode (4 Hz, aliased by the 5 Hz epochs) is the fastest thing in a board's
    vertical velocity, so its timing there is measured directly: the boards' vertical
    velocity less pass 1's at each antenna (lever arm included), high-passed at 0.5 Hz,
    against the bending velocity at ``epoch - delay``, for each delay of ``DELAYS_S``. The
    best is used when it explains ``MIN_EXPLAINED`` of the residual with a gain between 0.5
    and 1.5; otherwise pass 1's lag is (a removal half a mode period off would add the
    bending instead of taking it out: an undeclared 90 ms lag did so).
    """
    from scipy.signal import butter, sosfiltfilt

    t_e = inputs.gps.t_s
    fallback = {"used": False, "delay_s": None, "lag_s": float(np.nanmedian(lag_s))}
    t_nav = t_e - lag_s
    inside = (t_nav > t_f[0] + 1.0) & (t_nav < t_f[-1] - 1.0)
    if inside.sum() < 200:
        return {**fallback, "reason": "fewer than 200 airborne epochs"}
    tn = table["gps_time_s"].to_numpy()
    c_nb = _attitude_at(table, t_nav)
    w = np.column_stack([np.interp(t_nav, tn, table[c].to_numpy())
                         for c in ("p_rads", "q_rads", "r_rads")])
    v_imu = np.column_stack([np.interp(t_nav, tn, table[c].to_numpy())
                             for c in ("vn_ms", "ve_ms", "vd_ms")])
    sos = butter(2, 0.5, btype="high", fs=5.0, output="sos")
    resid, models = [], {tau: [] for tau in DELAYS_S}
    for b, pos in enumerate((cfg.gps1_m, cfg.gps2_m)):
        lever = frames.mat_vec(c_nb, np.cross(w, np.asarray(pos, float)[None, :]))
        r = inputs.gps.vel_ned[b][:, 2] - v_imu[:, 2] - lever[:, 2]
        good = inside & np.isfinite(r)
        resid.append(sosfiltfilt(sos, np.where(good, r, 0.0))[good])
        for tau in DELAYS_S:
            dp = np.interp(t_e - tau, t_f, dd_f, left=0.0, right=0.0)
            m = frames.mat_vec(c_nb, _bending_body(dp, pos, cfg))[:, 2]
            models[tau].append(sosfiltfilt(sos, np.where(good, m, 0.0))[good])
    y = np.concatenate(resid)
    best = None
    for tau in DELAYS_S:
        x = np.concatenate(models[tau])
        xx = float(x @ x)
        if xx <= 0.0:
            continue
        gain = float(x @ y) / xx
        explained = gain * float(x @ y) / float(y @ y)
        if best is None or explained > best[1]:
            best = (float(tau), explained, gain)
    if best is None:
        return {**fallback, "reason": "no bending at the boards' epochs"}
    tau, explained, gain = best
    out = {"delay_s": tau, "explained_fraction": explained, "gain": gain,
           "lag_s": fallback["lag_s"]}
    if explained < MIN_EXPLAINED or not 0.5 <= gain <= 1.5:
        return {**out, "used": False,
                "reason": f"the bending explains {explained:.0%} of the boards' fast vertical "
                          f"residual at best (gain {gain:.2f}): pass 1's lag used"}
    return {**out, "used": True}


def _flex_on(state, nav_table):
    """The flexure filter on pass 1's navigation, or (None, reason)."""
    from processing.flexure import estimate_flex, flex_health

    streams = state.flight.streams
    if not state.config.models("wing_flex"):
        return None, "wing_flex not modelled"
    if streams.get("adp_accel") is None or len(streams["adp_accel"]) < 2:
        return None, "no probe accelerometer stream"
    probe_state = copy.copy(state)
    probe_state.products = {"navigation": nav_table}
    probe_state.report = {}
    res = estimate_flex(probe_state)
    health = flex_health(res, state.config.wing.semi_span_m)
    if health.status != "ok":
        return None, "flexure filter on pass 1 degraded: " + "; ".join(health.reasons)
    return res, None


def ground_bending(t_s: np.ndarray, flex_table, k_load_m_per_g: float,
                   adp: pd.DataFrame | None) -> np.ndarray:
    """Probe bending (m, up) where the flexure filter gives none: on the ground.

    There the lift carries only part of the weight, so the wing droops below its 1-g flight
    shape by K (1 - L/W), with K the filter's bending per g and L/W the impact pressure
    against its value at the filter's first (take-off) or last (landing) estimate, where the
    lift carried the aircraft. Parked, that is the whole K: with 0.6 m/g and 6.5 deg of
    dihedral the tip antennas sit 7 cm further out each. Zero without an ADP stream.
    """
    t_f = flex_table["gps_time_s"].to_numpy()
    ok = np.isfinite(flex_table["d_m"].to_numpy())
    out = np.zeros(t_s.size)
    if adp is None or "q_pa" not in adp or len(adp) < 2 or not ok.any():
        return out
    ta, q = adp["gps_time_s"].to_numpy(float), np.nan_to_num(adp["q_pa"].to_numpy(float))
    q_at = np.interp(t_s, ta, q)
    for edge, ground in ((t_f[ok][0], t_s < t_f[ok][0]), (t_f[ok][-1], t_s > t_f[ok][-1])):
        q_edge = float(np.interp(edge, ta, q))
        if q_edge > 0.0 and ground.any():
            lift = np.clip(q_at[ground] / q_edge, 0.0, 1.0)
            out[ground] = k_load_m_per_g * (lift - 1.0)
    return out


def bent_baseline(flex_table, config, k_load_m_per_g: float = 0.0, adp=None,
                  gain: float = 1.0):
    """The antenna baseline (gps2 - gps1, body axes, m) as the wing bends, as a function of
    time: each antenna moves by its share of the probe's bending along its wing's normal.

    Symmetric bending lifts both tips alike, so the baseline keeps its direction, but with
    dihedral the normals lean inboard and the baseline shortens by ``2 d sin G`` at the tips
    (11 cm for half a metre of bending): left out, that is over half an L1 cycle of double
    difference on a long-baseline satellite pair, enough to fail the ambiguities in turns,
    or, with the parked droop (:func:`ground_bending`), on the ground where filter 2 starts.
    ``gain`` scales the bending the span shape carries from the probe to the antennas.
    """
    t_f = flex_table["gps_time_s"].to_numpy()
    d = flex_table["d_m"].to_numpy()
    ok = np.isfinite(d)
    r0 = np.asarray(config.gps2_m, float) - np.asarray(config.gps1_m, float)
    if ok.sum() < 2:
        return None
    span, probe_shape = config.wing.semi_span_m, span_shape(config.probe_m[1],
                                                            config.wing.semi_span_m)
    move = sum(sign * span_shape(pos[1], span) / probe_shape
               * wing_normal(pos[1], config.wing.dihedral_deg)
               for sign, pos in ((-1.0, config.gps1_m), (1.0, config.gps2_m)))
    t_ok, d_ok = t_f[ok], d[ok]

    def at(t_s: np.ndarray) -> np.ndarray:
        t_s = np.asarray(t_s, float)
        dp = np.interp(t_s, t_ok, d_ok, left=0.0, right=0.0)
        dp += ground_bending(t_s, flex_table, k_load_m_per_g, adp)
        return r0[None, :] + gain * dp[:, None] * move[None, :]

    return at


def remove_antenna_flex(state, inputs: FilterInputs, pass1):
    """GPS velocities less the bending velocity at each antenna (module docstring).

    Returns the corrected inputs (a copy), a report and the bent baseline
    (:func:`bent_baseline`, for filter 2); the inputs come back unchanged, with the reason
    and no baseline, when the bending cannot be estimated.
    """
    table = pass1.table
    res, why = _flex_on(state, table)
    if res is None:
        return inputs, {"applied": False, "reason": why}, None
    cfg = state.config
    t_f = res.table["gps_time_s"].to_numpy()
    dd = res.table["ddot_ms"].to_numpy()
    ok = np.isfinite(dd)
    if ok.sum() < 2:
        return inputs, {"applied": False, "reason": "no airborne bending estimate"}, None
    ep = pass1.epochs
    lag = np.interp(inputs.gps.t_s, ep["gps_time_s"].to_numpy(), ep["gps_lag_s"].to_numpy())
    tf, ddf = t_f[ok], dd[ok]
    timing = bending_delay(inputs, table, tf, ddf, cfg, lag)
    delay = timing["delay_s"] if timing["used"] else lag
    # The boards' own view of the bending also says how much of the probe's reaches the
    # antennas, which the static span shape only approximates.
    gain = timing["gain"] if timing["used"] else 1.0
    t_imu = inputs.gps.t_s - delay
    d_probe = gain * np.interp(t_imu, tf, ddf, left=0.0, right=0.0)
    bend = gain * np.interp(t_imu, tf, res.table["d_m"].to_numpy()[ok], left=0.0, right=0.0)
    # No bending on the ground (the flexure filter runs in the air only).
    ground = (t_imu < tf[0]) | (t_imu > tf[-1])
    d_probe[ground] = 0.0
    bend[ground] = 0.0
    c_nb = _attitude_at(table, t_imu)
    tn = table["gps_time_s"].to_numpy()
    w_body = np.column_stack([np.interp(t_imu, tn, table[c].to_numpy())
                              for c in ("p_rads", "q_rads", "r_rads")])
    gps = copy.copy(inputs.gps)
    gps.vel_ned = inputs.gps.vel_ned.copy()
    removed = []
    for b, pos in enumerate((cfg.gps1_m, cfg.gps2_m)):
        v_ned = frames.mat_vec(c_nb, _bending_body(d_probe, pos, cfg, bend, w_body))
        gps.vel_ned[b] -= v_ned
        removed.append(float(np.sqrt(np.nanmean(v_ned[:, 2] ** 2))))
    out = copy.copy(inputs)
    out.gps = gps
    probe_shape = span_shape(cfg.probe_m[1], cfg.wing.semi_span_m)
    rep = {"applied": True, "timing": timing, "shape_ratio_antenna_to_probe":
           [span_shape(p[1], cfg.wing.semi_span_m) / probe_shape for p in (cfg.gps1_m,
                                                                             cfg.gps2_m)],
           "vertical_velocity_removed_rms_ms": removed, "bending_gain_applied": gain,
           "probe_tip_velocity_rms_ms": res.report["tip_velocity_rms_ms"]}
    log.info("antenna flex removed", extra={"flight": state.flight.flight_id,
                                             "removed_rms_ms": removed})
    k_load = res.report.get("k_load_m_per_g", 0.0) if cfg.wing.parked_droop else 0.0
    baseline = bent_baseline(res.table, cfg, k_load, state.flight.streams.get("adp"), gain)
    if baseline is not None:
        rep["parked_droop_m_per_g"] = k_load
        ep_t = inputs.gps.t_s
        change = np.linalg.norm(baseline(ep_t), axis=1) - np.linalg.norm(baseline(ep_t[:1]),
                                                                          axis=1)[0]
        rep["baseline_length_change_m"] = {"min": float(np.min(change)),
                                           "max": float(np.max(change))}
    return out, rep, baseline
