"""The chain on the flights of another generator (../shared/data/independent), with truth.

Each flight is processed as a user would (its aircraft.toml, which says nothing of the
IMU's biases or of how the triads sample, and its sounding) and compared with its truth by
``validation.independent`` at the products' own time stamps. Tolerances are the issue's
targets (``validation.independent.TARGETS``), not loosened: horizontal wind 0.15 m/s level
and 0.30 m/s in orbits, vertical 0.10 m/s, heading 0.05 deg, static temperature 0.05 degC
level and 0.10 degC in climbs; every stage ok; the carrier-phase sign each flight's
receiver uses (+1 on indep101, -1 on indep102) found from the data; the navigation's
stamps on the truth's time within the 2.5 ms step of the search (the carrier phase's clock
offset, found by filter 2 run until it settles).
"""

from __future__ import annotations

import glob

import pandas as pd
import pytest

from processing.pipeline import process
from processing.soundings import read_sounding
from tests.shared_data import data_file
from validation.independent import TARGETS, evaluate


@pytest.mark.parametrize("name,sign", [("indep101", 1), ("indep102", -1)])
def test_independent_flight_meets_the_targets(tmp_path, name, sign):
    folder = data_file("independent", name)
    soundings = [s for f in glob.glob(str(folder / "sounding*")) for s in read_sounding(f)]
    out = process([folder / "drive"], tmp_path, aircraft=folder / "aircraft.toml",
                  soundings=soundings)
    assert len(out) == 1
    r = evaluate(out[0].folder, pd.read_parquet(folder / "truth.parquet"))
    assert r["phase_sign"] == sign
    assert set(r["stages"].values()) == {"ok"}, r["stages"]
    assert abs(r["clock_offset_ms"]) <= 2.5
    failed = {k: (round(r[k], 4), v) for k, v in TARGETS.items()
              if r[k] is not None and not r[k] <= v}
    assert not failed, failed
