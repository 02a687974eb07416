"""Flight identity: two dumps never share a flight row; copies of one flight are linked and
the complete, longer one stands for them; every dump stays reachable and reprocessed.

Dumps are real (tests/busgen.py logs, ingested by the real reader); the chain itself is not
run: what is under test is what the catalog records and switches.
"""

from __future__ import annotations

import pytest
from sqlalchemy import select, update

from processing.ingest.flights import ingest
from processing.provenance import PROCESSING_VERSION
from service import app_logic, jobs
from service.catalog.db import session_scope
from service.catalog.models import Dump, Flight, Job, Result
from service.storage import file_sha256_and_size
from tests.service.conftest import busgen_dump
from tests.service.inproc import make_inproc

OTHER_AIRCRAFT = b"""[aircraft]
name = "second aircraft"
[positions]
gps1 = [-4.0, -9.0, -0.6]
gps2 = [-4.0, 9.0, -0.6]
probe = [-2.6, 8.4, 0.4]
"""


def upload(api, path, aircraft: bytes | None = None) -> dict:
    files = {"file": (path.name, path.read_bytes())}
    if aircraft:
        files["aircraft"] = ("aircraft.toml", aircraft)
    r = api.client.post("/api/v1/uploads", files=files, headers=api.headers("uploader"))
    assert r.status_code == 202, r.text
    return r.json()


def run_catalog_side(api, job_id: str) -> list[str]:
    """What a worker records for a job, with the chain's folders replaced by one product."""
    ctx = api.ctx
    c = jobs.claim(ctx, job_id)
    with session_scope(ctx.catalog) as s:
        job = s.get(Job, job_id)
        dump = s.get(Dump, job.dump_id)
    local = ctx.storage.path(dump.storage_key)
    result = ingest([local])
    keys = jobs.record_flights(ctx, dump, app_logic.config_for(ctx, job.aircraft_sha256),
                               result)
    published = [jobs.Published(k, f"results/x/{k}/{job_id}", ["wind"], ["report"])
                 for k in keys.values()]
    jobs.switch(ctx, c, job, published)
    return list(keys.values())


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("identity")
    api = make_inproc(tmp / "data")
    full = busgen_dump(tmp / "a" / "04300200.BLF", seconds=60, seed=0)
    other = busgen_dump(tmp / "b" / "04300200.BLF", seconds=60, seed=1)
    cut = tmp / "c" / "04300200.BLF"
    cut.parent.mkdir()
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # a power cut: half the file
    # The truncated copy arrives first; the complete one must still win.
    ups = {"cut": upload(api, cut), "full": upload(api, full),
           "other": upload(api, other, OTHER_AIRCRAFT)}
    flights = {name: run_catalog_side(api, u["job_id"]) for name, u in ups.items()}
    return api, ups, flights


def test_same_start_second_in_three_dumps_gives_three_flights(archive):
    api, ups, flights = archive
    assert len({d["dump_id"] for d in ups.values()}) == 3
    ids = [f for fl in flights.values() for f in fl]
    assert len(ids) == len(set(ids)) == 3
    with session_scope(api.settings.catalog) as s:
        rows = {f.id: f for f in s.scalars(select(Flight))}
    assert len({r.source_flight_id for r in rows.values()}) == 1  # the same start second
    for name, (fid,) in flights.items():
        assert rows[fid].dump_id == ups[name]["dump_id"]


def test_copies_are_linked_and_the_complete_longer_copy_wins(archive):
    api, _, flights = archive
    (cut,), (full,), (other,) = flights["cut"], flights["full"], flights["other"]
    h = api.headers("reader")
    listing = api.client.get("/api/v1/flights", headers=h).json()
    assert listing["total"] == 2 and {f["flight_id"] for f in listing["flights"]} == {full, other}
    primary = next(f for f in listing["flights"] if f["flight_id"] == full)
    assert primary["copies"] == [cut] and primary["complete"] and primary["primary"]
    copy = api.client.get(f"/api/v1/flights/{cut}", headers=h).json()
    assert copy["group_id"] == primary["group_id"] and not copy["primary"]
    assert not copy["complete"] and copy["duration_s"] < primary["duration_s"]
    alone = api.client.get(f"/api/v1/flights/{other}", headers=h).json()
    assert alone["copies"] == [] and alone["primary"] and alone["aircraft"] == "second aircraft"
    every = api.client.get("/api/v1/flights", params={"copies": "true"}, headers=h).json()
    assert every["total"] == 3


def test_every_copy_keeps_its_own_result_and_provenance(archive):
    api, ups, flights = archive
    with session_scope(api.settings.catalog) as s:
        for name, (fid,) in flights.items():
            fl = s.get(Flight, fid)
            res = s.get(Result, fl.result_id)
            assert res.flight_id == fid and res.dump_id == ups[name]["dump_id"] == fl.dump_id


def test_every_dump_stays_in_nightly_reprocessing(archive):
    api, ups, flights = archive
    ctx = api.ctx
    assert app_logic.stale_dumps(ctx) == []
    with session_scope(ctx.catalog) as s:
        s.execute(update(Result).values(processing_version="0.0.1"))
    try:
        assert app_logic.stale_dumps(ctx) == sorted(u["dump_id"] for u in ups.values())
    finally:
        with session_scope(ctx.catalog) as s:
            s.execute(update(Result).values(processing_version=PROCESSING_VERSION))


def test_a_job_is_not_already_current_because_another_dump_shares_its_start(archive, tmp_path):
    api, _, _ = archive
    third = busgen_dump(tmp_path / "04300200.BLF", seconds=40, seed=7)
    up = upload(api, third, OTHER_AIRCRAFT.replace(b"second", b"third"))
    with session_scope(api.settings.catalog) as s:
        job = s.get(Job, up["job_id"])
    assert jobs.already_current(api.ctx, job) is None
    assert file_sha256_and_size(third)[0] == up["dump_id"]
