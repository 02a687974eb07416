"""``flightmet process``: a dump through the whole chain, one output folder per flight.

The same function serves the command line and the worker job, so both write the same bytes.
Each flight's folder is built in a staging folder beside it and renamed into place when
complete; a reader sees the old complete folder or the new complete folder, never a mix.

Stages run in order on each flight (:func:`default_stages`); each takes the flight's state
(ingested streams, configuration, the products and residual tables made so far) and adds
to it, and records its verdict in ``report["stages"]`` (:mod:`processing.stage_health`).
"""

from __future__ import annotations

import inspect
import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from processing import stage_health
from processing.config import AircraftConfig, load_aircraft, reference_aircraft
from processing.ingest.flights import Flight, IngestResult, ingest
from processing.navigation.clock_offset import restamp
from processing.provenance import (
    PROCESSING_VERSION,
    dump_hash,
    with_time_columns,
    write_json_atomic,
    write_product,
)
from processing.stage_health import StageHealth

log = logging.getLogger(__name__)

Progress = Callable[[float, str], None]


@dataclass
class FlightState:
    """What the chain knows about one flight as it runs."""

    flight: Flight
    config: AircraftConfig
    soundings: list = field(default_factory=list)
    products: dict[str, pd.DataFrame] = field(default_factory=dict)
    residuals: dict[str, pd.DataFrame] = field(default_factory=dict)
    documents: dict[str, dict] = field(default_factory=dict)
    report: dict = field(default_factory=dict)
    #: the running stage reports how far it is (0..1) through this, when set by run_flight
    stage_progress: Callable[[float], None] | None = None


def default_stages() -> list[tuple[str, Callable[[FlightState, str], None]]]:
    """The chain in running order (:data:`processing.stages.STAGES`): (name, function);
    each function mutates a FlightState.

    A stage whose input is missing (no ADP stream, no navigation) records why in the report
    instead of failing the flight.
    """
    from processing.stages import STAGES

    return [(s.name, requires(s.load(), s.needs_product, s.needs_stream)) for s in STAGES]


def requires(func, product: str | None, stream: str | None):
    """Wrap a stage so that it is skipped, with the reason, when its input is missing."""

    def stage(state: FlightState, name: str) -> None:
        if product is not None and product not in state.products:
            stage_health.skipped(state.report, name, f"no {product} product")
            return
        if stream is not None and stream not in state.flight.streams:
            stage_health.skipped(state.report, name, f"no {stream} stream")
            return
        if "name" in inspect.signature(func).parameters:
            func(state, name=name)
        else:
            func(state)
        # A stage that says nothing about itself has no checks: ok by default.
        state.report.setdefault("stages", {}).setdefault(name, StageHealth().as_dict())

    stage.__name__ = func.__name__
    return stage


@dataclass
class FlightOutput:
    flight_id: str
    folder: Path
    products: list[str]
    report: dict


def _publish(staging: Path, final: Path) -> None:
    """Swap a complete staging folder into place (old one kept until the new is there)."""
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(staging, final)
    if old.exists():
        shutil.rmtree(old)


def run_flight(state: FlightState, progress: Progress | None = None) -> None:
    """Run every stage on one flight, timing each."""
    timings = {}
    stages = default_stages()
    for k, (name, func) in enumerate(stages):
        if progress:
            progress(k / max(len(stages), 1), name)
            state.stage_progress = (lambda f, k=k, name=name:
                                    progress((k + min(max(f, 0.0), 1.0)) / len(stages), name))
        t0 = time.perf_counter()
        func(state, name)
        timings[name] = round(time.perf_counter() - t0, 3)
        verdict = state.report["stages"][name]
        log.info("stage done", extra={"flight": state.flight.flight_id, "stage": name,
                                      "seconds": timings[name], "status": verdict["status"]})
    state.report["stage_seconds"] = timings
    state.report["status"] = stage_health.worst(state.report["stages"])
    state.report["warnings"] = stage_health.warnings(state.report["stages"])


def write_flight(state: FlightState, out_dir: Path, meta: dict) -> FlightOutput:
    """Write a flight's products, residual tables and reports, staged then renamed."""
    fid = state.flight.flight_id
    final = out_dir / fid
    staging = out_dir / f".staging-{fid}-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    written = []
    products = {k: v.copy() for k, v in state.products.items()}
    restamp(products, state.report.get("navigation", {}).get("clock", {}))
    for name, table in products.items():
        write_product(with_time_columns(table), staging / f"{name}.parquet",
                      {**meta, "product": name})
        written.append(name)
    for name, table in state.residuals.items():
        write_product(table, staging / "residuals" / f"{name}.parquet",
                      {**meta, "residual": name})
    for name, doc in state.documents.items():
        write_json_atomic(doc, staging / f"{name}.json")
    report = {
        "flight_id": fid,
        "processing_version": PROCESSING_VERSION,
        "config_hash": meta["config_hash"],
        "dump_hash": meta["dump_hash"],
        "aircraft": state.config.as_dict(),
        "model_included": {k: v for k, v in state.config.model.items()},
        "ingest": state.flight.report,
        **state.report,
        "products": written,
    }
    write_json_atomic(report, staging / "report.json")
    _write_plots(state, staging)
    _publish(staging, final)
    return FlightOutput(fid, final, written, report)


def _write_plots(state: FlightState, folder: Path) -> None:
    """PNG figures of the documents that have them."""
    if "radiosonde" in state.documents:
        from processing.radiosonde import write_plots

        write_plots(state.documents["radiosonde"], folder / "plots")
    if "turbulence" in state.documents:
        from processing.turbulence import write_plots as turbulence_plots

        turbulence_plots(state.documents["turbulence"], folder / "plots")


def process(input_paths, out_dir: str | Path, aircraft: AircraftConfig | str | Path | None = None,
            soundings: list | None = None, progress: Progress | None = None,
            ingested: IngestResult | None = None) -> list[FlightOutput]:
    """Ingest an input and run the chain on every flight found; returns what was written."""
    out_dir = Path(out_dir)
    if aircraft is None:
        cfg = reference_aircraft()
    elif isinstance(aircraft, AircraftConfig):
        cfg = aircraft
    else:
        cfg = load_aircraft(aircraft)
    result = ingested or ingest(input_paths, bus_path=cfg.dbc,
                                min_latency_s=cfg.gps_min_latency_ms / 1000.0)
    meta = {
        "processing_version": PROCESSING_VERSION,
        "config_hash": cfg.config_hash(),
        "dump_hash": dump_hash(input_paths),
    }
    outputs = []
    n = len(result.flights)
    for i, flight in enumerate(result.flights):
        state = FlightState(flight, cfg, list(soundings or []))

        def flight_progress(frac, stage, i=i):
            if progress:
                progress((i + frac) / n, stage)

        run_flight(state, flight_progress)
        outputs.append(write_flight(state, out_dir, meta))
    if progress:
        progress(1.0, "done")
    return outputs
