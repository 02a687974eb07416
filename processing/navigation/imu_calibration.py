"""Known IMU errors applied to the raw IMU stream before the filter.

When the configuration gives a value for an IMU effect instead of ``true`` (estimate it) or
``false`` (ignore it), the measurement is corrected with it:

* ``accel_bias = { x_mg, y_mg, z_mg }``: eta of Eq. 25, subtracted (1 mg = 9.80665e-3 m/s^2);
* ``accel_cross_axis = { psi1_mrad, theta1_mrad, psi2_mrad, phi2_mrad, theta3_mrad,
  phi3_mrad }``: the mu matrix of Eq. 26; the measurement is multiplied by (I + mu)^-1;
* ``gyro_bias = { x_dph, y_dph, z_dph }``: the fixed offsets P0, Q0, R0 of Eq. 14;
* ``gyro_cross_axis = { psi1_mrad, theta1_mrad, psi2_mrad, phi2_mrad, theta3_mrad,
  phi3_mrad }``: the angles of Eq. 14 (same layout as mu), removed by the inverse matrix.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from processing import frames

MG_MS2 = 9.80665e-3
ACCEL_AXES = ("x_mg", "y_mg", "z_mg")
GYRO_AXES = ("x_dph", "y_dph", "z_dph")
#: The six cross-axis angles, in the layout shared by Eq. 14 (gyros) and Eq. 26 (mu).
CROSS_AXIS = ("psi1_mrad", "theta1_mrad", "psi2_mrad", "phi2_mrad", "theta3_mrad",
              "phi3_mrad")


def cross_axis_matrix(v: dict) -> np.ndarray:
    """The cross-axis matrix (``frames.cross_axis_matrix``) of a known-value table in mrad."""
    return frames.cross_axis_matrix([float(v.get(k, 0.0)) * 1e-3 for k in CROSS_AXIS])


def apply_known_imu_errors(imu: pd.DataFrame, config) -> pd.DataFrame:
    """A corrected copy of the IMU stream (columns p_dps..az_ms2), or the same table."""
    known = {e: config.known(e) for e in ("accel_bias", "accel_cross_axis", "gyro_bias",
                                          "gyro_cross_axis")}
    if not any(known.values()):
        return imu
    out = imu.copy()
    acc = out[["ax_ms2", "ay_ms2", "az_ms2"]].to_numpy()
    gyr = out[["p_dps", "q_dps", "r_dps"]].to_numpy()
    if known["accel_bias"]:
        eta = np.array([float(known["accel_bias"].get(k, 0.0)) for k in ACCEL_AXES])
        acc = acc - eta * MG_MS2
    if known["accel_cross_axis"]:
        acc = acc @ np.linalg.inv(np.eye(3) + cross_axis_matrix(known["accel_cross_axis"])).T
    if known["gyro_bias"]:
        bias = np.array([float(known["gyro_bias"].get(k, 0.0)) for k in GYRO_AXES])
        gyr = gyr - bias / 3600.0
    if known["gyro_cross_axis"]:
        gyr = gyr @ np.linalg.inv(np.eye(3) + cross_axis_matrix(known["gyro_cross_axis"])).T
    out[["ax_ms2", "ay_ms2", "az_ms2"]] = acc
    out[["p_dps", "q_dps", "r_dps"]] = gyr
    return out
