"""GPS - UTC at every leap second since 1980, and where GPS and UTC meet in flightmet.

Exact comparisons (whole seconds are exact integers in float64): the leap-second table is a
count of whole seconds and every conversion is exact arithmetic on it. Sub-second steps are
compared within 1 us: a float64 GPS time near 1e9 s resolves 0.12 us.
"""

from __future__ import annotations

import datetime as dt
import importlib.util
import re
from importlib import resources

import numpy as np
import pandas as pd
import pytest

from processing import timescale as ts
from processing.ingest.flights import gps_to_utc_datetime
from processing.provenance import with_time_columns
from processing.radiosonde import gps_seconds

UTC = dt.UTC
GPS_EPOCH = dt.datetime(1980, 1, 6, tzinfo=UTC)


def _gps_of(naive_utc: dt.datetime, leap: int) -> float:
    """GPS seconds of a UTC instant computed by hand: elapsed SI seconds plus ``leap``."""
    return (naive_utc.replace(tzinfo=UTC) - GPS_EPOCH).total_seconds() + leap


@pytest.mark.parametrize(("day", "after"), ts.LEAP_SECONDS)
def test_each_leap_second_since_1980(day, after):
    """One second before midnight the old value holds, at midnight the new one."""
    midnight = dt.datetime(day.year, day.month, day.day, tzinfo=UTC)
    before_s = midnight.timestamp() - 1.0
    assert ts.gps_minus_utc_at_utc(before_s) == after - 1
    assert ts.gps_minus_utc_at_utc(midnight.timestamp()) == after
    # GPS seconds of 23:59:59 and of 00:00:00 are two seconds apart (23:59:60 between them)
    g_before = ts.unix_to_gps(before_s)
    g_midnight = ts.unix_to_gps(midnight.timestamp())
    assert g_midnight - g_before == 2.0
    assert g_midnight == _gps_of(midnight.replace(tzinfo=None), after)
    # back to UTC: both ends exact, the inserted second shown as a repeated 23:59:59.5
    assert ts.gps_to_unix(g_before) == before_s
    assert ts.gps_to_unix(g_midnight) == midnight.timestamp()
    assert ts.gps_to_unix(g_before + 1.5) == before_s + 0.5


def test_epoch_and_latest_value():
    assert ts.unix_to_gps(ts.GPS_EPOCH_UNIX_S) == 0.0
    assert ts.gps_minus_utc_at_utc(dt.datetime(1981, 6, 30, tzinfo=UTC).timestamp()) == 0
    assert ts.gps_minus_utc_at_utc(dt.datetime(2026, 12, 16, tzinfo=UTC).timestamp()) == 18
    assert [v for _, v in ts.LEAP_SECONDS] == list(range(1, 19))


@pytest.mark.parametrize(("when", "leap"), [
    (dt.datetime(2009, 11, 26, 8, 24), 15),   # independent flight indep101 (its drive, sonde)
    (dt.datetime(2010, 3, 10, 0, 0), 15),     # independent flight indep102's sounding
    (dt.datetime(2010, 12, 9, 12, 0), 15),    # Wyoming BOI sounding
    (dt.datetime(2012, 10, 10, 0, 0), 16),    # UMN Thor flight 75 (adapter epoch)
    (dt.datetime(2013, 10, 1, 20, 10), 16),   # NCAR RAF IDEAS-4 rf04
    (dt.datetime(2016, 6, 1, 0, 0), 17),
    (dt.datetime(2026, 4, 30, 2, 0), 18),     # the simulator's default start
])
def test_dates_of_the_data(when, leap):
    gps = ts.datetime_to_gps(when)
    assert gps == _gps_of(when, leap)
    assert ts.gps_to_datetime(gps) == when.replace(tzinfo=UTC)
    # flight ids and the products' time column use the same conversion
    assert gps_to_utc_datetime(gps) == when.replace(tzinfo=UTC)
    table = with_time_columns(pd.DataFrame({"gps_time_s": [gps, gps + 0.05]}))
    assert table["time"].iloc[0] == pd.Timestamp(when, tz="UTC")
    step = table["time"].iloc[1] - table["time"].iloc[0]
    assert abs(step - pd.Timedelta(milliseconds=50)) < pd.Timedelta(microseconds=1)
    assert gps_seconds(pd.Timestamp(when, tz="UTC")) == gps


def test_simulator_start_uses_the_table():
    from processing.simulation.scenarios import DEFAULT_START_UTC, default_start_gps_time_s

    assert default_start_gps_time_s(0) == _gps_of(DEFAULT_START_UTC.replace(tzinfo=None), 18)


def test_nan_becomes_nat():
    out = ts.gps_seconds_to_utc(np.array([np.nan, 1e9]))
    assert np.isnat(out[0]) and not np.isnat(out[1])


def test_thor_epoch_follows_the_file_date(tmp_path):
    from processing.adapters.umn_thor import ThorFormatError, flight_date, thor_epoch_gps_s

    assert flight_date("x.mat", None, "2016-12-31") == dt.date(2016, 12, 31)
    assert flight_date("thor_flight75_2012_10_10.mat") == dt.date(2012, 10, 10)
    assert thor_epoch_gps_s(dt.date(2012, 10, 10)) == _gps_of(dt.datetime(2012, 10, 10), 16)
    assert thor_epoch_gps_s(dt.date(2017, 1, 1)) == _gps_of(dt.datetime(2017, 1, 1), 18)
    with pytest.raises(ThorFormatError, match="no flight date"):
        flight_date(tmp_path / "flight.mat")


def test_thor_mat_without_thor_fields_is_a_clear_error(tmp_path):
    import scipy.io

    from processing.adapters.umn_thor import ThorFormatError, read_thor
    from processing.errors import BadInput

    other = tmp_path / "other_2012_10_10.mat"
    scipy.io.savemat(other, {"flight_data": {"time": np.arange(3.0), "lat": np.zeros(3)}})
    with pytest.raises(ThorFormatError, match=r"lacks the Thor field\(s\) p, q, r") as e:
        read_thor(other)
    assert isinstance(e.value, BadInput)
    plain = tmp_path / "plain.mat"
    scipy.io.savemat(plain, {"x": np.arange(3.0)})
    with pytest.raises(ThorFormatError, match=r"no 'flight_data' struct \(variables: x\)"):
        read_thor(plain)
    junk = tmp_path / "junk.mat"
    junk.write_bytes(b"not a mat file at all" * 10)
    with pytest.raises(ThorFormatError, match="not a readable MATLAB"):
        read_thor(junk)


@pytest.mark.skipif(importlib.util.find_spec("astropy_iers_data") is None,
                    reason="astropy-iers-data (a dev dependency) is not installed")
def test_table_matches_the_iers_file():
    """The table against the IERS Leap_Second.dat shipped in astropy-iers-data."""
    import astropy_iers_data

    text = (resources.files(astropy_iers_data) / "data" / "Leap_Second.dat").read_text()
    rows = [ln.split() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    iers = [(dt.date(int(r[3]), int(r[2]), int(r[1])), int(r[4]) - ts.TAI_MINUS_GPS_S)
            for r in rows if int(r[3]) >= 1980]
    assert tuple((d, v) for d, v in iers if v > 0) == ts.LEAP_SECONDS
    expiry = re.search(r"File expires on\s+(\d+ \w+ \d{4})", text).group(1)
    expires = dt.datetime.strptime(expiry, "%d %B %Y").date()
    # a newer IERS file extends the validity; an older table than the file's is stale
    assert expires >= ts.LEAP_TABLE_VALID_UNTIL


def test_frames_names_use_the_table():
    """processing.frames keeps its GPS names, now converting with the table."""
    from processing import frames

    when = dt.datetime(2010, 1, 1, tzinfo=UTC)
    assert frames.utc_unix_to_gps_seconds(when.timestamp()) == _gps_of(
        when.replace(tzinfo=None), 15)
    assert frames.gps_seconds_to_utc(_gps_of(when.replace(tzinfo=None), 15)) == np.datetime64(
        "2010-01-01T00:00:00", "ns")
