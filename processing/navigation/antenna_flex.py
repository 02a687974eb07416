"""The wing's bending at the GPS antennas, removed from the GPS velocities before filter 1's
second pass.

The antennas sit on the wing tips (spec: y = -9.0 and +9.0 m), so each board's velocity is
the tip's: the IMU's velocity plus the lever-arm term plus the bending velocity ``d' n``. On
a real wing the bending velocity is tenths of a metre per second at the 4 Hz mode and the
quasi-static bending follows the load factor; a receiver samples it at its 5 Hz epochs, so it
aliases into the vertical velocity filter 1 matches and, unremoved, reads as IMU error (a
pitch error of tenths of a degree, a vertical wind bias of tenths of a m/s).

The probe's accelerometers measure the bending (:mod:`processing.flexure`); after pass 1
the flexure filter runs on pass 1's navigation, and its tip velocity, carried from the
probe's span station to each antenna's by the static shape of a cantilever under a tip load
(``phi(xi) = xi^2 (3 - xi) / 2``, ``xi`` = span station / semi-span; both wings bend
alike under symmetric lift), is subtracted from each board's velocity at the epoch less
pass 1's GPS lag (the time on the IMU's axis at which the board's velocity holds).

Frames: the bending velocity is ``d' n`` in body axes with ``n`` the upward wing normal
(starboard ``(0, -sin G, -cos G)``, port ``(0, sin G, -cos G)`` for dihedral ``G``), turned to
NED with pass 1's attitude at that time.
"""

from __future__ import annotations

import copy
import logging

import numpy as np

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


def bent_baseline(flex_table, config):
    """The antenna baseline (gps2 - gps1, body axes, m) as the wing bends, as a function of
    time: each antenna moves by its share of the probe's bending along its wing's normal.

    Symmetric bending lifts both tips alike, so the baseline keeps its direction, but with
    dihedral the normals lean inboard and the baseline shortens by ``2 d sin G`` at the tips
    (11 cm for half a metre of bending): left out, that is over half an L1 cycle of double
    difference on a long-baseline satellite pair, enough to fail the ambiguities in turns.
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
        # No bending estimate on the ground: the baseline is the declared one there.
        dp = np.interp(t_s, t_ok, d_ok, left=0.0, right=0.0)
        return r0[None, :] + dp[:, None] * move[None, :]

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
    t_imu = inputs.gps.t_s - lag
    d_probe = np.interp(t_imu, t_f[ok], dd[ok], left=0.0, right=0.0)
    # No bending on the ground (the flexure filter runs in the air only).
    d_probe[(t_imu < t_f[ok][0]) | (t_imu > t_f[ok][-1])] = 0.0
    tn = table["gps_time_s"].to_numpy()
    euler = np.column_stack([np.interp(t_imu, tn, table[c].to_numpy())
                             for c in ("roll_rad", "pitch_rad")] +
                            [np.interp(t_imu, tn, np.unwrap(table["heading_rad"].to_numpy()))])
    c_nb = frames.euler_to_dcm(euler[:, 0], euler[:, 1], euler[:, 2])
    probe_shape = span_shape(cfg.probe_m[1], cfg.wing.semi_span_m)
    gps = copy.copy(inputs.gps)
    gps.vel_ned = inputs.gps.vel_ned.copy()
    removed = []
    for b, pos in enumerate((cfg.gps1_m, cfg.gps2_m)):
        scale = span_shape(pos[1], cfg.wing.semi_span_m) / probe_shape
        v_body = (scale * d_probe)[:, None] * wing_normal(pos[1], cfg.wing.dihedral_deg)
        v_ned = frames.mat_vec(c_nb, v_body)
        gps.vel_ned[b] -= v_ned
        removed.append(float(np.sqrt(np.nanmean(v_ned[:, 2] ** 2))))
    out = copy.copy(inputs)
    out.gps = gps
    rep = {"applied": True, "shape_ratio_antenna_to_probe":
           [span_shape(p[1], cfg.wing.semi_span_m) / probe_shape for p in (cfg.gps1_m,
                                                                             cfg.gps2_m)],
           "vertical_velocity_removed_rms_ms": removed,
           "probe_tip_velocity_rms_ms": res.report["tip_velocity_rms_ms"]}
    log.info("antenna flex removed", extra={"flight": state.flight.flight_id,
                                             "removed_rms_ms": removed})
    baseline = bent_baseline(res.table, cfg)
    if baseline is not None:
        ep_t = inputs.gps.t_s
        change = np.linalg.norm(baseline(ep_t), axis=1) - np.linalg.norm(baseline(ep_t[:1]),
                                                                          axis=1)[0]
        rep["baseline_length_change_m"] = {"min": float(np.min(change)),
                                           "max": float(np.max(change))}
    return out, rep, baseline
