"""The 20 Hz wind stage against the simulator's true wind, with true navigation as input.

Feeding the truth trajectory as the navigation product isolates the air-data and wind
equations (probe lever arm, flow angles, TAS, ADP time offset) from the filters.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from processing.config import load_aircraft
from processing.ingest.flights import ingest
from processing.pipeline import FlightState
from processing.simulation.run import simulate
from processing.wind_product import QC_BITS, wind_stage
from tests.truthnav import navigation_from_truth, truth_wind_at


def run_wind(tmp_path, effects, undeclared=()):
    s = simulate("short", 21, tmp_path, effects, list(undeclared))
    fid = s["flights"][0]["flight_id"]
    flight = ingest(tmp_path / "drive").flights[0]
    truth = pd.read_parquet(tmp_path / "truth" / fid / "trajectory.parquet")
    state = FlightState(flight, load_aircraft(tmp_path / "aircraft.toml"))
    state.products["navigation"] = navigation_from_truth(truth)
    wind_stage(state)
    w = state.products["wind"]
    good = (w["qc_flags"].to_numpy() & 0b111111) == 0
    err = w[["u_ms", "v_ms", "w_ms"]].to_numpy() - truth_wind_at(truth, w["gps_time_s"].to_numpy())
    return w, good, err


def test_wind_with_true_navigation_is_at_the_pressure_noise_floor(tmp_path):
    """Rigid wing, every other effect present and declared: the 20 Hz error is the probe's
    pressure noise (about 0.09 m/s RMS per component at the default grades) and its 1 s
    means are under 0.03 m/s; no bias above 0.02 m/s."""
    w, good, err = run_wind(tmp_path, {"wing_flex": 0.0})
    assert good.mean() > 0.95
    rms = np.sqrt(np.mean(err[good] ** 2, axis=0))
    assert np.all(rms < 0.13), rms
    assert np.all(np.abs(err[good].mean(axis=0)) < 0.02)
    n = good.sum() // 20 * 20
    means = err[good][:n].reshape(-1, 20, 3).mean(axis=1)
    assert np.all(np.sqrt(np.mean(means**2, axis=0)) < 0.03)
    assert w["qc_flags"].dtype == np.uint32 and len(QC_BITS) == 9


def test_undeclared_alpha_offset_biases_vertical_wind_by_tas_times_offset(tmp_path):
    """An undeclared 0.5 deg angle-of-attack offset gives w error ~ -TAS sin(0.5 deg)
    (about -0.7 m/s at 80 m/s; 15 % tolerance for pitch and sideslip geometry)."""
    w, good, err = run_wind(tmp_path, {"wing_flex": 0.0, "probe_alpha_offset": 0.5},
                            undeclared=["probe_alpha_offset"])
    level = good & (w["tas_ms"].to_numpy() > 60)
    expected = -np.mean(w["tas_ms"].to_numpy()[level]) * np.sin(np.radians(0.5))
    assert np.mean(err[level, 2]) == pytest.approx(expected, rel=0.15)
