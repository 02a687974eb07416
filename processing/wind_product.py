"""The 20 Hz wind: probe inertial velocity minus the air-relative velocity rotated to earth.

For each ADP sample (20 Hz):

1. its time is the GPS time of its stamp, less the ADP-to-IMU offset when the configuration
   knows one (``adp_time_offset = { ms = ... }``);
2. the navigation solution (40 Hz) is interpolated to it: velocity and body rates linearly,
   attitude through the rotation (heading unwrapped);
3. flow angles from the probe calibration (``[probe]`` a0, a1, b0, b1, plus
   ``probe_alpha_offset`` / ``probe_beta_offset`` when known), TAS from impact and static
   pressure with the static temperature (the temperature product when it exists, else the
   thermistor with dynamic heating removed) and the humidity-corrected gas constant;
4. wind = v_imu + C_nb (w_nb x r_probe + flex velocity) - C_nb v_rel (processing.wind),
   with ``r_probe`` from ``[positions]`` (plus ``probe_lever_arm`` when known) and the flex
   velocity along the starboard wing normal from the flexure product when it exists.

The vertical velocity of the IMU comes from filter 1, which fuses the antennas with their
lever arms: no separate GPS rate of climb enters, so the NCAR memo's antenna correction is
part of the filter's measurement model rather than a term here.

``qc_flags`` bits (uint32): see :data:`QC_BITS`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from processing import airdata, frames, stage_health
from processing.stage_health import StageHealth
from processing.wind import ned_to_uvw, wind_ned

QC_BITS = {
    0: "tas_low: true airspeed under the probe's minimum ([probe] tas_min_ms, default 30 m/s)",
    1: "bank_beyond_valid: |roll| over 50 deg",
    2: "adp_invalid: ADP status valid bit clear",
    3: "adp_iced: ADP status iced bit set",
    4: "navigation_gap: no navigation sample within 0.1 s",
    5: "navigation_flagged: the navigation solution is flagged at this time",
    6: "no_flex_correction: wing flexure not modelled, or its stage degraded (rigid wing)",
    7: "no_temperature_product: TAS from the thermistor without lag correction",
    8: "implausible: |u| or |v| over 80 m/s, |w| over 25 m/s, or TAS over 250 m/s",
}
#: Limits beyond which a wind sample is not physics at these altitudes (m/s).
PLAUSIBLE_HORIZONTAL_MS = 80.0
PLAUSIBLE_VERTICAL_MS = 25.0
PLAUSIBLE_TAS_MS = 250.0
BANK_MAX_DEG = 50.0
NAV_GAP_S = 0.1


def _known(config, effect: str, key: str, default: float = 0.0) -> float:
    k = config.known(effect)
    return float(k.get(key, default)) if k else default


def interpolate_navigation(nav: pd.DataFrame, t: np.ndarray) -> dict:
    """Navigation at times ``t``: velocity, C_nb, body rates, altitude and a gap flag."""
    tn = nav["gps_time_s"].to_numpy()
    out = {}
    for c in ("vn_ms", "ve_ms", "vd_ms", "alt_m", "roll_deg", "pitch_deg", "p_rads", "q_rads",
              "r_rads"):
        if c in nav:
            out[c] = np.interp(t, tn, nav[c].to_numpy())
    heading = np.unwrap(np.radians(nav["heading_deg"].to_numpy()))
    out["heading_rad"] = np.interp(t, tn, heading)
    j = np.clip(np.searchsorted(tn, t), 1, tn.size - 1)
    out["gap"] = (np.minimum(np.abs(tn[j] - t), np.abs(t - tn[j - 1])) > NAV_GAP_S) | \
        (t < tn[0]) | (t > tn[-1])
    out["c_nb"] = frames.euler_to_dcm(np.radians(out["roll_deg"]), np.radians(out["pitch_deg"]),
                                      out["heading_rad"])
    if "nav_qc" in nav:
        out["nav_qc"] = np.interp(t, tn, (nav["nav_qc"].to_numpy() != 0).astype(float)) > 0
    return out


def static_temperature_k(state, adp: pd.DataFrame, t: np.ndarray) -> tuple[np.ndarray, bool]:
    """Static temperature at ADP times: the temperature product if there is one."""
    temp = state.products.get("temperature")
    if temp is not None and len(temp):
        return np.interp(t, temp["gps_time_s"].to_numpy(),
                         temp["static_temperature_c"].to_numpy()) + 273.15, True
    sol = airdata.tas_with_temperature_iteration(
        adp["q_pa"].to_numpy(), adp["static_pa"].to_numpy(),
        adp["thermistor_c"].to_numpy() + 273.15, recovery=state.config.temperature.recovery)
    return sol.static_temperature_k, False


def flow_angles_deg(adp: pd.DataFrame, config) -> tuple[np.ndarray, np.ndarray]:
    """alpha, beta (deg) from the linear probe calibration and any known offsets."""
    p = config.probe
    q = adp["q_pa"].to_numpy()
    a0 = p.a0_deg + _known(config, "probe_alpha_offset", "deg")
    b0 = p.b0_deg + _known(config, "probe_beta_offset", "deg")
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = airdata.flow_angle_deg(adp["p_alpha_pa"].to_numpy(), q, a0, p.a1_deg)
        beta = airdata.flow_angle_deg(adp["p_beta_pa"].to_numpy(), q, b0, p.b1_deg)
    return alpha, beta


def probe_position_m(config) -> np.ndarray:
    """The probe head in body axes, with a known fore-aft correction applied."""
    r = np.array(config.probe_m, dtype=float)
    r[0] += _known(config, "probe_lever_arm", "dx_m")
    return r


def flex_velocity_body(state, t: np.ndarray, w_nb_body: np.ndarray) -> np.ndarray | None:
    """The probe's velocity from the wing's bending, relative to its rigid position (body
    axes, m/s): ``d' n + w_nb x (d n)`` (Eq. 45), ``n`` the starboard wing's upward normal.

    The second term is the bent position turning with the aircraft: in a coordinated turn
    the pitch rate ``q = omega sin(roll)`` carries the quasi-static bending of a few tenths
    of a metre fore-aft at some cm/s, with the same sign in both turn directions.
    """
    flex = state.products.get("flex")
    if flex is None or not state.config.models("wing_flex"):
        return None
    gain = _known(state.config, "wing_flex", "gain", 1.0)
    tf = flex["gps_time_s"].to_numpy()
    # No estimate on the ground (the filter runs in the air): rigid wing there, QC bit 6.
    ddot = gain * np.interp(t, tf, flex["ddot_ms"].to_numpy())
    d = gain * np.interp(t, tf, flex["d_m"].to_numpy()) if "d_m" in flex else np.zeros(t.size)
    n = wing_normal_body(state.config.wing.dihedral_deg)
    return ddot[:, None] * n[None, :] + np.cross(np.asarray(w_nb_body, float),
                                                  d[:, None] * n[None, :])


def wing_normal_body(dihedral_deg: float) -> np.ndarray:
    """Upward unit normal n of the starboard wing plane in body axes (Eq. 44)."""
    g = np.radians(dihedral_deg)
    return np.array([0.0, -np.sin(g), -np.cos(g)])


def compute_wind(state) -> pd.DataFrame:
    """The wind table (see module docstring) from a FlightState with a navigation product."""
    cfg = state.config
    adp = state.flight.streams["adp"]
    nav = state.products["navigation"]
    t = adp["gps_time_s"].to_numpy() - _known(cfg, "adp_time_offset", "ms") / 1000.0
    n = interpolate_navigation(nav, t)
    temp_k, have_temp = static_temperature_k(state, adp, t)
    p = adp["static_pa"].to_numpy()
    rh = adp["rh_pct"].to_numpy() if "rh_pct" in adp else np.zeros_like(p)
    moist = airdata.moist_air_from_rh(rh, temp_k, p)
    with np.errstate(invalid="ignore"):
        mach = airdata.mach_number(adp["q_pa"].to_numpy(), p, moist.gamma)
        tas = airdata.tas_from_mach(mach, temp_k, moist.gamma, moist.r_j_kg_k)
    alpha, beta = flow_angles_deg(adp, cfg)
    v_rel = airdata.air_velocity_body(tas, np.radians(alpha), np.radians(beta))
    v_imu = np.column_stack([n["vn_ms"], n["ve_ms"], n["vd_ms"]])
    w_nb = np.column_stack([n["p_rads"], n["q_rads"], n["r_rads"]])
    flex = flex_velocity_body(state, t, w_nb)
    no_flex = np.ones(t.size, bool) if flex is None else ~np.isfinite(flex[:, 2])
    if flex is not None:
        flex = np.nan_to_num(flex)
    wind = wind_ned(v_imu, n["c_nb"], w_nb, probe_position_m(cfg), v_rel, flex)
    uvw = ned_to_uvw(wind)
    status = adp["status"].to_numpy().astype(np.int64) if "status" in adp else \
        np.ones(t.size, np.int64)
    qc = np.zeros(t.size, np.uint32)
    qc |= (np.nan_to_num(tas) < cfg.tas_min_ms).astype(np.uint32) << 0
    qc |= (np.abs(n["roll_deg"]) > BANK_MAX_DEG).astype(np.uint32) << 1
    qc |= ((status & 1) == 0).astype(np.uint32) << 2
    qc |= ((status & 4) != 0).astype(np.uint32) << 3
    qc |= n["gap"].astype(np.uint32) << 4
    if "nav_qc" in n:
        qc |= n["nav_qc"].astype(np.uint32) << 5
    qc |= no_flex.astype(np.uint32) << 6
    if not have_temp:
        qc |= np.uint32(1 << 7)
    with np.errstate(invalid="ignore"):
        bad = (np.abs(uvw[:, 0]) > PLAUSIBLE_HORIZONTAL_MS) | \
            (np.abs(uvw[:, 1]) > PLAUSIBLE_HORIZONTAL_MS) | \
            (np.abs(uvw[:, 2]) > PLAUSIBLE_VERTICAL_MS) | (tas > PLAUSIBLE_TAS_MS)
    qc |= bad.astype(np.uint32) << 8
    return pd.DataFrame({
        "gps_time_s": t,  # the air data's sampling instant, after any known ADP delay
        "u_ms": uvw[:, 0], "v_ms": uvw[:, 1], "w_ms": uvw[:, 2],
        "tas_ms": tas, "alpha_deg": alpha, "beta_deg": beta,
        "alt_m": n.get("alt_m", np.full(t.size, np.nan)),
        "qc_flags": qc,
    })


def wind_stage(state, name: str = "wind") -> None:
    """Chain stage: ``state.products['wind']`` at 20 Hz."""
    state.products["wind"] = compute_wind(state)
    w = state.products["wind"]
    qc = w["qc_flags"].to_numpy()
    good = qc & (0b111111 | 1 << 8) == 0
    state.report["wind"] = {
        "samples": len(w),
        "good_fraction": float(good.mean()) if len(w) else 0.0,
        "mean_u_ms": float(np.nanmean(w["u_ms"][good])) if good.any() else None,
        "mean_v_ms": float(np.nanmean(w["v_ms"][good])) if good.any() else None,
        "mean_w_ms": float(np.nanmean(w["w_ms"][good])) if good.any() else None,
        "qc_bits": {str(k): v for k, v in QC_BITS.items()},
        "probe_position_m": probe_position_m(state.config).tolist(),
    }
    stage_health.record(state.report, name, wind_health(state, qc))


def wind_health(state, qc: np.ndarray) -> StageHealth:
    """The wind's verdict: rigid-wing fallback, implausible samples."""
    h = StageHealth()
    flex = state.report.get("stages", {}).get("flexure", {})
    if state.config.models("wing_flex") and "flex" not in state.products:
        h.degrade("wing flexure modelled but its stage gave no product "
                  f"({flex.get('status', 'missing')}): rigid-wing wind, QC bit 6 set")
    nav = state.report.get("stages", {}).get("navigation", {})
    if nav.get("status") in ("degraded", "failed"):
        h.degrade(f"navigation {nav['status']}: {'; '.join(nav.get('reasons', []))}")
    airborne = (qc & 1) == 0
    n_bad = int(np.sum(((qc >> 8) & 1)[airborne]))
    h.checks["implausible_airborne_samples"] = n_bad
    if n_bad > 0.01 * max(int(airborne.sum()), 1):
        h.degrade(f"{n_bad} airborne samples outside physical limits (QC bit 8)")
    return h
