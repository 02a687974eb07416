"""The closed-loop machinery on a small filter whose truth is known exactly.

The toy: a velocity integrated from a measured acceleration (with a bias the filter
estimates as a state) corrected by a lagged, noisy velocity measurement at 5 Hz. Effects:
a measurement lag (signature ~ acceleration) and an acceleration scale error (signature ~
the integral of acceleration). The filter's bias state absorbs part of either signature,
which is why sensitivities are taken through the filter.
"""

from __future__ import annotations

import html
import re
from dataclasses import dataclass, field, replace
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from processing.diagnostics.loop import (
    Candidate,
    ChainRun,
    closed_loop,
    rss_on_common_samples,
    vertical_wind_objection,
)
from processing.diagnostics.residual_tests import ResidualStream, ljung_box, stream_tests
from processing.diagnostics.run import diagnose_flight

RATE = 40.0
EPOCH = 8  # IMU samples per measurement (5 Hz)


@dataclass
class ToyConfig:
    model: dict = field(default_factory=dict)


def toy_data(seed: int, lag_s: float, scale: float, minutes: float = 8.0):
    rng = np.random.default_rng(seed)
    n = int(minutes * 60 * RATE)
    t = np.arange(n) / RATE
    # Manoeuvres: accelerations of +-2 m/s^2 lasting a few seconds, smoothly.
    acc = np.zeros(n)
    for start in rng.uniform(10, t[-1] - 20, 30):
        acc += 2.0 * rng.choice([-1, 1]) * np.exp(-0.5 * ((t - start) / 2.0) ** 2)
    vel = 100.0 + np.cumsum(acc) / RATE
    meas_acc = acc * (1.0 + scale) + 0.02 + rng.normal(0, 0.05, n)
    k = np.arange(0, n, EPOCH)
    gps = np.interp(t[k] - lag_s, t, vel) + rng.normal(0, 0.03, k.size)
    return t, meas_acc, k, gps, vel


class ToyChain:
    def __init__(self, data):
        self.data = data

    def run(self, config, changed=None):
        t, acc, k, gps, vel_true = self.data
        lag = config.model.get("lag", {}).get("ms", 0.0) / 1000.0 if isinstance(
            config.model.get("lag"), dict) else 0.0
        scale = config.model.get("scale", {}).get("ppt", 0.0) / 1000.0 if isinstance(
            config.model.get("scale"), dict) else 0.0
        a = acc / (1.0 + scale)
        x = np.array([100.0, 0.0])  # velocity, accel bias
        p = np.diag([1.0, 0.01])
        q = np.diag([(0.05 / RATE) ** 2, 1e-10])  # the true acceleration noise and a steady bias
        r = 0.03**2
        innov, std, times, est = [], [], [], np.zeros(t.size)
        j = 0
        for i in range(t.size):
            if i:
                dt = 1.0 / RATE
                x = np.array([x[0] + (a[i] - x[1]) * dt, x[1]])
                f = np.array([[1.0, -dt], [0.0, 1.0]])
                p = f @ p @ f.T + q
            est[i] = x[0]
            if j < k.size and k[j] == i:
                h = np.array([1.0, 0.0])
                pred = x[0] - (a[i] - x[1]) * lag
                nu = gps[j] - pred
                s = h @ p @ h + r
                kg = p @ h / s
                x = x + kg * nu
                p = p - np.outer(kg, h) @ p
                innov.append(nu)
                std.append(np.sqrt(s))
                times.append(t[i])
                j += 1
        stream = ResidualStream("velocity", np.array(times), np.array(innov)[:, None],
                                np.array(std)[:, None], ["v"], rate_hz=5.0)
        err = float(np.sqrt(np.mean((est[400:] - vel_true[400:]) ** 2)))
        return ChainRun({"velocity": stream}, true_error={"velocity_rms": err})


def _fixed(name, unit):
    def nudge(cfg, values):
        model = dict(cfg.model)
        model[name] = {unit: values[unit]}
        return replace(cfg, model=model)

    return nudge


def toy_catalogue():
    return [
        Candidate("lag", ["ms"], [10.0], ["velocity"], "innovation ~ acceleration",
                  _fixed("lag", "ms"), _fixed("lag", "ms"), lambda c: "lag" in c.model),
        Candidate("scale", ["ppt"], [5.0], ["velocity"], "innovation ~ integral of accel",
                  _fixed("scale", "ppt"), _fixed("scale", "ppt"),
                  lambda c: "scale" in c.model),
    ]


def test_ljung_box_flags_coloured_noise_not_white():
    rng = np.random.default_rng(0)
    white = rng.normal(size=4000)
    coloured = np.convolve(white, np.ones(5) / 5, mode="same")
    assert ljung_box(white)[1] > 1e-3
    assert ljung_box(coloured)[1] < 1e-10


@pytest.mark.parametrize("seed,lag_ms", [(1, 70.0), (2, 45.0), (3, 110.0)])
def test_loop_finds_an_undeclared_lag_and_the_error_falls(seed, lag_ms):
    """The lag is named first and estimated within 4 of its reported standard errors
    plus 5 % (the toy's first-order lag model, ``v - a lag``, reads a few percent short:
    68.1, 43.7 and 105.1 ms for 70, 45 and 110 at 0.9-1.3 ms standard errors), and the true
    error falls."""
    chain = ToyChain(toy_data(seed, lag_ms / 1000.0, 0.0))
    d = closed_loop(chain, ToyConfig(), toy_catalogue(), alpha=0.01)
    assert d["iterations"], d["tested"]
    first = d["iterations"][0]
    assert first["effect"] == "lag"
    sigma = first["uncertainty"]["ms"]
    assert 0.3 < sigma < 5.0
    assert first["parameters"]["ms"] == pytest.approx(lag_ms, abs=4 * sigma + 0.05 * lag_ms)
    assert first["after"]["true_error"]["velocity_rms"] < first["before"]["true_error"][
        "velocity_rms"]
    assert [it["effect"] for it in d["iterations"]] == ["lag"]


def test_loop_finds_two_effects_in_order():
    chain = ToyChain(toy_data(5, 0.08, 0.02))
    d = closed_loop(chain, ToyConfig(), toy_catalogue(), alpha=0.01)
    names = [it["effect"] for it in d["iterations"]]
    assert sorted(names) == ["lag", "scale"]
    # the other candidate's confounding is measured on the rows both sensitivities have
    conf = d["iterations"][0]["confounding"]
    assert [c["effect"] for c in conf] == [names[1]]
    assert 0.0 <= conf[0]["correlation"] <= 1.0
    est = {it["effect"]: it["parameters"] for it in d["iterations"]}
    unc = {it["effect"]: it["uncertainty"] for it in d["iterations"]}
    assert est["lag"]["ms"] == pytest.approx(80.0, abs=4 * unc["lag"]["ms"] + 1.0)
    assert est["scale"]["ppt"] == pytest.approx(20.0, abs=4 * unc["scale"]["ppt"] + 0.5)


def test_parallel_probes_give_the_serial_diagnosis():
    """Candidates probed in two forked workers: the same iterations, tests and estimates
    as probed one after the other."""
    import json

    docs = [closed_loop(ToyChain(toy_data(5, 0.08, 0.02)), ToyConfig(), toy_catalogue(),
                        alpha=0.01, workers=w) for w in (1, 2)]
    keys = ("iterations", "tested", "final_estimates", "unexplained")
    assert [d["effect"] for d in docs[1]["iterations"]] == \
        [d["effect"] for d in docs[0]["iterations"]] != []
    assert json.dumps({k: docs[1][k] for k in keys}, sort_keys=True, default=str) == \
        json.dumps({k: docs[0][k] for k in keys}, sort_keys=True, default=str)


def _toy_diagnosis_json(workers: int) -> str:
    import json

    d = closed_loop(ToyChain(toy_data(5, 0.08, 0.02)), ToyConfig(), toy_catalogue(),
                    alpha=0.01, workers=workers)
    return json.dumps({k: d[k] for k in ("iterations", "tested", "final_estimates",
                                         "unexplained")}, sort_keys=True, default=str)


def _in_daemon(conn) -> None:
    import os

    from processing.diagnostics.loop import fork_map

    pids = fork_map(lambda k: (k, os.getpid()), 4, 2)
    conn.send((_toy_diagnosis_json(2), os.getpid(), pids))


def test_parallel_probes_in_a_daemonic_process_run_in_forked_workers():
    """A Celery prefork pool process is daemonic and multiprocessing refuses it children;
    the probe workers are forked without it: there, two workers run in two processes other
    than the daemon and the loop gives the serial diagnosis."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_in_daemon, args=(child,), daemon=True)
    proc.start()
    got = parent.recv() if parent.poll(120) else None
    proc.join(10)
    assert proc.exitcode == 0 and got is not None
    doc, daemon_pid, pids = got
    assert doc == _toy_diagnosis_json(1)
    assert [k for k, _ in pids] == [0, 1, 2, 3]
    workers = {pid for _, pid in pids}
    assert len(workers) == 2 and daemon_pid not in workers


def test_a_failing_probe_worker_is_raised_in_the_parent():
    from processing.diagnostics.loop import fork_map

    def boom(k):
        if k == 1:
            raise ValueError("frame 7 unreadable")
        return k

    with pytest.raises(RuntimeError, match="ValueError: frame 7 unreadable"):
        fork_map(boom, 3, 2)


def test_false_alarm_rate_on_clean_data_stays_within_alpha():
    """Clean toy flights over 30 seeds at alpha = 0.05: at most 5 false alarms (the
    binomial 99.5 % bound for 30 trials at p = 0.05 is 5)."""
    alarms = 0
    for seed in range(100, 130):
        chain = ToyChain(toy_data(seed, 0.0, 0.0, minutes=4.0))
        d = closed_loop(chain, ToyConfig(), toy_catalogue(), alpha=0.05, max_iterations=1)
        alarms += bool(d["iterations"])
    assert alarms <= 5


def test_stream_tests_report_nis_and_whiteness():
    """The residual tests tell a consistent filter from one missing an effect, on the same
    data. Clean (no lag): the mean NIS of 2400 scalar innovations is within 0.85-1.15 of its
    expected 1 (chi-square(2400)/2400 has a std of 0.03; the toy's bias state settling in
    the first minute adds a few per cent) and Ljung-Box does not reject whiteness at 1 %.
    With an undeclared 100 ms lag the innovations carry the acceleration: the mean NIS is
    above 2 and both tests reject at p < 1e-6."""
    clean = stream_tests(ToyChain(toy_data(9, 0.0, 0.0)).run(ToyConfig()).streams["velocity"])
    assert clean["samples"] == 2400
    assert 0.85 < clean["nis"]["mean_nis"] < 1.15
    assert clean["components"]["v"]["ljung_box"]["p_value"] > 0.01
    lagged = stream_tests(ToyChain(toy_data(9, 0.1, 0.0)).run(ToyConfig()).streams["velocity"])
    assert lagged["nis"]["mean_nis"] > 2.0
    assert lagged["nis"]["p_value"] < 1e-6
    assert lagged["components"]["v"]["ljung_box"]["p_value"] < 1e-6


def test_values_found_first_are_re_estimated_when_a_second_effect_joins():
    """With both candidates adding their values (not states), the one found first is refined
    again once the second is in the model: the final estimates match the truth."""
    cat = [replace(c, value_added=True) for c in toy_catalogue()]
    chain = ToyChain(toy_data(5, 0.08, 0.02))
    d = closed_loop(chain, ToyConfig(), cat, alpha=0.01)
    assert sorted(it["effect"] for it in d["iterations"]) == ["lag", "scale"]
    second = d["iterations"][1]
    assert [c["effect"] for c in second["re_estimated"]] == [d["iterations"][0]["effect"]]
    final = d["final_estimates"]
    sigma = second["re_estimated"][0]["uncertainty"]["ms"]
    assert final["lag"]["ms"] == pytest.approx(80.0, abs=4 * sigma + 1.0)
    assert final["scale"]["ppt"] == pytest.approx(20.0, abs=1.5)
    assert d["final_model"]["lag"]["ms"] == pytest.approx(final["lag"]["ms"])


def test_an_effect_below_its_negligible_size_is_not_added():
    """A 10 ms lag is significant in 8 minutes of 5 Hz data (estimated 8.6 +- 1.4 ms), but
    with a negligible size of 10 ms the loop leaves it out, and says how sure it is that it
    exceeds that size."""
    data = toy_data(7, 0.010, 0.0)
    plain = closed_loop(ToyChain(data), ToyConfig(), toy_catalogue()[:1], alpha=0.01)
    assert [it["effect"] for it in plain["iterations"]] == ["lag"]
    cat = [replace(toy_catalogue()[0], negligible={"ms": 10.0})]
    d = closed_loop(ToyChain(data), ToyConfig(), cat, alpha=0.01)
    assert d["iterations"] == []
    row = d["tested"][0][0]
    assert row["p_value"] < 0.01 and row["beyond_negligible_p"] > 0.01


class DegradedToyChain(ToyChain):
    """The toy whose stage reports itself degraded: its stream shows the stage's trouble."""

    def run(self, config, changed=None):
        out = super().run(config, changed)
        out.degraded = {"velocity": "toy stage degraded (NIS 40 in 12 % of windows)"}
        out.extra["state"] = SimpleNamespace(
            products={}, report={"stages": {"toy": {"status": "degraded",
                                                    "reasons": ["NIS 40 in 12 % of windows"],
                                                    "checks": {}}}})
        return out


def test_a_degraded_stage_is_not_reported_as_an_effect_or_as_missing_physics(tmp_path):
    """A 70 ms lag that the healthy toy finds (test above) is not added when the stage that
    makes the stream is degraded; nothing is listed as unexplained, the stream is listed as
    degraded, and the report's first lines name the stage."""
    chain = DegradedToyChain(toy_data(1, 0.07, 0.0))
    doc = diagnose_flight(SimpleNamespace(flight_id="toy"), ToyConfig(), None, tmp_path,
                          candidates=toy_catalogue(), chain=chain)
    assert doc["iterations"] == [] and doc["unexplained"] == []
    assert [d["stream"] for d in doc["degraded"]] == ["velocity"]
    head = _summary_lines(tmp_path)
    assert "found: nothing" in head[0]
    assert head[-1].startswith("degraded stages: toy degraded (NIS 40 in 12 % of windows)")


def _summary_lines(folder) -> list[str]:
    """The report's first list (its summary) as plain text lines."""
    text = (folder / "report.html").read_text()
    assert text.index("<ul id='summary'>") < text.index("<h2>")  # before everything else
    block = text.split("<ul id='summary'>", 1)[1].split("</ul>", 1)[0]
    return [html.unescape(re.sub("<[^>]+>", "", li)).strip()
            for li in block.split("<li>")[1:]]


def test_report_first_lines_say_what_was_found_how_sure_and_what_is_left(tmp_path):
    chain = ToyChain(toy_data(1, 0.07, 0.0))
    doc = diagnose_flight(SimpleNamespace(flight_id="toy"), ToyConfig(), None, tmp_path,
                          candidates=toy_catalogue(), chain=chain)
    it = doc["iterations"][0]
    head = _summary_lines(tmp_path)
    assert head[0].startswith(f"found: lag ms={it['parameters']['ms']:.4g} ± ms=")
    assert f"p = {it['p_value']:.2g}" in head[0]
    assert head[2].startswith("unexplained: ")
    assert head[-1] == "degraded stages: none (every stage ok)"


def test_plausible_ranges_come_from_the_configuration():
    """The reference installation refuses 3.2 deg of alpha offset; a configuration whose
    [plausibility] allows 8 deg admits it; a wrong parameter name is an error naming it."""
    from processing.config import ConfigError, parse_aircraft
    from processing.diagnostics.catalogue import catalogue

    tables = {"positions": {"gps1": [0, 0, 0], "gps2": [0, 0, 0], "probe": [0.5, 0, 0]}}
    ref = {c.name: c for c in catalogue(parse_aircraft(tables))}
    assert not ref["probe_alpha_offset"].plausible({"deg": -3.2})
    cfg = parse_aircraft({**tables, "plausibility": {"probe_alpha_offset": {"deg": 8.0}}},
                         "uav.toml")
    own = {c.name: c for c in catalogue(cfg)}
    assert own["probe_alpha_offset"].plausible({"deg": -3.2})
    assert "uav.toml" in own["probe_alpha_offset"].range_text()
    assert own["probe_beta_offset"].bounds == ref["probe_beta_offset"].bounds
    with pytest.raises(ConfigError, match=r"\[plausibility\]\.probe_alpha_offset.*rad"):
        catalogue(parse_aircraft({**tables, "plausibility": {"probe_alpha_offset":
                                                              {"rad": 0.1}}}, "uav.toml"))
    with pytest.raises(ConfigError, match="unknown effect 'alpha'"):
        parse_aircraft({**tables, "plausibility": {"alpha": {"deg": 1.0}}}, "uav.toml")


def test_an_estimate_beyond_the_configured_range_is_refused_and_said_so():
    """The toy's 80 ms lag with a plausible range of 40 ms is not added: it is listed as
    structure no catalogued effect explains, with the range and where it came from."""
    lag = replace(toy_catalogue()[0], bounds={"ms": 40.0}, bounds_source="toy.toml")
    d = closed_loop(ToyChain(toy_data(5, 0.08, 0.0)), ToyConfig(), [lag], alpha=0.01)
    assert d["iterations"] == []
    assert any("toy.toml" in u["description"] and "|ms| <= 40" in u["description"]
               for u in d["unexplained"])
    wide = replace(lag, bounds={"ms": 200.0})
    d = closed_loop(ToyChain(toy_data(5, 0.08, 0.0)), ToyConfig(), [wide], alpha=0.01)
    assert [it["effect"] for it in d["iterations"]] == ["lag"]


class StateToyChain(ToyChain):
    """The toy whose model, once the lag is in it, reports its own estimate of it (as filter
    1 reports the sensor errors it carries as states)."""

    def __init__(self, data, own_ms: float):
        super().__init__(data)
        self.own_ms = own_ms

    def run(self, config, changed=None):
        out = super().run(config, changed)
        if "lag" in config.model:
            out.extra["estimates"] = {"lag": [self.own_ms]}
        return out


def test_an_effect_added_as_states_is_judged_on_the_models_own_estimate():
    """A lag carried as states whose first step (80 ms) exceeds a 60 ms range is still
    added when the model's own estimate once in it is plausible (50 ms), and refused, with
    the range and that it was the model's own, when that is implausible too (70 ms)."""
    lag = replace(toy_catalogue()[0], bounds={"ms": 60.0}, added_as_states=True)
    data = toy_data(5, 0.08, 0.0)
    d = closed_loop(StateToyChain(data, 50.0), ToyConfig(), [lag], alpha=0.01)
    assert [it["effect"] for it in d["iterations"]] == ["lag"]
    d = closed_loop(StateToyChain(data, 70.0), ToyConfig(), [lag], alpha=0.01)
    assert d["iterations"] == []
    said = [u["description"] for u in d["unexplained"] if "lag" in u["description"]]
    assert len(said) == 1 and "model's own estimate" in said[0] and "70.0" in said[0]
    assert "|ms| <= 60" in said[0]
    # added as a value, the first step's 80 ms is refused as before
    d = closed_loop(StateToyChain(data, 50.0), ToyConfig(),
                    [replace(lag, added_as_states=False)], alpha=0.01)
    assert d["iterations"] == []


class WindowedToyChain(ToyChain):
    """The toy probed on its first half (as a long flight is probed on a window)."""

    def __init__(self, data):
        super().__init__(data)
        t, acc, k, gps, vel = data
        half = t.size // 2
        self.window = ToyChain((t[:half], acc[:half], k[k < half], gps[k < half], vel[:half]))
        self.full_runs = 0

    def run(self, config, changed=None):
        self.full_runs += 1
        return super().run(config, changed)

    def for_probes(self, run):
        return self.window


def test_probes_on_a_window_find_the_effect_and_report_the_whole_flight():
    """Probing on half the flight finds the 70 ms lag within 4 sigma (+1 ms); the chain on
    the whole flight runs only for the start and after each addition, and the figures after
    are those of the whole flight."""
    chain = WindowedToyChain(toy_data(1, 0.07, 0.0))
    d = closed_loop(chain, ToyConfig(), toy_catalogue(), alpha=0.01)
    first = d["iterations"][0]
    assert first["effect"] == "lag"
    assert first["parameters"]["ms"] == pytest.approx(70.0, abs=4 * first["uncertainty"]["ms"]
                                                      + 1.0)
    assert chain.full_runs == 1 + len(d["iterations"])
    whole = ToyChain(chain.data).run(replace(ToyConfig(), model=d["final_model"]))
    assert first["after"]["true_error"] == whole.true_error


class TwoSensorToyChain:
    """Two velocity sensors on one toy: the first lags by the data's lag, the second not.

    A lag candidate whose signature lives in both streams: the first asks for the lag, the
    second denies it (as the wind may ask for an air-data delay that the probe's own
    accelerometers deny)."""

    def __init__(self, lagged, prompt):
        self.a, self.b = ToyChain(lagged), ToyChain(prompt)

    def run(self, config, changed=None):
        ra, rb = self.a.run(config), self.b.run(config)
        s = rb.streams["velocity"]
        second = ResidualStream("velocity_2", s.time_s, s.values, s.std, s.components,
                                rate_hz=s.rate_hz)
        return ChainRun({"velocity": ra.streams["velocity"], "velocity_2": second},
                        true_error=ra.true_error)


def test_streams_that_ask_for_different_values_are_stated():
    lag = replace(toy_catalogue()[0], streams=["velocity", "velocity_2"])
    chain = TwoSensorToyChain(toy_data(1, 0.07, 0.0), toy_data(2, 0.0, 0.0))
    d = closed_loop(chain, ToyConfig(), [lag], alpha=0.01, max_iterations=1)
    row = d["tested"][0][0]
    per = row["by_stream"]
    assert per["velocity"]["parameters"]["ms"] == pytest.approx(
        70.0, abs=4 * per["velocity"]["uncertainty"]["ms"] + 1.0)
    assert abs(per["velocity_2"]["parameters"]["ms"]) < 4 * per["velocity_2"]["uncertainty"][
        "ms"] + 1.0
    assert row["disagreement"].startswith("velocity asks for ms = ")
    said = [it.get("disagreement") for it in d["iterations"]] + [
        u["description"] for u in d["unexplained"]]
    assert any(s and "velocity_2 for" in s for s in said)


def test_a_wind_that_follows_the_pitch_rate_is_unexplained_structure_named_by_motion():
    """Residuals with 0.5 x the pitch rate (pitch oscillations at 0.1 Hz in 30 s bursts) in
    w: listed as following the pitch rate, r near the value the mix implies."""
    from processing.diagnostics.loop import unexplained

    rng = np.random.default_rng(3)
    t = np.arange(3600.0)
    q = np.where((t // 300) % 2 == 0, 2.0 * np.sin(2 * np.pi * 0.1 * t), 0.0)
    w = 0.5 * q + rng.normal(size=t.size)
    vals = np.column_stack([rng.normal(size=t.size), rng.normal(size=t.size), w])
    ctx = pd.DataFrame({"manoeuvre": np.where(q != 0, "pitch_oscillation", "level"),
                        "q_dps": q, "p_dps": rng.normal(size=t.size)})
    st = ResidualStream("wind", t, vals, np.ones_like(vals), ["u", "v", "w"], ctx, 1.0,
                        {"std": [1.0, 1.0, 1.0]})
    left = unexplained(ChainRun({"wind": st}))
    assert [u["stream"] for u in left] == ["wind"]
    m = left[0]["motion"][0]
    assert (m["component"], m["motion"]) == ("w", "pitch rate")
    # r of 0.5 q + noise with q's variance 1 (half the time 2 sin): 0.5 / sqrt(1.25) = 0.45
    assert m["r"] == pytest.approx(0.45, abs=0.05)
    assert left[0]["manoeuvre"] == "pitch_oscillation"
    assert "follows the aircraft's motion (w with pitch rate" in left[0]["description"]
    clean = ResidualStream("wind", t, rng.normal(size=vals.shape), np.ones_like(vals),
                           ["u", "v", "w"], ctx, 1.0, {"std": [1.0, 1.0, 1.0]})
    assert unexplained(ChainRun({"wind": clean})) == []


class DegradingToyChain(ToyChain):
    """The toy whose stage degrades as soon as the lag is in the model."""

    def run(self, config, changed=None):
        out = super().run(config, changed)
        if "lag" in config.model:
            out.degraded = {"velocity": "toy stage degraded (lag state diverged)"}
        return out


def test_an_effect_whose_stage_degrades_when_added_is_not_added(tmp_path):
    """The 70 ms lag is significant, but with it in the model the stage reports itself
    degraded: it is not added, and the report's first lines say why."""
    chain = DegradingToyChain(toy_data(1, 0.07, 0.0))
    doc = diagnose_flight(SimpleNamespace(flight_id="toy"), ToyConfig(), None, tmp_path,
                          candidates=toy_catalogue()[:1], chain=chain)
    assert doc["tested"][0][0]["p_value"] < 1e-6
    assert doc["iterations"] == []
    assert [(d["stream"], d["effect"]) for d in doc["degraded"]] == [("velocity", "lag")]
    assert _summary_lines(tmp_path)[-1] == (
        "degraded stages: velocity with lag in the model: toy stage degraded (lag state "
        "diverged), so it was not added")


class RepairableToyChain(ToyChain):
    """The toy whose stage degrades while the lag is missing from the model."""

    def run(self, config, changed=None):
        out = super().run(config, changed)
        if "lag" not in config.model:
            out.degraded = {"velocity": "toy stage degraded (fixes lost to outliers)"}
        return out


def test_an_effect_whose_absence_degrades_the_stage_is_found_on_the_fallback(tmp_path):
    """The stage degrades because the 70 ms lag is missing (as a 200 deg/h gyro bias left
    out breaks filter 2's fixes): switching the lag on brings the stage back, so it is
    tested on the degraded stream, found and added, and the iteration says what it
    repaired. The toy whose stage stays degraded whatever the model adds nothing (above)."""
    chain = RepairableToyChain(toy_data(1, 0.07, 0.0))
    doc = diagnose_flight(SimpleNamespace(flight_id="toy"), ToyConfig(), None, tmp_path,
                          candidates=toy_catalogue()[:1], chain=chain)
    assert [i["effect"] for i in doc["iterations"]] == ["lag"]
    assert doc["iterations"][0]["repaired"] == ["velocity"]
    assert doc["iterations"][0]["parameters"]["ms"] == pytest.approx(70.0, abs=10.0)
    assert doc["degraded"] == []


def test_motion_a_stream_carries_by_construction_is_not_unexplained():
    """A stream whose meta names a motion as expected (the rigid-wing probe residual follows
    the load factor where the wing's bending is modelled) is not listed for it."""
    from processing.diagnostics.loop import unexplained

    rng = np.random.default_rng(4)
    t = np.arange(3600.0)
    a = np.where((t // 300) % 2 == 0, 2.0 * np.sin(2 * np.pi * 0.1 * t), 0.0)
    vals = np.column_stack([rng.normal(size=t.size), 0.5 * a + rng.normal(size=t.size)])
    ctx = pd.DataFrame({"manoeuvre": "level", "accel_down_ms2": a})
    st = ResidualStream("probe_rigid", t, vals, np.ones_like(vals), ["x", "y"], ctx, 1.0,
                        {"std": [1.0, 1.0]})
    assert [u["stream"] for u in unexplained(ChainRun({"probe_rigid": st}))] == ["probe_rigid"]
    st.meta["expected_motion"] = ["accel_down_ms2"]
    assert unexplained(ChainRun({"probe_rigid": st})) == []


def test_a_motion_that_only_goes_with_the_expected_one_is_not_counted_again():
    """In a steady turn the pitch rate goes with the load factor (q = g tan(phi) sin(phi) /
    V): a rigid-wing residual that follows the load factor by construction also correlates
    with the pitch rate (indep102, turn_30: r = +0.36), and is not listed for it; a residual
    that follows the pitch rate on its own still is."""
    from processing.diagnostics.loop import unexplained

    rng = np.random.default_rng(6)
    t = np.arange(3600.0)
    load = np.where((t // 300) % 2 == 0, 0.5, -0.5) + 0.3 * rng.normal(size=t.size)
    q = 0.8 * load + 0.3 * rng.normal(size=t.size)
    ctx = pd.DataFrame({"manoeuvre": "turn_30", "accel_down_ms2": -load, "q_dps": q})
    meta = {"std": [1.0, 1.0], "expected_motion": ["accel_down_ms2"]}
    for follows, listed in ((load, False), (q - 0.8 * load, True)):
        vals = np.column_stack([rng.normal(size=t.size), 2.0 * follows +
                                rng.normal(size=t.size)])
        st = ResidualStream("probe_rigid", t, vals, np.ones_like(vals), ["x", "y"], ctx, 1.0,
                            meta)
        left = unexplained(ChainRun({"probe_rigid": st}))
        assert bool(left) is listed, left
        if listed:
            assert left[0]["motion"][0]["motion"] == "pitch rate"


class WindToyChain(ToyChain):
    """The toy with a 'vertical wind' whose flight mean the lag model moves: 1 mm/s per ms
    of lag in the model (so the lag found moves it ~0.07 m/s away from zero)."""

    def run(self, config, changed=None):
        out = super().run(config, changed)
        lag = config.model.get("lag", {}).get("ms", 0.0) if isinstance(
            config.model.get("lag"), dict) else 0.0
        out.extra["mean_vertical_wind_ms"] = 0.01 + 1e-3 * lag
        return out


def test_an_addition_that_moves_the_mean_vertical_wind_from_zero_is_said():
    d = closed_loop(WindToyChain(toy_data(1, 0.070, 0.0)), ToyConfig(), toy_catalogue())
    first = d["iterations"][0]
    assert first["effect"] == "lag"
    assert "flight-mean vertical wind moves from +0.010 to +0.0" in first["disagreement"]
    # toward zero, or by less than the shift: nothing said
    near = ChainRun({}, extra={"mean_vertical_wind_ms": 0.08})
    assert vertical_wind_objection(near, ChainRun({}, extra={"mean_vertical_wind_ms": 0.01})) \
        is None
    assert vertical_wind_objection(near, ChainRun({}, extra={"mean_vertical_wind_ms": 0.12})) \
        is None
    assert vertical_wind_objection(ChainRun({}), near) is None


def test_a_candidate_the_flight_cannot_show_is_named_not_silent(tmp_path):
    """A candidate whose only stream this flight lacks (a housing lag without calibration
    legs) has no signature to test: the diagnosis lists it with the stream and why, and the
    report's first lines say so, rather than leaving it out of the tested rows silently."""
    blind = Candidate("housing", ["s"], [1.0], ["level_legs"], "temperature ~ dT/dt",
                      _fixed("housing", "s"), _fixed("housing", "s"),
                      lambda c: "housing" in c.model)
    chain = ToyChain(toy_data(1, 0.0, 0.0))
    doc = diagnose_flight(SimpleNamespace(flight_id="toy"), ToyConfig(), None, tmp_path,
                          candidates=toy_catalogue() + [blind], chain=chain)
    assert doc["untestable"] == [{"effect": "housing",
                                  "streams": {"level_legs": "absent on this flight"}}]
    assert "housing" not in {r["effect"] for r in doc["tested"][0]}
    head = _summary_lines(tmp_path)
    assert "not testable on this flight (nothing here would show them): housing (level_legs: "\
        "absent on this flight)" in head


def test_a_vertical_wind_that_lifts_the_aircraft_is_the_air_not_an_error():
    """Turbulence drives the aircraft: an updraft raises the lift, so the vertical
    acceleration follows w with a negative accel_down (indep102: r = -0.31 for the true w,
    whose measured error is 0.019 m/s RMS). That correlation is stated as the air's, not
    listed as unexplained; the opposite sign, which no gust gives, still is."""
    from processing.diagnostics.loop import unexplained
    from processing.diagnostics.streams import AIR_RESPONSE

    rng = np.random.default_rng(5)
    t = np.arange(1800.0)
    w = rng.normal(size=t.size)
    vals = np.column_stack([rng.normal(size=t.size), rng.normal(size=t.size), w])
    meta = {"std": [1.0, 1.0, 1.0], "air_response": AIR_RESPONSE}
    for sign, listed in ((-1.0, False), (1.0, True)):
        a_down = sign * 0.6 * w + rng.normal(size=t.size)
        ctx = pd.DataFrame({"manoeuvre": "level", "accel_down_ms2": a_down})
        st = ResidualStream("wind", t, vals, np.ones_like(vals), ["u", "v", "w"], ctx, 1.0, meta)
        air: list = []
        left = unexplained(ChainRun({"wind": st}), air_response=air)
        assert bool(left) is listed
        assert bool(air) is not listed
        if not listed:
            assert (air[0]["stream"], air[0]["component"], air[0]["column"]) == \
                ("wind", "w", "accel_down_ms2")
            assert air[0]["r"] == pytest.approx(-0.6 / np.sqrt(1.36), abs=0.05)


def test_a_wind_that_follows_a_rate_only_in_turbulence_is_the_air_and_in_still_air_an_error():
    """The air drives the aircraft's rates with signs its dynamics set (the simulator's lateral
    gust with the roll rate, r = -0.26 on seed 612's leg for the truth's wind as for the
    chain's): such a correlation is stated. One that holds where the air is still, as the
    wind error a motion makes does, is listed; with no still air to test it, it is stated with
    that said."""
    from processing.diagnostics.loop import unexplained
    from processing.diagnostics.run import air_response_lines
    from processing.diagnostics.streams import AIR_RESPONSE, STILL_AIR_W_MS

    rng = np.random.default_rng(11)
    t = np.arange(2400.0)
    rough = t >= 1200  # the first 20 minutes in still air
    p = rng.normal(size=t.size)
    meta = {"std": [1.0, 1.0, 1.0], "air_response": AIR_RESPONSE,
            "still_air": {"column": "turbulence_w_ms", "below_ms": STILL_AIR_W_MS}}
    cases = {"air": (np.where(rough, 0.6, 0.0), np.where(rough, 0.6, 0.1), False),
             "error": (np.full(t.size, 0.5), np.where(rough, 0.6, 0.1), True),
             "no still air": (np.full(t.size, 0.6), np.full(t.size, 0.6), False)}
    for name, (gain, level, listed) in cases.items():
        v = gain * p + rng.normal(size=t.size)
        vals = np.column_stack([rng.normal(size=t.size), v, rng.normal(size=t.size)])
        ctx = pd.DataFrame({"manoeuvre": "level", "p_dps": p, "turbulence_w_ms": level})
        st = ResidualStream("wind", t, vals, np.ones_like(vals), ["u", "v", "w"], ctx, 1.0, meta)
        air: list = []
        left = unexplained(ChainRun({"wind": st}), air_response=air)
        assert bool(left) is listed, (name, left)
        if listed:
            m = left[0]["motion"][0]
            assert (m["component"], m["column"]) == ("v", "p_dps")
            assert m["still_air_r"] == pytest.approx(0.5 / np.sqrt(1.25), abs=0.08)
            continue
        assert [(a["component"], a["column"], a["why"]) for a in air] == \
            [("v", "p_dps", "turbulence")]
        text = air_response_lines(air)
        assert "follows the aircraft's motion in turbulence" in text
        assert ("not in its 1200 s of still air" in text) is (name == "air")
        assert ("0 s of still air, too few" in text) is (name == "no still air")


def test_the_turbulence_level_has_one_value_per_sample_on_a_record_shorter_than_its_window():
    from processing.diagnostics.streams import running_rms

    x = np.full(30, 0.3)
    level = running_rms(x, 60.0)
    assert level.shape == (30,) and np.allclose(level, 0.3)
    assert np.allclose(running_rms(np.r_[np.zeros(100), np.ones(100)], 10.0)[[0, -1]], [0, 1])


def test_a_line_search_compares_two_runs_on_the_samples_both_kept():
    """A filter's gate lets one epoch more through in the second run, with z = 5: over each
    run's own samples the second run's sum is the larger although every shared residual
    is smaller; on the shared samples it is the smaller, by what the parameter changed."""
    t = np.arange(100) * 0.2
    vals = np.full((100, 1), 1.0)
    first = ResidualStream("velocity", t, vals.copy(), np.ones_like(vals), ["e"])
    first.values[50] = np.nan  # gated out
    second = ResidualStream("velocity", t, 0.9 * vals, np.ones_like(vals), ["e"])
    second.values[50] = 5.0
    a, b = ChainRun({"velocity": first}), ChainRun({"velocity": second})
    own = [float(np.sum(r.streams["velocity"].normalised[r.streams["velocity"].valid()] ** 2))
           for r in (a, b)]
    assert own[1] > own[0]
    sa, sb = rss_on_common_samples(a, b, ["velocity", "absent"])
    assert sa == pytest.approx(99.0) and sb == pytest.approx(99 * 0.81)
