"""A worker SIGKILLed in the middle of a job: after a restart the job completes, once, with
no partial or duplicate result."""

from __future__ import annotations

import time

import pytest
from sqlalchemy import func, select

from service.catalog.db import session_scope
from service.catalog.models import Job, Result
from tests.service.conftest import running_stack


@pytest.fixture(params=["embedded", "redis_postgres"])
def slow_stack(request, tmp_path_factory):
    """A stack whose jobs pause 3 s inside the chain, so a kill lands mid-job."""
    with running_stack(request.param, tmp_path_factory.mktemp(f"kill-{request.param}"),
                       job_pause_s=3.0) as s:
        yield s


def wait_running_in_chain(stack, job_id: str, timeout: float = 60.0) -> dict:
    """The dump's job once one of its flights' jobs runs inside the chain."""
    deadline = time.monotonic() + timeout
    with stack.client("reader") as c:
        while time.monotonic() < deadline:
            job = c.get(f"/api/v1/jobs/{job_id}").json()
            if any(k["state"] == "running" and k["stage"] not in ("starting", "ingest")
                   for k in job["children"]):
                return job
            assert job["state"] in ("queued", "running", "waiting"), job
            time.sleep(0.05)
    raise AssertionError(f"job {job_id} never reached the chain: {job}")


def test_sigkilled_worker_job_completes_once_after_restart(slow_stack, sample):
    stack = slow_stack
    up = stack.upload(sample.dump, sample.aircraft).json()
    wait_running_in_chain(stack, up["job_id"])
    stack.kill("worker")
    time.sleep(0.5)
    with stack.client("reader") as c:
        job = c.get(f"/api/v1/jobs/{up['job_id']}").json()
    assert job["state"] == "waiting" and job["children"][0]["state"] == "running", job
    stack.start("worker")
    job = stack.wait_job(up["job_id"], timeout=120)
    assert job["state"] == "succeeded", job
    assert job["attempts"] == 1 and [k["attempts"] for k in job["children"]] == [2]
    child = job["children"][0]["job_id"]
    s = stack.settings
    with session_scope(s.catalog) as db:
        assert db.scalar(select(func.count()).select_from(Job)) == 2  # the dump's, the flight's
        results = list(db.scalars(select(Result)))
    assert len(results) == len(job["flights"]) == 1
    assert all(r.job_id == child and r.storage_key.endswith("-a2") for r in results)
    for r in results:
        flight_dir = s.data_dir / "store" / r.storage_key.rsplit("/", 1)[0]
        assert [p.name for p in flight_dir.iterdir()] == [r.storage_key.rsplit("/", 1)[1]]
        assert (s.data_dir / "store" / r.storage_key / "report.json").is_file()
    assert not any((s.work_dir / "jobs").iterdir())
    time.sleep(2.0)  # a late redelivery of the killed message must not run it again
    with stack.client("reader") as c:
        again = c.get(f"/api/v1/jobs/{up['job_id']}").json()
    assert again["children"][0]["attempts"] == 2 and again["state"] == "succeeded"
