"""Sounding readers, the internal representation and the TEXT:LIST writer, on real soundings.

The real files live in ``../shared/data/soundings`` relative to the project root (never in
the repository). When that folder is absent the tests fail if ``CI`` is set and skip
otherwise. Every numeric assertion states its tolerance and why.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from processing.soundings import (
    LEVEL_COLUMNS,
    Sounding,
    SoundingFormatError,
    SoundingWarning,
    detect_format,
    read_sounding,
    write_wyoming_textlist,
)
from processing.soundings.model import (
    KNOT_MS,
    mixing_ratio_gkg,
    relative_humidity_pct,
    saturation_vapour_pressure_hpa,
)
from tests.shared_data import data_file as shared_data_file

OUN_LIST = "wyoming/oun_1999050400_TEXTLIST.html"
OUN_CSV = "wyoming/oun_1999050400_TEXTCSV.csv"
BOI_LIST = "wyoming/boi_2010120912_TEXTLIST.html"
BOI_CSV = "wyoming/boi_2010120912_TEXTCSV.csv"
JAN20 = "wyoming_table/jan20_sounding.txt"
IGRA_DATA = "igra2/USM00070026-data.txt"
IGRA_DRVD = "igra2/USM00070026-drvd.txt"

# Half the resolution of each TEXT:LIST column: what a write-then-read may change.
LIST_ROUNDING = {
    "pressure_hpa": 0.05,
    "height_m": 0.5,
    "temperature_c": 0.05,
    "dewpoint_c": 0.05,
    "rh_pct": 0.5,
    "mixing_ratio_gkg": 0.005,
    "wind_speed_ms": 0.5 * KNOT_MS,
}
EPS = 1e-9  # float noise on top of a rounding tolerance


def data_file(rel: str) -> Path:
    """Path of a real sounding file (fails under CI, skips elsewhere, when absent)."""
    return shared_data_file("soundings", rel)


def read_all(rel: str) -> list[Sounding]:
    """All soundings of a real file, with the truncation warnings of the IGRA files silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SoundingWarning)
        return read_sounding(data_file(rel))


def read_one(rel: str) -> Sounding:
    """The single sounding of a real file."""
    [sounding] = read_all(rel)
    return sounding


def angle_diff(a, b):
    """Smallest absolute difference of two directions [deg]."""
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


def pair_levels(a: pd.DataFrame, b: pd.DataFrame, tolerance_hpa: float) -> pd.DataFrame:
    """Each level of ``b`` joined to the nearest-pressure level of ``a`` (suffixes _a, _b)."""
    left = b.sort_values("pressure_hpa").add_suffix("_b")
    right = a.sort_values("pressure_hpa").add_suffix("_a")
    return pd.merge_asof(left, right, left_on="pressure_hpa_b", right_on="pressure_hpa_a",
                         direction="nearest", tolerance=tolerance_hpa)


# ---------------------------------------------------------------------------------------------
# counts and metadata


@pytest.mark.parametrize(
    "rel, rows, levels",
    [
        (OUN_LIST, 32, 32),
        # two pressures occur twice (115.0 hPa at 15240/15237 m, 20.0 hPa at 26213/26210 m)
        (BOI_LIST, 134, 132),
        # the data README says 75 levels; the file holds 74 data rows (78 lines - 4 header)
        (JAN20, 74, 74),
        (OUN_CSV, 31, 31),  # TEXT:CSV omits the below-ground 1000 hPa row of TEXT:LIST
        (BOI_CSV, 132, 131),  # 20.0 hPa twice; 115.0 and 114.9 are distinct here
    ],
)
def test_wyoming_level_counts(rel, rows, levels):
    """Rows read from each Wyoming file, and levels left after merging duplicate pressures."""
    s = read_one(rel)
    assert s.source_level_count == rows
    assert len(s.levels) == levels
    assert list(s.levels.columns) == list(LEVEL_COLUMNS)
    assert (s.levels.dtypes == "float64").all()
    assert s.levels["pressure_hpa"].is_monotonic_decreasing
    assert s.levels["pressure_hpa"].is_unique


def test_igra_sounding_counts():
    """Both IGRA files hold 3 soundings; the third header of each has no level lines."""
    with pytest.warns(SoundingWarning, match="147 levels, 0 present"):
        data = read_sounding(data_file(IGRA_DATA))
    with pytest.warns(SoundingWarning, match="92 levels, 0 present"):
        drvd = read_sounding(data_file(IGRA_DRVD))
    assert [s.source_level_count for s in data] == [158, 157, 0]
    assert [s.metadata["numlev"] for s in data] == [158, 157, 147]
    assert [s.source_level_count for s in drvd] == [120, 97, 0]
    assert [len(s.levels) for s in data] == [158, 157, 0]
    assert [len(s.levels) for s in drvd] == [120, 97, 0]


@pytest.mark.parametrize(
    "rel, sid, ident, name, lat, lon, elev, when",
    [
        (OUN_LIST, "72357", "OUN", "Norman", 35.18, -97.44, 345.0, "1999-05-04 00:00"),
        (BOI_LIST, "72681", "BOI", "Boise", 43.56, -116.21, 874.0, "2010-12-09 12:00"),
    ],
)
def test_textlist_station_metadata(rel, sid, ident, name, lat, lon, elev, when):
    """Station block parsed exactly (the file's decimal values, compared to 1e-9)."""
    s = read_one(rel)
    assert (s.station_id, s.metadata["station_identifier"], s.station_name) == (sid, ident, name)
    assert s.lat_deg == pytest.approx(lat, abs=EPS)
    assert s.lon_deg == pytest.approx(lon, abs=EPS)
    assert s.elevation_m == pytest.approx(elev, abs=EPS)
    assert s.launch_time == pd.Timestamp(when, tz="UTC") == s.nominal_time
    assert s.metadata["indices"]["Showalter index"] == pytest.approx(
        {OUN_LIST: -6.51, BOI_LIST: 5.01}[rel], abs=EPS
    )


def test_textcsv_metadata_and_units():
    """TEXT:CSV: release time and position from the rows, no station id or elevation."""
    s = read_one(OUN_CSV)
    assert s.launch_time == pd.Timestamp("1999-05-03 23:02", tz="UTC")
    assert s.station_id is None and s.elevation_m is None and s.nominal_time is None
    assert (s.lat_deg, s.lon_deg) == (pytest.approx(35.18), pytest.approx(-97.44))
    first = s.levels.iloc[0]
    # row "959.0,  345, 22.2, 19.0, ..., 82, 82,14.56,160, 9.3": the speed is already m/s
    assert first["wind_speed_ms"] == pytest.approx(9.3, abs=EPS)
    assert first["mixing_ratio_gkg"] == pytest.approx(14.56, abs=EPS)


def test_bare_table_has_no_station_information():
    """The bare TEXT:LIST table reads with every station field and time None."""
    s = read_one(JAN20)
    assert s.source_format == "wyoming_textlist_table"
    assert [s.station_id, s.station_name, s.lat_deg, s.lon_deg, s.elevation_m,
            s.launch_time] == [None] * 6
    assert any("no station information" in n for n in s.notes)
    # row " 1000.0     -7   (blank) ..." keeps its height, everything else is NaN
    top = s.levels.iloc[0]
    assert top["pressure_hpa"] == 1000.0 and top["height_m"] == -7.0
    assert top.drop(["pressure_hpa", "height_m"]).isna().all()


def test_missing_fields_are_nan():
    """Blank fields are NaN and do not shift their neighbours (column positions, not split)."""
    oun = read_one(OUN_LIST).levels
    last = oun.iloc[-1]  # "251.0  10505  -52.5  -56.7     60   0.07  (no wind)  327.5 ..."
    assert (last["temperature_c"], last["rh_pct"], last["mixing_ratio_gkg"]) == (-52.5, 60, 0.07)
    assert np.isnan(last[["wind_dir_deg", "wind_speed_ms", "u_ms", "v_ms"]]).all()
    boi = read_one(BOI_LIST).levels
    row = boi.loc[boi["pressure_hpa"] == 598.0].iloc[0]  # "598.0 4261 -14.7 (blank x3) 270 42"
    assert (row["height_m"], row["temperature_c"], row["wind_dir_deg"]) == (4261, -14.7, 270)
    assert row["wind_speed_ms"] == pytest.approx(42 * KNOT_MS, abs=EPS)
    assert np.isnan(row[["dewpoint_c", "rh_pct", "mixing_ratio_gkg"]]).all()


def test_duplicate_pressures_merged():
    """BOI 20.0 hPa: 26213 m/0 deg and 26210 m/355 deg, both 12 kt, become one level.

    Height is the mean (exact); the direction comes from the mean wind vector, 357.5 deg
    (not the 177.5 deg a scalar mean would give); the speed is the mean speed (12 kt).
    """
    boi = read_one(BOI_LIST).levels
    row = boi.loc[boi["pressure_hpa"] == 20.0]
    assert len(row) == 1
    assert row["height_m"].iat[0] == pytest.approx(26211.5, abs=EPS)
    assert row["wind_dir_deg"].iat[0] == pytest.approx(357.5, abs=1e-6)
    assert row["wind_speed_ms"].iat[0] == pytest.approx(12 * KNOT_MS, abs=EPS)


# ---------------------------------------------------------------------------------------------
# TEXT:LIST against TEXT:CSV


@pytest.mark.parametrize("list_rel, csv_rel", [(OUN_LIST, OUN_CSV), (BOI_LIST, BOI_CSV)])
def test_textlist_and_textcsv_agree(list_rel, csv_rel):
    """The two Wyoming products of one ascent agree level by level within their rounding.

    Tolerances: pressure 0.1 hPa (both print 0.1 hPa, yet a few levels differ by one unit,
    e.g. OUN 867.9/867.8, BOI 114.9 vs 115.0, so they are rounded from different internal
    values); height 1 m (integer metres), 1.5 m at BOI 115 hPa where TEXT:LIST's two 115.0
    rows are merged into their mean; temperature and dew point 0.1 C (one unit of the last
    digit, seen at OUN 807.9 hPa and 867.9 hPa); relative humidity 1 %; direction 0.5 deg
    (both integers, identical in these files); speed 0.31 m/s = half a knot (TEXT:LIST
    integer knots) plus 0.05 m/s (TEXT:CSV 0.1 m/s).
    """
    a, b = read_one(list_rel), read_one(csv_rel)
    m = pair_levels(a.levels, b.levels, tolerance_hpa=0.1 + EPS)
    assert m["pressure_hpa_a"].notna().all(), "every TEXT:CSV level has a TEXT:LIST twin"
    assert (m["pressure_hpa_a"] - m["pressure_hpa_b"]).abs().max() <= 0.1 + EPS
    dz = (m["height_m_a"] - m["height_m_b"]).abs()
    merged = m["pressure_hpa_a"].isin([115.0]) & (list_rel == BOI_LIST)
    assert (dz <= np.where(merged, 1.5, 1.0)).all()
    for col, tol in [("temperature_c", 0.1), ("dewpoint_c", 0.1), ("rh_pct", 1.0),
                     ("wind_speed_ms", 0.5 * KNOT_MS + 0.05)]:
        both = m[f"{col}_a"].notna() & m[f"{col}_b"].notna()
        assert both.sum() >= 28
        assert (m[f"{col}_a"] - m[f"{col}_b"])[both].abs().max() <= tol + EPS, col
    wind = m["wind_dir_deg_a"].notna() & m["wind_dir_deg_b"].notna()
    assert angle_diff(m["wind_dir_deg_a"][wind], m["wind_dir_deg_b"][wind]).max() <= 0.5
    # what TEXT:LIST lacks: BOI dew points above 606 hPa are only in TEXT:CSV
    csv_only = (m["dewpoint_c_b"].notna() & m["dewpoint_c_a"].isna()).sum()
    assert csv_only == {OUN_LIST: 0, BOI_LIST: 103}[list_rel]


# ---------------------------------------------------------------------------------------------
# IGRA


def test_igra_data_values_and_times():
    """Spot values against raw lines of the IGRA data file (exact: integers rescaled)."""
    lines = data_file(IGRA_DATA).read_text().splitlines()
    first, second, _ = read_all(IGRA_DATA)
    assert first.station_id == "USM00070026"
    # header "... 712889 -1567833": latitude and longitude x 1e4
    assert (first.lat_deg, first.lon_deg) == (pytest.approx(71.2889), pytest.approx(-156.7833))
    # RELTIME 2303 for the 00 UTC sounding of 1 June is 23:03 on 31 May; 1100 for 12 UTC
    assert first.launch_time == pd.Timestamp("2010-05-31 23:03", tz="UTC")
    assert first.nominal_time == pd.Timestamp("2010-06-01 00:00", tz="UTC")
    assert second.launch_time == pd.Timestamp("2010-06-01 11:00", tz="UTC")
    lv = first.levels

    assert lines[1].rstrip() == "21     0 100980B   12     0B 1000     0    20    51"
    sfc = lv.iloc[0]  # surface: 1009.80 hPa, 12 m, 0.0 C, RH 100.0 %, DPDP 0.0, 20 deg 5.1 m/s
    assert first.elevation_m == 12.0
    assert tuple(sfc[["pressure_hpa", "height_m", "temperature_c", "rh_pct", "dewpoint_c",
                      "wind_dir_deg"]]) == pytest.approx((1009.8, 12, 0.0, 100.0, 0.0, 20))
    assert sfc["wind_speed_ms"] == pytest.approx(5.1)

    assert lines[5].rstrip() == "10   242  92500   712B  -12B  954     7    41    26"
    row = lv.loc[lv["pressure_hpa"] == 925.0].iloc[0]
    assert tuple(row[["height_m", "temperature_c", "rh_pct", "dewpoint_c", "wind_dir_deg",
                      "wind_speed_ms"]]) == pytest.approx((712, -1.2, 95.4, -1.9, 41, 2.6))

    assert lines[2].rstrip() == "10    12 100000    90B   -7B  936     9 -9999 -9999"
    row = lv.loc[lv["pressure_hpa"] == 1000.0].iloc[0]
    assert np.isnan(row[["wind_dir_deg", "wind_speed_ms", "u_ms", "v_ms"]]).all()

    # a height-only (type 3) wind level: pressure placed between 949.80 hPa/500 m and
    # 925.00 hPa/712 m by ln p linear in height (to 1e-9 hPa: pure arithmetic)
    assert lines[59].rstrip() == "30   200  -9999   547 -9999 -9999 -9999    40    31"
    row = lv.loc[lv["height_m"] == 547].iloc[0]
    expected = np.exp(np.log(949.8) + (547 - 500) / (712 - 500) * np.log(925.0 / 949.8))
    assert row["pressure_hpa"] == pytest.approx(expected, abs=EPS)
    assert (row["wind_dir_deg"], row["wind_speed_ms"]) == pytest.approx((40, 3.1))
    assert np.isnan(row["temperature_c"])


def test_igra_derived_values():
    """Spot values against the first level line of the derived file.

    Line: ``102095 15 15 2749 -136 2732 -45 2754 2738 5706 6939 820 822 -3182 -60 -136 -39 ...``
    i.e. 1020.95 hPa, 15 m, 274.9 K, vapour pressure 5.706 hPa, RH 82.0 %, u -6.0, v -3.9 m/s.
    The dew point is derived from VAPPRESS, so it is checked by inverting it (1e-9 hPa).
    """
    lines = data_file(IGRA_DRVD).read_text().splitlines()
    assert lines[1].split()[:13] == ["102095", "15", "15", "2749", "-136", "2732", "-45",
                                     "2754", "2738", "5706", "6939", "820", "822"]
    s = read_all(IGRA_DRVD)[0]
    assert s.launch_time == pd.Timestamp("2014-09-09 23:04", tz="UTC")
    assert s.lat_deg is None and s.lon_deg is None and s.elevation_m is None
    row = s.levels.iloc[0]
    assert tuple(row[["pressure_hpa", "height_m", "temperature_c", "rh_pct", "u_ms", "v_ms"]]) \
        == pytest.approx((1020.95, 15, 274.9 - 273.15, 82.0, -6.0, -3.9))
    assert saturation_vapour_pressure_hpa(row["dewpoint_c"]) == pytest.approx(5.706, abs=EPS)
    assert row["mixing_ratio_gkg"] == pytest.approx(mixing_ratio_gkg(5.706, 1020.95), abs=EPS)
    # wind from the north-east: direction FROM atan2(6.0, 3.9), speed hypot(6.0, 3.9)
    assert row["wind_dir_deg"] == pytest.approx(np.degrees(np.arctan2(6.0, 3.9)), abs=1e-9)
    assert row["wind_speed_ms"] == pytest.approx(np.hypot(6.0, 3.9), abs=1e-9)
    # the file's own SATVAP (6.939 hPa at 274.9 K) is within 0.2 % of Bolton's formula
    assert saturation_vapour_pressure_hpa(1.75) == pytest.approx(6.939, rel=2e-3)


# ---------------------------------------------------------------------------------------------
# derived helpers


@pytest.mark.parametrize(
    "rel, anchor_hpa",
    [
        (BOI_LIST, 919.0),  # surface to 7.5 hPa (32 km)
        (JAN20, 978.0),  # surface to 100 hPa
        (IGRA_DRVD, 1020.95),  # surface to 9 hPa
        # OUN from 925 hPa: the report's lowest layer, 959 -> 931.3 hPa, is 265 m thick
        # where the hypsometric equation gives 255 m, so the surface is not a fair anchor
        (OUN_LIST, 925.0),
    ],
)
def test_fill_heights_reproduces_reported_heights(rel, anchor_hpa):
    """Heights blanked except one level and re-integrated hypsometrically.

    Tolerance: 0.5 % of the distance to the anchor, at every level at least 1 km from it
    (below that the inputs' rounding, 0.1 hPa ~ 1 m and 1 m, dominates); 0.5 % is the
    geopotential error of a 1.5 K virtual-temperature bias, well above what rounding of T
    (0.05 K) and of p causes, so a wrong formula (e.g. Tv ignored, g or R wrong by 1 %)
    fails while the reported heights' own interpolation noise passes.
    """
    s = read_all(rel)[0]
    lv = s.levels.copy()
    reported = lv["height_m"].copy()
    anchor = lv.index[np.isclose(lv["pressure_hpa"], anchor_hpa)][0]
    lv.loc[lv.index != anchor, "height_m"] = np.nan
    filled = s.replace(levels=lv).fill_heights().levels["height_m"]
    distance = (reported - reported[anchor]).abs()
    far = reported.notna() & (distance >= 1000) & filled.notna()
    assert far.sum() >= 20
    rel_err = ((filled - reported).abs() / distance)[far]
    assert rel_err.max() <= 0.005, rel_err.max()
    assert filled[anchor] == reported[anchor]


def test_fill_heights_only_fills_missing():
    """Known heights are kept; a level with no height gets one between its neighbours."""
    s = read_one(OUN_LIST)
    lv = s.levels.copy()
    lv.loc[lv["pressure_hpa"] == 700.0, "height_m"] = np.nan
    out = s.replace(levels=lv).fill_heights().levels
    keep = lv["height_m"].notna()
    assert (out["height_m"][keep] == lv["height_m"][keep]).all()
    z700 = out.loc[out["pressure_hpa"] == 700.0, "height_m"].iat[0]
    # integrated from 724.3 hPa (2743 m), the nearest known level: reported 3028 m; 10 m is
    # the 724.3-700 hPa layer's share of the scatter seen in the test above
    assert z700 == pytest.approx(3028, abs=10)


def test_interpolate_log_pressure():
    """Log-pressure interpolation: exact at levels, ln p midpoint gives the mean, NaN outside."""
    s = read_one(OUN_LIST)
    lv = s.levels
    at = s.interpolate(pressure_hpa=[850.0, 700.0])
    ref = lv.set_index("pressure_hpa").loc[[850.0, 700.0]]
    for col in ("height_m", "temperature_c", "dewpoint_c", "wind_speed_ms"):
        assert at[col].to_numpy() == pytest.approx(ref[col].to_numpy(), abs=1e-9), col
    mid = np.sqrt(850.0 * 814.0)  # midpoint in ln p between 850 and 814 hPa
    row = s.interpolate(pressure_hpa=mid).iloc[0]
    assert row["temperature_c"] == pytest.approx((17.0 + 15.4) / 2, abs=1e-9)
    assert row["height_m"] == pytest.approx((1397 + 1766) / 2, abs=1e-9)
    by_z = s.interpolate(height_m=[1397.0, 20000.0])
    assert by_z["pressure_hpa"].iat[0] == pytest.approx(850.0, abs=1e-9)
    assert by_z.iloc[1].isna().all()
    assert np.isnan(s.interpolate(pressure_hpa=1100.0)["temperature_c"]).all()
    with pytest.raises(ValueError):
        s.interpolate()


def test_interpolate_wind_through_north():
    """Winds of 350 and 10 deg interpolate through north (u, v), not through south."""
    s = Sounding(levels=pd.DataFrame({"pressure_hpa": [900.0, 800.0], "wind_dir_deg": [350, 10],
                                      "wind_speed_ms": [10.0, 10.0]}))
    row = s.interpolate(pressure_hpa=np.sqrt(900.0 * 800.0)).iloc[0]
    assert angle_diff(row["wind_dir_deg"], 0.0) < 1e-9
    assert row["wind_speed_ms"] == pytest.approx(10 * np.cos(np.radians(10)), abs=1e-9)


def test_to_dict_is_json_and_round_trips():
    """to_dict is JSON-serialisable (NaN -> null) and from_dict restores it exactly."""
    s = read_one(BOI_LIST)
    d = json.loads(json.dumps(s.to_dict(), allow_nan=False))
    assert d["launch_time"] == "2010-12-09T12:00:00+00:00"
    assert d["levels"][0]["temperature_c"] is None
    back = Sounding.from_dict(d)
    pd.testing.assert_frame_equal(back.levels, s.levels)
    assert (back.station_id, back.lat_deg, back.launch_time) == (s.station_id, s.lat_deg,
                                                                 s.launch_time)


# ---------------------------------------------------------------------------------------------
# writer


def assert_levels_within_rounding(got: pd.DataFrame, want: pd.DataFrame) -> None:
    """Level tables equal within half the TEXT:LIST resolution of each column."""
    assert len(got) == len(want)
    for col, tol in LIST_ROUNDING.items():
        g, w = got[col].to_numpy(), want[col].to_numpy()
        assert (np.isnan(g) == np.isnan(w)).all(), col
        ok = ~np.isnan(w)
        assert np.abs(g[ok] - w[ok]).max(initial=0) <= tol + EPS, col
    ok = want["wind_dir_deg"].notna().to_numpy()
    assert angle_diff(got["wind_dir_deg"][ok], want["wind_dir_deg"][ok]).max(initial=0) <= 0.5


@pytest.mark.parametrize("rel", [OUN_LIST, BOI_LIST])
def test_writer_round_trip_real(rel, tmp_path):
    """Real page -> write -> read gives the same sounding within the format's rounding.

    Values read from TEXT:LIST re-print identically; only BOI's merged levels (mean height
    15238.5 m, direction 357.5 deg) move, by at most half a unit, hence LIST_ROUNDING.
    """
    s = read_one(rel)
    path = tmp_path / "out.html"
    write_wyoming_textlist(s, path)
    [back] = read_sounding(path)
    assert back.source_format == "wyoming_textlist"
    assert_levels_within_rounding(back.levels, s.levels)
    for attr in ("station_id", "station_name", "lat_deg", "lon_deg", "elevation_m",
                 "launch_time"):
        assert getattr(back, attr) == getattr(s, attr), attr
    assert back.metadata["station_identifier"] == s.metadata["station_identifier"]


def test_writer_reproduces_wyoming_table_columns():
    """The written OUN table equals the original in its first eight columns (character-exact)
    and recomputes THTA/THTV within 0.1 K (T is given to 0.1 C) and THTE (Bolton 1980)
    within 0.2 K (Wyoming's THTE runs 0.1 K above Bolton's formula here)."""
    src = data_file(OUN_LIST).read_text().splitlines()
    s = read_one(OUN_LIST)
    buf = io.StringIO()
    write_wyoming_textlist(s, buf)
    out = buf.getvalue().splitlines()
    i, j = src.index(next(x for x in src if x.startswith("   PRES"))), out.index(
        next(x for x in out if x.startswith("   PRES")))
    orig, new = src[i + 3:i + 3 + 32], out[j + 3:j + 3 + 32]
    assert [x[:56] for x in new] == [x[:56] for x in orig]
    for a, b in zip(orig, new, strict=True):
        if a[56:].strip():
            tha, the, thv = (float(a[k:k + 7]) for k in (56, 63, 70))
            thb, tbe, tvb = (float(b[k:k + 7]) for k in (56, 63, 70))
            assert abs(tha - thb) <= 0.1 + EPS and abs(thv - tvb) <= 0.1 + EPS
            assert abs(the - tbe) <= 0.2 + EPS


@pytest.mark.parametrize("html", [True, False])
def test_writer_round_trip_simulated(html):
    """A simulator-style sounding (unrounded floats, NaN gaps, no station identifier letters)
    written to a binary stream and read back within the format's rounding."""
    rng = np.random.default_rng(7)
    p = np.array([1012.3, 1000.0, 950.55, 900.0, 850.0, 700.0, 500.0, 300.0, 250.0])
    t = np.array([15.33, 14.21, 10.87, 7.12, 3.96, -4.44, -21.37, -44.91, -52.06])
    levels = pd.DataFrame({
        "pressure_hpa": p,
        "height_m": 44.0 + np.array([0, 103.7, 530.2, 982.4, 1452.9, 2979.1, 5564.8, 9121.6,
                                     10329.3]),
        "temperature_c": t,
        "dewpoint_c": t - rng.uniform(0.5, 12.0, p.size),
        "wind_dir_deg": rng.uniform(0.0, 360.0, p.size),
        "wind_speed_ms": rng.uniform(0.0, 40.0, p.size),
    })
    levels.loc[3, "dewpoint_c"] = np.nan
    levels.loc[5, ["wind_dir_deg", "wind_speed_ms"]] = np.nan
    s = Sounding(station_id="SIM01", station_name="Simulated", lat_deg=47.123, lon_deg=8.456,
                 elevation_m=44.0, launch_time="2024-03-01T11:07:31Z", source_format="sim",
                 levels=levels)
    buf = io.BytesIO()
    write_wyoming_textlist(s, buf, html=html)
    [back] = read_sounding(buf.getvalue(), name="sim.html")
    want = s.levels.copy()
    # the writer fills RH and mixing ratio from T and Td (TEXT:LIST always lists them)
    want["rh_pct"] = relative_humidity_pct(want["temperature_c"], want["dewpoint_c"])
    want["mixing_ratio_gkg"] = mixing_ratio_gkg(
        saturation_vapour_pressure_hpa(want["dewpoint_c"]), want["pressure_hpa"])
    assert_levels_within_rounding(back.levels, want)
    if html:
        assert (back.station_id, back.station_name) == ("SIM01", "Simulated")
        assert (back.lat_deg, back.lon_deg, back.elevation_m) == (47.12, 8.46, 44.0)
        # the page's observation time has minutes: 11:07 (seconds are not in the format)
        assert back.launch_time == pd.Timestamp("2024-03-01 11:07", tz="UTC")
    else:
        assert back.station_id is None and back.launch_time is None


# ---------------------------------------------------------------------------------------------
# detection and malformed input


def test_format_detected_from_content_not_name(tmp_path):
    """A TEXT:LIST page saved as .csv and an IGRA file given as bytes are still recognised."""
    copy = tmp_path / "looks_like.csv"
    copy.write_bytes(data_file(OUN_LIST).read_bytes())
    [s] = read_sounding(copy)
    assert s.source_format == "wyoming_textlist" and s.station_id == "72357"
    text = data_file(IGRA_DRVD).read_text()
    assert detect_format(text) == "igra2_derived"
    assert detect_format(data_file(IGRA_DATA).read_text()) == "igra2_data"
    assert detect_format(data_file(OUN_CSV).read_text()) == "wyoming_textcsv"
    assert detect_format(data_file(JAN20).read_text()) == "wyoming_textlist_table"


def corrupt(tmp_path: Path, rel: str, line: int, old: str, new: str) -> Path:
    """A copy of a real file with ``old`` replaced by ``new`` on 1-based ``line``."""
    lines = data_file(rel).read_text().split("\n")
    assert old in lines[line - 1]
    lines[line - 1] = lines[line - 1].replace(old, new, 1)
    path = tmp_path / Path(rel).name
    path.write_text("\n".join(lines))
    return path


@pytest.mark.parametrize(
    "rel, line, old, new, match",
    [
        (OUN_LIST, 12, "  22.2", "  2x.2", r"line 12: column TEMP: '2x\.2' is not a number"),
        (OUN_LIST, 12, "301.5", "301.5   99", r"line 12: unexpected text '99'"),
        (OUN_LIST, 47, "35.18", "35.1.8", r"line 47: Station latitude: '35\.1\.8'"),
        (JAN20, 10, "  925.0", "  92S.0", r"line 10: column PRES"),
        (OUN_CSV, 5, "899.3,", "899.3,,", r"line 5: 14 fields, the header has 13"),
        (OUN_CSV, 7, "867.8", "86?.8", r"line 7: column pressure_hPa: '86\?\.8'"),
        (IGRA_DATA, 6, "92500   712B", "92500    712B", r"line 6: expected a blank at column"),
        (IGRA_DATA, 8, "2105B", "21O5B", r"line 8: column GPH: '21O5' is not a number"),
        (IGRA_DATA, 160, "2010 06 01 12", "2010 13 01 12", r"line 160: header date"),
        (IGRA_DRVD, 3, "   2746", "  27x46", r"line 3: column TEMP"),
    ],
)
def test_malformed_files_name_the_line(tmp_path, rel, line, old, new, match):
    """A corrupted copy raises SoundingFormatError naming the file, the line and the fault."""
    path = corrupt(tmp_path, rel, line, old, new)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SoundingWarning)
        with pytest.raises(SoundingFormatError, match=match) as info:
            read_sounding(path)
    assert info.value.source == str(path) and info.value.line == line
    assert str(path) in str(info.value)


def test_unknown_format_names_the_file(tmp_path):
    """Content that is no sounding format raises SoundingFormatError naming the file."""
    path = tmp_path / "notes.txt"
    path.write_text("flight notes\nno sounding here\n")
    with pytest.raises(SoundingFormatError, match=r"notes\.txt: unrecognised sounding format"):
        read_sounding(path)
    with pytest.raises(SoundingFormatError, match="upload-7: empty file"):
        read_sounding(b"", name="upload-7")
