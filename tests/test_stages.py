"""The stage registry: configuration reads are recorded, and cached outputs follow them.

The closed loop reuses a stage's output for a configuration that agrees on every field the
stage read; these tests use stand-in stage functions on an empty flight, so they check the
cache's rule itself (exactly: which stages rerun), not any science.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd

from processing.config import reference_aircraft
from processing.diagnostics.flight_chain import FlightChain
from processing.stages import STAGES, read_value, stage, traced, undeclared_reads


def test_traced_configuration_records_fields_model_effects_and_whole_tables():
    cfg = reference_aircraft()
    cfg.imu = {"gyro_bias_sigma_deg_h": 10.0}
    t, reads = traced(cfg)
    assert t.models("gps_lag") and t.probe.a0_deg == cfg.probe.a0_deg
    np.testing.assert_array_equal(t.gps1_m, cfg.gps1_m)
    dict(**t.imu)
    assert reads.paths == {"model.gps_lag", "probe.a0_deg", "gps1_m", "imu"}
    # the trace is a copy: the configuration given is untouched and still hashes the same
    assert t.config_hash() == cfg.config_hash()


def test_read_values_tell_absent_from_false_and_compare_arrays():
    cfg = reference_aircraft()
    a = read_value(cfg, "model.gps_lag")
    cfg.model.pop("gps_lag")
    assert read_value(cfg, "model.gps_lag") != a
    cfg.model["gps_lag"] = False
    assert read_value(cfg, "model.gps_lag") not in (a, read_value(reference_aircraft(),
                                                                   "model.nothing"))
    assert read_value(cfg, "gps1_m") == read_value(reference_aircraft(), "gps1_m")


def _recording_stages(log: list, reads: dict):
    """Stand-in functions for the loop's stages: each reads the fields given and logs its run."""

    def make(name):
        def func(state, stage_name):
            log.append(stage_name)
            for path in reads.get(name, ()):
                read_value(state.config, path)  # reads through the traced configuration
            state.products[f"toy_{name}"] = pd.DataFrame({"x": [len(log)]})

        return func

    return {s.name: make(s.name) for s in STAGES if s.rerun_by_loop}


def test_a_stage_reruns_when_a_field_it_reads_changes_even_if_undeclared():
    """The wind stand-in reads ``gps_min_latency_ms``, which the registry does not declare
    for it: changing that field reruns the wind stage (not served stale), and nothing else."""
    log: list = []
    reads = {"navigation": ["model.gps_lag"], "wind": ["probe.a0_deg", "gps_min_latency_ms"]}
    chain = FlightChain(SimpleNamespace(streams={}, flight_id="toy"),
                        stages=_recording_stages(log, reads))
    cfg = reference_aircraft()
    chain.run(cfg)
    assert log == ["navigation", "flexure", "temperature", "wind"]
    chain.run(cfg)
    assert len(log) == 4  # all cached
    cfg2 = reference_aircraft()
    cfg2.gps_min_latency_ms += 5.0
    chain.run(cfg2)
    assert log[4:] == ["wind"]
    cfg3 = reference_aircraft()
    cfg3.model["gps_lag"] = {"ms": 50.0}
    chain.run(cfg3)
    # navigation reruns; every stage that uses its product reruns after it
    assert log[5:] == ["navigation", "flexure", "temperature", "wind"]
    assert chain.stage_runs["wind"] == 3 and chain.runs == 4


def test_undeclared_reads_are_named_and_declared_tables_cover_their_fields():
    wind = stage("wind")
    assert undeclared_reads(wind, {"probe.a0_deg", "model.probe_alpha_offset"}) == set()
    assert undeclared_reads(wind, {"gps_min_latency_ms"}) == {"gps_min_latency_ms"}
    assert [s.name for s in STAGES][:4] == ["navigation", "flexure", "temperature", "wind"]


def _nav(duration_s: float, manoeuvres_at: float | None) -> pd.DataFrame:
    """A 10 Hz navigation table flying level at 80 m/s, with one 25-minute stretch of turns,
    speed changes and a climb starting at ``manoeuvres_at`` (s)."""
    t = np.arange(0.0, duration_s, 0.1)
    roll = np.zeros(t.size)
    speed = np.full(t.size, 80.0)
    vd = np.zeros(t.size)
    if manoeuvres_at is not None:
        rel = t - manoeuvres_at
        roll[(rel > 0) & (rel < 300)] = 30.0
        roll[(rel > 300) & (rel < 600)] = 45.0
        speed += np.where((rel > 600) & (rel < 1200), 20.0 * np.sin(rel / 60.0), 0.0)
        vd[(rel > 1200) & (rel < 1500)] = -5.0
    return pd.DataFrame({"gps_time_s": 1e9 + t, "vn_ms": speed, "ve_ms": 0.0, "vd_ms": vd,
                         "roll_deg": roll})


def test_probe_window_holds_the_manoeuvres_of_a_long_flight():
    from processing.diagnostics.flight_chain import probe_window

    nav = _nav(4 * 3600.0, manoeuvres_at=7200.0)
    start, end = probe_window(nav, 2400.0)
    assert end - start == 2400.0
    # the whole 25-minute stretch of manoeuvres is inside (to the 60 s step of the search)
    assert start <= 1e9 + 7200.0 + 60.0 and end >= 1e9 + 7200.0 + 1500.0
    assert probe_window(_nav(3000.0, None), 2400.0) is None  # short flight: no window


def test_true_errors_compare_the_products_on_gps_time():
    """The loop's true errors read the products as they are written: on GPS time through
    the navigation's clock map. A wind that is exact on GPS time but stamped on a logger
    running 0.5 s late shows no error; read on the logger's axis it would (1 m/s per s)."""
    from types import SimpleNamespace

    import numpy as np
    import pandas as pd

    from processing.diagnostics.flight_chain import true_errors

    t = np.arange(0.0, 100.0, 0.05)
    truth = pd.DataFrame({"gps_time_s": t, "wind_e_ms": t, "wind_n_ms": 0.0 * t,
                          "wind_d_ms": 0.0 * t, "static_temperature_k": 280.0 + 0 * t,
                          "heading_rad": 0.0 * t, "vn_ms": 50.0 + 0 * t, "ve_ms": 0.0 * t})
    logger = t + 0.5
    wind = pd.DataFrame({"gps_time_s": logger, "u_ms": t, "v_ms": 0.0, "w_ms": 0.0,
                         "qc_flags": 0})
    state = SimpleNamespace(products={"wind": wind},
                            report={"navigation": {"clock": {"applied": True,
                                                             "delta_s": 0.5}}})
    assert true_errors(state, truth)["wind_horizontal_rms_ms"] < 0.05
    assert wind["gps_time_s"].iloc[0] == 0.5  # the product itself is left as it was
    state.report["navigation"]["clock"]["applied"] = False
    assert true_errors(state, truth)["wind_horizontal_rms_ms"] > 0.4
