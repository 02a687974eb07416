"""What a calibration flight gives the installation: values the closed loop estimates.

A user flies the calibration flight (reciprocal legs, sideslips, orbits, speed changes) to
remove the errors of the declared calibrations. Here the closed loop (``flightmet
diagnose``) runs on such a simulated flight with the chosen effects left out of ``[model]``,
and its estimates are added to the declared values, as the user would write them into
aircraft.toml for this flight and the next ones of the same installation.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import tomli_w

from processing.config import load_aircraft
from processing.temperature.product import recovery_in_use

#: effect -> (aircraft.toml table, key, the estimate's parameter) of a value the loop adds
ADDED_TO = {
    "probe_alpha_offset": ("probe", "a0_deg", "deg"),
    "probe_beta_offset": ("probe", "b0_deg", "deg"),
    "recovery_factor": ("temperature", "recovery", "delta"),
}


def loop_calibration(work: Path, aircraft: Path, effects: list[str]) -> tuple[dict, dict]:
    """Run the loop on ``work``'s drive with ``effects`` left to it; returns what it found
    (effect -> estimate) and the aircraft.toml tables with the estimates added."""
    from processing.diagnostics.run import diagnose

    data = tomllib.loads(aircraft.read_text())
    for name in effects:
        data.setdefault("model", {})[name] = False
    left = work / "aircraft_left_to_the_loop.toml"
    left.write_text(tomli_w.dumps(data))
    doc = diagnose(work / "drive", work / "diagnosis", aircraft=left, alpha=0.01)[0]
    found = {k: v for k, v in doc.get("final_estimates", {}).items() if k in effects}
    for name in effects:
        table, key, par = ADDED_TO[name]
        # the loop ran with the effect off: its estimate is from the value then in use,
        # for the recovery factor the stage's rule, not the value declared beside it
        value = recovery_in_use(load_aircraft(left))[0] if name == "recovery_factor" else \
            float(data.get(table, {}).get(key, 0.0))
        data.setdefault(table, {})[key] = value + float(found.get(name, {}).get(par, 0.0))
        data["model"][name] = True
    return found, data


def write_toml(data: dict, path: Path) -> Path:
    """``data`` as an aircraft.toml at ``path``."""
    path.write_text(tomli_w.dumps(data))
    return path
