"""Nightly reprocessing: results of an older processing version are redone, current ones are
not touched; old results stay readable until the switch; one run per night across beats."""

from __future__ import annotations

import datetime as dt
import threading

import pytest
from sqlalchemy import select, update

from service import app_logic, jobs
from service.catalog.db import session_scope
from service.catalog.models import Flight, Result
from service.settings import Settings
from tests.service.conftest import make_stack, other_dump

NIGHT = dt.datetime(2030, 1, 10, 3, 0, tzinfo=dt.UTC)
KEEP_DAYS = 10_000  # previous results outlive every night the tests pretend


@pytest.fixture(scope="module")
def archive(tmp_path_factory, sample):
    """A running embedded stack holding two processed dumps."""
    tmp = tmp_path_factory.mktemp("nightly")
    stack = make_stack(tmp, keep_previous_days=KEEP_DAYS)
    try:
        stack.start()
        a = stack.upload(sample.dump, sample.aircraft).json()
        b = stack.upload(*other_dump(tmp)).json()
        fa = stack.wait_job(a["job_id"])["flights"]
        fb = stack.wait_job(b["job_id"])["flights"]
        yield stack, fa[0], fb[0]
    finally:
        stack.stop()


def result_of(stack, flight_id) -> Result:
    with session_scope(stack.settings.catalog) as s:
        fl = s.get(Flight, flight_id)
        return s.get(Result, fl.result_id)


def make_old(stack, flight_id) -> Result:
    """Pretend the flight's current result was made by an older processing version."""
    res = result_of(stack, flight_id)
    with session_scope(stack.settings.catalog) as s:
        s.execute(update(Result).where(Result.id == res.id).values(processing_version="0.0.9"))
    return result_of(stack, flight_id)


def test_older_results_are_reprocessed_and_current_ones_untouched(archive):
    stack, fa, fb = archive
    ctx = app_logic.Context(stack.settings)
    old_a, kept_b = make_old(stack, fa), result_of(stack, fb)
    out = jobs.nightly(ctx, now=NIGHT)
    assert out["ran"] and out["night"] == "2030-01-10" and len(out["jobs"]) == 1
    with stack.client("reader") as c:  # the old result is what readers see until the switch
        assert c.get(f"/api/v1/flights/{fa}/report").status_code == 200
    job = stack.wait_job(out["jobs"][0])
    assert job["state"] == "succeeded" and job["flights"] == [fa]
    new_a, now_b = result_of(stack, fa), result_of(stack, fb)
    assert new_a.id != old_a.id and new_a.processing_version != "0.0.9"
    assert (now_b.id, now_b.created_at, now_b.storage_key) == \
        (kept_b.id, kept_b.created_at, kept_b.storage_key)
    with session_scope(stack.settings.catalog) as s:
        prev = s.get(Result, old_a.id)
    assert prev.state == "previous" and prev.superseded_at is not None
    assert (stack.settings.data_dir / "store" / prev.storage_key / "report.json").is_file()
    with stack.client("reader") as c:
        flights = {f["flight_id"]: f for f in c.get("/api/v1/flights").json()["flights"]}
    assert flights[fa]["current"] and flights[fb]["current"]


def test_one_run_per_night_and_a_missed_night_is_caught_up(archive):
    stack, _, _ = archive
    ctx = app_logic.Context(stack.settings)
    assert not jobs.nightly(ctx, now=NIGHT + dt.timedelta(hours=2))["ran"]
    later = NIGHT + dt.timedelta(days=3, hours=15)  # three nights missed, checked at 18:00
    out = jobs.nightly(ctx, now=later)
    assert out["ran"] and out["night"] == "2030-01-13" and out["jobs"] == []


def test_two_beats_at_once_run_the_night_once(archive):
    stack, _, _ = archive
    results = []

    def beat():
        results.append(jobs.nightly(app_logic.Context(stack.settings),
                                    now=NIGHT + dt.timedelta(days=5)))

    threads = [threading.Thread(target=beat) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(r["ran"] for r in results) == [False, True]


def test_previous_results_removed_after_the_keep_time(archive):
    stack, fa, _ = archive
    ctx = app_logic.Context(stack.settings)
    with session_scope(stack.settings.catalog) as s:
        prev = s.scalars(select(Result).where(Result.state == "previous")).all()
    assert prev
    out = jobs.nightly(ctx, now=dt.datetime.now(dt.UTC) + dt.timedelta(days=KEEP_DAYS + 1))
    assert out["removed_results"] == len(prev)
    for r in prev:
        assert not (stack.settings.data_dir / "store" / r.storage_key).exists()
    with stack.client("reader") as c:
        assert c.get(f"/api/v1/flights/{fa}/report").status_code == 200


def test_reprocess_endpoint_runs_the_same_on_demand(archive):
    stack, _, fb = archive
    make_old(stack, fb)
    with stack.client("admin") as c:
        out = c.post("/api/v1/reprocess", json={}).json()
        assert out["new_jobs"] == 1
        assert stack.wait_job(out["jobs"][0])["flights"] == [fb]
        assert c.post("/api/v1/reprocess", json={}).json()["jobs"] == []
        forced = c.post("/api/v1/reprocess", json={"flight_ids": [fb], "force": True}).json()
        assert forced["new_jobs"] == 1
        assert stack.wait_job(forced["jobs"][0])["state"] == "succeeded"
        r = c.post("/api/v1/reprocess", json={"flight_ids": ["nope"]})
        assert r.status_code == 404


def test_due_night():
    ctx = app_logic.Context(Settings(nightly_hour_utc=2))
    assert jobs.due_night(ctx, dt.datetime(2030, 1, 10, 1, 59, tzinfo=dt.UTC)) == "2030-01-09"
    assert jobs.due_night(ctx, dt.datetime(2030, 1, 10, 2, 0, tzinfo=dt.UTC)) == "2030-01-10"
