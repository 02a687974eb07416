"""Sounding files as they arrive: text copies of Wyoming pages, missing markers, title lines,
compressed files, the IGRA station list, and what a refused file is said to be.

Every fixture is made here, at run time, from a real file of ``../shared/data/soundings``
by the edit a real file of that kind carries (the data folder is not copied into the
repository); each test names the real file it imitates. Level tables are compared exactly
with the unedited file's read (same text, same parser), station fields to the printed
decimals.
"""

from __future__ import annotations

import gzip
import html
import io
import re
import zipfile

import numpy as np
import pandas as pd
import pytest

from processing.soundings import (
    SoundingFormatError,
    nearest_stations,
    read_igra2_stations,
    read_sounding,
)
from tests.shared_data import data_file

OUN_LIST = ("soundings", "wyoming", "oun_1999050400_TEXTLIST.html")
OUN_CSV = ("soundings", "wyoming", "oun_1999050400_TEXTCSV.csv")
JAN20 = ("soundings", "wyoming_table", "jan20_sounding.txt")
IGRA = ("soundings", "igra2", "USM00070026-data.txt")
INDEP = ("independent", "indep101", "sounding.txt")
OUN_WHEN = pd.Timestamp("1999-05-04 00:00", tz="UTC")


def _text(parts) -> str:
    return data_file(*parts).read_text()


def _as_text_copy(page: str) -> str:
    """What a browser's 'save as text' or a copy of the page gives: the tags gone."""
    return html.unescape(re.sub(r"<[^>]*>", "", page))


def _same_levels(a, b) -> None:
    pd.testing.assert_frame_equal(a.levels, b.levels)


# --------------------------------------------------------------------------- station block

def test_text_copy_of_a_textlist_page_keeps_its_station_block():
    """Imitates oun_1999050400_TEXTLIST.html saved as text (no <PRE>, no <H2>)."""
    page = _text(OUN_LIST)
    [ref] = read_sounding(page.encode(), "oun.html")
    [s] = read_sounding(_as_text_copy(page).encode(), "oun.txt")
    assert s.source_format == "wyoming_textlist_table"
    assert (s.station_id, s.metadata["station_identifier"], s.station_name) == (
        "72357", "OUN", "Norman")
    assert (s.lat_deg, s.lon_deg, s.elevation_m) == (35.18, -97.44, 345.0)
    assert s.launch_time == OUN_WHEN
    assert s.metadata["indices"]["Showalter index"] == -6.51
    _same_levels(s, ref)


def test_independent_text_sounding_is_placed_and_timed():
    """The independent flight's sounding.txt is a TEXT:LIST page as text (a real case)."""
    [s] = read_sounding(data_file(*INDEP))
    assert s.station_id == "45999" and s.station_name == "Hong Kong Synthetic"
    assert s.launch_time == pd.Timestamp("2009-11-26 06:00", tz="UTC")
    assert (s.lat_deg, s.lon_deg, s.elevation_m) == (22.67, 113.85, 65.0)


def test_bare_table_title_line_gives_station_and_time():
    """Imitates jan20_sounding.txt with the title line a Wyoming page prints above it."""
    title = "72357 OUN Norman Observations at 12Z 22 May 2011\n\n"
    [ref] = read_sounding(data_file(*JAN20))
    [s] = read_sounding((title + _text(JAN20)).encode(), "titled.txt")
    assert (s.station_id, s.metadata["station_identifier"], s.station_name) == (
        "72357", "OUN", "Norman")
    assert s.launch_time == pd.Timestamp("2011-05-22 12:00", tz="UTC")
    assert s.lat_deg is None and any("from the title line" in n for n in s.notes)
    _same_levels(s, ref)
    assert any("no title line gives station or time" in n for n in ref.notes)


# --------------------------------------------------------------------------- missing markers

def test_station_field_markers_are_missing_not_values():
    """Imitates oun_1999050400_TEXTLIST.html as Wyoming serves it for a station whose position
    or elevation it lacks: 'Station latitude: ******', 'Station elevation: -9999.0'."""
    page = _text(OUN_LIST)
    [ref] = read_sounding(page.encode(), "oun.html")
    edited = page.replace("Station latitude: 35.18", "Station latitude: ******").replace(
        "Station elevation: 345.0", "Station elevation: -9999.0")
    [s] = read_sounding(edited.encode(), "markers.html")
    assert s.lat_deg is None and s.elevation_m is None and s.lon_deg == -97.44
    assert s.launch_time == OUN_WHEN
    notes = " ".join(s.notes)
    assert "Station latitude '******' is the missing marker" in notes
    assert "Station elevation '-9999.0' is the missing marker" in notes
    _same_levels(s, ref)  # the table is not lost


def test_table_field_markers_are_missing():
    """Imitates oun_1999050400_TEXTLIST.html with -9999.0 and ****** in table fields (the
    959.0 hPa row: TEMP 22.2, DWPT 19.0)."""
    page = _text(OUN_LIST)
    [ref] = read_sounding(page.encode(), "oun.html")
    row = "  959.0    345   22.2   19.0"
    assert row in page
    [s] = read_sounding(page.replace(row, "  959.0    345-9999.0*******").encode(), "m.html")
    got = s.levels.set_index("pressure_hpa").loc[959.0]
    assert np.isnan(got["temperature_c"]) and np.isnan(got["dewpoint_c"])
    assert got["height_m"] == 345.0
    notes = " ".join(s.notes)
    assert "column TEMP: 1 field(s) hold the missing marker -9999.0" in notes
    assert "column DWPT: 1 field(s) hold the missing marker *******" in notes
    others = s.levels["pressure_hpa"] != 959.0
    pd.testing.assert_frame_equal(s.levels[others], ref.levels[others])


def test_textcsv_position_markers():
    """Imitates oun_1999050400_TEXTCSV.csv for a sounding without position (-99.99 both)."""
    text = _text(OUN_CSV)
    [ref] = read_sounding(text.encode(), "oun.csv")
    [s] = read_sounding(text.replace("-97.4400,35.1800", "-99.99,-99.99").encode(), "m.csv")
    assert s.lat_deg is None and s.lon_deg is None
    assert any("column latitude: " in n and "-99.99" in n for n in s.notes)
    _same_levels(s, ref)
    # -99.99 W is also a real longitude: kept when the latitude beside it is real
    [west] = read_sounding(text.replace("-97.4400,35.1800", "-99.99,35.1800").encode(), "w.csv")
    assert (west.lat_deg, west.lon_deg) == (35.18, -99.99)
    # a -9999 temperature is missing, the rest of the table stays
    first = "1999-05-03 23:02:00,-97.4400,35.1800, 959.0,  345, 22.2,"
    [t] = read_sounding(text.replace(first, first.replace(" 22.2,", "-9999,")).encode(), "t.csv")
    assert np.isnan(t.levels.set_index("pressure_hpa").loc[959.0, "temperature_c"])
    assert any("column temperature_C: 1 field(s)" in n for n in t.notes)


def test_igra_markers_are_noted_with_their_counts():
    """USM00070026-data.txt as distributed: -9999 (missing) and -8888 (removed by QC)."""
    lines = _text(IGRA).splitlines()
    first_block = []
    for ln in lines[1:]:
        if ln.startswith("#"):
            break
        first_block.append(ln)
    # DPDP in columns 35-39: an independent count of its -9999 fields
    n_dpdp = sum(1 for ln in first_block if ln[34:39].strip() == "-9999")
    s = read_sounding(data_file(*IGRA))[0]
    note = next(n for n in s.notes if n.startswith("column DPDP:") and "-9999" in n)
    assert note.startswith(f"column DPDP: {n_dpdp} field(s) -9999 (missing)")


# --------------------------------------------------------------------------- compressed

def test_gzip_and_zip_read_directly():
    """USM00070026-data.txt as IGRA distributes it (.txt.gz, .zip), and a zip of pages."""
    raw = data_file(*IGRA).read_bytes()
    plain = read_sounding(raw, "igra.txt")
    packed = read_sounding(gzip.compress(raw), "USM00070026-data.txt.gz")
    assert len(plain) == len(packed) == 3
    for a, b in zip(plain, packed, strict=True):
        _same_levels(a, b)
        assert a.launch_time == b.launch_time
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("USM00070026-data.txt", raw)
        z.writestr("oun.html", data_file(*OUN_LIST).read_bytes())
    got = read_sounding(buf.getvalue(), "soundings.zip")
    assert len(got) == 4
    assert got[0].source_name == "soundings.zip:USM00070026-data.txt"
    assert got[3].station_id == "72357"


# --------------------------------------------------------------------------- station list

def _station_list() -> str:
    """Two records in igra2-station-list.txt's fixed columns: the station of the IGRA file
    (position from its header: LAT 712889, LON -1567833) and a mobile station as the list
    carries them (-98.8888, -998.8888, elevation -998.8)."""
    rows = [("USM00070026", 71.2889, -156.7833, 12.0, "AK", "UTQIAGVIK (BARROW)", 1948, 2025,
             87654),
            ("ZZV00000001", -98.8888, -998.8888, -998.8, "", "SHIP WEATHER", 1970, 1972, 321)]
    return "".join(f"{i:<11} {la:8.4f} {lo:9.4f} {el:6.1f} {st:<2} {nm:<30} {a:4d} {b:4d} "
                   f"{n:6d}\n" for i, la, lo, el, st, nm, a, b, n in rows)


def test_igra_station_list_read_as_stations():
    text = _station_list()
    stations = read_igra2_stations(text.encode(), "igra2-station-list.txt")
    assert list(stations.station_id) == ["USM00070026", "ZZV00000001"]
    assert stations.loc[0, ["lat_deg", "lon_deg", "elevation_m"]].tolist() == [
        71.2889, -156.7833, 12.0]
    assert stations.loc[1, ["lat_deg", "lon_deg", "elevation_m"]].isna().all()
    assert stations.loc[0, "name"] == "UTQIAGVIK (BARROW)"
    assert len(stations.attrs["notes"]) == 3
    # matching by position: the sounding file's own header position finds its station
    s = read_sounding(data_file(*IGRA))[0]
    near = nearest_stations(stations, s.lat_deg, s.lon_deg, 50.0)
    assert list(near.station_id) == ["USM00070026"]
    assert near.distance_km.iloc[0] == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(SoundingFormatError, match=r"an IGRA v2 station list \(2 stations\), "
                                                  "not a sounding: read it with "
                                                  "read_igra2_stations"):
        read_sounding(text.encode(), "igra2-station-list.txt")


# --------------------------------------------------------------------------- refusals

def test_wyoming_cant_get_page_is_refused_with_its_text():
    """Imitates oun_1999050400_TEXTLIST.html when Wyoming has no data for the request."""
    page = _text(OUN_LIST)
    head = page[: page.index("<H2>")]
    body = head + "<H2>Can't get 72357 OUN Norman Observations at 00Z 04 May 1999</H2>\n"
    with pytest.raises(SoundingFormatError) as e:
        read_sounding(body.encode(), "cant.html")
    msg = str(e.value)
    assert "an HTML page titled 'University of Wyoming - Radiosonde Data'" in msg
    assert "Can't get 72357 OUN Norman" in msg and "supported: a Wyoming TEXT:LIST" in msg


def test_csv_inside_html_is_read_and_a_csv_without_pressure_says_its_columns():
    """Imitates oun_1999050400_TEXTCSV.csv as a browser shows it (inside <PRE>), and the same
    CSV without its pressure column."""
    text = _text(OUN_CSV)
    [ref] = read_sounding(text.encode(), "oun.csv")
    wrapped = f"<HTML><BODY><PRE>\n{text}</PRE></BODY></HTML>\n"
    [s] = read_sounding(wrapped.encode(), "oun_csv.html")
    _same_levels(s, ref)
    no_p = text.replace("pressure_hPa", "pres")
    with pytest.raises(SoundingFormatError, match=r"a CSV file with columns time, longitude, "
                                                  r"latitude, pres, .*needs a pressure_<unit>"):
        read_sounding(no_p.encode(), "nop.csv")


def test_compressed_non_sounding_and_binary_say_what_they_hold():
    with pytest.raises(SoundingFormatError, match=r"x\.gz: unrecognised sounding format: "
                                                  r"gzip-compressed file holding text starting "
                                                  r"'flight notes'"):
        read_sounding(gzip.compress(b"flight notes\nno sounding\n"), "x.gz")
    with pytest.raises(SoundingFormatError, match="binary data"):
        read_sounding(bytes(range(256)), "x.bin")
    with pytest.raises(SoundingFormatError, match="damaged gzip"):
        read_sounding(b"\x1f\x8b" + b"\x00" * 20, "broken.gz")
