"""A dump's job fans out into one job per flight (in process, jobs run by hand): the dump's
job waits, lists its flights' jobs and ends with them; a retried dump's job makes no second
set of flights' jobs; a failed flight fails the dump's job while the other flight's result
stands; the reaper ends a dump's job whose flights' jobs ended without ending it."""

from __future__ import annotations

import socket
import subprocess

import pytest
from sqlalchemy import func, select, update

from service import fanout, jobs
from service.catalog.db import session_scope
from service.catalog.models import Job, Result
from tests.service.conftest import two_flight_dump
from tests.service.inproc import make_inproc


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return two_flight_dump(tmp_path_factory.mktemp("two"), seconds=20.0)


def start(tmp_path, drive):
    api = make_inproc(tmp_path / "data")
    r = api.client.post("/api/v1/uploads", files={"file": (drive.name, drive.read_bytes())},
                        headers=api.headers("uploader"))
    assert r.status_code == 202, r.text
    return api, r.json()["job_id"]


def get(api, path: str, **params) -> dict:
    r = api.client.get(f"/api/v1{path}", params=params, headers=api.headers("reader"))
    assert r.status_code == 200, r.text
    return r.json()


def count(api, model, *where) -> int:
    with session_scope(api.settings.catalog) as s:
        return s.scalar(select(func.count()).select_from(model).where(*where))


def test_a_dump_of_two_flights_waits_for_two_flights_jobs(tmp_path, drive):
    api, job_id = start(tmp_path, drive)
    jobs.execute(api.ctx, jobs.claim(api.ctx, job_id))
    job = get(api, f"/jobs/{job_id}")
    assert job["state"] == "waiting" and len(job["flights"]) == 2, job
    kids = job["children"]
    assert [k["flight_id"] for k in kids] == sorted(job["flights"])
    assert all(k["state"] == "queued" for k in kids) and api.sent[1:] == [
        k["job_id"] for k in kids]
    assert get(api, "/jobs")["total"] == 1  # the listing shows dumps' jobs
    assert [f["state"] for f in get(api, "/flights")["flights"]] == ["queued", "queued"]

    assert jobs.run_job(api.ctx, kids[0]["job_id"]) == "done"
    job = get(api, f"/jobs/{job_id}")
    assert job["state"] == "waiting" and 0.5 < job["progress"] < 1.0, job
    assert job["stages"]["navigation"] == 0.0  # the least over its flights
    states = {f["flight_id"]: (f["state"], bool(f["products"]))
              for f in get(api, "/flights")["flights"]}
    assert states == {kids[0]["flight_id"]: ("succeeded", True),
                      kids[1]["flight_id"]: ("queued", False)}

    assert jobs.run_job(api.ctx, kids[1]["job_id"]) == "done"
    job = get(api, f"/jobs/{job_id}")
    assert job["state"] == "succeeded" and job["progress"] == 1.0, job
    assert [k["state"] for k in job["children"]] == ["succeeded", "succeeded"]
    assert job["stages"]["ingest"] == job["stages"]["navigation"] == 1.0, job["stages"]
    assert job["warnings"] == [w for k in job["children"] for w in k["warnings"]]
    for k in job["children"]:  # one result per flight, from its flight's job
        assert count(api, Result, Result.job_id == k["job_id"],
                     Result.flight_id == k["flight_id"]) == 1
    assert get(api, "/jobs", state="succeeded")["total"] == 1
    # The same dump again: the same job; its flights are current.
    again = api.client.post("/api/v1/uploads", files={"file": (drive.name, drive.read_bytes())},
                            headers=api.headers("uploader")).json()
    assert again["job_id"] == job_id and not again["new_job"]


def test_a_retried_dumps_job_finds_its_flights_jobs(tmp_path, drive):
    api, job_id = start(tmp_path, drive)
    jobs.execute(api.ctx, jobs.claim(api.ctx, job_id))
    kids = [k["job_id"] for k in get(api, f"/jobs/{job_id}")["children"]]
    jobs.run_job(api.ctx, kids[0])
    # The dump's worker "died" after fanning out and before the catalog said so.
    dead = subprocess.Popen(["true"])
    dead.wait()
    with session_scope(api.settings.catalog) as s:
        s.execute(update(Job).where(Job.id == job_id).values(
            state="running", worker=f"{socket.gethostname()}:{dead.pid}:a1"))
    assert jobs.reap(api.ctx)["requeued"] == [job_id]
    sent = len(api.sent)
    c = jobs.claim(api.ctx, job_id)
    assert c.attempt == 2
    jobs.execute(api.ctx, c)
    assert count(api, Job, Job.parent_id == job_id) == 2
    assert len(api.sent) == sent  # both flights' jobs had been sent already
    job = get(api, f"/jobs/{job_id}")
    assert job["state"] == "waiting"
    assert [k["state"] for k in job["children"]] == ["succeeded", "queued"]
    jobs.run_job(api.ctx, kids[1])
    job = get(api, f"/jobs/{job_id}")
    assert job["state"] == "succeeded" and [k["attempts"] for k in job["children"]] == [1, 1]


def test_a_failed_flight_fails_the_dumps_job_and_the_other_flight_stands(tmp_path, drive):
    api, job_id = start(tmp_path, drive)
    jobs.execute(api.ctx, jobs.claim(api.ctx, job_id))
    kids = get(api, f"/jobs/{job_id}")["children"]
    jobs.run_job(api.ctx, kids[0]["job_id"])
    c = jobs.claim(api.ctx, kids[1]["job_id"])
    jobs.fail(api.ctx, c, "bad_input", 422, "frame 12: field x out of range")
    jobs.settle_parent(api.ctx, c)
    job = get(api, f"/jobs/{job_id}")
    assert job["state"] == "failed", job
    err = job["error"]
    assert err["code"] == "flights_failed" and err["status"] == 422
    assert err["message"].startswith("1 of 2 flights failed: ")
    assert kids[1]["flight_id"] in err["message"] and "frame 12" in err["message"]
    assert [d["job_id"] for d in err["details"]["failed"]] == [kids[1]["job_id"]]
    ok = get(api, f"/flights/{kids[0]['flight_id']}")
    assert ok["state"] == "succeeded" and ok["products"]
    assert get(api, f"/flights/{kids[1]['flight_id']}")["state"] == "failed"


def test_the_reaper_ends_a_dumps_job_whose_flights_jobs_ended(tmp_path, drive):
    api, job_id = start(tmp_path, drive)
    jobs.execute(api.ctx, jobs.claim(api.ctx, job_id))
    with session_scope(api.settings.catalog) as s:  # ended, the worker lost before settling
        s.execute(update(Job).where(Job.parent_id == job_id).values(state="succeeded"))
    assert get(api, f"/jobs/{job_id}")["state"] == "waiting"
    assert jobs.reap(api.ctx)["settled"] == [job_id]
    assert get(api, f"/jobs/{job_id}")["state"] == "succeeded"
    assert fanout.settle(api.ctx, job_id) is None  # once


def test_on_postgresql_a_new_job_is_sent_at_once(tmp_path, drive):
    """insert-on-conflict says whether it inserted on PostgreSQL too, so a new job (and each
    flight's job) is sent when made, not left for the reaper's pass."""
    from tests.service.conftest import postgres_database, require_services

    require_services()
    url, drop = postgres_database()
    try:
        api = make_inproc(tmp_path / "data", catalog_url=url)
        files = {"file": (drive.name, drive.read_bytes())}
        r = api.client.post("/api/v1/uploads", files=files, headers=api.headers("uploader"))
        up = r.json()
        assert up["new_job"] and api.sent == [up["job_id"]], up
        again = api.client.post("/api/v1/uploads", files=files,
                                headers=api.headers("uploader")).json()
        assert again["job_id"] == up["job_id"] and not again["new_job"]
        assert api.sent == [up["job_id"]]
        forced = api.client.post("/api/v1/uploads", files=files, params={"reprocess": "true"},
                                 headers=api.headers("uploader")).json()
        assert forced["new_job"] and api.sent == [up["job_id"], forced["job_id"]]
        jobs.execute(api.ctx, jobs.claim(api.ctx, up["job_id"]))
        kids = [k["job_id"] for k in get(api, f"/jobs/{up['job_id']}")["children"]]
        assert len(kids) == 2 and api.sent[2:] == kids
    finally:
        from service.catalog.db import dispose_all

        dispose_all()
        drop()
