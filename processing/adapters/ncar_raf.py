"""Reader for NCAR/EOL Research Aviation Facility (nimbus) netCDF files.

NCAR-RAF/nimbus conventions: netCDF classic, one ``Time`` dimension (seconds since a
reference given in the units attribute), one variable per measurement with ``units``,
``long_name`` and a ``_FillValue`` of -32767 for missing samples (sometimes also
``missing_value``). Units follow nimbus spelling (``hPa``, ``deg_C``, ``degree_T``).

:func:`read_ncar_raf` returns a DataFrame with SI column names (``_pa``, ``_k``, ``_ms``,
``_deg``); the NCAR name, units and long name of each column are kept in
``df.attrs["columns"]`` and the global attributes in ``df.attrs["global"]``.
Units are checked: a variable whose units differ from those expected raises ValueError
rather than being converted wrongly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from scipy.io import netcdf_file

KELVIN = 273.15
NCAR_FILL_VALUE = -32767.0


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


def read_ncar_raf(path: str | Path, keep_unmapped: bool = False) -> pd.DataFrame:
    """Read a nimbus netCDF file into a DataFrame indexed by UTC time, SI columns.

    Fill values become NaN. Variables not in :data:`NCAR_RAF_COLUMNS` are dropped unless
    ``keep_unmapped``, in which case they keep their NCAR name and units.
    """
    columns: dict[str, np.ndarray] = {}
    meta: dict[str, dict[str, str]] = {}
    with _open(path) as nc:
        index = _time_index(nc.variables["Time"])
        for name, var in nc.variables.items():
            if name == "Time" or var.dimensions != ("Time",):
                continue
            units = _text(var._attributes.get("units", ""))
            long_name = _text(var._attributes.get("long_name", ""))
            if name in NCAR_RAF_COLUMNS:
                column, accepted, convert = NCAR_RAF_COLUMNS[name]
                if units not in accepted:
                    raise ValueError(f"{name}: units {units!r}, expected one of {accepted}")
                columns[column] = convert(_masked(var))
            elif keep_unmapped:
                column = name
                columns[column] = _masked(var)
            else:
                continue
            meta[column] = {"ncar_name": name, "ncar_units": units, "long_name": long_name}
        glob = {k: _text(v) for k, v in nc._attributes.items()}
    df = pd.DataFrame(columns, index=index)
    df.attrs["columns"] = meta
    df.attrs["global"] = glob
    return df
