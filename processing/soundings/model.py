"""The internal representation of a radiosonde sounding, shared by every reader and writer.

Units of ``Sounding.levels`` (all columns float64, NaN where a level lacks the value):

- ``pressure_hpa``: pressure [hPa]; levels sorted by decreasing pressure, no duplicates
- ``height_m``: geopotential height above mean sea level [m, geopotential metres]
- ``temperature_c``: air temperature [degC]
- ``dewpoint_c``: dew point over water [degC]
- ``rh_pct``: relative humidity over water [%]
- ``mixing_ratio_gkg``: water-vapour mixing ratio [g/kg]
- ``wind_dir_deg``: direction the wind blows FROM, clockwise from north [deg]
- ``wind_speed_ms``: wind speed [m/s]
- ``u_ms``, ``v_ms``: wind components towards east and towards north [m/s]

Thermodynamic helpers use Bolton (1980) for the saturation vapour pressure over water,
``e_s(T) = 6.112 exp(17.67 T / (T + 243.5))`` hPa with T in deg C.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from processing.errors import BadInput

LEVEL_COLUMNS: tuple[str, ...] = (
    "pressure_hpa",
    "height_m",
    "temperature_c",
    "dewpoint_c",
    "rh_pct",
    "mixing_ratio_gkg",
    "wind_dir_deg",
    "wind_speed_ms",
    "u_ms",
    "v_ms",
)
LEVEL_UNITS: dict[str, str] = {
    "pressure_hpa": "hPa",
    "height_m": "m (geopotential, above MSL)",
    "temperature_c": "degC",
    "dewpoint_c": "degC",
    "rh_pct": "%",
    "mixing_ratio_gkg": "g/kg",
    "wind_dir_deg": "deg (from, clockwise from north)",
    "wind_speed_ms": "m/s",
    "u_ms": "m/s (towards east)",
    "v_ms": "m/s (towards north)",
}

KNOT_MS = 1852.0 / 3600.0  # one international knot in m/s
RD = 287.04749  # gas constant of dry air [J kg-1 K-1]
G0 = 9.80665  # standard gravity, defines geopotential metres [m s-2]
EPSILON = 0.621957  # ratio of molar masses water / dry air
KELVIN = 273.15  # 0 degC in K
KAPPA = 0.2857  # R_d / c_pd as used for potential temperature by the Wyoming tables


class SoundingFormatError(BadInput):
    """A sounding source that cannot be read: names the source, the line (1-based) and why."""

    def __init__(self, source: str, line: int | None, reason: str):
        self.source = str(source)
        self.line = line
        self.reason = reason
        where = self.source if line is None else f"{self.source}, line {line}"
        super().__init__(f"{where}: {reason}")

    def __reduce__(self):
        """Pickle with the constructor arguments (Celery moves exceptions between processes)."""
        return (type(self), (self.source, self.line, self.reason))


class SoundingWarning(UserWarning):
    """A source that was read, but with something worth knowing (e.g. a truncated sounding)."""


# ---------------------------------------------------------------------------------------------
# thermodynamics and wind (vectorised, NaN in -> NaN out)


def saturation_vapour_pressure_hpa(t_c):
    """Saturation vapour pressure over water [hPa] at temperature ``t_c`` [degC] (Bolton 1980)."""
    t = np.asarray(t_c, dtype=float)
    return 6.112 * np.exp(17.67 * t / (t + 243.5))


def dewpoint_from_vapour_pressure_c(e_hpa):
    """Dew point [degC] of vapour pressure ``e_hpa`` [hPa]: the inverse of Bolton's formula."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.log(np.asarray(e_hpa, dtype=float) / 6.112)
        return 243.5 * a / (17.67 - a)


def mixing_ratio_gkg(e_hpa, p_hpa):
    """Mixing ratio [g/kg] of vapour pressure ``e_hpa`` at total pressure ``p_hpa`` [hPa]."""
    e = np.asarray(e_hpa, dtype=float)
    return 1000.0 * EPSILON * e / (np.asarray(p_hpa, dtype=float) - e)


def vapour_pressure_from_mixing_ratio_hpa(w_gkg, p_hpa):
    """Vapour pressure [hPa] of mixing ratio ``w_gkg`` [g/kg] at pressure ``p_hpa`` [hPa]."""
    w = np.asarray(w_gkg, dtype=float) / 1000.0
    return np.asarray(p_hpa, dtype=float) * w / (EPSILON + w)


def relative_humidity_pct(t_c, td_c):
    """Relative humidity over water [%] from temperature and dew point [degC]."""
    return 100.0 * saturation_vapour_pressure_hpa(td_c) / saturation_vapour_pressure_hpa(t_c)


def dewpoint_from_rh_c(t_c, rh_pct):
    """Dew point [degC] from temperature [degC] and relative humidity over water [%]."""
    rh = np.asarray(rh_pct, dtype=float)
    e = np.where(rh > 0, rh, np.nan) / 100.0 * saturation_vapour_pressure_hpa(t_c)
    return dewpoint_from_vapour_pressure_c(e)


def virtual_temperature_k(t_c, w_gkg):
    """Virtual temperature [K]: ``Tv = T (1 + w/eps) / (1 + w)``, w in kg/kg, eps = 0.621957.

    This is the exact form for an ideal mixture of dry air and vapour; it equals the familiar
    ``T (1 + 0.61 w)`` to first order in w. A NaN mixing ratio is treated as dry air.
    """
    w = np.nan_to_num(np.asarray(w_gkg, dtype=float), nan=0.0) / 1000.0
    return (np.asarray(t_c, dtype=float) + KELVIN) * (1.0 + w / EPSILON) / (1.0 + w)


def potential_temperature_k(t_c, p_hpa):
    """Potential temperature [K] referred to 1000 hPa (exponent R_d/c_pd = 0.2857)."""
    return (np.asarray(t_c, dtype=float) + KELVIN) * (1000.0 / np.asarray(p_hpa, float)) ** KAPPA


def equivalent_potential_temperature_k(t_c, td_c, p_hpa, w_gkg=None):
    """Equivalent potential temperature [K], Bolton (1980) eqs. 15 and 43.

    ``w_gkg`` is the mixing ratio [g/kg]; computed from dew point and pressure when omitted.
    """
    t = np.asarray(t_c, dtype=float) + KELVIN
    td = np.asarray(td_c, dtype=float) + KELVIN
    p = np.asarray(p_hpa, dtype=float)
    r = mixing_ratio_gkg(saturation_vapour_pressure_hpa(td_c), p) if w_gkg is None else w_gkg
    r = np.asarray(r, dtype=float)
    t_lcl = 1.0 / (1.0 / (td - 56.0) + np.log(t / td) / 800.0) + 56.0
    theta = t * (1000.0 / p) ** (0.2854 * (1.0 - 0.28e-3 * r))
    return theta * np.exp((3.376 / t_lcl - 0.00254) * r * (1.0 + 0.81e-3 * r))


def wind_components(direction_deg, speed_ms):
    """(u, v) [m/s] towards east and north from meteorological direction (FROM) and speed."""
    rad = np.deg2rad(np.asarray(direction_deg, dtype=float))
    speed = np.asarray(speed_ms, dtype=float)
    return -speed * np.sin(rad), -speed * np.cos(rad)


def wind_direction_speed(u_ms, v_ms):
    """(direction FROM [deg, 0..360), speed [m/s]) from components; calm gives direction 0."""
    u = np.asarray(u_ms, dtype=float)
    v = np.asarray(v_ms, dtype=float)
    speed = np.hypot(u, v)
    direction = np.mod(np.degrees(np.arctan2(-u, -v)), 360.0)
    direction = np.where(speed == 0.0, 0.0, direction)
    return direction, speed


# ---------------------------------------------------------------------------------------------
# levels table


def standardise_levels(frame: pd.DataFrame | None) -> tuple[pd.DataFrame, list[str]]:
    """Return ``frame`` as the standard levels table, plus notes on what was changed.

    Adds absent columns (NaN), casts to float64, completes wind (u/v from direction/speed or
    the reverse), drops levels without pressure, merges duplicate pressures (see
    :func:`merge_duplicate_pressures`) and sorts by decreasing pressure.
    """
    frame = pd.DataFrame() if frame is None else frame
    n = len(frame)
    data = {
        c: (pd.to_numeric(frame[c]).to_numpy(dtype="float64") if c in frame else np.full(n, np.nan))
        for c in LEVEL_COLUMNS
    }
    levels = pd.DataFrame(data, columns=list(LEVEL_COLUMNS))
    _complete_wind(levels)
    notes = []
    no_p = levels["pressure_hpa"].isna() | ~(levels["pressure_hpa"] > 0)
    if no_p.any():
        notes.append(f"dropped {int(no_p.sum())} level(s) without a valid pressure")
        levels = levels.loc[~no_p]
    levels, merged = merge_duplicate_pressures(levels)
    if merged:
        listed = ", ".join(f"{p:g}" for p in merged)
        notes.append(f"merged duplicate pressure level(s) at {listed} hPa")
    levels = levels.sort_values("pressure_hpa", ascending=False, kind="mergesort")
    return levels.reset_index(drop=True), notes


def _complete_wind(levels: pd.DataFrame) -> None:
    """Fill u/v from direction/speed and direction/speed from u/v, in place."""
    u, v = wind_components(levels["wind_dir_deg"], levels["wind_speed_ms"])
    polar = ~np.isnan(u)
    levels["u_ms"] = np.where(polar, u, levels["u_ms"])
    levels["v_ms"] = np.where(polar, v, levels["v_ms"])
    d, s = wind_direction_speed(levels["u_ms"], levels["v_ms"])
    keep = polar | np.isnan(d)  # a direction without a speed (or the reverse) is kept
    levels["wind_dir_deg"] = np.where(keep, levels["wind_dir_deg"], d)
    levels["wind_speed_ms"] = np.where(keep, levels["wind_speed_ms"], s)


def merge_duplicate_pressures(levels: pd.DataFrame) -> tuple[pd.DataFrame, list[float]]:
    """Merge levels that share a pressure; returns the table and the merged pressures.

    Scalars are averaged over the values present (NaN ignored), so a level that only carries
    a height and a level that only carries wind combine into one. The wind of a merged level
    takes its direction from the mean (u, v) vector (no 355/5 deg averaging artefact) and its
    speed from the mean speed; u and v are then recomputed from these.
    """
    dup = levels["pressure_hpa"].duplicated(keep=False)
    if not dup.any():
        return levels, []
    single = levels.loc[~dup]
    merged = levels.loc[dup].groupby("pressure_hpa", as_index=False, sort=False).mean()
    direction, _ = wind_direction_speed(merged["u_ms"], merged["v_ms"])
    merged["wind_dir_deg"] = np.where(merged["wind_speed_ms"].notna(), direction, np.nan)
    u, v = wind_components(merged["wind_dir_deg"], merged["wind_speed_ms"])
    merged["u_ms"], merged["v_ms"] = u, v
    out = pd.concat([single, merged[list(LEVEL_COLUMNS)]], ignore_index=True)
    return out, sorted(merged["pressure_hpa"].tolist(), reverse=True)


def _interp(x, xp, fp):
    """Linear interpolation with NaN outside the data range (xp increasing)."""
    if len(xp) == 0:
        return np.full(np.shape(x), np.nan)
    return np.interp(x, xp, fp, left=np.nan, right=np.nan)


def _as_utc(value) -> pd.Timestamp | None:
    """A UTC pandas Timestamp from a timestamp-like value, or None."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    ts = pd.Timestamp(value)
    if ts is pd.NaT:
        return None
    return ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC")


def _as_float(value) -> float | None:
    """A float, or None for None/NaN."""
    if value is None:
        return None
    out = float(value)
    return None if math.isnan(out) else out


def _json_value(value):
    """A JSON-friendly copy of metadata values (NaN -> None, numpy scalars -> Python)."""
    if isinstance(value, dict):
        return {str(k): _json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_value(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


# ---------------------------------------------------------------------------------------------
# the sounding


@dataclass(eq=False, kw_only=True)
class Sounding:
    """One radiosonde ascent in the internal representation.

    Station fields are None when the source lacks them (a bare TEXT:LIST table has no station
    block; TEXT:CSV has no identifier or elevation; IGRA derived files have no position).
    ``launch_time`` is the release time when the source gives it (TEXT:CSV, IGRA RELTIME),
    otherwise the nominal observation time (TEXT:LIST); ``nominal_time`` is the synoptic time
    when the source states one. ``source_level_count`` is the number of level records read
    from the source, before duplicate pressures were merged. ``notes`` say what a reader
    dropped, merged or derived; ``metadata`` keeps format-specific extras (indices, sources).
    Construction normalises ``levels`` with :func:`standardise_levels`.
    """

    station_id: str | None = None
    station_name: str | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    elevation_m: float | None = None
    launch_time: pd.Timestamp | None = None
    source_format: str = "unknown"
    source_name: str = "<memory>"
    levels: pd.DataFrame = field(default_factory=pd.DataFrame)
    nominal_time: pd.Timestamp | None = None
    source_level_count: int | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def __post_init__(self):
        """Normalise types and the levels table."""
        self.station_id = None if self.station_id is None else str(self.station_id)
        self.lat_deg = _as_float(self.lat_deg)
        self.lon_deg = _as_float(self.lon_deg)
        self.elevation_m = _as_float(self.elevation_m)
        self.launch_time = _as_utc(self.launch_time)
        self.nominal_time = _as_utc(self.nominal_time)
        self.levels, notes = standardise_levels(self.levels)
        self.notes = list(self.notes) + [n for n in notes if n not in self.notes]
        if self.source_level_count is None:
            self.source_level_count = len(self.levels)

    def __repr__(self) -> str:
        """A one-line summary."""
        when = self.launch_time.isoformat() if self.launch_time is not None else "time unknown"
        return (
            f"Sounding({self.station_id or 'station unknown'}, {when}, "
            f"{len(self.levels)} levels, {self.source_format})"
        )

    def replace(self, **changes) -> Sounding:
        """A copy with some fields changed (levels re-normalised)."""
        changes.setdefault("levels", self.levels.copy())
        changes.setdefault("metadata", dict(self.metadata))
        changes.setdefault("notes", list(self.notes))
        return dataclasses.replace(self, **changes)

    # -- derived -----------------------------------------------------------------------------

    def virtual_temperature_k(self) -> np.ndarray:
        """Virtual temperature [K] per level (see :func:`virtual_temperature_k`).

        Moisture from the dew point, else relative humidity, else the mixing ratio column;
        dry where none is known. NaN where the temperature is missing.
        """
        lv = self.levels
        p = lv["pressure_hpa"].to_numpy()
        e_td = saturation_vapour_pressure_hpa(lv["dewpoint_c"])
        e_rh = lv["rh_pct"].to_numpy() / 100.0 * saturation_vapour_pressure_hpa(lv["temperature_c"])
        w = mixing_ratio_gkg(np.where(np.isnan(e_td), e_rh, e_td), p)
        w = np.where(np.isnan(w), lv["mixing_ratio_gkg"].to_numpy(), w)
        return virtual_temperature_k(lv["temperature_c"], w)

    def fill_heights(self) -> Sounding:
        """A copy with missing heights filled by hypsometric integration.

        Layer thickness between adjacent levels 1 and 2 (geopotential metres)::

            dz = (R_d / g0) * (Tv1 + Tv2) / 2 * ln(p1 / p2)

        with R_d = 287.04749 J/(kg K), g0 = 9.80665 m/s^2 and the virtual temperature
        ``Tv = T (1 + w/eps) / (1 + w)`` (w mixing ratio in kg/kg from the dew point, else the
        relative humidity, else the mixing-ratio column; eps = 0.621957). Where a level lacks
        temperature, Tv is interpolated linearly in ln p between levels that have it (never
        extrapolated). Each missing height is integrated from the nearest level (in ln p) that
        has a reported height and an unbroken Tv path to it; known heights are not changed.
        """
        lv = self.levels.copy()
        z = lv["height_m"].to_numpy()
        if len(lv) < 2 or not np.isnan(z).any():
            return self.replace(levels=lv)
        lnp = np.log(lv["pressure_hpa"].to_numpy())
        tv = self.virtual_temperature_k()
        ok = ~np.isnan(tv)
        tv = _interp(-lnp, -lnp[ok], tv[ok])
        dz = RD / G0 * 0.5 * (tv[:-1] + tv[1:]) * (lnp[:-1] - lnp[1:])
        cum = np.concatenate([[0.0], np.cumsum(np.nan_to_num(dz))])
        gaps = np.concatenate([[0], np.cumsum(np.isnan(dz))])
        idx = np.arange(len(lv))
        anchor_rows = pd.Series(np.where(np.isnan(z), np.nan, idx))
        best = np.full(len(lv), np.nan)
        best_dist = np.full(len(lv), np.inf)
        for anchors in (anchor_rows.ffill().to_numpy(), anchor_rows.bfill().to_numpy()):
            has = ~np.isnan(anchors)
            a = np.where(has, anchors, 0).astype(int)
            est = z[a] + cum - cum[a]
            dist = np.where(has & (gaps == gaps[a]), np.abs(lnp - lnp[a]), np.inf)
            better = dist < best_dist
            best = np.where(better, est, best)
            best_dist = np.where(better, dist, best_dist)
        missing = np.isnan(z)
        lv["height_m"] = np.where(missing, best, z)
        filled = int((missing & ~np.isnan(best)).sum())
        notes = list(self.notes) + [f"filled {filled} height(s) by hypsometric integration"]
        return self.replace(levels=lv, notes=notes)

    def interpolate(self, pressure_hpa=None, height_m=None) -> pd.DataFrame:
        """Levels at given pressures [hPa] or geopotential heights [m], log-pressure interpolation.

        Give exactly one of ``pressure_hpa`` or ``height_m`` (scalar or array). Every variable
        is interpolated linearly in ln p between the nearest levels that carry it (gaps in one
        column do not blank the others); for height targets ln p is first interpolated
        linearly in height. Wind is interpolated as u and v, direction and speed recomputed.
        Targets outside the range of a variable give NaN (no extrapolation). Returns a table
        with the standard columns, one row per target, in the order given.
        """
        if (pressure_hpa is None) == (height_m is None):
            raise ValueError("give exactly one of pressure_hpa or height_m")
        lv = self.levels
        lnp = np.log(lv["pressure_hpa"].to_numpy())
        if pressure_hpa is not None:
            target_lnp = np.log(np.atleast_1d(np.asarray(pressure_hpa, dtype=float)))
        else:
            target_lnp = self._lnp_at_heights(np.atleast_1d(np.asarray(height_m, dtype=float)))
        out = {"pressure_hpa": np.exp(target_lnp)}
        for col in ("height_m", "temperature_c", "dewpoint_c", "rh_pct", "mixing_ratio_gkg",
                    "u_ms", "v_ms"):
            y = lv[col].to_numpy()
            have = ~np.isnan(y)
            out[col] = _interp(-target_lnp, -lnp[have], y[have])
        if height_m is not None:
            out["height_m"] = np.where(np.isnan(target_lnp), np.nan, np.atleast_1d(height_m))
        out["wind_dir_deg"], out["wind_speed_ms"] = wind_direction_speed(out["u_ms"], out["v_ms"])
        return pd.DataFrame(out)[list(LEVEL_COLUMNS)]

    def _lnp_at_heights(self, z: np.ndarray) -> np.ndarray:
        """ln p at geopotential heights ``z``, linear in height between levels with both."""
        lv = self.levels.dropna(subset=["pressure_hpa", "height_m"])
        zp = lv["height_m"].to_numpy()
        if np.any(np.diff(zp) <= 0):
            raise ValueError(
                f"{self.source_name}: heights do not increase with decreasing pressure; "
                "cannot interpolate in height"
            )
        return _interp(z, zp, np.log(lv["pressure_hpa"].to_numpy()))

    # -- serialisation -----------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly dict: ISO-8601 UTC times, units, levels as records with None for NaN."""
        cols = list(LEVEL_COLUMNS)
        records = [
            {c: (None if math.isnan(v) else float(v)) for c, v in zip(cols, row, strict=True)}
            for row in self.levels[cols].to_numpy()
        ]
        return {
            "station_id": self.station_id,
            "station_name": self.station_name,
            "lat_deg": self.lat_deg,
            "lon_deg": self.lon_deg,
            "elevation_m": self.elevation_m,
            "launch_time": None if self.launch_time is None else self.launch_time.isoformat(),
            "nominal_time": None if self.nominal_time is None else self.nominal_time.isoformat(),
            "source_format": self.source_format,
            "source_name": self.source_name,
            "source_level_count": self.source_level_count,
            "units": dict(LEVEL_UNITS),
            "metadata": _json_value(self.metadata),
            "notes": list(self.notes),
            "levels": records,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Sounding:
        """Rebuild a sounding from :meth:`to_dict` output."""
        levels = pd.DataFrame.from_records(data.get("levels") or [], columns=list(LEVEL_COLUMNS))
        keys = ("station_id", "station_name", "lat_deg", "lon_deg", "elevation_m", "launch_time",
                "nominal_time", "source_format", "source_name", "source_level_count")
        kwargs = {k: data.get(k) for k in keys if data.get(k) is not None}
        return cls(levels=levels.astype("float64"), metadata=dict(data.get("metadata") or {}),
                   notes=list(data.get("notes") or []), **kwargs)


# ---------------------------------------------------------------------------------------------
# input helpers shared by the readers


def read_text_source(source, name: str | None = None) -> tuple[str, str]:
    """(text, label) from a path (str or PathLike), bytes, or a binary/text stream.

    A ``str`` is always a path; pass content as bytes. Text is decoded as UTF-8 (BOM
    stripped), falling back to Latin-1. ``label`` is ``name`` or the path / stream name.
    """
    if isinstance(source, bytes | bytearray | memoryview):
        data, label = bytes(source), name or "<bytes>"
    elif isinstance(source, str | os.PathLike):
        path = Path(source)
        data, label = path.read_bytes(), name or str(path)
    elif hasattr(source, "read"):
        data = source.read()
        label = name or str(getattr(source, "name", "<stream>"))
        if isinstance(data, str):
            return data, label
    else:
        raise TypeError(f"cannot read a sounding from {type(source).__name__}")
    try:
        return data.decode("utf-8-sig"), label
    except UnicodeDecodeError:
        return data.decode("latin-1"), label


def numeric_fields(
    fields: pd.DataFrame, line_numbers, source: str, blank_ok: bool = True
) -> pd.DataFrame:
    """Convert a frame of text fields to float64, raising on the first unparsable field.

    Blank fields become NaN when ``blank_ok``; otherwise a blank is an error. The error names
    the source line (``line_numbers`` aligned with the rows) and the column.
    """
    stripped = fields.apply(lambda s: s.str.strip())
    values = stripped.apply(lambda s: pd.to_numeric(s.where(s != ""), errors="coerce"))
    bad = values.isna() & (stripped != "") if blank_ok else values.isna()
    if bad.to_numpy().any():
        row, col = np.argwhere(bad.to_numpy())[0]
        text = fields.iat[row, col]
        what = "blank field" if not text.strip() else f"{text.strip()!r} is not a number"
        raise SoundingFormatError(
            source, int(np.asarray(line_numbers)[row]), f"column {fields.columns[col]}: {what}"
        )
    return values.astype("float64")


#: Numbers the Wyoming and IGRA files print for a value they do not have.
MISSING_NUMBERS: tuple[float, ...] = (-9999.0, -8888.0, -99999.0, -99.99)


def missing_marker(text: str) -> str | None:
    """The marker itself when ``text`` is one of the sources' missing markers, else None.

    Markers: a field of asterisks (``******``, Fortran's overflow and Wyoming's unknown),
    and the numbers of :data:`MISSING_NUMBERS` in any spelling (``-9999``, ``-9999.0``).
    """
    t = str(text).strip()
    if len(t) >= 2 and set(t) == {"*"}:
        return t
    try:
        value = float(t)
    except ValueError:
        return None
    return t if value in MISSING_NUMBERS else None


def mask_missing_markers(fields: pd.DataFrame, keep: tuple[str, ...] = ()
                         ) -> tuple[pd.DataFrame, list[str]]:
    """Blank every missing-marker field of a text table; notes say how many, per column.

    Columns in ``keep`` are left alone (a marker value there may be a real value).
    """
    out, notes = fields.copy(), []
    for col in fields.columns:
        if col in keep:
            continue
        marks = fields[col].map(missing_marker)
        hit = marks.notna()
        if hit.any():
            out.loc[hit, col] = ""
            found = ", ".join(sorted(set(marks[hit])))
            notes.append(f"column {col}: {int(hit.sum())} field(s) hold the missing marker "
                         f"{found}: read as missing")
    return out, notes


def text_lines(text: str) -> list[str]:
    """The lines of ``text`` without terminators; LF, CRLF or CR, numbered as an editor does."""
    return re.split(r"\r\n|\r|\n", text)
