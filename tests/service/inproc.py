"""An in-process API over a fresh data folder, with jobs recorded instead of sent."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from fastapi.testclient import TestClient

from service import app_logic
from service.api import create_app
from service.auth import create_token
from service.catalog.db import migrate
from service.settings import Settings


@dataclass
class InProc:
    settings: Settings
    ctx: app_logic.Context
    client: TestClient
    tokens: dict
    sent: list = field(default_factory=list)

    def headers(self, role: str | None) -> dict:
        return {"Authorization": f"Bearer {self.tokens[role]}"} if role else {}


def make_inproc(tmp: Path, **overrides) -> InProc:
    settings = Settings(data_dir=tmp, **overrides)
    migrate(settings.catalog)
    sent: list = []
    ctx = app_logic.Context(settings, send=sent.append)
    tokens = {r: create_token(settings.catalog, r) for r in ("reader", "uploader", "admin")}
    client = TestClient(create_app(settings, ctx), raise_server_exceptions=False)
    return InProc(settings, ctx, client, tokens, sent)


PRODUCT_META = {"processing_version": None, "config_hash": "c" * 64, "dump_hash": "d" * 64}


def add_result(api: InProc, flight_id: str, day: str, tables: dict, documents: dict,
               **flight) -> None:
    """A succeeded job's result of one flight in the catalog and storage: Parquet products
    (``tables``, with time columns added) and JSON ``documents``; ``flight`` sets the
    Flight row's times and position (default: now, no position)."""
    import json

    from processing.provenance import PROCESSING_VERSION, with_time_columns, write_product
    from service.catalog.db import session_scope
    from service.catalog.models import Dump, Flight, Job, Result, utcnow

    key = f"results/{PROCESSING_VERSION}/cfg/{day}/{flight_id}/job-a1"
    folder = api.settings.data_dir / "store" / key
    meta = {**PRODUCT_META, "processing_version": PROCESSING_VERSION}
    for name, table in tables.items():
        write_product(with_time_columns(table), folder / f"{name}.parquet", meta)
    for name, doc in documents.items():
        (folder / f"{name}.json").write_text(json.dumps(doc))
    with session_scope(api.settings.catalog) as s:
        s.add(Dump(id="d" * 64, filename="x.BLF", size_bytes=1, storage_key="dumps/x"))
        s.add(Job(id="job", dump_id="d" * 64, processing_version=PROCESSING_VERSION,
                  config_hash="c" * 64, job_key="k", state="succeeded"))
        s.flush()
        s.add(Result(id=1, flight_id=flight_id, job_id="job", dump_id="d" * 64,
                     processing_version=PROCESSING_VERSION, config_hash="c" * 64,
                     storage_key=key, products=list(tables), documents=list(documents)))
        flight.setdefault("utc_start", utcnow())
        flight.setdefault("utc_end", utcnow())
        flight.setdefault("source_flight_id", flight_id)
        flight.setdefault("group_id", flight_id)
        s.add(Flight(id=flight_id, dump_id="d" * 64, aircraft="test", result_id=1, **flight))


def drain(api: InProc, job_id: str, limit: int = 50) -> None:
    """Run ``job_id`` here, then every job it sent (its flights'), as workers would."""
    from service import jobs

    start = len(api.sent)
    jobs.execute(api.ctx, jobs.claim(api.ctx, job_id))
    for _ in range(limit):
        if len(api.sent) == start:
            return
        child = api.sent[start]
        start += 1
        assert jobs.run_job(api.ctx, child) == "done", child
    raise AssertionError(f"more than {limit} jobs sent while draining {job_id}")
