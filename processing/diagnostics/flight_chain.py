"""The flightmet chain as the closed loop sees it: one ingested flight, rerun per configuration.

Each stage's output is cached under the part of the configuration it depends on, so a probe
of a wind-side effect reruns the wind stage only, and returning to the current model after a
probe costs nothing.

With truth (a simulated flight), every run also reports its true errors: wind components,
static temperature, heading and velocity, against the simulator's truth trajectory.
"""

from __future__ import annotations

import copy
import json
import logging

import numpy as np
import pandas as pd

from processing.diagnostics.catalogue import FLEX, NAV, TEMP, WIND
from processing.diagnostics.loop import ChainRun
from processing.diagnostics.streams import chain_streams
from processing.pipeline import FlightState

log = logging.getLogger(__name__)

NAV_EFFECTS = ("gyro_bias", "gyro_cross_axis", "accel_bias", "accel_cross_axis", "gps_lag",
               "antenna_lever_arm", "second_order_attitude", "cycle_slips", "wing_flex")
TEMP_EFFECTS = ("housing_lag", "recovery_factor")


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in sorted(obj.items())}
    return obj


def _key(cfg, part: str) -> str:
    """The configuration a stage depends on, as a cache key."""
    model = cfg.model
    nav = {"model": {k: model.get(k) for k in NAV_EFFECTS}, "gps1": cfg.gps1_m,
           "gps2": cfg.gps2_m, "phase_sign": cfg.phase_sign}
    if part == NAV:
        return json.dumps(_jsonable(nav), default=str)
    # The probe accelerometers share the air data's clock: their delay moves them too.
    flex = {**nav, "probe": cfg.probe_m, "roll": cfg.probe.accel_roll_deg,
            "adp": model.get("adp_time_offset")}
    if part == FLEX:
        return json.dumps(_jsonable(flex), default=str)
    temp = {**nav, "t": _jsonable(vars(cfg.temperature)),
            "model": {k: model.get(k) for k in NAV_EFFECTS + TEMP_EFFECTS}}
    if part == TEMP:
        return json.dumps(_jsonable(temp), default=str)
    return json.dumps(_jsonable({**flex, **temp, "all": model, "p": vars(cfg.probe)}),
                      default=str)


class FlightChain:
    """Runs the chain's stages on one flight under any configuration (see module docstring)."""

    def __init__(self, flight, truth: pd.DataFrame | None = None, stages: dict | None = None):
        self.flight = flight
        self.truth = truth
        self.stages = stages or default_stage_functions()
        self.cache: dict[tuple[str, str], tuple] = {}
        self.fixed_std: dict | None = None
        self.runs = 0

    def _stage(self, part: str, name: str, state: FlightState, cfg, outputs: tuple) -> None:
        """Run a stage or restore its cached outputs (products/residuals/report keys)."""
        key = (name, _key(cfg, part))
        if key in self.cache:
            prods, resid, report = self.cache[key]
            state.products.update(prods)
            state.residuals.update(resid)
            state.report.update(report)
            return
        before_p, before_r = set(state.products), set(state.residuals)
        before_rep = set(state.report)
        func = self.stages.get(name)
        if func is None:
            return
        func(state)
        prods = {k: state.products[k] for k in set(state.products) - before_p}
        resid = {k: state.residuals[k] for k in set(state.residuals) - before_r}
        report = {k: state.report[k] for k in set(state.report) - before_rep}
        self.cache[key] = (prods, resid, report)

    def run(self, config, changed: str | None = None) -> ChainRun:
        self.runs += 1
        cfg = copy.deepcopy(config)
        state = FlightState(self.flight, cfg)
        self._stage(NAV, "navigation", state, cfg, ())
        if cfg.models("wing_flex"):
            self._stage(FLEX, "flexure", state, cfg, ())
        self._stage(TEMP, "temperature", state, cfg, ())
        self._stage(WIND, "wind", state, cfg, ())
        streams = chain_streams(state, self.fixed_std or {})
        if self.fixed_std is None:
            self.fixed_std = {k: np.asarray(s.meta["std"]) for k, s in streams.items()
                              if "std" in s.meta}
        return ChainRun(streams, self.true_error(state) if self.truth is not None else None,
                        extra={"estimates": estimates(state), "state": state})

    def true_error(self, state: FlightState) -> dict:
        return true_errors(state, self.truth)


def default_stage_functions() -> dict:
    """The chain's stages by name, as :mod:`processing.pipeline` runs them."""
    from processing.flexure import flex_stage
    from processing.navigation.stage import navigation_stage
    from processing.temperature import temperature_stage
    from processing.wind_product import wind_stage

    return {"navigation": navigation_stage, "flexure": flex_stage,
            "temperature": temperature_stage, "wind": wind_stage}


def estimates(state: FlightState) -> dict:
    """What the model itself estimated for effects it carries as states or fits."""
    nav = state.report.get("navigation", {})
    temp = state.report.get("temperature", {})
    out = {}
    if "smoothed_gps_lag_ms" in nav or "gps_lag_ms" in nav:
        out["gps_lag"] = nav.get("smoothed_gps_lag_ms", nav.get("gps_lag_ms"))
    for k in ("accel_bias_mg", "gyro_bias_deg_h"):
        if k in nav:
            out[k.split("_")[0] + "_bias"] = nav.get("smoothed_" + k, nav[k])
    for k in ("accel_cross_axis", "gyro_cross_axis"):
        if k + "_mrad" in nav:
            out[k] = nav.get(f"smoothed_{k}_mrad", nav[k + "_mrad"])
    if temp.get("estimate"):
        out["housing_lag"] = temp["estimate"]
    return out


def _rms(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def true_errors(state: FlightState, truth: pd.DataFrame) -> dict:
    """Errors of the products against the simulator's truth trajectory."""
    tt = truth["gps_time_s"].to_numpy()
    out = {}
    wind = state.products.get("wind")
    if wind is not None:
        good = (wind["qc_flags"].to_numpy() & 0b111111) == 0
        t = wind["gps_time_s"].to_numpy()[good]
        u = np.interp(t, tt, truth["wind_e_ms"].to_numpy())
        v = np.interp(t, tt, truth["wind_n_ms"].to_numpy())
        w = -np.interp(t, tt, truth["wind_d_ms"].to_numpy())
        eu = wind["u_ms"].to_numpy()[good] - u
        ev = wind["v_ms"].to_numpy()[good] - v
        out["wind_horizontal_rms_ms"] = _rms(np.hypot(eu, ev))
        out["wind_vertical_rms_ms"] = _rms(wind["w_ms"].to_numpy()[good] - w)
        out["wind_vertical_mean_ms"] = float(np.nanmean(wind["w_ms"].to_numpy()[good] - w))
    temp = state.products.get("temperature")
    if temp is not None:
        t = temp["gps_time_s"].to_numpy()
        ts = np.interp(t, tt, truth["static_temperature_k"].to_numpy()) - 273.15
        good = (temp["qc_flags"].to_numpy() & 0b11111) == 0
        out["temperature_rms_c"] = _rms((temp["static_temperature_c"].to_numpy() - ts)[good])
    nav = state.products.get("navigation")
    if nav is not None:
        t = nav["gps_time_s"].to_numpy()
        h = np.degrees(np.unwrap(truth["heading_rad"].to_numpy()))
        dh = (nav["heading_deg"].to_numpy() - np.interp(t, tt, h) + 180.0) % 360.0 - 180.0
        out["heading_rms_deg"] = _rms(dh)
        ev = nav["vn_ms"].to_numpy() - np.interp(t, tt, truth["vn_ms"].to_numpy())
        ee = nav["ve_ms"].to_numpy() - np.interp(t, tt, truth["ve_ms"].to_numpy())
        out["velocity_horizontal_rms_ms"] = _rms(np.hypot(ev, ee))
    return out
