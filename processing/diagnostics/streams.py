"""Residual streams of the flightmet chain, in the form the diagnostics test.

* ``gps_velocity`` — filter 1's velocity innovations (m/s, N/E/D) with their predicted std
  (the filter's own ``H P H' + R``), per GPS epoch.
* ``attitude_fix`` — filter 1's innovations of filter 2's attitude fixes (rad, roll and
  heading given pitch) with their predicted std.
* ``carrier_phase`` — filter 2's double-difference innovations (cycles) with predicted std.
* ``probe_accel`` — the flexure filter's accelerometer innovations (m/s^2), less their part
  along the bending's power (``without_vibration_power``).
* ``probe_rigid`` — the probe accelerometers' x and y minus a rigid wing's prediction from
  the IMU (m/s^2; ``BENT_PROBE_RIGID``: on the wing as the flexure product bends it), in
  0.1-2 Hz and less its part along the load factor: the probe's timing and lever arm, free
  of the air's turbulence and of the triad's and the tip's roll.
* ``wind`` — the wind's departure from a smooth wind (1 Hz block means of the 20 Hz wind
  minus a least-squares spline in time with knots every ``WIND_KNOT_S``): what the probe,
  its lever arm and its timing get wrong shows up there (a flow-angle offset moves with
  airspeed and heading, a time offset with the rate of attitude change), while the air's
  own slow changes are absorbed by the spline. The std is the residual's robust spread in
  the model the loop starts from, held fixed while candidates are probed, so the probes
  compare like with like.
* ``temperature`` — the housing-lag calibration residual (degC) on calibration segments.

Each stream carries the manoeuvre class of its samples, from the navigation solution.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.interpolate import make_lsq_spline
from scipy.signal import butter, sosfiltfilt

from processing.diagnostics.residual_tests import ResidualStream, classify_manoeuvres

WIND_KNOT_S = 300.0
WIND_BLOCK_S = 1.0
#: Band of the probe_rigid stream (Hz): the aircraft's own motion, below the wing's mode.
PROBE_RIGID_BAND_HZ = (0.1, 2.0)
#: probe_rigid less the flexure product's bending where flexure is modelled. Off: the
#: product's bending error reads as a fore-aft probe position (short flight, seed 475, the
#: probe declared right: -0.059 m nominal, -0.066 m mismatch, where the rigid-wing stream
#: less its load-factor part reads +0.004 and -0.010; docs/diagnostics.md).
BENT_PROBE_RIGID = False
#: the rigid-wing residual from the IMU's exact means over each probe window
#: (``FlexOptions.integral_means``) rather than interpolated ones. Off: with the simulator's
#: gust roll of the dihedral sign, both read the true probe position to 6 mm (short flight,
#: seed 475: -5.5 mm exact, -5.3 interpolated), and the interpolated means carry half the
#: noise: the ADP delay (40 ms, seeds 100-103) reads -0.1, +1.0, +1.2, +1.9 ms off
#: (RMS 1.2) against +3.4, +1.4, +1.5, -1.9 (RMS 2.3) with exact means and w' smoothed over
#: one more window (``integral_wdot_smoothed``); the probe lever arm -0.031, -0.037 m off
#: at -0.3 m (seeds 110, 111) and -0.032 at 0.5 m (seed 101) against -0.021, +0.084 and
#: -0.019. The exact means mattered while that roll had the anti-dihedral sign (-35 mm).
PROBE_RIGID_INTEGRAL_MEANS = False


def manoeuvre_context(nav: pd.DataFrame | None, t: np.ndarray) -> pd.DataFrame | None:
    """Manoeuvre class, bank and acceleration at times ``t`` from the navigation product."""
    if nav is None or not len(nav):
        return None
    tn = nav["gps_time_s"].to_numpy()
    roll = np.interp(t, tn, nav["roll_deg"].to_numpy())
    speed = np.hypot(nav["vn_ms"].to_numpy(), nav["ve_ms"].to_numpy())
    accel = np.gradient(speed, tn)
    # Smooth the along-track acceleration over ~2 s: it is a manoeuvre, not vibration.
    k = max(int(round(2.0 / max(np.median(np.diff(tn)), 1e-3))), 1)
    accel = np.convolve(accel, np.ones(k) / k, mode="same")
    acc = np.interp(t, tn, accel)
    vd = nav["vd_ms"].to_numpy()
    vz = np.interp(t, tn, vd)
    ctx = {"manoeuvre": classify_manoeuvres(roll, acc, -vz), "roll_deg": roll,
           "accel_along_ms2": acc,
           "accel_down_ms2": np.interp(t, tn, np.convolve(np.gradient(vd, tn), np.ones(k) / k,
                                                          mode="same"))}
    # Body rates for the residuals' correlation with the aircraft's own motion.
    for axis in "pqr":
        if f"{axis}_rads" in nav:
            ctx[f"{axis}_dps"] = np.degrees(np.interp(t, tn, nav[f"{axis}_rads"].to_numpy()))
    return pd.DataFrame(ctx)


def gps_velocity_stream(res: pd.DataFrame, nav: pd.DataFrame | None) -> ResidualStream:
    used = res["used"].to_numpy(bool) if "used" in res else np.ones(len(res), bool)
    r = res[used].reset_index(drop=True)
    t = r["gps_time_s"].to_numpy()
    vals = r[["innovation_n_ms", "innovation_e_ms", "innovation_d_ms"]].to_numpy()
    std = r[["predicted_std_n_ms", "predicted_std_e_ms", "predicted_std_d_ms"]].to_numpy()
    rate = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else 5.0
    return ResidualStream("gps_velocity", t, vals, std, ["n", "e", "d"],
                          manoeuvre_context(nav, t), rate_hz=rate)


def attitude_fix_stream(res: pd.DataFrame, nav: pd.DataFrame | None) -> ResidualStream | None:
    """Filter 1's innovations of filter 2's attitude fixes (roll, heading given pitch; rad).

    What the velocity matching makes of the attitude against what the carrier phase
    measures: an accelerometer triad skewed against the gyros tilts the one but not the
    other, most in turns, where the specific force leaves the vertical.
    """
    cols = ["fix_innovation_roll_rad", "fix_innovation_heading_rad"]
    if not all(c in res for c in cols):
        return None
    r = res[np.all(np.isfinite(res[cols].to_numpy()), axis=1)].reset_index(drop=True)
    if len(r) < 50:
        return None
    t = r["gps_time_s"].to_numpy()
    std = r[["fix_predicted_std_roll_rad", "fix_predicted_std_heading_rad"]].to_numpy()
    rate = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else 5.0
    return ResidualStream("attitude_fix", t, r[cols].to_numpy(), std, ["roll", "heading"],
                          manoeuvre_context(nav, t), rate_hz=rate)


def carrier_phase_stream(res: pd.DataFrame, nav: pd.DataFrame | None) -> ResidualStream:
    used = res["used"].to_numpy(bool) if "used" in res else np.ones(len(res), bool)
    r = res[used].reset_index(drop=True)
    # One row per (epoch, satellite pair): time keys must be unique for alignment.
    t = r["gps_time_s"].to_numpy() + 1e-3 * (r["prn"].to_numpy() % 100) / 100.0
    return ResidualStream("carrier_phase", t, r[["innovation_cycles"]].to_numpy(),
                          r[["predicted_std_cycles"]].to_numpy(), ["dd"],
                          manoeuvre_context(nav, r["gps_time_s"].to_numpy()), rate_hz=5.0)


def adp_stamp_shift_s(config) -> float:
    """The known ADP delay (s): probe samples are keyed by their bus stamps in the streams.

    The chain places probe samples at their sampling instant (stamp less the known delay);
    keying the residuals by the stamp keeps a probe of the delay sample-aligned with the
    run it is compared with.
    """
    known = config.known("adp_time_offset") if config is not None else None
    return float(known.get("ms", 0.0)) / 1e3 if known else 0.0


#: low-pass of the bending's power that the flexure innovations are taken less (Hz), and
#: whether they are (``vibration_power``); off, every strongly turbulent clean flight lists
#: probe_accel as biased in y (docs/diagnostics.md)
VIBRATION_POWER_HZ = 0.2
WITHOUT_VIBRATION_POWER = True


def vibration_power(flex: pd.DataFrame | None, t: np.ndarray) -> np.ndarray | None:
    """The flexure product's tip acceleration squared, low-passed at ``VIBRATION_POWER_HZ``
    ((m/s^2)^2), at the innovations' times ``t``; None without a product."""
    if flex is None or "d2dot_ms2" not in flex:
        return None
    tf = flex["gps_time_s"].to_numpy()
    d2 = flex["d2dot_ms2"].to_numpy()
    ok = np.isfinite(d2)
    if ok.sum() < 64:
        return None
    rate = 1.0 / float(np.median(np.diff(tf[ok])))
    sos = butter(2, VIBRATION_POWER_HZ, fs=rate, output="sos")
    power = sosfiltfilt(sos, d2[ok] ** 2)
    return np.interp(t, tf[ok], power)


def without_vibration_power(values: np.ndarray, std: np.ndarray,
                            power: np.ndarray) -> tuple[np.ndarray, list]:
    """``values`` (N, k) less each component's least-squares part along ``power`` (no
    intercept, weighted by ``std``^-2, so that the tests' normalised values lose it), and
    the coefficients ((m/s^2) per (m/s^2)^2).

    The probe triad rolls with the tip (gamma d) and so carries gamma d times the z force's
    d'' n_z, whose mean in vibration is gamma n_z E[d d'']. The flexure filter's d'' is a
    random walk: its one-step prediction holds d'' over the 25 ms step while the 4 Hz mode
    turns it, so the predicted product keeps less of that mean than the samples have, and
    the y innovations carry a bias that follows the bending's power: on the simulator's
    turbulent leg (mismatch seed 7) -0.0112 m/s^2 (-0.11 std), the truth's product less
    the prior's to the digit; -0.0126 (-0.08 std) on indep102. It is the filter's, no
    effect's: what follows the vibration's power is taken out before the tests.
    """
    out = values.copy()
    coefs = []
    for k in range(values.shape[1]):
        ok = np.isfinite(out[:, k]) & np.isfinite(power) & np.isfinite(std[:, k]) & \
            (std[:, k] > 0)
        z, x = out[ok, k] / std[ok, k], power[ok] / std[ok, k]
        den = float(np.dot(x, x))
        c = float(np.dot(z, x) / den) if den > 0 else 0.0
        out[ok, k] -= c * power[ok]
        coefs.append(c)
    return out, coefs


def probe_accel_stream(res: pd.DataFrame, nav: pd.DataFrame | None,
                       shift_s: float = 0.0, flex: pd.DataFrame | None = None
                       ) -> ResidualStream:
    """The flexure filter's innovations, less their part along the bending's power where
    the product is given (``without_vibration_power``)."""
    t_filter = res["gps_time_s"].to_numpy()
    t = t_filter + shift_s
    cols = [c for c in ("innovation_x", "innovation_y", "innovation_z") if c in res]
    stds = [c.replace("innovation_", "innovation_std_") for c in cols]
    values, std = res[cols].to_numpy(), res[stds].to_numpy()
    power = vibration_power(flex, t_filter) if WITHOUT_VIBRATION_POWER else None
    coefs = None
    if power is not None:
        values, coefs = without_vibration_power(values, std, power)
    out = ResidualStream("probe_accel", t, values, std,
                         [c[-1] for c in cols], manoeuvre_context(nav, t), rate_hz=40.0)
    if coefs is not None:
        out.meta["vibration_power_coef"] = coefs
    return out


def rigid_probe_residual(state, bent: bool = False
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Times (s, at the sampling instant), probe accelerometers minus what a rigid wing's
    probe would sense (Eq. 50, d = 0; m/s^2), and what a roll or pitch of the triad turns
    into x and y (m/s^2: the load factor less one times g, and the predicted force along
    the triad's z), or None without both triads.

    The IMU's force and rates are its interpolated means over each probe window, or its
    exact ones (``PROBE_RIGID_INTEGRAL_MEANS``): interpolated means lose 0.6-1.2 % of the
    angular acceleration at 0.1-2 Hz, which at the probe's 2.6 m aft of the IMU read as a
    probe 4 cm further forward while the simulator's gust roll had the anti-dihedral sign
    (short flight, seed 475: -0.082 m with the declared position right, -0.043 with exact
    means); with the dihedral sign they read alike (``PROBE_RIGID_INTEGRAL_MEANS``).

    ``bent``: minus what the probe senses on the wing as the flexure product bends it
    (``flexure.bent_probe_accel``) where wing flexure is modelled and the product exists.
    """
    from processing.flexure import (
        G0_MS2,
        FlexOptions,
        bent_probe_accel,
        flex_inputs,
        rigid_probe_accel,
    )

    if "adp_accel" not in state.flight.streams or "imu" not in state.flight.streams:
        return None
    inp = flex_inputs(state, FlexOptions(integral_means=PROBE_RIGID_INTEGRAL_MEANS,
                                         integral_wdot_smoothed=True))
    flex = state.products.get("flex") if bent and state.config.models("wing_flex") else None
    pred = bent_probe_accel(inp, flex) if flex is not None else rigid_probe_accel(inp, inp.r,
                                                                                 inp.v0)
    r = inp.z - pred
    mixing = np.column_stack([G0_MS2 * inp.dn, pred[:, 2]])
    return inp.t[inp.ok], r[inp.ok], mixing[inp.ok]


def rigid_probe_accel_stream(state, residual, std: np.ndarray | None = None,
                             name: str = "probe_accel", components: str = "xyz",
                             band_hz: tuple[float, float] | None = None
                             ) -> ResidualStream | None:
    """A stream of the rigid-wing probe residual (``rigid_probe_residual``).

    Both sides are inertial: the IMU's specific force and body rates carried to the probe
    head, against the probe's own triad. So what differs is the probe's timing and position
    (``adp_time_offset``: a delay of the ADP board's samples; ``probe_lever_arm``), and the
    wing's bending, not the air's turbulence. High-passed over 2 s, because a constant
    accelerometer bias is neither and the flexure filter estimates it separately. As
    ``probe_accel`` (x, y, z) it is the stream the flexure candidate is tested in when the
    model has no flexure; as ``probe_rigid`` (x, y: the bending lives in z) it carries the
    probe's timing and lever arm whatever the flexure model, in ``band_hz`` (zero-phase
    band-pass, then one sample per 0.1 s; above the band the two triads' noise dominates,
    and its derivative would inflate the sensitivity of a time shift) and less its part
    along what a roll of the triad mixes in (``_without_roll_mixing``).
    """

    if residual is None:
        return None
    t, r, mixing = residual
    n = 80  # 2 s at 40 Hz
    if t.size <= 2 * n:
        return None
    r = r[:, ["xyz".index(c) for c in components]]
    if band_hz is None:
        smooth = np.column_stack([np.convolve(r[:, j], np.ones(n) / n, mode="same")
                                  for j in range(r.shape[1])])
        r, t = (r - smooth)[n:-n], t[n:-n] + adp_stamp_shift_s(state.config)
    else:
        shifted = t + adp_stamp_shift_s(state.config)
        r, t_b = _band_limited(r, shifted, band_hz, n)
        r = _without_roll_mixing(r, _band_limited(mixing, shifted, band_hz, n)[0])
        t = t_b
    if std is None:
        std = np.maximum(1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0), 1e-3)
    context = manoeuvre_context(state.products.get("navigation"), t) if band_hz else None
    return ResidualStream(name, t, r, np.broadcast_to(std, r.shape).copy(),
                          list(components), context, rate_hz=40.0 if band_hz is None else 10.0,
                          meta={"std": np.asarray(std).tolist()})


def _without_roll_mixing(r: np.ndarray, mixing: np.ndarray) -> np.ndarray:
    """``r`` less its least-squares part along the columns of ``mixing`` (each component
    of ``r`` alone): the load factor and the predicted force along the triad's z.

    A roll of the probe triad against its declaration turns its z force into y, a pitch
    into x, and the tip's roll as the wing bends does so in proportion to the load factor.
    The bending filter estimates these, and none is the probe's timing or position. Left
    in, they read as a fore-aft position through the roll acceleration at the tip (8.4 m
    out, correlated with the yaw acceleration in turn entries): short flight, seed 475,
    -0.043 m on the nominal simulator with the probe declared right (+0.004 without the
    load factor), -0.074 m on its mismatch variant (-0.010); calibration flight, seed 110,
    mismatch with the triad's roll 0.69 deg off, a probe 0.3 m aft read -0.448 m with the
    load factor alone taken out and -0.282 with both. The probe's position and timing
    signatures keep their part orthogonal to these.
    """
    m = mixing[:, np.any(mixing != 0.0, axis=0)]
    if not m.size:
        return r
    coef, *_ = np.linalg.lstsq(m, r, rcond=None)
    return r - m @ coef


def _band_limited(r: np.ndarray, t_stamp: np.ndarray, band_hz, edge: int):
    """Zero-phase band-pass of 40 Hz samples, edges dropped, one sample per 0.1 s of stamps.

    Picking the first sample of each 0.1 s of bus stamps (not every fourth sample) keeps
    the same samples in runs that lose one at an edge, so probes compare sample by sample.
    """
    sos = butter(4, band_hz, btype="band", fs=40.0, output="sos")
    r = sosfiltfilt(sos, r - np.median(r, axis=0), axis=0)[edge:-edge]
    t_stamp = t_stamp[edge:-edge]
    _, first = np.unique(np.floor(t_stamp / 0.1 + 1e-6), return_index=True)
    return r[first], t_stamp[first]


def wind_residual(wind: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """1 Hz times and (u, v, w) departures from the smooth wind (see module docstring)."""
    good = ((wind["qc_flags"].to_numpy() & 0b111111) == 0) & np.all(
        np.isfinite(wind[["u_ms", "v_ms", "w_ms"]].to_numpy()), axis=1)
    w = wind[good]
    t = w["gps_time_s"].to_numpy()
    if t.size < 200:
        return np.zeros(0), np.zeros((0, 3))
    # Blocks on the absolute GPS-second grid, labelled by their middle: a probe that shifts
    # the air data's times keeps the same blocks, so its residuals compare sample by sample.
    block = np.floor(t / WIND_BLOCK_S).astype(np.int64)
    uniq, start, counts = np.unique(block, return_index=True, return_counts=True)
    full = counts >= 0.8 * np.median(counts)
    vals = w[["u_ms", "v_ms", "w_ms"]].to_numpy()
    means = np.add.reduceat(vals, start, axis=0) / counts[:, None]
    tb = (uniq + 0.5) * WIND_BLOCK_S
    tb, means = tb[full], means[full]
    if tb.size < 20:
        return np.zeros(0), np.zeros((0, 3))
    n_int = max(int((tb[-1] - tb[0]) // WIND_KNOT_S), 0)
    inner = np.linspace(tb[0], tb[-1], n_int + 2)[1:-1]
    k = 3
    knots = np.r_[[tb[0]] * (k + 1), inner, [tb[-1]] * (k + 1)]
    smooth = np.column_stack([make_lsq_spline(tb, means[:, j], knots, k)(tb) for j in range(2)]
                             + [np.zeros(tb.size)])
    return tb, means - smooth


def wind_stream(wind: pd.DataFrame, nav: pd.DataFrame | None,
                std: np.ndarray | None = None) -> ResidualStream:
    t, r = wind_residual(wind)
    if std is None:
        # Robust spread (MAD) of the departures, per component.
        std = 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0) if r.size else \
            np.ones(3)
    ctx = manoeuvre_context(nav, t)
    if ctx is not None:
        ctx["turbulence_w_ms"] = running_rms(r[:, 2], TURBULENCE_WINDOW_S / WIND_BLOCK_S) \
            if r.size else np.zeros(0)
    return ResidualStream("wind", t, r, np.broadcast_to(std, r.shape).copy(), ["u", "v", "w"],
                          ctx, rate_hz=1.0 / WIND_BLOCK_S,
                          meta={"std": np.asarray(std).tolist(),
                                "air_response": AIR_RESPONSE,
                                "still_air": {"column": "turbulence_w_ms",
                                              "below_ms": STILL_AIR_W_MS}})


def running_rms(x: np.ndarray, window: float) -> np.ndarray:
    """Centred RMS of ``x`` over ``window`` samples (fewer at the ends; the whole record
    when it is shorter than the window)."""
    k = min(max(int(round(window)), 1), max(x.size, 1))
    num = np.convolve(np.nan_to_num(x) ** 2, np.ones(k), mode="same")
    den = np.convolve(np.isfinite(x).astype(float), np.ones(k), mode="same")
    return np.sqrt(num / np.maximum(den, 1.0))


#: (component, motion column) -> sign of the correlation the air itself gives the wind with
#: the aircraft's motion: an updraft raises the angle of attack and the lift, so the
#: aircraft accelerates up (accel_down < 0) while w > 0. In turbulence the wind follows
#: this motion because the motion follows the air; a wind error proportional to the
#: vertical acceleration with that sign would look the same.
AIR_RESPONSE = {("w", "accel_down_ms2"): -1}
#: The air drives the aircraft's rates too (dihedral roll, weathercock pitch and yaw), with
#: signs and lags set by the aircraft's dynamics: the simulator's lateral gust goes with the
#: roll rate at r = -0.26 on a strong-turbulence leg (seed 612, the truth's wind as the
#: chain's), the independent generator's with the yaw rate and its updraft with the pitch
#: rate at +0.24 to +0.39. So a wind that follows a rate is tested in still air, where the air
#: cannot drive it (the classic check), and in turbulence it is stated, not listed: the
#: vertical wind's RMS departure over ``TURBULENCE_WINDOW_S`` (m/s) below which the air is
#: still. The default sky's free troposphere has 0.15 m/s gusts; the boundary layer 0.6.
STILL_AIR_W_MS = 0.2
TURBULENCE_WINDOW_S = 60.0


def temperature_level_stream(temp: pd.DataFrame, segments: list[dict],
                             std_c: float | None = None) -> ResidualStream | None:
    """Static temperature on constant-altitude legs minus a per-leg line in altitude.

    With the right recovery factor and lag correction the air's temperature on a level
    leg depends on nothing but the small altitude wander; what changes with airspeed is
    left here.
    """
    t = temp["gps_time_s"].to_numpy()
    ts = temp["static_temperature_c"].to_numpy()
    alt = temp["alt_m"].to_numpy()
    good = (temp["qc_flags"].to_numpy() & 0b111111) == 0
    parts_t, parts_r = [], []
    for seg in segments:
        sel = good & (t >= seg["start_s"]) & (t <= seg["end_s"]) & np.isfinite(ts)
        if sel.sum() < 100:
            continue
        a = np.column_stack([np.ones(sel.sum()), alt[sel] - alt[sel].mean()])
        coef, *_ = np.linalg.lstsq(a, ts[sel], rcond=None)
        # 1 s means: the correction's noise is band-limited to ~1 Hz anyway.
        tt, rr = t[sel], ts[sel] - a @ coef
        k = np.floor(tt - tt[0]).astype(np.int64)
        _, start, cnt = np.unique(k, return_index=True, return_counts=True)
        parts_t.append(np.add.reduceat(tt, start) / cnt)
        parts_r.append(np.add.reduceat(rr, start) / cnt)
    if not parts_t:
        return None
    tt, rr = np.concatenate(parts_t), np.concatenate(parts_r)[:, None]
    if std_c is None:
        std_c = max(float(1.4826 * np.median(np.abs(rr - np.median(rr)))), 1e-3)
    return ResidualStream("temperature_level", tt, rr, np.full(rr.shape, std_c), ["t"], None,
                          rate_hz=1.0, meta={"std": std_c})


def temperature_stream(res: pd.DataFrame, std_c: float | None = None) -> ResidualStream:
    t = res["gps_time_s"].to_numpy()
    r = res[["residual_c"]].to_numpy()
    if std_c is None:
        std_c = float(1.4826 * np.median(np.abs(r - np.median(r)))) if r.size else 0.01
        std_c = max(std_c, 1e-3)
    return ResidualStream("temperature", t, r, np.full(r.shape, std_c), ["t"], None,
                          rate_hz=20.0, meta={"std": std_c})


#: the stage whose result each residual stream tests (probe_accel: see chain_streams)
STREAM_STAGE = {"gps_velocity": "navigation", "attitude_fix": "navigation",
                "carrier_phase": "navigation", "probe_rigid": "navigation",
                "probe_accel": "navigation", "wind": "wind", "temperature": "temperature",
                "temperature_level": "temperature"}


def degraded_streams(state, streams: dict[str, ResidualStream]) -> dict[str, str]:
    """Streams whose stage is degraded or failed (``report["stages"]``), with the reason.

    Their residuals show the stage's trouble, not missing physics: the loop neither tests
    candidates in them nor lists them as unexplained structure.
    """
    health = state.report.get("stages", {})
    out = {}
    for name, st in streams.items():
        stage = st.meta.get("stage", STREAM_STAGE.get(name))
        h = health.get(stage)
        if not h or h.get("status") not in ("degraded", "failed"):
            continue
        # A wind that fell back to the rigid wing is a sound product (the flexure stage's
        # trouble is reported with that stage): only the wind's own failures count here.
        own = [r for r in h.get("reasons", []) if "rigid-wing wind" not in r]
        if h["status"] == "failed" or own:
            out[name] = f"{stage} stage {h['status']} ({'; '.join(own or h['reasons'])})"
    return out


def chain_streams(state, fixed_std: dict | None = None) -> dict[str, ResidualStream]:
    """Every residual stream a processed FlightState offers."""
    fixed_std = fixed_std or {}
    nav = state.products.get("navigation")
    out = {}
    res = state.residuals
    if "filter1_innovations" in res and len(res["filter1_innovations"]):
        out["gps_velocity"] = gps_velocity_stream(res["filter1_innovations"], nav)
        fix = attitude_fix_stream(res["filter1_innovations"], nav)
        if fix is not None:
            out["attitude_fix"] = fix
    if "filter2_innovations" in res and len(res["filter2_innovations"]):
        out["carrier_phase"] = carrier_phase_stream(res["filter2_innovations"], nav)
    if "flex_innovations" in res and len(res["flex_innovations"]):
        out["probe_accel"] = probe_accel_stream(res["flex_innovations"], nav,
                                                adp_stamp_shift_s(state.config),
                                                state.products.get("flex"))
        out["probe_accel"].meta["stage"] = "flexure"
    rigid = rigid_probe_residual(state)
    if "probe_accel" not in out and not state.config.models("wing_flex"):
        pa = rigid_probe_accel_stream(state, rigid, fixed_std.get("probe_accel"))
        if pa is not None:
            out["probe_accel"] = pa
    bent = rigid_probe_residual(state, bent=True) if BENT_PROBE_RIGID and \
        state.config.models("wing_flex") and "flex" in state.products else rigid
    pr = rigid_probe_accel_stream(state, bent, fixed_std.get("probe_rigid"), "probe_rigid",
                                  "xy", PROBE_RIGID_BAND_HZ)
    if pr is not None:
        if state.config.models("wing_flex"):
            # What the bending estimate misses of the tip's roll under the load factor is
            # modelled physics, not unexplained structure.
            pr.meta["expected_motion"] = ["accel_down_ms2"]
        out["probe_rigid"] = pr
    if "wind" in state.products:
        ws = wind_stream(state.products["wind"], nav, fixed_std.get("wind"))
        if ws.values.size:
            out["wind"] = ws
    segments = state.report.get("temperature", {}).get("calibration_segments") or []
    if "temperature" in state.products and segments:
        tl = temperature_level_stream(state.products["temperature"], segments,
                                      fixed_std.get("temperature_level"))
        if tl is not None:
            out["temperature_level"] = tl
    if "temperature_calibration" in res and len(res["temperature_calibration"]):
        out["temperature"] = temperature_stream(res["temperature_calibration"],
                                                fixed_std.get("temperature"))
    return out
