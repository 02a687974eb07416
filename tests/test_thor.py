"""Real data: UMN Thor flight 75 through the adapter, filter 1 and one closed-loop iteration.

Tolerances against the onboard EKF (measured on this file, from 60 s after alignment to
landing): roll 0.9 deg RMS, pitch 0.5 deg, heading 0.8 deg. The bounds (2, 1.5, 3 deg) leave
room for filter retuning; a divergent or wrongly-signed navigation is off by tens of degrees.
"""

import json

import numpy as np
import pytest

from processing.adapters.umn_thor import read_thor
from processing.diagnostics.flight_chain import FlightChain
from processing.diagnostics.run import diagnose_flight
from tests.shared_data import data_file
from validation.thor import (
    THOR_FILE,
    airborne_end_s,
    attitude_vs_ekf,
    candidates,
    onboard_ekf,
    slice_flight,
    thor_config,
)

G_MS2 = 9.806


@pytest.fixture(scope="module")
def flight():
    return read_thor(data_file("flights", "umn_thor_flight75", THOR_FILE.name))


@pytest.fixture(scope="module")
def chain_state(flight):
    return FlightChain(flight).run(thor_config()).extra["state"]


def test_streams_shapes_and_rates(flight):
    imu, gps1, gps2, adp = (flight.streams[k] for k in ("imu", "gps1", "gps2", "adp"))
    assert len(imu) == len(adp) == 34812
    assert np.median(np.diff(imu["gps_time_s"])) == pytest.approx(0.02, abs=1e-6)
    assert 600 <= len(gps1) <= 700
    assert flight.report["gps_mean_rate_hz"] == pytest.approx(1.0, abs=0.05)
    assert np.all(np.diff(gps1["epoch_gps_time_s"]) > 0.5)  # held values removed
    assert gps2.equals(gps1)
    assert not any(k.endswith("_phase") for k in flight.streams)
    flying = adp["q_pa"] > 100.0
    assert 150.0 < adp["q_pa"].max() < 400.0  # 20 m/s is about 250 Pa
    assert adp["static_pa"].between(95e3, 100e3).all()
    assert adp["thermistor_c"][flying].between(10.0, 16.0).all()  # ISA near 300 m


def test_specific_force_at_rest_is_g(flight):
    imu = flight.streams["imu"]
    rest = imu["logger_time_s"].between(1.0, 30.0)
    f = imu.loc[rest, ["ax_ms2", "ay_ms2", "az_ms2"]].to_numpy().mean(axis=0)
    assert f[2] < -9.5  # z down: specific force at rest points up
    assert np.linalg.norm(f) == pytest.approx(G_MS2, abs=0.2)


def test_navigation_agrees_with_onboard_ekf(chain_state):
    rep = chain_state.report["navigation"]
    assert "filter 2 skipped" in rep["filter2"]
    att = attitude_vs_ekf(chain_state.products["navigation"], onboard_ekf(),
                          t_end=airborne_end_s())
    assert att["roll_deg"]["rms"] < 2.0
    assert att["pitch_deg"]["rms"] < 1.5
    assert att["heading_deg"]["rms"] < 3.0


def test_one_loop_iteration_on_a_slice(flight, tmp_path):
    part = slice_flight(flight, 200.0, 420.0)
    lag = [c for c in candidates() if c.name == "gps_lag"]
    doc = diagnose_flight(part, thor_config(), None, tmp_path, candidates=lag)
    on_disk = json.loads((tmp_path / "diagnosis.json").read_text())
    assert on_disk["flight_id"] == flight.flight_id
    assert {"iterations", "unexplained", "tested", "final_model"} <= set(on_disk)
    assert (tmp_path / "report.html").is_file()
    tested = doc["tested"][0]
    assert [row["effect"] for row in tested] == ["gps_lag"]
    assert np.isfinite(tested[0]["statistic"]) and 0.0 <= tested[0]["p_value"] <= 1.0
    for it in doc["iterations"]:
        for side in ("before", "after"):
            rms = it[side]["innovation_rms"]["gps_velocity"]
            assert all(np.isfinite(v) for v in rms.values())
