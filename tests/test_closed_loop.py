"""The closed loop on simulated flights carrying an effect their configuration leaves out.

Each case simulates the short scenario with every other effect present and declared, leaves
one (or two) effects out of aircraft.toml, and runs ``flightmet diagnose``'s loop: the loop
must name the missing effect first, estimate its parameter, and the true error of the
products must fall.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from processing.diagnostics.run import diagnose


def _diagnose(tmp_path, seed, effects, undeclared, alpha=0.01):
    from processing.simulation.run import simulate

    s = simulate("short", seed, tmp_path, effects, undeclared)
    fid = s["flights"][0]["flight_id"]
    docs = diagnose(tmp_path / "drive", tmp_path / "report",
                    aircraft=tmp_path / "aircraft.toml", alpha=alpha)
    return docs[0], tmp_path / "truth" / fid


def test_undeclared_gps_lag_is_found_estimated_and_removed(tmp_path):
    """GPS lag (mean 90 ms) left out: found first; the filter's lag state, once added,
    estimates the mean within 8 ms (the lag wanders +-20 ms over a 5-minute flight, and
    the estimate is what the velocity innovations see); wind and velocity errors fall."""
    doc, truth = _diagnose(tmp_path, 8, {"gps_lag": 90.0}, ["gps_lag"])
    assert doc["iterations"], doc["tested"]
    first = doc["iterations"][0]
    assert first["effect"] == "gps_lag"
    true_mean = pd.read_parquet(truth / "gps_lag.parquet").iloc[:, 1:].to_numpy().mean() * 1e3
    true_mean = true_mean if true_mean > 1.0 else true_mean * 1e3
    assert first["parameters"]["ms"] == pytest.approx(true_mean, abs=8.0)
    b, a = first["before"]["true_error"], first["after"]["true_error"]
    assert a["velocity_horizontal_rms_ms"] < 0.5 * b["velocity_horizontal_rms_ms"]
    assert a["wind_horizontal_rms_ms"] < b["wind_horizontal_rms_ms"]
    saved = json.loads((tmp_path / "report" / doc["flight_id"] / "diagnosis.json").read_text())
    assert saved["iterations"][0]["effect"] == "gps_lag"
    page = (tmp_path / "report" / doc["flight_id"] / "report.html").read_text()
    assert "gps_lag" in page and "NIS before" in page and "iteration_1.png" in page


@pytest.mark.parametrize("offset", [0.4, -0.6])
def test_undeclared_alpha_offset_is_found_and_the_vertical_wind_bias_goes(tmp_path, offset):
    """A flow-angle offset left out: found in the wind residual and estimated within
    0.15 deg. In the vertical wind an alpha offset and a mean pitch error of the navigation
    are the same tilt of the air vector, so the estimate also carries filter 1's mean pitch
    error on this 5-minute flight (about 0.1 deg); the vertical-wind bias falls below
    0.15 m/s from about TAS x offset."""
    doc, _ = _diagnose(tmp_path, 9, {"probe_alpha_offset": offset}, ["probe_alpha_offset"])
    assert doc["iterations"], doc["tested"]
    first = doc["iterations"][0]
    assert first["effect"] == "probe_alpha_offset"
    assert first["parameters"]["deg"] == pytest.approx(offset, abs=0.15)
    b, a = first["before"]["true_error"], first["after"]["true_error"]
    assert abs(b["wind_vertical_mean_ms"]) > 0.3
    assert abs(a["wind_vertical_mean_ms"]) < 0.15
    assert a["wind_vertical_rms_ms"] < b["wind_vertical_rms_ms"]


def test_undeclared_adp_delay_is_found_in_the_probe_accelerometers(tmp_path):
    """An ADP delay of 40 ms left out: the probe's own accelerometers lag the IMU's motion
    carried to the probe head (both inertial, so the air's turbulence is not in it); found
    first and estimated within 3 ms (the validation's scatter over seeds is under 1 ms);
    the wind errors fall."""
    doc, _ = _diagnose(tmp_path, 100, {"adp_time_offset": 40.0}, ["adp_time_offset"])
    assert doc["iterations"], doc["tested"]
    first = doc["iterations"][0]
    assert first["effect"] == "adp_time_offset"
    assert first["parameters"]["ms"] == pytest.approx(40.0, abs=3.0)
    b, a = first["before"]["true_error"], first["after"]["true_error"]
    assert a["wind_horizontal_rms_ms"] < 0.5 * b["wind_horizontal_rms_ms"]
    assert a["wind_vertical_rms_ms"] < b["wind_vertical_rms_ms"]


def test_undeclared_probe_lever_arm_is_found_and_estimated(tmp_path):
    """The probe head 0.5 m aft of its declared position: the probe accelerometers carry
    dw/dt x dr beyond the IMU's prediction; found first, estimated within 0.1 m (the
    negligible size of the effect: 0.1 m changes the wind by < 0.01 m/s)."""
    doc, _ = _diagnose(tmp_path, 101, {"probe_lever_arm": 0.5}, ["probe_lever_arm"])
    assert doc["iterations"], doc["tested"]
    first = doc["iterations"][0]
    assert first["effect"] == "probe_lever_arm"
    assert first["parameters"]["dx_m"] == pytest.approx(0.5, abs=0.1)
    b, a = first["before"]["true_error"], first["after"]["true_error"]
    assert a["wind_horizontal_rms_ms"] < b["wind_horizontal_rms_ms"]


def test_undeclared_accelerometer_biases_are_found_as_filter_states(tmp_path):
    """8 mg-grade biases left out: found first; once they are filter states their estimates
    are within 30 % RMS of the true biases (5 minutes of flight: the biases are observed
    through the attitude change in one orbit) and the vertical wind error falls."""
    doc, truth = _diagnose(tmp_path, 23, {"accel_bias": 8.0}, ["accel_bias"])
    assert doc["iterations"], doc["tested"]
    first = doc["iterations"][0]
    assert first["effect"] == "accel_bias"
    par = pd.read_parquet(truth / "parameters.parquet").set_index("name")["value"]
    true_mg = np.array([par[f"accel_bias_{a}"] for a in "xyz"]) / 9.80665e-3
    err = np.asarray(first["in_model_estimate"]) - true_mg
    assert np.sqrt(np.mean(err**2)) < 0.3 * np.sqrt(np.mean(true_mg**2))
    b, a = first["before"]["true_error"], first["after"]["true_error"]
    assert a["wind_vertical_rms_ms"] < 0.7 * b["wind_vertical_rms_ms"]
    # Reported with the filter's own (smoothed) standard deviation, in the report's first
    # lines too; each error within 4 of them (measured: 1.9, 0.13, -0.02 mg against 0.97,
    # 0.25, 0.02: x, confounded with pitch in level flight, is the least observed).
    std = np.asarray(first["in_model_uncertainty"], float)
    assert std.shape == (3,) and np.all(std > 0.0)
    assert np.all(np.abs(err) < 4.0 * std), (err, std)
    page = (tmp_path / "report").rglob("report.html")
    assert any("the filter estimates" in p.read_text() for p in page)


def test_an_undeclared_gyro_bias_is_reported_as_its_flight_mean(tmp_path):
    """200 deg/h-grade gyro biases left out, which the simulator drifts by 30 % of their
    size: found first and reported as the smoothed track's mean with its std and its spread
    over the flight; each axis within 4 std of the truth's mean over the same span (a track
    lags a drift faster than filter 1's random walk, so its last epoch is not the answer).
    Measured: -5.7, +1.5, +1.4 deg/h against a std of 2.0; the track moves by 16, 7, 5."""
    doc, truth = _diagnose(tmp_path, 24, {"gyro_bias": 200.0}, ["gyro_bias"])
    assert doc["iterations"], doc["tested"]
    first = doc["iterations"][0]
    assert first["effect"] == "gyro_bias"
    err_t = pd.read_parquet(truth / "imu_errors.parquet")
    t = err_t["gps_time_s"].to_numpy()
    true_dph = np.degrees([err_t[f"gyro_bias_{a}_rads"].to_numpy()[t > t[0] + 60.0].mean()
                           for a in "xyz"]) * 3600.0
    err = np.asarray(first["in_model_estimate"]) - true_dph
    std = np.asarray(first["in_model_uncertainty"], float)
    spread = np.asarray(first["in_model_spread"], float)
    assert np.all(std > 0.0) and np.all(spread >= 0.0)
    assert np.all(np.abs(err) < 4.0 * std), (err, std)
    page = (tmp_path / "report").rglob("report.html")
    assert any("flight mean of the smoothed track" in p.read_text() for p in page)


def test_undeclared_wing_flexure_is_found_in_the_probe_accelerometers(tmp_path):
    """The wing's bending left out: the probe accelerometers keep the 4 Hz mode beyond a
    rigid wing's prediction; the flexure filter is added and the vertical wind error falls
    by more than 30 % (the tip's bending velocity is no longer in the wind)."""
    doc, _ = _diagnose(tmp_path, 26, {"wing_flex": 1.0}, ["wing_flex"])
    assert doc["iterations"], doc["tested"]
    first = doc["iterations"][0]
    assert first["effect"] == "wing_flex"
    b, a = first["before"]["true_error"], first["after"]["true_error"]
    assert a["wind_vertical_rms_ms"] < 0.7 * b["wind_vertical_rms_ms"]


def test_housing_lag_and_recovery_factor_together_on_the_calibration_flight(tmp_path):
    """Both temperature effects left out of a calibration flight (lambda_e 0.0155 1/s,
    recovery 0.78 against the declared 0.70): both found; the recovery error within 0.02
    (the fit on the level legs: 0.003-0.005 in the validation), lambda_e within 10 % (the
    paper's target), and the static temperature error falls below 0.05 degC."""
    from processing.simulation.run import simulate

    simulate("calibration", 201, tmp_path, {"housing_lag": 0.0155, "recovery_factor": 0.78},
             ["housing_lag", "recovery_factor"])
    doc = diagnose(tmp_path / "drive", tmp_path / "report",
                   aircraft=tmp_path / "aircraft.toml")[0]
    names = [it["effect"] for it in doc["iterations"]]
    assert set(names[:2]) == {"housing_lag", "recovery_factor"}, doc["tested"]
    assert doc["final_estimates"]["recovery_factor"]["delta"] == pytest.approx(0.08, abs=0.02)
    housing = next(it for it in doc["iterations"] if it["effect"] == "housing_lag")
    assert housing["in_model_estimate"]["lambda_e"] == pytest.approx(0.0155, rel=0.10)
    before = doc["iterations"][0]["before"]["true_error"]["temperature_rms_c"]
    after = doc["iterations"][-1]["after"]["true_error"]["temperature_rms_c"]
    assert before > 0.2 and after < 0.05


def test_a_low_recovery_factor_is_found_on_a_mismatch_calibration_flight(tmp_path):
    """Recovery 0.62 against the declared 0.70 on a calibration flight whose processes and
    declared values differ from the filters' (mismatch seed 110): the effect explains most
    of its level-leg residual, so the score's variance must not come from the residuals it
    dominates (with that variance alone it came out at p = 0.03, not found). Found first,
    within 0.02 (the issue's tolerance; measured -0.071 for -0.08), temperature error falls
    below 0.05 degC (0.26 -> 0.03 measured)."""
    from processing.simulation.run import simulate

    simulate("calibration", 110, tmp_path, {"recovery_factor": 0.62}, ["recovery_factor"],
             mismatch=True)
    doc = diagnose(tmp_path / "drive", tmp_path / "report",
                   aircraft=tmp_path / "aircraft.toml")[0]
    assert doc["iterations"] and doc["iterations"][0]["effect"] == "recovery_factor", \
        doc["tested"]
    assert doc["final_estimates"]["recovery_factor"]["delta"] == pytest.approx(-0.08, abs=0.02)
    row = doc["tested"][0][0]
    # the residuals' own variance (V0) would not have found it at the iteration's threshold
    # (0.01 over 15 candidates); the fitted residuals' does (below 1e-6 measured; its terms
    # are unequal, 4.1 Satterthwaite degrees: the signature lives where the speed changes)
    assert row["p_by_variance"]["series_fitted"] < 3e-4 < 1e-3 < row["p_by_variance"][
        "newey_west_model"]
    after = doc["iterations"][-1]["after"]["true_error"]["temperature_rms_c"]
    assert after < 0.05


def test_two_undeclared_effects_are_both_found(tmp_path):
    doc, _ = _diagnose(tmp_path, 10, {"gps_lag": 80.0, "probe_alpha_offset": 0.5},
                       ["gps_lag", "probe_alpha_offset"])
    names = [it["effect"] for it in doc["iterations"]]
    assert set(names[:2]) == {"gps_lag", "probe_alpha_offset"}, doc["tested"]
    assert doc["iterations"][-1]["after"]["true_error"]["wind_vertical_rms_ms"] < \
        doc["iterations"][0]["before"]["true_error"]["wind_vertical_rms_ms"]


def test_clean_flight_with_absent_effects_raises_no_alarm(tmp_path):
    """Effects absent from the data and from the configuration are candidates; none may
    be added at alpha = 0.01 (one flight here; the rate over seeds is in
    validation/closed_loop.py)."""
    off = {"probe_alpha_offset": 0.0, "probe_beta_offset": 0.0, "adp_time_offset": 0.0,
           "probe_lever_arm": 0.0, "gps_lag": 0.0}
    left_out = ["probe_alpha_offset", "probe_beta_offset", "probe_lever_arm", "adp_time_offset"]
    doc, _ = _diagnose(tmp_path, 11, off, left_out)
    tested = {t["effect"] for t in doc["tested"][0]} if doc["tested"] else set()
    assert tested >= set(left_out)
    assert doc["iterations"] == [], [(i["effect"], i["p_value"]) for i in doc["iterations"]]
    assert np.isfinite([t["statistic"] for t in doc["tested"][0]]).all()
