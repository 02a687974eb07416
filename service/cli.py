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
                       args.undeclared, mismatch=args.mismatch)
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
        print(stage_summary(out.report.get("stages", {})))
    return 0


def stage_summary(stages: dict) -> str:
    """One line per stage: ``  name  status  reason; reason``."""
    width = max((len(n) for n in stages), default=0)
    return "\n".join(f"  {n:<{width}}  {s['status']:<8}  {'; '.join(s['reasons'])}".rstrip()
                     for n, s in stages.items())


def cmd_diagnose(args) -> int:
    from processing.diagnostics.run import diagnose
    from processing.soundings import read_sounding

    soundings = [s for path in args.sounding for s in read_sounding(path)]
    for doc in diagnose(args.input, args.report, aircraft=args.aircraft,
                        truth_dir=args.truth, alpha=args.alpha, soundings=soundings,
                        workers=args.workers):
        added = ", ".join(f"{it['effect']} {it['parameters']}" for it in doc["iterations"])
        blind = ", ".join(u["effect"] for u in doc.get("untestable", []))
        weak = ", ".join(f"{d['effect']} (only from {d['detectable_from']:.3g} "
                         f"{d['parameter']})" for d in doc.get("detection_limits", []))
        print(f"{doc['flight_id']}: {added or 'no effect added'}; "
              f"unexplained: {len(doc['unexplained'])} stream(s)"
              + (f"; not testable on this flight: {blind}" if blind else "")
              + (f"; not found, and this flight could not have found: {weak}" if weak else ""))
    return 0


def cmd_export(args) -> int:
    from processing.export_netcdf import export_flight

    attrs = dict(a.split("=", 1) for a in args.attr if "=" in a)
    bad = [a for a in args.attr if "=" not in a]
    if bad:
        print(f"flightmet: --attr needs KEY=VALUE, got {bad[0]!r}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(export_flight(args.flight_dir, args.out, attrs))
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


def _settings(args):
    """The service settings, with ``--data``/``--host``/``--port`` overriding the environment."""
    from service.settings import Settings

    overrides = {k: v for k, v in (("data_dir", getattr(args, "data", None)),
                                   ("host", getattr(args, "host", None)),
                                   ("port", getattr(args, "port", None))) if v is not None}
    return Settings(**overrides)


def cmd_up(args) -> int:
    """API, worker and beat on this machine with no external services."""
    from service.up import prepare_sample, run

    if args.prepare:
        seconds = prepare_sample(_settings(args))
        print(f"flightmet up: sample flight and compiled code ready in {seconds:.0f} s")
        return 0
    return run(_settings(args), sample=not args.no_sample)


def _existing_catalog(args) -> str:
    """The catalog URL of an existing installation, or ServiceError saying why not."""
    from service.catalog.db import CatalogUnavailable, require_catalog
    from service.errors import ServiceError

    url = _settings(args).catalog
    try:
        require_catalog(url)
    except CatalogUnavailable as exc:
        raise ServiceError(str(exc)) from exc
    return url


def cmd_token_create(args) -> int:
    from service.auth import create_token

    print(create_token(_existing_catalog(args), args.role, args.name))
    return 0


def cmd_token_list(args) -> int:
    from service.auth import list_tokens

    for t in list_tokens(_existing_catalog(args)):
        state = f"revoked {t['revoked_at']:%Y-%m-%d %H:%M}" if t["revoked_at"] else "active"
        print(f"{t['id']:>5}  {t['role']:<8}  {state:<24}  {t['created_at']:%Y-%m-%d}  "
              f"{t['name']}")
    return 0


def cmd_token_revoke(args) -> int:
    from service.auth import revoke_token

    t = revoke_token(_existing_catalog(args), args.id)
    print(f"token {t['id']} ({t['role']}, {t['name'] or 'no name'}) revoked")
    return 0


def cmd_migrate(args) -> int:
    from service.catalog.db import migrate

    settings = _settings(args)
    migrate(settings.catalog, args.revision)
    print(f"catalog at {args.revision}: {settings.catalog.split('@')[-1]}")
    return 0


def cmd_reprocess(args) -> int:
    from service.app_logic import Context, reprocess

    out = reprocess(Context(_settings(args)), args.flight or None, args.force)
    print(json.dumps(out, indent=2))
    return 0


def _add_service_commands(sub) -> None:
    u = sub.add_parser("up", help="the service on one machine (API, worker, beat)")
    u.add_argument("--host")
    u.add_argument("--port", type=int)
    u.add_argument("--data", help="data folder (catalog, broker, storage)")
    u.add_argument("--no-sample", action="store_true", help="do not load the sample flight")
    u.add_argument("--prepare", action="store_true",
                   help="only build the sample flight and the compiled code (install time)")
    u.set_defaults(func=cmd_up)

    t = sub.add_parser("token", help="API tokens")
    tsub = t.add_subparsers(dest="token_command", required=True)
    tc = tsub.add_parser("create", help="print a new API token")
    tc.add_argument("--role", required=True, choices=("reader", "uploader", "admin"))
    tc.add_argument("--name", default="", help="who or what the token is for")
    tc.add_argument("--data", help="data folder of an embedded installation")
    tc.set_defaults(func=cmd_token_create)
    tl = tsub.add_parser("list", help="list tokens (id, role, state, name)")
    tl.add_argument("--data", help="data folder of an embedded installation")
    tl.set_defaults(func=cmd_token_list)
    tr = tsub.add_parser("revoke", help="revoke a token by its id (see token list)")
    tr.add_argument("id", type=int)
    tr.add_argument("--data", help="data folder of an embedded installation")
    tr.set_defaults(func=cmd_token_revoke)

    m = sub.add_parser("migrate", help="bring the catalog database to the newest schema")
    m.add_argument("--revision", default="head")
    m.add_argument("--data", help="data folder of an embedded installation")
    m.set_defaults(func=cmd_migrate)

    r = sub.add_parser("reprocess", help="queue the archive's stale results for reprocessing")
    r.add_argument("--flight", action="append", default=[], help="only this flight")
    r.add_argument("--force", action="store_true", help="also results that are current")
    r.add_argument("--data", help="data folder of an embedded installation")
    r.set_defaults(func=cmd_reprocess)


def _positive_int(text: str) -> int:
    """An argument that must be a whole number of at least 1."""
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"want a whole number, got {text!r}") from exc
    if value < 1:
        raise argparse.ArgumentTypeError(f"want at least 1, got {value}")
    return value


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
    s.add_argument("--mismatch", action="store_true",
                   help="draw the noise processes, turbulence and declaration errors per seed "
                        "so they differ from the filters' models (docs/simulator.md)")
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

    dg = sub.add_parser("diagnose", help="closed loop: find, add and report missing effects")
    dg.add_argument("input", nargs="+")
    dg.add_argument("--aircraft", required=True, help="aircraft.toml")
    dg.add_argument("--report", required=True, help="report folder")
    dg.add_argument("--sounding", action="append", default=[],
                    help="radiosonde file(s): the report compares with them before and after")
    dg.add_argument("--truth", help="truth folder of a simulated drive (found by default)")
    dg.add_argument("--alpha", type=float, default=0.01,
                    help="false-alarm probability per iteration (default 0.01)")
    dg.add_argument("--workers", type=_positive_int, default=1, metavar="N",
                    help="processes probing the candidates of each iteration in parallel "
                         "(default 1: serial; the diagnosis is the same)")
    dg.set_defaults(func=cmd_diagnose)

    ex = sub.add_parser("export", help="write one processed flight as a CF netCDF file")
    ex.add_argument("flight_dir", metavar="FLIGHT_DIR",
                    help="one flight's folder as `flightmet process` writes it")
    ex.add_argument("--format", choices=("netcdf",), default="netcdf")
    ex.add_argument("--out", required=True, help="the .nc file to write")
    ex.add_argument("--attr", action="append", default=[], metavar="KEY=VALUE",
                    help="a global attribute (institution, creator_name, project, license...)")
    ex.set_defaults(func=cmd_export)

    d = sub.add_parser("demo", help="simulate a short flight and read it back")
    d.add_argument("--scenario", default="short")
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--out")
    d.set_defaults(func=cmd_demo)
    _add_service_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose)
    from processing.errors import BadInput
    from service.errors import ServiceError

    try:
        return args.func(args)
    except (BadInput, ServiceError, FileNotFoundError) as exc:
        print(f"flightmet: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
