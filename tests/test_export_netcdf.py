"""CF netCDF export: round trip of every variable, every QC meaning, CF-1.10 checked.

The flight folder is written here the way ``flightmet process`` writes one (Parquet
products with provenance metadata, report.json), with 20 Hz wind and temperature, 40 Hz
navigation and 1 Hz attitude fixes (booleans, counts, text) over 30 s, and every QC bit of
both products set on some sample. Values compare
exactly (float64 and uint32 are stored as such); times to 1 us (datetime64 via float64
seconds since 1970 resolves 0.24 us at 1.8e9 s).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import xarray as xr

from processing.export_netcdf import (
    QC_DEFINITIONS,
    ExportError,
    export_flight,
    read_netcdf_products,
)
from processing.provenance import with_time_columns, write_json_atomic, write_product
from processing.temperature.product import QC_BITS as TEMPERATURE_BITS
from processing.wind_product import QC_BITS as WIND_BITS

T0 = 1_430_000_000.0  # GPS seconds, 2025-05-01
FLIGHT = "20250501T000000Z"
META = {"processing_version": "9.9.9", "config_hash": "c" * 64, "dump_hash": "d" * 64,
        "provenance": {"probe": {"a0": 0.1, "source": "calibration flight"}}}


def _tables(rng) -> dict[str, pd.DataFrame]:
    t20, t40 = T0 + np.arange(600) / 20.0, T0 + np.arange(1200) / 40.0
    nav = pd.DataFrame({"gps_time_s": t40, "lat_deg": 22.3 + 1e-5 * np.arange(1200),
                        "lon_deg": 114.1 + 2e-5 * np.arange(1200),
                        "alt_m": 500.0 + 0.1 * np.arange(1200), "vn_ms": rng.normal(50, 1, 1200),
                        "ve_ms": rng.normal(20, 1, 1200), "vd_ms": rng.normal(0, 0.1, 1200),
                        "roll_deg": rng.normal(0, 2, 1200), "pitch_deg": rng.normal(3, 1, 1200),
                        "heading_deg": rng.uniform(0, 360, 1200), "gps_lag_s": np.full(1200, 0.07)})
    wind_flags = np.zeros(600, np.uint32)
    wind_flags[: len(WIND_BITS)] = [1 << b for b in sorted(WIND_BITS)]
    temp_flags = np.zeros(600, np.uint32)
    temp_flags[: len(TEMPERATURE_BITS)] = sorted(TEMPERATURE_BITS.values())
    wind = pd.DataFrame({"gps_time_s": t20, "u_ms": rng.normal(5, 2, 600),
                         "v_ms": rng.normal(-3, 2, 600), "w_ms": rng.normal(0, 0.5, 600),
                         "tas_ms": rng.normal(60, 1, 600), "alpha_deg": rng.normal(2, 1, 600),
                         "beta_deg": rng.normal(0, 1, 600), "alt_m": 500.0 + np.arange(600) * 0.2,
                         "qc_flags": wind_flags})
    wind.loc[17, "u_ms"] = np.nan  # a missing value stays missing
    temp = pd.DataFrame({"gps_time_s": t20, "static_temperature_c": rng.normal(15, 1, 600),
                         "static_temperature_uncorrected_c": rng.normal(15, 1, 600),
                         "pressure_hpa": rng.normal(950, 1, 600),
                         "rh_pct": rng.uniform(40, 90, 600),
                         "alt_m": 500.0 + np.arange(600) * 0.2, "qc_flags": temp_flags})
    t1 = T0 + np.arange(30.0)  # filter 2's attitude fixes: booleans, counts and text too
    fix = pd.DataFrame({"gps_time_s": t1, "roll_rad": rng.normal(0, 0.05, 30),
                        "heading_rad": rng.uniform(0, 6, 30), "valid": np.arange(30) % 3 > 0,
                        "n_sats": np.arange(30) % 9, "ambiguity_state": np.where(
                            np.arange(30) < 10, "float", "fixed")})
    return {"navigation": nav, "wind": wind, "temperature": temp, "attitude_fix": fix}


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    folder = tmp_path_factory.mktemp("out") / FLIGHT
    tables = {k: with_time_columns(v) for k, v in _tables(np.random.default_rng(4)).items()}
    for name, table in tables.items():
        write_product(table, folder / f"{name}.parquet", {**META, "product": name})
    write_json_atomic({"flight_id": FLIGHT}, folder / "report.json")
    out = export_flight(folder, folder.parent / "flight.nc", {"institution": "test operator"})
    return folder, tables, out


def test_round_trip_every_variable_equal(flight):
    _, tables, out = flight
    back = read_netcdf_products(out)
    assert set(back) == set(tables)
    for name, table in tables.items():
        got = back[name]
        assert set(got.columns) == set(table.columns), name
        for col in table.columns:
            if col == "time":
                step = (got[col] - table[col]).abs().max()
                assert step < pd.Timedelta(microseconds=1), name
            else:
                np.testing.assert_array_equal(got[col].to_numpy(), table[col].to_numpy(),
                                              err_msg=f"{name}.{col}")
                assert got[col].dtype == table[col].dtype, f"{name}.{col}"


def test_every_qc_meaning_present(flight):
    _, _, out = flight
    with xr.open_dataset(out, decode_cf=False) as ds:
        for product, defs in (("wind", WIND_BITS), ("temperature", TEMPERATURE_BITS)):
            var = ds[f"{product}_qc_flags"]
            masks = [int(m) for m in var.attrs["flag_masks"]]
            meanings = var.attrs["flag_meanings"].split()
            expected = ({1 << b: t.split(":")[0] for b, t in defs.items()} if product == "wind"
                        else {m: n for n, m in defs.items()})
            assert dict(zip(masks, meanings, strict=True)) == expected
            assert len(set(meanings)) == len(meanings)
            assert set(QC_DEFINITIONS[product]) == set(expected)


def test_cf_attributes_and_provenance(flight):
    _, _, out = flight
    with xr.open_dataset(out) as ds:
        assert ds.attrs["Conventions"] == "CF-1.10, ACDD-1.3"
        assert ds.attrs["flightmet_processing_version"] == "9.9.9"
        assert ds.attrs["flightmet_config_hash"] == "c" * 64
        assert json.loads(ds.attrs["wind_provenance"]) == META["provenance"]
        assert ds.attrs["institution"] == "test operator"
        assert ds["wind_u_ms"].attrs["standard_name"] == "eastward_wind"
        assert ds["wind_u_ms"].attrs["units"] == "m s-1"
        assert ds["wind_w_ms"].attrs["standard_name"] == "upward_air_velocity"
        assert ds["temperature_static_temperature_c"].attrs["units"] == "degree_Celsius"
        assert ds["navigation_heading_deg"].attrs["standard_name"] == "platform_yaw"
        assert ds["wind_u_ms"].encoding["coordinates"].split() == [
            "alt_wind", "lat_wind", "lon_wind"]
        assert ds["alt_wind"].attrs["standard_name"] == "height_above_reference_ellipsoid"
        # lat/lon of the wind samples: navigation interpolated in time (linear here: exact)
        np.testing.assert_allclose(ds["lat_wind"].values[:3], 22.3 + 1e-5 * np.array([0, 2, 4]),
                                   atol=1e-12)


def test_cf_checker_finds_no_error(flight):
    """The IOOS compliance checker's CF-1.10 suite (offline, its packaged name table v93)."""
    pytest.importorskip("compliance_checker")
    from compliance_checker.cf.cf_1_10 import CF1_10Check
    from compliance_checker.runner import CheckSuite, ComplianceChecker

    _, _, out = flight
    CheckSuite.checkers["cf:1.10"] = CF1_10Check  # only the CF suite (loading all takes 5 s)
    report = out.parent / "cf.json"
    passed, errors = ComplianceChecker.run_checker(str(out), ["cf:1.10"], verbose=0,
                                                   criteria="strict", output_filename=str(report),
                                                   output_format="json")
    doc = json.loads(report.read_text())["cf:1.10"]
    high = [m for m in doc.get("high_priorities", []) if m.get("msgs")]
    medium = [m for m in doc.get("medium_priorities", []) if m.get("msgs")]
    assert not errors and passed, (high, medium)
    assert not high and not medium, (high, medium)


def test_flag_column_without_definitions_is_refused(tmp_path, flight):
    folder, tables, _ = flight
    other = tmp_path / FLIGHT
    write_product(tables["navigation"].assign(qc_flags=np.uint32(1)),
                  other / "navigation.parquet", META)
    with pytest.raises(ExportError, match="navigation.qc_flags: a bitmask without bit"):
        export_flight(other, tmp_path / "x.nc")
    with pytest.raises(ExportError, match="no product"):
        export_flight(tmp_path, tmp_path / "y.nc")


def test_cli_export(flight, tmp_path):
    from service.cli import main

    folder, _, _ = flight
    assert main(["export", str(folder), "--format", "netcdf", "--out",
                 str(tmp_path / "f.nc")]) == 0
    with xr.open_dataset(tmp_path / "f.nc") as ds:
        assert ds.attrs["id"] == FLIGHT and "time_wind" in ds.dims
    assert main(["export", str(tmp_path / "missing"), "--out", str(tmp_path / "g.nc")]) == 2
