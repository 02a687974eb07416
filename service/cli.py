"""The ``flightmet`` command (spec/interface.md, "Command line").

Each subcommand parses its arguments and calls one function of ``processing`` (or, for the
service commands, of ``service``); a bad input ends with a one-line reason on stderr and a
non-zero exit status.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

EXIT_BAD_INPUT = 2


class JsonLogFormatter(logging.Formatter):
    """One JSON object per log line: time, level, logger, message and the extra fields."""

    _skip = set(logging.LogRecord("", 0, "", 0, "", None, None).__dict__) | {"message"}

    def format(self, record: logging.LogRecord) -> str:
        out = {"t": round(record.created, 3), "level": record.levelname,
               "logger": record.name, "msg": record.getMessage()}
        out.update({k: v for k, v in record.__dict__.items() if k not in self._skip})
        return json.dumps(out, default=str)


def _setup_logging(verbose: bool) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLogFormatter())
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        handlers=[handler], force=True)


def cmd_simulate(args) -> int:
    from processing.simulation.run import parse_effects, simulate

    summary = simulate(args.scenario, args.seed, args.out, parse_effects(args.effect),
                       args.undeclared)
    print(json.dumps(summary, indent=2))
    return 0


def cmd_ingest(args) -> int:
    from processing.ingest.flights import ingest, write_ingest

    result = ingest(args.input)
    for d in write_ingest(result, args.out):
        print(d)
    return 0


def cmd_process(args) -> int:
    from processing.pipeline import process
    from processing.soundings import read_sounding

    soundings = [s for path in args.sounding for s in read_sounding(path)]
    for out in process(args.input, args.out, aircraft=args.aircraft, soundings=soundings):
        print(out.folder)
    return 0


def summarise_flight(flight) -> dict:
    """A few figures of an ingested flight, for a person at a terminal."""
    r = flight.report
    imu = flight.streams.get("imu")
    out = {
        "flight_id": flight.flight_id,
        "utc": f"{r['utc_start']} .. {r['utc_end']}",
        "duration_min": round(r["duration_s"] / 60.0, 1),
        "files": r["files"],
        "rows": r["rows"],
        "frames_dropped": r["dropped"],
        "dio_reported_drops": r["dio_frames_dropped"],
        "clock": [f.report.get("clock", {}).get("drift_ppm") for f in flight.files],
    }
    if imu is not None and "gps1" in flight.streams:
        g = flight.streams["gps1"]
        out["max_ground_speed_ms"] = round(float((g["vn_ms"] ** 2 + g["ve_ms"] ** 2).max()
                                                 ** 0.5), 1)
        out["max_height_m"] = round(float(g["height_m"].max()), 1)
    return out


def cmd_demo(args) -> int:
    """Simulate a short flight, read it back and print what was found."""
    from processing.ingest.flights import ingest
    from processing.simulation.run import simulate

    out = Path(args.out or tempfile.mkdtemp(prefix="flightmet-demo-"))
    t0 = time.perf_counter()
    summary = simulate(args.scenario, args.seed, out)
    t1 = time.perf_counter()
    result = ingest(out / "drive")
    t2 = time.perf_counter()
    print(f"simulated '{args.scenario}' (seed {args.seed}) into {out} in {t1 - t0:.1f} s")
    print(f"read the drive in {t2 - t1:.1f} s: {len(result.flights)} flight(s), "
          f"{len(result.report['ignored'])} file(s) ignored")
    for fl in result.flights:
        print(json.dumps(summarise_flight(fl), indent=2))
    del summary
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flightmet", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="log progress (JSON lines)")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="write a simulated drive, truth and aircraft.toml")
    s.add_argument("--scenario", required=True)
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--out", required=True)
    s.add_argument("--effect", action="append", metavar="NAME=VALUE",
                   help="set an effect's magnitude (0 switches it off); repeatable")
    s.add_argument("--undeclared", nargs="+", default=[], metavar="NAME",
                   help="effects present in the data but left out of aircraft.toml")
    s.set_defaults(func=cmd_simulate)

    i = sub.add_parser("ingest", help="decode a drive into per-stream Parquet files")
    i.add_argument("input", nargs="+")
    i.add_argument("--out", required=True)
    i.set_defaults(func=cmd_ingest)

    pr = sub.add_parser("process", help="run the processing chain; one folder per flight")
    pr.add_argument("input", nargs="+")
    pr.add_argument("--aircraft", required=True, help="aircraft.toml")
    pr.add_argument("--out", required=True)
    pr.add_argument("--sounding", action="append", default=[], help="radiosonde file(s)")
    pr.set_defaults(func=cmd_process)

    d = sub.add_parser("demo", help="simulate a short flight and read it back")
    d.add_argument("--scenario", default="short")
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--out")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose)
    from processing.errors import BadInput

    try:
        return args.func(args)
    except (BadInput, FileNotFoundError) as exc:
        print(f"flightmet: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
