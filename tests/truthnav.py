"""Truth tables of a simulated flight in the shape of the chain's products (for tests)."""

from __future__ import annotations

import numpy as np
import pandas as pd


def navigation_from_truth(truth: pd.DataFrame) -> pd.DataFrame:
    """A navigation product (40 Hz columns) made from the simulator's truth trajectory."""
    return pd.DataFrame({
        "gps_time_s": truth["gps_time_s"],
        "lat_deg": np.degrees(truth["lat_rad"]), "lon_deg": np.degrees(truth["lon_rad"]),
        "alt_m": truth["height_m"],
        "vn_ms": truth["vn_ms"], "ve_ms": truth["ve_ms"], "vd_ms": truth["vd_ms"],
        "roll_deg": np.degrees(truth["roll_rad"]), "pitch_deg": np.degrees(truth["pitch_rad"]),
        "heading_deg": np.degrees(truth["heading_rad"]),
        "p_rads": truth["wnb_x_rads"], "q_rads": truth["wnb_y_rads"],
        "r_rads": truth["wnb_z_rads"],
    })


def truth_wind_at(truth: pd.DataFrame, t: np.ndarray) -> np.ndarray:
    """True wind (u east, v north, w up) at times t."""
    tt = truth["gps_time_s"].to_numpy()
    return np.column_stack([np.interp(t, tt, truth["wind_e_ms"]),
                            np.interp(t, tt, truth["wind_n_ms"]),
                            -np.interp(t, tt, truth["wind_d_ms"])])
