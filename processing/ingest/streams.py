"""CAN frames of one log file to per-sensor streams, with every loss counted.

Steps, all vectorised per identifier:

1. frames with an identifier the DBC does not know, or a length other than the DBC's, are
   dropped (``unknown_id``, ``bad_length``); frames out of time order are put back in order
   (``out_of_order`` counts them); exact repeats of a frame within 5 ms are dropped
   (``duplicate``);
2. each message is decoded with the DBC (``processing.bus.codec``);
3. messages are joined into samples: the two IMU frames of a cycle by ``seq``, the ADP
   pressure and met frames by ``seq``, the GPS frames of a board to the GPS_TIME frame that
   opens their epoch, SV and PHASE frames to their epoch by ``epoch_tag``, the three CPM
   frames by arrival; frames that cannot be joined are dropped and counted
   (``unpaired``, ``epoch_tag_mismatch``); sequence gaps are counted (``seq_gap_cycles``).

Nothing is interpolated or invented: a missing frame is a missing sample.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from processing.bus.codec import BusSpec, decode_words, payload_words

DUPLICATE_WINDOW_S = 0.005
GPS_EPOCH_S = 0.2


@dataclass
class CanFrames:
    """Frames of one log file as columns (logger clock)."""

    logger_time_s: np.ndarray
    arbitration_id: np.ndarray
    dlc: np.ndarray
    payload: np.ndarray  # (N, 8) uint8

    def __len__(self) -> int:
        return len(self.arbitration_id)


@dataclass
class StreamCounters:
    """What decoding one file found: frames per id and frames dropped per reason."""

    frames_per_id: dict = field(default_factory=dict)
    decoded_per_message: dict = field(default_factory=dict)
    dropped: Counter = field(default_factory=Counter)
    dropped_by_message: dict = field(default_factory=dict)

    def drop(self, reason: str, n: int, message: str | None = None) -> None:
        if n <= 0:
            return
        self.dropped[reason] += int(n)
        if message:
            per = self.dropped_by_message.setdefault(message, Counter())
            per[reason] += int(n)

    def as_dict(self) -> dict:
        return {
            "frames_per_id": {f"0x{k:03X}": v for k, v in sorted(self.frames_per_id.items())},
            "decoded_per_message": dict(sorted(self.decoded_per_message.items())),
            "dropped": dict(self.dropped),
            "dropped_by_message": {k: dict(v) for k, v in self.dropped_by_message.items()},
        }


def split_messages(frames: CanFrames, bus: BusSpec, counters: StreamCounters) -> dict:
    """Decoded tables per DBC message name (logger_time_s + physical signals)."""
    ids = frames.arbitration_id
    words = payload_words(frames.payload)
    # One stable sort (radix for 11-bit identifiers held as uint16); each message is a slice.
    key = ids.astype(np.uint16) if ids.size and int(ids.max()) < 65536 else ids
    by_id = np.argsort(key, kind="stable")
    sorted_ids = ids[by_id]
    uniq, first, counts = np.unique(sorted_ids, return_index=True, return_counts=True)
    counters.frames_per_id = {int(k): int(c) for k, c in zip(uniq, counts, strict=True)}
    counters.drop("unknown_id", int(sum(c for k, c in zip(uniq, counts, strict=True)
                                        if int(k) not in bus.by_id)))
    out = {}
    for frame_id, lo, cnt in zip(uniq, first, counts, strict=True):
        msg = bus.by_id.get(int(frame_id))
        if msg is None:
            continue
        sel = by_id[lo:lo + cnt]
        bad_len = frames.dlc[sel] != msg.length
        counters.drop("bad_length", int(bad_len.sum()), msg.name)
        if bad_len.any():
            sel = sel[~bad_len]
        t = frames.logger_time_s[sel]
        w = words[sel]
        backwards = np.r_[False, np.diff(t) < 0]
        if backwards.any():
            counters.dropped["out_of_order_reordered"] += int(backwards.sum())
            order = np.argsort(t, kind="stable")
            t, w = t[order], w[order]
        keep = _not_duplicate(t, w)
        counters.drop("duplicate", int((~keep).sum()), msg.name)
        if not keep.all():
            t, w = t[keep], w[keep]
        table = pd.DataFrame(decode_words(msg, w))
        table.insert(0, "logger_time_s", t)
        counters.decoded_per_message[msg.name] = len(table)
        out[msg.name] = table
    return out


def _not_duplicate(t: np.ndarray, words: np.ndarray) -> np.ndarray:
    """False for a frame whose exact payload already arrived within DUPLICATE_WINDOW_S.

    ``t`` is in time order. Each frame is compared with the earlier frames of the window
    (at most a few dozen: the satellites of one epoch), one shifted comparison per lag.
    """
    keep = np.ones(t.size, dtype=bool)
    if t.size < 2 or np.min(np.diff(t)) >= DUPLICATE_WINDOW_S:
        return keep
    first_in_window = np.searchsorted(t, t - DUPLICATE_WINDOW_S, side="left")
    max_lag = int(np.max(np.arange(t.size) - first_in_window))
    for lag in range(1, max_lag + 1):
        same = (words[lag:] == words[:-lag]) & (t[lag:] - t[:-lag] < DUPLICATE_WINDOW_S)
        keep[lag:] &= ~same
    return keep


def _seq_gaps(t: np.ndarray, period_s: float) -> int:
    """Cycles missing between consecutive samples of a periodic stream, from the stamps.

    The uint8 sequence counter wraps every 6.4 s (IMU), so the stamps, not the counter,
    tell how many cycles a gap holds.
    """
    if t.size < 2:
        return 0
    steps = np.rint(np.diff(t) / period_s).astype(np.int64)
    return int(np.clip(steps - 1, 0, None).sum())


def _pair_by_seq(first: pd.DataFrame, second: pd.DataFrame, seq_a: str, seq_b: str,
                 max_dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Row indices of (first, second) frames of one cycle: same seq, nearest in time.

    The spec sends the pair back to back, first then second; a logger that stamps them in
    the other order (or with a little jitter) is paired all the same: of the second-kind
    frames just before and just after, the nearest with the same seq within ``max_dt_s``.
    """
    ta = first["logger_time_s"].to_numpy()
    tb = second["logger_time_s"].to_numpy()
    if tb.size == 0 or ta.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    sa = first[seq_a].to_numpy()
    sb = second[seq_b].to_numpy()
    j = np.searchsorted(tb, ta)
    best = np.full(ta.size, -1, np.int64)
    best_dt = np.full(ta.size, np.inf)
    for cand in (j - 1, j):
        c = np.clip(cand, 0, tb.size - 1)
        dt = np.abs(tb[c] - ta)
        ok = (cand >= 0) & (cand < tb.size) & (sb[c] == sa) & (dt <= max_dt_s) & (dt < best_dt)
        best = np.where(ok, c, best)
        best_dt = np.where(ok, dt, best_dt)
    ia = np.flatnonzero(best >= 0)
    ib = best[ia]
    # A second frame claimed twice keeps its first claimant only.
    _, first_claim = np.unique(ib, return_index=True)
    return ia[first_claim], ib[first_claim]


def _joined(msgs: dict, first: str, second: str, max_dt_s: float,
            counters: StreamCounters) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The two messages of each cycle, row for row; the frames left alone are counted."""
    a, b = msgs[first], msgs[second]
    ia, ib = _pair_by_seq(a, b, "seq", "seq", max_dt_s)
    counters.drop("unpaired", len(a) - ia.size, first)
    counters.drop("unpaired", len(b) - ib.size, second)
    return a.iloc[ia].reset_index(drop=True), b.iloc[ib].reset_index(drop=True)


def imu_stream(msgs: dict, counters: StreamCounters) -> pd.DataFrame | None:
    """imu: p_dps q_dps r_dps ax_ms2 ay_ms2 az_ms2 seq status (40 Hz)."""
    if "IMU_RATE" not in msgs or "IMU_ACCEL" not in msgs:
        return None
    r, a = _joined(msgs, "IMU_RATE", "IMU_ACCEL", 0.012, counters)
    out = pd.DataFrame({
        "logger_time_s": r["logger_time_s"],
        "p_dps": r["P"], "q_dps": r["Q"], "r_dps": r["R"],
        "ax_ms2": a["ax"], "ay_ms2": a["ay"], "az_ms2": a["az"],
        "seq": r["seq"].astype(np.uint8),
        "status": (r["status"].to_numpy() | a["status"].to_numpy()).astype(np.uint8),
    })
    counters.drop("imu_seq_gap_cycles", _seq_gaps(out["logger_time_s"].to_numpy(), 0.025))
    return out


def adp_streams(msgs: dict, counters: StreamCounters) -> tuple:
    """adp (20 Hz pressures + met joined by seq) and adp_accel (40 Hz)."""
    adp = None
    if "ADP_PRESS" in msgs and "ADP_MET" in msgs:
        p, m = _joined(msgs, "ADP_PRESS", "ADP_MET", 0.02, counters)
        adp = pd.DataFrame({
            "logger_time_s": p["logger_time_s"],
            "q_pa": p["q"], "p_alpha_pa": p["p_alpha"], "p_beta_pa": p["p_beta"],
            "static_pa": m["static_pressure"], "thermistor_c": m["thermistor"],
            "rh_pct": m["rh"], "seq": p["seq"].astype(np.uint8),
            "status": p["status"].astype(np.uint8),
        })
        counters.drop("adp_seq_gap_cycles", _seq_gaps(adp["logger_time_s"].to_numpy(), 0.05))
    acc = None
    if "ADP_ACCEL" in msgs:
        a = msgs["ADP_ACCEL"]
        acc = pd.DataFrame({
            "logger_time_s": a["logger_time_s"],
            "ax_ms2": a["ax"], "ay_ms2": a["ay"], "az_ms2": a["az"],
            "seq": a["seq"].astype(np.uint8), "status": a["status"].astype(np.uint8),
        })
    return adp, acc


def _assign_to_epoch(t_epoch: np.ndarray, t: np.ndarray, max_dt_s: float) -> np.ndarray:
    """Index of the GPS_TIME frame that opens each frame's epoch, -1 if none."""
    k = np.searchsorted(t_epoch, t, side="right") - 1
    ok = (k >= 0) & (t - t_epoch[np.maximum(k, 0)] <= max_dt_s)
    return np.where(ok, k, -1)


def gps_streams(msgs: dict, board: int, counters: StreamCounters) -> tuple:
    """Per-epoch navigation table and per-epoch-and-satellite phase table of one board."""
    p = f"GPS{board}_"
    if p + "TIME" not in msgs:
        return None, None
    tm = msgs[p + "TIME"]
    t_ep = tm["logger_time_s"].to_numpy()
    epoch_gps = tm["week"].to_numpy() * 604800.0 + tm["tow_ms"].to_numpy() / 1000.0
    nav = pd.DataFrame({
        "logger_time_s": t_ep,
        "epoch_gps_time_s": epoch_gps,
        "sats": tm["sats_used"].astype(np.uint8),
        "fix": tm["fix"].astype(np.uint8),
    })
    fields = {
        "VEL": {"vn": "vn_ms", "ve": "ve_ms", "vd": "vd_ms"},
        "POS1": {"lat": "lat_deg", "lon": "lon_deg"},
        "POS2": {"height": "height_m", "hacc": "hacc_m", "sacc": "sacc_ms"},
    }
    for name, cols in fields.items():
        for c in cols.values():
            nav[c] = np.nan
        if p + name not in msgs:
            continue
        m = msgs[p + name]
        k = _assign_to_epoch(t_ep, m["logger_time_s"].to_numpy(), 0.05)
        taken = np.zeros(len(nav), dtype=bool)
        ok = k >= 0
        # One frame of each kind per epoch: a second one (repeat) is dropped.
        uk, first = np.unique(k[ok], return_index=True)
        rows = np.flatnonzero(ok)[first]
        counters.drop("unpaired", int((~ok).sum()) + int(ok.sum() - rows.size), p + name)
        taken[uk] = True
        for src, dst in cols.items():
            nav.loc[uk, dst] = m[src].to_numpy()[rows]
    missing_vel = int(nav["vn_ms"].isna().sum())
    counters.drop("epoch_without_velocity", missing_vel, p + "TIME")
    phase = _phase_table(msgs, p, t_ep, tm["tow_ms"].to_numpy(), epoch_gps, counters)
    return nav, phase


def _phase_table(msgs, p, t_ep, tow_ms, epoch_gps, counters) -> pd.DataFrame | None:
    """SV and PHASE frames joined per (epoch, PRN)."""
    if p + "PHASE" not in msgs:
        return None
    tags = (tow_ms.astype(np.int64) // 200) & 0xFF
    parts = {}
    for name in ("SV", "PHASE"):
        if p + name not in msgs:
            parts[name] = None
            continue
        m = msgs[p + name]
        k = _assign_to_epoch(t_ep, m["logger_time_s"].to_numpy(), 0.15)
        ok = k >= 0
        tag_ok = ok & (m["epoch_tag"].to_numpy() == tags[np.maximum(k, 0)])
        counters.drop("no_epoch", int((~ok).sum()), p + name)
        counters.drop("epoch_tag_mismatch", int((ok & ~tag_ok).sum()), p + name)
        sub = m[tag_ok].copy()
        sub["epoch_index"] = k[tag_ok]
        sub = sub.drop_duplicates(["epoch_index", "prn"])
        parts[name] = sub
    ph = parts["PHASE"]
    out = pd.DataFrame({
        "logger_time_s": ph["logger_time_s"].to_numpy(),
        "epoch_gps_time_s": epoch_gps[ph["epoch_index"].to_numpy()],
        "prn": ph["prn"].astype(np.uint8).to_numpy(),
        "phase_cycles": ph["phase"].to_numpy(),
        "lock_count": ph["lock_count"].astype(np.uint8).to_numpy(),
        "cn0_dbhz": ph["cn0"].to_numpy(),
        "epoch_index": ph["epoch_index"].to_numpy(),
    })
    sv = parts["SV"]
    if sv is not None:
        los = sv[["epoch_index", "prn", "los_n", "los_e", "los_d"]]
        out = out.merge(los, on=["epoch_index", "prn"], how="left")
        counters.drop("phase_without_los", int(out["los_n"].isna().sum()), p + "PHASE")
    else:
        out["los_n"] = out["los_e"] = out["los_d"] = np.nan
    return out.drop(columns="epoch_index")


def cpm_stream(msgs: dict, counters: StreamCounters) -> pd.DataFrame | None:
    """cpm: the in-flight solution as broadcast (CPM_ATT + CPM_WIND + CPM_MET, 5 Hz)."""
    if "CPM_ATT" not in msgs:
        return None
    att = msgs["CPM_ATT"]
    t = att["logger_time_s"].to_numpy()
    out = pd.DataFrame({
        "logger_time_s": t,
        "roll_deg": att["roll"], "pitch_deg": att["pitch"], "heading_deg": att["heading"],
        "tow_ms_low16": att["tow_ms_low16"].astype(np.uint16),
    })
    for name, cols in (("CPM_WIND", {"u": "u_ms", "v": "v_ms", "w": "w_ms", "tas": "tas_ms"}),
                       ("CPM_MET", {"temperature": "temperature_c", "rh": "rh_pct",
                                    "static_pressure": "static_pa"})):
        for c in cols.values():
            out[c] = np.nan
        if name not in msgs:
            continue
        m = msgs[name]
        k = _assign_to_epoch(t, m["logger_time_s"].to_numpy(), 0.02)
        ok = k >= 0
        uk, first = np.unique(k[ok], return_index=True)
        rows = np.flatnonzero(ok)[first]
        counters.drop("unpaired", len(m) - rows.size, name)
        for src, dst in cols.items():
            out.loc[uk, dst] = m[src].to_numpy()[rows]
    return out


def dio_stream(msgs: dict) -> pd.DataFrame | None:
    """dio: logger status (1 Hz)."""
    if "DIO_STATUS" not in msgs:
        return None
    d = msgs["DIO_STATUS"]
    return pd.DataFrame({
        "logger_time_s": d["logger_time_s"],
        "logging": d["logging"].astype(np.uint8),
        "file_index": d["file_index"].astype(np.uint8),
        "free_kib": d["free_kib"].astype(np.uint32),
        "frames_dropped": d["frames_dropped"].astype(np.uint16),
    })


def imu_status_stream(msgs: dict) -> pd.DataFrame | None:
    """imu_status: temperature, built-in-test flags, cycle counter (1 Hz)."""
    if "IMU_STATUS" not in msgs:
        return None
    s = msgs["IMU_STATUS"]
    return pd.DataFrame({
        "logger_time_s": s["logger_time_s"],
        "temperature_c": s["temperature"],
        "bit_flags": s["bit_flags"].astype(np.uint16),
        "cycle_counter": s["cycle_counter"].astype(np.uint32),
    })


def build_streams(frames: CanFrames, bus: BusSpec) -> tuple[dict, StreamCounters]:
    """All per-sensor streams of one file (logger time only) and the counters."""
    counters = StreamCounters()
    msgs = split_messages(frames, bus, counters)
    streams = {"imu": imu_stream(msgs, counters)}
    streams["adp"], streams["adp_accel"] = adp_streams(msgs, counters)
    for board in (1, 2):
        streams[f"gps{board}"], streams[f"gps{board}_phase"] = gps_streams(msgs, board,
                                                                            counters)
    streams["cpm"] = cpm_stream(msgs, counters)
    streams["dio"] = dio_stream(msgs)
    streams["imu_status"] = imu_status_stream(msgs)
    return {k: v for k, v in streams.items() if v is not None}, counters
