"""Wing-flexure filter speed: one pass over a 4-hour flight's 576 000 probe samples.

The simulator's turbulence leg is tiled to four hours (the filter's per-sample loop is the
only cost that grows with the flight); prints seconds per pass and samples per second.
Run: ``python benchmarks/flexure.py``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from processing.config import load_aircraft
from processing.flexure import (
    FlexOptions,
    flex_inputs,
    initial_state,
    random_walk_densities,
    run_filter,
)
from processing.ingest.flights import ingest
from processing.pipeline import FlightState
from processing.simulation.run import simulate


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        simulate("turbulence_leg", 7, root, {})
        state = FlightState(ingest(root / "drive").flights[0],
                            load_aircraft(root / "aircraft.toml"))
    opts = FlexOptions()
    inp = flex_inputs(state, opts)
    reps = int(np.ceil(4 * 3600 * 40 / inp.t.size))
    n = inp.t.size * reps
    t = inp.t[0] + np.arange(n) / 40.0
    tile = [np.tile(a, (reps, 1)) for a in (inp.z, inp.f1, inp.w, inp.wd)]
    x0, p0 = initial_state(inp, inp.r, inp.nv, inp.v0, opts)
    args = (t, tile[0], np.tile(inp.ok | True, reps), tile[1], tile[2], tile[3],
            np.tile(inp.dn, reps), inp.r, inp.nv, inp.v0, x0, p0, opts.q_jerk(4.0, 6.0),
            random_walk_densities(opts), np.asarray(opts.accel_sigma_ms2) ** 2,
            opts.virtual_sigma_m**2)
    run_filter(*[a[:100] if isinstance(a, np.ndarray) and a.shape[:1] == (n,) else a
                 for a in args])  # compile
    t0 = time.perf_counter()
    xs = run_filter(*args)[0]
    dt = time.perf_counter() - t0
    print(f"flexure filter: {n} samples (4 h at 40 Hz) in {dt:.2f} s per pass, "
          f"{n / dt:,.0f} samples/s; finite states: {bool(np.all(np.isfinite(xs)))}")


if __name__ == "__main__":
    main()
