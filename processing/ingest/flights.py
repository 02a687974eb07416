"""Read a drive into flights: decode every log, align its clock, group files into flights.

A flight is one take-off to landing. The DIO numbers the files of a flight (DIO_STATUS
``file_index``, 0 for the first); where a file carries no DIO status, a gap of more than
``NEW_FLIGHT_GAP_S`` since the previous file starts a new flight. The year, which file names
lack, comes from the GPS week in the data.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
import pandas as pd

from processing import __version__
from processing.bus.blf import BlfError, read_blf
from processing.bus.codec import BusSpec, load_bus
from processing.ingest.clock import ClockError, fit_clock
from processing.ingest.drive import DriveFile, InputError, open_input
from processing.ingest.streams import CanFrames, build_streams
from processing.ingest.txt import TxtFormatError, read_txt
from processing.timescale import gps_to_datetime

log = logging.getLogger(__name__)

DECODER_VERSION = f"{__version__}+dbc1"
NEW_FLIGHT_GAP_S = 300.0
IMU_GAP_S = 0.1
#: Streams written by ``flightmet ingest`` (interface.md names).
STREAM_NAMES = ("imu", "gps1", "gps2", "gps1_phase", "gps2_phase", "adp", "adp_accel", "cpm",
                "txt", "dio", "imu_status")


@dataclass
class FileResult:
    """One raw log after decoding (streams still on the logger clock until aligned)."""

    file: DriveFile
    streams: dict
    report: dict
    gps_start_s: float = np.nan
    gps_end_s: float = np.nan
    file_index: int | None = None


@dataclass
class Flight:
    """One flight's streams on GPS time, and its part of the ingest report."""

    flight_id: str
    files: list[FileResult]
    streams: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)


@dataclass
class IngestResult:
    """Every flight of an input and the whole report."""

    flights: list[Flight]
    report: dict


def gps_to_utc_datetime(gps_s: float) -> dt.datetime:
    """UTC datetime of GPS seconds (leap seconds of the date, processing.timescale)."""
    return gps_to_datetime(gps_s)


def read_can_log(f: DriveFile) -> tuple[CanFrames, dict]:
    """Frames of a raw log: BLF natively, other python-can formats through python-can."""
    if f.fmt == "blf":
        b = read_blf(f.path)
        std = ~b.is_extended
        if not std.all():
            # The bus is CAN 2.0A: a 29-bit frame is not one of its messages, whatever its id.
            b.notes["extended_id_frames_dropped"] = int((~std).sum())
        return CanFrames(b.timestamp_s[std], b.arbitration_id[std], b.dlc[std],
                         b.payload[std]), b.notes
    if f.fmt == "mf4":
        raise InputError(f"{f.relative}: MF4 logs need the optional asammdf package")
    try:
        msgs = list(can.LogReader(str(f.path)))
    except (ValueError, OSError, UnicodeDecodeError, IndexError) as exc:
        raise InputError(f"{f.relative}: not a readable {f.fmt.upper()} CAN log ({exc})") \
            from exc
    skipped = sum(1 for m in msgs if m.is_error_frame or m.is_remote_frame or m.is_extended_id)
    msgs = [m for m in msgs
            if not m.is_error_frame and not m.is_remote_frame and not m.is_extended_id]
    n = len(msgs)
    payload = np.zeros((n, 8), np.uint8)
    for i, m in enumerate(msgs):
        data = np.frombuffer(bytes(m.data)[:8], dtype=np.uint8)
        payload[i, : data.size] = data
    frames = CanFrames(
        np.array([m.timestamp for m in msgs], dtype=float),
        np.array([m.arbitration_id for m in msgs], dtype=np.uint32),
        np.array([len(m.data) for m in msgs], dtype=np.uint8),
        payload,
    )
    return frames, {"reader": "python-can", "error_remote_or_extended_frames": skipped}


def decode_file(f: DriveFile, bus: BusSpec, min_latency_s: float) -> FileResult:
    """Decode one raw log, fit its clock and put its streams on GPS time."""
    report = {"name": f.relative, "format": f.fmt, "bytes": f.path.stat().st_size}
    if report["bytes"] == 0:
        report["problems"] = [f"{f.relative}: zero-length file (nothing to read)"]
        return FileResult(f, {}, report)
    frames, notes = read_can_log(f)
    report["frames"] = len(frames)
    report["reader_notes"] = {k: v for k, v in notes.items() if k != "problems"}
    report["problems"] = list(notes.get("problems", []))
    streams, counters = build_streams(frames, bus)
    report.update(counters.as_dict())
    epochs = [streams[k][["logger_time_s", "epoch_gps_time_s"]]
              for k in ("gps1", "gps2") if k in streams]
    if not epochs:
        report["problems"].append(f"{f.relative}: no GPS time frames: the file cannot be put "
                                  "on GPS time and is not used")
        return FileResult(f, {}, report)
    ep = pd.concat(epochs)
    try:
        cmap = fit_clock(ep["logger_time_s"].to_numpy(), ep["epoch_gps_time_s"].to_numpy(),
                         min_latency_s=min_latency_s)
    except ClockError as exc:
        report["problems"].append(f"{f.relative}: {exc}")
        return FileResult(f, {}, report)
    report["clock"] = cmap.stats
    for table in streams.values():
        table.insert(1, "gps_time_s", cmap.to_gps(table["logger_time_s"].to_numpy()))
    res = FileResult(f, streams, report)
    res.gps_start_s = float(ep["epoch_gps_time_s"].min())
    res.gps_end_s = float(ep["epoch_gps_time_s"].max())
    if "dio" in streams and len(streams["dio"]):
        res.file_index = int(streams["dio"]["file_index"].iloc[0])
        report["dio_frames_dropped"] = int(streams["dio"]["frames_dropped"].sum())
    _check_name(res)
    return res


def _check_name(res: FileResult) -> None:
    """The MMDDhhmm name should match the UTC time of the file's first GPS epoch."""
    if not res.file.base:
        return
    start = gps_to_utc_datetime(res.gps_start_s)
    expected = start.strftime("%m%d%H%M")
    res.report["utc_start"] = start.isoformat()
    if expected != res.file.base:
        res.report.setdefault("notes", []).append(
            f"name {res.file.base} differs from the first GPS epoch's UTC time {expected}")


def group_flights(files: list[FileResult]) -> list[list[FileResult]]:
    """Files grouped into flights, in time order."""
    usable = sorted((f for f in files if f.streams), key=lambda f: f.gps_start_s)
    groups: list[list[FileResult]] = []
    for f in usable:
        new = not groups
        if groups:
            prev = groups[-1][-1]
            if f.file_index == 0 or f.gps_start_s - prev.gps_end_s > NEW_FLIGHT_GAP_S:
                new = True
        if new:
            groups.append([f])
        else:
            groups[-1].append(f)
    return groups


def _txt_for(group: list[FileResult], tables: dict[str, DriveFile], report: dict):
    """The real-time tables beside a flight's raw files, on GPS time."""
    parts = []
    for f in group:
        t = tables.get(f.file.base)
        if t is None:
            continue
        try:
            table, notes = read_txt(t.path)
        except TxtFormatError as exc:
            report.setdefault("problems", []).append(str(exc))
            continue
        report.setdefault("tables", []).append({"name": t.relative, **notes})
        if table.empty:
            continue
        day0 = np.floor(f.gps_start_s / 86400.0) * 86400.0
        tod = table["time_of_day_s"].to_numpy()
        # The table's clock is GPS seconds of the day: add a day after midnight.
        rollover = np.r_[0, np.cumsum(np.diff(tod) < -43200.0)]
        gps = day0 + tod + 86400.0 * rollover
        if gps[0] < f.gps_start_s - 43200.0:
            gps += 86400.0
        table.insert(0, "gps_time_s", gps)
        parts.append(table)
    return pd.concat(parts, ignore_index=True) if parts else None


def _imu_gaps(imu: pd.DataFrame) -> dict:
    """Gaps in the IMU stream longer than IMU_GAP_S."""
    t = imu["gps_time_s"].to_numpy()
    d = np.diff(t)
    idx = np.flatnonzero(d > IMU_GAP_S)
    return {
        "count": int(idx.size),
        "total_s": float(d[idx].sum()) if idx.size else 0.0,
        "first": [{"after_gps_time_s": float(t[i]), "length_s": float(d[i])} for i in idx[:20]],
    }


def assemble_flight(group: list[FileResult], tables: dict[str, DriveFile]) -> Flight:
    """Concatenate a flight's files per stream on GPS time."""
    streams = {}
    names = sorted({k for f in group for k in f.streams})
    for name in names:
        parts = [f.streams[name] for f in group if name in f.streams]
        table = pd.concat(parts, ignore_index=True)
        table = table.sort_values("gps_time_s", kind="stable").reset_index(drop=True)
        streams[name] = table
    start = min(f.gps_start_s for f in group)
    end = max(f.gps_end_s for f in group)
    flight_id = gps_to_utc_datetime(start).strftime("%Y%m%dT%H%M%SZ")
    report = {
        "flight_id": flight_id,
        "files": [f.file.relative for f in group],
        "gps_start_s": start,
        "gps_end_s": end,
        "utc_start": gps_to_utc_datetime(start).isoformat(),
        "utc_end": gps_to_utc_datetime(end).isoformat(),
        "duration_s": end - start,
        "rows": {k: len(v) for k, v in streams.items()},
    }
    txt = _txt_for(group, tables, report)
    if txt is not None:
        streams["txt"] = txt
        report["rows"]["txt"] = len(txt)
    if "imu" in streams:
        report["imu_gaps"] = _imu_gaps(streams["imu"])
    dropped: dict = {}
    for f in group:
        for reason, n in f.report.get("dropped", {}).items():
            dropped[reason] = dropped.get(reason, 0) + n
    report["dropped"] = dropped
    report["dio_frames_dropped"] = sum(f.report.get("dio_frames_dropped", 0) for f in group)
    for f in group:
        f.report["flight_id"] = flight_id
    return Flight(flight_id, group, streams, report)


def ingest(input_paths, bus_path: str | None = None, min_latency_s: float = 0.022,
           ) -> IngestResult:
    """Read an input (folder, archive or files) into flights with a full report."""
    bus = load_bus(bus_path)
    contents = open_input(input_paths)
    try:
        results, file_reports = [], []
        for f in contents.raw:
            log.info("decoding", extra={"file": f.relative})
            try:
                res = decode_file(f, bus, min_latency_s)
            except (BlfError, InputError, zlib.error) as exc:
                file_reports.append({"name": f.relative, "format": f.fmt,
                                     "problems": [str(exc)], "used": False})
                continue
            results.append(res)
            res.report["used"] = bool(res.streams)
            file_reports.append(res.report)
        flights = [assemble_flight(g, contents.tables) for g in group_flights(results)]
        used_tables = {b for fl in flights for b in (f.file.base for f in fl.files)}
        report = {
            "source": contents.source,
            "decoder_version": DECODER_VERSION,
            "dbc": Path(bus.path).name,
            "files": file_reports,
            "tables_without_raw": [t.relative for b, t in contents.tables.items()
                                   if b not in used_tables],
            "ignored": [{"name": f.relative, "reason": f.note} for f in contents.ignored],
            "flights": [fl.report for fl in flights],
        }
        if not flights:
            reasons = "; ".join(p for r in file_reports for p in r.get("problems", [])) or \
                "no raw CAN log found"
            raise InputError(f"{contents.source}: no flight could be read ({reasons})")
        return IngestResult(flights, report)
    finally:
        contents.close()


def write_ingest(result: IngestResult, out_dir: str | Path) -> list[Path]:
    """``DIR/FLIGHT_ID/<stream>.parquet`` and ``ingest_report.json`` per flight."""
    out_dir = Path(out_dir)
    written = []
    for fl in result.flights:
        d = out_dir / fl.flight_id
        d.mkdir(parents=True, exist_ok=True)
        for name, table in fl.streams.items():
            table.to_parquet(d / f"{name}.parquet", index=False)
        report = {k: v for k, v in result.report.items() if k != "flights"}
        report["files"] = [r for r in result.report["files"]
                           if r.get("flight_id") == fl.flight_id]
        report["flight"] = fl.report
        (d / "ingest_report.json").write_text(json.dumps(report, indent=2, default=float))
        written.append(d)
    return written
