"""GPS time and UTC: the leap-second table and every conversion between the two scales.

GPS time runs without leap seconds from its epoch 1980-01-06T00:00:00 UTC, when GPS - UTC
was 0 s; each positive leap second inserted into UTC since then adds one second to
GPS - UTC (18 s since 2017-01-01). Every place where GPS seconds meet a UTC time (products'
``time`` column, flight ids, sounding matching, adapters) converts here, so a flight of
2009 is 15 s apart, one of 2012-10 16 s, one of 2016 17 s and one of 2017 on 18 s.

Source of the table: IERS Bulletin C (Earth Orientation Centre, Paris Observatory),
distributed as ``Leap_Second.dat``; TAI - UTC there, GPS - UTC = TAI - UTC - 19 s.
Checked on :data:`LEAP_TABLE_CHECKED` against ``Leap_Second.dat`` "updated through IERS
Bulletin 72 issued in July 2026", which states no leap second before
:data:`LEAP_TABLE_VALID_UNTIL` (the file's expiry). ``tests/test_timescale.py`` compares
the table with the copy shipped in the ``astropy-iers-data`` package whenever that package
is installed, so an announced leap second shows up as a failing test. A time after the
expiry date is converted with the last value and logged as a warning: the offset is then
unknown, not known to be 18 s.

Unix seconds cannot represent the inserted second 23:59:60: the GPS second that falls in it
maps onto a repeated 23:59:59, as POSIX clocks show it.
"""

from __future__ import annotations

import datetime as dt
import logging

import numpy as np

log = logging.getLogger(__name__)

GPS_EPOCH_UNIX_S = 315964800.0  # 1980-01-06T00:00:00Z as Unix time
#: UTC dates (first day with the new value) of every leap second since the GPS epoch, and
#: GPS - UTC [s] from that date on (IERS Bulletin C; TAI - UTC minus 19 s).
LEAP_SECONDS: tuple[tuple[dt.date, int], ...] = (
    (dt.date(1981, 7, 1), 1),
    (dt.date(1982, 7, 1), 2),
    (dt.date(1983, 7, 1), 3),
    (dt.date(1985, 7, 1), 4),
    (dt.date(1988, 1, 1), 5),
    (dt.date(1990, 1, 1), 6),
    (dt.date(1991, 1, 1), 7),
    (dt.date(1992, 7, 1), 8),
    (dt.date(1993, 7, 1), 9),
    (dt.date(1994, 7, 1), 10),
    (dt.date(1996, 1, 1), 11),
    (dt.date(1997, 7, 1), 12),
    (dt.date(1999, 1, 1), 13),
    (dt.date(2006, 1, 1), 14),
    (dt.date(2009, 1, 1), 15),
    (dt.date(2012, 7, 1), 16),
    (dt.date(2015, 7, 1), 17),
    (dt.date(2017, 1, 1), 18),
)
TAI_MINUS_GPS_S = 19
LEAP_TABLE_SOURCE = "IERS Bulletin C, Leap_Second.dat (updated through Bulletin C 72, July 2026)"
LEAP_TABLE_CHECKED = dt.date(2026, 12, 16)
LEAP_TABLE_VALID_UNTIL = dt.date(2027, 6, 28)

_STEP_UNIX = np.array([dt.datetime(d.year, d.month, d.day, tzinfo=dt.UTC).timestamp()
                       for d, _ in LEAP_SECONDS])
_STEP_VALUE = np.array([v for _, v in LEAP_SECONDS], dtype=float)
# GPS seconds at which each new value starts: the inserted second 23:59:60 itself, so that
# it maps onto a repeated 23:59:59 (Unix seconds cannot count it)
_STEP_GPS = _STEP_UNIX - GPS_EPOCH_UNIX_S + _STEP_VALUE - 1.0
_VALID_UNTIL_UNIX = dt.datetime(LEAP_TABLE_VALID_UNTIL.year, LEAP_TABLE_VALID_UNTIL.month,
                                LEAP_TABLE_VALID_UNTIL.day, tzinfo=dt.UTC).timestamp()


def _check_expiry(unix_s: np.ndarray) -> None:
    """Log once per call when a time lies beyond the date the table is known to hold."""
    finite = unix_s[np.isfinite(unix_s)]
    if finite.size and finite.max() >= _VALID_UNTIL_UNIX:
        log.warning("leap-second table used beyond its validity",
                    extra={"valid_until": LEAP_TABLE_VALID_UNTIL.isoformat(),
                           "latest_utc": dt.datetime.fromtimestamp(float(finite.max()),
                                                                   tz=dt.UTC).isoformat(),
                           "source": LEAP_TABLE_SOURCE})


def gps_minus_utc_at_utc(unix_s) -> np.ndarray:
    """GPS - UTC [s] at UTC instants given as Unix seconds (0 before 1981-07-01)."""
    u = np.asarray(unix_s, dtype=float)
    _check_expiry(np.atleast_1d(u))
    k = np.searchsorted(_STEP_UNIX, u, side="right")
    return np.where(k > 0, _STEP_VALUE[np.maximum(k - 1, 0)], 0.0)


def gps_minus_utc_at_gps(gps_s) -> np.ndarray:
    """GPS - UTC [s] at instants given as GPS seconds since the GPS epoch.

    The inserted second itself already counts with the new value (module docstring).
    """
    g = np.asarray(gps_s, dtype=float)
    k = np.searchsorted(_STEP_GPS, g, side="right")
    leap = np.where(k > 0, _STEP_VALUE[np.maximum(k - 1, 0)], 0.0)
    _check_expiry(np.atleast_1d(g + GPS_EPOCH_UNIX_S - leap))
    return leap


def gps_to_unix(gps_s) -> np.ndarray:
    """Unix UTC seconds of GPS seconds (leap seconds of the table applied)."""
    g = np.asarray(gps_s, dtype=float)
    return g + GPS_EPOCH_UNIX_S - gps_minus_utc_at_gps(g)


def unix_to_gps(unix_s) -> np.ndarray:
    """GPS seconds since the GPS epoch of Unix UTC seconds."""
    u = np.asarray(unix_s, dtype=float)
    return u - GPS_EPOCH_UNIX_S + gps_minus_utc_at_utc(u)


def gps_seconds_to_utc(gps_time_s) -> np.ndarray:
    """GPS seconds since 1980-01-06 to numpy UTC ``datetime64[ns]`` (leap seconds applied)."""
    g = np.asarray(gps_time_s, dtype=float)
    ok = np.isfinite(g)
    g = np.where(ok, g, 0.0)
    # whole seconds and the fraction apart: exact integers for the epoch and the leap
    # seconds, so the result is as fine as the GPS float itself (0.12 us near 1e9 s)
    whole = np.floor(g)
    unix_whole = (whole + GPS_EPOCH_UNIX_S - gps_minus_utc_at_gps(g)).astype("int64")
    ns = unix_whole * 1_000_000_000 + np.round((g - whole) * 1e9).astype("int64")
    return np.where(ok, ns.astype("datetime64[ns]"), np.datetime64("NaT", "ns"))


def gps_to_datetime(gps_s: float) -> dt.datetime:
    """A timezone-aware UTC ``datetime`` of one GPS instant."""
    return dt.datetime.fromtimestamp(float(gps_to_unix(gps_s)), tz=dt.UTC)


def datetime_to_gps(when) -> float:
    """GPS seconds of a UTC instant (``datetime``, ``pandas.Timestamp``; naive means UTC)."""
    if when.tzinfo is None:
        when = when.replace(tzinfo=dt.UTC)
    return float(unix_to_gps(when.timestamp()))
