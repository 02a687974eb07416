"""Sensor streams onto the bus and the thumb drive, as the DIO writes them.

What happens here, in order (``spec/dio-dump.md``, "The drive"):

* logging opens when the GPS ground speed exceeds 20 m/s and closes when it falls below
  5 m/s; frames outside a logging window are not written;
* frames are dropped at random (bus overrun, rate ``drop_probability``) and DIO_STATUS
  reports how many since its last status, once a second;
* every frame is stamped with the logger clock: an arbitrary start and a drift of
  ``logger_drift`` ppm (effect ``logger_drift``), plus a few microseconds of arrival jitter;
* a window longer than an hour is split into files of at most an hour, each named
  ``MMDDhhmm`` from the UTC time of its first frame, a BLF raw set and a TXT table beside it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from processing.bus.blf import write_blf
from processing.bus.codec import BusSpec, encode_message, load_bus
from processing.ingest.txt import write_txt
from processing.timescale import gps_to_datetime, gps_to_unix

OPEN_SPEED_MS = 20.0
CLOSE_SPEED_MS = 5.0
MAX_FILE_S = 3600.0
DRIVE_KIB = 8 * 1024 * 1024
#: Status columns whose bit 1 reports a saturated field (ADP_PRESS bit 1 is "heater on").
SATURATION_STATUS = {"IMU_RATE": "status", "IMU_ACCEL": "status",
                     "ADP_ACCEL": "status"}


@dataclass
class LoggerClock:
    """The DIO's clock: logger = start + (gps - gps0) * (1 + drift)."""

    gps0_s: float
    start_s: float
    drift_ppm: float

    def stamp(self, gps_s: np.ndarray) -> np.ndarray:
        return self.start_s + (np.asarray(gps_s) - self.gps0_s) * (1.0 + self.drift_ppm * 1e-6)


@dataclass
class BusOptions:
    """How the bus and the logger behave."""

    drop_probability: float = 2e-5
    logger_drift_ppm: float = 30.0
    jitter_s: float = 20e-6
    seed: int = 0
    compression_level: int = 6
    #: file index DIO_STATUS reports for the first file (0 for a flight's first file)
    first_file_index: int = 0


@dataclass
class WrittenFile:
    """One file set the DIO wrote."""

    base: str
    blf: Path
    txt: Path
    gps_start_s: float
    gps_end_s: float
    frames: int


@dataclass
class WrittenFlight:
    """What one logging window put on the drive, with its truth about the bus."""

    files: list[WrittenFile] = field(default_factory=list)
    clock: LoggerClock | None = None
    dropped_frames: int = 0
    window_gps_s: tuple[float, float] = (np.nan, np.nan)


def logging_windows(epoch_gps_s: np.ndarray, ground_speed_ms: np.ndarray) -> list:
    """(open, close) GPS times of each logging window (20 m/s opens, 5 m/s closes)."""
    windows, open_t = [], None
    for t, v in zip(epoch_gps_s, ground_speed_ms, strict=True):
        if open_t is None and v > OPEN_SPEED_MS:
            open_t = t
        elif open_t is not None and v < CLOSE_SPEED_MS:
            windows.append((open_t, t))
            open_t = None
    if open_t is not None:
        windows.append((open_t, float(epoch_gps_s[-1]) + 1.0))
    return windows


def _encode_all(messages: dict[str, pd.DataFrame], bus: BusSpec):
    """(bus time, id, payload) of every frame of every message, in bus-time order."""
    times, ids, payloads = [], [], []
    for name, table in messages.items():
        msg = bus.by_name[name]
        values = {c: table[c].to_numpy() for c in table.columns if c != "bus_time_s"}
        payload, saturated = encode_message(msg, values, n=len(table))
        status = SATURATION_STATUS.get(name)
        if status and saturated.any():
            sig = msg.signal(status)
            byte = sig.start_bit // 8
            payload[saturated, byte] |= 0x02
        times.append(table["bus_time_s"].to_numpy())
        ids.append(np.full(len(table), msg.frame_id, np.uint32))
        payloads.append(payload)
    t = np.concatenate(times)
    order = np.argsort(t, kind="stable")
    return t[order], np.concatenate(ids)[order], np.concatenate(payloads)[order]


def _dio_status(t0: float, t1: float, dropped_t: np.ndarray, file_index: np.ndarray,
                bytes_per_s: float) -> pd.DataFrame:
    """DIO_STATUS at 1 Hz over a window, counting the drops since the previous one."""
    t = np.arange(np.ceil(t0) + 0.5, t1, 1.0)
    counts = np.diff(np.searchsorted(dropped_t, np.r_[t0, t]))
    free = DRIVE_KIB - (t - t0) * bytes_per_s / 1024.0 - 4096.0
    return pd.DataFrame({
        "bus_time_s": t,
        "logging": np.ones(t.size),
        "file_index": file_index(t),
        "free_kib": np.maximum(free, 0.0),
        "frames_dropped": np.minimum(counts, 65535),
    })


def utc_base_name(gps_s: float) -> str:
    """MMDDhhmm of the UTC time of a GPS instant."""
    t = gps_to_datetime(gps_s)
    return t.strftime("%m%d%H%M")


def write_drive_flight(
    drive: Path,
    messages: dict[str, pd.DataFrame],
    txt: pd.DataFrame,
    options: BusOptions,
    bus: BusSpec | None = None,
) -> list[WrittenFlight]:
    """Write the logging windows of one simulated flight to ``drive``; returns what was written.

    ``messages`` are the sensor streams keyed by DBC message name (``bus_time_s`` plus
    signal columns in physical units), ``txt`` the CPM's 5 Hz table with ``bus_time_s``.
    """
    bus = bus or load_bus()
    drive.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([options.seed, 0xB05])
    vel = messages["GPS1_VEL"]
    speed = np.hypot(vel["vn"].to_numpy(), vel["ve"].to_numpy())
    windows = logging_windows(vel["bus_time_s"].to_numpy(), speed)
    t_all, id_all, pl_all = _encode_all(messages, bus)
    status_msg = bus.by_name["DIO_STATUS"]
    written = []
    for w_open, w_close in windows:
        sel = (t_all >= w_open) & (t_all <= w_close)
        t, ids, pl = t_all[sel], id_all[sel], pl_all[sel]
        drop = rng.random(t.size) < options.drop_probability
        dropped_t = t[drop]
        t, ids, pl = t[~drop], ids[~drop], pl[~drop]
        n_files = int(np.ceil((w_close - w_open) / MAX_FILE_S))
        edges = w_open + MAX_FILE_S * np.arange(n_files + 1)
        edges[-1] = max(edges[-1], w_close + 1.0)

        def file_index(times, edges=edges):
            return np.searchsorted(edges, times, side="right") - 1 + options.first_file_index

        rate = 48.0 * t.size / max(w_close - w_open, 1.0)
        status = _dio_status(w_open, w_close, dropped_t, file_index, rate)
        spl, _ = encode_message(status_msg, {c: status[c].to_numpy() for c in status.columns
                                             if c != "bus_time_s"})
        t = np.r_[t, status["bus_time_s"].to_numpy()]
        ids = np.r_[ids, np.full(len(status), status_msg.frame_id, np.uint32)]
        pl = np.concatenate([pl, spl])
        order = np.argsort(t, kind="stable")
        t, ids, pl = t[order], ids[order], pl[order]
        clock = LoggerClock(
            gps0_s=w_open,
            start_s=_logger_start(w_open, rng),
            drift_ppm=options.logger_drift_ppm,
        )
        stamps = clock.stamp(t) + rng.uniform(0.0, options.jitter_s, t.size)
        # Arrival stamps of frames sent back to back keep their order.
        stamps = np.maximum.accumulate(stamps)
        flight = WrittenFlight(clock=clock, dropped_frames=int(drop.sum()),
                               window_gps_s=(float(w_open), float(w_close)))
        fidx = np.searchsorted(edges, t, side="right") - 1
        for k in range(n_files):
            s = fidx == k
            if not s.any():
                continue
            base = utc_base_name(float(t[s][0]))
            blf = drive / f"{base}.BLF"
            write_blf(blf, stamps[s], ids[s], pl[s], compression_level=options.compression_level)
            rows = txt[(txt["bus_time_s"] >= t[s][0]) & (txt["bus_time_s"] <= t[s][-1])]
            txt_path = drive / f"{base}.TXT"
            write_txt(txt_path, rows)
            flight.files.append(WrittenFile(base, blf, txt_path, float(t[s][0]),
                                            float(t[s][-1]), int(s.sum())))
        written.append(flight)
    return written


def _logger_start(gps_open_s: float, rng: np.random.Generator) -> float:
    """An arbitrary logger start: the DIO's real-time clock, set roughly, Unix-like seconds."""
    unix = float(gps_to_unix(gps_open_s))
    return float(np.floor(unix + rng.uniform(-3 * 86400.0, 3 * 86400.0)))


def write_strays(drive: Path) -> None:
    """Files a real drive carries that the DIO did not write."""
    svi = drive / "System Volume Information"
    svi.mkdir(parents=True, exist_ok=True)
    (svi / "IndexerVolumeGuid").write_bytes("{3F2504E0-4F89-11D3-9A0C-0305E82C3301}"
                                            .encode("utf-16-le"))
    (drive / "crew_notes.doc").write_bytes(b"\xd0\xcf\x11\xe0 copied by a user\n")
