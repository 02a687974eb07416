"""The truth tables the simulator produces, and the sensor streams built from them.

The simulator works in three steps (design brief, "The simulator"):

1. ``trajectory`` + ``atmosphere`` make a :class:`Truth`: the aircraft's true motion at the
   IMU and the true air it flies through, sampled uniformly at ``Truth.rate_hz``.
2. ``sensors`` turns a Truth into physical sensor streams (one table per CAN message,
   physical units, the columns named as the DBC's signals) with every effect of
   ``spec/interface.md`` switchable.
3. ``bus_writer`` puts the streams on the bus: logger clock, dropped frames, encoding with
   the DBC, BLF and TXT files on a drive.

Nothing in ``processing`` outside ``simulation`` reads a Truth, except tests and the
reports of true error.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd

#: Columns of ``Truth.table`` (all float64, SI units as named; frames per ``processing.frames``).
TRUTH_COLUMNS: dict[str, str] = {
    "gps_time_s": "GPS seconds since 1980-01-06 (true time)",
    "lat_rad": "geodetic latitude of the IMU",
    "lon_rad": "longitude of the IMU",
    "height_m": "height of the IMU above the WGS-84 ellipsoid",
    "vn_ms": "IMU velocity relative to the earth, north",
    "ve_ms": "IMU velocity, east",
    "vd_ms": "IMU velocity, down",
    "an_ms2": "d(v_n)/dt north (rate of change of the NED velocity components)",
    "ae_ms2": "d(v_n)/dt east",
    "ad_ms2": "d(v_n)/dt down",
    "roll_rad": "Euler 3-2-1 roll",
    "pitch_rad": "Euler 3-2-1 pitch",
    "heading_rad": "Euler 3-2-1 true heading, [0, 2 pi)",
    "wnb_x_rads": "body rate relative to NED, w_nb in body axes, x",
    "wnb_y_rads": "w_nb body y",
    "wnb_z_rads": "w_nb body z",
    "p_rads": "what a perfect gyro senses, w_ib in body axes, x (includes earth + transport rate)",
    "q_rads": "w_ib body y",
    "r_rads": "w_ib body z",
    "wdot_x_rads2": "d(w_nb)/dt in body axes, x (angular acceleration for lever arms)",
    "wdot_y_rads2": "d(w_nb)/dt body y",
    "wdot_z_rads2": "d(w_nb)/dt body z",
    "fx_ms2": "specific force at the IMU in body axes, x (perfect accelerometer)",
    "fy_ms2": "specific force body y",
    "fz_ms2": "specific force body z (about -g when level)",
    "wind_n_ms": "true wind at the aircraft (air velocity over the earth), north",
    "wind_e_ms": "true wind, east",
    "wind_d_ms": "true wind, down (positive = downdraft)",
    "static_pressure_pa": "true static pressure at the aircraft",
    "static_temperature_k": "true static air temperature at the aircraft",
    "rh_pct": "true relative humidity (over water) at the aircraft",
    "tas_ms": "true airspeed of the IMU (rigid body, no lever arm)",
    "alpha_rad": "angle of attack of the IMU's air-relative velocity (positive: air from below)",
    "beta_rad": "sideslip angle (positive: air from starboard)",
    "flex_d_m": "wing-tip displacement along the wing-plane normal n (Eq. 44), positive up",
    "flex_ddot_ms": "d(flex_d)/dt",
    "flex_dddot_ms2": "d2(flex_d)/dt2",
    "phase": "manoeuvre code, see MANOEUVRES",
}

#: Values of the ``phase`` column.
MANOEUVRES: dict[int, str] = {
    0: "ground",
    1: "takeoff",
    2: "climb",
    3: "level",
    4: "sideslip",
    5: "orbit",
    6: "speed_change",
    7: "descent",
    8: "landing",
    9: "turn",
}


@dataclass
class Truth:
    """True state of one simulated flight.

    ``table`` has the :data:`TRUTH_COLUMNS`; ``bank_class_deg`` marks each orbit sample
    with its nominal bank (15, 30, 45, negative for left turns; 0 elsewhere) so validation
    can split errors per bank class.  ``atmosphere`` is the atmosphere object the flight
    flew through (used to draw the radiosonde from the same air).
    """

    table: pd.DataFrame
    rate_hz: float
    scenario: str
    seed: int
    atmosphere: object = None
    meta: dict = field(default_factory=dict)
