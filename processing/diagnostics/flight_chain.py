"""The flightmet chain as the closed loop sees it: one ingested flight, rerun per configuration.

The stages are those of :data:`processing.stages.STAGES` that the loop reruns. A stage's
output is reused for a configuration that agrees on every field the stage read when it
made that output (recorded as it ran, :func:`processing.stages.traced`) and whose upstream
stages' outputs are the same ones: a probe of a wind-side effect reruns the wind stage only,
and returning to the current model after a probe costs nothing.

With truth (a simulated flight), every run also reports its true errors: wind components,
static temperature, heading and velocity, against the simulator's truth trajectory.
"""

from __future__ import annotations

import copy
import itertools
import logging
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from processing.diagnostics.loop import ChainRun
from processing.diagnostics.streams import chain_streams, degraded_streams
from processing.navigation.clock_offset import LOGGER_TIMED_PRODUCTS, restamp
from processing.pipeline import FlightState, default_stages
from processing.stages import STAGES, read_value, traced, undeclared_reads

log = logging.getLogger(__name__)

#: cached outputs kept per stage (a 4-hour flight's navigation is ~100 MB each)
CACHE_PER_STAGE = 5
#: longest stretch of flight the probes rerun (s): a longer flight is probed on the window
#: of this length that holds the most kinds of manoeuvre (see FlightChain.for_probes)
PROBE_WINDOW_S = 1500.0
_WARNED: set = set()


@dataclass
class _Entry:
    """One stage's output under one configuration, and what it was made from."""

    ident: int
    values: dict  # configuration field -> canonical value, for every field the stage read
    upstream: tuple  # identities of the upstream stages' entries used
    products: dict
    residuals: dict
    report: dict
    health: dict | None
    hits: int = 0
    last_used: int = 0


@dataclass
class StageCache:
    """Outputs per stage, looked up by the fields each read (see module docstring)."""

    entries: dict = field(default_factory=lambda: defaultdict(list))
    clock: itertools.count = field(default_factory=itertools.count)

    def find(self, name: str, cfg, upstream: tuple) -> _Entry | None:
        for e in self.entries[name]:
            if e.upstream == upstream and all(read_value(cfg, p) == v
                                              for p, v in e.values.items()):
                e.hits += 1
                e.last_used = next(self.clock)
                return e
        return None

    def add(self, name: str, entry: _Entry) -> None:
        entry.last_used = next(self.clock)
        kept = self.entries[name]
        kept.append(entry)
        if len(kept) > CACHE_PER_STAGE:
            # The most reused entry is the current model's: never evicted.
            pinned = max(kept, key=lambda e: e.hits)
            victim = min((e for e in kept if e is not pinned), key=lambda e: e.last_used)
            kept.remove(victim)


class FlightChain:
    """Runs the chain's stages on one flight under any configuration (see module docstring)."""

    def __init__(self, flight, truth: pd.DataFrame | None = None, stages: dict | None = None,
                 probe_window_s: float | None = PROBE_WINDOW_S):
        self.flight = flight
        self.truth = truth
        self.probe_window_s = probe_window_s
        #: (start, end) GPS seconds of the stretch the probes rerun, once chosen
        self.probe_window: tuple[float, float] | None = None
        self._probe_chain: FlightChain | None = None
        self.order = [s for s in STAGES if s.rerun_by_loop]
        self.stages = stages or default_stage_functions()
        self.cache = StageCache()
        self._ids = itertools.count(1)
        self.fixed_std: dict | None = None
        self.runs = 0
        #: stage executions and their seconds (cache hits not counted), for the benchmarks
        self.stage_runs: Counter = Counter()
        self.stage_seconds: defaultdict = defaultdict(float)

    def _stage(self, st, state: FlightState, cfg, done: dict) -> None:
        """Run a stage or restore its cached outputs; ``done`` maps stage -> entry id."""
        upstream = tuple(done.get(u) for u in st.uses)
        entry = self.cache.find(st.name, cfg, upstream)
        if entry is None:
            entry = self._execute(st, state, cfg, upstream)
        else:
            state.products.update(entry.products)
            state.residuals.update(entry.residuals)
            state.report.update(entry.report)
        if entry.health is not None:
            state.report.setdefault("stages", {})[st.name] = entry.health
        done[st.name] = entry.ident

    def _execute(self, st, state: FlightState, cfg, upstream: tuple) -> _Entry:
        func = self.stages.get(st.name)
        before_p, before_r, before_rep = set(state.products), set(state.residuals), \
            set(state.report)
        state.config, reads = traced(cfg)
        t0 = time.perf_counter()
        try:
            if func is not None:
                func(state, st.name)
        finally:
            state.config = cfg
        self.stage_runs[st.name] += 1
        self.stage_seconds[st.name] += time.perf_counter() - t0
        extra = undeclared_reads(st, reads.paths)
        if extra and (st.name, frozenset(extra)) not in _WARNED:
            _WARNED.add((st.name, frozenset(extra)))  # once per process: it is a code fact
            log.warning(f"stage {st.name} read configuration it does not declare: "
                        f"{', '.join(sorted(extra))}",
                        extra={"stage": st.name, "fields": sorted(extra)})
        entry = _Entry(
            next(self._ids), {p: read_value(cfg, p) for p in sorted(reads.paths)}, upstream,
            {k: state.products[k] for k in set(state.products) - before_p},
            {k: state.residuals[k] for k in set(state.residuals) - before_r},
            {k: state.report[k] for k in set(state.report) - before_rep - {"stages"}},
            state.report.get("stages", {}).get(st.name))
        self.cache.add(st.name, entry)
        return entry

    def run(self, config, changed: str | None = None) -> ChainRun:
        self.runs += 1
        cfg = copy.deepcopy(config)
        state = FlightState(self.flight, cfg)
        done: dict = {}
        for st in self.order:
            self._stage(st, state, cfg, done)
        streams = chain_streams(state, self.fixed_std or {})
        if self.fixed_std is None:
            self.fixed_std = {k: np.asarray(s.meta["std"]) for k, s in streams.items()
                              if "std" in s.meta}
        return ChainRun(streams, self.true_error(state) if self.truth is not None else None,
                        extra={"estimates": estimates(state), "state": state,
                               # the wind stage's own mean of its good samples
                               "mean_vertical_wind_ms":
                                   state.report.get("wind", {}).get("mean_w_ms")},
                        degraded=degraded_streams(state, streams))

    def true_error(self, state: FlightState) -> dict:
        return true_errors(state, self.truth)

    def for_probes(self, run: ChainRun) -> FlightChain:
        """The chain the loop probes candidates on: this one, or for a flight longer than
        1.5 probe windows the same stages on the window with the most kinds of manoeuvre.

        A candidate's signature lives in the manoeuvres (turns, speed changes, sideslips,
        climbs); a long flight repeats them, so its sensitivities are taken where each kind
        is flown once, and the effect found is then added and rerun on the whole flight.
        Every candidate is still tested.
        """
        if self._probe_chain is not None:
            return self._probe_chain
        nav = run.extra.get("state").products.get("navigation") if run.extra.get("state") \
            else None
        window = probe_window(nav, self.probe_window_s) if nav is not None and \
            self.probe_window_s else None
        if window is None:
            self._probe_chain = self
            return self
        self.probe_window = window
        self._probe_chain = FlightChain(slice_flight(self.flight, *window), None, self.stages,
                                        probe_window_s=None)
        log.info("probing on a window", extra={"start_s": window[0], "end_s": window[1]})
        return self._probe_chain

    @property
    def probe_runs(self) -> int:
        """Chain runs on the probe window (0 when probes run on the whole flight)."""
        pc = self._probe_chain
        return pc.runs if pc is not None and pc is not self else 0

    def executions(self) -> tuple[Counter, defaultdict]:
        """Stage executions and seconds, the probe window's included."""
        runs, secs = Counter(self.stage_runs), defaultdict(float, self.stage_seconds)
        if self._probe_chain is not None and self._probe_chain is not self:
            runs.update({f"{k} (probe window)": v
                         for k, v in self._probe_chain.stage_runs.items()})
            for k, v in self._probe_chain.stage_seconds.items():
                secs[f"{k} (probe window)"] += v
        return runs, secs


def slice_flight(flight, start_s: float, end_s: float):
    """The flight between two GPS times (s): every stream cut to the window."""
    from dataclasses import replace

    streams = {k: v[(v["gps_time_s"] >= start_s) & (v["gps_time_s"] <= end_s)]
               .reset_index(drop=True) for k, v in flight.streams.items()}
    return replace(flight, streams=streams, report={**flight.report,
                                                    "probe_window_s": [start_s, end_s]})


def probe_window(nav: pd.DataFrame, length_s: float) -> tuple[float, float] | None:
    """The airborne stretch of ``length_s`` holding the most kinds of manoeuvre for at least
    a minute each (ties: the most time out of level flight); None for a shorter flight."""
    from processing.diagnostics.streams import manoeuvre_context

    t_all = nav["gps_time_s"].to_numpy()
    if t_all.size < 2 or t_all[-1] - t_all[0] <= 1.5 * length_s:
        return None
    t = np.arange(t_all[0], t_all[-1], 1.0)
    speed = np.interp(t, t_all, np.hypot(nav["vn_ms"].to_numpy(), nav["ve_ms"].to_numpy()))
    kind = manoeuvre_context(nav, t)["manoeuvre"].to_numpy()
    air = t[speed > 30.0]
    if air.size == 0 or air[-1] - air[0] < length_s:
        return None
    best, best_score = None, None
    for start in np.arange(air[0], air[-1] - length_s + 1.0, 60.0):
        sel = (t >= start) & (t < start + length_s) & (speed > 30.0)
        kinds, counts = np.unique(kind[sel], return_counts=True)
        score = (int(np.sum(counts >= 60)), int(np.sum(counts[kinds != "level"])))
        if best_score is None or score > best_score:
            best, best_score = (float(start), float(start + length_s)), score
    return best


def default_stage_functions() -> dict:
    """The loop's stages by name, as :mod:`processing.pipeline` runs them (inputs checked,
    health recorded): functions of (state, stage name)."""
    rerun = {s.name for s in STAGES if s.rerun_by_loop}
    return {name: func for name, func in default_stages() if name in rerun}


def estimates(state: FlightState) -> dict:
    """What the model itself estimated for effects it carries as states or fits (the
    sensor errors' standard deviations under ``<effect>_std``, the factor that widened the
    filter's own for the GPS velocity errors' colour under ``<effect>_std_factor`` and,
    from the smoother, how far their track moves over the flight under
    ``<effect>_spread``, in the same units)."""
    nav = state.report.get("navigation", {})
    temp = state.report.get("temperature", {})
    out = {}
    if "smoothed_gps_lag_ms" in nav or "gps_lag_ms" in nav:
        out["gps_lag"] = nav.get("smoothed_gps_lag_ms", nav.get("gps_lag_ms"))
    for k, unit in (("accel_bias", "mg"), ("gyro_bias", "deg_h"), ("accel_cross_axis", "mrad"),
                    ("gyro_cross_axis", "mrad")):
        if f"{k}_{unit}" in nav:
            out[k] = nav.get(f"smoothed_{k}_{unit}", nav[f"{k}_{unit}"])
            std = nav.get(f"smoothed_{k}_std_{unit}", nav.get(f"{k}_std_{unit}"))
            if std is not None:
                out[f"{k}_std"] = std
                out[f"{k}_std_factor"] = nav.get("smoothed_std_colour_factor",
                                                 nav.get("std_colour_factor", 1.0))
            if f"smoothed_{k}_spread_{unit}" in nav:
                out[f"{k}_spread"] = nav[f"smoothed_{k}_spread_{unit}"]
    if temp.get("estimate"):
        out["housing_lag"] = temp["estimate"]
    return out


def _rms(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def true_errors(state: FlightState, truth: pd.DataFrame) -> dict:
    """Errors of the products against the simulator's truth trajectory.

    The products are compared as they are written: on GPS time, through the navigation's
    clock map (``restamp``); on the logger's axis a flight whose logger runs off GPS time
    (an independent generator's, by tens of milliseconds) compares turbulence out of step.
    """
    tt = truth["gps_time_s"].to_numpy()
    out = {}
    products = {k: v.copy() for k, v in state.products.items()
                if k in LOGGER_TIMED_PRODUCTS}
    restamp(products, state.report.get("navigation", {}).get("clock", {}))
    wind = products.get("wind")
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
    temp = products.get("temperature")
    if temp is not None:
        t = temp["gps_time_s"].to_numpy()
        ts = np.interp(t, tt, truth["static_temperature_k"].to_numpy()) - 273.15
        good = (temp["qc_flags"].to_numpy() & 0b11111) == 0
        out["temperature_rms_c"] = _rms((temp["static_temperature_c"].to_numpy() - ts)[good])
    nav = products.get("navigation")
    if nav is not None:
        t = nav["gps_time_s"].to_numpy()
        h = np.degrees(np.unwrap(truth["heading_rad"].to_numpy()))
        dh = (nav["heading_deg"].to_numpy() - np.interp(t, tt, h) + 180.0) % 360.0 - 180.0
        out["heading_rms_deg"] = _rms(dh)
        ev = nav["vn_ms"].to_numpy() - np.interp(t, tt, truth["vn_ms"].to_numpy())
        ee = nav["ve_ms"].to_numpy() - np.interp(t, tt, truth["ve_ms"].to_numpy())
        out["velocity_horizontal_rms_ms"] = _rms(np.hypot(ev, ee))
    return out
