"""Model mismatch: per-seed draws of the processes the filters model, from plausible ranges.

A simulator and a processor written side by side share their noise models unless something
keeps them apart. With mismatch on (``flightmet simulate --mismatch``, ``simulate(...,
mismatch=True)``) each seed draws, independently of every other draw of the simulator:

* the GPS velocity lag process: Gauss-Markov wander with a drawn correlation time and size,
  plus steps at drawn times (a receiver changing its solution's filtering), clipped to the
  effect's range (filter 1 models a random walk);
* the GPS velocity error: white plus a drawn fraction of first-order Gauss-Markov noise with a
  drawn correlation time, at a drawn level (filter 1 takes the receiver's reported speed
  accuracy as white);
* the GPS position error: drawn correlation time, level and common part of the two boards
  (filter 1 declares its own correlation time and takes the reported accuracy);
* the probe pressure noise: white plus a drawn coloured fraction and correlation time, at a
  drawn level;
* the IMU angle and velocity random walk levels;
* the turbulence intensity (a factor on the boundary-layer and free-troposphere sigma) and
  the integral length;
* a slowly varying mesoscale vertical motion of a few cm/s (three sinusoids in time);
* the declared configuration with realistic errors of what a user measures: positions of the
  antennas and the probe head (centimetres), the flow-angle calibration and the probe
  accelerometer's mounting roll (hundredths to tenths of a degree), the thermistor and housing
  constants and the recovery factor (a few per cent).

The ranges are those of the equipment class, argued at each field; the draws are recorded in
the truth's ``meta.json`` (``mismatch``) so a report of true error can say what it ran on.
"""

from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass

import numpy as np


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(b"mismatch")])


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


@dataclass(frozen=True)
class Mismatch:
    """One seed's draw (units in the names; fractions are of variance)."""

    seed: int
    #: lag wander: correlation time 15-300 s (log-uniform), std 5-30 % of the mean lag
    gps_lag_tau_s: float
    gps_lag_sigma_fraction: float
    #: lag steps: 0-6 per hour, each +-5-15 ms
    gps_lag_steps_per_h: float
    gps_lag_step_s: float
    #: GPS velocity error: 20-80 % coloured, tau 0.3-5 s, level x0.7-1.5 of the grade
    gps_vel_coloured_fraction: float
    gps_vel_tau_s: float
    gps_vel_noise_scale: float
    #: GPS position error: tau 60-1200 s, level x0.6-1.6, 70-98 % common to both boards
    gps_pos_tau_s: float
    gps_pos_sigma_scale: float
    gps_pos_common_fraction: float
    #: probe pressures: 20-80 % coloured, tau 0.05-1 s, level x0.5-2
    pressure_coloured_fraction: float
    pressure_tau_s: float
    pressure_noise_scale: float
    #: IMU random walks: gyro x0.6-1.6, accelerometer x0.6-2 of the grade
    gyro_noise_scale: float
    accel_noise_scale: float
    #: turbulence: sigma x0.5-1.5, integral length 150-800 m (log-uniform)
    turbulence_sigma_scale: float
    turbulence_length_m: float
    #: mesoscale vertical motion: RMS 2-5 cm/s, periods 5-30 min, phases
    mesoscale_w_rms_ms: float
    mesoscale_periods_s: tuple
    mesoscale_phases_rad: tuple
    #: declaration errors (declared minus true): antennas N(0, 1 cm), probe N(0, 2 cm) per axis
    gps1_error_m: tuple
    gps2_error_m: tuple
    probe_error_m: tuple
    #: A0, B0 N(0, 0.05 deg) (in-flight calibrated); A1, B1 N(0, 1 %); accel roll N(0, 0.2 deg)
    a0_error_deg: float
    b0_error_deg: float
    a1_error_fraction: float
    b1_error_fraction: float
    accel_roll_error_deg: float
    #: recovery N(0, 0.01); lambda_s N(0, 5 %); lambda_e N(0, 10 %); alpha_housing N(0, 0.02)
    recovery_error: float
    lambda_s_error_fraction: float
    lambda_e_error_fraction: float
    alpha_housing_error: float

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def draw_mismatch(seed: int) -> Mismatch:
    """The mismatch draw of ``seed`` (module docstring); the same seed gives the same draw.

    Position errors: antenna phase centres surveyed on the airframe (total station, plus the
    antenna's phase-centre offset) are good to about a centimetre per axis; the probe head's
    reference point (the pressure ports' centre) to about two. Flow angles: A0 and B0
    calibrated in flight (reciprocal legs, pitch and yaw oscillations) to a few hundredths
    of a degree; the
    sensitivities to about a per cent. The probe accelerometer's roll is an inclinometer
    measurement of the mounting (tenths of a degree). Thermistor and housing constants from a
    wind tunnel or a previous calibration flight carry a few to ten per cent; the recovery
    factor +-0.01 (paper section 6).
    """
    rng = _rng(seed)
    u = rng.uniform

    def vec(sigma: float) -> tuple:
        return tuple(float(x) for x in rng.normal(0.0, sigma, 3))

    return Mismatch(
        seed=int(seed),
        gps_lag_tau_s=_log_uniform(rng, 15.0, 300.0),
        gps_lag_sigma_fraction=float(u(0.05, 0.30)),
        gps_lag_steps_per_h=float(u(0.0, 6.0)),
        gps_lag_step_s=float(u(0.005, 0.015)),
        gps_vel_coloured_fraction=float(u(0.2, 0.8)),
        gps_vel_tau_s=_log_uniform(rng, 0.3, 5.0),
        gps_vel_noise_scale=float(u(0.7, 1.5)),
        gps_pos_tau_s=_log_uniform(rng, 60.0, 1200.0),
        gps_pos_sigma_scale=float(u(0.6, 1.6)),
        gps_pos_common_fraction=float(u(0.70, 0.98)),
        pressure_coloured_fraction=float(u(0.2, 0.8)),
        pressure_tau_s=_log_uniform(rng, 0.05, 1.0),
        pressure_noise_scale=float(u(0.5, 2.0)),
        gyro_noise_scale=float(u(0.6, 1.6)),
        accel_noise_scale=float(u(0.6, 2.0)),
        turbulence_sigma_scale=float(u(0.5, 1.5)),
        turbulence_length_m=_log_uniform(rng, 150.0, 800.0),
        mesoscale_w_rms_ms=float(u(0.02, 0.05)),
        mesoscale_periods_s=tuple(float(x) for x in u(300.0, 1800.0, 3)),
        mesoscale_phases_rad=tuple(float(x) for x in u(0.0, 2.0 * np.pi, 3)),
        gps1_error_m=vec(0.01),
        gps2_error_m=vec(0.01),
        probe_error_m=vec(0.02),
        a0_error_deg=float(rng.normal(0.0, 0.05)),
        b0_error_deg=float(rng.normal(0.0, 0.05)),
        a1_error_fraction=float(rng.normal(0.0, 0.01)),
        b1_error_fraction=float(rng.normal(0.0, 0.01)),
        accel_roll_error_deg=float(rng.normal(0.0, 0.2)),
        recovery_error=float(rng.normal(0.0, 0.01)),
        lambda_s_error_fraction=float(rng.normal(0.0, 0.05)),
        lambda_e_error_fraction=float(rng.normal(0.0, 0.10)),
        alpha_housing_error=float(rng.normal(0.0, 0.02)),
    )
