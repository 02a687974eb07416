"""Turbulence spectra, the -5/3 slope fit and EDR on synthetic series of known statistics,
and the stage on a simulated turbulent leg (with and without the flex terms)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from processing.config import load_aircraft
from processing.flexure import flex_stage
from processing.ingest.flights import ingest
from processing.navigation.stage import navigation_stage
from processing.pipeline import FlightState
from processing.simulation.run import simulate
from processing.turbulence import (
    C_LONGITUDINAL,
    FIT_BAND_HZ,
    analyse_segment,
    edr,
    slope_fit,
    spectrum,
    turbulence_stage,
    write_plots,
)
from processing.wind_product import wind_stage
from tests.truthnav import truth_wind_at

FS = 20.0
TAS = 90.0
L_M = 300.0


def series_from_psd(psd, n: int, seed: int) -> np.ndarray:
    """A Gaussian series whose one-sided PSD (units^2/Hz) is ``psd(f)``, sampled at FS."""
    rng = np.random.default_rng(seed)
    f = np.fft.rfftfreq(n, 1.0 / FS)
    s = np.zeros_like(f)
    s[1:] = psd(f[1:])
    scale = np.sqrt(s * FS * n / 4.0)
    x = scale * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size))
    return np.fft.irfft(x, n)


def von_karman(eps: float, component: str):
    """One-sided frequency PSD of von Karman turbulence with dissipation ``eps`` (m^2/s^3)
    seen at TAS (Taylor): its inertial range is C eps^(2/3) k^(-5/3) with C = 0.53 for
    the longitudinal and 4/3 of that for the transverse component."""
    a = 1.339 * L_M
    var = C_LONGITUDINAL * eps ** (2 / 3) * np.pi / (2 * L_M) * a ** (5 / 3)

    def psd(f):
        k = 2 * np.pi * f / TAS
        x2 = (a * k) ** 2
        if component == "u":
            e = var * 2 * L_M / np.pi / (1 + x2) ** (5 / 6)
        else:
            e = var * L_M / np.pi * (1 + 8 / 3 * x2) / (1 + x2) ** (11 / 6)
        return e * 2 * np.pi / TAS

    return psd


def test_slope_of_a_synthetic_minus_five_thirds_series():
    """A pure f^(-5/3) series of 1 h gives -5/3 +- 0.05 over the 0.3-3 Hz band.

    The slope of one record is a statistic: over 0.3-3 Hz a record of T seconds holds about
    2.7 T independent periodogram values, which leaves a 1-sigma scatter of about
    0.04 for 10 min and 0.02 for 1 h. One hour makes +-0.05 (2.5 sigma) a test of the
    estimator rather than of the draw."""
    for seed in range(3):
        x = series_from_psd(lambda f: 0.1 * f ** (-5 / 3), int(3600 * FS), seed)
        fit = slope_fit(*spectrum(x, FS), FIT_BAND_HZ)
        assert fit["slope"] == pytest.approx(-5 / 3, abs=0.05), fit


@pytest.mark.parametrize("component, constant", [("u", C_LONGITUDINAL),
                                                 ("w", 4 / 3 * C_LONGITUDINAL)])
def test_edr_of_a_synthetic_von_karman_series(component, constant):
    """EDR = eps^(1/3) of a von Karman series (L = 300 m, eps = 0.01 m^2/s^3, EDR 0.215)
    within 20 %: the 0.3-3 Hz band is 1-2 % off the inertial asymptote for L = 300 m, and
    the scatter of 10 min records is about a per cent."""
    eps = 0.01
    x = series_from_psd(von_karman(eps, component), int(600 * FS), 11)
    got = edr(*spectrum(x, FS), TAS, constant)
    assert got == pytest.approx(eps ** (1 / 3), rel=0.2)


def synthetic_state(eps: float = 0.01, seconds: float = 200.0) -> FlightState:
    n = int(seconds * FS)
    t = 1.4e9 + np.arange(n) / FS
    comps = {c: series_from_psd(von_karman(eps, "w" if c != "along" else "u"), n, s)
             for s, c in enumerate(("along", "cross", "w"))}
    heading = np.radians(30.0)
    u = comps["along"] * np.sin(heading) + comps["cross"] * np.cos(heading)
    v = comps["along"] * np.cos(heading) - comps["cross"] * np.sin(heading)
    state = FlightState(flight=None, config=None)
    state.products["wind"] = pd.DataFrame({
        "gps_time_s": t, "u_ms": u, "v_ms": v, "w_ms": comps["w"],
        "tas_ms": np.full(n, TAS), "alt_m": np.full(n, 400.0),
        "qc_flags": np.full(n, 1 << 6, np.uint32)})
    state.products["navigation"] = pd.DataFrame({
        "gps_time_s": t, "roll_deg": np.zeros(n), "heading_deg": np.full(n, 30.0)})
    return state


def test_stage_on_a_synthetic_level_leg(tmp_path):
    """One 200 s level segment; EDR of w and of the along-track component within 20 % of
    eps^(1/3); without flex in the wind (bit 6 set) there is no w_no_flex; a PNG is made."""
    state = synthetic_state()
    turbulence_stage(state)
    doc = state.documents["turbulence"]
    assert len(doc["segments"]) == 1 and doc["flex_in_wind"] is False
    seg = doc["segments"][0]
    assert seg["duration_s"] > 190
    assert "w_no_flex" not in seg["components"]
    target = 0.01 ** (1 / 3)
    assert seg["components"]["w"]["edr_m23_s"] == pytest.approx(target, rel=0.2)
    assert seg["components"]["along"]["edr_m23_s"] == pytest.approx(target, rel=0.2)
    paths = write_plots(doc, tmp_path)
    assert len(paths) == 1 and paths[0].stat().st_size > 10_000


def test_short_or_unsteady_records_have_no_segment():
    state = synthetic_state(seconds=50.0)
    turbulence_stage(state)
    assert state.documents["turbulence"]["segments"] == []
    state = synthetic_state()
    state.products["navigation"]["roll_deg"] = 20.0
    turbulence_stage(state)
    assert state.documents["turbulence"]["segments"] == []


def test_flex_terms_on_a_simulated_turbulent_leg(tmp_path):
    """On the simulated leg, with the chain's own navigation (no true navigation states),
    the flex-corrected w spectrum loses the 4 Hz bending peak that the rigid-wing w carries,
    so the wide-band (0.1-8 Hz) slope moves towards -5/3 (the paper's -1.576 -> -1.614) by
    more than 0.05. The w EDR with flex is within 5 % of the true wind's. (Without flex it
    is close too: the EDR is fitted below the mode, where the damped bending adds little.)"""
    s = simulate("turbulence_leg", 7, tmp_path, {})
    fid = s["flights"][0]["flight_id"]
    truth = pd.read_parquet(tmp_path / "truth" / fid / "trajectory.parquet")
    state = FlightState(ingest(tmp_path / "drive").flights[0],
                        load_aircraft(tmp_path / "aircraft.toml"))
    navigation_stage(state)
    flex_stage(state)
    wind_stage(state)
    turbulence_stage(state)
    doc = state.documents["turbulence"]
    assert doc["flex_in_wind"] and len(doc["segments"]) >= 1
    seg = max(doc["segments"], key=lambda g: g["duration_s"])
    assert seg["duration_s"] > 200
    c = seg["components"]
    with_flex, without = c["w"]["wide_band"]["slope"], c["w_no_flex"]["wide_band"]["slope"]
    assert abs(with_flex + 5 / 3) < abs(without + 5 / 3)
    assert with_flex - without < -0.05
    t = state.products["wind"]["gps_time_s"].to_numpy()
    t = t[(t >= seg["start_gps_time_s"]) & (t <= seg["end_gps_time_s"])]
    true_w = truth_wind_at(truth, t)[:, 2]
    true_edr = analyse_segment(t, {"w": true_w}, seg["tas_ms"], None)["components"]["w"]
    assert c["w"]["edr_m23_s"] == pytest.approx(true_edr["edr_m23_s"], rel=0.05)
    f = np.asarray(seg["frequency_hz"])
    band = (f > 3.5) & (f < 4.5)
    assert np.mean(np.asarray(seg["psd"]["w_no_flex"])[band]) > \
        3 * np.mean(np.asarray(seg["psd"]["w"])[band])
