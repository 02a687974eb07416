"""The 20 Hz wind stage against the simulator's true wind, on the chain's own navigation.

The navigation product is the navigation stage's (filters 1 and 2), as in production: no
true navigation state is handed to the wind. What the navigation contributes (mostly a
pitch and heading error on a four-minute flight) is stated in each tolerance.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from processing.config import load_aircraft
from processing.ingest.flights import ingest
from processing.navigation.stage import navigation_stage
from processing.pipeline import FlightState
from processing.simulation.run import simulate
from processing.wind_product import QC_BITS, wind_stage
from tests.truthnav import truth_wind_at


def run_wind(tmp_path, effects, undeclared=()):
    s = simulate("short", 21, tmp_path, effects, list(undeclared))
    fid = s["flights"][0]["flight_id"]
    flight = ingest(tmp_path / "drive").flights[0]
    truth = pd.read_parquet(tmp_path / "truth" / fid / "trajectory.parquet")
    state = FlightState(flight, load_aircraft(tmp_path / "aircraft.toml"))
    navigation_stage(state)
    wind_stage(state)
    w = state.products["wind"]
    good = (w["qc_flags"].to_numpy() & 0b111111) == 0
    err = w[["u_ms", "v_ms", "w_ms"]].to_numpy() - truth_wind_at(truth, w["gps_time_s"].to_numpy())
    return w, good, err


@pytest.fixture(scope="module")
def declared(tmp_path_factory):
    """Rigid wing, every other effect present and declared at its true value."""
    return run_wind(tmp_path_factory.mktemp("declared"), {"wing_flex": 0.0})


def test_wind_from_the_chains_navigation(declared):
    """Rigid wing, every other effect present and declared: the 20 Hz error RMS is under
    0.13 m/s per component (the probe's pressure noise plus the navigation's errors).
    Horizontal bias under 0.03 m/s and 1 s means under 0.04 (were 0.02 and 0.03 with true
    navigation: the heading error of filter 2's fixes, a few hundredths of a degree, is a
    few cm/s at 80 m/s); vertical bias and 1 s means under 0.08 m/s (were 0.02 and 0.03
    with true navigation): on a four-minute
    flight filter 1's pitch is weakly observable (the accelerometer triad's rotation
    against the gyro frame), and 0.05 deg of pitch is 0.07 m/s of vertical wind at 80 m/s."""
    w, good, err = declared
    assert good.mean() > 0.95
    rms = np.sqrt(np.mean(err[good] ** 2, axis=0))
    assert np.all(rms < 0.13), rms
    bias = np.abs(err[good].mean(axis=0))
    assert np.all(bias[:2] < 0.03) and bias[2] < 0.08, bias
    n = good.sum() // 20 * 20
    means = np.sqrt(np.mean(err[good][:n].reshape(-1, 20, 3).mean(axis=1) ** 2, axis=0))
    assert np.all(means[:2] < 0.04) and means[2] < 0.08, means
    assert w["qc_flags"].dtype == np.uint32 and len(QC_BITS) == 9


def test_undeclared_alpha_offset_biases_vertical_wind_by_tas_times_offset(tmp_path, declared):
    """An undeclared 0.5 deg angle-of-attack offset adds ~ -TAS sin(0.5 deg) to the w
    error (about -0.7 m/s at 80 m/s). Against the same flight with the offset declared, so
    that the navigation's own contribution cancels: within 5 % (pitch and sideslip
    geometry; was 15 % against the truth with true navigation)."""
    w, good, err = run_wind(tmp_path, {"wing_flex": 0.0, "probe_alpha_offset": 0.5},
                            undeclared=["probe_alpha_offset"])
    w0, good0, err0 = declared
    assert np.array_equal(w["gps_time_s"].to_numpy(), w0["gps_time_s"].to_numpy())
    level = good & good0 & (w["tas_ms"].to_numpy() > 60)
    expected = -np.mean(w["tas_ms"].to_numpy()[level]) * np.sin(np.radians(0.5))
    assert np.mean(err[level, 2] - err0[level, 2]) == pytest.approx(expected, rel=0.05)
