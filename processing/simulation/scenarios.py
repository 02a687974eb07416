"""Named flight scenarios: seeded, reproducible truths for the simulator and the tests.

``make_truth(name, seed)`` builds the flight plan of the scenario, draws the atmosphere and
the runway heading from the seed, and flies the plan (``trajectory.fly``). Every flight
starts with 90 s at rest on the runway (IMU alignment) and ends with 30 s at rest after the
roll-out.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from datetime import UTC, datetime, timedelta

import numpy as np

from processing import frames
from processing.simulation.atmosphere import (
    TURBULENCE_SIGMA_BL_MS,
    TURBULENCE_SIGMA_FT_MS,
    Atmosphere,
)
from processing.simulation.mismatch import Mismatch
from processing.simulation.trajectory import FlightPlan, fly
from processing.simulation.truth import Truth
from processing.timescale import unix_to_gps

#: Runway near Hong Kong: latitude deg, longitude deg, ellipsoidal height m of the IMU.
DEFAULT_ORIGIN = (22.31, 113.92, 10.0)
#: Start of seed 0; seed k starts k days later at the same time of day.
DEFAULT_START_UTC = datetime(2026, 4, 30, 2, 0, 0, tzinfo=UTC)
GROUND_START_S = 90.0
GROUND_END_S = 30.0
LONG_DURATION_S = 4.0 * 3600.0

SCENARIOS: dict[str, str] = {
    "calibration": "about 25 min airborne: reciprocal legs with +-5 deg sideslip pairs, "
    "360 deg orbits at 15/30/45 deg bank right then left, 70-100-70 m/s speed changes "
    "at constant height, slant descent",
    "sonde_descent": "climb to 3 km, level, slant descent at 5 m/s to landing "
    "(radiosonde comparison)",
    "turbulence_leg": "5 min level leg at 400 m in a strongly turbulent boundary layer",
    "long": "4 h: repeated legs, sideslips, orbits and speed changes at four heights",
    "short": "about 4 min airborne: take-off, one 30 deg right orbit, landing (fast tests)",
}


def default_start_gps_time_s(seed: int) -> float:
    """Deterministic start time of a seed's flight, GPS seconds."""
    start = DEFAULT_START_UTC + timedelta(days=int(seed))
    return float(unix_to_gps(start.timestamp()))


def make_truth(
    name: str,
    seed: int,
    rate_hz: float = 100.0,
    start_gps_time_s: float | None = None,
    origin: tuple[float, float, float] | None = None,
    mismatch: Mismatch | None = None,
) -> Truth:
    """Truth of scenario ``name`` (see SCENARIOS) for ``seed``, sampled at ``rate_hz``.

    ``origin`` is (lat deg, lon deg, ellipsoidal height m) of the IMU on the runway;
    ``mismatch`` draws the turbulence intensity and scale and adds the mesoscale vertical
    motion (``processing.simulation.mismatch``).
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose from {sorted(SCENARIOS)}")
    origin = DEFAULT_ORIGIN if origin is None else tuple(float(x) for x in origin)
    start = default_start_gps_time_s(seed) if start_gps_time_s is None else float(start_gps_time_s)
    lat0, lon0 = np.deg2rad(origin[0]), np.deg2rad(origin[1])
    rng = np.random.default_rng([seed, 0])
    plan = FlightPlan(
        runway_heading_rad=float(rng.uniform(0.0, 2.0 * np.pi)),
        gravity_ms2=float(frames.normal_gravity(lat0, origin[2])),
    )
    _BUILDERS[name](plan)
    atm = Atmosphere(seed, lat_rad=lat0, **_atmosphere_kwargs(name, mismatch))
    table, extra = fly(
        plan, atm, rate_hz=rate_hz, origin_rad=(lat0, lon0, origin[2]), start_gps_time_s=start
    )
    meta = {
        "origin": origin,
        "start_gps_time_s": start,
        "bank_class_deg": extra["bank_class_deg"],
        "runway_heading_deg": float(np.rad2deg(plan.runway_heading_rad)),
        "segments": [dataclasses.asdict(s) for s in plan.segments],
        "events": dict(plan.events),
        "aircraft": dataclasses.asdict(plan.aircraft),
        "description": SCENARIOS[name],
    }
    return Truth(table=table, rate_hz=rate_hz, scenario=name, seed=seed, atmosphere=atm, meta=meta)


def _atmosphere_kwargs(name: str, mismatch: Mismatch | None) -> dict:
    """Turbulence (strong on 'turbulence_leg') and, with mismatch, its drawn intensity and
    scale and the mesoscale vertical motion."""
    sigma_bl = 1.0 if name == "turbulence_leg" else TURBULENCE_SIGMA_BL_MS
    if mismatch is None:
        return {"turbulence_sigma_bl_ms": 1.0} if name == "turbulence_leg" else {}
    f = mismatch.turbulence_sigma_scale
    return {"turbulence_sigma_bl_ms": f * sigma_bl,
            "turbulence_sigma_ft_ms": f * TURBULENCE_SIGMA_FT_MS,
            "integral_length_m": mismatch.turbulence_length_m,
            "mesoscale_w_rms_ms": mismatch.mesoscale_w_rms_ms,
            "mesoscale_periods_s": mismatch.mesoscale_periods_s,
            "mesoscale_phases_rad": mismatch.mesoscale_phases_rad}


# ---------------------------------------------------------------------- plans
def _legs_with_sideslips(plan: FlightPlan, leg_s: float) -> None:
    """A leg with a +5/-5 deg sideslip pair, a 180 deg turn, and the reciprocal leg."""
    for k in range(2):
        plan.level(leg_s).sideslip(5.0).level(10.0).sideslip(-5.0).level(20.0)
        if k == 0:
            plan.turn(180.0)


def _orbits(plan: FlightPlan, banks_deg=(15.0, 30.0, 45.0, -15.0, -30.0, -45.0)) -> None:
    """360 deg orbits separated by short straight legs."""
    for bank in banks_deg:
        plan.orbit(bank).level(15.0)


def _speed_changes(plan: FlightPlan, hold_s: float = 30.0) -> None:
    """70 -> 100 -> 70 m/s at constant height."""
    plan.speed_change(70.0, hold_s).speed_change(100.0, hold_s).speed_change(70.0, hold_s)


def _calibration(plan: FlightPlan) -> None:
    plan.ground(GROUND_START_S).takeoff(700.0, 5.0, 75.0)
    plan.speed_change(90.0, 15.0)
    _legs_with_sideslips(plan, 30.0)
    plan.speed_change(80.0, 15.0)
    _orbits(plan)
    _speed_changes(plan)
    plan.land(5.0, GROUND_END_S)


def _sonde_descent(plan: FlightPlan) -> None:
    plan.ground(GROUND_START_S).takeoff(3000.0, 5.0, 80.0)
    plan.speed_change(90.0, 20.0).level(120.0)
    plan.land(5.0, GROUND_END_S)


def _turbulence_leg(plan: FlightPlan) -> None:
    plan.ground(GROUND_START_S).takeoff(400.0, 5.0, 75.0)
    plan.speed_change(90.0, 10.0).level(300.0)
    plan.land(4.0, GROUND_END_S)


def _short(plan: FlightPlan) -> None:
    plan.ground(GROUND_START_S).takeoff(250.0, 5.0, 75.0)
    plan.level(15.0).orbit(30.0).level(15.0)
    plan.land(4.0, GROUND_END_S)


def _long_block(plan: FlightPlan, height_agl_m: float) -> None:
    """The calibration pattern at one height."""
    plan.climb_to(height_agl_m, 5.0).speed_change(90.0, 20.0)
    _legs_with_sideslips(plan, 60.0)
    plan.speed_change(80.0, 15.0)
    _orbits(plan)
    _speed_changes(plan)
    plan.speed_change(90.0, 20.0).level(120.0)


def _long(plan: FlightPlan) -> None:
    """Blocks of the calibration pattern at four heights until 4 h are filled."""
    descent_rate = 4.0
    plan.ground(GROUND_START_S).takeoff(600.0, 5.0, 75.0)
    heights = (600.0, 1500.0, 2400.0, 3300.0)
    k = 0
    while True:
        trial = copy.deepcopy(plan)
        _long_block(trial, heights[k % len(heights)])
        if trial.t_s + _landing_duration_s(trial, descent_rate) > LONG_DURATION_S:
            break
        _long_block(plan, heights[k % len(heights)])
        k += 1
    pad = LONG_DURATION_S - plan.t_s - _landing_duration_s(plan, descent_rate)
    if pad > 0.0:
        plan.level(pad)
    plan.land(descent_rate, GROUND_END_S)


def _landing_duration_s(plan: FlightPlan, descent_rate_ms: float) -> float:
    """Time from the start of ``land`` to the end of the flight (planned on a copy)."""
    trial = copy.deepcopy(plan)
    trial.land(descent_rate_ms, GROUND_END_S)
    return trial.t_s - plan.t_s


_BUILDERS: dict[str, Callable[[FlightPlan], None]] = {
    "calibration": _calibration,
    "sonde_descent": _sonde_descent,
    "turbulence_leg": _turbulence_leg,
    "long": _long,
    "short": _short,
}
