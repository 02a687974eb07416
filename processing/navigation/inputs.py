"""Filter-1 inputs from the ingested streams: IMU arrays in SI units, GPS epochs per board.

The IMU stream (``imu``: ``gps_time_s p_dps q_dps r_dps ax_ms2 ay_ms2 az_ms2 seq status``)
becomes mean body rates w_ib (rad/s) and mean specific forces f_b (m/s^2) over the interval
ending at each sample (the semantics of :mod:`processing.navigation.strapdown`). Samples whose
status says "not valid" or "saturated" are dropped: the strapdown then integrates the next
sample's mean over the longer interval, which is the least-wrong use of a lost cycle.

The logger stamps each IMU frame on arrival, so the aligned times carry tens of microseconds
of jitter, enough to switch off the strapdown's coning/sculling terms (they need equal
intervals to 1e-3). The IMU itself samples on its own steady oscillator: the times are
regularised to the cycle count (from ``seq``) plus a slowly varying offset (a running mean
over ``IMU_TIME_SMOOTH_S``), which keeps any oscillator drift and removes the arrival jitter.

GPS: both boards report on the same 200 ms epochs of GPS time. The epochs of the two boards
are joined on ``epoch_gps_time_s``; a board missing at an epoch has NaN there. Velocities,
positions, fix type and the receiver's own speed/position accuracy (``sacc_ms``,
``hacc_m``) are kept per board.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from processing.config import AircraftConfig
from processing.errors import BadInput

#: Window of the running mean that regularises IMU time stamps (s).
IMU_TIME_SMOOTH_S = 10.0
#: Status bits of IMU frames (spec/dio-dump.md).
IMU_STATUS_VALID = 0x01
IMU_STATUS_SATURATED = 0x02


class NavigationInputError(BadInput):
    """The streams of a flight cannot feed filter 1 (no IMU, no GPS, too short)."""


@dataclass
class ImuSeries:
    """IMU samples: ``t_s`` (N,) GPS s; ``gyro_rads`` w_ib (N, 3); ``accel_ms2`` f_b (N, 3)."""

    t_s: np.ndarray
    gyro_rads: np.ndarray
    accel_ms2: np.ndarray


@dataclass
class GpsEpochs:
    """Joined epochs of both boards; index 0 = board 1 (port), 1 = board 2 (starboard).

    ``t_s`` (M,) epoch GPS time; ``vel_ned`` (2, M, 3) m/s; ``lat_rad``, ``lon_rad``,
    ``height_m`` (2, M); ``fix``, ``sats`` (2, M) (0 where the board is missing);
    ``sacc_ms``, ``hacc_m`` (2, M) (NaN where missing).
    """

    t_s: np.ndarray
    vel_ned: np.ndarray
    lat_rad: np.ndarray
    lon_rad: np.ndarray
    height_m: np.ndarray
    fix: np.ndarray
    sats: np.ndarray
    sacc_ms: np.ndarray
    hacc_m: np.ndarray


@dataclass
class FilterInputs:
    """Everything filter 1 reads: IMU, GPS epochs, antenna positions (body, m)."""

    imu: ImuSeries
    gps: GpsEpochs
    antenna_m: np.ndarray  # (2, 3): board 1, board 2 in body axes at the IMU
    report: dict = field(default_factory=dict)


def _cycle_index(seq: np.ndarray, t: np.ndarray, period_s: float) -> np.ndarray:
    """Cumulative IMU cycle number from the 8-bit ``seq`` (wraps), gaps longer than a wrap
    from the time difference."""
    dseq = np.diff(seq.astype(np.int64)) % 256
    dt_cycles = np.rint(np.diff(t) / period_s).astype(np.int64)
    # seq alone is ambiguous by multiples of 256: pick the count nearest the time gap.
    wraps = np.rint((dt_cycles - dseq) / 256.0).astype(np.int64)
    step = np.maximum(dseq + 256 * wraps, 1)
    return np.concatenate([[0], np.cumsum(step)])


def _running_mean(x: np.ndarray, width: int) -> np.ndarray:
    """Centred running mean of ``x`` with a window of ``width`` samples (shrinks at ends)."""
    if x.size == 0:
        return x
    half = max(width // 2, 0)
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(x.size)
    lo = np.clip(i - half, 0, x.size)
    hi = np.clip(i + half + 1, 0, x.size)
    return (c[hi] - c[lo]) / (hi - lo)


def regularise_imu_times(t: np.ndarray, seq: np.ndarray | None) -> tuple[np.ndarray, float]:
    """Jitter-free sample times (s) and the nominal period (s) of an IMU stream."""
    if t.size < 3:
        return t.copy(), float(np.median(np.diff(t))) if t.size > 1 else 0.025
    period = float(np.median(np.diff(t)))
    n = _cycle_index(seq, t, period) if seq is not None else np.rint((t - t[0]) / period)
    n = n.astype(float)
    # Least-squares period over the whole stream, then a slowly varying offset on top.
    a = np.polyfit(n, t, 1)
    resid = t - np.polyval(a, n)
    width = max(int(IMU_TIME_SMOOTH_S / a[0]), 1)
    t_reg = np.polyval(a, n) + _running_mean(resid, width)
    if np.any(np.diff(t_reg) <= 0.0):
        return t.copy(), period
    return t_reg, float(a[0])


def imu_series(imu: pd.DataFrame) -> tuple[ImuSeries, dict]:
    """IMU arrays in rad/s and m/s^2 from the ingested ``imu`` stream, with counts."""
    need = ("gps_time_s", "p_dps", "q_dps", "r_dps", "ax_ms2", "ay_ms2", "az_ms2")
    missing = [c for c in need if c not in imu.columns]
    if missing:
        raise NavigationInputError(f"imu stream lacks column(s) {', '.join(missing)}")
    tab = imu.sort_values("gps_time_s").drop_duplicates("gps_time_s")
    status = tab["status"].to_numpy().astype(int) if "status" in tab else None
    ok = np.all(np.isfinite(tab[list(need)].to_numpy()), axis=1)
    n_invalid = n_saturated = 0
    if status is not None:
        valid = (status & IMU_STATUS_VALID) != 0
        sat = (status & IMU_STATUS_SATURATED) != 0
        n_invalid, n_saturated = int(np.sum(~valid)), int(np.sum(sat & valid))
        ok &= valid & ~sat
    tab = tab[ok]
    t = tab["gps_time_s"].to_numpy(float)
    seq = tab["seq"].to_numpy() if "seq" in tab else None
    t_reg, period = regularise_imu_times(t, seq)
    gyro = np.deg2rad(tab[["p_dps", "q_dps", "r_dps"]].to_numpy(float))
    accel = tab[["ax_ms2", "ay_ms2", "az_ms2"]].to_numpy(float)
    report = {
        "imu_samples": int(t.size), "imu_dropped_invalid": n_invalid,
        "imu_dropped_saturated": n_saturated,
        "imu_period_s": period,
        "imu_time_jitter_removed_us": float(np.std(t - t_reg) * 1e6) if t.size else 0.0,
    }
    return ImuSeries(t_reg, np.ascontiguousarray(gyro), np.ascontiguousarray(accel)), report


def _board_table(tab: pd.DataFrame | None) -> pd.DataFrame:
    cols = ["epoch_gps_time_s", "vn_ms", "ve_ms", "vd_ms", "lat_deg", "lon_deg", "height_m",
            "fix", "sats", "sacc_ms", "hacc_m"]
    if tab is None or len(tab) == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    tab = tab.copy()
    for c in ("sacc_ms", "hacc_m"):
        if c not in tab:
            tab[c] = np.nan
    return tab[cols].drop_duplicates("epoch_gps_time_s").set_index("epoch_gps_time_s")


def gps_epochs(gps1: pd.DataFrame | None, gps2: pd.DataFrame | None) -> GpsEpochs:
    """Both boards' epochs joined on GPS epoch time (outer join, NaN/0 where missing)."""
    b = [_board_table(gps1), _board_table(gps2)]
    t = np.union1d(b[0].index.to_numpy(float), b[1].index.to_numpy(float))
    if t.size == 0:
        raise NavigationInputError("no GPS epochs on either board: filter 1 cannot run")
    r = [tab.reindex(t) for tab in b]

    def stack(col, fill=np.nan):
        return np.stack([x[col].to_numpy(float) for x in r]) if fill is np.nan else \
            np.stack([x[col].fillna(fill).to_numpy() for x in r])

    vel = np.stack([x[["vn_ms", "ve_ms", "vd_ms"]].to_numpy(float) for x in r])
    return GpsEpochs(
        t_s=t, vel_ned=vel, lat_rad=np.deg2rad(stack("lat_deg")),
        lon_rad=np.deg2rad(stack("lon_deg")), height_m=stack("height_m"),
        fix=stack("fix", 0).astype(np.int64), sats=stack("sats", 0).astype(np.int64),
        sacc_ms=stack("sacc_ms"), hacc_m=stack("hacc_m"),
    )


def build_inputs(streams: dict, config: AircraftConfig) -> FilterInputs:
    """Filter-1 inputs of one flight from its ingested streams and the aircraft file."""
    imu = streams.get("imu")
    if imu is None or len(imu) < 100:
        raise NavigationInputError("the flight has no usable IMU stream (fewer than 100 "
                                   "samples): filter 1 cannot run")
    series, report = imu_series(imu)
    gps = gps_epochs(streams.get("gps1"), streams.get("gps2"))
    report["gps_epochs"] = int(gps.t_s.size)
    report["gps_epochs_per_board"] = [int(np.sum(gps.fix[i] > 0)) for i in range(2)]
    antennas = np.stack([np.asarray(config.gps1_m, float), np.asarray(config.gps2_m, float)])
    return FilterInputs(series, gps, antennas, report)
