"""The effect catalogue of the flightmet chain: one entry per effect name of interface.md.

Each entry names the residual streams its signature lives in, its parameters (units in the
names), how it is nudged in an :class:`~processing.config.AircraftConfig` (as a value the
chain applies: a known lag, a shifted lever arm, an offset added to a calibration, a known
sensor bias), and how it is added once found (a filter state the chain then estimates, or
the estimated value itself). The simulator's model of each effect is in
``processing/simulation/sensors.py`` under the same name.

| effect | signature | added as |
| --- | --- | --- |
| gps_lag | velocity innovation ~ acceleration (Eq. 28) | filter-1 state |
| antenna_lever_arm | innovation ~ w x r_antenna in turns (Eqs. 29-33) | lever arms, x fixed |
| probe_lever_arm | probe accel. ~ dw/dt x r beyond the IMU's; wind ~ w x r | probe position |
| accel_bias | innovation ~ C_nb eta, tilt in turns (Eqs. 25, 27) | filter-1 states |
| accel_cross_axis | innovation ~ C_nb mu f (Eq. 26) | filter-1 states |
| gyro_bias | heading/attitude drift between manoeuvres | filter-1 states |
| gyro_cross_axis | attitude error ~ rates in turns (Eq. 14) | filter-1 states |
| second_order_attitude | phase prediction ~ angular acceleration (Eqs. 34-42) | filter 2 |
| cycle_slips | double-difference jumps of whole cycles | filter-2 detection |
| wing_flex | probe acceleration beyond the rigid wing (Eqs. 43-58) | flexure filter |
| probe_alpha_offset | vertical wind ~ TAS | calibration offset |
| probe_beta_offset | lateral wind ~ TAS, sign with heading | calibration offset |
| adp_time_offset | probe accel. ~ df/dt against the IMU's; wind ~ d(att.)/dt | known offset |
| housing_lag | temperature ~ dT/dt on calibration legs (Eqs. 59-69) | lag correction, fitted |
| recovery_factor | static temperature ~ V^2 at constant altitude | recovery (fit, Eqs. 70-78) |
| logger_drift | clock-envelope curvature | reported from ingest |
"""

from __future__ import annotations

import copy
import logging
from dataclasses import replace

import numpy as np

from processing.config import AircraftConfig, ConfigError
from processing.diagnostics.lag_confounding import lag_lever_confounding
from processing.diagnostics.loop import Candidate
from processing.navigation.filter1 import Filter1Options
from processing.navigation.imu_calibration import ACCEL_AXES, CROSS_AXIS, GYRO_AXES
from processing.temperature.product import recovery_calibration, recovery_in_use

log = logging.getLogger(__name__)

NAV = "nav"
WIND = "wind"
TEMP = "temperature"
FLEX = "flex"


def _copy(cfg: AircraftConfig) -> AircraftConfig:
    return copy.deepcopy(cfg)


def _set_model(key: str, value):
    """Nudge/add that puts ``value(values)`` in config.model[key]."""

    def apply(cfg, values):
        out = _copy(cfg)
        out.model[key] = value(values)
        return out

    return apply


def _in_model(key: str):
    return lambda cfg: cfg.models(key)


def _antenna(cfg, values, on=True):
    out = _copy(cfg)
    dx = values.get("dx_m", 0.0)
    out.gps1_m = np.asarray(cfg.gps1_m, float) + np.array([dx, 0.0, 0.0])
    out.gps2_m = np.asarray(cfg.gps2_m, float) + np.array([dx, 0.0, 0.0])
    if on:
        out.model["antenna_lever_arm"] = True
    return out


def _lag_confounding(cfg, run) -> dict | None:
    """With the GPS lag a filter state: how far this flight separates it from a fore-aft
    antenna error (``lag_confounding``); None when the lag is not estimated."""
    if not cfg.models("gps_lag") or cfg.known("gps_lag"):
        return None
    state = run.extra.get("state")
    nav = state.products.get("navigation") if state is not None else None
    walk = float(cfg.imu.get("gps_lag_rw_s_per_sqrt_s", Filter1Options.gps_lag_rw_s_per_sqrt_s))
    return lag_lever_confounding(run.streams.get("gps_velocity"), nav,
                                 lag_walk_ms_per_sqrt_s=walk * 1e3)


def _probe_dx(cfg, values):
    out = _copy(cfg)
    out.probe_m = np.asarray(cfg.probe_m, float) + np.array([values["dx_m"], 0.0, 0.0])
    out.model["probe_lever_arm"] = True
    return out


def _probe_offset(attr: str, effect: str):
    def apply(cfg, values):
        out = _copy(cfg)
        setattr(out.probe, attr, getattr(cfg.probe, attr) + values["deg"])
        out.model[effect] = True
        return out

    return apply


def _recovery(cfg, values):
    """The recovery factor the temperature stage uses plus ``delta``: with the effect off
    that is the nominal 0.70, not the value declared beside it (a declared 0.7125 left out
    of the model would otherwise put a 0.0125 step into every nudge of 0.01)."""
    out = _copy(cfg)
    out.temperature.recovery = recovery_in_use(cfg)[0] + values["delta"]
    out.model["recovery_factor"] = True
    return out


def _recovery_from_calibration(cfg, chain):
    """The recovery factor of the flight's own calibration fit (``recovery_calibration``),
    as the candidate's ``delta`` from the recovery in use; None where the fit cannot be made.

    On a level leg whose speed holds (30 s) are shorter than the enclosure's time constant
    (40 s), housing constants declared a few per cent off leave a transient after every speed
    change that a recovery error would also explain: the Gauss-Newton step on the level-leg
    stream read +0.013 high on average over five mismatch seeds at 0.78, where the joint fit
    with the housing constants free, pinned by the climbs and descents, reads within 0.003.
    """
    state = chain.run(cfg, changed="recovery_factor").extra.get("state")
    if state is None:
        return None
    try:
        cal = recovery_calibration(state)
    except ValueError as exc:
        log.info("recovery calibration fit not possible", extra={"reason": str(exc)})
        return None
    delta = cal["eta"] - recovery_in_use(cfg)[0]
    declared = cfg.models("housing_lag") and cfg.temperature.lambda_e is not None
    return ({"delta": delta}, {"delta": cal["sigma_eta"]},
            {"method": "calibration fit of eta beside lambda_e and alpha (Eqs. 70-78; "
                       "climbs and descents included)", **cal,
             "declared_lambda_e": cfg.temperature.lambda_e if declared else None,
             "declared_alpha": cfg.temperature.alpha_housing if declared else None})


def _switch(key: str):
    def apply(cfg, values=None):
        out = _copy(cfg)
        out.model[key] = True
        return out

    return apply


def _housing(cfg, values=None):
    out = _copy(cfg)
    out.model["housing_lag"] = True
    out.temperature.lambda_e = None  # estimate from the calibration segments
    out.temperature.alpha_housing = None
    return out


def catalogue(config: AircraftConfig | None = None) -> list[Candidate]:
    """Every effect the loop can test (see the module table).

    Plausible ranges are those of the reference installation unless the configuration's
    ``[plausibility]`` table gives an effect's own (a UAV's probe may sit degrees off).
    """
    cands = _reference_catalogue()
    if config is not None and config.plausibility:
        cands = [with_plausibility(c, config.plausibility.get(c.name), config.source)
                 for c in cands]
    return cands


def with_plausibility(cand: Candidate, bounds: dict | None, source: str) -> Candidate:
    """A candidate whose plausible range is the configuration's (parameters checked)."""
    if not bounds:
        return cand
    unknown = set(bounds) - set(cand.parameters)
    if unknown:
        raise ConfigError(f"{source}: [plausibility].{cand.name} has unknown parameter(s) "
                          f"{', '.join(sorted(unknown))}; {cand.name} has "
                          f"{', '.join(cand.parameters) or 'no continuous parameter'}")
    return replace(cand, bounds={**cand.bounds, **bounds}, bounds_source=source)


#: An in-flight calibration pins a flow-angle offset to about 0.05 deg (0.08 m/s of wind at
#: 90 m/s; half the loop's 0.1 deg tolerance); on a short flight the vertical wind's
#: mesoscale motion and filter 1's mean pitch error reach it too. The loop asks whether an
#: offset exceeds it.
FLOW_OFFSET_NEGLIGIBLE = {"deg": 0.05}


def _reference_catalogue() -> list[Candidate]:
    """The catalogue with the reference installation's plausible ranges."""
    nav_streams = ["gps_velocity"]
    return [
        Candidate("gps_lag", ["ms"], [10.0], nav_streams, "velocity innovation ~ acceleration",
                  _set_model("gps_lag", lambda v: {"ms": v["ms"]}),
                  lambda cfg, est: _switch("gps_lag")(cfg), _in_model("gps_lag"),
                  model_estimate=lambda e: {"ms": e["mean"]} if isinstance(e, dict) else
                  {"ms": e}, bounds={"ms": 300.0},
                  # a known lag moves the wind by ~3 mm/s per ms (5 at most where the chain
                  # responds linearly; python -m validation.closed_loop --lag-wind): 2 ms
                  # changes it by < 0.01 m/s
                  negligible={"ms": 2.0},
                  model_spread=lambda e: {"ms": e["std"]} if isinstance(e, dict) else {},
                  added_as_states=True),
        Candidate("antenna_lever_arm", ["dx_m"], [0.1], nav_streams,
                  "velocity innovation ~ w x r_antenna in turns",
                  lambda cfg, v: _antenna(cfg, v), lambda cfg, est: _antenna(cfg, est),
                  _in_model("antenna_lever_arm"), prepare=lambda cfg: _antenna(cfg, {}),
                  state_confounding=_lag_confounding,
                  bounds={"dx_m": 1.0},
                  value_added=True),
        Candidate("accel_bias", list(ACCEL_AXES), [1.0, 1.0, 1.0], nav_streams,
                  "velocity innovation ~ C_nb eta (tilt in turns)",
                  _set_model("accel_bias", dict), lambda cfg, est: _switch("accel_bias")(cfg),
                  _in_model("accel_bias"), bounds=dict.fromkeys(ACCEL_AXES, 50.0),
                  added_as_states=True),
        Candidate("accel_cross_axis", list(CROSS_AXIS), [0.5] * 6, nav_streams,
                  "velocity innovation ~ C_nb mu f",
                  _set_model("accel_cross_axis", dict),
                  lambda cfg, est: _switch("accel_cross_axis")(cfg),
                  _in_model("accel_cross_axis"), bounds=dict.fromkeys(CROSS_AXIS, 20.0),
                  added_as_states=True),
        Candidate("gyro_bias", list(GYRO_AXES), [10.0, 10.0, 10.0], nav_streams,
                  "attitude drift between manoeuvres",
                  _set_model("gyro_bias", dict), lambda cfg, est: _switch("gyro_bias")(cfg),
                  _in_model("gyro_bias"), bounds=dict.fromkeys(GYRO_AXES, 1000.0),
                  added_as_states=True),
        Candidate("gyro_cross_axis", list(CROSS_AXIS), [0.5] * 6, nav_streams,
                  "attitude error ~ body rates in turns",
                  _set_model("gyro_cross_axis", dict),
                  lambda cfg, est: _switch("gyro_cross_axis")(cfg),
                  _in_model("gyro_cross_axis"), bounds=dict.fromkeys(CROSS_AXIS, 20.0),
                  added_as_states=True),
        Candidate("second_order_attitude", [], [], ["carrier_phase"],
                  "phase prediction error ~ angular acceleration",
                  None, lambda cfg, est: _switch("second_order_attitude")(cfg),
                  _in_model("second_order_attitude"),
                  prepare=_switch("second_order_attitude")),
        Candidate("cycle_slips", [], [], ["carrier_phase"],
                  "double differences jump by whole cycles",
                  None, lambda cfg, est: _switch("cycle_slips")(cfg), _in_model("cycle_slips"),
                  prepare=_switch("cycle_slips")),
        Candidate("wing_flex", [], [], ["probe_accel"],
                  "probe acceleration near the 4 Hz bending mode, beyond the rigid wing",
                  None, lambda cfg, est: _switch("wing_flex")(cfg), _in_model("wing_flex"),
                  prepare=_switch("wing_flex")),
        Candidate("probe_lever_arm", ["dx_m"], [0.2], ["probe_rigid", "wind"],
                  "probe accel. ~ dw/dt x r_probe beyond the IMU's; wind ~ w x r_probe",
                  _probe_dx, _probe_dx, _in_model("probe_lever_arm"), bounds={"dx_m": 1.0},
                  # w x 0.1 m < 0.01 m/s of wind even in 45 deg turns (0.09 rad/s)
                  negligible={"dx_m": 0.1},
                  value_added=True),
        Candidate("probe_alpha_offset", ["deg"], [0.1], ["wind"], "vertical wind ~ TAS",
                  _probe_offset("a0_deg", "probe_alpha_offset"),
                  _probe_offset("a0_deg", "probe_alpha_offset"),
                  _in_model("probe_alpha_offset"), bounds={"deg": 3.0},
                  negligible=FLOW_OFFSET_NEGLIGIBLE,
                  value_added=True),
        Candidate("probe_beta_offset", ["deg"], [0.1], ["wind"],
                  "lateral wind ~ TAS, turning with heading",
                  _probe_offset("b0_deg", "probe_beta_offset"),
                  _probe_offset("b0_deg", "probe_beta_offset"),
                  _in_model("probe_beta_offset"), bounds={"deg": 3.0},
                  negligible=FLOW_OFFSET_NEGLIGIBLE,
                  value_added=True),
        Candidate("adp_time_offset", ["ms"], [5.0], ["probe_rigid", "wind"],
                  "probe accel. ~ d(specific force)/dt against the IMU's; "
                  "wind ~ rate of attitude change x TAS",
                  _set_model("adp_time_offset", lambda v: {"ms": v["ms"]}),
                  _set_model("adp_time_offset", lambda v: {"ms": v["ms"]}),
                  _in_model("adp_time_offset"), bounds={"ms": 200.0},
                  # TAS x 2 ms x a flow-angle rate of 1 deg/s: 3 mm/s of wind
                  negligible={"ms": 2.0},
                  value_added=True),
        Candidate("housing_lag", [], [], ["temperature", "temperature_level"],
                  "temperature ~ dT/dt on calibration legs",
                  None, lambda cfg, est: _housing(cfg), _in_model("housing_lag"),
                  prepare=_housing),
        Candidate("recovery_factor", ["delta"], [0.03], ["temperature_level"],
                  "static temperature ~ V^2 at constant altitude",
                  _recovery, _recovery, _in_model("recovery_factor"), bounds={"delta": 0.3},
                  # 0.005 is 0.02 degC of static temperature at 90 m/s
                  negligible={"delta": 0.005},
                  value_added=True, direct_estimate=_recovery_from_calibration),
    ]

