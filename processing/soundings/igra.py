"""IGRA version 2 station files: sounding data (``*-data.txt``) and derived parameters
(``*-drvd.txt``). Both hold many soundings, each a ``#`` header line and fixed-width levels.

Raw data, header (1-based columns): ID 2-12, YEAR 14-17, MONTH 19-20, DAY 22-23, HOUR 25-26
(99 = unknown), RELTIME 28-31 (HHMM release time, 9999 unknown, HH99 minutes unknown),
NUMLEV 33-36, P_SRC 38-45, NP_SRC 47-54, LAT 56-62 and LON 64-71 (degrees x 1e4).
Levels: LVLTYP1 1 (1 standard pressure, 2 other pressure, 3 non-pressure level), LVLTYP2 2
(1 surface, 2 tropopause, 0 other), ETIME 4-8, PRESS 10-15 [Pa], PFLAG 16, GPH 17-21 [m],
ZFLAG 22, TEMP 23-27 [0.1 C], TFLAG 28, RH 29-33 [0.1 %], DPDP 35-39 [0.1 C dew-point
depression], WDIR 41-45 [deg], WSPD 47-51 [0.1 m/s]; -9999 missing, -8888 removed by QC.

Derived, header: as above to NUMLEV (32-36), then 20 six-character integer parameters
(PW, inversion, mixed layer, freezing level, LCL, LFC, LNB, LI, SI, KI, TTI, CAPE, CIN) to
column 157, without station position. Levels: 19 integer fields of 7 characters separated by
one blank: PRESS [Pa], REPGPH and CALCGPH [m], TEMP [0.1 K], TEMPGRAD, PTEMP, PTEMPGRAD,
VTEMP, VPTEMP, VAPPRESS and SATVAP [0.001 hPa], REPRH and CALCRH [0.1 %], RHGRAD, UWND
[0.1 m/s], UWDGRAD, VWND [0.1 m/s], VWNDGRAD, N; -99999 missing.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import pandas as pd

from .model import (
    Sounding,
    SoundingFormatError,
    SoundingWarning,
    dewpoint_from_vapour_pressure_c,
    mixing_ratio_gkg,
    numeric_fields,
    read_text_source,
    saturation_vapour_pressure_hpa,
    text_lines,
)

FORMAT_DATA = "igra2_data"
FORMAT_DERIVED = "igra2_derived"

# (name, first column, last column), 1-based inclusive as in the IGRA format descriptions
_HEADER_COMMON = [
    ("ID", 2, 12), ("YEAR", 14, 17), ("MONTH", 19, 20), ("DAY", 22, 23), ("HOUR", 25, 26),
    ("RELTIME", 28, 31), ("NUMLEV", 32, 36),
]
_HEADER_DATA = [*_HEADER_COMMON, ("P_SRC", 38, 45), ("NP_SRC", 47, 54), ("LAT", 56, 62),
                ("LON", 64, 71)]
_DERIVED_PARAMETERS = ["PW", "INVPRESS", "INVHGT", "INVTEMPDIF", "MIXPRESS", "MIXHGT",
                       "FRZPRESS", "FRZHGT", "LCLPRESS", "LCLHGT", "LFCPRESS", "LFCHGT",
                       "LNBPRESS", "LNBHGT", "LI", "SI", "KI", "TTI", "CAPE", "CIN"]
_HEADER_DERIVED = [*_HEADER_COMMON] + [
    (n, 38 + 6 * k, 43 + 6 * k) for k, n in enumerate(_DERIVED_PARAMETERS)
]
_DATA_FIELDS = [
    ("LVLTYP1", 1, 1), ("LVLTYP2", 2, 2), ("ETIME", 4, 8), ("PRESS", 10, 15), ("GPH", 17, 21),
    ("TEMP", 23, 27), ("RH", 29, 33), ("DPDP", 35, 39), ("WDIR", 41, 45), ("WSPD", 47, 51),
]
_DATA_BLANKS = (3, 9, 34, 40, 46)  # 1-based columns that separate the data fields
_DERIVED_NAMES = ["PRESS", "REPGPH", "CALCGPH", "TEMP", "TEMPGRAD", "PTEMP", "PTEMPGRAD",
                  "VTEMP", "VPTEMP", "VAPPRESS", "SATVAP", "REPRH", "CALCRH", "RHGRAD",
                  "UWND", "UWDGRAD", "VWND", "VWNDGRAD", "N"]
_DERIVED_FIELDS = [(n, 1 + 8 * k, 7 + 8 * k) for k, n in enumerate(_DERIVED_NAMES)]
_HEADER_RE = re.compile(r"^#[A-Z0-9]{11} \d{4} \d\d \d\d \d\d ")


# ---------------------------------------------------------------------------------------------
# shared


def looks_like_igra2(text: str) -> str | None:
    """``"igra2_data"`` or ``"igra2_derived"`` when ``text`` starts like an IGRA v2 file."""
    lines = [ln for ln in text_lines(text)[:3] if ln.strip()]
    if not lines or not _HEADER_RE.match(lines[0]):
        return None
    return FORMAT_DERIVED if len(lines[0].rstrip()) > 100 else FORMAT_DATA


def _blocks(lines: list[str], name: str) -> list[tuple[int, list[int]]]:
    """(header line index, data line indices) per sounding; blank lines are skipped."""
    blocks: list[tuple[int, list[int]]] = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        if line.startswith("#"):
            blocks.append((i, []))
        elif not blocks:
            raise SoundingFormatError(name, i + 1, "level line before the first '#' header")
        else:
            blocks[-1][1].append(i)
    if not blocks:
        raise SoundingFormatError(name, None, "no IGRA header line ('#...') found")
    return blocks


def _header(line: str, spec, lineno: int, name: str) -> dict[str, object]:
    """Header fields: integers where they parse, text for ID and the source codes."""
    if not _HEADER_RE.match(line):
        raise SoundingFormatError(name, lineno, "malformed IGRA header line")
    out: dict[str, object] = {}
    for field, a, b in spec:
        text = line[a - 1:b].strip()
        if field in ("ID", "P_SRC", "NP_SRC"):
            out[field] = text
            continue
        try:
            out[field] = int(text)
        except ValueError:
            raise SoundingFormatError(
                name, lineno, f"header {field} (columns {a}-{b}): {text!r} is not an integer"
            ) from None
    return out


def _times(h: dict, lineno: int, name: str) -> tuple[pd.Timestamp | None, pd.Timestamp | None]:
    """(nominal time, launch time) from YEAR/MONTH/DAY/HOUR and RELTIME.

    The release is put on the day that brings it within 12 h of the nominal time (a 2303
    release for 00 UTC belongs to the previous day). Unknown release minutes (HH99) count as 0.
    """
    try:
        date = pd.Timestamp(year=h["YEAR"], month=h["MONTH"], day=h["DAY"], tz="UTC")
    except ValueError as exc:
        raise SoundingFormatError(name, lineno, f"header date: {exc}") from None
    hour, rel = h["HOUR"], h["RELTIME"]
    if hour != 99 and not 0 <= hour <= 23:
        raise SoundingFormatError(name, lineno, f"header HOUR {hour} out of range")
    nominal = None if hour == 99 else date + pd.Timedelta(hours=hour)
    if rel == 9999:
        return nominal, nominal
    rh, rm = divmod(rel, 100)
    rm = 0 if rm == 99 else rm
    if not (0 <= rh <= 23 and 0 <= rm <= 59):
        raise SoundingFormatError(name, lineno, f"header RELTIME {rel:04d} is not HHMM")
    launch = date + pd.Timedelta(hours=rh, minutes=rm)
    if nominal is not None:
        shift = np.round((nominal - launch) / pd.Timedelta(days=1))
        launch += pd.Timedelta(days=float(shift))
    return nominal, launch


def _fields(lines: list[str], rows: list[int], spec) -> pd.DataFrame:
    """Text fields cut from the given lines at fixed 1-based columns."""
    width = max(b for _, _, b in spec)
    padded = [lines[i].ljust(width) for i in rows]
    return pd.DataFrame({f: [ln[a - 1:b] for ln in padded] for f, a, b in spec})


def _check_level_count(h: dict, found: int, lineno: int, name: str, notes: list[str]) -> None:
    """Note and warn when a header's NUMLEV disagrees with the level lines present."""
    if h["NUMLEV"] != found:
        msg = (f"line {lineno}: header announces {h['NUMLEV']} levels, {found} present"
               + (" (truncated file?)" if found < h["NUMLEV"] else ""))
        notes.append(msg)
        warnings.warn(f"{name}, {msg}", SoundingWarning, stacklevel=4)


def _estimate_pressures(levels: pd.DataFrame, notes: list[str]) -> pd.DataFrame:
    """Give height-only levels a pressure: ln p interpolated linearly in geopotential height.

    The reference is every level with both pressure and height; levels outside their height
    range keep no pressure (and are dropped when the Sounding is built).
    """
    need = levels["pressure_hpa"].isna() & levels["height_m"].notna()
    if not need.any():
        return levels
    ref = levels.dropna(subset=["pressure_hpa", "height_m"]).sort_values("height_m")
    z, p = ref["height_m"].to_numpy(), ref["pressure_hpa"].to_numpy()
    if len(ref) < 2 or np.any(np.diff(z) <= 0) or np.any(np.diff(p) >= 0):
        notes.append("pressure levels not monotonic in height: height-only levels not placed")
        return levels
    lnp = np.interp(levels.loc[need, "height_m"], z, np.log(p), left=np.nan, right=np.nan)
    levels.loc[need, "pressure_hpa"] = np.exp(lnp)
    placed = int(np.isfinite(lnp).sum())
    notes.append(
        f"estimated the pressure of {placed} height-only level(s) by interpolating ln p "
        "linearly in height between pressure levels"
    )
    return levels


# ---------------------------------------------------------------------------------------------
# raw sounding data


def read_igra2_data(source, name: str | None = None) -> list[Sounding]:
    """Read an IGRA v2 sounding-data station file (path, bytes or stream)."""
    text, label = read_text_source(source, name)
    return parse_igra2_data(text, label)


def parse_igra2_data(text: str, name: str) -> list[Sounding]:
    """Parse IGRA v2 sounding-data text: one Sounding per header. Raises SoundingFormatError."""
    lines = text_lines(text)
    return [_data_sounding(lines, i, rows, name) for i, rows in _blocks(lines, name)]


def _marker_notes(raw: pd.DataFrame, markers: dict[float, str], notes: list[str]) -> None:
    """Note how many fields of each column hold each IGRA missing marker."""
    for col in raw.columns:
        for value, meaning in markers.items():
            n = int((raw[col] == value).sum())
            if n:
                notes.append(f"column {col}: {n} field(s) {value:g} ({meaning}): read as "
                             "missing")


def _data_levels(lines: list[str], rows: list[int], name: str,
                 notes: list[str]) -> pd.DataFrame:
    """Level table of one raw sounding in IGRA units, with types checked; markers noted."""
    for i in rows:
        line = lines[i].ljust(51)
        for col in _DATA_BLANKS:
            if line[col - 1] != " ":
                raise SoundingFormatError(
                    name, i + 1, f"expected a blank at column {col}, found {line[col - 1]!r} "
                    "(fields shifted?)"
                )
    raw = numeric_fields(_fields(lines, rows, _DATA_FIELDS), [i + 1 for i in rows], name,
                         blank_ok=False)
    bad = ~raw["LVLTYP1"].isin([1, 2, 3]) | ~raw["LVLTYP2"].isin([0, 1, 2])
    if bad.any():
        k = int(np.argmax(bad.to_numpy()))
        raise SoundingFormatError(
            name, rows[k] + 1, f"level type {int(raw['LVLTYP1'].iat[k])}"
            f"{int(raw['LVLTYP2'].iat[k])} is not one of 1x/2x/3x with x in 0-2"
        )
    _marker_notes(raw, {-9999: "missing", -8888: "removed by quality control"}, notes)
    return raw.mask(raw.isin([-9999, -8888]))


def _data_sounding(lines: list[str], hi: int, rows: list[int], name: str) -> Sounding:
    """One raw IGRA sounding from its header line index and level line indices."""
    h = _header(lines[hi], _HEADER_DATA, hi + 1, name)
    nominal, launch = _times(h, hi + 1, name)
    notes: list[str] = []
    _check_level_count(h, len(rows), hi + 1, name, notes)
    raw = _data_levels(lines, rows, name, notes) if rows else pd.DataFrame(
        columns=[f for f, _, _ in _DATA_FIELDS], dtype="float64"
    )
    temp = raw["TEMP"] / 10.0
    levels = pd.DataFrame({
        "pressure_hpa": raw["PRESS"] / 100.0,
        "height_m": raw["GPH"],
        "temperature_c": temp,
        "dewpoint_c": temp - raw["DPDP"] / 10.0,
        "rh_pct": raw["RH"] / 10.0,
        "wind_dir_deg": raw["WDIR"],
        "wind_speed_ms": raw["WSPD"] / 10.0,
    })
    levels["mixing_ratio_gkg"] = mixing_ratio_gkg(
        saturation_vapour_pressure_hpa(levels["dewpoint_c"]), levels["pressure_hpa"]
    )
    levels = _estimate_pressures(levels, notes)
    surface = raw.loc[raw["LVLTYP2"] == 1, "GPH"].dropna()
    if len(surface):
        notes.append("elevation_m is the geopotential height of the surface level")
    notes.append("mixing_ratio_gkg derived from dew point and pressure (Bolton 1980)")
    lat, lon = (None if h[k] == -99999 else h[k] / 1e4 for k in ("LAT", "LON"))
    if lat is None or lon is None:
        notes.append(f"line {hi + 1}: header LAT/LON -99999 (missing): no position")
    return Sounding(
        station_id=h["ID"],
        lat_deg=lat,
        lon_deg=lon,
        elevation_m=float(surface.iloc[0]) if len(surface) else None,
        launch_time=launch,
        nominal_time=nominal,
        source_format=FORMAT_DATA,
        source_name=name,
        levels=levels,
        source_level_count=len(rows),
        metadata={"p_src": h["P_SRC"], "np_src": h["NP_SRC"], "numlev": h["NUMLEV"],
                  "reltime": f"{h['RELTIME']:04d}", "header_line": hi + 1},
        notes=notes,
    )


# ---------------------------------------------------------------------------------------------
# derived parameters


def read_igra2_derived(source, name: str | None = None) -> list[Sounding]:
    """Read an IGRA v2 derived-parameter station file (path, bytes or stream)."""
    text, label = read_text_source(source, name)
    return parse_igra2_derived(text, label)


def parse_igra2_derived(text: str, name: str) -> list[Sounding]:
    """Parse IGRA v2 derived-parameter text: one Sounding per header."""
    lines = text_lines(text)
    return [_derived_sounding(lines, i, rows, name) for i, rows in _blocks(lines, name)]


def _derived_levels(lines: list[str], rows: list[int], name: str,
                    notes: list[str]) -> pd.DataFrame:
    """Level table of one derived sounding in IGRA units (NaN for -99999)."""
    for i in rows:
        line = lines[i].ljust(151)
        for k in range(1, len(_DERIVED_NAMES)):
            if line[8 * k - 1] != " ":
                raise SoundingFormatError(
                    name, i + 1, f"expected a blank at column {8 * k} before "
                    f"{_DERIVED_NAMES[k]} (fields shifted?)"
                )
    raw = numeric_fields(_fields(lines, rows, _DERIVED_FIELDS), [i + 1 for i in rows], name,
                         blank_ok=False)
    _marker_notes(raw, {-99999: "missing"}, notes)
    return raw.mask(raw == -99999)


def _derived_sounding(lines: list[str], hi: int, rows: list[int], name: str) -> Sounding:
    """One derived-parameter sounding: reported values preferred, calculated ones as fallback."""
    h = _header(lines[hi], _HEADER_DERIVED, hi + 1, name)
    nominal, launch = _times(h, hi + 1, name)
    notes = ["IGRA derived files carry no station position or elevation"]
    _check_level_count(h, len(rows), hi + 1, name, notes)
    raw = _derived_levels(lines, rows, name, notes) if rows else pd.DataFrame(
        columns=_DERIVED_NAMES, dtype="float64"
    )
    p = raw["PRESS"] / 100.0
    e = raw["VAPPRESS"] / 1000.0
    height = raw["REPGPH"].fillna(raw["CALCGPH"])
    rh = (raw["REPRH"] / 10.0).fillna(raw["CALCRH"] / 10.0)
    for what, n in (("CALCGPH heights", raw["REPGPH"].isna() & raw["CALCGPH"].notna()),
                    ("CALCRH humidities", raw["REPRH"].isna() & raw["CALCRH"].notna())):
        if n.any():
            notes.append(f"used {what} where reported values are missing ({int(n.sum())} levels)")
    notes.append("dew point and mixing ratio derived from VAPPRESS (Bolton 1980 inverse)")
    levels = pd.DataFrame({
        "pressure_hpa": p,
        "height_m": height,
        "temperature_c": raw["TEMP"] / 10.0 - 273.15,
        "dewpoint_c": dewpoint_from_vapour_pressure_c(e),
        "rh_pct": rh,
        "mixing_ratio_gkg": mixing_ratio_gkg(e, p),
        "u_ms": raw["UWND"] / 10.0,
        "v_ms": raw["VWND"] / 10.0,
    })
    params = {k: (None if h[k] == -99999 else h[k]) for k in _DERIVED_PARAMETERS}
    return Sounding(
        station_id=h["ID"],
        launch_time=launch,
        nominal_time=nominal,
        source_format=FORMAT_DERIVED,
        source_name=name,
        levels=levels,
        source_level_count=len(rows),
        metadata={"numlev": h["NUMLEV"], "reltime": f"{h['RELTIME']:04d}",
                  "header_line": hi + 1, "derived_parameters_raw": params},
        notes=notes,
    )


# ---------------------------------------------------------------------------------------------
# station list

#: igra2-station-list.txt, 1-based inclusive columns (IGRA v2 station list format)
_STATION_FIELDS = [("ID", 1, 11), ("LATITUDE", 13, 20), ("LONGITUDE", 22, 30),
                   ("ELEVATION", 32, 37), ("STATE", 39, 40), ("NAME", 42, 71),
                   ("FSTYEAR", 73, 76), ("LSTYEAR", 78, 81), ("NOBS", 83, 88)]
_STATION_RE = re.compile(r"^[A-Z]{2}[A-Z0-9]{9} +-?\d+\.\d{4} +-?\d+\.\d{4} +-?\d+\.\d ")
STATION_COLUMNS = ("station_id", "lat_deg", "lon_deg", "elevation_m", "state", "name",
                   "first_year", "last_year", "n_obs")


def looks_like_igra2_stations(text: str) -> bool:
    """True when the first non-blank lines are IGRA v2 station-list records."""
    lines = [ln for ln in text_lines(text)[:5] if ln.strip()]
    return bool(lines) and all(_STATION_RE.match(ln) for ln in lines)


def read_igra2_stations(source, name: str | None = None) -> pd.DataFrame:
    """The IGRA v2 station list (``igra2-station-list.txt``) as a table, one row per station.

    Columns :data:`STATION_COLUMNS`: id, position [deg], elevation [m], state, name, first
    and last year, number of soundings. The list's placeholders (latitude -98.8888 and
    longitude -998.8888 of mobile stations, elevation -998.8 or -999.9, or any other value out
    of range) are NaN; ``df.attrs["notes"]`` says how many. Use :func:`nearest_stations` to
    find the stations near a flight.
    """
    text, label = read_text_source(source, name)
    lines = text_lines(text)
    rows = [i for i, ln in enumerate(lines) if ln.strip()]
    if not rows:
        raise SoundingFormatError(label, None, "empty IGRA v2 station list")
    for i in rows:
        if not _STATION_RE.match(lines[i]):
            raise SoundingFormatError(label, i + 1, "not an IGRA v2 station-list record "
                                      "(ID, latitude, longitude, elevation in fixed columns)")
    raw = _fields(lines, rows, _STATION_FIELDS).apply(lambda c: c.str.strip())
    numeric = numeric_fields(raw[["LATITUDE", "LONGITUDE", "ELEVATION", "FSTYEAR", "LSTYEAR",
                                  "NOBS"]], [i + 1 for i in rows], label)
    notes = []
    for col, lo, hi in (("LATITUDE", -90.0, 90.0), ("LONGITUDE", -180.0, 360.0),
                        ("ELEVATION", -500.0, 9000.0)):
        bad = ~numeric[col].between(lo, hi)
        if bad.any():
            numeric.loc[bad, col] = np.nan
            notes.append(f"{col}: {int(bad.sum())} placeholder or out-of-range value(s) "
                         "read as missing")
    out = pd.DataFrame({
        "station_id": raw["ID"], "lat_deg": numeric["LATITUDE"],
        "lon_deg": numeric["LONGITUDE"], "elevation_m": numeric["ELEVATION"],
        "state": raw["STATE"], "name": raw["NAME"],
        "first_year": numeric["FSTYEAR"].astype("Int64"),
        "last_year": numeric["LSTYEAR"].astype("Int64"), "n_obs": numeric["NOBS"].astype("Int64"),
    }).reset_index(drop=True)
    out.attrs["notes"] = notes
    out.attrs["source_name"] = label
    return out


def nearest_stations(stations: pd.DataFrame, lat_deg: float, lon_deg: float,
                     max_distance_km: float) -> pd.DataFrame:
    """Stations within ``max_distance_km`` of a position, nearest first, with ``distance_km``.

    Great-circle (haversine) distance on the mean-radius earth, 6371.0088 km.
    """
    p1, p2 = np.radians(lat_deg), np.radians(stations["lat_deg"].to_numpy(float))
    dl = np.radians(stations["lon_deg"].to_numpy(float) - lon_deg)
    a = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    dist = 2.0 * 6371.0088 * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))
    out = stations.assign(distance_km=dist)
    return out[out["distance_km"] <= max_distance_km].sort_values("distance_km")
