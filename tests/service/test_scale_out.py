"""Scale-out for real: PostgreSQL catalog, RabbitMQ or Redis broker, object storage over the
S3 protocol (moto's server on 127.0.0.1, through s3fs: the code path of production S3), and
two worker "hosts" with their own scratch folders that share only broker, catalog and store.

Two dumps are processed on the two hosts; then a worker is SIGKILLed mid-job and the job is
taken over by the other host within 30 s, completing once.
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
    with session_scope(stack.settings.catalog) as s:
        return {j.id: j.worker for j in s.scalars(select(Job).where(Job.id.in_(job_ids)))}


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
    with a.client("reader") as c:
        while (job := c.get(f"/api/v1/jobs/{up['job_id']}").json())["stage"] in (
                None, "queued", "starting", "ingest"):
            time.sleep(0.1)
    victim = a if owners(a, [up["job_id"]])[up["job_id"]].startswith("host-a") else b
    victim.kill("worker")
    t0 = time.monotonic()
    with a.client("reader") as c:
        while (job := c.get(f"/api/v1/jobs/{up['job_id']}").json())["attempts"] < 2:
            assert time.monotonic() - t0 < RECOVERY_LIMIT_S, job
            time.sleep(0.2)
    recovery_s = time.monotonic() - t0
    print(f"recovery after SIGKILL of {victim.settings.node_name}'s worker: {recovery_s:.1f} s")
    job = a.wait_job(up["job_id"], timeout=600)
    assert job["state"] == "succeeded" and job["attempts"] == 2, job
    with session_scope(a.settings.catalog) as s:
        results = s.scalar(select(func.count()).select_from(Result)
                           .where(Result.job_id == up["job_id"]))
    assert results == len(job["flights"])
