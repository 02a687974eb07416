"""``diagnose --sounding``: the diagnosis compares with the radiosonde before and after the
effects the loop added. The flight is a descent through a real sounding's atmosphere with
the housing lag in its thermistor (tests/test_radiosonde.py builds it); "before" is the
configuration without the housing lag, "after" the model the loop ended with (lag on)."""

from __future__ import annotations

import copy
from types import SimpleNamespace

from processing.diagnostics.run import radiosonde_before_after
from processing.ingest.flights import Flight
from processing.pipeline import FlightState
from processing.temperature import temperature_stage
from tests.test_radiosonde import boise_descent


class TemperatureChain:
    """The chain's temperature stage on one flight, as the loop's chain runs it."""

    def __init__(self, flight):
        self.flight, self.runs = flight, 0

    def run(self, config):
        self.runs += 1
        state = FlightState(self.flight, copy.deepcopy(config))
        temperature_stage(state)
        return SimpleNamespace(extra={"state": state})


def test_radiosonde_comparison_before_and_after_the_added_effect():
    reference, adp, gps, cfg = boise_descent()
    final_model = dict(cfg.model)
    cfg.model = {**cfg.model, "housing_lag": False}
    chain = TemperatureChain(Flight("boi", [], {"adp": adp, "gps1": gps}))
    out = radiosonde_before_after(chain, cfg, final_model, [reference])
    assert out["before"]["profiles"] == out["after"]["profiles"] == 1
    # The product's own bias against the sonde ("after" its corrections) under each model:
    # with the housing lag left out the lag stays in it (test_radiosonde: about -delay x
    # dT/dt, a cold bias of tenths of a kelvin); with it the bias is below 0.1 K.
    before = out["before"]["summary"]["descent"]["after"]["mean_bias_c"]
    after = out["after"]["summary"]["descent"]["after"]["mean_bias_c"]
    assert before < -0.1 and abs(after) < 0.1
    assert cfg.model["housing_lag"] is False  # the configuration given is not changed
