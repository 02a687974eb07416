"""The temperature stage: ``temperature.parquet`` from the ingested ADP stream.

Per sample of the 20 Hz ADP stream (Foster & Chan 2012, section 6):

1. moist-air c_p, R and gamma from the probe's RH at the thermistor temperature (the RH
   sensor shares the housing) and the static pressure (``airdata.moist_air_from_rh``);
2. ``static_temperature_uncorrected_c``: the thermistor with the dynamic heating removed,
   ``T_s = T_m - r V^2 / (2 c_p)``, V the TAS from impact and static pressure with the
   temperature iteration of section 6 (``airdata.tas_with_temperature_iteration``);
3. ``static_temperature_c``: the thermistor deconvolved first (sensor + housing, Eqs. 59-69,
   ``lag.deconvolve_series``: the lag acts on the recovery temperature the housing sees),
   then the same heating removal and TAS iteration on the lag-free recovery temperature.

Switches (``AircraftConfig.models``): ``housing_lag`` off -> no lag correction, the product
equals the uncorrected one; ``recovery_factor`` off -> the nominal 0.70 instead of
``[temperature].recovery``. lambda_e / alpha_housing absent from the configuration are
estimated from this flight's calibration segments (``calibration``); when the flight has
none, the paper's values are used and flagged.

``qc_flags`` (uint32 bitmask):

====  =====  ===================================================================
bit   value  meaning
====  =====  ===================================================================
0     1      ADP status not valid (status bit 0 clear): temperatures NaN
1     2      probe reports icing (status bit 2): values kept, not trustworthy
2     4      TAS below ``min_tas_ms`` (ground, taxi): poor ventilation, the response
             model and the recovery factor do not hold
3     8      thermistor, pressure or time missing: temperatures NaN
4     16     within the enclosure settling time (3 (1 - alpha)/lambda_e, about 120 s)
             after a block start (record start or a gap longer than ``max_gap_s``):
             the steady-state initial enclosure temperature is still felt
5     32     within the low-pass edge time (3/cut-off) of a block start or end
6     64     lag parameters estimated from this flight (not configured)
7     128    lag parameters neither configured nor estimable: paper values used
8     256    no lag correction (``housing_lag`` not modelled)
9     512    nominal recovery 0.70 used (``recovery_factor`` not modelled)
10    1024   ADP heater on (status bit 1): informational
11    2048   implausible: static temperature outside -90..+60 degC or pressure outside
             100..1100 hPa (a value outside the troposphere's physics is never good data)
====  =====  ===================================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from processing import stage_health
from processing.airdata import (
    CP_DRY_J_KG_K,
    GAMMA_DRY,
    KELVIN,
    R_DRY_J_KG_K,
    RECOVERY_AIMMS,
    moist_air_from_rh,
    tas_with_temperature_iteration,
)
from processing.config import AircraftConfig
from processing.stage_health import StageHealth
from processing.temperature.calibration import (
    CalibrationFit,
    calibration_residuals,
    find_calibration_segments,
    find_profile_segments,
    fit_housing_lag,
)
from processing.temperature.lag import (
    DEFAULT_CUTOFF_HZ,
    DEFAULT_ORDER,
    PAPER_ALPHA,
    PAPER_LAMBDA_E,
    THERMISTOR_STEP_C,
    LagParameters,
    band_edge_hz,
    deconvolve_series,
    edge_time_s,
    noise_gain,
    settling_time_s,
)

QC_ADP_INVALID = 1 << 0
QC_ICED = 1 << 1
QC_LOW_TAS = 1 << 2
QC_MISSING = 1 << 3
QC_SETTLING = 1 << 4
QC_FILTER_EDGE = 1 << 5
QC_PARAMS_ESTIMATED = 1 << 6
QC_PARAMS_DEFAULT = 1 << 7
QC_NO_LAG_CORRECTION = 1 << 8
QC_NOMINAL_RECOVERY = 1 << 9
QC_HEATER = 1 << 10
QC_IMPLAUSIBLE = 1 << 11
#: Physical limits of the product (degC, hPa).
PLAUSIBLE_T_C = (-90.0, 60.0)
PLAUSIBLE_P_HPA = (100.0, 1100.0)
QC_BITS = {
    "adp_invalid": QC_ADP_INVALID, "iced": QC_ICED, "low_tas": QC_LOW_TAS,
    "missing_input": QC_MISSING, "enclosure_settling": QC_SETTLING,
    "filter_edge": QC_FILTER_EDGE, "lag_parameters_estimated": QC_PARAMS_ESTIMATED,
    "lag_parameters_default": QC_PARAMS_DEFAULT, "no_lag_correction": QC_NO_LAG_CORRECTION,
    "nominal_recovery": QC_NOMINAL_RECOVERY, "heater_on": QC_HEATER,
    "implausible": QC_IMPLAUSIBLE,
}
#: Flags that make a sample unfit for statistics (radiosonde comparison, calibration).
QC_BAD = QC_ADP_INVALID | QC_ICED | QC_LOW_TAS | QC_MISSING | QC_IMPLAUSIBLE

STATUS_VALID = 0x01
STATUS_HEATER = 0x02
STATUS_ICED = 0x04

PRODUCT_COLUMNS = ("gps_time_s", "static_temperature_c", "static_temperature_uncorrected_c",
                   "pressure_hpa", "rh_pct", "alt_m", "qc_flags")


@dataclass
class TemperatureOptions:
    """Design parameters of the stage (not aircraft properties)."""

    cutoff_hz: float | None = DEFAULT_CUTOFF_HZ
    order: int = DEFAULT_ORDER
    max_gap_s: float = 1.0
    min_tas_ms: float = 30.0
    settle_factor: float = 3.0
    method: str = "robust"
    #: the calibration residuals' T_0 + eta V^2 / (2 c_p) fits eta (what is left is the lag)
    fit_eta: bool = True
    #: the housing fit fits eta beside lambda_e and alpha (the paper's choice) also where
    #: the configuration declares the recovery factor, instead of holding it there
    housing_fit_eta: bool = False
    #: the housing fit also uses the climbs and descents through the same heights (their
    #: hysteresis: ``calibration.find_profile_segments``); False: the level segments only
    housing_fit_profiles: bool = True
    #: the housing fit gives each level segment a temperature drift in time beside its T_0
    #: and lapse (``calibration._segment_columns``). Off by default: on seven mismatch
    #: calibration flights it took the recovery factor's RMS error from 0.0066 to 0.0052 and
    #: lambda_e's from 4.9 to 3.2 %, but on indep101 (another generator; its air's linear
    #: trend is 0.28 K over the 20-minute leg, with 0.16 K of scatter) lambda_e went from
    #: +9 % to -23 % and the temperature error from 0.056 to 0.062 degC
    housing_fit_drift: bool = False
    alt_tolerance_m: float = 25.0
    min_speed_change_ms: float = 15.0
    segment_settle_s: float = 200.0


@dataclass
class TemperatureResult:
    """The product table, the calibration residual table and the report section."""

    product: pd.DataFrame
    calibration_residuals: pd.DataFrame
    report: dict


def pressure_altitude_m(static_pa) -> np.ndarray:
    """ICAO standard-atmosphere pressure altitude (m), for level detection without heights."""
    return 44330.77 * (1.0 - (np.asarray(static_pa, dtype=float) / 101325.0) ** 0.190263)


def _air_state(q_pa, p_pa, t_k, rh_pct, recovery, rh_reference: str = "static"):
    """Moist constants from RH, then the section-6 TAS iteration.

    The RH refers to the static temperature (``rh_reference = "static"``: the constants are
    taken once at the sensor temperature, then again at the static temperature that gives)
    or to the sensor's (``"sensor"``). Read at the sensor's 3-4 degC of dynamic heating, an
    ambient RH puts a quarter more vapour into c_p than the air holds, which the recovery
    factor's estimate then takes up (+0.0036 at 0.78 on the calibration flight).
    """
    rh = np.where(np.isfinite(np.asarray(rh_pct, dtype=float)), rh_pct, 0.0)

    def solve(t_rh_k):
        air = moist_air_from_rh(rh, t_rh_k, p_pa)
        cp = np.where(np.isfinite(air.cp_j_kg_k), air.cp_j_kg_k, CP_DRY_J_KG_K)
        gamma = np.where(np.isfinite(air.gamma), air.gamma, GAMMA_DRY)
        r = np.where(np.isfinite(air.r_j_kg_k), air.r_j_kg_k, R_DRY_J_KG_K)
        return tas_with_temperature_iteration(q_pa, p_pa, t_k, recovery, cp, gamma, r), cp

    sol, cp = solve(t_k)
    if rh_reference == "static":
        sol, cp = solve(np.where(np.isfinite(sol.static_temperature_k),
                                 sol.static_temperature_k, t_k))
    return sol, cp


def recovery_in_use(config: AircraftConfig) -> tuple[float, str]:
    """The recovery factor the stage removes the dynamic heating with, and its source:
    the configured one where ``recovery_factor`` is modelled, else the nominal 0.70."""
    if config.models("recovery_factor"):
        return float(config.temperature.recovery), "configured"
    return RECOVERY_AIMMS, "nominal"


def _lag_parameters(config, time_s, therm_c, tas_ms, cp, alt_m, options):
    """(LagParameters, sources per parameter, fit or None, note) for this flight."""
    tc = config.temperature
    known = {"lambda_e": tc.lambda_e, "alpha": tc.alpha_housing}
    sources = {k: "configured" for k, v in known.items() if v is not None}
    if len(sources) == 2:
        return LagParameters(tc.lambda_s, tc.lambda_e, tc.alpha_housing), sources, None, None
    segments = find_calibration_segments(
        time_s, alt_m, tas_ms, options.alt_tolerance_m, options.min_speed_change_ms,
        options.segment_settle_s)
    fixed = {k: v for k, v in known.items() if v is not None}
    # The heating efficiency of Eq. 78 is the recovery factor: one the configuration declares
    # is held (fitted beside lambda_e and alpha it takes up part of the lag on a leg with few
    # speed changes: indep101, eta 0.61 for 0.70, temperature error 0.23 degC; held, 0.11);
    # with the recovery factor not modelled the nominal 0.70 is no knowledge, and eta is
    # fitted so that the lag constants do not take up a recovery error.
    recovery, source = recovery_in_use(config)
    fit_eta = options.housing_fit_eta or source != "configured"
    profiles = (find_profile_segments(time_s, alt_m)
                if options.housing_fit_profiles and alt_m is not None and segments else None)
    try:
        fit = fit_housing_lag(time_s, therm_c, tas_ms, cp, segments, tc.lambda_s,
                              options.method, fit_eta, recovery,
                              options.cutoff_hz, options.order, options.max_gap_s, fixed,
                              alt_m=alt_m, profiles=profiles, drift=options.housing_fit_drift)
    except ValueError as exc:
        values = {"lambda_e": PAPER_LAMBDA_E, "alpha": PAPER_ALPHA, **fixed}
        sources.update({k: "default" for k in known if k not in fixed})
        params = LagParameters(tc.lambda_s, values["lambda_e"], values["alpha"])
        return params, sources, None, f"estimation not possible ({exc}); paper values used"
    sources.update({k: "estimated" for k in known if k not in fixed})
    note = None if fit.converged else f"{options.method} solver did not converge; last iterate used"
    return LagParameters(tc.lambda_s, fit.lambda_e, fit.alpha), sources, fit, note


def _interp_alt(time_s, alt_time_s, alt_m) -> np.ndarray:
    """Heights at the ADP times (NaN outside the height record)."""
    if alt_time_s is None or alt_m is None:
        return np.full(np.shape(time_s), np.nan)
    at = np.asarray(alt_time_s, dtype=float)
    ah = np.asarray(alt_m, dtype=float)
    ok = np.isfinite(at) & np.isfinite(ah)
    order = np.argsort(at[ok])
    if order.size < 2:
        return np.full(np.shape(time_s), np.nan)
    return np.interp(time_s, at[ok][order], ah[ok][order], left=np.nan, right=np.nan)


def _noise_report(dt_s, params, options) -> dict:
    gain = noise_gain(dt_s, params, options.cutoff_hz, options.order)
    inputs = {"quantisation_of_0.005_step": THERMISTOR_STEP_C / np.sqrt(12.0),
              "white_0.005": 0.005, "white_0.01": 0.01, "white_0.02": 0.02}
    return {"gain": gain, "input_rms_c": inputs,
            "output_rms_c": {k: gain * v for k, v in inputs.items()}}


@dataclass
class _Record:
    """The ADP record prepared for the stage and for calibration fits (one time base)."""

    t: np.ndarray  # GPS s, sampling instants
    q: np.ndarray  # Pa
    p: np.ndarray  # Pa
    rh: np.ndarray  # %
    therm_c: np.ndarray  # thermistor, NaN where invalid or missing
    flags: np.ndarray  # QC bits so far
    missing: np.ndarray
    recovery: float
    recovery_source: str
    sol_u: Any  # air state from the uncorrected thermistor
    cp: np.ndarray  # J/kg/K
    alt: np.ndarray  # m, the height record at the ADP times
    level_alt: np.ndarray  # m, what calibration segments are found on
    tas_cal: np.ndarray  # m/s, NaN where a sample is unfit for calibration


def _prepared_record(adp: pd.DataFrame, config: AircraftConfig, alt_time_s, alt_m,
                     options: TemperatureOptions) -> _Record:
    """Sampling instants, QC bits, the air state and the calibration airspeed of an ADP
    stream (the known ADP delay applied)."""
    known = config.known("adp_time_offset")
    if known and "ms" in known:
        # The air data's sampling instants: the stamps less the known ADP delay.
        adp = adp.assign(gps_time_s=adp["gps_time_s"] - float(known["ms"]) / 1000.0)
    adp = adp.sort_values("gps_time_s", kind="mergesort")
    adp = adp.drop_duplicates("gps_time_s", keep="first").reset_index(drop=True)
    t = adp["gps_time_s"].to_numpy(dtype=float)
    status = (adp["status"].to_numpy(dtype=np.int64) if "status" in adp
              else np.full(t.size, STATUS_VALID))
    q = adp["q_pa"].to_numpy(dtype=float)
    p = adp["static_pa"].to_numpy(dtype=float)
    rh = adp["rh_pct"].to_numpy(dtype=float)
    flags = np.zeros(t.size, dtype=np.uint32)
    flags[(status & STATUS_VALID) == 0] |= QC_ADP_INVALID
    flags[(status & STATUS_ICED) != 0] |= QC_ICED
    flags[(status & STATUS_HEATER) != 0] |= QC_HEATER
    therm_c = adp["thermistor_c"].to_numpy(dtype=float).copy()
    missing = ~(np.isfinite(therm_c) & np.isfinite(q) & np.isfinite(p) & np.isfinite(t))
    flags[missing] |= QC_MISSING
    therm_c[(flags & (QC_ADP_INVALID | QC_MISSING)) != 0] = np.nan

    recovery, recovery_source = recovery_in_use(config)
    if recovery_source == "nominal":
        flags |= QC_NOMINAL_RECOVERY
    sol_u, cp = _air_state(q, p, therm_c + KELVIN, rh, recovery,
                           config.temperature.rh_reference)
    flags[~(sol_u.tas_ms >= options.min_tas_ms)] |= QC_LOW_TAS
    alt = _interp_alt(t, alt_time_s, alt_m)
    level_alt = alt if np.isfinite(alt).mean() > 0.5 else pressure_altitude_m(p)
    # samples unfit for calibration are hidden from it through a NaN airspeed
    tas_cal = np.where((flags & QC_BAD) == 0, sol_u.tas_ms, np.nan)
    return _Record(t, q, p, rh, therm_c, flags, missing, recovery, recovery_source, sol_u, cp,
                   alt, level_alt, tas_cal)


def build_temperature_product(adp: pd.DataFrame, config: AircraftConfig,
                              alt_time_s=None, alt_m=None,
                              options: TemperatureOptions | None = None) -> TemperatureResult:
    """temperature.parquet columns, calibration residuals and the report from an ADP stream.

    ``alt_time_s``/``alt_m``: a height record (GPS seconds, m) interpolated to the ADP times
    for the ``alt_m`` column and for finding calibration segments (pressure altitude when
    absent). See the module docstring for the steps and the flags.
    """
    options = options or TemperatureOptions()
    rec = _prepared_record(adp, config, alt_time_s, alt_m, options)
    t, q, p, rh, therm_c, flags, missing = (rec.t, rec.q, rec.p, rec.rh, rec.therm_c,
                                            rec.flags, rec.missing)
    recovery, recovery_source, sol_u, cp = rec.recovery, rec.recovery_source, rec.sol_u, rec.cp
    alt, level_alt, tas_cal = rec.alt, rec.level_alt, rec.tas_cal

    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.05
    report = {"recovery": recovery, "recovery_source": recovery_source,
              "cp": f"moist air from RH at the {config.temperature.rh_reference} "
                    "temperature (airdata)",
              "qc_bits": dict(QC_BITS), "samples": int(t.size), "sample_interval_s": dt}
    lag_on = config.models("housing_lag")
    fit: CalibrationFit | None = None
    if lag_on:
        params, sources, fit, note = _lag_parameters(config, t, therm_c, tas_cal, cp,
                                                     level_alt, options)
        if "estimated" in sources.values():
            flags |= QC_PARAMS_ESTIMATED
        if "default" in sources.values():
            flags |= QC_PARAMS_DEFAULT
        recovery_c, blocks = deconvolve_series(t, therm_c, params, options.cutoff_hz,
                                               options.order, options.max_gap_s)
        sol_c, _ = _air_state(q, p, recovery_c + KELVIN, rh, recovery)
        static_c = sol_c.static_temperature_k - KELVIN
        since, to_end = blocks.since_start_s(), blocks.to_end_s()
        settle = settling_time_s(params, options.settle_factor)
        edge = edge_time_s(options.cutoff_hz, dt)
        flags[since < settle] |= QC_SETTLING
        flags[(since < edge) | (to_end < edge)] |= QC_FILTER_EDGE
        # a sample in no block (isolated between gaps) has no corrected value
        flags[np.isnan(since) & ~missing] |= QC_SETTLING | QC_FILTER_EDGE
        report.update({
            "lag_correction": True, "lambda_s": params.lambda_s,
            "lambda_e": params.lambda_e, "alpha": params.alpha,
            "sigma_lambda_e": fit.sigma_lambda_e if fit else None,
            "sigma_alpha": fit.sigma_alpha if fit else None,
            "parameter_source": sources, "steady_lag_s": params.delay_s,
            "band": {"cutoff_hz": options.cutoff_hz, "order": options.order,
                     "minus_3db_hz": band_edge_hz(dt, options.cutoff_hz, options.order)},
            "noise": _noise_report(dt, params, options),
            "settling_time_s": settle, "edge_time_s": edge, "blocks": len(blocks.grids),
            "estimate": fit.summary() if fit else None,
        })
        if note:
            report["note"] = note
    else:
        recovery_c = therm_c
        static_c = sol_u.static_temperature_k - KELVIN
        flags |= QC_NO_LAG_CORRECTION
        report["lag_correction"] = False

    segments = find_calibration_segments(t, level_alt, tas_cal, options.alt_tolerance_m,
                                         options.min_speed_change_ms, options.segment_settle_s)
    resid = calibration_residuals(t, recovery_c, tas_cal, cp, segments, options.fit_eta,
                                  recovery, alt_m=level_alt if segments else None)
    resid = resid.rename(columns={"temperature": "recovery_temperature_c",
                                  "ideal": "ideal_c", "residual": "residual_c"})
    report["calibration_segments"] = [{"start_s": s.start_s, "end_s": s.end_s,
                                       "alt_mean_m": s.alt_mean_m, "tas_min_ms": s.tas_min_ms,
                                       "tas_max_ms": s.tas_max_ms} for s in segments]
    report["calibration_residual_rms_c"] = (float(np.sqrt(np.mean(resid["residual_c"] ** 2)))
                                            if len(resid) else None)
    static_c = np.where((flags & (QC_ADP_INVALID | QC_MISSING)) != 0, np.nan, static_c)
    uncorrected_c = np.where(np.isnan(therm_c), np.nan, sol_u.static_temperature_k - KELVIN)
    with np.errstate(invalid="ignore"):
        outside = ((static_c < PLAUSIBLE_T_C[0]) | (static_c > PLAUSIBLE_T_C[1])
                   | (p / 100.0 < PLAUSIBLE_P_HPA[0]) | (p / 100.0 > PLAUSIBLE_P_HPA[1]))
    flags[outside] |= QC_IMPLAUSIBLE
    product = pd.DataFrame({
        "gps_time_s": t,
        "static_temperature_c": static_c,
        "static_temperature_uncorrected_c": uncorrected_c,
        "pressure_hpa": p / 100.0,
        "rh_pct": rh,
        "alt_m": alt,
        "qc_flags": flags,
    })
    report["flag_counts"] = {k: int(np.count_nonzero(flags & v)) for k, v in QC_BITS.items()}
    return TemperatureResult(product, resid, report)


def altitude_record(state) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """(times, heights, source) from the navigation product, else the GPS1 stream."""
    nav = state.products.get("navigation")
    if nav is not None and "alt_m" in nav and len(nav):
        return nav["gps_time_s"].to_numpy(float), nav["alt_m"].to_numpy(float), "navigation"
    gps = state.flight.streams.get("gps1")
    if gps is not None and "height_m" in gps and len(gps):
        col = "epoch_gps_time_s" if "epoch_gps_time_s" in gps else "gps_time_s"
        return gps[col].to_numpy(float), gps["height_m"].to_numpy(float), "gps1"
    return None, None, "none"


def temperature_stage(state, options: TemperatureOptions | None = None) -> None:
    """Chain stage: ``products['temperature']``, ``residuals['temperature_calibration']``,
    ``report['temperature']`` from ``flight.streams['adp']`` (see the module docstring)."""
    adp = state.flight.streams.get("adp")
    if adp is None or len(adp) == 0:
        state.report["temperature"] = {"skipped": "no ADP stream in this flight"}
        return
    alt_t, alt_h, source = altitude_record(state)
    result = build_temperature_product(adp, state.config, alt_t, alt_h, options)
    result.report["alt_source"] = source
    state.products["temperature"] = result.product
    state.residuals["temperature_calibration"] = result.calibration_residuals
    state.report["temperature"] = result.report
    flags = result.product["qc_flags"].to_numpy()
    health = StageHealth()
    measured = (flags & (QC_ADP_INVALID | QC_MISSING | QC_LOW_TAS)) == 0
    n_bad = int(np.count_nonzero((flags & QC_IMPLAUSIBLE)[measured]))
    health.checks["implausible_samples"] = n_bad
    if n_bad > 0.01 * max(int(measured.sum()), 1):
        health.degrade(f"{n_bad} samples outside physical limits (QC bit 11)")
    stage_health.record(state.report, "temperature", health)


def recovery_calibration(state, options: TemperatureOptions | None = None) -> dict:
    """The recovery factor from this flight's calibration legs, climbs and descents, fitted
    beside the housing constants (Eqs. 70-78 with eta, lambda_e and alpha all free).

    The paper's own calibration: a recovery error on a level leg with speed holds shorter
    than the enclosure's time constant looks much like a few per cent of error in a declared
    lambda_e or alpha, so the recovery is fitted with them free, the climbs and descents
    pinning the lag. Returns ``eta``, ``sigma_eta`` and the housing constants fitted beside
    it; raises ValueError where the flight has no calibration leg or the fit leaves eta
    undetermined.
    """
    options = options or TemperatureOptions()
    adp = state.flight.streams.get("adp")
    if adp is None or len(adp) == 0:
        raise ValueError("no ADP stream in this flight")
    alt_t, alt_h, _ = altitude_record(state)
    rec = _prepared_record(adp, state.config, alt_t, alt_h, options)
    segments = find_calibration_segments(rec.t, rec.level_alt, rec.tas_cal,
                                         options.alt_tolerance_m, options.min_speed_change_ms,
                                         options.segment_settle_s)
    profiles = (find_profile_segments(rec.t, rec.level_alt)
                if segments and options.housing_fit_profiles else None)
    fit = fit_housing_lag(rec.t, rec.therm_c, rec.tas_cal, rec.cp, segments,
                          state.config.temperature.lambda_s, options.method, True,
                          rec.recovery, options.cutoff_hz, options.order, options.max_gap_s,
                          None, alt_m=rec.level_alt, profiles=profiles,
                          drift=options.housing_fit_drift)
    if fit.sigma_eta is None or not np.isfinite(fit.sigma_eta):
        raise ValueError("the calibration fit leaves the recovery factor undetermined")
    return {"eta": fit.eta, "sigma_eta": fit.sigma_eta, "lambda_e": fit.lambda_e,
            "alpha": fit.alpha, "sigma_lambda_e": fit.sigma_lambda_e,
            "sigma_alpha": fit.sigma_alpha, "segments": len(fit.segments),
            "profiles": len(fit.profiles), "converged": fit.converged}
