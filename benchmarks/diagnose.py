"""Benchmark of ``flightmet diagnose`` (the closed loop) on one flight: time, chain runs, memory.

    python -m benchmarks.diagnose                      # 'long' (4 h), seed 7, two undeclared
    python -m benchmarks.diagnose --drive DIR          # an existing simulation folder
    python -m benchmarks.diagnose --scenario calibration --limit-minutes 30
    python -m benchmarks.diagnose --scenario short --workers 2 --compare-serial

By default the flight carries two undeclared effects (``--effect NAME=VALUE``, repeatable;
each is left out of aircraft.toml). The simulation runs in a child process, so the peak
resident set size printed is that of ingest and the loop alone. Printed: wall and CPU time
(CPU: this process, user + system, which a busy machine does not inflate), chain runs,
executions and seconds per stage (a cached stage costs nothing and is not counted), peak
RSS, what the loop found. ``--limit-minutes`` stops the loop when the time is up and prints
the figures so far, marked as partial. ``--workers N`` probes the candidates of each
iteration in N processes (CPU then includes the workers'); ``--compare-serial`` runs the
loop a second time serially on the same flight and says whether the diagnosis is the same.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path


class TimeUp(RuntimeError):
    """The benchmark's time limit was reached."""


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cpu_s() -> float:
    """CPU seconds of this process and of its waited-for children (the probe workers)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime + c.ru_utime + c.ru_stime


def _simulate(scenario: str, seed: int, out: Path, effects: dict) -> float:
    t0 = time.perf_counter()
    code = ("import sys, json; from processing.simulation.run import simulate; "
            "e = json.loads(sys.argv[4]); simulate(sys.argv[1], int(sys.argv[2]), sys.argv[3], "
            "e, list(e))")
    import json

    subprocess.run([sys.executable, "-c", code, scenario, str(seed), str(out),
                    json.dumps(effects)], check=True)
    return time.perf_counter() - t0


def _effects(pairs: list[str]) -> dict:
    out = {}
    for p in pairs:
        name, _, value = p.partition("=")
        try:
            out[name] = float(value)
        except ValueError as exc:
            raise SystemExit(f"--effect {p!r}: want NAME=VALUE") from exc
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drive", type=Path, help="a simulation folder with drive/ and "
                    "aircraft.toml (default: simulate into --keep or a temporary folder)")
    ap.add_argument("--scenario", default="long")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--effect", action="append", default=None,
                    help="undeclared effect NAME=VALUE (default gps_lag=90, "
                         "probe_alpha_offset=0.5)")
    ap.add_argument("--keep", type=Path, help="simulate into this folder and keep it")
    ap.add_argument("--limit-minutes", type=float, default=None)
    ap.add_argument("--probe-window-minutes", type=float, default=None,
                    help="probe on a window of this length (0: the whole flight; default: "
                         "processing.diagnostics.flight_chain.PROBE_WINDOW_S)")
    ap.add_argument("--workers", type=int, default=1,
                    help="processes probing the candidates of an iteration (default 1)")
    ap.add_argument("--compare-serial", action="store_true",
                    help="rerun the loop serially and compare the diagnoses")
    args = ap.parse_args(argv)
    effects = _effects(args.effect or ["gps_lag=90", "probe_alpha_offset=0.5"])

    import tempfile

    from processing.config import load_aircraft
    from processing.diagnostics.flight_chain import FlightChain
    from processing.diagnostics.run import diagnose_flight, find_truth
    from processing.ingest.flights import ingest

    with tempfile.TemporaryDirectory(prefix="flightmet-bench-") as tmp:
        folder = args.drive or args.keep or Path(tmp)
        if args.drive is None:
            folder.mkdir(parents=True, exist_ok=True)
            print(f"simulate {args.scenario} seed {args.seed} {effects}: "
                  f"{_simulate(args.scenario, args.seed, folder, effects):.1f} s (child)")
        cfg = load_aircraft(folder / "aircraft.toml")
        t0, c0 = time.perf_counter(), _cpu_s()
        flight = ingest(folder / "drive", bus_path=cfg.dbc,
                        min_latency_s=cfg.gps_min_latency_ms / 1e3).flights[0]
        imu = flight.streams["imu"]["gps_time_s"].to_numpy()
        hours = (imu[-1] - imu[0]) / 3600.0
        print(f"ingest: {time.perf_counter() - t0:.1f} s wall, {_cpu_s() - c0:.1f} s CPU; "
              f"flight {flight.flight_id}, {hours:.2f} h; peak RSS {_peak_rss_mb():.0f} MB")
        truth = find_truth(folder / "drive", flight.flight_id, None)
        window = {} if args.probe_window_minutes is None else \
            {"probe_window_s": args.probe_window_minutes * 60.0 or None}
        chain = FlightChain(flight, truth, **window)
        start, cpu0 = time.perf_counter(), _cpu_s()
        limit = args.limit_minutes * 60.0 if args.limit_minutes else None
        inner = FlightChain.run

        def timed_run(self, config, changed=None):
            if limit is not None and time.perf_counter() - start > limit:
                raise TimeUp(f"time limit of {args.limit_minutes:g} min reached")
            return inner(self, config, changed)

        FlightChain.run = timed_run  # the probe window's chain too
        doc, partial = None, ""
        try:
            doc = diagnose_flight(flight, cfg, truth, folder / "diagnosis" / flight.flight_id,
                                  chain=chain, workers=args.workers)
        except TimeUp as exc:
            partial = f" PARTIAL ({exc})"
        wall, cpu = time.perf_counter() - start, _cpu_s() - cpu0
        probe_runs = chain.probe_runs
        print(f"diagnose{partial}: {wall:.1f} s wall, {cpu:.1f} s CPU "
              f"({os.cpu_count()} cores on the machine, {args.workers} probe worker(s)); "
              f"{chain.runs} chain runs "
              f"on the whole flight, {probe_runs} on the probe window; "
              f"peak RSS {_peak_rss_mb():.0f} MB")
        executions, seconds = chain.executions()
        for name in executions:
            print(f"  stage {name:<28} {executions[name]:4d} executions "
                  f"{seconds[name]:9.1f} s")
        if chain.probe_window:
            w = chain.probe_window
            print(f"  probes on the window {w[0]:.0f}-{w[1]:.0f} s ({(w[1] - w[0]) / 60:.0f} min)")
        if doc is not None:
            for it in doc["iterations"]:
                print(f"  found {it['effect']} {it['parameters']} (p = {it['p_value']:.2g})")
            print(f"  final estimates {doc['final_estimates']}; "
                  f"unexplained {[u['stream'] for u in doc['unexplained']]}")
            print(f"  target: <= 300 s on one core: "
                  f"{'met' if cpu <= 300 else 'NOT met'} ({cpu:.0f} s CPU)")
        if args.compare_serial and doc is not None:
            FlightChain.run = inner
            t1, c1 = time.perf_counter(), _cpu_s()
            serial = diagnose_flight(flight, cfg, truth, folder / "serial" / flight.flight_id,
                                     chain=FlightChain(flight, truth, **window), workers=1)
            print(f"serial rerun: {time.perf_counter() - t1:.1f} s wall, "
                  f"{_cpu_s() - c1:.1f} s CPU; diagnosis the same as with "
                  f"{args.workers} worker(s): {_same(doc, serial)}")
    return 0


def _same(a: dict, b: dict) -> str:
    """'yes', or what differs: effects, estimates, statistics, tests and true errors."""
    import json

    keys = ("iterations", "tested", "final_estimates", "unexplained", "final_model")

    def text(d):
        return json.dumps({k: d.get(k) for k in keys}, sort_keys=True, default=str)

    if text(a) == text(b):
        return "yes (iterations, tests, estimates, unexplained: identical)"
    diff = [k for k in keys if json.dumps(a.get(k), sort_keys=True, default=str)
            != json.dumps(b.get(k), sort_keys=True, default=str)]
    return f"NO (differs in {', '.join(diff)})"


if __name__ == "__main__":
    raise SystemExit(main())
