"""Stage verdicts: the windowed NIS check, the flight's overall status and warnings, and
filter 1's own checks (a diverged or implausible filter says degraded, with why)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd

from processing import stage_health
from processing.navigation.stage import filter1_health


def test_windowed_nis_tells_divergence_from_coloured_noise():
    rng = np.random.default_rng(1)
    white = rng.chisquare(1, 4000)
    ok = stage_health.windowed_nis(white, 1, 400)
    assert ok["fraction_over"] == 0.0 and 0.8 < ok["median_mean"] < 1.2
    diverged = stage_health.windowed_nis(white * 50.0, 1, 400)
    assert diverged["fraction_over"] == 1.0


def test_worst_and_warnings():
    stages = {"a": {"status": "ok", "reasons": [], "warnings": ["declared x contradicted"]},
              "b": {"status": "degraded", "reasons": ["fell back"], "warnings": []},
              "c": {"status": "skipped", "reasons": ["no input"], "warnings": []}}
    assert stage_health.worst(stages) == "degraded"
    assert stage_health.warnings(stages) == ["a: declared x contradicted",
                                             "b: degraded (fell back)"]


def _forward(nis_scale: float) -> SimpleNamespace:
    rng = np.random.default_rng(2)
    n = 3000
    return SimpleNamespace(innovations=pd.DataFrame({
        "nis": rng.chisquare(6, n) * nis_scale, "nis_dof": np.full(n, 6), "used": True}))


def test_filter1_health_ok_and_degraded():
    rep = {"epochs": 3000, "epochs_rejected_gate": 10, "gyro_bias_deg_h": [30, -50, 10],
           "accel_bias_mg": [1, -2, 0.5], "gps_lag_ms": {"mean": 60.0}}
    assert filter1_health(_forward(1.0), rep).status == "ok"
    h = filter1_health(_forward(40.0), rep)
    assert h.status == "degraded" and "inconsistent" in h.reasons[0]
    bad = {**rep, "gps_lag_ms": {"mean": 900.0}, "accel_bias_mg": [300, 0, 0]}
    h = filter1_health(_forward(1.0), bad)
    assert h.status == "degraded" and len(h.reasons) == 2, h.reasons
    # Many gated epochs without divergence: an effect the model lacks, left to the loop.
    h = filter1_health(_forward(2.0), {**rep, "epochs_rejected_gate": 1500})
    assert h.status == "ok" and "gated out" in h.warnings[0]
