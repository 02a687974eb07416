"""Ingest of simulated drives: decoded values and times against what the simulator sent."""

from __future__ import annotations

import json

import numpy as np
import pytest

from processing.bus.codec import load_bus
from processing.ingest.flights import ingest
from processing.simulation import bus_writer
from processing.simulation.bus_writer import BusOptions, write_drive_flight
from processing.simulation.effects import SensorConfig
from processing.simulation.run import simulate
from processing.simulation.scenarios import make_truth
from processing.simulation.sensors import simulate_sensors


@pytest.fixture(scope="module")
def short_flight(tmp_path_factory):
    truth = make_truth("short", 3)
    streams = simulate_sensors(truth, SensorConfig.from_effects({}, 3))
    drive = tmp_path_factory.mktemp("drive")
    written = write_drive_flight(drive, streams.messages, streams.txt,
                                 BusOptions(seed=3, logger_drift_ppm=-42.0))
    return streams, written, ingest(drive)


def _match(sim_t, ing_t, tol_s=0.002):
    """Index into the simulated rows of each ingested row, by time."""
    j = np.clip(np.searchsorted(sim_t, ing_t), 1, len(sim_t) - 1)
    j = np.where(np.abs(sim_t[j - 1] - ing_t) < np.abs(sim_t[j] - ing_t), j - 1, j)
    assert np.abs(sim_t[j] - ing_t).max() < tol_s
    return j


def test_clock_alignment_recovers_bus_times(short_flight):
    """Ingest's GPS time of each IMU frame equals the time the simulator put it on the bus.

    Tolerance 1 ms: the map's only errors are the lower-envelope estimate of the minimum
    latency (the simulator's fastest frames arrive 22 ms after the epoch, as the map
    assumes; the envelope sits a fraction of a ms above) and 20 us of arrival jitter.
    """
    streams, written, result = short_flight
    imu = result.flights[0].streams["imu"]
    sim_t = streams.messages["IMU_RATE"]["bus_time_s"].to_numpy()
    j = _match(sim_t, imu["gps_time_s"].to_numpy(), tol_s=0.0125)
    err = imu["gps_time_s"].to_numpy() - sim_t[j]
    assert np.abs(err).max() < 1e-3
    clock = result.report["files"][0]["clock"]
    assert clock["drift_ppm"] == pytest.approx(-42.0, abs=1.0)


def test_decoded_values_equal_simulated_within_quantisation(short_flight):
    """Every decoded signal equals the simulated value within half its DBC step."""
    streams, written, result = short_flight
    fl = result.flights[0]
    bus = load_bus()
    checks = [
        ("imu", "IMU_RATE", {"p_dps": "P", "q_dps": "Q", "r_dps": "R"}),
        ("imu", "IMU_ACCEL", {"ax_ms2": "ax", "ay_ms2": "ay", "az_ms2": "az"}),
        ("adp", "ADP_PRESS", {"q_pa": "q", "p_alpha_pa": "p_alpha", "p_beta_pa": "p_beta"}),
        ("adp", "ADP_MET", {"static_pa": "static_pressure", "thermistor_c": "thermistor"}),
        ("adp_accel", "ADP_ACCEL", {"ax_ms2": "ax", "az_ms2": "az"}),
        ("gps1", "GPS1_VEL", {"vn_ms": "vn", "ve_ms": "ve", "vd_ms": "vd"}),
        ("gps2", "GPS2_POS1", {"lat_deg": "lat", "lon_deg": "lon"}),
        ("gps2", "GPS2_POS2", {"height_m": "height"}),
    ]
    for stream, msg_name, cols in checks:
        table = fl.streams[stream]
        sim = streams.messages[msg_name]
        j = _match(sim["bus_time_s"].to_numpy(), table["gps_time_s"].to_numpy(), tol_s=0.03)
        for ours, theirs in cols.items():
            step = bus.by_name[msg_name].signal(theirs).scale
            diff = np.abs(table[ours].to_numpy() - sim[theirs].to_numpy()[j])
            assert np.nanmax(diff) <= step / 2 + 1e-9, (stream, ours)


def test_phase_stream_matches_simulated_phase(short_flight):
    streams, written, result = short_flight
    ph = result.flights[0].streams["gps1_phase"]
    sim = streams.messages["GPS1_PHASE"]
    key = sim.assign(ep=np.rint(sim["bus_time_s"] * 5) / 5)
    assert set(ph["prn"]) <= set(sim["prn"].astype(int))
    # Phase is reported modulo 2^24 cycles in steps of 2^-8 cycle.
    assert ph["phase_cycles"].between(0, 2**24).all()
    assert len(ph) >= 0.99 * ((key["bus_time_s"] >= written[0].window_gps_s[0])
                              & (key["bus_time_s"] <= written[0].window_gps_s[1])).sum()


def test_txt_table_on_gps_time(short_flight):
    streams, written, result = short_flight
    txt = result.flights[0].streams["txt"]
    cpm = result.flights[0].streams["cpm"]
    assert len(txt) == pytest.approx(len(cpm), abs=3)
    j = _match(streams.txt["TIME"].to_numpy(), txt["time_of_day_s"].to_numpy(), tol_s=0.006)
    assert np.allclose(txt["tas_ms"], streams.txt["TAS"].to_numpy()[j], atol=0.006)
    # TIME is GPS seconds of the day: on GPS time it lands within 0.2 s of the bus time.
    lag = txt["gps_time_s"].to_numpy() - streams.txt["bus_time_s"].to_numpy()[j]
    assert np.abs(lag).max() < 0.2


def test_logging_window_and_report(short_flight):
    """Logging opens above 20 m/s and closes below 5 m/s; the report accounts for drops."""
    streams, written, result = short_flight
    g = result.flights[0].streams["gps1"]
    speed = np.hypot(g["vn_ms"], g["ve_ms"]).to_numpy()
    assert speed[0] > 19.0 and speed[-1] < 6.0
    rep = result.flights[0].report
    assert rep["dio_frames_dropped"] == written[0].dropped_frames
    assert rep["imu_gaps"]["count"] <= written[0].dropped_frames + 1


def test_long_flight_split_into_files_reads_as_one(tmp_path, monkeypatch):
    """A flight longer than the file limit is several files; ingest joins them into one."""
    monkeypatch.setattr(bus_writer, "MAX_FILE_S", 60.0)
    truth = make_truth("short", 4)
    streams = simulate_sensors(truth, SensorConfig.from_effects({}, 4))
    written = write_drive_flight(tmp_path, streams.messages, streams.txt, BusOptions(seed=4))
    assert len(written[0].files) >= 4
    result = ingest(tmp_path)
    assert len(result.flights) == 1
    fl = result.flights[0]
    assert len(fl.report["files"]) == len(written[0].files)
    assert np.all(np.diff(fl.streams["imu"]["gps_time_s"]) > 0)
    assert fl.report["imu_gaps"]["count"] <= written[0].dropped_frames + 1


def test_two_simulations_make_a_drive_with_two_flights(tmp_path):
    """Simulating into the same folder adds a flight; the drive then holds two days."""
    a = simulate("short", 11, tmp_path)
    b = simulate("short", 12, tmp_path)
    result = ingest(tmp_path / "drive")
    ids = [f.flight_id for f in result.flights]
    assert ids == sorted([a["flights"][0]["flight_id"], b["flights"][0]["flight_id"]])
    assert ids[0][:8] != ids[1][:8]
    ignored = {i["name"] for i in result.report["ignored"]}
    assert "crew_notes.doc" in ignored
    meta = json.loads((tmp_path / "truth" / ids[0] / "meta.json").read_text())
    assert meta["flight_id"] == ids[0]
