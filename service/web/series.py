"""Time series for the browser: a window of a product, decimated on the server.

A wide view gets, per pixel column, the minimum and the maximum of each variable (so a spike
of one sample still shows, which an average or a stride would hide); a view with fewer
samples than twice its columns gets the samples themselves. QC-flagged samples come as time
intervals, merged when closer than one column, so the browser shades them without the rows.
"""

from __future__ import annotations

import numpy as np

from processing.timescale import gps_to_unix

MIN_PX, MAX_PX = 50, 4000
#: Unix seconds minus GPS seconds (the epoch difference less the leap seconds).


def unix_minus_gps_s(gps_s: float | None) -> float:
    """UNIX UTC seconds less GPS seconds at ``gps_s`` (the leap seconds of that date)."""
    g = 0.0 if gps_s is None else float(gps_s)
    return float(gps_to_unix(np.array([g]))[0] - g)


def column_index(t: np.ndarray, t0: float, t1: float, px: int) -> np.ndarray:
    """The pixel column of each time in ``[t0, t1)``."""
    width = (t1 - t0) / px
    return np.clip(((t - t0) / width).astype(np.int64), 0, px - 1)


def min_max(t: np.ndarray, values: dict[str, np.ndarray], t0: float, t1: float, px: int
            ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Per occupied column the (min, max) of each variable at the column's quarter points.

    Missing values (NaN) are ignored; a column with none finite gives NaN (a gap).
    """
    col = column_index(t, t0, t1, px)
    starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])
    width = (t1 - t0) / px
    left = t0 + col[starts] * width
    x = np.column_stack([left + 0.25 * width, left + 0.75 * width]).ravel()
    out = {}
    with np.errstate(invalid="ignore"):
        for name, v in values.items():
            lo = np.fmin.reduceat(v, starts)
            hi = np.fmax.reduceat(v, starts)
            out[name] = np.column_stack([lo, hi]).ravel()
    return x, out


def flagged_intervals(t: np.ndarray, flags: np.ndarray | None, merge_gap_s: float
                      ) -> list[tuple[float, float]]:
    """[start, end) GPS seconds of runs of samples with any QC bit set.

    A run ends half a sample after its last flagged sample; runs closer than
    ``merge_gap_s`` are joined (one pixel column in the view).
    """
    if flags is None or t.size == 0:
        return []
    on = np.asarray(flags, dtype=np.uint64) != 0
    if not on.any():
        return []
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    edges = np.diff(np.r_[0, on.astype(np.int8), 0])
    first, last = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    starts, ends = t[first] - dt / 2, t[last] + dt / 2
    merged: list[list[float]] = []
    for a, b in zip(starts, ends, strict=True):
        if merged and a - merged[-1][1] <= merge_gap_s:
            merged[-1][1] = float(b)
        else:
            merged.append([float(a), float(b)])
    return [(a, b) for a, b in merged]


def _json_list(v: np.ndarray) -> list:
    return [None if not np.isfinite(a) else round(float(a), 6) for a in v]


def window(t: np.ndarray, values: dict[str, np.ndarray], flags: np.ndarray | None,
           start: float | None, end: float | None, px: int) -> dict:
    """What the browser draws for ``[start, end)`` at ``px`` columns (module docstring)."""
    px = int(np.clip(px, MIN_PX, MAX_PX))
    if t.size == 0:
        return {"t": [], "series": {k: [] for k in values}, "qc": [], "decimated": False,
                "samples": 0, "offset_s": unix_minus_gps_s(start), "start_gps_s": start,
                "end_gps_s": end}
    t0 = float(t[0]) if start is None else float(start)
    t1 = float(t[-1]) + 1e-6 if end is None else float(end)
    decimated = t.size > 2 * px
    if decimated:
        x, series = min_max(t, values, t0, t1, px)
    else:
        x, series = t, values
    offset = unix_minus_gps_s(t0)
    return {"t": [round(float(a) + offset, 3) for a in x],
            "series": {k: _json_list(v) for k, v in series.items()},
            "qc": [[round(a + offset, 3), round(b + offset, 3)]
                   for a, b in flagged_intervals(t, flags, (t1 - t0) / px)],
            "decimated": bool(decimated), "samples": int(t.size), "offset_s": offset,
            "start_gps_s": t0, "end_gps_s": t1}
