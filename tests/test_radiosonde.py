"""Radiosonde inter-comparison: profile finding, matching, statistics, plots.

The real soundings live in ``../shared/data/soundings`` relative to the project root. When
that folder is absent the tests that need it fail if ``CI`` is set and skip otherwise.
Statistics are computed from the data and checked against what the lag model implies.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from processing.airdata import moist_air_from_rh
from processing.config import reference_aircraft
from processing.ingest.flights import Flight
from processing.pipeline import FlightState
from processing.radiosonde import (
    compare_flight,
    find_profiles,
    geopotential_height_m,
    gps_seconds,
    great_circle_km,
    radiosonde_stage,
    write_plots,
)
from processing.soundings import Sounding, read_sounding
from processing.temperature import LagParameters, forward_response, temperature_stage
from processing.timescale import gps_to_datetime
from tests.shared_data import data_file

BOI_LIST = "wyoming/boi_2010120912_TEXTLIST.html"
BOI_CSV = "wyoming/boi_2010120912_TEXTCSV.csv"
DT = 0.05
PAPER = LagParameters(10.0, 0.0155, 0.369)


def _data(name: str) -> Path:
    """Path of a real sounding file (fails under CI, skips elsewhere, when absent)."""
    return data_file("soundings", name)


# --------------------------------------------------------------------------- profiles


def test_find_profiles_climb_pause_descent():
    """Climb 0 -> 1500 m with a 20 s level-off at 800 m (bridged), level, descent 1500 -> 1100
    (too shallow: 400 m), level, descent 1100 -> 200 m."""
    t = np.arange(0.0, 2000.0, DT)
    h = np.interp(t, [0, 160, 180, 320, 600, 680, 800, 980, 2000],
                  [0, 800, 800, 1500, 1500, 1100, 1100, 200, 200])
    profs = find_profiles(t, h)
    assert [p.kind for p in profs] == ["climb", "descent"]
    climb, descent = profs
    assert climb.depth_m == pytest.approx(1500, abs=60)  # 20 s smoothing rounds the corners
    assert descent.alt_top_m == pytest.approx(1100, abs=30)
    # 5 m/s descent; the 20 s smoothing's ramps at both ends count in the mean (-0.5 m/s)
    assert descent.rate_mean_ms == pytest.approx(-5.0, abs=0.5)
    assert find_profiles(t, h, min_depth_m=2000) == []


def test_geopotential_height_and_distance():
    """Geopotential height is below the geometric height by the gravity deficit: at 45 deg
    normal gravity is 9.80620 m/s^2 at sea level and falls by 3.086e-6 1/s^2 per metre, so
    the 3 km column's mean is 9.80157 against g0 = 9.80665 (1.55 m; 0.05 m: the WGS-84
    formula's higher-order terms); at the equator (9.7803, column mean 9.7757) it is 9.5 m.
    The great circle at the equator is 111.2 km per degree."""
    z = geopotential_height_m(3000.0, 45.0)
    assert 3000.0 - z == pytest.approx(3000 * (1 - 9.80157 / 9.80665), abs=0.05)
    assert 3000.0 - geopotential_height_m(3000.0, 0.0) == pytest.approx(
        3000 * (1 - 9.7757 / 9.80665), abs=0.05)
    assert geopotential_height_m(3014.0, 45.0, geoid_undulation_m=14.0) == pytest.approx(z)
    assert great_circle_km(0.0, 0.0, 0.0, 1.0) == pytest.approx(111.195, abs=0.01)


# --------------------------------------------------------------------------- real sounding


def _descent_from_sounding(source: Sounding, launch_gps_s: float, lat: float, lon: float,
                           top_m=3400.0, bottom_m=1200.0, rate_ms=5.0, seed=0):
    """An aircraft's ADP and GPS streams descending through a real sounding's atmosphere.

    300 s level at ``top_m``, descent at ``rate_ms`` to ``bottom_m``, 120 s level; TAS
    80 m/s; air temperature and pressure from ``source`` at the height; the thermistor is
    the lag model (paper parameters) applied to the recovery temperature, plus 0.01 degC
    white noise and 0.005 degC quantisation.
    """
    rng = np.random.default_rng(seed)
    dur = (top_m - bottom_m) / rate_ms
    t_rel = np.arange(0.0, 300.0 + dur + 120.0, DT)
    h = np.interp(t_rel, [0, 300, 300 + dur, t_rel[-1]], [top_m, top_m, bottom_m, bottom_m])
    lv = source.interpolate(height_m=h)
    p_pa = lv["pressure_hpa"].to_numpy() * 100.0
    air_k = lv["temperature_c"].to_numpy() + 273.15
    rh = np.clip(lv["rh_pct"].to_numpy(), 0.0, 100.0)
    tas = np.full(t_rel.size, 80.0)
    moist = moist_air_from_rh(rh, air_k, p_pa)
    recovery_c = air_k - 273.15 + 0.70 * tas**2 / (2 * moist.cp_j_kg_k)
    therm = forward_response(recovery_c, DT, PAPER) + 0.01 * rng.standard_normal(t_rel.size)
    g = moist.gamma
    m2 = tas**2 / (g * moist.r_j_kg_k * air_k)
    q = p_pa * ((1 + 0.5 * (g - 1) * m2) ** (g / (g - 1)) - 1)
    t = launch_gps_s + t_rel
    adp = pd.DataFrame({"gps_time_s": t, "q_pa": q, "p_alpha_pa": 0.0, "p_beta_pa": 0.0,
                        "static_pa": p_pa, "thermistor_c": np.round(therm / 0.005) * 0.005,
                        "rh_pct": rh, "status": np.ones(t.size, np.uint8)})
    gps = pd.DataFrame({"epoch_gps_time_s": t[::4], "gps_time_s": t[::4], "height_m": h[::4],
                        "lat_deg": lat + 0.0005 * t_rel[::4] / 60, "lon_deg": np.full(
                            t[::4].size, lon)})
    return adp, gps, air_k - 273.15


def boise_descent():
    """The Boise TEXT:LIST sounding, a descent through the TEXT:CSV copy's atmosphere 11 km
    from it (ADP and GPS streams), and the configuration with the paper's housing lag."""
    reference = read_sounding(_data(BOI_LIST))[0]
    source = read_sounding(_data(BOI_CSV))[0]
    launch = gps_seconds(reference.launch_time)
    adp, gps, _ = _descent_from_sounding(source, launch - 900.0, reference.lat_deg + 0.1,
                                         reference.lon_deg)
    cfg = reference_aircraft()
    cfg.temperature.lambda_e, cfg.temperature.alpha_housing = 0.0155, 0.369
    return reference, adp, gps, cfg


def test_real_sounding_descent_bias_before_and_after():
    """The TEXT:LIST Boise sounding as the reference, an aircraft descent built from the
    TEXT:CSV copy of the same ascent with the lag applied.

    Expected bias before correction: the lag behind the warming of the descent,
    -delay x mean dT/dt with delay = 1/lambda_s + alpha/lambda_e = 23.9 s (Eq. 65, ramp).
    Within 25 %: the lag builds up over the first ~65 s of a 440 s descent and the lapse rate
    changes along it (the first-order ramp argument is not exact). After the correction the
    mean bias must fall below 0.1 K and a fifth of the uncorrected one (what remains: the two
    sounding copies differ by rounding and level selection, 0.05 K, and the band limit at
    the sounding's kinks).
    """
    reference, adp, gps, cfg = boise_descent()
    state = FlightState(Flight("boi", [], {"adp": adp, "gps1": gps}), cfg, [reference])
    temperature_stage(state)
    radiosonde_stage(state)
    doc = state.documents["radiosonde"]
    [prof] = doc["profiles"]
    assert prof["kind"] == "descent" and prof["sounding"] == 0
    assert prof["distance_km"] == pytest.approx(11.1, abs=1.0)
    assert abs(prof["time_offset_h"]) < 0.5
    # what the lag implies, from the reference sounding along the descent
    t = np.asarray(prof["series"]["gps_time_s"])
    sonde = np.asarray(prof["series"]["sonde_c"], dtype=float)
    mean_rate = (sonde[-1] - sonde[0]) / (t[-1] - t[0])
    assert mean_rate > 0.02  # descending into warmer air: a cold bias expected
    expected = -PAPER.delay_s * mean_rate
    before, after = prof["before"], prof["after"]
    assert before["mean_bias_c"] < 0
    assert before["mean_bias_c"] == pytest.approx(expected, rel=0.25)
    assert abs(after["mean_bias_c"]) < 0.1
    assert abs(after["mean_bias_c"]) < 0.2 * abs(before["mean_bias_c"])
    assert after["rms_about_mean_c"] < before["rms_about_mean_c"]
    # bins of 50 hPa cover the descent (about 650-880 hPa) and each shows the cold bias
    assert len(prof["bins"]) >= 4
    assert all(b["bias_before_c"] < b["bias_after_c"] for b in prof["bins"] if b["n"] > 200)
    summary = doc["summary"]
    assert summary["descent"]["before"]["mean_bias_c"] == pytest.approx(before["mean_bias_c"])
    assert "climb" not in summary
    json.dumps(doc, allow_nan=False)  # radiosonde.json is strict JSON

    # the geopotential coordinate gives the same picture (heights here are the sounding's
    # own geopotential heights, so only the 0.1 % gravity factor separates them)
    geo = compare_flight(state.products["temperature"], [reference],
                         gps[["gps_time_s", "lat_deg", "lon_deg"]],
                         coordinate="geopotential")
    g = geo["profiles"][0]
    assert g["before"]["mean_bias_c"] == pytest.approx(before["mean_bias_c"], abs=0.1)
    assert abs(g["after"]["mean_bias_c"]) < 0.15


def test_no_match_far_away_or_late_and_sounding_without_time():
    reference = read_sounding(_data(BOI_LIST))[0]
    source = read_sounding(_data(BOI_CSV))[0]
    launch = gps_seconds(reference.launch_time)
    adp, gps, _ = _descent_from_sounding(source, launch + 5 * 3600.0, reference.lat_deg,
                                         reference.lon_deg)
    state = FlightState(Flight("late", [], {"adp": adp, "gps1": gps}), reference_aircraft(),
                        [reference, reference.replace(launch_time=None)])
    temperature_stage(state)
    radiosonde_stage(state)
    assert "radiosonde" not in state.documents
    notes = " ".join(state.report["radiosonde"]["notes"])
    assert "no sounding matched" in notes and "no launch time" in notes
    # each unmatched sounding says why, with the figure: the descent's middle is 5 h after
    # the launch plus half its duration, so "too long before" by 5.0-5.3 h
    why = {u["sounding"]: u["reason"] for u in state.report["radiosonde"]["unmatched"]}
    assert why[1] == "no launch time"
    hours = float(why[0].split("launched ")[1].split(" h")[0])
    assert why[0].startswith("too long before") and 5.0 < hours < 5.3
    assert "(limit 3 h)" in why[0]
    far = reference.replace(lat_deg=reference.lat_deg + 2.0)  # 222 km north
    doc = compare_flight(state.products["temperature"], [far], max_time_h=6.0,
                         navigation=gps[["gps_time_s", "lat_deg", "lon_deg"]])
    assert doc["profiles"] == []
    [far_why] = {u["reason"] for u in doc["unmatched"]}
    # 2 deg of latitude on the 6371 km sphere is 222.4 km; the profile's mean position
    # lies within a few km of the launch site (the same 3 km the match below allows)
    km = float(far_why.split("too far: ")[1].split(" km")[0])
    assert km == pytest.approx(222.0, abs=3.0) and far_why.endswith("(limit 100 km)")
    nowhere = reference.replace(lat_deg=None, lon_deg=None)
    doc = compare_flight(state.products["temperature"], [nowhere], max_time_h=6.0,
                         navigation=gps[["gps_time_s", "lat_deg", "lon_deg"]])
    assert doc["profiles"] and doc["unmatched"] == []
    assert doc["profiles"][0]["match_note"] == (
        "no position (the sounding has none): matched on time alone")
    doc = compare_flight(state.products["temperature"], [far], max_time_h=6.0,
                         max_distance_km=300.0,
                         navigation=gps[["gps_time_s", "lat_deg", "lon_deg"]])
    assert doc["profiles"][0]["distance_km"] == pytest.approx(222.0, abs=3.0)


def test_write_plots(tmp_path):
    reference = read_sounding(_data(BOI_LIST))[0]
    source = read_sounding(_data(BOI_CSV))[0]
    adp, gps, _ = _descent_from_sounding(source, gps_seconds(reference.launch_time) - 900.0,
                                         reference.lat_deg, reference.lon_deg)
    state = FlightState(Flight("plots", [], {"adp": adp, "gps1": gps}), reference_aircraft(),
                        [reference])
    temperature_stage(state)
    radiosonde_stage(state)
    doc = json.loads(json.dumps(state.documents["radiosonde"]))  # plots from the JSON alone
    paths = write_plots(doc, tmp_path / "plots")
    assert [p.name for p in paths] == ["descent_0_temperature.png", "descent_0_bias.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000


# --------------------------------------------------------------------------- simulator


def test_simulated_sonde_descent_end_to_end():
    """make_truth('sonde_descent', 1) through the sensors (paper lag, 0.01 degC noise) and the
    temperature stage, against a sounding drawn from the same atmosphere.

    The simulated flight ends ~90 km from the sonde site and the simulated atmosphere has no
    horizontal gradients, so the distance limit is widened to 300 km. The descent at 5 m/s
    through a 6.5 K/km lapse implies a cold bias of about -23.9 s x 0.032 K/s = -0.8 K before
    correction (25 %, as above; the 3 K inversion adds a warm excursion); after the
    correction |mean| < 0.05 K (moist vs dry c_p: 0.005 K; band limit at the inversion's
    corners) and the RMS about the mean below 0.1 K (the 1 Hz band at the inversion)."""
    from processing.simulation import effects, scenarios, sensors
    from tests.shared_data import adp_table

    truth = scenarios.make_truth("sonde_descent", 1)
    streams = sensors.simulate_sensors(truth, effects.SensorConfig.from_effects({}, 1))
    adp = adp_table(streams, sensors.FRAME_GAP_S)
    tab = truth.table
    nav = pd.DataFrame({"gps_time_s": tab["gps_time_s"], "alt_m": tab["height_m"],
                        "lat_deg": np.degrees(tab["lat_rad"]),
                        "lon_deg": np.degrees(tab["lon_rad"])})
    lat0, lon0, _ = truth.meta["origin"]
    launch = pd.Timestamp(gps_to_datetime(float(tab["gps_time_s"].iloc[0]) + 1800.0))
    profile = truth.atmosphere.sounding_profile()
    sonde = Sounding(station_id="45004", lat_deg=lat0 + 0.03, lon_deg=lon0 + 0.25,
                     launch_time=launch, levels=profile[["pressure_hpa", "height_m",
                                                         "temperature_c", "dewpoint_c",
                                                         "rh_pct"]].copy())
    cfg = reference_aircraft()
    cfg.temperature.lambda_e, cfg.temperature.alpha_housing = 0.0155, 0.369
    state = FlightState(Flight("sim", [], {"adp": adp}), cfg, [sonde])
    state.products["navigation"] = nav
    temperature_stage(state)
    radiosonde_stage(state, max_distance_km=300.0)
    doc = state.documents["radiosonde"]
    kinds = [p["kind"] for p in doc["profiles"]]
    assert kinds == ["climb", "descent"]
    descent = doc["profiles"][1]
    before, after = descent["before"], descent["after"]
    t = np.asarray(descent["series"]["gps_time_s"])
    s = np.asarray(descent["series"]["sonde_c"], dtype=float)
    ok = np.isfinite(s)
    expected = -PAPER.delay_s * (s[ok][-1] - s[ok][0]) / (t[ok][-1] - t[ok][0])
    assert before["mean_bias_c"] == pytest.approx(expected, rel=0.25)
    assert abs(after["mean_bias_c"]) < 0.05
    assert after["rms_about_mean_c"] < 0.1 < before["rms_about_mean_c"]
    climb = doc["profiles"][0]
    assert climb["before"]["mean_bias_c"] > 0.2  # climbing into colder air: warm bias
    assert abs(climb["after"]["mean_bias_c"]) < 0.05


def test_match_sounding_reasons():
    """Each way a sounding can miss, with its figure (BOI 2010-12-09 12Z, 43.57 N)."""
    from processing.radiosonde import match_sounding

    s = read_sounding(_data(BOI_LIST))[0]
    t = gps_seconds(s.launch_time)
    ok = match_sounding(s, t + 1800.0, s.lat_deg, s.lon_deg, 100.0, 3.0)
    assert ok.matched and ok.hours_apart == 0.5 and ok.distance_km == 0.0
    late = match_sounding(s, t - 4 * 3600.0, s.lat_deg, s.lon_deg, 100.0, 3.0)
    assert late.reason == "too long after: launched 4.00 h after (limit 3 h)"
    nowhere = s.replace(lat_deg=None)
    assert match_sounding(nowhere, t, 43.0, -116.0, 100.0, 3.0, require_position=True
                          ).reason == "no position: the sounding has none"
    assert match_sounding(s, t, None, None, 100.0, 3.0).note.startswith(
        "no position (the aircraft has none)")
