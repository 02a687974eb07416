"""The whole chain (`flightmet process`) against the simulator's truth on a short flight."""

from __future__ import annotations

import numpy as np
import pandas as pd

from processing.pipeline import process
from processing.simulation.run import simulate


def test_wind_heading_and_temperature_from_the_whole_chain(tmp_path):
    """Every effect present and declared, 5-minute flight with a 30 deg orbit.

    Tolerances: in level flight and the orbit, horizontal wind 0.10 m/s RMS and vertical
    0.15 m/s (wider than on the calibration flight: in 5 minutes the accelerometer's x bias
    and the pitch are not yet separated, and a 0.05 deg pitch error is 0.07 m/s),
    heading 0.05 deg (the issue's target, met through filter 2), static temperature
    0.05 degC in level flight (the issue's target).
    """
    s = simulate("short", 31, tmp_path)
    fid = s["flights"][0]["flight_id"]
    out = process(tmp_path / "drive", tmp_path / "out", aircraft=tmp_path / "aircraft.toml")[0]
    truth = pd.read_parquet(tmp_path / "truth" / fid / "trajectory.parquet")
    tt = truth["gps_time_s"].to_numpy()
    wind = pd.read_parquet(out.folder / "wind.parquet")
    good = (wind["qc_flags"].to_numpy() & 0b111111) == 0
    t = wind["gps_time_s"].to_numpy()[good]
    phase = np.rint(np.interp(t, tt, truth["phase"].to_numpy()))
    air = np.isin(phase, (3, 5)) & (t > t[0] + 60.0)  # level and orbit, after the climb-out
    eu = wind["u_ms"].to_numpy()[good] - np.interp(t, tt, truth["wind_e_ms"])
    ev = wind["v_ms"].to_numpy()[good] - np.interp(t, tt, truth["wind_n_ms"])
    ew = wind["w_ms"].to_numpy()[good] + np.interp(t, tt, truth["wind_d_ms"])
    assert np.sqrt(np.mean((eu**2 + ev**2)[air])) < 0.10
    assert np.sqrt(np.mean(ew[air] ** 2)) < 0.15
    nav = pd.read_parquet(out.folder / "navigation.parquet")
    tn = nav["gps_time_s"].to_numpy()
    settled = tn > tn[0] + 60.0
    h = np.degrees(np.unwrap(truth["heading_rad"].to_numpy()))
    dh = (nav["heading_deg"].to_numpy() - np.interp(tn, tt, h) + 180.0) % 360.0 - 180.0
    assert np.sqrt(np.mean(dh[settled] ** 2)) < 0.05
    temp = pd.read_parquet(out.folder / "temperature.parquet")
    tt_c = temp["gps_time_s"].to_numpy()
    level = np.rint(np.interp(tt_c, tt, truth["phase"].to_numpy())) == 3
    ok = level & ((temp["qc_flags"].to_numpy() & 0b11111) == 0)
    et = temp["static_temperature_c"].to_numpy() - (
        np.interp(tt_c, tt, truth["static_temperature_k"].to_numpy()) - 273.15)
    assert np.sqrt(np.mean(et[ok] ** 2)) < 0.05
