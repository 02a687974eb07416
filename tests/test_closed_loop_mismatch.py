"""The closed loop on flights that do not share the filters' models (mismatch variants).

Each case is the validation grid's first case (``python -m validation.closed_loop``: the
calibration flight, mismatch seed 100, every other effect present and declared with a user's
realistic errors): the left-out effect must be named first and estimated within the issue's
tolerance. The grid's rates over 5 seeds per magnitude are in docs/diagnostics.md; these are
single flights, so they test the path, not the rate.
"""

from __future__ import annotations

import pytest

from validation.closed_loop import CLEAN_LEFT_OUT, CLEAN_OFF, run_case, within_declared

#: (effect, value, tolerance of the estimate against the truth, in the row's units)
CASES = [
    ("gps_lag", 70.0, 5.0),  # ms (the lag's mean over the flight is the truth)
    ("antenna_lever_arm", 0.4, 0.1),  # m, fore-aft, both antennas
    ("probe_alpha_offset", 0.5, 0.1),  # deg
    ("probe_beta_offset", 0.4, 0.1),  # deg
    ("adp_time_offset", 40.0, 5.0),  # ms
    ("probe_lever_arm", 0.5, 0.1),  # m, fore-aft
    ("recovery_factor", 0.78, 0.02),  # delta from the declared 0.70
]

@pytest.mark.parametrize(("effect", "value", "tolerance"), CASES)
def test_an_undeclared_value_is_found_first_within_its_tolerance(effect, value, tolerance):
    """Found first, estimated within the tolerance, and the true wind and temperature errors
    after the loop within 10 % (+ a noise floor of 5 mm/s, 2 mK) of those with the effect
    declared at its true value (``validation.closed_loop.within_declared``)."""
    row = run_case(effect, value, 100, "calibration")
    assert row["first_ok"], row["found"]
    assert row["estimate"] == pytest.approx(row["truth"], abs=tolerance)
    target = "temperature_rms_c" if effect == "recovery_factor" else "wind_horizontal_rms_ms"
    assert row["after"][target] < row["before"][target]
    assert within_declared(row), (row["after_loop"], row["declared_true"])
    if effect == "antenna_lever_arm":
        # The lag the filter estimates is named with its confounding: 1000 / V ms of lag per
        # metre (12 ms at the calibration flight's 83 m/s), and the bound it leaves.
        c = row["state_confounding"]
        assert c["with_state"] == "gps_lag" and 8.0 < abs(c["lag_ms_per_m"]) < 20.0
        assert c["dx_std_lag_free_m"] >= c["dx_std_lag_known_m"] > 0.0


#: (effect, value): sensor errors the loop adds as filter states, mrad or mg
STATE_CASES = [("accel_bias", 8.0)]  # accel_cross_axis 4.0: 0.78 mrad against 0.61, 105 s


@pytest.mark.parametrize(("effect", "value"), STATE_CASES)
def test_an_undeclared_sensor_error_is_reported_with_an_uncertainty_that_holds(effect, value,
                                                                               monkeypatch):
    """Found first, and the filter's flight-mean estimate off the truth (in the frame the
    filter estimates it in) by at most twice its reported std, RMS over the components:
    seed 100 measured 0.145 mg against 0.30 and 0.78 mrad against 0.61. With the filter's
    own std and the truth in the simulator's body frame the cross-axis error was 4 times
    the std and more."""
    import validation.closed_loop

    monkeypatch.setattr(validation.closed_loop, "DECLARED_TRUE", False)  # not compared here
    row = run_case(effect, value, 100, "calibration")
    assert row["first_ok"], row["found"]
    assert row["state_error_rms"] < 2.0 * row["state_std_rms"], row


def test_the_recovery_factor_is_fitted_beside_the_housing_constants(tmp_path):
    """The recovery from the flight's own calibration fit with lambda_e and alpha free
    (``recovery_calibration``), so the declared housing constants' errors (here lambda_s
    +6 %, alpha +0.012) do not enter: 0.7801 for 0.78 on seed 100, where the Gauss-Newton
    step on the level leg's speed changes alone read 0.7913."""
    from processing.config import load_aircraft
    from processing.diagnostics.flight_chain import FlightChain
    from processing.ingest.flights import ingest
    from processing.simulation.run import simulate
    from processing.temperature.product import recovery_calibration

    simulate("calibration", 100, tmp_path, {"recovery_factor": 0.78}, ["recovery_factor"],
             mismatch=True)
    cfg = load_aircraft(tmp_path / "aircraft.toml")
    flight = ingest(tmp_path / "drive", bus_path=cfg.dbc,
                    min_latency_s=cfg.gps_min_latency_ms / 1e3).flights[0]
    cal = recovery_calibration(FlightChain(flight, None, probe_window_s=None)
                               .run(cfg).extra["state"])
    # a quarter of the 0.02: 0.005 is 0.02 degC at 90 m/s, the effect's negligible size
    assert cal["eta"] == pytest.approx(0.78, abs=0.005)
    assert 0.0 < cal["sigma_eta"] < 0.01 and cal["profiles"] >= 2
    assert cal["lambda_e"] == pytest.approx(0.0155, rel=0.1)


def test_an_undeclared_housing_lag_is_fitted_within_ten_percent():
    """lambda_e from the calibration legs, climb and descent within 10 % of the truth (0.8 %
    measured), with the heating efficiency held at the declared recovery factor; the
    temperature then as with the true constants (0.0150 against 0.0151 degC)."""
    row = run_case("housing_lag", 0.0155, 100, "calibration")
    assert row["first_ok"], row["found"]
    assert row["state_error_rms"] < 0.1 * row["state_truth_rms"]
    assert row["after"]["temperature_rms_c"] < 0.25 * row["before"]["temperature_rms_c"]
    assert within_declared(row), (row["after_loop"], row["declared_true"])


@pytest.mark.parametrize("seed", [475, 498, 515])
def test_a_clean_mismatch_flight_adds_nothing(tmp_path, seed):
    """Two of the clean short flights where the series variance read as equal terms added a
    flow-angle offset (+0.13 and +0.16 deg against true B0 errors of +0.005 and +0.009);
    seed 475 added a probe lever arm of -0.189 m (true +0.022) while the probe residual
    carried the interpolated IMU means' smoothing and the load factor."""
    from processing.diagnostics.run import diagnose
    from processing.simulation.run import simulate

    simulate("short", seed, tmp_path, CLEAN_OFF, CLEAN_LEFT_OUT, mismatch=True)
    doc = diagnose(tmp_path / "drive", tmp_path / "report",
                   aircraft=tmp_path / "aircraft.toml")[0]
    assert doc["iterations"] == [], [(i["effect"], i["p_value"]) for i in doc["iterations"]]
    assert {t["effect"] for t in doc["tested"][0]} >= set(CLEAN_LEFT_OUT)


def test_a_triad_rolled_against_its_declaration_does_not_move_the_probe(monkeypatch):
    """Calibration flight, mismatch seed 110: the probe triad's roll declared 0.69 deg off,
    and the probe 0.3 m aft of its declaration. The roll turns the tip's roll acceleration
    (8.4 m out, going with the yaw acceleration in turn entries) into y; with only the
    load factor taken out of probe_rigid the loop read -0.448 +- 0.008 m, and with the
    triad's z force taken out too, -0.282 +- 0.017 (``streams._without_roll_mixing``).
    Tolerance: the issue's 0.1 m."""
    import validation.closed_loop

    monkeypatch.setattr(validation.closed_loop, "DECLARED_TRUE", False)  # not compared here
    row = run_case("probe_lever_arm", -0.3, 110, "calibration")
    assert row["first_ok"], row["found"]
    assert row["estimate"] == pytest.approx(-0.3, abs=0.1)
