"""The BLF reader, stream assembly and clock alignment on a hand-made log."""

from __future__ import annotations

import can
import numpy as np
import pytest

from processing.bus.blf import read_blf, write_blf
from processing.bus.codec import load_bus
from processing.ingest.clock import fit_clock
from processing.ingest.flights import ingest
from processing.ingest.streams import CanFrames, build_streams
from tests.busgen import WEEK, make_log


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    log = make_log(60.0)
    d = tmp_path_factory.mktemp("drive")
    path = d / "04300200.BLF"
    write_blf(path, log.logger_time_s, log.ids, log.payload)
    return log, path


def test_blf_matches_python_can_reader(mini):
    """Same frames, same stamps (1 ns: the file's resolution) as python-can's own reader."""
    log, path = mini
    ours = read_blf(path)
    ref = list(can.BLFReader(str(path)))
    assert len(ours) == len(ref) == len(log.ids)
    assert np.abs(ours.timestamp_s - np.array([m.timestamp for m in ref])).max() < 1e-6
    assert (ours.arbitration_id == np.array([m.arbitration_id for m in ref])).all()
    assert (ours.payload == np.array([list(m.data) for m in ref], np.uint8)).all()


def test_reads_what_python_can_writes(tmp_path):
    """A BLF written by python-can's BLFWriter (another tool's dump) reads frame for frame."""
    log = make_log(5.0)
    path = tmp_path / "other.blf"
    with can.BLFWriter(str(path)) as w:
        for t, i, p in zip(log.logger_time_s, log.ids, log.payload, strict=True):
            w.on_message_received(can.Message(timestamp=t, arbitration_id=int(i), data=bytes(p),
                                              is_extended_id=False))
    ours = read_blf(path)
    assert len(ours) == len(log.ids)
    assert np.abs(ours.timestamp_s - log.logger_time_s).max() < 2e-6
    assert (ours.payload == log.payload).all()


def test_streams_decode_to_the_values_sent(mini):
    """Every stream's decoded values equal what was encoded, within the field's step."""
    log, path = mini
    b = read_blf(path)
    streams, counters = build_streams(CanFrames(b.timestamp_s, b.arbitration_id, b.dlc,
                                                b.payload), load_bus())
    assert sum(counters.dropped.values()) == 0
    imu = streams["imu"]
    assert len(imu) == len(log.values["IMU_RATE"])
    assert np.allclose(imu["p_dps"], log.values["IMU_RATE"]["P"], atol=0.0025)
    gps2 = streams["gps2"]
    assert np.allclose(gps2["ve_ms"], -6.0, atol=5e-4)
    ep = WEEK * 604800.0 + log.values["GPS2_TIME"]["tow_ms"].to_numpy() / 1000.0
    assert np.allclose(gps2["epoch_gps_time_s"], ep)
    ph = streams["gps1_phase"]
    assert len(ph) == 2 * len(log.values["GPS1_TIME"])
    assert set(ph["prn"]) == {5, 12}
    assert np.allclose(ph["los_d"], -0.8, atol=1e-4)
    assert np.allclose(streams["adp"]["q_pa"], 5000.0)
    assert len(streams["cpm"]) == len(log.values["CPM_ATT"])


def test_clock_map_puts_imu_frames_on_gps_time(mini):
    """IMU stamps map to their GPS send times within 0.5 ms.

    The hand-made GPS frames arrive 22 ms + U(0, 100) ms after their epoch (board 2 3 ms
    later); the map assumes 22 ms for the fastest, so its only error is the envelope's
    estimate of the minimum over 300 epochs per board (< 0.5 ms) and the drift fit.
    """
    log, path = mini
    b = read_blf(path)
    streams, _ = build_streams(CanFrames(b.timestamp_s, b.arbitration_id, b.dlc, b.payload),
                               load_bus())
    ep = np.concatenate([streams[g][["logger_time_s", "epoch_gps_time_s"]].to_numpy()
                         for g in ("gps1", "gps2")])
    cmap = fit_clock(ep[:, 0], ep[:, 1])
    err = cmap.to_gps(streams["imu"]["logger_time_s"].to_numpy()) - \
        log.values["IMU_RATE"]["gps_time_s"].to_numpy()
    assert np.abs(err).max() < 5e-4
    # Over 60 s the slope is known to about (envelope bias ~0.3 ms) / 30 s ~ 10 ppm.
    assert cmap.stats["drift_ppm"] == pytest.approx(35.0, abs=12.0)


def test_ingest_groups_one_flight_and_reports(mini):
    log, path = mini
    result = ingest(path.parent)
    assert len(result.flights) == 1
    fl = result.flights[0]
    assert fl.flight_id.startswith("2026")
    for name in ("imu", "gps1", "gps2", "gps1_phase", "gps2_phase", "adp", "adp_accel", "cpm"):
        assert name in fl.streams and "gps_time_s" in fl.streams[name], name
    assert fl.report["dropped"] == {}


@pytest.mark.parametrize("ext,writer", [("asc", can.ASCWriter), ("log", can.CanutilsLogWriter),
                                        ("trc", can.TRCWriter)])
def test_other_python_can_formats_read_like_blf(tmp_path, ext, writer):
    """ASC, candump and TRC logs of the same frames give the same streams as the BLF."""
    log = make_log(20.0)
    blf = tmp_path / "blf"
    blf.mkdir()
    write_blf(blf / "04300200.BLF", log.logger_time_s, log.ids, log.payload)
    other = tmp_path / ext
    other.mkdir()
    w = writer(str(other / f"04300200.{ext}"))
    for t, i, p in zip(log.logger_time_s, log.ids, log.payload, strict=True):
        w.on_message_received(can.Message(timestamp=t, arbitration_id=int(i), data=bytes(p),
                                          is_extended_id=False, channel=0))
    w.stop()
    a = ingest(blf).flights[0]
    b = ingest(other).flights[0]
    assert a.report["rows"] == b.report["rows"]
    # ASC and TRC keep 1 us / 0.1 ms of time: stamps agree to that, values exactly.
    assert np.allclose(a.streams["imu"]["gps_time_s"], b.streams["imu"]["gps_time_s"], atol=2e-4)
    assert (a.streams["imu"]["p_dps"].to_numpy() == b.streams["imu"]["p_dps"].to_numpy()).all()


def test_txt_table_with_a_cut_last_row(tmp_path):
    import pandas as pd

    from processing.ingest.txt import TXT_COLUMNS, read_txt, write_txt

    table = pd.DataFrame({c: np.arange(10, dtype=float) + k for k, c in enumerate(TXT_COLUMNS)})
    p = tmp_path / "04300200.TXT"
    write_txt(p, table)
    raw = p.read_bytes()
    p.write_bytes(raw[: raw.rstrip().rfind(b" ")])  # the last row loses its last field
    out, notes = read_txt(p)
    assert len(out) == 9 and notes["rows_dropped_incomplete"] == 1
    assert out["lat_deg"].tolist() == list(np.arange(9) + 1.0)


def test_frames_of_a_cycle_stamped_in_the_other_order_still_pair(tmp_path):
    """A logger that stamps IMU_ACCEL a little before IMU_RATE loses no cycle."""
    log = make_log(10.0)
    t = log.logger_time_s.copy()
    acc = log.ids == 0x101
    t[acc] -= 0.0008  # 0.8 ms before its IMU_RATE
    order = np.argsort(t, kind="stable")
    write_blf(tmp_path / "04300200.BLF", t[order], log.ids[order], log.payload[order])
    result = ingest(tmp_path)
    assert len(result.flights[0].streams["imu"]) == int((log.ids == 0x100).sum())
    assert "unpaired" not in result.report["files"][0]["dropped"]


def test_extended_identifier_frames_are_not_bus_messages(tmp_path):
    from processing.bus.blf import CAN_MSG_EXT

    log = make_log(10.0)
    ids = log.ids.astype(np.uint32).copy()
    ids[:50] |= np.uint32(CAN_MSG_EXT)
    write_blf(tmp_path / "04300200.BLF", log.logger_time_s, ids, log.payload)
    result = ingest(tmp_path)
    notes = result.report["files"][0]["reader_notes"]
    assert notes["extended_id_frames_dropped"] == 50
