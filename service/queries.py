"""Product queries: a time window, some variables, a rate, in JSON, CSV or Parquet.

Rates below the product's own are made by block averaging over whole blocks of ``1/rate``
seconds of GPS time (labelled at the block centre): plain means of the finite values,
circular quantities (headings, directions) averaged as unit vectors, QC bitmasks OR-ed so a
flag raised in any sample of a block stays raised.

Files are read with the current schema of their product (spec/interface.md): a column a
result from an older processing version lacks comes back as nulls, a column whose type
changed is cast, so results of every version read alike.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from processing.timescale import gps_seconds_to_utc
from service.errors import InvalidRequest, NotFound

FORMATS = ("json", "csv", "parquet", "netcdf")
RATES_HZ = (20, 5, 1)
MEDIA = {"json": "application/json", "csv": "text/csv; charset=utf-8",
         "parquet": "application/vnd.apache.parquet", "netcdf": "application/x-netcdf"}
TIME_COLUMNS = ("gps_time_s", "time")

#: The columns of each queryable product, as the interface names them.
PRODUCT_COLUMNS = {
    "wind": ("u_ms", "v_ms", "w_ms", "tas_ms", "alpha_deg", "beta_deg", "alt_m", "qc_flags"),
    "temperature": ("static_temperature_c", "static_temperature_uncorrected_c",
                    "pressure_hpa", "rh_pct", "alt_m", "qc_flags"),
    "navigation": ("lat_deg", "lon_deg", "alt_m", "vn_ms", "ve_ms", "vd_ms", "roll_deg",
                   "pitch_deg", "heading_deg"),
}


def is_circular(name: str) -> bool:
    """Angles that wrap at 360 deg: headings and directions."""
    return name.endswith("_deg") and ("heading" in name or "dir" in name)


def is_flags(name: str) -> bool:
    return name == "qc_flags" or name.endswith("_flags")


def expected_schema(product: str) -> pa.Schema:
    """The current schema of a product's data columns."""
    cols = PRODUCT_COLUMNS.get(product, ())
    return pa.schema([(c, pa.uint32() if is_flags(c) else pa.float64()) for c in cols])


def unify(table: pa.Table, product: str, wanted: list[str] | None) -> pa.Table:
    """``table`` with the product's current columns (nulls where absent, types cast)."""
    target = expected_schema(product)
    for f in target:
        if wanted is not None and f.name not in wanted:
            continue
        if f.name not in table.column_names:
            table = table.append_column(f, pa.nulls(table.num_rows, f.type))
        elif table.schema.field(f.name).type != f.type:
            idx = table.column_names.index(f.name)
            table = table.set_column(idx, f, table.column(f.name).cast(f.type, safe=False))
    return table


def select_columns(file_schema: pa.Schema, product: str, variables: list[str] | None):
    """Columns to read from the file, checking every requested variable exists somewhere."""
    present = [n for n in file_schema.names if n not in TIME_COLUMNS]
    if variables is None:
        return None
    known = set(present) | set(PRODUCT_COLUMNS.get(product, ()))
    unknown = [v for v in variables if v not in known]
    if unknown:
        raise InvalidRequest(f"unknown variable(s) {', '.join(unknown)} for {product}; available: "
                        f"{', '.join(sorted(known))}")
    return [c for c in ("gps_time_s", *variables) if c in file_schema.names]


def read_window(storage, key: str, product: str, start: float | None, end: float | None,
                variables: list[str] | None) -> tuple[pa.Table, dict]:
    """Rows of one product file in ``[start, end)`` GPS seconds, unified; and its metadata."""
    if not storage.exists(key):
        raise NotFound(f"the {product} product file is missing from storage ({key})")
    pf = storage.parquet_file(key)
    schema = pf.schema_arrow
    columns = select_columns(schema, product, variables)
    filters = []
    if start is not None:
        filters.append(("gps_time_s", ">=", float(start)))
    if end is not None:
        filters.append(("gps_time_s", "<", float(end)))
    table = pq.read_table(storage.path(key), filesystem=storage.fs, columns=columns,
                          filters=filters or None)
    table = unify(table, product, variables)
    return table, dict(schema.metadata or {})


def native_rate_hz(t: np.ndarray) -> float:
    if t.size < 2:
        return float("inf")
    return float(1.0 / np.median(np.diff(t)))


def _block_starts(t: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Start index of each block in sorted ``t``, and each block's number."""
    block = np.floor(t * rate + 1e-6).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, block[1:] != block[:-1]])
    return starts, block[starts]


def _block_mean(x: np.ndarray, starts: np.ndarray) -> np.ndarray:
    ok = np.isfinite(x)
    sums = np.add.reduceat(np.where(ok, x, 0.0), starts)
    counts = np.add.reduceat(ok.astype(np.int64), starts)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def _circular_mean_deg(x: np.ndarray, starts: np.ndarray) -> np.ndarray:
    rad = np.deg2rad(x)
    s, c = _block_mean(np.sin(rad), starts), _block_mean(np.cos(rad), starts)
    return np.mod(np.rad2deg(np.arctan2(s, c)), 360.0)


def block_average(df: pd.DataFrame, rate: float) -> pd.DataFrame:
    """``df`` (sorted by gps_time_s) averaged over blocks of ``1/rate`` s (module docstring)."""
    if df.empty:
        return df
    t = df["gps_time_s"].to_numpy(float)
    starts, blocks = _block_starts(t, rate)
    out = {"gps_time_s": (blocks + 0.5) / rate}
    for name in df.columns:
        if name in TIME_COLUMNS:
            continue
        col = df[name]
        if is_flags(name) and pd.api.types.is_integer_dtype(col):
            out[name] = np.bitwise_or.reduceat(col.to_numpy(), starts)
        elif is_flags(name):
            vals = col.fillna(0).to_numpy().astype(np.uint32)
            out[name] = np.bitwise_or.reduceat(vals, starts)
        elif pd.api.types.is_numeric_dtype(col):
            x = col.to_numpy(float, na_value=np.nan)
            out[name] = _circular_mean_deg(x, starts) if is_circular(name) else \
                _block_mean(x, starts)
        else:
            out[name] = col.to_numpy()[starts]
    res = pd.DataFrame(out)
    res.insert(1, "time", pd.to_datetime(gps_seconds_to_utc(res["gps_time_s"].to_numpy()),
                                         utc=True))
    return res


def resample(table: pa.Table, rate: float | None) -> pd.DataFrame:
    """The table as a DataFrame at ``rate`` Hz (unchanged at or above its own rate)."""
    df = table.to_pandas()
    if rate is None or "gps_time_s" not in df or df.empty:
        return df
    if rate >= native_rate_hz(df["gps_time_s"].to_numpy(float)) * 0.999:
        return df
    return block_average(df, rate)


def _json_value(v):
    return None if isinstance(v, float) and not np.isfinite(v) else v


def encode(df: pd.DataFrame, fmt: str, meta: dict, query: dict) -> bytes:
    """The rows in ``fmt``; Parquet keeps the product's provenance metadata."""
    if fmt == "csv":
        return df.to_csv(index=False, date_format="%Y-%m-%dT%H:%M:%S.%fZ").encode()
    if fmt == "netcdf":
        return _netcdf(df, meta, query)
    if fmt == "parquet":
        table = pa.Table.from_pandas(df, preserve_index=False)
        md = {**meta, **(table.schema.metadata or {}),
              b"flightmet.query": json.dumps(query).encode()}
        md.pop(b"pandas", None)
        buf = io.BytesIO()
        pq.write_table(table.replace_schema_metadata(md), buf, compression="zstd")
        return buf.getvalue()
    data = {}
    for name in df.columns:
        col = df[name]
        if pd.api.types.is_datetime64_any_dtype(col):
            data[name] = col.dt.strftime("%Y-%m-%dT%H:%M:%S.%fZ").tolist()
        else:
            data[name] = [_json_value(v) for v in col.tolist()]
    provenance = {k.decode()[len("flightmet."):]: v.decode() for k, v in meta.items()
                  if k.startswith(b"flightmet.") and k != b"flightmet.provenance"}
    doc = {**query, "rows": len(df), "provenance": provenance, "columns": data}
    return json.dumps(doc, allow_nan=False).encode()


def _netcdf(df: pd.DataFrame, meta: dict, query: dict) -> bytes:
    """The rows as CF netCDF (processing.export_netcdf), provenance in global attributes."""
    from processing.export_netcdf import ExportError, dataset_bytes, flight_dataset

    provenance = {k.decode()[len("flightmet."):]: v.decode() for k, v in meta.items()
                  if k.startswith(b"flightmet.")}
    if "provenance" in provenance:
        provenance["provenance"] = json.loads(provenance["provenance"])
    if "time" not in df and "gps_time_s" in df:
        df = df.assign(time=pd.to_datetime(gps_seconds_to_utc(df["gps_time_s"].to_numpy()),
                                           utc=True))
    try:
        ds = flight_dataset(query["flight_id"], {query["product"]: df},
                            {query["product"]: provenance},
                            {"flightmet_query": json.dumps(query)})
    except ExportError as exc:
        raise InvalidRequest(f"format=netcdf: {exc}") from exc
    return dataset_bytes(ds)
