"""Product queries: time window, variables, block-averaged rates (circular quantities as
vectors, QC flags OR-ed), schema unification of older files, JSON/CSV/Parquet."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pytest

from processing.provenance import PROCESSING_VERSION
from service.queries import block_average
from tests.service.inproc import add_result, make_inproc

FID = "20300110T020000Z"
T0 = 1_577_000_000.0  # GPS seconds, a whole second
N = 20 * 600


def wind_table() -> pd.DataFrame:
    t = T0 + np.arange(N) / 20.0
    qc = np.zeros(N, np.uint32)
    qc[25] = 4  # one flagged sample in the second block of 1 s
    return pd.DataFrame({"gps_time_s": t, "u_ms": np.arange(N, dtype=float),
                         "v_ms": np.ones(N), "w_ms": np.zeros(N), "tas_ms": np.full(N, 90.0),
                         "alpha_deg": np.zeros(N), "alt_m": np.full(N, 1000.0),
                         "qc_flags": qc.astype(np.int64)})  # an older file: no beta, int64 qc


def navigation_table() -> pd.DataFrame:
    t = T0 + np.arange(N) / 40.0
    heading = np.where(np.arange(N) % 2 == 0, 359.0, 1.0)
    return pd.DataFrame({"gps_time_s": t, "heading_deg": heading, "roll_deg": np.zeros(N)})


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    return store_result(make_inproc(tmp_path_factory.mktemp("queries")),
                        {"wind": wind_table(), "navigation": navigation_table()})


def store_result(api, products: dict[str, pd.DataFrame]):
    """A processed flight ``FID`` in the catalog whose result holds ``products``."""
    add_result(api, FID, "2030-01-10", products, {})
    return api


def get(api, product="wind", **params):
    r = api.client.get(f"/api/v1/flights/{FID}/{product}", params=params,
                       headers=api.headers("reader"))
    assert r.status_code == 200, r.text
    return r


def test_native_rate_parquet_round_trip_with_provenance(api):
    import pyarrow.parquet as pq

    r = get(api, format="parquet")
    table = pq.read_table(io.BytesIO(r.content))
    assert table.schema.metadata[b"flightmet.processing_version"].decode() == PROCESSING_VERSION
    df = table.to_pandas()
    assert len(df) == N and df["beta_deg"].isna().all()  # unified: absent in the old file
    assert str(df["qc_flags"].dtype) == "uint32"


def test_one_hz_block_means_and_flag_or(api):
    df = pd.read_csv(io.StringIO(get(api, rate=1, format="csv").text))
    assert len(df) == 600
    np.testing.assert_allclose(df["u_ms"][:3], [9.5, 29.5, 49.5])
    np.testing.assert_allclose(df["gps_time_s"][:2], [T0 + 0.5, T0 + 1.5])
    assert list(df["qc_flags"][:3]) == [0, 4, 0]


def test_window_and_vars_in_json(api):
    doc = get(api, rate=5, start=T0 + 10, end=T0 + 20, vars="u_ms,qc_flags").json()
    assert doc["rows"] == 50 and doc["rate_hz"] == 5
    assert set(doc["columns"]) == {"gps_time_s", "time", "u_ms", "qc_flags"}
    assert doc["columns"]["time"][0].startswith("20")
    assert doc["provenance"]["processing_version"] == PROCESSING_VERSION


def test_heading_is_averaged_as_a_vector(api):
    doc = get(api, "navigation", rate=1, vars="heading_deg").json()
    h = np.array(doc["columns"]["heading_deg"])
    assert np.all(np.minimum(h, 360 - h) < 1e-6)  # 359 and 1 average to 0, not 180


def test_bad_parameters_are_422(api):
    h = api.headers("reader")
    for params in ({"rate": 7}, {"format": "xml"}, {"vars": "nonsense"},
                   {"start": T0 + 5, "end": T0}, {"start": "nan"}, {"start": "-inf", "end": "inf"},
                   {"end": "1e300"}, {"start": -5}, {"start": "yesterday"},
                   {"start": "2030-13-40T00:00:00Z"}):
        r = api.client.get(f"/api/v1/flights/{FID}/wind", params=params, headers=h)
        assert r.status_code == 422, params
        assert r.json()["error"]["message"]
    r = api.client.get("/api/v1/flights/nope/wind", headers=h)
    assert r.status_code == 404 and "nope" in r.json()["error"]["message"]


def test_times_as_iso_8601_utc_equal_gps_seconds(api):
    """UTC is GPS time minus the 18 leap seconds since the GPS epoch (1980-01-06)."""
    import datetime as dt

    utc = dt.datetime(1980, 1, 6, tzinfo=dt.UTC) + dt.timedelta(seconds=T0 + 10 - 18)
    iso = utc.isoformat()
    a = get(api, "wind", start=T0 + 10, end=T0 + 20).json()
    b = get(api, "wind", start=iso.replace("+00:00", "Z"), end=T0 + 20).json()
    assert a["columns"]["gps_time_s"][0] == T0 + 10
    assert a == b


def test_block_average_keeps_nan_blocks_and_uses_finite_values():
    df = pd.DataFrame({"gps_time_s": T0 + np.arange(40) / 20.0,
                       "x": np.r_[np.full(20, np.nan), np.arange(20.0)]})
    df.loc[21, "x"] = np.nan
    out = block_average(df, 1.0)
    assert np.isnan(out["x"][0])
    assert out["x"][1] == pytest.approx(np.mean(np.delete(np.arange(20.0), 1)))
