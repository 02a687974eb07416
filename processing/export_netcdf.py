"""CF-1.10 / ACDD-1.3 netCDF of a flight's products, the layout NCAR RAF and FAAM files use.

One file per flight (:func:`export_flight`), written through xarray with the netCDF4
(HDF5) backend. Every product keeps its own rate on its own time dimension:
``time_<product>`` (UTC, ``seconds since 1970-01-01 00:00:00 UTC``, leap seconds as in the
product's ``time`` column) with ``gps_time_<product>`` (GPS seconds, the product's
``gps_time_s``) beside it. Variables are ``<product>_<column>`` (``wind_u_ms``); each has
``units`` (UDUNITS), ``long_name``, and ``standard_name`` where CF has one
(:data:`STANDARD_NAMES`). Coordinates: ``lat_<product>``, ``lon_<product>`` (navigation
interpolated linearly in time to the product's samples) and ``alt_<product>`` (the
product's own ``alt_m``, WGS-84 ellipsoidal height), named in each variable's
``coordinates``. Every QC bitmask carries ``flag_masks`` and ``flag_meanings`` from the bit
definitions of its product (:data:`QC_DEFINITIONS`) and ``flag_descriptions``; a flag column
without definitions is an error, never written without its meanings. Global attributes: the
ACDD discovery set, the processing version, configuration and dump hashes and the
provenance JSON of each product (``<product>_provenance``).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import xarray as xr

from processing import __version__
from processing.errors import BadInput
from processing.provenance import read_product_metadata

CONVENTIONS = "CF-1.10, ACDD-1.3"
ENGINE = "netcdf4"

#: column -> CF standard name (only names of the CF standard-name table, version 93)
STANDARD_NAMES: dict[str, str] = {
    "u_ms": "eastward_wind", "v_ms": "northward_wind", "w_ms": "upward_air_velocity",
    "tas_ms": "platform_speed_wrt_air",
    "static_temperature_c": "air_temperature",
    "static_temperature_uncorrected_c": "air_temperature",
    "pressure_hpa": "air_pressure", "rh_pct": "relative_humidity",
    "lat_deg": "latitude", "lon_deg": "longitude", "alt_m": "height_above_reference_ellipsoid",
    "roll_deg": "platform_roll", "pitch_deg": "platform_pitch", "heading_deg": "platform_yaw",
    "roll_rad": "platform_roll", "pitch_rad": "platform_pitch", "heading_rad": "platform_yaw",
}
#: column-name unit suffix -> UDUNITS string (longest suffix first when matching)
UNIT_SUFFIXES: dict[str, str] = {
    "_rads2": "rad s-2", "_rads": "rad s-1", "_ms2": "m s-2", "_ms": "m s-1",
    "_deg": "degree", "_c": "degree_Celsius", "_k": "K", "_hpa": "hPa", "_pa": "Pa",
    "_pct": "percent", "_m": "m", "_s": "s", "_hz": "Hz", "_gkg": "g kg-1", "_w": "W",
    "_rad2": "rad2", "_rad": "rad",
}
#: columns whose names carry no unit suffix, with their units (from the producing module)
_SPECIAL_UNITS = {"lat_deg": "degrees_north", "lon_deg": "degrees_east",
                  "gamma": "rad m-1",  # flexure Eq. 57: dv per metre of d
                  "heading_pitch_slope": "1", "n_sats": "1"}
_LONG_NAMES = {
    "u_ms": "wind towards east", "v_ms": "wind towards north", "w_ms": "wind upwards",
    "tas_ms": "true airspeed", "alpha_deg": "angle of attack at the probe",
    "beta_deg": "sideslip angle at the probe",
    "static_temperature_c": "static air temperature, all corrections",
    "static_temperature_uncorrected_c": "static air temperature, dynamic heating removed, "
                                        "no lag correction",
    "pressure_hpa": "static pressure", "rh_pct": "relative humidity over water",
    "alt_m": "WGS-84 ellipsoidal height", "lat_deg": "latitude", "lon_deg": "longitude",
    "vn_ms": "velocity towards north", "ve_ms": "velocity towards east",
    "vd_ms": "velocity downwards", "roll_deg": "roll angle, positive starboard wing down",
    "pitch_deg": "pitch angle, positive nose up", "heading_deg": "true heading",
}


def qc_definitions() -> dict[str, dict[int, tuple[str, str]]]:
    """product -> {mask: (meaning word, description)} of each product's ``qc_flags``."""
    from processing.temperature.product import QC_BITS as TEMPERATURE_BITS
    from processing.wind_product import QC_BITS as WIND_BITS

    wind = {1 << bit: tuple(s.strip() for s in text.split(":", 1)) if ":" in text
            else (text, text) for bit, text in WIND_BITS.items()}
    temperature = {mask: (name, name.replace("_", " ")) for name, mask in
                   TEMPERATURE_BITS.items()}
    return {"wind": wind, "temperature": temperature}


QC_DEFINITIONS = qc_definitions()


class ExportError(BadInput):
    """A flight folder or product that cannot be written as CF netCDF: says which and why."""


def is_flag_column(name: str) -> bool:
    """QC bitmask columns (``qc_flags`` and ``*_flags``)."""
    return name == "qc_flags" or name.endswith("_flags")


def units_of(column: str) -> str:
    """The UDUNITS string of a column from its unit suffix; raises when it has none."""
    if column in _SPECIAL_UNITS:
        return _SPECIAL_UNITS[column]
    for suffix in sorted(UNIT_SUFFIXES, key=len, reverse=True):
        if column.endswith(suffix):
            return UNIT_SUFFIXES[suffix]
    raise ExportError(f"column {column!r}: no unit suffix flightmet knows, cannot give it "
                      "CF units")


def _flag_attrs(product: str, column: str, values: np.ndarray) -> dict:
    """flag_masks / flag_meanings / flag_descriptions of a bitmask column."""
    defs = QC_DEFINITIONS.get(product) if column == "qc_flags" else None
    if not defs:
        raise ExportError(f"{product}.{column}: a bitmask without bit definitions in "
                          "processing (QC_DEFINITIONS); not written without its meanings")
    masks = sorted(defs)
    unknown = int(np.bitwise_or.reduce(values.astype(np.uint32), initial=0)) & ~sum(masks)
    if unknown:
        raise ExportError(f"{product}.{column}: bits {unknown:#x} set but not defined")
    return {"flag_masks": np.array(masks, dtype=np.uint32),
            "flag_meanings": " ".join(defs[m][0] for m in masks),
            "flag_descriptions": "; ".join(f"{m}: {defs[m][1]}" for m in masks),
            "long_name": f"{product} quality-control bitmask", "units": "1",
            "valid_range": np.array([0, sum(masks)], dtype=np.uint32)}


def _position(navigation: pd.DataFrame | None, t: np.ndarray):
    """(lat, lon) [deg] of navigation interpolated to GPS times ``t``; NaN outside."""
    if navigation is None or not {"lat_deg", "lon_deg"} <= set(navigation.columns):
        return None, None
    nt = navigation["gps_time_s"].to_numpy(float)
    return tuple(np.interp(t, nt, navigation[c].to_numpy(float), left=np.nan, right=np.nan)
                 for c in ("lat_deg", "lon_deg"))


def product_dataset(product: str, table: pd.DataFrame,
                    navigation: pd.DataFrame | None = None) -> xr.Dataset:
    """One product as CF variables on its own time dimension (module docstring).

    ``table`` has ``gps_time_s`` and ``time`` (UTC) and the product's columns;
    ``navigation`` (``gps_time_s, lat_deg, lon_deg``) gives the lat/lon coordinates.
    """
    if "gps_time_s" not in table or "time" not in table:
        raise ExportError(f"{product}: needs gps_time_s and time columns")
    tdim = f"time_{product}"
    t = table["gps_time_s"].to_numpy(float)
    utc = pd.to_datetime(table["time"], utc=True).dt.tz_localize(None).to_numpy()
    coords = {tdim: (tdim, utc, {"standard_name": "time", "long_name": "time (UTC)",
                                 "axis": "T"})}
    if product == "navigation" and {"lat_deg", "lon_deg"} <= set(table.columns):
        lat, lon = table["lat_deg"].to_numpy(float), table["lon_deg"].to_numpy(float)
    else:
        lat, lon = _position(navigation, t)
    if lat is not None:
        coords[f"lat_{product}"] = (tdim, lat, {"standard_name": "latitude",
                                                "units": "degrees_north", "long_name":
                                                "latitude of the sample (from navigation)"})
        coords[f"lon_{product}"] = (tdim, lon, {"standard_name": "longitude",
                                                "units": "degrees_east", "long_name":
                                                "longitude of the sample (from navigation)"})
    if "alt_m" in table:
        coords[f"alt_{product}"] = (tdim, table["alt_m"].to_numpy(float), {
            "standard_name": "height_above_reference_ellipsoid", "units": "m", "axis": "Z",
            "positive": "up", "long_name": "WGS-84 ellipsoidal height of the sample"})
    data = {f"gps_time_{product}": (tdim, t, {
        "long_name": "GPS time: seconds since 1980-01-06T00:00:00Z on the GPS time scale "
                     "(no leap seconds)", "units": "s"})}
    for column in table.columns:
        short = {"alt_m": "alt", "lat_deg": "lat", "lon_deg": "lon"}.get(column)
        if column in ("gps_time_s", "time") or (short and f"{short}_{product}" in coords
                                                 and (short == "alt" or product ==
                                                      "navigation")):
            continue  # times are the dimension; these columns are the coordinates
        values = table[column].to_numpy()
        if values.dtype == bool:
            data[f"{product}_{column}"] = (tdim, values.astype(np.int8), {
                "long_name": column, "flag_values": np.array([0, 1], dtype=np.int8),
                "flag_meanings": f"not_{column} {column}"})
            continue
        if values.dtype == object:  # text states (e.g. an ambiguity resolution state)
            data[f"{product}_{column}"] = (tdim, values.astype(str), {"long_name": column})
            continue
        if is_flag_column(column):
            data[f"{product}_{column}"] = (tdim, values.astype(np.uint32),
                                           _flag_attrs(product, column, values))
            continue
        attrs = {"units": units_of(column), "long_name": _LONG_NAMES.get(column, column)}
        if column in STANDARD_NAMES:
            attrs["standard_name"] = STANDARD_NAMES[column]
        data[f"{product}_{column}"] = (tdim, values if values.dtype.kind in "iu"
                                       else values.astype(float), attrs)
    for name, (_, _, attrs) in data.items():
        attrs["coverage_content_type"] = ("qualityInformation" if "flag_meanings" in attrs
                                          else "auxiliaryInformation" if name.startswith(
                                              "gps_time_") else "physicalMeasurement")
    for _, _, attrs in coords.values():
        attrs["coverage_content_type"] = "coordinate"
    return xr.Dataset(data, coords=coords)


def _global_attributes(flight_id: str, products: dict[str, pd.DataFrame],
                       meta: dict[str, dict], nav: pd.DataFrame | None) -> dict:
    """ACDD discovery attributes and flightmet's provenance.

    Who made the flight (institution, creator, project, license) is the operator's to say:
    pass them as ``attributes`` to :func:`flight_dataset`.
    """
    first = next(iter(meta.values()), {})
    times = pd.concat([pd.to_datetime(p["time"], utc=True) for p in products.values()])
    attrs = {
        "Conventions": CONVENTIONS,
        "title": f"flightmet products of flight {flight_id}",
        "summary": "Wind, temperature and navigation from an AIMMS-20-class airborne "
                   "meteorological measuring system, reprocessed by flightmet "
                   "(Foster & Chan 2012 equations); each product on its own time dimension.",
        "id": flight_id,
        "keywords": "aircraft, wind, air temperature, turbulence, AIMMS-20",
        "featureType": "trajectory",
        "cdm_data_type": "Trajectory",
        "source": "airborne in-situ measurements",
        "processing_level": "reprocessed, quality-controlled",
        "product_version": str(first.get("processing_version", __version__)),
        "flightmet_processing_version": str(first.get("processing_version", __version__)),
        "flightmet_config_hash": str(first.get("config_hash", "")),
        "flightmet_dump_hash": str(first.get("dump_hash", "")),
        "date_created": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "history": f"{dt.datetime.now(dt.UTC):%Y-%m-%dT%H:%M:%SZ} flightmet "
                   f"{__version__} export_netcdf",
        "time_coverage_start": times.min().strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
        "time_coverage_end": times.max().strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
        "time_coverage_duration": f"PT{(times.max() - times.min()).total_seconds():.3f}S",
        "comment": "GPS time (gps_time_*) is the measurement clock; time_* is UTC with the "
                   "leap seconds of processing.timescale. Variables are <product>_<column> "
                   "as in the Parquet products of spec/interface.md.",
        "standard_name_vocabulary": "CF Standard Name Table v93",
        "references": "Foster, J. and Chan, P. W. (2012), AIMMS-20 airborne measurements; "
                      "flightmet spec/interface.md",
    }
    if nav is not None and {"lat_deg", "lon_deg", "alt_m"} <= set(nav.columns):
        for key, col in (("lat", "lat_deg"), ("lon", "lon_deg"), ("vertical", "alt_m")):
            attrs[f"geospatial_{key}_min"] = float(np.nanmin(nav[col]))
            attrs[f"geospatial_{key}_max"] = float(np.nanmax(nav[col]))
        box = [attrs[f"geospatial_{k}"] for k in ("lat_min", "lon_min", "lat_max", "lon_max")]
        attrs["geospatial_bounds"] = (
            f"POLYGON(({box[0]} {box[1]}, {box[2]} {box[1]}, {box[2]} {box[3]}, "
            f"{box[0]} {box[3]}, {box[0]} {box[1]}))")
        attrs.update({"geospatial_bounds_crs": "EPSG:4326",
                      "geospatial_bounds_vertical_crs": "EPSG:4979",
                      "geospatial_lat_units": "degrees_north",
                      "geospatial_lon_units": "degrees_east",
                      "geospatial_vertical_units": "m", "geospatial_vertical_positive": "up"})
    for name, m in meta.items():
        if "provenance" in m:
            attrs[f"{name}_provenance"] = json.dumps(m["provenance"], sort_keys=True)
    return attrs


def flight_dataset(flight_id: str, products: dict[str, pd.DataFrame],
                   meta: dict[str, dict] | None = None,
                   attributes: dict[str, str] | None = None) -> xr.Dataset:
    """All products of a flight in one Dataset, with the global attributes (``attributes``
    added or overriding: institution, creator_name, project, license ...)."""
    if not products:
        raise ExportError(f"flight {flight_id}: no product to export")
    meta = meta or {}
    nav = products.get("navigation")
    parts = [product_dataset(name, table, nav) for name, table in products.items()]
    ds = xr.merge(parts, combine_attrs="drop_conflicts")
    ds.attrs = {**_global_attributes(flight_id, products, meta, nav), **(attributes or {})}
    # one flight is one CF trajectory (CF-1.10 H.4.1, single trajectory)
    ds["trajectory"] = xr.DataArray(str(flight_id), attrs={
        "cf_role": "trajectory_id", "long_name": "flight id"})
    return ds


def _encoding(ds: xr.Dataset) -> dict:
    """Compression; NaN fill for floats; no fill for flags and coordinates."""
    enc = {}
    for name, var in ds.variables.items():
        e: dict = {"zlib": True, "complevel": 4}
        if name.startswith("time_"):
            e = {"units": "seconds since 1970-01-01 00:00:00", "calendar": "standard",
                 "dtype": "float64", "_FillValue": None}
        elif var.dtype.kind in "iuU" or var.dtype == object or name in ds.coords:
            e["_FillValue"] = None
        else:
            e["_FillValue"] = np.nan
        enc[name] = e
    return enc


def write_dataset(ds: xr.Dataset, path: str | Path) -> Path:
    """Write ``ds`` to ``path`` (netCDF4, staged beside it and renamed into place)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    # xarray names the lat/lon/alt coordinates in each variable's ``coordinates``
    ds.to_netcdf(tmp, engine=ENGINE, format="NETCDF4", encoding=_encoding(ds))
    os.replace(tmp, path)
    return path


def dataset_bytes(ds: xr.Dataset) -> bytes:
    """The netCDF4 bytes of ``ds`` (for an HTTP answer)."""
    with tempfile.TemporaryDirectory(prefix="flightmet-nc-") as d:
        path = write_dataset(ds, Path(d) / "out.nc")
        return path.read_bytes()


def read_flight_products(flight_dir: str | Path) -> tuple[str, dict, dict]:
    """(flight id, {product: table}, {product: metadata}) of a ``flightmet process`` folder."""
    folder = Path(flight_dir)
    if not folder.is_dir():
        raise ExportError(f"{folder}: not a flight folder (no such directory)")
    files = sorted(folder.glob("*.parquet"))
    if not files:
        raise ExportError(f"{folder}: no product (*.parquet) in it; give one flight's folder "
                          "as flightmet process writes it")
    report = folder / "report.json"
    flight_id = json.loads(report.read_text()).get("flight_id", folder.name) \
        if report.is_file() else folder.name
    products, meta = {}, {}
    for f in files:
        products[f.stem] = pq.read_table(f).to_pandas()
        meta[f.stem] = read_product_metadata(f)
    return flight_id, products, meta


def export_flight(flight_dir: str | Path, out: str | Path,
                  attributes: dict[str, str] | None = None) -> Path:
    """Write one flight folder's products as a CF netCDF file; returns its path."""
    flight_id, products, meta = read_flight_products(flight_dir)
    return write_dataset(flight_dataset(flight_id, products, meta, attributes), out)


def read_netcdf_products(path: str | Path) -> dict[str, pd.DataFrame]:
    """The products of an exported file back as tables with their Parquet column names."""
    out = {}
    with xr.open_dataset(path, engine=ENGINE) as ds:
        for dim in [d for d in ds.dims if str(d).startswith("time_")]:
            product = str(dim)[len("time_"):]
            table = {"gps_time_s": ds[f"gps_time_{product}"].values,
                     "time": pd.to_datetime(ds[dim].values, utc=True)}
            prefix = f"{product}_"
            for name, var in ds.data_vars.items():
                if var.dims == (dim,) and str(name).startswith(prefix):
                    column = str(name)[len(prefix):]
                    boolean = var.attrs.get("flag_meanings") == f"not_{column} {column}"
                    table[column] = var.values.astype(bool) if boolean else var.values
            for short, column in (("alt", "alt_m"), ("lat", "lat_deg"), ("lon", "lon_deg")):
                if f"{short}_{product}" in ds.coords and (short == "alt"
                                                          or product == "navigation"):
                    table[column] = ds[f"{short}_{product}"].values
            out[product] = pd.DataFrame(table)
    return out
