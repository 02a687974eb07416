"""The store through fsspec: a non-local filesystem (memory://) behaves like the local one."""

from __future__ import annotations

import pandas as pd
import pytest

from processing.provenance import write_product
from service import queries
from service.storage import Storage, result_key, safe_filename


@pytest.mark.parametrize("kind", ["local", "memory"])
def test_publish_fetch_and_read_a_result(tmp_path, kind):
    url = (tmp_path / "store").as_uri() if kind == "local" else f"memory://fm-{tmp_path.name}"
    store = Storage(url)
    folder = tmp_path / "out"
    t = pd.DataFrame({"gps_time_s": 1e9 + pd.RangeIndex(100) / 20.0, "u_ms": 1.0})
    write_product(t, folder / "wind.parquet", {"processing_version": "x"})
    (folder / "report.json").write_text('{"a": 1}')
    key = result_key("0.1.0", "c" * 64, "20300110T020000Z", "job-a1")
    store.publish_dir(folder, key)
    assert store.exists(f"{key}/wind.parquet") and store.read_bytes(f"{key}/report.json")
    table, meta = queries.read_window(store, f"{key}/wind.parquet", "wind", 1e9 + 1, 1e9 + 2,
                                      ["u_ms"])
    assert table.num_rows == 20 and meta[b"flightmet.processing_version"] == b"x"
    assert store.list(key.rsplit("/", 1)[0]) == ["job-a1"]
    store.remove(key)
    assert not store.exists(key)


def test_safe_filename():
    assert safe_filename("../../etc/pass wd") == "pass_wd"
    assert safe_filename("C:\\x\\05010201.BLF") == "05010201.BLF"
    assert safe_filename("...") == "upload.bin" and safe_filename(None) == "upload.bin"
