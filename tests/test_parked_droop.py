"""Filter 2's antenna baseline on the ground: the wing droops below its flight shape.

The simulator's wing bends 0.6 m per g of wing load, so parked (no lift) its tips sit
0.6 m below the 1-g flight shape and, with 6.5 deg of dihedral, 7 cm further out each: the
baseline is 14 cm (0.7 L1 cycle) longer than the declared one where filter 2 starts.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from processing.config import load_aircraft
from processing.ingest.flights import ingest
from processing.navigation.antenna_flex import ground_bending
from processing.navigation.stage import navigation_stage
from processing.pipeline import FlightState
from processing.simulation.run import simulate


def test_ground_bending_is_the_droop_of_the_weight_the_lift_does_not_carry():
    """K (L/W - 1), L/W from the impact pressure against its value at the filter's first
    and last estimates: -K parked, 0 at the edges, nothing where the filter gives d."""
    flex = pd.DataFrame({"gps_time_s": np.arange(100.0, 200.0, 1.0)})
    flex["d_m"] = 0.0
    t = np.array([0.0, 50.0, 99.0, 150.0, 201.0, 300.0])
    q = np.array([0.0, 400.0, 1600.0, 5000.0, 1600.0, 0.0])
    adp = pd.DataFrame({"gps_time_s": t, "q_pa": q})
    d = ground_bending(np.array([0.0, 50.0, 150.0, 300.0]), flex, 0.6, adp)
    q100 = np.interp(100.0, t, q)
    np.testing.assert_allclose(d, [-0.6, 0.6 * (400.0 / q100 - 1.0), 0.0, -0.6])
    assert np.all(ground_bending(t, flex, 0.6, None) == 0.0)


@pytest.fixture(scope="module")
def short101(tmp_path_factory):
    root = tmp_path_factory.mktemp("droop")
    simulate("short", 101, root, {})
    return ingest(root / "drive").flights[0], load_aircraft(root / "aircraft.toml")


def test_filter2_starts_on_the_ground_with_the_droop(short101):
    """Short flight seed 101: with the droop the ambiguities verify on the ground at the
    first search and filter 2 fixes > 95 % of the epochs (99.0 %). With the flight shape on
    the ground (``[wing] parked_droop = false``) the first fix fails its verification and
    filter 2 searches again and again (37 searches, 97.1 % fixed): the search's fitted
    baseline scale takes up the droop's shortening until the aircraft flies, where every
    verification failed while the search held the scale. The bending per g behind the
    droop is the flexure filter's, within 0.1 m/g of the simulated 0.6 (one 30 deg orbit,
    0.15 g, observes it)."""
    flight, cfg = short101
    runs = {}
    for droop in (True, False):
        c = dataclasses.replace(cfg, wing=dataclasses.replace(cfg.wing, parked_droop=droop))
        state = FlightState(flight, c)
        navigation_stage(state)
        runs[droop] = (state.report["stages"]["filter2"],
                       state.report["navigation"]["filter2_report"],
                       state.report["navigation"]["antenna_flex"]["parked_droop_m_per_g"])
    (f2, rep, k), (f2_off, rep_off, k_off) = runs[True], runs[False]
    assert f2["status"] == "ok" and f2["checks"]["fix_fraction"]["value"] > 0.95
    assert rep["verification_failures"] == 0 and rep["searches"] <= 2
    assert k == pytest.approx(0.6, abs=0.1)
    assert k_off == 0.0
    assert rep_off["verification_failures"] >= 1 and rep_off["searches"] >= 10
    assert f2_off["checks"]["fix_fraction"]["value"] < f2["checks"]["fix_fraction"]["value"]
