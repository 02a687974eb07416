"""Reader for NCAR/EOL Research Aviation Facility (nimbus) netCDF files.

NCAR-RAF/nimbus conventions: netCDF classic, one ``Time`` dimension (seconds since a
reference given in the units attribute), one variable per measurement with ``units``,
``long_name`` and a ``_FillValue`` of -32767 for missing samples (sometimes also
``missing_value``). Units follow nimbus spelling (``hPa``, ``deg_C``, ``degree_T``).

:func:`read_ncar_raf` returns a DataFrame with SI column names (``_pa``, ``_k``, ``_ms``,
``_deg``); the NCAR name, units and long name of each column are kept in
``df.attrs["columns"]`` and the global attributes in ``df.attrs["global"]``. nimbus's
``Time`` is UTC; ``gps_time_s`` beside it is the same instant on the GPS scale (the chain's
time), converted with the leap seconds of the date.
Units are checked: a variable whose units differ from those expected raises ValueError
rather than being converted wrongly.

Sample rates (nimbus layout): a variable of dimensions ``(Time, spsNN)`` holds NN samples per
record, sample k of record i at ``Time[i] + k / NN`` s (nimbus's sub-second offsets, as its
``nc2asc`` writes them). :func:`read_ncar_raf_rates` gives every rate on its own time axis;
:func:`read_ncar_raf` keeps the 1 Hz table apart from them (it lists them in
``df.attrs["high_rate"]``) unless ``high_rate="mean"`` asks for their 1 s means as columns.
``(Time, sps1)`` is 1 Hz; variables with a further dimension (size distributions,
``Vector64``) are listed in ``df.attrs["skipped"]``.

Flags (``raf_flags``, uint32, :data:`RAF_FLAGS`): nimbus's fill value in a mapped variable,
the ground phase (``WOW_A`` weight on wheels where present, else GPS ground speed below
:data:`GROUND_SPEED_MS` and TAS below :data:`GROUND_TAS_MS`) and the placeholders nimbus
writes on the ground: wind ``WSC = WDC = 0`` (and ``WIC, UIC, VIC = 0``), ``QCXC`` clamped
at its floor :data:`QCXC_FLOOR_HPA` (with the TAS and Mach computed from it), and
``ATTACK = SSLIP = 0``. Placeholders become NaN (``mask_placeholders=False`` keeps the
file's numbers, still flagged); :func:`recompute_wind` skips every flagged sample and says
how many.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.io import netcdf_file

from processing.timescale import unix_to_gps

KELVIN = 273.15
NCAR_FILL_VALUE = -32767.0
#: Ground phase without WOW: GPS ground speed [m/s] and TAS [m/s] below these (a GV taxies
#: at up to 15 m/s and rotates above 60 m/s).
GROUND_SPEED_MS = 15.0
GROUND_TAS_MS = 30.0
#: nimbus clamps the corrected dynamic pressure at this floor [hPa] (0.01 on the ground in
#: nimbus's IDEAS-4 rf02 test output); a QCXC at or below it is not a measurement.
QCXC_FLOOR_HPA = 0.01
#: raf_flags bits
FLAG_FILL, FLAG_GROUND, FLAG_WIND_PLACEHOLDER, FLAG_QC_CLAMPED, FLAG_FLOW_ANGLE_PLACEHOLDER = (
    1, 2, 4, 8, 16)
RAF_FLAGS: dict[int, str] = {
    FLAG_FILL: "fill_value_in_a_mapped_variable",
    FLAG_GROUND: "on_ground",
    FLAG_WIND_PLACEHOLDER: "ncar_wind_is_a_ground_placeholder",
    FLAG_QC_CLAMPED: "dynamic_pressure_clamped_at_floor",
    FLAG_FLOW_ANGLE_PLACEHOLDER: "attack_sideslip_are_ground_placeholders",
}
_WIND_COLUMNS = ("wind_speed_ms", "wind_from_deg", "wind_up_ms", "wind_east_ms",
                 "wind_north_ms")
_QC_DERIVED = ("impact_pressure_pa", "tas_ms", "mach")


def _identity(x):
    return x


def _hpa_to_pa(x):
    return x * 100.0


def _degc_to_k(x):
    return x + KELVIN


# NCAR name -> (column, NCAR units accepted, conversion to SI)
NCAR_RAF_COLUMNS: dict[str, tuple[str, tuple[str, ...], object]] = {
    "ATTACK": ("attack_deg", ("degree",), _identity),
    "SSLIP": ("sideslip_deg", ("degree",), _identity),
    "TASX": ("tas_ms", ("m/s",), _identity),
    "QCXC": ("impact_pressure_pa", ("hPa", "mbar"), _hpa_to_pa),
    "PSXC": ("static_pressure_pa", ("hPa", "mbar"), _hpa_to_pa),
    "ADIFR": ("p_alpha_pa", ("hPa", "mbar"), _hpa_to_pa),
    "BDIFR": ("p_beta_pa", ("hPa", "mbar"), _hpa_to_pa),
    "EWX": ("vapour_pressure_pa", ("hPa", "mbar"), _hpa_to_pa),
    "MACHX": ("mach", ("", "none"), _identity),
    "ATX": ("ambient_temperature_k", ("deg_C",), _degc_to_k),
    "DPXC": ("dew_point_k", ("deg_C",), _degc_to_k),
    "RTH1": ("recovery_temperature_1_k", ("deg_C",), _degc_to_k),
    "RTH2": ("recovery_temperature_2_k", ("deg_C",), _degc_to_k),
    "THDG": ("heading_deg", ("degree_T", "degree"), _identity),
    "ROLL": ("roll_deg", ("degree",), _identity),
    "PITCH": ("pitch_deg", ("degree",), _identity),
    "VNS": ("irs_vn_ms", ("m/s",), _identity),
    "VEW": ("irs_ve_ms", ("m/s",), _identity),
    "VNSC": ("vn_complementary_ms", ("m/s",), _identity),
    "VEWC": ("ve_complementary_ms", ("m/s",), _identity),
    "GGVNS": ("gps_vn_ms", ("m/s",), _identity),
    "GGVEW": ("gps_ve_ms", ("m/s",), _identity),
    "GGVSPD": ("gps_rate_of_climb_ms", ("m/s",), _identity),
    "GGALT": ("gps_alt_m", ("m",), _identity),
    "LATC": ("lat_deg", ("degree_N",), _identity),
    "LONC": ("lon_deg", ("degree_E",), _identity),
    "WSC": ("wind_speed_ms", ("m/s",), _identity),
    "WDC": ("wind_from_deg", ("degree_T", "degree"), _identity),
    "WIC": ("wind_up_ms", ("m/s",), _identity),
    "UIC": ("wind_east_ms", ("m/s",), _identity),
    "VIC": ("wind_north_ms", ("m/s",), _identity),
    "PLWC": ("king_probe_power_w", ("W",), _identity),
    "CONCD": ("cdp_concentration_per_cm3", ("#/cm3",), _identity),
    "WOW_A": ("weight_on_wheels", ("", "none"), _identity),
}


def _text(value) -> object:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else value


def _open(path: str | Path) -> netcdf_file:
    # mmap=False: the arrays must outlive the file handle
    return netcdf_file(str(path), "r", mmap=False)


def list_variables(path: str | Path) -> pd.DataFrame:
    """One row per variable: name, shape, units, long_name, fill value, other attributes."""
    rows = []
    with _open(path) as nc:
        for name, var in nc.variables.items():
            attrs = {k: _text(v) for k, v in var._attributes.items()}
            rows.append({
                "name": name,
                "shape": var.shape,
                "units": attrs.pop("units", ""),
                "long_name": attrs.pop("long_name", ""),
                "fill_value": attrs.pop("_FillValue", None),
                "missing_value": attrs.pop("missing_value", None),
                "attributes": attrs,
            })
    return pd.DataFrame(rows)


def global_attributes(path: str | Path) -> dict[str, object]:
    """The file's global attributes with byte strings decoded."""
    with _open(path) as nc:
        return {k: _text(v) for k, v in nc._attributes.items()}


def _masked(var) -> np.ndarray:
    data = np.array(var.data, dtype=float)
    for key in ("_FillValue", "missing_value"):
        if key in var._attributes:
            data[data == float(var._attributes[key])] = np.nan
    # nimbus writes -32767 even where the attribute is absent
    data[data == NCAR_FILL_VALUE] = np.nan
    return data


def _time_index(var) -> pd.DatetimeIndex:
    units = _text(var._attributes.get("units", ""))
    if not units.startswith("seconds since "):
        raise ValueError(f"Time units {units!r} are not 'seconds since ...'")
    origin = pd.Timestamp(units[len("seconds since "):])
    # nimbus writes "+0000"; a reference without a zone is UTC by RAF convention
    origin = origin.tz_localize("UTC") if origin.tzinfo is None else origin.tz_convert("UTC")
    seconds = np.array(var.data, dtype=float)
    return pd.DatetimeIndex(origin + pd.to_timedelta(seconds, unit="s"), name="time")


def _rate(var) -> int | None:
    """Samples per record of a ``(Time,)`` or ``(Time, spsNN)`` variable, else None."""
    dims = var.dimensions
    if dims == ("Time",):
        return 1
    if len(dims) == 2 and dims[0] == "Time" and dims[1].startswith("sps"):
        return int(var.shape[1])
    return None


def _column(name, var) -> tuple[str, np.ndarray, dict]:
    """(column name, SI values flattened in time order, metadata) of one variable."""
    units = _text(var._attributes.get("units", ""))
    long_name = _text(var._attributes.get("long_name", ""))
    values = _masked(var).reshape(-1)
    column = name
    if name in NCAR_RAF_COLUMNS:
        column, accepted, convert = NCAR_RAF_COLUMNS[name]
        if units not in accepted:
            raise ValueError(f"{name}: units {units!r}, expected one of {accepted}")
        values = convert(values)
    return column, values, {"ncar_name": name, "ncar_units": units, "long_name": long_name}


def gps_seconds_of(index: pd.DatetimeIndex) -> np.ndarray:
    """GPS seconds of nimbus's UTC times (leap seconds of the date, processing.timescale)."""
    unix = (index.tz_convert("UTC").tz_localize(None).as_unit("ns").asi8 / 1e9)
    return unix_to_gps(unix)


def read_ncar_raf_rates(path: str | Path, keep_unmapped: bool = True
                        ) -> dict[int, pd.DataFrame]:
    """Every sample rate of a nimbus file on its own UTC time axis: ``{rate_hz: table}``.

    A rate-NN table has NN rows per record at ``Time + k/NN`` s (module docstring); fill
    values are NaN; ``attrs["columns"]`` as in :func:`read_ncar_raf`. Unmapped variables
    keep their NCAR names unless ``keep_unmapped`` is False.
    """
    out: dict[int, dict] = {}
    meta: dict[int, dict] = {}
    with _open(path) as nc:
        base = _time_index(nc.variables["Time"])
        for name, var in nc.variables.items():
            rate = _rate(var)
            if name == "Time" or rate is None or not (keep_unmapped or name in NCAR_RAF_COLUMNS):
                continue
            column, values, info = _column(name, var)
            out.setdefault(rate, {})[column] = values
            meta.setdefault(rate, {})[column] = info
        glob = {k: _text(v) for k, v in nc._attributes.items()}
    tables = {}
    for rate, cols in sorted(out.items()):
        start_ns = base.tz_convert("UTC").tz_localize(None).as_unit("ns").asi8
        offsets_ns = np.round(np.arange(rate) * 1e9 / rate).astype("int64")
        stamps = (start_ns[:, None] + offsets_ns[None, :]).reshape(-1)
        index = pd.DatetimeIndex(stamps.astype("datetime64[ns]"), name="time").tz_localize("UTC")
        df = pd.DataFrame(cols, index=index)
        df.insert(0, "gps_time_s", gps_seconds_of(index))
        df.attrs["columns"] = meta[rate]
        df.attrs["global"] = glob
        df.attrs["rate_hz"] = rate
        tables[rate] = df
    return tables


def read_ncar_raf(path: str | Path, keep_unmapped: bool = False, high_rate: str = "apart",
                  flag_ground: bool = True, mask_placeholders: bool = True) -> pd.DataFrame:
    """Read a nimbus netCDF file into a 1 Hz DataFrame indexed by UTC time, SI columns.

    Fill values become NaN. Variables not in :data:`NCAR_RAF_COLUMNS` are dropped unless
    ``keep_unmapped``, in which case they keep their NCAR name and units. Variables with a
    sample-rate dimension are kept apart (``high_rate="apart"``: named in
    ``df.attrs["high_rate"]``, read them with :func:`read_ncar_raf_rates`) or added as their
    1 s means (``high_rate="mean"``: block mean of the finite samples of each record).
    ``flag_ground`` adds ``raf_flags`` (module docstring); ``mask_placeholders`` turns the
    flagged ground placeholders into NaN.
    """
    if high_rate not in ("apart", "mean"):
        raise ValueError(f"high_rate must be 'apart' or 'mean', not {high_rate!r}")
    columns: dict[str, np.ndarray] = {}
    meta: dict[str, dict[str, str]] = {}
    apart: dict[str, int] = {}
    skipped: list[str] = []
    with _open(path) as nc:
        index = _time_index(nc.variables["Time"])
        for name, var in nc.variables.items():
            if name == "Time":
                continue
            rate = _rate(var)
            if rate is None:
                skipped.append(f"{name} {var.dimensions}")
                continue
            if name not in NCAR_RAF_COLUMNS and not keep_unmapped:
                continue
            if rate > 1 and high_rate == "apart":
                apart[name] = rate
                continue
            column, values, info = _column(name, var)
            if rate > 1:
                with np.errstate(invalid="ignore"):
                    values = np.nanmean(values.reshape(-1, rate), axis=1)
                info["resampled_from_hz"] = rate
            columns[column] = values
            meta[column] = info
        glob = {k: _text(v) for k, v in nc._attributes.items()}
    df = pd.DataFrame(columns, index=index)
    df.insert(0, "gps_time_s", gps_seconds_of(index))
    df.attrs.update({"columns": meta, "global": glob, "high_rate": apart, "skipped": skipped})
    if flag_ground:
        df = flag_ground_placeholders(df, mask_placeholders)
    return df


def ground_mask(df: pd.DataFrame) -> np.ndarray:
    """True on the ground: weight on wheels where the file has it, else slow and low TAS."""
    if "weight_on_wheels" in df and df["weight_on_wheels"].notna().any():
        return df["weight_on_wheels"].to_numpy() >= 0.5
    speed = np.hypot(df["gps_vn_ms"], df["gps_ve_ms"]) if {"gps_vn_ms", "gps_ve_ms"} <= set(
        df.columns) else pd.Series(np.nan, index=df.index)
    tas = df["tas_ms"] if "tas_ms" in df else pd.Series(np.nan, index=df.index)
    # NaN compares False: without both speed and TAS no sample is taken for ground
    return ((speed < GROUND_SPEED_MS) & (tas < GROUND_TAS_MS)).to_numpy()


def flag_ground_placeholders(df: pd.DataFrame, mask: bool = True) -> pd.DataFrame:
    """``df`` with ``raf_flags`` set (module docstring) and, when ``mask``, placeholders NaN.

    ``attrs["flag_counts"]`` counts the samples of each flag.
    """
    out = df.copy()
    mapped = [c for c, m in out.attrs.get("columns", {}).items()
              if m.get("ncar_name") in NCAR_RAF_COLUMNS and c in out]
    flags = np.zeros(len(out), np.uint32)
    flags[out[mapped].isna().any(axis=1).to_numpy()] |= FLAG_FILL
    ground = ground_mask(out)
    flags[ground] |= FLAG_GROUND

    def zero(cols):
        present = [c for c in cols if c in out]
        return (out[present].fillna(1.0) == 0.0).all(axis=1).to_numpy() if present else \
            np.zeros(len(out), bool)

    wind = ground & zero(("wind_speed_ms", "wind_from_deg"))
    flags[wind] |= FLAG_WIND_PLACEHOLDER
    qc = ground & (out["impact_pressure_pa"].to_numpy() <= QCXC_FLOOR_HPA * 100.0 + 1e-9) \
        if "impact_pressure_pa" in out else np.zeros(len(out), bool)
    flags[qc] |= FLAG_QC_CLAMPED
    angles = ground & zero(("attack_deg", "sideslip_deg"))
    flags[angles] |= FLAG_FLOW_ANGLE_PLACEHOLDER
    if mask:
        for cols, rows in ((_WIND_COLUMNS, wind), (_QC_DERIVED, qc),
                           (("attack_deg", "sideslip_deg"), angles)):
            for c in cols:
                if c in out:
                    out.loc[rows, c] = np.nan
    out["raf_flags"] = flags
    out.attrs["flags"] = {str(k): v for k, v in RAF_FLAGS.items()}
    out.attrs["flag_counts"] = {v: int(np.count_nonzero(flags & k)) for k, v in RAF_FLAGS.items()}
    return out


@dataclass
class RafWind:
    """Wind recomputed from a nimbus file's inputs: NED [m/s], NaN where skipped."""

    wind_ned: np.ndarray
    pieces: tuple
    skipped: dict


def recompute_wind(df: pd.DataFrame, radome_m: float, gps_antenna_m: float,
                   source: str = "complementary", tau_s: float = 120.0,
                   heading_offset_deg: float = 0.0) -> RafWind:
    """The wind of :func:`processing.wind.wind_ned` from a 1 Hz :func:`read_ncar_raf` table.

    Ground speed from ``source``: ``gps`` (GGVNS/GGVEW), ``irs`` (VNS/VEW) or
    ``complementary`` (IRS complementary-filtered to GPS with ``tau_s``); rate of climb from
    GGVSPD moved to the IRS (``gps_antenna_m`` ahead of it, negative behind); radome
    ``radome_m`` ahead of the IRS. Samples flagged on the ground or as placeholders, or with
    a missing input, are skipped: ``skipped`` counts them by reason.
    """
    from processing import airdata as ad
    from processing import wind as wd
    from processing.frames import euler_to_dcm

    need = ["roll_deg", "pitch_deg", "heading_deg", "tas_ms", "attack_deg", "sideslip_deg",
            "gps_rate_of_climb_ms", "gps_vn_ms", "gps_ve_ms", "irs_vn_ms", "irs_ve_ms"]
    missing = [c for c in need if c not in df]
    if missing:
        raise ValueError(f"wind recomputation needs {', '.join(missing)}")
    flags = df["raf_flags"].to_numpy() if "raf_flags" in df else np.zeros(len(df), np.uint32)
    bad_input = df[need].isna().any(axis=1).to_numpy()
    ground = (flags & FLAG_GROUND) != 0
    keep = ~ground & ~bad_input
    skipped = {"total": int((~keep).sum()), "on_ground": int(ground.sum()),
               "missing_input": int((bad_input & ~ground).sum())}
    out = np.full((len(df), 3), np.nan)
    part = df.loc[keep]
    if len(part) < 3:
        return RafWind(out, (), skipped)
    t = (part.index - part.index[0]).total_seconds().to_numpy()
    roll, pitch = np.radians(part.roll_deg.to_numpy()), np.radians(part.pitch_deg.to_numpy())
    heading = np.radians(part.heading_deg.to_numpy() + heading_offset_deg)
    pitch_rate = np.gradient(pitch, t)
    heading_rate = np.gradient(np.unwrap(heading), t)
    c_nb = euler_to_dcm(roll, pitch, heading)
    w_nb = wd.body_rates_from_euler_rates(roll, pitch, 0.0, pitch_rate, heading_rate)
    if source == "gps":
        vn, ve = part.gps_vn_ms.to_numpy(), part.gps_ve_ms.to_numpy()
    elif source == "irs":
        vn, ve = part.irs_vn_ms.to_numpy(), part.irs_ve_ms.to_numpy()
    elif source == "complementary":
        fused = wd.complementary_velocity(part[["irs_vn_ms", "irs_ve_ms"]].to_numpy(),
                                          part[["gps_vn_ms", "gps_ve_ms"]].to_numpy(),
                                          sample_rate_hz=1.0, tau_s=tau_s)
        vn, ve = fused[:, 0], fused[:, 1]
    else:
        raise ValueError(f"source must be gps, irs or complementary, not {source!r}")
    roc = wd.gps_rate_of_climb_at_imu(-part.gps_rate_of_climb_ms.to_numpy(), c_nb, w_nb,
                                      np.array([gps_antenna_m, 0.0, 0.0]))
    v_rel = ad.air_velocity_body(part.tas_ms.to_numpy(), np.radians(part.attack_deg.to_numpy()),
                                 np.radians(part.sideslip_deg.to_numpy()))
    out[keep] = wd.wind_ned(np.stack([vn, ve, -roc], axis=1), c_nb, w_nb,
                            np.array([radome_m, 0.0, 0.0]), v_rel)
    return RafWind(out, (roll, pitch, heading, pitch_rate, heading_rate, vn, ve), skipped)
