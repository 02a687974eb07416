"""Provenance of every product: which dump, which configuration, which processing version.

Products are Parquet files whose schema metadata carries ``flightmet.processing_version``,
``flightmet.config_hash``, ``flightmet.dump_hash`` and a JSON ``flightmet.provenance``
(coefficients and their sources). Files are written beside their final name and renamed into
place, so a reader never sees half a file.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from processing import __version__
from processing.timescale import gps_seconds_to_utc

PROCESSING_VERSION = __version__
META_PREFIX = "flightmet."


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def dump_hash(paths) -> str:
    """sha256 identifying an input: of the file, or of a folder's (path, content hash) list."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if len(paths) == 1 and paths[0].is_file():
        return file_sha256(paths[0])
    h = hashlib.sha256()
    for root in sorted(paths):
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file()
                                                     and not p.is_symlink())
        for f in files:
            rel = f.name if f == root else f.relative_to(root).as_posix()
            h.update(f"{rel}\0{file_sha256(f)}\n".encode())
    return h.hexdigest()


def with_time_columns(table: pd.DataFrame) -> pd.DataFrame:
    """Put ``gps_time_s`` first and add ``time`` (UTC, leap seconds applied) after it."""
    out = table.copy()
    if "time" not in out:
        out.insert(out.columns.get_loc("gps_time_s") + 1, "time",
                   pd.to_datetime(gps_seconds_to_utc(out["gps_time_s"].to_numpy()), utc=True))
    return out


def write_product(table: pd.DataFrame, path: Path, meta: dict) -> Path:
    """Write a product Parquet atomically with the provenance in its schema metadata."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrow = pa.Table.from_pandas(table, preserve_index=False)
    md = dict(arrow.schema.metadata or {})
    for k, v in meta.items():
        md[(META_PREFIX + k).encode()] = (v if isinstance(v, str) else
                                          json.dumps(v, default=_json_default)).encode()
    arrow = arrow.replace_schema_metadata(md)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(arrow, tmp, compression="zstd")
    os.replace(tmp, path)
    return path


def read_product_metadata(path: Path) -> dict:
    """The flightmet.* metadata of a product file."""
    md = pq.read_schema(path).metadata or {}
    out = {}
    for k, v in md.items():
        key = k.decode()
        if key.startswith(META_PREFIX):
            text = v.decode()
            try:
                out[key[len(META_PREFIX):]] = json.loads(text)
            except json.JSONDecodeError:
                out[key[len(META_PREFIX):]] = text
    return out


def write_json_atomic(obj, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default))
    os.replace(tmp, path)
    return path


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
