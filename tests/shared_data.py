"""The real measured data of ../shared/data, for tests (never copied into the repo)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def data_file(*parts: str) -> Path:
    """A file of the shared data folder; missing, the test fails under CI, else skips."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        reason = f"{path} not found (the shared data folder is missing)"
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)
    return path


def adp_table(streams, frame_gap_s: float) -> pd.DataFrame:
    """The ingest-shaped ADP table of simulated sensor messages (sample times, not stamps)."""
    press, met = streams.messages["ADP_PRESS"], streams.messages["ADP_MET"]
    return pd.DataFrame({
        "gps_time_s": press["bus_time_s"] - frame_gap_s, "q_pa": press["q"],
        "p_alpha_pa": press["p_alpha"], "p_beta_pa": press["p_beta"],
        "static_pa": met["static_pressure"], "thermistor_c": met["thermistor"],
        "rh_pct": met["rh"], "status": press["status"].astype(np.uint8),
    })
