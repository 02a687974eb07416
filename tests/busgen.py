"""A small hand-made bus log for reader tests that need no simulator.

Every message of the DBC at its spec rate for ``seconds`` of flight, with known values, a
logger clock with offset and drift, and GPS frames arriving a known latency after their
epoch. Values are simple functions of time so a test can recompute them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from processing.bus.codec import encode_message, load_bus

WEEK = 2417
TOW0_S = 345_600.0
LOGGER_START_S = 1.7e9
DRIFT_PPM = 35.0


@dataclass
class MiniLog:
    """Frames in bus order with the logger stamps, and the values that went in."""

    logger_time_s: np.ndarray
    ids: np.ndarray
    payload: np.ndarray
    gps_time_s: np.ndarray  # true GPS time each frame reached the logger
    values: dict


def logger_clock(gps_s):
    gps0 = WEEK * 604800.0 + TOW0_S
    return LOGGER_START_S + (np.asarray(gps_s) - gps0) * (1 + DRIFT_PPM * 1e-6)


def make_log(seconds: float = 60.0, seed: int = 0, start_s: float = 0.0) -> MiniLog:
    """Frames of every message for ``seconds`` from ``start_s`` after the usual start (see
    module docstring)."""
    bus = load_bus()
    rng = np.random.default_rng(seed)
    gps0 = WEEK * 604800.0 + TOW0_S + start_s
    tables = []

    def add(name, t, **vals):
        tables.append((name, np.asarray(t, float), {k: np.asarray(v) for k, v in vals.items()}))

    n_imu = int(seconds * 40)
    t_imu = gps0 + 0.003 + np.arange(n_imu) / 40.0
    seq = np.arange(n_imu) % 256
    add("IMU_RATE", t_imu, seq=seq, status=np.ones(n_imu), P=np.sin(t_imu - gps0),
        Q=0.5 * np.cos(t_imu - gps0), R=np.full(n_imu, 1.5))
    add("IMU_ACCEL", t_imu + 0.0003, seq=seq, status=np.ones(n_imu), ax=np.full(n_imu, 0.2),
        ay=np.zeros(n_imu), az=np.full(n_imu, -9.79))
    n_ep = int(seconds * 5)
    epoch = gps0 + np.arange(n_ep) * 0.2
    for board, base in ((1, "GPS1"), (2, "GPS2")):
        lat = 0.022 + rng.uniform(0, 0.1, n_ep) + 0.003 * (board - 1)
        t = epoch + lat
        tow_ms = np.rint((epoch - WEEK * 604800.0) * 1000).astype(np.int64)
        add(f"{base}_TIME", t, week=np.full(n_ep, WEEK), tow_ms=tow_ms, sats_used=np.full(n_ep, 7),
            fix=np.full(n_ep, 3))
        add(f"{base}_VEL", t + 0.0003, vn=np.full(n_ep, 100.0), ve=np.full(n_ep, -3.0 * board),
            vd=np.full(n_ep, -0.5))
        add(f"{base}_POS1", t + 0.0006, lat=np.full(n_ep, 22.3), lon=np.full(n_ep, 113.9))
        add(f"{base}_POS2", t + 0.0009, height=np.full(n_ep, 900.0), hacc=np.ones(n_ep),
            sacc=np.full(n_ep, 0.03))
        for k, prn in enumerate((5, 12)):
            tag = (tow_ms // 200) & 0xFF
            add(f"{base}_SV", t + 0.0012 + 0.0006 * k, prn=np.full(n_ep, prn), epoch_tag=tag,
                los_n=np.full(n_ep, 0.6), los_e=np.full(n_ep, 0.0), los_d=np.full(n_ep, -0.8))
            add(f"{base}_PHASE", t + 0.0015 + 0.0006 * k, prn=np.full(n_ep, prn), epoch_tag=tag,
                lock_count=np.zeros(n_ep), cn0=np.full(n_ep, 45.0),
                phase=(1000.0 * np.arange(n_ep) + 17.25 * board) % 2**24)
    n_adp = int(seconds * 20)
    t_adp = gps0 + 0.011 + np.arange(n_adp) / 20.0
    sq = np.arange(n_adp) % 256
    add("ADP_PRESS", t_adp, seq=sq, status=np.ones(n_adp), q=np.full(n_adp, 5000.0),
        p_alpha=np.full(n_adp, 20.0), p_beta=np.full(n_adp, -3.0))
    add("ADP_MET", t_adp + 0.0003, static_pressure=np.full(n_adp, 90000.0),
        thermistor=np.full(n_adp, 15.0), rh=np.full(n_adp, 60.0), seq=sq)
    add("ADP_ACCEL", gps0 + 0.007 + np.arange(n_imu) / 40.0, seq=seq, status=np.ones(n_imu),
        ax=np.zeros(n_imu), ay=np.full(n_imu, 1.1), az=np.full(n_imu, -9.7))
    t_cpm = epoch + 0.05
    add("CPM_ATT", t_cpm, roll=np.zeros(n_ep), pitch=np.full(n_ep, 2.0),
        heading=np.full(n_ep, 90.0), tow_ms_low16=(tow_ms & 0xFFFF))
    add("CPM_WIND", t_cpm + 0.0003, u=np.ones(n_ep), v=np.full(n_ep, 2.0), w=np.zeros(n_ep),
        tas=np.full(n_ep, 99.0))
    add("CPM_MET", t_cpm + 0.0006, temperature=np.full(n_ep, 14.0), rh=np.full(n_ep, 60.0),
        static_pressure=np.full(n_ep, 90000.0))
    t_dio = gps0 + 0.5 + np.arange(int(seconds))
    add("IMU_STATUS", t_dio + 0.1, temperature=np.full(t_dio.size, 30.0),
        bit_flags=np.zeros(t_dio.size), cycle_counter=np.arange(t_dio.size))
    add("DIO_STATUS", t_dio, logging=np.ones(t_dio.size), file_index=np.zeros(t_dio.size),
        free_kib=np.full(t_dio.size, 7e6), frames_dropped=np.zeros(t_dio.size))

    times, ids, pls, values = [], [], [], {}
    for name, t, vals in tables:
        msg = bus.by_name[name]
        pl, _ = encode_message(msg, vals, n=t.size)
        times.append(t)
        ids.append(np.full(t.size, msg.frame_id, np.uint32))
        pls.append(pl)
        values[name] = pd.DataFrame({"gps_time_s": t, **vals})
    t = np.concatenate(times)
    order = np.argsort(t, kind="stable")
    t = t[order]
    return MiniLog(logger_clock(t), np.concatenate(ids)[order], np.concatenate(pls)[order], t,
                   values)
