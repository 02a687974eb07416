"""The closed loop: run, diagnose, add the effect the data ask for, rerun, until nothing is left.

The loop works on any :class:`Chain`: something that processes a flight under a
configuration and returns its residual streams (and, when truth is known, the true errors of
its products). Candidates come from an effect catalogue (:mod:`processing.diagnostics.catalogue`
for the flightmet chain); each says which parameters it has, how to nudge them in a
configuration and how to add the effect once it is found.

Per iteration:

1. every candidate not yet in the model is probed: one rerun per parameter with the
   parameter nudged, giving its sensitivity through the whole chain;
2. each is scored (:mod:`processing.diagnostics.score`); a candidate is significant when
   its score-test p-value is below ``alpha / (number of candidates)`` (Bonferroni: the chance
   of any false alarm in an iteration stays under ``alpha``), it explains at least
   ``min_explained`` of the residual power, and, where the effect has a negligible size, its
   refined estimate (step 3) exceeds that size at the same level;
3. the significant candidate that explains most is added with its estimate, the chain is
   rerun, and the before/after figures are recorded; values added in earlier iterations
   (calibrations, positions, delays) are refined again with the new effect in the model,
   because a confounded parameter found first takes up part of the one found later;
4. the loop stops when no candidate is significant, and lists the streams whose tests still
   fail as structure that no catalogued effect explains, with where it lives (stream,
   component, band, manoeuvre, the aircraft motion it follows), and the candidates whose
   streams ask for different values of them (the nearest catalogued effect, with the
   disagreement stated). Streams of a stage that reports itself degraded are neither tested
   nor listed as unexplained: they are listed under ``degraded``, unless a state effect,
   switched on, brings the stage back (:func:`repair_probes`): then it is tested there.
"""

from __future__ import annotations

import copy
import logging
import os
import pickle
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from scipy import stats

from processing.diagnostics.residual_tests import ResidualStream, stream_tests
from processing.diagnostics.score import (
    ScoreResult,
    by_stream,
    confounding,
    disagreement,
    score_test,
    sensitivity,
)

log = logging.getLogger(__name__)


class Chain(Protocol):
    """What the loop needs from a processing chain."""

    def run(self, config: Any, changed: str | None = None) -> ChainRun:
        """Process under ``config``; ``changed`` names the effect that differs from the last
        run, so a chain may rerun only the stages it touches."""


@dataclass
class ChainRun:
    """The outcome of one run: residual streams and, with truth, the true errors."""

    streams: dict[str, ResidualStream]
    true_error: dict | None = None
    extra: dict = field(default_factory=dict)
    #: streams whose stage is degraded or failed -> why: evidence of the stage's trouble,
    #: not of missing physics, so no candidate is tested in them
    degraded: dict[str, str] = field(default_factory=dict)


@dataclass
class Candidate:
    """An effect the loop can test and add."""

    name: str
    parameters: list[str]  # names with units, e.g. "ms"
    eps: list[float]  # nudge per parameter, in the parameter's unit
    streams: list[str]  # residual streams its signature lives in
    signature: str  # one line: what it looks like in the residuals
    nudge: Any  # (config, values: dict) -> config with the effect at these values
    add: Any  # (config, estimate: dict) -> config with the effect in the model
    in_model: Any  # (config) -> bool
    #: (config) -> config with a model option switched on; probed as a parameter "on"
    #: (eps = 1), and the continuous parameters are then nudged from the switched-on model
    prepare: Any = None
    #: (model estimates dict) -> parameters, for effects added as states the model then
    #: estimates itself (its own estimate is better than one Gauss-Newton step)
    model_estimate: Any = None
    #: largest physically plausible |value| per parameter: an estimate beyond it means the
    #: residual's structure is not this effect, however well it correlates
    bounds: dict = field(default_factory=dict)
    #: size per parameter below which the effect changes the products by less than their
    #: noise: the loop asks whether the effect exceeds it, not merely whether it is non-zero
    #: (a stream precise enough makes any tiny imperfection significant)
    negligible: dict = field(default_factory=dict)
    #: (model estimates dict) -> spread per parameter of the model's own estimate over the
    #: flight, for the negligible-size test of an effect added as a state
    model_spread: Any = None
    #: True when ``add`` puts the estimated value in the model (a calibration, a position,
    #: a known delay) rather than a state the model estimates itself: such values are
    #: re-estimated when a later effect joins, because confounded parameters shift
    value_added: bool = False
    #: where ``bounds`` come from: the reference installation, or a configuration file
    bounds_source: str = "reference installation"
    #: (config, ChainRun) -> dict or None: how far the signature coincides with a state
    #: the model already estimates (which takes up part of the effect), for the report
    state_confounding: Any = None
    #: (config, chain) -> (values, std, details) or None: the effect's own estimator on the
    #: flight (the paper's calibration fit of the recovery factor), used instead of the
    #: Gauss-Newton steps once the score test has found the effect; None: not possible here
    direct_estimate: Any = None
    #: True when ``add`` makes the effect states the model estimates itself (sensor errors,
    #: the GPS lag): its plausibility is then judged on the model's own estimate once added
    added_as_states: bool = False

    def plausible(self, values: dict) -> bool:
        return all(abs(values.get(k, 0.0)) <= b for k, b in self.bounds.items())

    def at_bound(self, values: dict) -> bool:
        """Some parameter at the edge of its plausible range."""
        return any(abs(values.get(k, 0.0)) >= 0.999 * b for k, b in self.bounds.items())

    def range_text(self) -> str:
        """The plausible range and where it comes from, for the report."""
        rng = ", ".join(f"|{k}| <= {b:g}" for k, b in self.bounds.items())
        return f"plausible {rng} ({self.bounds_source}; [plausibility] in aircraft.toml)"

    def margin_p_value(self, res: ScoreResult) -> float:
        """One-sided p-value that some parameter exceeds its negligible size (1 if none
        is set: then only the score test decides)."""
        if not self.negligible:
            return 0.0
        ps = []
        for k, size in self.negligible.items():
            est, sd = res.parameters.get(k, np.nan), res.uncertainty.get(k, np.nan)
            if np.isfinite(est) and np.isfinite(sd) and sd > 0:
                # t with the long-run variance's degrees of freedom (normal for a state's)
                ps.append(float(stats.t.sf((abs(est) - size) / sd, res.variance_dof)))
        # the uncertainty is that of the better of the score's variances: Bonferroni again
        return min(1.0, res.variance_choices * min(ps)) if ps else 1.0

    def beyond_negligible_p(self, res: ScoreResult, in_model=None) -> float:
        """``margin_p_value`` of the refined estimate; for an effect added as a state whose
        model reports its own estimate (``in_model``), also of that estimate with its spread
        over the flight, the smaller of the two doubled (Bonferroni over the two): the
        Gauss-Newton step about zero falls short of a large lag whose epochs the filter
        gates, while the state, once in the model, estimates it whole."""
        p = self.margin_p_value(res)
        if not self.negligible or in_model is None or self.model_estimate is None \
                or self.model_spread is None:
            return p
        est, spread = self.model_estimate(in_model), self.model_spread(in_model)
        model = ScoreResult(self.name, est, spread, 0.0, 0, 1.0, 0.0, 0.0, 0, [])
        return min(1.0, 2.0 * min(p, self.margin_p_value(model)))

    def names(self) -> list[str]:
        return (["on"] if self.prepare else []) + list(self.parameters)


def summarise(run: ChainRun) -> dict:
    """Residual RMS, NIS and whiteness per stream, as the report shows them."""
    out = {"innovation_rms": {}, "nis": {}, "whiteness_p": {}}
    for name, st in run.streams.items():
        t = stream_tests(st)
        out["innovation_rms"][name] = {c: v["rms"] for c, v in t["components"].items()}
        out["nis"][name] = t["nis"].get("mean_nis")
        out["whiteness_p"][name] = {c: v["ljung_box"]["p_value"]
                                    for c, v in t["components"].items()}
    if run.true_error is not None:
        out["true_error"] = run.true_error
    return out


def probe(chain: Chain, config: Any, base: ChainRun, cand: Candidate,
          at: dict | None = None, switch: bool = True):
    """Nudged runs of one candidate and its score (None if it has no usable signature).

    ``at`` is the point of the continuous parameters (zero for an absent effect);
    ``switch`` False probes only the continuous parameters (the option already on).
    """
    nudged, refs, eps, names = [], [], [], []
    ref = base
    if cand.prepare is not None and switch:
        run_on = chain.run(cand.prepare(config), changed=cand.name)
        nudged.append(run_on.streams)
        refs.append(base.streams)
        eps.append(1.0)
        names.append("on")
        ref = run_on
    at = at or dict.fromkeys(cand.parameters, 0.0)
    for pname, e in zip(cand.parameters, cand.eps, strict=True):
        values = dict(at)
        values[pname] = at[pname] + e
        run = chain.run(cand.nudge(config, values), changed=cand.name)
        nudged.append(run.streams)
        refs.append(ref.streams)
        eps.append(e)
        names.append(pname)
    chain.run(config, changed=cand.name)  # back to the current model's state
    usable = [s for s in cand.streams if s not in base.degraded]
    sens = sensitivity(base.streams, nudged, eps, usable, refs=refs)
    if sens.z0.size == 0 or not np.any(sens.g):
        return None, sens
    res = score_test(cand.name, names, sens)
    res.by_stream = by_stream(cand.name, names, sens)
    return res, sens


#: what forked probe workers read: (chain, config, base run, candidates); set in the parent
#: just before it forks, so nothing of it is pickled
_FORKED: tuple | None = None


def _probe_forked(k: int):
    """One candidate's probe in a forked worker, with the chain runs it cost."""
    chain, config, base, pending = _FORKED
    runs0 = getattr(chain, "runs", 0)
    stage_runs0 = dict(getattr(chain, "stage_runs", {}))
    seconds0 = dict(getattr(chain, "stage_seconds", {}))
    res, sens = probe(chain, config, base, pending[k])
    cost = None
    if hasattr(chain, "stage_runs"):
        cost = (chain.runs - runs0,
                {n: v - stage_runs0.get(n, 0) for n, v in chain.stage_runs.items()},
                {n: v - seconds0.get(n, 0.0) for n, v in chain.stage_seconds.items()})
    return res, sens, cost


def fork_map(fn, n: int, workers: int) -> list:
    """``[fn(k) for k in range(n)]`` computed in ``workers`` forked children.

    Plain ``os.fork``: a daemonic process (a Celery prefork pool process) may fork, though
    multiprocessing refuses it children. Each child starts from the parent's memory (the
    chain and its stage cache), computes every ``workers``-th item, pickles its results
    into a pipe and leaves with ``os._exit`` (no cleanup of the parent's resources, such as
    a broker connection, runs in it). A child's failure is raised in the parent.
    """
    children = []
    for w in range(workers):
        r, wfd = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child
            os.close(r)
            try:
                payload = ("ok", [(k, fn(k)) for k in range(w, n, workers)])
            except Exception as exc:  # noqa: BLE001 - sent to the parent, which raises it
                payload = ("error", f"{type(exc).__name__}: {exc}")
            with os.fdopen(wfd, "wb") as f:
                pickle.dump(payload, f)
            os._exit(0)
        os.close(wfd)
        children.append((pid, r))
    results, errors = {}, []
    for pid, r in children:
        with os.fdopen(r, "rb") as f:
            data = f.read()
        os.waitpid(pid, 0)
        if not data:
            errors.append(f"probe worker {pid} ended without a result")
            continue
        status, payload = pickle.loads(data)
        if status == "ok":
            results.update(payload)
        else:
            errors.append(f"probe worker {pid}: {payload}")
    if errors:
        raise RuntimeError("; ".join(errors))
    return [results[k] for k in range(n)]


def probe_all(chain: Chain, config: Any, base: ChainRun, pending: list[Candidate],
              workers: int = 1) -> list[tuple]:
    """``probe`` of every pending candidate: (candidate, result, sensitivity) in order.

    With ``workers`` > 1 the candidates are probed in forked processes (:func:`fork_map`:
    each starts from the parent's chain, its stage cache included, and the results are the
    same as serial ones), also in a daemonic Celery pool process; the chain runs and stage
    executions they cost are added to the parent chain's counters. Where fork is not
    available the probes run serially.
    """
    global _FORKED
    n = min(int(workers), len(pending))
    if n <= 1 or not hasattr(os, "fork"):
        return [(c, *probe(chain, config, base, c)) for c in pending]
    log.info("probing in forked workers", extra={"workers": n, "candidates": len(pending)})
    _FORKED = (chain, config, base, pending)
    try:
        out = fork_map(_probe_forked, len(pending), n)
    finally:
        _FORKED = None
    for _, _, cost in out:
        if cost is not None:
            chain.runs += cost[0]
            chain.stage_runs.update(cost[1])
            for name, sec in cost[2].items():
                chain.stage_seconds[name] += sec
    return [(c, res, sens) for c, (res, sens, _) in zip(pending, out, strict=True)]


def repair_probes(chain: Chain, config: Any, base: ChainRun, pending: list[Candidate],
                  probed: set[str]) -> list[tuple]:
    """Candidates whose every stream is degraded, tested on those streams when adding the
    effect brings the stage back: (candidate, result, sensitivity, streams repaired).

    A stage that degrades because an effect is missing (a 200 deg/h gyro bias left out
    breaks filter 2's fixes) hides the very residuals that would show the effect. The
    fallback's own residuals (filter 1's innovations without fixes) are still evidence of
    filter 1's model, so a state effect (not a value added) is probed on them, but only
    when switching it on makes the degraded stage ok: a stage that fails for reasons of its
    own is repaired by nothing, and nothing is added for it.
    """
    out = []
    for cand in pending:
        hidden = [s for s in cand.streams if s in base.degraded]
        if cand.name in probed or cand.value_added or not hidden:
            continue
        on = cand.prepare(config) if cand.prepare is not None else \
            cand.add(config, dict.fromkeys(cand.parameters, 0.0))
        run_on = chain.run(on, changed=cand.name)
        repaired = [s for s in hidden if s not in run_on.degraded]
        chain.run(config, changed=cand.name)
        if not repaired or any(s not in base.degraded for s in run_on.degraded):
            continue
        open_base = copy.copy(base)
        open_base.degraded = {k: v for k, v in base.degraded.items() if k not in repaired}
        res, sens = probe(chain, config, open_base, cand)
        if res is not None:
            out.append((cand, res, sens, repaired))
    return out


def untestable_entry(cand: Candidate, base: ChainRun) -> dict:
    """Why a candidate has no usable signature on this flight, stream by stream: absent
    (the flight lacks what makes it: no calibration legs, no carrier phase), degraded, or
    present but not moved by the effect."""
    why = {}
    for name in cand.streams:
        if name not in base.streams:
            why[name] = "absent on this flight"
        elif name in base.degraded:
            why[name] = f"degraded ({base.degraded[name]})"
        else:
            why[name] = "not changed by the effect"
    return {"effect": cand.name, "streams": why}


def rss_on_common_samples(a: ChainRun, b: ChainRun, streams: list[str]) -> tuple[float, float]:
    """Sums of squared normalised residuals of two runs over a candidate's streams, each
    stream taken on the sample times valid in both.

    A filter's gate admits or rejects an epoch or two as the configuration moves, and one
    epoch near the gate carries a z^2 of 10-20: sums over each run's own samples then jump
    by more than a step of the parameter changes them (calibration flight, antennas 0.3 m
    off: 8 epochs over 0.3 m moved the sum by 200 where the lever arm's own curvature gave
    35 per 0.1 m), and a line search on them stalls. Compared on the same samples, the two
    sums differ by what the parameter changes.
    """
    sa = sb = 0.0
    for n in streams:
        if n not in a.streams or n not in b.streams:
            continue
        x, y = a.streams[n], b.streams[n]
        common, ia, ib = np.intersect1d(x.time_s[x.valid()], y.time_s[y.valid()],
                                        assume_unique=False, return_indices=True)
        if not common.size:
            continue
        za, zb = x.normalised[x.valid()][ia], y.normalised[y.valid()][ib]
        sa += float(np.sum(za**2))
        sb += float(np.sum(zb**2))
    return sa, sb


def refine(chain: Chain, config: Any, cand: Candidate, res: ScoreResult, steps: int = 4):
    """Gauss-Newton steps on the winner's continuous parameters until a step is < 0.1 sigma.

    The first estimate comes from sensitivities at zero; where the chain reacts
    non-linearly (filters re-weighting, gates) a few steps about the estimate finish it.
    A step that does not lower the residual power is halved (a line search), and the
    estimate is kept inside the effect's plausible range. A model option the candidate
    switches on stays on while its parameters are refined. A candidate with its own
    estimator (``direct_estimate``) takes that estimate instead, where it can be made.
    """
    estimate = {k: res.parameters[k] for k in cand.parameters}
    direct = cand.direct_estimate(config, chain) if cand.direct_estimate is not None else None
    if direct is not None:
        values, std, details = direct
        res.direct = {**details, "score_estimate": dict(estimate),
                      "score_uncertainty": {k: res.uncertainty.get(k) for k in estimate}}
        estimate = {k: float(values[k]) for k in cand.parameters}
        res.uncertainty.update({k: float(std[k]) for k in cand.parameters})
        res.variance_dof = float("inf")
    elif cand.parameters:
        run = chain.run(cand.nudge(config, estimate), changed=cand.name)
        for _ in range(steps):
            # Nudged from the model without the effect: a nudge adds its values to the
            # configuration it is given, so giving it the trial would count them twice.
            step, _ = probe(chain, config, run, cand, at=estimate, switch=False)
            if step is None:
                break
            res.uncertainty.update(step.uncertainty)
            res.variance_dof = step.variance_dof
            scale = 1.0
            for _ in range(4):
                new = {k: estimate[k] + scale * step.parameters[k] for k in estimate}
                new = {k: float(np.clip(v, -cand.bounds.get(k, np.inf),
                                        cand.bounds.get(k, np.inf))) for k, v in new.items()}
                new_run = chain.run(cand.nudge(config, new), changed=cand.name)
                rss, new_rss = rss_on_common_samples(run, new_run, cand.streams)
                if new_rss <= rss:
                    break
                scale *= 0.5
            else:
                break
            estimate, run = new, new_run
            if all(abs(scale * step.parameters[k]) < 0.1 * max(step.uncertainty[k], 1e-12)
                   for k in estimate):
                break
    res.parameters.update(estimate)
    config = cand.add(config, estimate)
    run = chain.run(config, changed=cand.name)
    return config, run, res


def in_model_values(cand: Candidate, run: ChainRun) -> dict | None:
    """The model's own estimate of an effect it carries as states, by parameter name (None
    for an effect added as a value, or where the model reports none)."""
    if not cand.added_as_states or not cand.parameters:
        return None
    est = run.extra.get("estimates", {}).get(cand.name)
    if est is not None and cand.model_estimate is not None:
        return {k: float(v) for k, v in cand.model_estimate(est).items()}
    if not isinstance(est, list) or len(est) != len(cand.parameters):
        return None
    return {k: float(v) for k, v in zip(cand.parameters, est, strict=True)}


def unexplained(run: ChainRun, p_floor: float = 1e-6, min_r: float = 0.2,
                min_bias: float = 0.05, air_response: list | None = None) -> list[dict]:
    """Streams whose residuals still fail, named by stream, component, band and manoeuvre.

    A stream with a predicted covariance (filter innovations) fails when its NIS is well
    above what the filter predicts; any stream fails when its mean is significantly off zero
    (standard error from the effective sample size) by at least ``min_bias`` of its std
    (a 4-hour record makes a hundredth of a std significant), or when it follows the aircraft's own
    motion (a correlation of at least ``min_r`` with a body rate or an acceleration). Colour
    alone is not a failure here: residuals of smoothed processes and of the air's own
    turbulence are coloured by nature; it is named where a failure is reported. Streams of a
    degraded stage are left out (:func:`degraded_list` names them). A correlation with the
    sign the air itself gives (a stream's ``air_response``: the vertical wind with the
    vertical acceleration, the aircraft's response to gusts) is not a failure; it goes to
    ``air_response`` when a list is given, for the report to state.
    """
    out = []
    for name, st in run.streams.items():
        if name in run.degraded:
            continue
        t = stream_tests(st)
        nis = t["nis"]
        predicted = "std" not in st.meta
        bad_nis = predicted and nis and nis["p_value"] < p_floor and \
            nis["mean_nis"] > 2.0 * nis["expected"]
        biased = [c for c, v in t["components"].items()
                  if v["mean"] and v["mean"]["p_value"] < p_floor
                  and abs(v["mean"]["mean"]) >= min_bias]
        air = st.meta.get("air_response", {})
        # the stream's expected motions are already partialled out by stream_tests
        motion = [m for m in t["motion"] if m["p_value"] < p_floor and abs(m["r"]) >= min_r]
        by_air = [{**m, "why": "sign"} for m in motion
                  if np.sign(m["r"]) == air.get((m["component"], m["column"]), 0)]
        motion = [m for m in motion if not any(m["column"] == a["column"] and
                                               m["component"] == a["component"]
                                               for a in by_air)]
        if motion and "still_air" in st.meta:
            motion, turbulent = in_still_air(st, motion, p_floor, min_r)
            by_air += turbulent
        if air_response is not None:
            air_response.extend({"stream": name, **m} for m in by_air)
        if not (bad_nis or biased or motion):
            continue
        out.append(_failure(name, t, bad_nis, biased, motion, p_floor))
    return out


#: still-air samples (1 Hz wind blocks) below which a motion correlation cannot be tested
#: apart from the air's forcing, and the p-value it must reach there (fewer samples)
MIN_STILL_AIR_SAMPLES = 300
STILL_AIR_P = 1e-3


def in_still_air(st, motion: list, p_floor: float, min_r: float) -> tuple[list, list]:
    """Split a stream's motion correlations into those that hold in still air (listed) and
    those seen only in turbulence, where the air drives the aircraft's rates (stated).

    A wind error made by the aircraft's motion is there in still air as in turbulence; the
    air's forcing is not. Returns (still-air failures, each with its still-air r and p;
    turbulence entries with ``why`` = "turbulence", the still-air RMS and samples).
    """
    rule = st.meta["still_air"]
    col = rule["column"]
    if st.context is None or col not in st.context:
        return motion, []
    level = st.context[col].to_numpy(float)
    still = np.isfinite(level) & (level < rule["below_ms"])
    gusts = float(np.sqrt(np.nanmean(level ** 2))) if level.size else float("nan")
    there = {}
    if still.sum() >= MIN_STILL_AIR_SAMPLES:
        for m in stream_tests(st.subset(still))["motion"]:
            there[(m["component"], m["column"])] = m
    kept, turbulent = [], []
    for m in motion:
        s = there.get((m["component"], m["column"]))
        if s is not None and s["p_value"] < STILL_AIR_P and abs(s["r"]) >= min_r:
            kept.append({**m, "still_air_r": s["r"], "still_air_p": s["p_value"]})
        else:
            turbulent.append({**m, "why": "turbulence", "turbulence_w_ms": gusts,
                              "still_air_samples": int(still.sum()),
                              "still_air_r": None if s is None else s["r"]})
    return kept, turbulent


def _failure(name: str, t: dict, bad_nis: bool, biased: list, motion: list,
             p_floor: float) -> dict:
    """One unexplained entry: what fails, in which band and manoeuvre, and the text."""
    nis = t["nis"]
    colored = [c for c, v in t["components"].items() if v["ljung_box"]["p_value"] < p_floor]
    manoeuvre = t["by_manoeuvre"][0]["manoeuvre"] if t["by_manoeuvre"] else None
    bands = [{"component": c, "band_hz": b["band_hz"], "power_ratio": b["power_ratio"]}
             for c, v in t["components"].items() for b in v["bands"] if b["power_ratio"] > 2.0]
    bands.sort(key=lambda b: -b["power_ratio"])
    desc = []
    if bad_nis:
        desc.append(f"NIS {nis['mean_nis']:.2f} for {nis['expected']:.0f} expected")
    if biased:
        means = ", ".join(f"{c} {t['components'][c]['mean']['mean']:+.2f} std" for c in biased)
        desc.append(f"biased ({means})")
    if motion:
        desc.append("follows the aircraft's motion (" + ", ".join(
            f"{m['component']} with {m['motion']}: r = {m['r']:+.2f}" for m in motion[:3]) + ")")
    if colored:
        desc.append(f"coloured ({', '.join(colored)})")
    where = manoeuvre or "whole record"
    if bands:
        where += "; excess power in " + ", ".join(
            f"{b['component']} {b['band_hz'][0]:.2g}-{b['band_hz'][1]:.2g} Hz" for b in bands[:3])
    return {"stream": name, "description": "; ".join(desc), "where": where,
            "manoeuvre": manoeuvre, "bands": bands[:3], "motion": motion[:3],
            "components": sorted(set(biased) | {m["component"] for m in motion}),
            "note": "structure that no catalogued effect explains"}


def degraded_list(run: ChainRun) -> list[dict]:
    """The streams left out because their stage is degraded, with the stage's reasons."""
    return [{"stream": k, "reason": v,
             "note": "a degraded stage, not missing physics: no effect is tested here"}
            for k, v in sorted(run.degraded.items())]


def _replay(config: Any, history: list, skip: int | None = None) -> Any:
    """The starting configuration with the added effects applied in order (one skipped)."""
    for k, (cand, estimate) in enumerate(history):
        if k != skip:
            config = cand.add(config, estimate)
    return config


def reestimate(chain: Chain, start: Any, history: list, results: list) -> tuple[Any, Any, list]:
    """Refine every earlier value-added effect with the later ones in the model.

    An effect found first may have taken up part of a confounded one found later (an
    antenna lever arm absorbs a GPS lag at constant speed, a flow-angle offset a mean
    pitch error): with the later effect in the model, its Gauss-Newton refinement starts
    again from its estimate. Returns the configuration, its run and what changed.
    """
    changes = []
    config, run = _replay(start, history), None
    for j, (cand, estimate) in enumerate(history[:-1]):
        if not (cand.value_added and cand.parameters):
            continue
        without = _replay(start, history, skip=j)
        res = copy.deepcopy(results[j])
        res.parameters.update(estimate)
        config, run, res = refine(chain, without, cand, res)
        new = {k: res.parameters[k] for k in cand.parameters}
        changes.append({"effect": cand.name, "before": dict(estimate), "after": new,
                        "uncertainty": {k: res.uncertainty.get(k) for k in cand.parameters}})
        history[j] = (cand, new)
        config = _replay(start, history)
    if run is None:
        return config, None, changes
    return config, chain.run(config), changes


#: a move of the flight-mean vertical wind away from zero that an addition is said to make
#: (m/s): half the vertical wind's target. The air's own mean over a flight is mostly a few
#: cm/s, so the statement is a caution, not a verdict: on the calibration grid it spoke where
#: an accelerometer cross-axis estimate worsened the true w (0.075 -> 0.134, 0.131 -> 0.208
#: m/s) and once where a gyro bias uncovered 0.084 m/s of the air's mean motion (w better)
VERTICAL_WIND_SHIFT_MS = 0.05


def vertical_wind_objection(before: ChainRun, after: ChainRun) -> str | None:
    """A sentence when an addition moves the flight-mean vertical wind away from zero by
    more than ``VERTICAL_WIND_SHIFT_MS``: the wind disagrees with the effect's estimate
    (an accelerometer's x-z non-orthogonality taken up as a pitch error does this), which
    the effect's own streams cannot see. Chains that report no wind give None."""
    w0 = before.extra.get("mean_vertical_wind_ms")
    w1 = after.extra.get("mean_vertical_wind_ms")
    if w0 is None or w1 is None or abs(w1) <= abs(w0) + VERTICAL_WIND_SHIFT_MS:
        return None
    return (f"with it the flight-mean vertical wind moves from {w0:+.3f} to {w1:+.3f} m/s, "
            f"away from zero by more than {VERTICAL_WIND_SHIFT_MS:g} m/s (the air's mean "
            f"vertical motion over a flight is mostly a few cm/s): check this estimate "
            f"against the wind")


def detection_limits(rows: list[dict], catalogue: list[Candidate], alpha: float) -> list[dict]:
    """The candidates of the last test that were not found and that this flight could not
    have found at a size that matters: for each one-parameter candidate with a negligible
    size, the smallest |value| whose estimate would reach the iteration's threshold
    (``z_(1 - threshold/2)`` times the estimate's std, t with the variance's degrees of
    freedom), listed where it exceeds the negligible size. A beta offset on a straight
    turbulence leg, whose heading hardly changes, is the case: its absence from the found
    effects says nothing about it, and the report says so instead of staying silent."""
    by_name = {c.name: c for c in catalogue}
    threshold = alpha / max(len(rows), 1)
    out = []
    for row in rows:
        cand = by_name.get(row["effect"])
        if cand is None or len(cand.parameters) != 1 or not cand.negligible \
                or row["p_value"] < threshold:
            continue
        key = cand.parameters[0]
        std = (row.get("uncertainty") or {}).get(key)
        small = cand.negligible.get(key)
        if std is None or small is None or not np.isfinite(std) or std <= 0.0:
            continue
        dof = row.get("variance_dof")
        q = 1.0 - threshold / 2.0
        z = float(stats.norm.ppf(q) if dof is None else stats.t.ppf(q, dof))
        limit = z * float(std)
        if limit > small:
            out.append({"effect": cand.name, "parameter": key,
                        "estimate": float(row["parameters"][key]), "std": float(std),
                        "p_value": float(row["p_value"]), "threshold": threshold,
                        "detectable_from": limit, "negligible": float(small)})
    return out


def closed_loop(chain: Chain, config: Any, catalogue: list[Candidate], alpha: float = 0.01,
                min_explained: float = 0.001, max_iterations: int = 6,
                on_iteration=None, runs: dict | None = None, workers: int = 1) -> dict:
    """Run the loop (see module docstring); returns the diagnosis document.

    ``on_iteration(iteration, run_before, run_after)`` is called after each addition (for
    figures); ``runs``, if given, receives the first and last ChainRun ("initial", "final");
    ``workers`` > 1 probes the candidates of an iteration in parallel (:func:`probe_all`).
    """
    run = chain.run(config)
    initial_run = run
    # A chain may probe on a part of the flight (a long flight repeats its manoeuvres).
    pchain = chain.for_probes(run) if hasattr(chain, "for_probes") else chain
    initial = summarise(run)
    start = config
    history: list = []  # (candidate, estimate) in the order added
    added_results: list = []
    iterations, tested_log, rejected, refused, negligible = [], [], [], [], []
    untestable: list[dict] = []
    for it in range(max_iterations):
        pending = [c for c in catalogue if not c.in_model(config)]
        if not pending:
            break
        results: list[tuple[Candidate, ScoreResult, Any]] = []
        pbase = run if pchain is chain else pchain.run(config)
        for cand, res, sens in probe_all(pchain, config, pbase, pending, workers):
            if res is not None:
                results.append((cand, res, sens))
            elif it == 0:
                untestable.append(untestable_entry(cand, pbase))
        repairs = {}
        if pbase.degraded:
            for cand, res, sens, fixed in repair_probes(pchain, config, pbase, pending,
                                                        {c.name for c, _, _ in results}):
                results.append((cand, res, sens))
                repairs[cand.name] = fixed
        threshold = alpha / max(len(pending), 1)
        ranked = sorted(results, key=lambda r: -r[1].explained_rss)
        tested_log.append([{"effect": c.name, "statistic": r.statistic, "p_value": r.p_value,
                            "p_by_variance": r.p_by_variance,
                            "explained_fraction": r.explained_fraction,
                            "parameters": r.parameters, "uncertainty": r.uncertainty,
                            # None: the variance is known (a normal, not a t, distribution)
                            "variance_dof": (float(r.variance_dof)
                                             if np.isfinite(r.variance_dof) else None),
                            "plausible": c.plausible(r.parameters),
                            "range": c.range_text(),
                            "beyond_negligible_p": c.margin_p_value(r),
                            "by_stream": r.by_stream,
                            "disagreement": disagreement(r.by_stream),
                            **({"repairs": repairs[c.name]} if c.name in repairs else {})}
                           for c, r, _ in ranked])
        # The negligible size is tested on the refined estimate (below): the first
        # Gauss-Newton step, taken at zero, can fall far short of a large effect (a 70 ms
        # GPS lag whose epochs the filter gates came out at 6 +- 2 ms).
        # An effect added as filter states is judged plausible on the filter's own estimate
        # once in the model (below), not on the first step about zero: six confounded gyro
        # cross-axis angles stepped to 24.9 mrad against the 20 mrad range on the
        # calibration flight (seed 102) and the effect was left out, w 0.309 m/s.
        significant = [(c, r, s) for c, r, s in ranked
                       if r.p_value < threshold and r.explained_fraction >= min_explained
                       and (c.plausible(r.parameters) or c.added_as_states)]
        log.info("diagnosis iteration", extra={
            "iteration": it, "candidates": len(results),
            "significant": [c.name for c, _, _ in significant]})
        if not significant:
            break
        added = None
        for k, (cand, res, sens) in enumerate(significant):
            new_config, new_run, res = refine(pchain, config, cand, res)
            broke = {s: why for s, why in new_run.degraded.items()
                     if s in cand.streams and (s not in pbase.degraded
                                               or s in repairs.get(cand.name, []))}
            if broke:
                # With the effect in the model the stage that makes its own evidence reports
                # itself degraded: what the effect would give is not there, so not added.
                refused.append({"effect": cand.name, "parameters": dict(res.parameters),
                                "p_value": res.p_value, "degraded": broke})
                pchain.run(config, changed=cand.name)
                continue
            beyond = cand.beyond_negligible_p(
                res, new_run.extra.get("estimates", {}).get(cand.name))
            if beyond >= threshold:
                # Significant, but not beyond the size that would change the products.
                negligible.append({"effect": cand.name, "parameters": dict(res.parameters),
                                   "uncertainty": dict(res.uncertainty),
                                   "p_value": res.p_value, "negligible": cand.negligible,
                                   "beyond_negligible_p": beyond})
                pchain.run(config, changed=cand.name)
                continue
            own = in_model_values(cand, new_run)
            if own is not None and not cand.plausible(own):
                rejected.append({"effect": cand.name, "parameters": own,
                                 "p_value": res.p_value, "range": cand.range_text(),
                                 "estimate": "the model's own estimate with the effect in it"})
                pchain.run(config, changed=cand.name)
                continue
            # A value added is the refined estimate, so one at the edge of its range is not
            # this effect. An effect added as filter states is estimated by the filter once
            # in the model: its Gauss-Newton steps through the whole chain (six confounded
            # gyro cross-axis angles) may run to an edge the filter's estimate never nears.
            at_bound = cand.value_added and cand.at_bound(res.parameters)
            if not at_bound:
                added = (k, cand, res, sens, new_config, new_run)
                break
            # Refined to the edge of its plausible range: the structure is not this effect.
            rejected.append({"effect": cand.name, "parameters": dict(res.parameters),
                             "p_value": res.p_value, "range": cand.range_text()})
            pchain.run(config, changed=cand.name)
        if added is None:
            break
        k, cand, res, sens, new_config, new_run = added
        if pchain is not chain:
            new_run = chain.run(new_config, changed=cand.name)
        conf = [{"effect": c.name, **confounding(sens, s)}
                for c, _, s in significant[k + 1:k + 4]]
        before = summarise(run)
        run_before = run
        config, run = new_config, new_run
        history.append((cand, {k: res.parameters[k] for k in cand.parameters}))
        added_results.append(res)
        changes = []
        if any(c.value_added and c.parameters for c, _ in history[:-1]):
            config, rerun, changes = reestimate(pchain, start, history, added_results)
            run = rerun if rerun is not None and pchain is chain else chain.run(config)
        iterations.append({
            "effect": cand.name,
            "signature": cand.signature,
            "parameters": res.parameters,
            "uncertainty": res.uncertainty,
            "statistic": res.statistic,
            "p_value": res.p_value,
            "threshold": threshold,
            "explained_fraction": res.explained_fraction,
            # a dedicated estimator's value and how it was made (the score's own step kept)
            **({"estimate_source": res.direct} if res.direct else {}),
            "confounded_with": [c for c in conf if c["correlation"] > 0.7],
            # the next significant candidates, however far their signatures coincide
            "confounding": conf,
            "before": before,
            "after": summarise(run),
            "in_model_estimate": run.extra.get("estimates", {}).get(cand.name),
            # its standard deviation (sensor errors carried as states): the filter's own
            # widened by the GPS velocity errors' colour, by this factor
            "in_model_uncertainty": run.extra.get("estimates", {}).get(f"{cand.name}_std"),
            "in_model_std_factor": run.extra.get("estimates", {}).get(
                f"{cand.name}_std_factor"),
            # how far the smoothed track moves over the flight (a drifting bias)
            "in_model_spread": run.extra.get("estimates", {}).get(f"{cand.name}_spread"),
            "state_confounding": (cand.state_confounding(config, run_before)
                                  if cand.state_confounding is not None else None),
            "streams": cand.streams,
            "re_estimated": changes,
            # degraded streams that this effect brought back (tested on their fallback)
            "repaired": repairs.get(cand.name, []),
            **({"estimate_note": "the Gauss-Newton estimate through the chain reached the "
                                 "edge of the plausible range; the effect is in the model "
                                 "as filter states, whose own estimate is in_model_estimate"}
               if cand.at_bound(res.parameters) else {}),
            # the streams' own estimates, when they differ: the structure is not all this
            "disagreement": "; ".join(d for d in (disagreement(res.by_stream),
                                                  vertical_wind_objection(run_before, run))
                                      if d) or None,
        })
        if cand.model_estimate is not None and iterations[-1]["in_model_estimate"] is not None:
            iterations[-1]["score_estimate"] = dict(res.parameters)
            iterations[-1]["parameters"] = cand.model_estimate(
                iterations[-1]["in_model_estimate"])
            history[-1] = (cand, dict(iterations[-1]["parameters"]))
        if on_iteration is not None:
            on_iteration(iterations[-1], run_before, run)
    air: list[dict] = []
    left = unexplained(run, air_response=air)
    for r in rejected:
        stream = ", ".join(next(c.streams for c in catalogue if c.name == r["effect"]))
        where = (f"{r['estimate']} is outside the plausible range" if r.get("estimate")
                 else "its estimate runs to the edge of the plausible range")
        left.append({"stream": stream,
                     "description": f"significant for {r['effect']} (p = {r['p_value']:.2g}) "
                                    f"but {where} {r['parameters']}: {r['range']}",
                     "where": "whole record",
                     "note": "structure that no catalogued effect explains"})
    said = {r["effect"] for r in rejected}
    for row in (tested_log[-1] if tested_log else []):
        if row["p_value"] < alpha and not row["plausible"] and row["effect"] not in said:
            left.append({"stream": ", ".join(next(c.streams for c in catalogue
                                                   if c.name == row["effect"])),
                         "description": f"correlates with the signature of {row['effect']} "
                                        f"(p = {row['p_value']:.2g}) but only at an "
                                        f"implausible value {row['parameters']}: "
                                        f"{row['range']}",
                         "where": "whole record",
                         "note": "structure that no catalogued effect explains"})
    for row in (tested_log[-1] if tested_log else []):
        if row["p_value"] < alpha and row["disagreement"] and row["plausible"]:
            left.append({"stream": ", ".join(row["by_stream"]),
                         "description": f"nearest catalogued effect {row['effect']} (p = "
                                        f"{row['p_value']:.2g}), but the streams disagree: "
                                        f"{row['disagreement']}",
                         "where": "whole record",
                         "note": "structure that no catalogued effect explains"})
    if runs is not None:
        runs.update({"initial": initial_run, "final": run})
    return {
        "iterations": iterations,
        "tested": tested_log,
        "unexplained": left,
        "degraded": degraded_list(run) + [
            {"stream": k, "reason": v, "effect": r["effect"],
             "note": f"significant for {r['effect']} (p = {r['p_value']:.2g}), but with it in "
                     f"the model this stage is degraded: not added"}
            for r in refused for k, v in r["degraded"].items()],
        "initial": initial,
        # significant, but refined to within the effect's negligible size: not added
        "negligible": negligible,
        # candidates this flight could not test: none of their streams carries them
        "untestable": untestable,
        # candidates not found whose estimate here is too uncertain to rule out a size
        # that matters (the smallest value this flight would have found)
        "detection_limits": detection_limits(tested_log[-1] if tested_log else [],
                                             catalogue, alpha),
        # motion the residuals follow with the sign the air itself gives (gust response)
        "air_response": air,
        "final_model": getattr(config, "model", None),
        # after the re-estimations: what each added effect's value ended at
        "final_estimates": {c.name: est for c, est in history},
        "alpha": alpha,
    }
