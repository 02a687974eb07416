"""Temperature: the sensor + housing model (Eqs. 59-69), its inverse, the calibration
(Eqs. 70-78) and the chain stage.

Synthetic records are 20 Hz like the ADP. Every tolerance says where it comes from; the
simulator test at the end runs when ``processing.simulation`` is importable.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy.signal import lfilter, lfilter_zi

from processing.airdata import moist_air_from_rh
from processing.config import reference_aircraft
from processing.ingest.flights import Flight
from processing.pipeline import FlightState
from processing.temperature import (
    LagParameters,
    deconvolve,
    deconvolve_fft,
    deconvolve_series,
    find_calibration_segments,
    fit_housing_lag,
    forward_response,
    inverse_transfer_function,
    noise_gain,
    ramp_response,
    step_response,
    temperature_stage,
    transfer_function,
)
from processing.temperature.lag import enclosure_filter, settling_time_s
from processing.temperature.product import (
    QC_FILTER_EDGE,
    QC_NO_LAG_CORRECTION,
    QC_NOMINAL_RECOVERY,
    QC_PARAMS_ESTIMATED,
    QC_SETTLING,
)

DT = 0.05
PAPER = LagParameters(10.0, 0.0155, 0.369)
T0_GPS = 1_300_000_000.0


# --------------------------------------------------------------------------- closed forms


def test_step_response_matches_closed_form():
    """ZOH discretisation is exact for a step held between samples: rounding only (1e-10)."""
    t = np.arange(0.0, 600.0, DT)
    u = (t > 0).astype(float)  # zero-order hold: the step acts from the first sample after 0
    y = forward_response(u, DT, PAPER, hold="zoh")
    np.testing.assert_allclose(y, step_response(t - DT, PAPER), atol=1e-10)
    # the step's 1 - alpha part arrives with the thermistor (0.5 s = 5 time constants), the
    # alpha part with the enclosure; 1e-3: the enclosure part also passes the 0.1 s thermistor
    # lag (alpha lambda_e 0.1 s = 6e-4)
    assert step_response(np.array([0.5]), PAPER)[0] == pytest.approx(
        (1 - PAPER.alpha) * (1 - np.exp(-5.0)) + PAPER.alpha * (1 - np.exp(-0.5 * 0.0155)),
        abs=1e-3)
    # ... the alpha part with the enclosure: after 1/lambda_e, 1 - alpha e^-1 (within 1e-3)
    assert step_response(np.array([1 / PAPER.lambda_e]), PAPER)[0] == pytest.approx(
        1 - PAPER.alpha * np.exp(-1.0), abs=1e-3)


def test_ramp_response_matches_closed_form_and_steady_lag():
    """FOH is exact for ramps (1e-9); the steady lag is 1/lambda_s + alpha/lambda_e = 23.9 s."""
    t = np.arange(0.0, 1200.0, DT)
    y = forward_response(t, DT, PAPER, hold="foh")
    np.testing.assert_allclose(y, ramp_response(t, PAPER), atol=1e-9)
    assert t[-1] - y[-1] == pytest.approx(PAPER.delay_s, rel=1e-6)
    assert PAPER.delay_s == pytest.approx(0.1 + 0.369 / 0.0155)


def test_inverse_transfer_function_is_the_inverse():
    f = np.linspace(0.0, 10.0, 1001)
    np.testing.assert_allclose(transfer_function(f, PAPER) * inverse_transfer_function(f, PAPER),
                               1.0, rtol=1e-12)


# --------------------------------------------------------------------------- inverse


def _air_signal(t):
    """A smooth in-band air temperature (degC): a -0.02 K/s ramp from 100 to 600 s with
    10 s rounded corners, a 120 s wave switched on smoothly, a 2 K inversion 5 s wide.
    Noise-free, the 1 Hz inverse reproduces it to 2e-6 K: all its power is below 0.1 Hz."""
    def soft(x, w):
        return w * np.logaddexp(0.0, x / w)
    ramp = -0.02 * (soft(t - 100.0, 10.0) - soft(t - 600.0, 10.0))
    wave = 0.25 * np.sin(2 * np.pi * t / 120.0) * (1.0 + np.tanh((t - 100.0) / 20.0))
    return 10.0 + ramp + wave + 2.0 / (1.0 + np.exp(-(t - 700.0) / 5.0))


def test_forward_then_inverse_recovers_air_temperature_within_noise_budget():
    """Error RMS within 10 % of the predicted output noise.

    Prediction: noise_gain x RMS of the input noise (white 0.01 degC plus the 0.005 degC
    quantisation, q/sqrt(12)). The RMS over ~23 000 samples (about 2000 independent ones
    after the 1 Hz low-pass) scatters by ~2 %; the in-band signal adds 2e-6 K; hence 10 %.
    """
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 1200.0, DT)
    ta = _air_signal(t)
    noise = 0.01 * rng.standard_normal(t.size)
    measured = np.round((forward_response(ta, DT, PAPER) + noise) / 0.005) * 0.005
    got = deconvolve(measured, DT, PAPER, cutoff_hz=1.0)
    inner = slice(int(10 / DT), -int(10 / DT))  # the filter's end transients: 3 s each side
    err = got[inner] - ta[inner]
    predicted = noise_gain(DT, PAPER, 1.0) * np.sqrt(0.01**2 + 0.005**2 / 12)
    assert np.sqrt(np.mean(err**2)) == pytest.approx(predicted, rel=0.10)
    assert abs(err.mean()) < 3 * predicted / np.sqrt(err.size / 20)  # no bias: 3 sigma
    # the lagged record is off by up to delay x rate = 23.9 s x 0.02 K/s = 0.5 K and more
    lagged = measured - ta
    assert np.abs(lagged).max() > 0.4


@pytest.mark.parametrize("cutoff", [0.5, 1.0, 2.0, None])
def test_noise_gain_matches_monte_carlo(cutoff):
    """Parseval prediction vs the RMS of 200 000 filtered white samples: within 3 %
    (the Monte Carlo RMS has ~1 % scatter for the most low-passed case)."""
    x = np.random.default_rng(3).standard_normal(200_000)
    y = deconvolve(x, DT, PAPER, cutoff)[5000:]
    assert y.std() == pytest.approx(noise_gain(DT, PAPER, cutoff), rel=0.03)


def test_noise_budget_figures_in_the_docstring():
    """The figures quoted in lag.py (gain 0.50 at 1 Hz, 2.7 without a low-pass), to 2 digits."""
    assert noise_gain(DT, PAPER, 1.0) == pytest.approx(0.50, abs=0.005)
    assert noise_gain(DT, PAPER, None) == pytest.approx(2.74, abs=0.01)


def test_fft_and_time_domain_inverses_agree():
    """A record steady at both ends (the FFT's mirrored past then equals the steady start):
    the two agree to 1e-5 K, the difference of the central difference from i omega and of
    the FOH recursion from the continuous pole within the band."""
    t = np.arange(0.0, 1500.0, DT)
    ta = np.exp(-(((t - 700) / 80.0) ** 2)) + 0.3 * np.exp(-(((t - 600) / 10.0) ** 2))
    measured = forward_response(ta, DT, PAPER)
    for cutoff in (1.0, None):
        td = deconvolve(measured, DT, PAPER, cutoff)
        fd = deconvolve_fft(measured, DT, PAPER, cutoff)
        assert np.abs(td - fd).max() < 1e-5
    assert np.abs(deconvolve(measured, DT, PAPER, None) - ta).max() < 1e-4


def test_no_housing_is_the_thermistor_only():
    """alpha = 0: the inverse is T + dT/dt / lambda_s; a 1/lambda_s lag on a ramp vanishes."""
    p = LagParameters(10.0, 0.0155, 0.0)
    t = np.arange(0.0, 100.0, DT)
    y = forward_response(t, DT, p)
    assert t[-1] - y[-1] == pytest.approx(0.1, rel=1e-6)
    got = deconvolve(y, DT, p, None)
    np.testing.assert_allclose(got[int(2 / DT):-2], t[int(2 / DT):-2], atol=1e-9)


def test_gaps_and_record_ends_do_not_blow_up():
    """A record with dropped frames, a short NaN run and a 60 s hole.

    Dropped frames and the NaN run (< 1 s) are bridged: error at noise level (0.03 K, six
    times the 0.005 K output noise, far below the 1 K lag). After the hole the steady-state
    start misses the enclosure's lag: the error starts at alpha |T_E - T_A| at the restart
    (T_E the true enclosure temperature), may not exceed it by more than 20 % (the lag keeps
    changing while the wrong start decays) and is below 5 % of it plus 0.02 K after the
    settling time (3 time constants: e^-3 = 5 %).
    """
    rng = np.random.default_rng(11)
    t = np.arange(0.0, 1200.0, DT)
    ta = _air_signal(t)
    meas = forward_response(ta, DT, PAPER) + 0.01 * rng.standard_normal(t.size)
    keep = np.ones(t.size, bool)
    keep[rng.choice(t.size, 300, replace=False)] = False  # dropped frames
    keep[(t > 400) & (t < 460)] = False  # a 60 s hole
    meas[(t > 200) & (t < 200.4)] = np.nan  # a short NaN run, bridged
    got, blocks = deconvolve_series(t[keep], meas[keep], PAPER, 1.0, max_gap_s=1.0)
    err = np.abs(got - ta[keep])
    since, to_end = blocks.since_start_s(), blocks.to_end_s()
    assert len(blocks.grids) == 2
    assert np.all(np.isfinite(got[np.isfinite(meas[keep])]))
    first = (blocks.block == 0) & (since > 5.0) & (to_end > 5.0)
    assert err[first].max() < 0.03
    b, a = enclosure_filter(DT, PAPER.lambda_e)  # Eq. 61 for the true enclosure
    t_e = lfilter(b, a, ta, zi=lfilter_zi(b, a) * ta[0])[0]
    restart = np.searchsorted(t, 460.0)
    bound = PAPER.alpha * abs(t_e[restart] - ta[restart])
    assert bound > 0.3  # the hole ends on a steep stretch: a real test
    assert np.nanmax(err) < 1.2 * bound
    settled = (blocks.block == 1) & (since > settling_time_s(PAPER))
    assert err[settled].max() < 0.05 * bound + 0.02
    # the record's last 5 s: the zero-phase filter pads by reflection, error stays small
    assert err[to_end < 5.0].max() < 0.03
    # blocks of one sample are left out, not crashed on
    g1, _ = deconvolve_series(np.array([0.0, 5.0, 5.05, 5.1]), np.array([1.0, 2, 2, 2]),
                              PAPER)
    assert np.isnan(g1[0]) and np.all(np.isfinite(g1[1:]))


# --------------------------------------------------------------------------- calibration


def _calibration_flight(seed: int, red_sigma_c: float = 0.015):
    """25 min: climb to 1000 m, level with six speed changes (70-100 m/s) and height wander.

    Noise: thermistor white 0.01 degC and 0.005 degC quantisation; atmospheric temperature
    structure ``red_sigma_c`` with a 20 s time scale; +-8 m height wander (0.05 K through the
    lapse rate). Returns (t, alt, tas, cp, thermistor, air temperature) in s, m, m/s,
    J/(kg K), degC, degC.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 1500.0, DT)
    alt = np.interp(t, [0, 240, 1500], [300, 1000, 1000]) + 8 * np.sin(
        2 * np.pi * t / 97 + rng.uniform(0, 6))
    tas = np.full(t.size, 80.0)
    for t_on, dv in ((300, 10), (500, -20), (700, 30), (900, -30), (1100, 30), (1300, -25)):
        tas += dv * np.clip((t - t_on) / 15.0, 0.0, 1.0)
    phi = np.exp(-DT / 20.0)
    red = lfilter([np.sqrt(1 - phi**2)], [1, -phi], rng.standard_normal(t.size)) * red_sigma_c
    air = 15.0 - 0.0065 * alt + red
    cp = moist_air_from_rh(60.0, air + 273.15, 90000.0).cp_j_kg_k
    recovery = air + 0.70 * tas**2 / (2 * cp)
    therm = forward_response(recovery, DT, PAPER) + 0.01 * rng.standard_normal(t.size)
    return t, alt, tas, cp, np.round(therm / 0.005) * 0.005, air


def test_calibration_segments_found_after_settling():
    t, alt, tas, *_ = _calibration_flight(0)
    [seg] = find_calibration_segments(t, alt, tas)
    assert seg.level_since_s == pytest.approx(240.0, abs=15.0)  # climb ends at 240 s
    assert seg.start_s >= seg.level_since_s + 200.0 - DT
    assert seg.tas_max_ms - seg.tas_min_ms == pytest.approx(30.0, abs=0.1)
    # no speed change, no segment
    assert find_calibration_segments(t, alt, np.full(t.size, 80.0)) == []


def test_a_brief_gust_does_not_restart_the_settling():
    """A 10 s height bump of 8 m (a gust: well above the 1 m/s level criterion) inside the
    leg leaves the segment as it was: the height did not change, so nothing restarts the settling; a
    real change of level (60 m) does."""
    t, alt, tas, *_ = _calibration_flight(0)
    [seg] = find_calibration_segments(t, alt, tas)
    mid = seg.start_s + 100.0
    bump = alt + 8.0 * np.clip(1.0 - np.abs(t - mid) / 5.0, 0.0, None)
    [gusty] = find_calibration_segments(t, bump, tas)
    assert gusty.level_since_s == pytest.approx(seg.level_since_s, abs=1.0)
    assert gusty.start_s == pytest.approx(seg.start_s, abs=1.0)
    step = alt + np.where(t > mid, 60.0, 0.0)
    segs = find_calibration_segments(t, step, tas)
    assert all(s.level_since_s >= mid for s in segs)


@pytest.mark.parametrize("method", ["robust", "newton"])
def test_calibration_recovers_paper_parameters(method):
    """lambda_e and alpha within 10 % (the requirement).

    Over 20 seeds of this flight the lambda_e error scatters by 3.9 % RMS and alpha by
    0.8 %, so 10 % is 2.5 sigma for lambda_e; the quoted 1-sigma must cover the error at
    3 sigma (the autocorrelation inflation makes it honest: the residuals are red).
    """
    t, alt, tas, cp, therm, _ = _calibration_flight(5)
    segs = find_calibration_segments(t, alt, tas)
    fit = fit_housing_lag(t, therm, tas, cp, segs, method=method, alt_m=alt)
    assert fit.converged
    assert fit.lambda_e == pytest.approx(0.0155, rel=0.10)
    assert fit.alpha == pytest.approx(0.369, rel=0.10)
    assert abs(fit.lambda_e - 0.0155) < 3 * fit.sigma_lambda_e
    assert abs(fit.alpha - 0.369) < 3 * fit.sigma_alpha
    assert fit.eta == pytest.approx(0.70, abs=0.02)  # steady levels at 70 and 100 m/s
    assert fit.residuals["residual"].std() < 0.05  # red 0.015 + wander taken up by lapse


def test_newton_and_robust_agree_and_fixed_parameters_stay():
    """Same data: both solvers reach the same minimum (1 % : the soft-L1 loss weighs the
    largest residuals a little less); a fixed lambda_e is kept and alpha still fitted."""
    t, alt, tas, cp, therm, _ = _calibration_flight(2)
    segs = find_calibration_segments(t, alt, tas)
    a = fit_housing_lag(t, therm, tas, cp, segs, method="robust", alt_m=alt)
    b = fit_housing_lag(t, therm, tas, cp, segs, method="newton", alt_m=alt)
    assert a.lambda_e == pytest.approx(b.lambda_e, rel=0.01)
    assert a.alpha == pytest.approx(b.alpha, rel=0.01)
    c = fit_housing_lag(t, therm, tas, cp, segs, fixed={"lambda_e": 0.0155}, alt_m=alt)
    assert c.lambda_e == 0.0155 and c.sigma_lambda_e == 0.0
    assert c.alpha == pytest.approx(0.369, rel=0.05)
    with pytest.raises(ValueError, match="no calibration segment"):
        fit_housing_lag(t, therm, tas, cp, [])


# --------------------------------------------------------------------------- the stage


def _impact_pressure(p_pa, tas, t_k, rh):
    """Compressible q for a TAS with the moist constants the stage uses."""
    air = moist_air_from_rh(rh, t_k, p_pa)
    m2 = tas**2 / (air.gamma * air.r_j_kg_k * t_k)
    g = air.gamma
    return p_pa * ((1 + 0.5 * (g - 1) * m2) ** (g / (g - 1)) - 1)


def _flight_state(seed=5, **temperature):
    t, alt, tas, cp, therm, air = _calibration_flight(seed)
    p = 101325.0 * (1 - alt / 44330.77) ** (1 / 0.190263)
    rh = np.full(t.size, 60.0)
    adp = pd.DataFrame({
        "gps_time_s": T0_GPS + t, "q_pa": _impact_pressure(p, tas, air + 273.15, rh),
        "p_alpha_pa": 0.0, "p_beta_pa": 0.0, "static_pa": p, "thermistor_c": therm,
        "rh_pct": rh, "status": np.ones(t.size, np.uint8),
    })
    gps = pd.DataFrame({"epoch_gps_time_s": T0_GPS + t[::4], "gps_time_s": T0_GPS + t[::4],
                        "height_m": alt[::4]})
    cfg = reference_aircraft()
    for k, v in temperature.items():
        setattr(cfg.temperature, k, v)
    state = FlightState(Flight("synthetic", [], {"adp": adp, "gps1": gps}), cfg)
    return state, air


def test_stage_estimates_corrects_and_reports():
    """Parameters estimated (flagged); the corrected temperature is within 0.03 K RMS of the
    air (0.015 K atmospheric structure is real air, 0.005 K noise, the rest parameter error),
    the uncorrected one is off by the lag of the climb and the speed changes (> 0.1 K)."""
    state, air = _flight_state()
    temperature_stage(state)
    prod = state.products["temperature"]
    assert list(prod.columns) == ["gps_time_s", "static_temperature_c",
                                  "static_temperature_uncorrected_c", "pressure_hpa",
                                  "rh_pct", "alt_m", "qc_flags"]
    assert prod["qc_flags"].dtype == np.uint32
    rep = state.report["temperature"]
    assert rep["parameter_source"] == {"lambda_e": "estimated", "alpha": "estimated"}
    assert rep["lambda_e"] == pytest.approx(0.0155, rel=0.10)
    assert np.all(prod["qc_flags"] & QC_PARAMS_ESTIMATED)
    ok = (prod["qc_flags"].to_numpy() & (QC_SETTLING | QC_FILTER_EDGE)) == 0
    err = prod["static_temperature_c"].to_numpy() - air
    err_u = prod["static_temperature_uncorrected_c"].to_numpy() - air
    assert np.sqrt(np.mean(err[ok] ** 2)) < 0.03
    assert np.sqrt(np.mean(err_u[ok] ** 2)) > 0.1
    np.testing.assert_allclose(prod["alt_m"].iloc[::4].to_numpy(),
                               state.flight.streams["gps1"]["height_m"].to_numpy(), atol=1e-9)
    res = state.residuals["temperature_calibration"]
    assert {"gps_time_s", "segment", "residual_c", "ideal_c"} <= set(res.columns)
    assert res["residual_c"].std() < 0.05
    assert state.documents == {}
    assert rep["noise"]["gain"] == pytest.approx(0.50, abs=0.01)
    json.dumps(rep, allow_nan=False)  # goes into report.json


def test_stage_switches():
    """housing_lag off: product = uncorrected, flagged; recovery_factor off: nominal 0.70
    even when the configuration says 0.8; configured parameters are used as given."""
    state, _ = _flight_state(lambda_e=0.0155, alpha_housing=0.369)
    state.config.model["housing_lag"] = False
    temperature_stage(state)
    prod = state.products["temperature"]
    np.testing.assert_array_equal(prod["static_temperature_c"],
                                  prod["static_temperature_uncorrected_c"])
    assert np.all(prod["qc_flags"] & QC_NO_LAG_CORRECTION)
    assert state.report["temperature"]["lag_correction"] is False

    state, _ = _flight_state(lambda_e=0.0155, alpha_housing=0.369, recovery=0.8)
    state.config.model["recovery_factor"] = False
    temperature_stage(state)
    rep = state.report["temperature"]
    assert rep["recovery"] == 0.70 and rep["recovery_source"] == "nominal"
    assert rep["parameter_source"] == {"lambda_e": "configured", "alpha": "configured"}
    assert np.all(state.products["temperature"]["qc_flags"] & QC_NOMINAL_RECOVERY)

    state, _ = _flight_state(recovery=0.8)
    state.config.model["recovery_factor"] = True
    state.config.temperature.lambda_e, state.config.temperature.alpha_housing = 0.0155, 0.369
    temperature_stage(state)
    prod8 = state.products["temperature"]
    # r V^2/(2 cp) at 100 m/s: 0.1 more recovery removes 0.5 K more heating
    diff = (prod["static_temperature_uncorrected_c"] - prod8["static_temperature_uncorrected_c"])
    assert diff.max() == pytest.approx(0.1 * 100.0**2 / (2 * 1010.0), rel=0.02)


def test_stage_without_adp_and_with_invalid_samples():
    state = FlightState(Flight("empty", [], {}), reference_aircraft())
    temperature_stage(state)
    assert "skipped" in state.report["temperature"] and "temperature" not in state.products
    state, _ = _flight_state(lambda_e=0.0155, alpha_housing=0.369)
    adp = state.flight.streams["adp"]
    adp.loc[10000:10100, "status"] = 0  # invalid: a 5 s hole in the corrected record
    adp.loc[12000:12010, "status"] = 5  # valid but iced
    temperature_stage(state)
    prod = state.products["temperature"]
    assert prod["static_temperature_c"].iloc[10000:10101].isna().all()
    assert np.all(prod["qc_flags"].iloc[10000:10101] & 1)
    assert np.all(prod["qc_flags"].iloc[12000:12011] & 2)
    after_gap = prod["qc_flags"].iloc[10101:10200].to_numpy()
    assert np.all(after_gap & QC_SETTLING)
    assert state.report["temperature"]["blocks"] == 2


# --------------------------------------------------------------------------- simulator


def test_simulated_calibration_flight_end_to_end():
    """The simulator's 'calibration' scenario (true lambda_e 0.0155, alpha 0.369, thermistor
    noise 0.01 degC): parameters recovered within 10 %, level-flight static temperature
    within 0.03 K RMS of the truth (noise 0.005 K after the inverse, the rest the moist
    versus dry c_p of the simulator's heating, about 0.01 K)."""
    from processing.simulation import effects, scenarios, sensors
    from tests.shared_data import adp_table

    truth = scenarios.make_truth("calibration", 0)
    streams = sensors.simulate_sensors(truth, effects.SensorConfig.from_effects({}, 0))
    adp = adp_table(streams, sensors.FRAME_GAP_S)
    nav = pd.DataFrame({"gps_time_s": truth.table["gps_time_s"],
                        "alt_m": truth.table["height_m"]})
    state = FlightState(Flight("sim", [], {"adp": adp}), reference_aircraft())
    state.products["navigation"] = nav
    temperature_stage(state)
    rep = state.report["temperature"]
    assert rep["alt_source"] == "navigation"
    assert rep["lambda_e"] == pytest.approx(0.0155, rel=0.10)
    assert rep["alpha"] == pytest.approx(0.369, rel=0.10)
    prod = state.products["temperature"]
    adp_truth = streams.truth_extra["adp"]
    true_c = np.interp(prod["gps_time_s"], adp_truth["sample_gps_time_s"],
                       adp_truth["static_temperature_k"]) - 273.15
    level = np.abs(np.gradient(prod["alt_m"], prod["gps_time_s"])) < 0.5
    ok = level & ((prod["qc_flags"].to_numpy() & 0x3F) == 0)
    err = prod["static_temperature_c"].to_numpy() - true_c
    assert np.sqrt(np.mean(err[ok] ** 2)) < 0.03


def test_the_bus_relative_humidity_refers_to_the_static_temperature():
    """``[temperature].rh_reference``: an ambient RH (both flight generators and the probe's
    compensated output) is turned into vapour at the static temperature, not at the
    sensor's 4 degC warmer one, which would put a quarter more water into c_p (exactly:
    the c_p used is that of the air at the static temperature the iteration returns)."""
    from processing.airdata import moist_air_from_rh
    from processing.temperature.product import _air_state

    q, p = np.full(3, 5000.0), np.full(3, 90000.0)
    t_sensor = np.full(3, 297.15)
    rh = np.full(3, 80.0)
    sol, cp = _air_state(q, p, t_sensor, rh, 0.70, "static")
    want = moist_air_from_rh(rh, sol.static_temperature_k, p).cp_j_kg_k
    np.testing.assert_allclose(cp, want, rtol=1e-4)
    _, cp_sensor = _air_state(q, p, t_sensor, rh, 0.70, "sensor")
    assert np.all(t_sensor - sol.static_temperature_k > 3.0)
    assert np.all(cp_sensor > cp)


def test_the_block_jackknife_sees_a_slow_error_the_residual_hides():
    """The recovery fit's second std (``calibration._jackknife_last``): with a regressor that
    steps like a speed schedule and an AR(1) error correlated over a tenth of the record, the
    jackknife's std follows the estimates' spread over 300 draws (0.82 of it; within 40 %:
    20 blocks of a red error), where the white-residual std gives 0.09 of it."""
    from processing.temperature.calibration import _jackknife_last

    rng = np.random.default_rng(7)
    n, rho = 2000, 0.99
    step = np.repeat(rng.choice([0.0, 1.0], size=20), n // 20)
    jac = np.column_stack([np.ones(n), step])
    est, jack, white = [], [], []
    for _ in range(300):
        w = rng.standard_normal(n)
        e = lfilter([np.sqrt(1.0 - rho**2)], [1.0, -rho], w, zi=[rho * w[0]])[0]
        coef, *_ = np.linalg.lstsq(jac, e, rcond=None)
        r = e - jac @ coef
        est.append(coef[-1])
        jack.append(_jackknife_last(jac, r))
        cov = np.linalg.inv(jac.T @ jac) * (r @ r) / (n - 2)
        white.append(np.sqrt(cov[-1, -1]))
    spread = np.std(est)
    assert np.mean(jack) == pytest.approx(spread, rel=0.4)
    assert np.mean(white) < 0.5 * spread
