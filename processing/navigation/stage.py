"""The navigation stage of the chain: filter 1, filter 2's attitude fixes, the smoother.

Order (design brief, "The chain"):

1. filter 1, forward, from the ingested IMU and GPS streams (pass 1);
2. filter 2 on the carrier phase, with pass 1's 5 Hz attitude and covariances as its prior
   (skipped, with a note in the report, when its module or the phase streams are missing,
   or when ``state.products['attitude_fix']`` is already there, which is then used as is);
   its verdict (phase sign, fix count, NIS) goes to ``report['stages']['filter2']``;
3. filter 1 again with the valid fixes as roll and heading measurements (pass 2:
   "fine-tune filter 1 in steady flight"), and with the wing's bending at the antennas
   removed from the GPS velocities (:mod:`processing.navigation.antenna_flex`, from the
   flexure filter run on pass 1; ``Filter1Options.antenna_flex_correction``);
4. the RTS smoother over the last pass.

Writes ``state.products['navigation']`` (40 Hz, spec/interface.md columns plus ``p_rads
q_rads r_rads`` = bias-corrected body rate w_nb at the sample time, ``wdot_x_rads2
wdot_y_rads2 wdot_z_rads2`` its derivative, the per-sample gyro/accelerometer bias estimates
and GPS lag; ``alt_m`` is the ellipsoidal (WGS-84) height of the IMU, not of an antenna and
not above the geoid), ``state.residuals['filter1_innovations']`` (forward-pass innovations,
``filter1.innovation_table``) and ``state.report['navigation']``.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging

import numpy as np

from processing import stage_health
from processing.inertial_samples import inertial_stream
from processing.navigation.antenna_flex import remove_antenna_flex
from processing.navigation.clock_offset import on_imu_axis, phase_time_offset
from processing.navigation.filter1 import Filter1Options, Filter1Result, run_filter1
from processing.navigation.imu_calibration import apply_known_imu_errors
from processing.navigation.inputs import build_inputs
from processing.navigation.smoother import smooth

log = logging.getLogger(__name__)

#: filter 2 is run again while the clock offset still moves by more than this (s)
CLOCK_TOLERANCE_S = 0.0005
#: at most this many clock-offset estimates (filter 2 runs) per flight
CLOCK_ITERATIONS = 4

PRODUCT_COLUMNS = ("gps_time_s", "lat_deg", "lon_deg", "alt_m", "vn_ms", "ve_ms", "vd_ms",
                   "roll_deg", "pitch_deg", "heading_deg", "p_rads", "q_rads", "r_rads",
                   "wdot_x_rads2", "wdot_y_rads2", "wdot_z_rads2", "gyro_bias_x_rads",
                   "gyro_bias_y_rads", "gyro_bias_z_rads", "accel_bias_x_ms2",
                   "accel_bias_y_ms2", "accel_bias_z_ms2", "gps_lag_s")


def _filter2(state, pass1: Filter1Result, baseline_at=None):
    """Filter 2's attitude fixes with pass 1 as prior, or (None, reason); ``baseline_at``:
    the baseline as the wing bends (``antenna_flex.bent_baseline``), or the declared one."""
    try:
        mod = importlib.import_module("processing.navigation.filter2")
    except ImportError as exc:
        return None, f"filter 2 not available ({exc}); filter 1 ran without attitude fixes"
    run_filter2 = getattr(mod, "run_filter2", None)
    if run_filter2 is None:
        return None, "processing.navigation.filter2 has no run_filter2; filter 2 skipped"
    streams = state.flight.streams
    ph1, ph2 = streams.get("gps1_phase"), streams.get("gps2_phase")
    if ph1 is None or ph2 is None or not len(ph1) or not len(ph2):
        return None, "no carrier-phase streams for both boards; filter 2 skipped"
    cfg = state.config
    baseline = np.asarray(cfg.gps2_m, float) - np.asarray(cfg.gps1_m, float)
    res = run_filter2(ph1, ph2, pass1.epochs, baseline, cfg, rates=pass1.table,
                      baseline_body_at=baseline_at)
    return res, None


def _antenna_flex(state, inputs, pass1, opts: Filter1Options):
    """Pass 2's GPS velocities with the antennas' bending velocity removed (when on)."""
    if not opts.antenna_flex_correction:
        return inputs, {"applied": False, "reason": "switched off"}, None
    return remove_antenna_flex(state, inputs, pass1)


def _after_antenna_flex(opts: Filter1Options, rep: dict) -> Filter1Options:
    """Pass 2's vertical flex allowance: what the removal leaves, not the whole bending.

    The flexure filter's tip velocity is good to about a tenth of its RMS, so a fifth of the
    vertical velocity removed (at least the 2 cm/s floor) stands for what remains.
    """
    if not rep.get("applied"):
        return opts
    left = max(0.2 * max(rep["vertical_velocity_removed_rms_ms"]), opts.vel_sigma_floor_ms)
    rep["pass2_flex_vertical_sigma_ms"] = left
    return dataclasses.replace(opts, flex_vertical_sigma_ms=min(left,
                                                                opts.flex_vertical_sigma_ms))


def _clock_offset(state, f2, pass1, baseline_at=None) -> tuple[dict, object, object]:
    """The IMU axis less GPS time from the attitude fixes against pass 1 smoothed; the fixes
    as pass 2 should see them (their values at the IMU axis's epoch instants) and the filter
    2 run they came from (``[clock] align_to_carrier_phase``;
    :mod:`processing.navigation.clock_offset`).

    Filter 2 propagates its attitude between epochs with pass 1's rates, so its fixes lean
    towards the IMU's axis and a first estimate falls short of the offset (by a fifth on the
    independent flights). Filter 2 therefore runs again on pass 1 moved by the offset found
    so far, until what is left is below ``CLOCK_TOLERANCE_S`` (at most
    ``CLOCK_ITERATIONS`` runs); the fixes of the last run stand on GPS time.
    """
    cfg = state.config
    fixes = f2.attitude_fix
    if not cfg.align_to_carrier_phase:
        return {"applied": False, "reason": "switched off ([clock] align_to_carrier_phase)"}, \
            fixes, f2
    table = smooth(pass1).table
    clock = phase_time_offset(fixes, table)
    total, steps = 0.0, []
    while clock["applied"] and len(steps) < CLOCK_ITERATIONS:
        total += clock["delta_s"]
        steps.append(clock["delta_s"])
        if abs(clock["delta_s"]) < CLOCK_TOLERANCE_S:
            break
        moved = dataclasses.replace(
            pass1, epochs=pass1.epochs.assign(gps_time_s=pass1.epochs["gps_time_s"] - total),
            table=pass1.table.assign(gps_time_s=pass1.table["gps_time_s"] - total))
        again, _ = _filter2(state, moved, baseline_at)
        if again is None or again.health.status != "ok":
            break
        f2, fixes = again, again.attitude_fix
        clock = phase_time_offset(fixes, table.assign(gps_time_s=table["gps_time_s"] - total))
        clock["applied"] = clock["applied"] or abs(clock.get("delta_s", 0.0)) < CLOCK_TOLERANCE_S
    if not steps:
        return clock, fixes, f2
    clock.update(delta_s=total, applied=True, iterations_s=steps,
                 delta_first_estimate_s=steps[0])
    return clock, on_imu_axis(fixes, table, total), f2


def _done(state, fraction: float) -> None:
    """Tell the pipeline how far through navigation the flight is (for job progress)."""
    if getattr(state, "stage_progress", None) is not None:
        state.stage_progress(fraction)


def run_navigation(state, options: Filter1Options | None = None,
                   use_filter2: bool = True) -> tuple[Filter1Result, Filter1Result, dict]:
    """Passes 1-4 on a FlightState; returns (final forward pass, smoothed, notes)."""
    cfg = state.config
    opts = options or Filter1Options.from_config(cfg)
    streams = dict(state.flight.streams)
    if "imu" in streams:
        # Known IMU errors of the configuration (tables instead of true/false) are removed
        # from the measurements before the filter sees them.
        streams["imu"] = apply_known_imu_errors(
            inertial_stream(streams, "imu", cfg.inertial_samples), cfg)
    inputs = build_inputs(streams, cfg)
    fixes = state.products.get("attitude_fix")
    notes: dict = {}
    final = None
    if fixes is None and use_filter2:
        pass1 = run_filter1(inputs, cfg, None, opts)
        inputs, notes["antenna_flex"], baseline_at = _antenna_flex(state, inputs, pass1, opts)
        opts = _after_antenna_flex(opts, notes["antenna_flex"])
        _done(state, 0.3)
        f2, why = _filter2(state, pass1, baseline_at)
        if f2 is not None and f2.health.status == "ok":
            notes["clock"], aligned, f2 = _clock_offset(state, f2, pass1, baseline_at)
        _done(state, 0.5)
        if f2 is None:
            notes["filter2"] = why
            stage_health.skipped(state.report, "filter2", why)
            final = pass1
        else:
            stage_health.record(state.report, "filter2", f2.health)
            fixes = aligned if "clock" in notes else f2.attitude_fix
            state.products["attitude_fix"] = f2.attitude_fix
            if f2.health.status != "ok":
                # Fixes of a filter that fails its own checks are not trusted: pass 2 runs
                # on filter 1 alone (the attitude_fix product stays, for inspection).
                notes["filter2_fallback"] = ("filter 1 without attitude fixes: filter 2 "
                                             + f2.health.status + " ("
                                             + "; ".join(f2.health.reasons) + ")")
                fixes = None
            if getattr(f2, "innovations", None) is not None:
                state.residuals["filter2_innovations"] = f2.innovations
            notes["filter2"] = "ran on pass 1's attitude"
            notes["filter2_report"] = f2.report
            notes["pass1_innovation_rms_ms"] = pass1.report.get("innovation_rms_ms")
            # Pass 1's stores (transition matrices, covariances) are not needed again: free
            # them before pass 2 builds its own, which halves the stage's peak memory.
            del pass1, f2
    elif fixes is not None:
        notes["filter2"] = "attitude_fix product given; used as is"
    else:
        notes["filter2"] = "not requested"
    if final is None:
        final = run_filter1(inputs, cfg, fixes, opts)
    if "filter2_fallback" in notes:
        final.report["filter2_fallback"] = notes["filter2_fallback"]
    _done(state, 0.8)
    smoothed = smooth(final)
    if notes.get("clock", {}).get("applied"):
        # What pass 2 leaves between its attitude and the fixes moved to the IMU's axis.
        notes["clock"]["residual_delta_s"] = phase_time_offset(fixes, smoothed.table).get(
            "delta_s")
    return final, smoothed, notes


def navigation_stage(state, name: str = "navigation") -> None:
    """Chain stage: ``products['navigation']``, ``residuals['filter1_innovations']``,
    ``report['navigation']`` (module docstring)."""
    forward, smoothed, notes = run_navigation(state)
    table = smoothed.table
    state.products["navigation"] = table[list(PRODUCT_COLUMNS)].reset_index(drop=True)
    state.residuals["filter1_innovations"] = forward.innovations.reset_index(drop=True)
    rep = dict(forward.report)
    rep.update({k: v for k, v in smoothed.report.items() if k.startswith("smoothed")})
    rep["alt_m"] = "ellipsoidal (WGS-84) height of the IMU"
    rep["rows"] = int(len(table))
    rep.update(notes)
    state.report["navigation"] = rep
    health = filter1_health(forward, rep, Filter1Options.from_config(state.config))
    if "filter2_fallback" in notes:
        health.degrade(notes["filter2_fallback"])
    stage_health.record(state.report, name, health)
    log.info("navigation done", extra={"flight": state.flight.flight_id,
                                       "epochs": rep.get("epochs"), "status": health.status})


#: What an IMU of this class and a GPS receiver can do; beyond it filter 1 has diverged.
PLAUSIBLE = {"gyro_bias_deg_h": 1000.0, "accel_bias_mg": 50.0, "gps_lag_ms": (-50.0, 300.0),
             "rejected_fraction": 0.2, "nis_per_dof": 10.0}


def filter1_health(forward: Filter1Result, rep: dict,
                   opts: Filter1Options | None = None) -> stage_health.StageHealth:
    """Filter 1's verdict on its last forward pass: diverged when the windowed NIS of the
    velocity matching (30 s windows) has a median over 10 per degree of freedom, or the
    sensor-model states leave what the hardware can do. An unmodelled effect makes the
    innovations larger and gates epochs out without the filter diverging: that is the closed
    loop's to find, so a large gated share is a warning, not a degradation. The sensor
    limits are ten times the IMU grade's bias priors (``[imu]``), at least the reference's
    1000 deg/h and 50 mg: a UAV's MEMS triad may sit tens of mg off."""
    opts = opts or Filter1Options()
    limits = {"gyro_bias_deg_h": max(PLAUSIBLE["gyro_bias_deg_h"],
                                     10.0 * opts.gyro_bias_sigma_deg_h),
              "accel_bias_mg": max(PLAUSIBLE["accel_bias_mg"], 10.0 * opts.accel_bias_sigma_mg)}
    h = stage_health.StageHealth()
    inn = forward.innovations
    if len(inn) and "nis" in inn:
        used = inn["used"].to_numpy() if "used" in inn else np.ones(len(inn), bool)
        ratio = (inn["nis"] / inn["nis_dof"].clip(lower=1)).to_numpy()
        chk = stage_health.windowed_nis(np.where(used, ratio, np.nan), 1, 150)
        h.checks["nis_per_dof"] = chk
        if chk["windows"] and chk["median_mean"] > PLAUSIBLE["nis_per_dof"]:
            h.degrade(f"GPS velocity innovations inconsistent (median windowed NIS per "
                      f"degree of freedom {chk['median_mean']:.1f})")
    epochs = max(int(rep.get("epochs", 0)), 1)
    rejected = rep.get("epochs_rejected_gate", 0) / epochs
    h.checks["rejected_fraction"] = {"value": rejected, "limit": PLAUSIBLE["rejected_fraction"]}
    if rejected > PLAUSIBLE["rejected_fraction"]:
        h.warn(f"{100 * rejected:.0f} % of GPS velocity epochs gated out: an effect the "
               "model lacks (see the closed loop), or GPS velocities worse than reported")
    for key in ("gyro_bias_deg_h", "accel_bias_mg"):
        worst = float(np.max(np.abs(rep.get(key, [0.0])))) if rep.get(key) else 0.0
        h.checks[key] = {"value": worst, "limit": limits[key]}
        if not np.isfinite(worst) or worst > limits[key]:
            h.degrade(f"{key} {worst:.3g} beyond {limits[key]:g}")
    lag = rep.get("gps_lag_ms", {}).get("mean")
    lo, hi = PLAUSIBLE["gps_lag_ms"]
    if lag is not None:
        h.checks["gps_lag_ms"] = {"value": float(lag), "range": [lo, hi]}
        if not lo <= lag <= hi:
            h.degrade(f"GPS lag {lag:.0f} ms outside {lo:g}..{hi:g} ms")
    return h
