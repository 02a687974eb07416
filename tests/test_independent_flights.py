"""The chain on the flights of another generator (../shared/data/independent), with truth.

Each flight is processed as a user would (its aircraft.toml, which says nothing of the
IMU's biases or of how the triads sample, and its sounding) and compared with its truth by
``validation.independent`` at the products' own time stamps. Tolerances are the issue's
targets (``validation.independent.TARGETS``), not loosened: horizontal wind 0.15 m/s level
and 0.30 m/s in orbits, vertical 0.10 m/s, heading 0.05 deg, static temperature 0.05 degC
level and 0.10 degC in climbs; every stage ok; the carrier-phase sign each flight's
receiver uses (+1 on indep101, -1 on indep102) found from the data; the navigation's
stamps on the truth's time within the 2.5 ms step of the search (the carrier phase's clock
offset, found by filter 2 run until it settles).
"""

from __future__ import annotations

import glob

import pandas as pd
import pytest

from processing.pipeline import process
from processing.soundings import read_sounding
from tests.shared_data import data_file
from validation.independent import TARGETS, evaluate


@pytest.mark.parametrize("name,sign", [("indep101", 1), ("indep102", -1)])
def test_independent_flight_meets_the_targets(tmp_path, name, sign):
    folder = data_file("independent", name)
    soundings = [s for f in glob.glob(str(folder / "sounding*")) for s in read_sounding(f)]
    out = process([folder / "drive"], tmp_path, aircraft=folder / "aircraft.toml",
                  soundings=soundings)
    assert len(out) == 1
    r = evaluate(out[0].folder, pd.read_parquet(folder / "truth.parquet"))
    assert r["phase_sign"] == sign
    assert set(r["stages"].values()) == {"ok"}, r["stages"]
    assert abs(r["clock_offset_ms"]) <= 2.5
    failed = {k: (round(r[k], 4), v) for k, v in TARGETS.items()
              if r[k] is not None and not r[k] <= v}
    assert not failed, failed


def test_housing_constants_from_the_flight_when_not_declared(tmp_path):
    """indep101 with lambda_e and alpha_housing removed from its aircraft.toml: the stage
    fits them on its one calibration leg and on the climb and descent through the same
    heights (their hysteresis). Measured: lambda_e 0.0170 (true 0.0155), alpha 0.347
    (0.369), static temperature error 0.057 degC RMS in the air (0.046 with the declared
    constants); from the leg alone, whose air wanders by 0.16 degC, lambda_e 0.0207 and
    0.113 degC. Tolerances: lambda_e within 15 % and alpha within 0.05 (the leg's air
    limits them), the temperature within 0.07 degC and better than the leg alone."""
    import tomllib

    import numpy as np
    import tomli_w

    from processing.config import load_aircraft
    from processing.ingest.flights import ingest
    from processing.pipeline import FlightState, run_flight
    from processing.temperature.product import TemperatureOptions, temperature_stage

    folder = data_file("independent", "indep101")
    declared = tomllib.loads((folder / "aircraft.toml").read_text())
    for key in ("lambda_e", "alpha_housing"):
        declared["temperature"].pop(key, None)
    (tmp_path / "aircraft.toml").write_text(tomli_w.dumps(declared))
    cfg = load_aircraft(tmp_path / "aircraft.toml")
    flight = ingest(folder / "drive", bus_path=cfg.dbc,
                    min_latency_s=cfg.gps_min_latency_ms / 1e3).flights[0]
    state = FlightState(flight, cfg)
    run_flight(state)
    truth = pd.read_parquet(folder / "truth.parquet")

    def error_c() -> float:
        tp = state.products["temperature"]
        t = tp["gps_time_s"].to_numpy()
        err = tp["static_temperature_c"].to_numpy() - np.interp(t, truth["gps_time_s"],
                                                                truth["sat_degC"])
        air = np.interp(t, truth["gps_time_s"], truth["airborne"].astype(float)) > 0.5
        return float(np.sqrt(np.nanmean(err[air] ** 2)))

    rep = state.report["temperature"]
    assert rep["parameter_source"]["lambda_e"] == "estimated"
    assert len(rep["estimate"]["profiles"]) == 2
    assert rep["lambda_e"] == pytest.approx(0.0155, rel=0.15)
    assert rep["alpha"] == pytest.approx(0.369, abs=0.05)
    with_profiles = error_c()
    assert with_profiles < 0.07
    temperature_stage(state, TemperatureOptions(housing_fit_profiles=False))
    assert state.report["temperature"]["estimate"]["profiles"] == []
    assert error_c() > with_profiles


def test_an_effect_the_flight_cannot_find_is_named_with_the_size_it_could(tmp_path):
    """indep102 (a 13-minute turbulence leg, few heading changes) with its probe's B0
    declared 0.4 deg off and the beta offset left out of the model: the loop adds nothing
    (p 0.029 against 0.01; 0.444 +- 0.18 deg measured), and the diagnosis says that this
    flight would only have found an offset from about 0.47 deg, instead of staying silent.
    The limit is z(1 - 0.005) times the estimate's std, so it must exceed the std twice
    over and the 0.05 deg negligible size."""
    import tomllib

    import tomli_w

    from processing.config import load_aircraft
    from processing.diagnostics.run import diagnose_flight
    from processing.ingest.flights import ingest
    from validation.closed_loop import INDEPENDENT, MODEL_OVERRIDE, independent_truth

    folder = data_file("independent", "indep102")
    effect, spoil, _, _ = INDEPENDENT["beta offset -0.4 deg"]
    data = tomllib.loads((folder / "aircraft.toml").read_text())
    data["model"].update(MODEL_OVERRIDE)
    spoil(data)
    data["model"].pop(effect, None)
    (tmp_path / "aircraft.toml").write_text(tomli_w.dumps(data))
    cfg = load_aircraft(tmp_path / "aircraft.toml")
    flight = ingest(folder / "drive", bus_path=cfg.dbc,
                    min_latency_s=cfg.gps_min_latency_ms / 1e3).flights[0]
    doc = diagnose_flight(flight, cfg, independent_truth(folder), tmp_path / "report")
    assert not doc["iterations"]
    [limit] = [d for d in doc["detection_limits"] if d["effect"] == effect]
    assert limit["detectable_from"] > max(2.0 * limit["std"], limit["negligible"])
    assert 0.3 < limit["detectable_from"] < 1.0
    page = (tmp_path / "report" / "report.html").read_text()
    assert "could not have found them" in page and effect in page


@pytest.fixture(scope="module")
def indep102_as_declared() -> dict:
    """The loop on indep102 as declared (``validation.closed_loop.run_independent``)."""
    from validation.closed_loop import run_independent

    return run_independent(data_file("independent", "indep102"), "as declared")


@pytest.mark.parametrize(("case", "tolerance"), [("antennas 0.4 m aft", 0.1),
                                                 ("ADP frames 40 ms late", 5.0),
                                                 ("GPS lag not modelled", 5.0)])
def test_a_left_out_value_on_the_turbulence_leg_is_found_first_and_the_wind_as_declared(
        case, tolerance, indep102_as_declared):
    """indep102 with both antennas declared 0.4 m forward of where they are, with its ADP
    frames stamped 40 ms after their samples (the ADP delay left out), or with the GPS lag
    left out of the model: the loop names that effect first, within the issue's
    tolerance: antennas 0.1 m (0.404 measured), ADP delay 5 ms (41.02), and the lag within
    5 ms of filter 1's own estimate with the lag modelled (the generator's truth file has
    no lag: 19.95 ms, both); the true wind errors after the loop within 10 % (+ 5 mm/s) of
    the flight as declared (h 0.062, w 0.047 m/s; the lag left out starts at 0.093 and
    0.063, the ADP delay at 0.558 and 0.375)."""
    from processing.config import load_aircraft
    from processing.diagnostics.flight_chain import FlightChain
    from processing.ingest.flights import ingest
    from validation.closed_loop import WITHIN, WITHIN_FLOOR, run_independent

    folder = data_file("independent", "indep102")
    declared = indep102_as_declared
    row = run_independent(folder, case)
    assert row["first_ok"], row["found"]
    if row["truth"] is not None:
        assert row["estimate"] == pytest.approx(row["truth"], abs=tolerance)
    else:
        cfg = load_aircraft(folder / "aircraft.toml")
        flight = ingest(folder / "drive", bus_path=cfg.dbc,
                        min_latency_s=cfg.gps_min_latency_ms / 1e3).flights[0]
        nav = FlightChain(flight, None, probe_window_s=None).run(cfg).extra["state"] \
            .report["navigation"]
        assert row["estimate"] == pytest.approx(nav["smoothed_gps_lag_ms"]["mean"],
                                                abs=tolerance)
    for metric, floor in zip(("wind_horizontal_rms_ms", "wind_vertical_rms_ms"),
                             WITHIN_FLOOR, strict=False):
        assert row["after"][metric] <= (1.0 + WITHIN) * declared["before"][metric] + floor, \
            (metric, row["after"], declared["before"])
