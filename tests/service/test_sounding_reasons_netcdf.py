"""The service's answers for an unmatched sounding (why, with the figures) and the
``format=netcdf`` product query (CF netCDF that reads back to the Parquet rows)."""

from __future__ import annotations

import datetime as dt
import json
import re

import numpy as np
import pandas as pd
import pytest
import xarray as xr

from processing.provenance import PROCESSING_VERSION
from tests.service.inproc import add_result, make_inproc
from tests.shared_data import data_file

FID = "20100910T120000Z"
T0 = 968_155_215.0  # GPS seconds of 2010-09-10 12:00:00 UTC (15 leap seconds)
OUN = ("soundings", "wyoming", "oun_1999050400_TEXTLIST.html")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    api = make_inproc(tmp_path_factory.mktemp("reasons"))
    n = 200
    wind = pd.DataFrame({"gps_time_s": T0 + np.arange(n) / 20.0, "u_ms": np.arange(n, dtype=float),
                         "v_ms": np.ones(n), "w_ms": np.zeros(n), "tas_ms": np.full(n, 60.0),
                         "alpha_deg": np.zeros(n), "beta_deg": np.zeros(n),
                         "alt_m": np.full(n, 800.0), "qc_flags": np.arange(n, dtype=np.uint32) % 4})
    report = {"flight_id": FID, "radiosonde": {
        "profiles": 0, "notes": ["profile 0 (descent, 2010-09-10T12:10:00+00:00): no sounding "
                                 "matched (sounding 0 (x.html): too far: 412.0 km away "
                                 "(limit 100 km))"]}}
    add_result(api, FID, "2010-09-10", {"wind": wind}, {"report": report},
               utc_start=dt.datetime(2010, 9, 10, 12, 0), utc_end=dt.datetime(2010, 9, 10, 13, 0),
               lat_deg=35.18, lon_deg=-97.44)
    return api


def _upload(api, name: str, body: bytes):
    r = api.client.post("/api/v1/soundings", params={"reprocess": "false"},
                        files={"file": (name, body)}, headers=api.headers("uploader"))
    assert r.status_code == 200, r.text
    return r.json()


def test_upload_says_why_a_sounding_matches_no_flight(api):
    page = data_file(*OUN).read_text()
    # the OUN 1999-05-04 00Z sounding, 11 years before the flight: too long before
    out = _upload(api, "oun.html", page.encode())
    [miss] = out["unmatched"]
    hours = float(re.search(r"launched ([\d.]+) h before", miss["reason"]).group(1))
    launch = dt.datetime(1999, 5, 4)
    assert hours == pytest.approx((dt.datetime(2010, 9, 10, 12, 30) - launch).total_seconds()
                                  / 3600.0, abs=0.01)
    assert miss["reason"].endswith("(limit 12 h)")
    # the same page on the flight's date but moved 3 deg north: too far, with how far
    moved = page.replace("990504/0000", "100910/1200").replace("35.18", "38.18")
    [far] = _upload(api, "oun_far.html", moved.encode())["unmatched"]
    km = float(re.search(r"too far: ([\d.]+) km", far["reason"]).group(1))
    assert km == pytest.approx(333.6, abs=0.5)  # 3 deg of latitude on the 6371 km sphere
    # no time at all (the station block's time removed): says so
    [untimed] = _upload(api, "untimed.html", moved.replace(
        "Observation time: 100910/1200", "Observation time: ******").replace(
        "Observations at 00Z 04 May 1999", "Observations").encode())["unmatched"]
    assert untimed["reason"] == "no launch time"
    near = _upload(api, "oun_near.html", page.replace("990504/0000", "100910/1200").encode())
    assert near["unmatched"] == [] and near["matched"][0]["flight_id"] == FID


def test_radiosonde_404_gives_the_chains_reason(api):
    r = api.client.get(f"/api/v1/flights/{FID}/radiosonde", headers=api.headers("reader"))
    assert r.status_code == 404
    assert "too far: 412.0 km away (limit 100 km)" in r.json()["error"]["message"]


def test_product_query_as_netcdf(api, tmp_path):
    r = api.client.get(f"/api/v1/flights/{FID}/wind", params={"format": "netcdf", "rate": 5},
                       headers=api.headers("reader"))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("application/x-netcdf")
    with _open_bytes(r.content, tmp_path) as ds:
        assert ds.attrs["Conventions"] == "CF-1.10, ACDD-1.3"
        assert ds.attrs["flightmet_processing_version"] == PROCESSING_VERSION
        assert json.loads(ds.attrs["flightmet_query"])["rate_hz"] == 5
        # 5 Hz block means of u = 0, 1, 2, ... over 4 samples: 1.5, 5.5, ...
        np.testing.assert_allclose(ds["wind_u_ms"].values[:3], [1.5, 5.5, 9.5])
        # flags OR-ed over the block (0|1|2|3 = 3), with their meanings
        assert int(ds["wind_qc_flags"].values[0]) == 3
        assert "tas_low" in ds["wind_qc_flags"].attrs["flag_meanings"]
        assert ds["wind_u_ms"].attrs["standard_name"] == "eastward_wind"


def _open_bytes(content: bytes, folder):
    path = folder / "answer.nc"
    path.write_bytes(content)
    return xr.open_dataset(path, engine="netcdf4")
