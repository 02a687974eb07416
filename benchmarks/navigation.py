"""Benchmark of the navigation chain on a whole flight: ingest, filter 1, smoother.

    python -m benchmarks.navigation                 # simulates 'long' (4 h), seed 7
    python -m benchmarks.navigation --drive DIR     # a given drive (first flight)
    python -m benchmarks.navigation --scenario calibration --seed 3

The simulation runs in a child process, so the peak resident set size printed after each
stage is that of ingest + navigation alone (the simulator's own peak is not counted). The
numba kernels are compiled (or loaded from their cache) by a warm-up on a 2000-sample
slice before the clock starts; the compile time is printed separately.
"""

from __future__ import annotations

import argparse
import copy
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _simulate(scenario: str, seed: int, out: Path) -> float:
    t0 = time.perf_counter()
    code = ("import sys; from processing.simulation.run import simulate; "
            "simulate(sys.argv[1], int(sys.argv[2]), sys.argv[3])")
    subprocess.run([sys.executable, "-c", code, scenario, str(seed), str(out)], check=True)
    return time.perf_counter() - t0


def _warm_up(inputs, config) -> float:
    """Compile or load the kernels on a short slice (not timed with the stages)."""
    from processing.navigation import filter1, smoother
    from processing.navigation.inputs import GpsEpochs, ImuSeries

    t0 = time.perf_counter()
    imu = inputs.imu
    gps = inputs.gps
    a = filter1.align(inputs, filter1.Filter1Options.from_config(config))
    sl = slice(a.k0, a.k0 + 2000)
    t_lo, t_hi = imu.t_s[sl][0], imu.t_s[sl][-1]
    e = (gps.t_s >= t_lo - 5.0) & (gps.t_s <= t_hi)
    small = copy.copy(inputs)
    small.imu = ImuSeries(imu.t_s[sl], imu.gyro_rads[sl], imu.accel_ms2[sl])
    small.gps = GpsEpochs(gps.t_s[e], gps.vel_ned[:, e], gps.lat_rad[:, e], gps.lon_rad[:, e],
                          gps.height_m[:, e], gps.fix[:, e], gps.sats[:, e],
                          gps.sacc_ms[:, e], gps.hacc_m[:, e])
    smoother.smooth(filter1.run_filter1(small, config))
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drive", type=Path, help="a drive folder (default: simulate)")
    ap.add_argument("--aircraft", type=Path, help="aircraft.toml (default: beside drive)")
    ap.add_argument("--scenario", default="long")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)

    from processing.config import load_aircraft, reference_aircraft
    from processing.ingest.flights import ingest
    from processing.navigation import filter1, smoother
    from processing.navigation.inputs import build_inputs

    with tempfile.TemporaryDirectory() as tmp:
        if args.drive is None:
            out = Path(tmp)
            print(f"simulate {args.scenario} seed {args.seed}: "
                  f"{_simulate(args.scenario, args.seed, out):8.1f} s (child process)")
            drive, aircraft = out / "drive", out / "aircraft.toml"
        else:
            drive = args.drive
            aircraft = args.aircraft or drive.parent / "aircraft.toml"
        cfg = load_aircraft(aircraft) if aircraft.exists() else reference_aircraft()
        t0 = time.perf_counter()
        flight = ingest([drive]).flights[0]
        inputs = build_inputs(flight.streams, cfg)
        t_ingest = time.perf_counter() - t0
        print(f"ingest + inputs:  {t_ingest:8.2f} s   peak RSS {_peak_rss_mb():7.0f} MB   "
              f"({inputs.imu.t_s.size} IMU samples, {inputs.gps.t_s.size} GPS epochs)")
        print(f"kernel warm-up:   {_warm_up(inputs, cfg):8.2f} s   (compile or cache load)")
        t0 = time.perf_counter()
        fwd = filter1.run_filter1(inputs, cfg)
        t_f = time.perf_counter() - t0
        print(f"filter 1:         {t_f:8.2f} s   peak RSS {_peak_rss_mb():7.0f} MB   "
              f"(state size {fwd.store['n']})")
        t0 = time.perf_counter()
        sm = smoother.smooth(fwd)
        t_s = time.perf_counter() - t0
        print(f"smoother:         {t_s:8.2f} s   peak RSS {_peak_rss_mb():7.0f} MB")
        print(f"filter + smoother {t_f + t_s:8.2f} s for {len(sm.table)} rows "
              f"({(sm.table['gps_time_s'].iloc[-1] - sm.table['gps_time_s'].iloc[0]) / 3600:.2f}"
              f" h); innovation RMS (m/s) "
              f"{ {k: round(v, 4) for k, v in fwd.report['innovation_rms_ms'].items()} }")
        assert np.all(np.isfinite(sm.table["vn_ms"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
