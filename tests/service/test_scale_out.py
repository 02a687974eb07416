"""Scale-out for real: PostgreSQL catalog, RabbitMQ or Redis broker, object storage over the
S3 protocol (moto's server on 127.0.0.1, through s3fs: the code path of production S3), and
two worker "hosts" with their own scratch folders that share only broker, catalog and store.

Two dumps are processed on the two hosts; then a worker is SIGKILLed mid-job and the job is
taken over by the other host within 30 s, completing once. A dump of two flights runs as two
flights' jobs on the two hosts at once; a SIGKILL of one of their workers re-queues that
flight's job within 30 s and the other flight's job is not run again.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
import time
import uuid

import httpx
import pandas as pd
import pytest
from sqlalchemy import func, select

from service.catalog.db import session_scope
from service.catalog.models import Job, Result
from service.up import prepare
from tests.service.conftest import (
    FAST,
    REDIS_URL,
    Stack,
    free_port,
    other_dump,
    postgres_database,
    require_services,
    two_flight_dump,
)

AMQP_URL = "amqp://guest:guest@127.0.0.1:5672//"
RECOVERY_LIMIT_S = 30.0


@contextlib.contextmanager
def s3_server():
    """moto's S3 server on a free port, its endpoint in the environment fsspec reads."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                             str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    env = {"FSSPEC_S3_ENDPOINT_URL": endpoint, "AWS_ENDPOINT_URL": endpoint,
           "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                httpx.get(endpoint, timeout=1)
                break
            except httpx.TransportError:
                time.sleep(0.2)
        import s3fs

        yield s3fs.S3FileSystem(endpoint_url=endpoint)
    finally:
        proc.terminate()
        proc.wait(10)
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def require_rabbitmq() -> None:
    import socket

    try:
        socket.create_connection(("127.0.0.1", 5672), timeout=1).close()
    except OSError:
        if os.environ.get("CI"):
            raise
        pytest.skip("RabbitMQ not reachable on 127.0.0.1:5672; CI runs this test")


@pytest.fixture(params=["rabbitmq", "redis"])
def hosts(request, tmp_path):
    """Host A (API, worker, beat) and host B (a worker), each with its own data folder."""
    require_services()
    if request.param == "rabbitmq":
        require_rabbitmq()
    broker = AMQP_URL if request.param == "rabbitmq" else REDIS_URL
    url, drop = postgres_database()
    bucket = f"flightmet-{uuid.uuid4().hex[:8]}"
    with s3_server() as fs:
        fs.mkdir(bucket)
        shared = {**FAST, "catalog_url": url, "broker_url": broker,
                  "storage_url": f"s3://{bucket}/archive", "worker_concurrency": 1,
                  "queue": f"flightmet-{uuid.uuid4().hex[:8]}", "job_pause_s": 1.0}
        from service.settings import Settings

        a = Stack(Settings(data_dir=tmp_path / "host-a", port=free_port(), node_name="host-a",
                           **shared))
        b = Stack(Settings(data_dir=tmp_path / "host-b", port=free_port(), node_name="host-b",
                           **shared))
        prepare(a.settings)
        b.settings.work_dir.mkdir(parents=True)
        from service.auth import create_token

        for role in ("reader", "uploader", "admin"):
            a.tokens[role] = create_token(url, role)
        try:
            a.start()
            b.start("worker")
            yield a, b, bucket, fs
        finally:
            a.stop()
            b.stop()
            drop()


def owners(stack, job_ids) -> dict[str, str]:
    """The worker (``host:pid:aN``) each job ran on; a dump's job: its flights' jobs'."""
    with session_scope(stack.settings.catalog) as s:
        rows = s.scalars(select(Job).where(Job.id.in_(job_ids) | Job.parent_id.in_(job_ids)))
        return {j.id: j.worker for j in rows if j.worker}


def child_jobs(stack, job_id: str) -> list[Job]:
    with session_scope(stack.settings.catalog) as s:
        return list(s.scalars(select(Job).where(Job.parent_id == job_id)
                              .order_by(Job.flight_id)))


def test_two_hosts_share_broker_catalog_and_s3(hosts, sample, tmp_path):
    a, b, bucket, fs = hosts
    ups = [a.upload(sample.dump, sample.aircraft).json(),
           a.upload(*other_dump(tmp_path)).json()]
    jobs = [a.wait_job(u["job_id"], timeout=600) for u in ups]
    assert all(j["state"] == "succeeded" for j in jobs), jobs
    hosts_used = {w.split(":")[0] for w in owners(a, [u["job_id"] for u in ups]).values()}
    assert hosts_used == {"host-a", "host-b"}, hosts_used
    assert fs.ls(f"{bucket}/archive/dumps")  # the dumps are in the object store
    with a.client("reader") as c:  # the sample's products equal `flightmet process`'s
        for fid in jobs[0]["flights"]:
            src = c.get(f"/api/v1/flights/{fid}").json()["source_flight_id"]
            r = c.get(f"/api/v1/flights/{fid}/wind", params={"format": "parquet"})
            assert r.status_code == 200, r.text
            want = pd.read_parquet(sample.reference / src / "wind.parquet")
            pd.testing.assert_frame_equal(pd.read_parquet(io.BytesIO(r.content)), want)
    for stack in (a, b):  # scratch is per host and left empty
        jobs_dir = stack.settings.work_dir / "jobs"
        assert not jobs_dir.exists() or not any(jobs_dir.iterdir())

    # A worker killed mid-job: the other host takes the job over within 30 s, runs it once.
    up = a.upload(sample.dump, sample.aircraft, reprocess="true").json()
    kid = wait_in_chain(a, up["job_id"])[0]
    victim = a if kid.worker.startswith("host-a") else b
    victim.kill("worker")
    t0 = time.monotonic()
    while next(k for k in child_jobs(a, up["job_id"]) if k.id == kid.id).attempts < 2:
        assert time.monotonic() - t0 < RECOVERY_LIMIT_S
        time.sleep(0.2)
    recovery_s = time.monotonic() - t0
    print(f"recovery after SIGKILL of {victim.settings.node_name}'s worker: {recovery_s:.1f} s")
    job = a.wait_job(up["job_id"], timeout=600)
    assert job["state"] == "succeeded" and job["children"][0]["attempts"] == 2, job
    with session_scope(a.settings.catalog) as s:
        results = s.scalar(select(func.count()).select_from(Result)
                           .where(Result.job_id == kid.id))
    assert results == len(job["flights"]) == 1


def wait_in_chain(stack, job_id: str, n: int = 1, timeout: float = 300.0) -> list[Job]:
    """The dump's flights' jobs once ``n`` of them run inside the chain."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        kids = child_jobs(stack, job_id)
        busy = [k for k in kids if k.state == "running"
                and k.stage not in (None, "queued", "starting", "ingest")]
        if len(busy) >= n:
            return busy
        time.sleep(0.1)
    raise AssertionError(f"fewer than {n} flights' jobs of {job_id} in the chain: {kids}")


def test_a_two_flight_dump_runs_on_both_hosts_and_a_kill_reruns_one_flight(hosts, tmp_path):
    a, b, _bucket, _fs = hosts
    up = a.upload(two_flight_dump(tmp_path, seconds=20.0, seed=7)).json()
    seen = []
    with a.client("reader") as c:
        deadline = time.monotonic() + 300
        while len(kids := [k for k in child_jobs(a, up["job_id"]) if k.state == "running"
                           and k.stage not in ("starting", "ingest")]) < 2:
            job = c.get(f"/api/v1/jobs/{up['job_id']}").json()
            seen.append(job["state"])
            assert time.monotonic() < deadline, (job, kids)
            time.sleep(0.1)
        job = c.get(f"/api/v1/jobs/{up['job_id']}").json()
    # Two tasks at once, on the two hosts; the dump's job waits for them.
    assert job["state"] == "waiting" and len(job["children"]) == 2, job
    assert {k["flight_id"] for k in job["children"]} == set(job["flights"])
    hosts_used = {k.worker.split(":")[0] for k in kids}
    assert hosts_used == {"host-a", "host-b"}, [k.worker for k in kids]
    victim_job = next(k for k in kids if k.worker.startswith("host-b"))
    other = next(k for k in kids if k is not victim_job)
    b.kill("worker")
    t0 = time.monotonic()
    while (now := next(k for k in child_jobs(a, up["job_id"]) if k.id == victim_job.id)
           ).worker == victim_job.worker:
        assert time.monotonic() - t0 < RECOVERY_LIMIT_S, now.stage
        time.sleep(0.1)
    requeued_s = time.monotonic() - t0
    print(f"flight's job re-queued {requeued_s:.1f} s after the SIGKILL of host-b's worker")
    job = a.wait_job(up["job_id"], timeout=600, states=("succeeded", "failed"))
    assert job["state"] == "succeeded", job
    assert "waiting" in seen and seen.index("waiting") < len(seen)
    attempts = {k["job_id"]: k["attempts"] for k in job["children"]}
    assert attempts == {victim_job.id: 2, other.id: 1}, attempts
    assert all(k["state"] == "succeeded" for k in job["children"])
    with session_scope(a.settings.catalog) as s:
        results = list(s.scalars(select(Result).where(Result.job_id.in_(list(attempts)))))
    assert sorted(r.job_id for r in results) == sorted(attempts)  # one result per flight
    assert {r.job_id: r.storage_key.rsplit("-a", 1)[1] for r in results} == {
        victim_job.id: "2", other.id: "1"}
