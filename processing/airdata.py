"""Air data: flow angles, moist-air constants, Mach number, true airspeed, recovery.

Pure vectorised functions; every argument may be a scalar or an array of shape ``(N,)``.
Units are in the names: ``_pa`` pascal, ``_k`` kelvin, ``_ms`` m/s, ``_deg``/``_rad``.

References
----------
* Foster & Chan (2012), section 6: dynamic heating removed with the recovery factor
  (0.70 for the AIMMS-20 housing), TAS reduced with the temperature of the previous
  cycle, the first cycle using the uncorrected temperature.
* The reference installation (``spec/dio-dump.md``): linear flow-angle calibration
  ``alpha = A0 + A1 p_alpha / q``, ``beta = B0 + B1 p_beta / q`` (degrees); air-relative
  velocity in body axes ``TAS (1, tan beta, tan alpha) / sqrt(1 + tan^2 alpha + tan^2 beta)``.
* Compressible, subsonic Pitot relation (isentropic): ``q/p + 1 = (1 + (g-1)/2 M^2)^(g/(g-1))``,
  i.e. ``M^2 = 5 ((q/p + 1)^(2/7) - 1)`` for dry air (g = 1.4).
* Moist-air constants as in NCAR RAF's processing algorithms (ideal gases, water vapour
  with ``cp = 4 R_v`` and ``cv = 3 R_v``), expressed with the vapour mole fraction ``x = e/p``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

R_UNIVERSAL_J_KMOL_K = 8314.472
MOLAR_MASS_DRY_KG_KMOL = 28.9637
MOLAR_MASS_WATER_KG_KMOL = 18.0153
EPSILON = MOLAR_MASS_WATER_KG_KMOL / MOLAR_MASS_DRY_KG_KMOL  # 0.622
R_DRY_J_KG_K = R_UNIVERSAL_J_KMOL_K / MOLAR_MASS_DRY_KG_KMOL  # 287.07
CP_DRY_J_KG_K = 3.5 * R_DRY_J_KG_K  # 1004.7
CV_DRY_J_KG_K = 2.5 * R_DRY_J_KG_K
GAMMA_DRY = CP_DRY_J_KG_K / CV_DRY_J_KG_K  # 1.4
CP_PAPER_J_KG_K = 1004.0  # the value section 6 of Foster & Chan uses
RECOVERY_AIMMS = 0.70  # housing dynamic-heating recovery (section 6)
KELVIN = 273.15


# --------------------------------------------------------------------------- flow angles


def flow_angle_deg(p_diff_pa, q_pa, c0_deg, c1_deg) -> np.ndarray:
    """Linear probe calibration: angle = c0 + c1 * p_diff / q (degrees).

    alpha from p_alpha (lower minus upper port), beta from p_beta (starboard minus port);
    alpha positive with the air meeting the probe from below, beta with air from starboard.
    """
    return c0_deg + c1_deg * np.asarray(p_diff_pa, dtype=float) / np.asarray(q_pa, dtype=float)


def flow_angle_pressure_pa(angle_deg, q_pa, c0_deg, c1_deg) -> np.ndarray:
    """Inverse of :func:`flow_angle_deg`: the differential pressure (Pa) a probe reads."""
    return (np.asarray(angle_deg, dtype=float) - c0_deg) / c1_deg * np.asarray(q_pa, dtype=float)


class FlowAngleFit(NamedTuple):
    """Least-squares calibration ``angle = c0 + (p_diff/q) (c1 + c2 M)``; c2 = 0 if no Mach."""

    c0_deg: float
    c1_deg: float
    c2_deg: float
    residual_rms_deg: float
    residual_max_deg: float


def fit_flow_angle_calibration(angle_deg, p_diff_pa, q_pa, mach=None) -> FlowAngleFit:
    """Fit the linear calibration of :func:`flow_angle_deg` to reference angles.

    With ``mach`` given the sensitivity may vary linearly with Mach number
    (``c1 + c2 M``, the form radome calibrations of jet aircraft need).
    NaN samples are left out.
    """
    angle = np.asarray(angle_deg, dtype=float)
    ratio = np.asarray(p_diff_pa, dtype=float) / np.asarray(q_pa, dtype=float)
    columns = [np.ones_like(ratio), ratio]
    if mach is not None:
        columns.append(ratio * np.asarray(mach, dtype=float))
    design = np.column_stack(columns)
    ok = np.isfinite(angle) & np.all(np.isfinite(design), axis=1)
    coef, *_ = np.linalg.lstsq(design[ok], angle[ok], rcond=None)
    resid = angle[ok] - design[ok] @ coef
    c2 = float(coef[2]) if mach is not None else 0.0
    return FlowAngleFit(
        float(coef[0]),
        float(coef[1]),
        c2,
        float(np.sqrt(np.mean(resid**2))),
        float(np.max(np.abs(resid))),
    )


def air_velocity_body(tas_ms, alpha_rad, beta_rad) -> np.ndarray:
    """Aircraft velocity relative to the air in body axes (m/s), shape (..., 3).

    ``TAS (1, tan beta, tan alpha) / sqrt(1 + tan^2 alpha + tan^2 beta)``: its norm is TAS.
    """
    ta, tb = np.tan(alpha_rad), np.tan(beta_rad)
    u = np.asarray(tas_ms, dtype=float) / np.sqrt(1.0 + ta**2 + tb**2)
    return np.stack(np.broadcast_arrays(u, u * tb, u * ta), axis=-1)


# --------------------------------------------------------------------------- moist air


def saturation_vapour_pressure_pa(temperature_k) -> np.ndarray:
    """Saturation vapour pressure over liquid water (Pa), Bolton (1980) Eq. 10.

    ``e_s = 611.2 exp(17.67 t / (t + 243.5))``, t in degC; 0.1 % from -30 to +35 degC.
    """
    t_c = np.asarray(temperature_k, dtype=float) - KELVIN
    return 611.2 * np.exp(17.67 * t_c / (t_c + 243.5))


def vapour_pressure_pa(rh_pct, temperature_k) -> np.ndarray:
    """Water vapour pressure (Pa) from relative humidity (% over water) and temperature."""
    return np.asarray(rh_pct, dtype=float) / 100.0 * saturation_vapour_pressure_pa(temperature_k)


class MoistAir(NamedTuple):
    """Gas constant and specific heats of moist air, J/(kg K), and their ratio."""

    r_j_kg_k: np.ndarray
    cp_j_kg_k: np.ndarray
    cv_j_kg_k: np.ndarray
    gamma: np.ndarray


def moist_air_constants(vapour_pressure_pa, pressure_pa) -> MoistAir:
    """Moist-air R, cp, cv from the vapour mole fraction x = e/p.

    ``R = R_d / (1 - (1 - eps) x)`` (so ``R T = R_d T_v``), ``cp = cp_d (R/R_d)(1 + x/7)``,
    ``cv = cv_d (R/R_d)(1 + x/5)``: molar heats 7/2 R (dry) and 4 R (vapour), 5/2 R and 3 R.
    """
    x = np.asarray(vapour_pressure_pa, dtype=float) / np.asarray(pressure_pa, dtype=float)
    r = R_DRY_J_KG_K / (1.0 - (1.0 - EPSILON) * x)
    cp = CP_DRY_J_KG_K * (r / R_DRY_J_KG_K) * (1.0 + x / 7.0)
    cv = CV_DRY_J_KG_K * (r / R_DRY_J_KG_K) * (1.0 + x / 5.0)
    return MoistAir(r, cp, cv, cp / cv)


def moist_air_from_rh(rh_pct, temperature_k, pressure_pa) -> MoistAir:
    """:func:`moist_air_constants` with the vapour pressure from RH via Bolton's formula."""
    return moist_air_constants(vapour_pressure_pa(rh_pct, temperature_k), pressure_pa)


# --------------------------------------------------------------------------- Mach, TAS


def mach_number(q_pa, p_pa, gamma=GAMMA_DRY) -> np.ndarray:
    """Subsonic Mach number from impact pressure q and static pressure p.

    ``M^2 = 2/(g-1) ((q/p + 1)^((g-1)/g) - 1)``; for g = 1.4 this is
    ``M^2 = 5 ((q/p + 1)^(2/7) - 1)``. Negative q (on the ground) gives M = 0.
    """
    ratio = np.maximum(np.asarray(q_pa, dtype=float), 0.0) / np.asarray(p_pa, dtype=float)
    m2 = 2.0 / (gamma - 1.0) * ((ratio + 1.0) ** ((gamma - 1.0) / gamma) - 1.0)
    return np.sqrt(m2)


def tas_from_mach(mach, temperature_k, gamma=GAMMA_DRY, r_j_kg_k=R_DRY_J_KG_K) -> np.ndarray:
    """True airspeed (m/s) = M sqrt(gamma R T) with T the static temperature."""
    return np.asarray(mach, dtype=float) * np.sqrt(gamma * r_j_kg_k * temperature_k)


def static_temperature_from_recovery(recovery_temperature_k, mach, recovery,
                                     gamma=GAMMA_DRY) -> np.ndarray:
    """Ambient temperature from a probe's recovery temperature when Mach is known.

    ``T_s = T_r / (1 + r (gamma - 1)/2 M^2)`` (total-temperature relation with recovery r).
    """
    m2 = np.asarray(mach, dtype=float) ** 2
    heating = 1.0 + recovery * 0.5 * (gamma - 1.0) * m2
    return np.asarray(recovery_temperature_k, dtype=float) / heating


def recovery_factor_harco(mach) -> np.ndarray:
    """NCAR RAF's Mach-dependent recovery factor of the HARCO de-iced total-temperature probe.

    ``r = 0.988 + 0.053 L + 0.090 L^2 + 0.091 L^3`` with ``L = log10 M`` (Ranadu
    ``RecoveryFactor(probe='HARCO')``, from the RAF Processing Algorithms document).
    """
    lm = np.log10(np.asarray(mach, dtype=float))
    return 0.988 + 0.053 * lm + 0.090 * lm**2 + 0.091 * lm**3


class TasSolution(NamedTuple):
    """Result of :func:`tas_with_temperature_iteration`."""

    tas_ms: np.ndarray
    static_temperature_k: np.ndarray
    mach: np.ndarray
    iterations: int
    converged: bool


def tas_with_temperature_iteration(
    q_pa,
    p_pa,
    measured_temperature_k,
    recovery=RECOVERY_AIMMS,
    cp_j_kg_k=CP_PAPER_J_KG_K,
    gamma=GAMMA_DRY,
    r_j_kg_k=R_DRY_J_KG_K,
    tol_ms=1e-9,
    max_iter=50,
) -> TasSolution:
    """TAS and static temperature with the temperature iteration of section 6.

    Start from ``T_s = T_m`` (the uncorrected temperature), then repeat
    ``V = M sqrt(gamma R T_s)``, ``T_s = T_m - r V^2 / (2 cp)`` until every sample's V
    changes by less than ``tol_ms``. Each step contracts the error by
    ``r gamma R M^2 / (2 cp)`` (about 0.05 at M = 0.3), so a few iterations suffice.
    ``converged`` is False if ``max_iter`` was reached first.
    """
    mach = mach_number(q_pa, p_pa, gamma)
    t_m = np.asarray(measured_temperature_k, dtype=float)
    t_s = np.array(t_m, dtype=float, copy=True)
    tas = tas_from_mach(mach, t_s, gamma, r_j_kg_k)
    for iteration in range(1, max_iter + 1):
        t_s = t_m - recovery * tas**2 / (2.0 * cp_j_kg_k)
        tas_new = tas_from_mach(mach, t_s, gamma, r_j_kg_k)
        change = np.abs(tas_new - tas)
        tas = tas_new
        # NaN samples (missing input) must not hold the whole vector back
        if not np.any(change[np.isfinite(change)] > tol_ms):
            return TasSolution(tas, t_s, mach, iteration, True)
    return TasSolution(tas, t_s, mach, max_iter, False)
