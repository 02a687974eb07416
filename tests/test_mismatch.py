"""The simulator's model-mismatch variants (``simulate(..., mismatch=True)``).

The draws must cover the ranges ``processing/simulation/mismatch.py`` states, and the data
must carry what was drawn: coloured GPS velocity and pressure noise with the drawn
correlation, the boards reporting the nominal accuracy, the declared configuration off by
the drawn survey and calibration errors, and the mesoscale vertical motion in the truth.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from processing.simulation import sensors
from processing.simulation.effects import SensorConfig, declared_aircraft
from processing.simulation.mismatch import draw_mismatch
from processing.simulation.scenarios import make_truth

SEED = 12


def _lag1(x: np.ndarray) -> float:
    x = x - x.mean()
    return float(np.dot(x[1:], x[:-1]) / np.dot(x, x))


def test_draws_cover_their_ranges_and_declaration_errors_have_their_size():
    """Over 300 seeds every drawn process lies in its stated range, spans most of it, and
    the declaration errors have their stated sigma within 10 % (the std of a sample std of
    900 normals is 2.4 %, so 10 % is four of those)."""
    d = [draw_mismatch(s) for s in range(300)]
    ranges = {"gps_lag_tau_s": (15.0, 300.0), "gps_vel_tau_s": (0.3, 5.0),
              "gps_pos_tau_s": (60.0, 1200.0), "pressure_tau_s": (0.05, 1.0),
              "turbulence_length_m": (150.0, 800.0), "mesoscale_w_rms_ms": (0.02, 0.05),
              "gps_vel_coloured_fraction": (0.2, 0.8), "turbulence_sigma_scale": (0.5, 1.5)}
    for name, (lo, hi) in ranges.items():
        v = np.array([getattr(m, name) for m in d])
        assert v.min() >= lo and v.max() <= hi, name
        assert v.min() < lo + 0.1 * (hi - lo) and v.max() > hi - 0.1 * (hi - lo), name
    for name, sigma in (("gps1_error_m", 0.01), ("probe_error_m", 0.02)):
        v = np.concatenate([getattr(m, name) for m in d])
        assert np.std(v) == pytest.approx(sigma, rel=0.10), name
    a0 = np.array([m.a0_error_deg for m in d])
    assert np.std(a0) == pytest.approx(0.05, rel=0.15)  # 300 samples: 4 % std of the std
    assert draw_mismatch(SEED) == draw_mismatch(SEED)


@pytest.fixture(scope="module")
def variant():
    m = draw_mismatch(SEED)
    truth = make_truth("short", SEED, mismatch=m)
    cfg = SensorConfig.from_effects({}, SEED, mismatch=m)
    return m, truth, cfg, sensors.simulate_sensors(truth, cfg)


def test_gps_velocity_noise_is_coloured_and_the_boards_report_the_nominal_accuracy(variant):
    """GPS velocity error at 5 Hz: lag-1 autocorrelation f exp(-0.2 s / tau) of the drawn
    coloured fraction f and correlation time tau, within 0.1 (about 1600 epochs: the
    estimate's std is 0.025, the clipping of nothing here biases it); the reported speed
    accuracy stays the nominal grade's 1.2 x 2.5 cm/s whatever level was drawn."""
    m, _, cfg, st = variant
    ant = st.truth_extra["gps_antennas"]
    a = ant[ant["board"] == 1]
    vel = st.messages["GPS1_VEL"]
    err = vel["vn"].to_numpy() - a["vn_lagged_ms"].to_numpy()
    expected = m.gps_vel_coloured_fraction * np.exp(-0.2 / m.gps_vel_tau_s)
    assert _lag1(err) == pytest.approx(expected, abs=0.1)
    assert np.std(err) == pytest.approx(cfg.gps_vel_noise_h_ms, rel=0.25)
    sacc = st.messages["GPS1_POS2"]["sacc"].to_numpy()
    assert np.allclose(sacc, 1.2 * 0.025)


def test_probe_pressure_noise_is_coloured(variant):
    """Impact-pressure noise at 20 Hz (reported minus true q): lag-1 autocorrelation
    f exp(-0.05 s / tau) within 0.06 (about 6000 samples: std 0.013)."""
    m, _, _, st = variant
    q = st.messages["ADP_PRESS"]["q"].to_numpy() - st.truth_extra["adp"]["q_true_pa"].to_numpy()
    expected = m.pressure_coloured_fraction * np.exp(-0.05 / m.pressure_tau_s)
    assert _lag1(q) == pytest.approx(expected, abs=0.06)


def test_gps_lag_stays_in_range_and_wanders(variant):
    """The lag stays within the effect's range (40-120 ms around 70) and wanders with the
    drawn process: its lag-1 autocorrelation at 200 ms is that of a Gauss-Markov process of
    the drawn tau or slower (steps add persistence), within 0.02."""
    m, _, cfg, st = variant
    lag = st.truth_extra["gps_lag"]["lag_s"].to_numpy()
    assert lag.min() >= cfg.gps_lag_min_s and lag.max() <= cfg.gps_lag_max_s
    assert np.std(lag) > 0.2 * m.gps_lag_sigma_fraction * cfg.gps_lag_mean_s
    assert _lag1(lag) > np.exp(-0.2 / m.gps_lag_tau_s) - 0.02


def test_declared_configuration_is_off_by_the_drawn_errors(variant):
    """aircraft.toml: true positions and calibrations plus the drawn errors (to the 1e-6 of
    its rounding); the truth the sensors used is the true value."""
    m, _, cfg, _ = variant
    dec = declared_aircraft(cfg)
    assert np.allclose(np.array(dec["positions"]["gps1"]) - cfg.gps1_pos_m, m.gps1_error_m,
                       atol=2e-6)
    assert np.allclose(np.array(dec["positions"]["probe"]) - cfg.probe_pos_m,
                       m.probe_error_m, atol=2e-6)
    assert dec["probe"]["a0_deg"] - cfg.a0_deg == pytest.approx(m.a0_error_deg, abs=1e-12)
    assert dec["probe"]["accel_roll_deg"] - cfg.accel_roll_deg == pytest.approx(
        m.accel_roll_error_deg, abs=1e-12)
    assert dec["temperature"]["recovery"] - cfg.recovery == pytest.approx(m.recovery_error,
                                                                          abs=1e-12)


def test_mesoscale_vertical_motion_is_in_the_true_wind(variant):
    """The atmosphere's mesoscale motion has the drawn RMS over a day (within 5 %: three
    sinusoids of 5-30 min periods reach their RMS over many beat periods of the two
    closest), and the truth's vertical wind carries it: against the same flight with the
    motion switched off the true upward wind differs by exactly it (to 1e-9 m/s)."""
    m, truth, _, _ = variant
    atm = truth.atmosphere
    t = np.arange(0.0, 86400.0, 1.0)
    assert np.sqrt(np.mean(atm.mesoscale_up_ms(t) ** 2)) == pytest.approx(
        m.mesoscale_w_rms_ms, rel=0.05)
    still = make_truth("short", SEED, mismatch=replace(m, mesoscale_w_rms_ms=0.0)).table
    tab = truth.table
    ts = tab["gps_time_s"].to_numpy() - tab["gps_time_s"].iloc[0]
    diff = still["wind_d_ms"].to_numpy() - tab["wind_d_ms"].to_numpy()
    assert np.max(np.abs(diff - atm.mesoscale_up_ms(ts))) < 1e-9
