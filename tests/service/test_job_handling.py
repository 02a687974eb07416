"""What a job does with an unreadable dump (rejected, moved out of the store, no server
path in the error), with a diagnosis that fails (the products stand, the diagnosis is
marked failed) and how its progress is reported per stage."""

from __future__ import annotations

from sqlalchemy import update

from processing.config import reference_aircraft
from processing.ingest.flights import ingest
from processing.pipeline import FlightOutput, default_stages
from service import app_logic, jobs
from service.catalog.db import session_scope
from service.catalog.models import Dump, Job
from tests.service.conftest import busgen_dump
from tests.service.inproc import drain, make_inproc
from tests.service.test_hostile_uploads import ABSOLUTE


def upload(api, name: str, data: bytes) -> dict:
    r = api.client.post("/api/v1/uploads", files={"file": (name, data)},
                        headers=api.headers("uploader"))
    assert r.status_code == 202, r.text
    return r.json()


def test_unreadable_dump_is_rejected_and_moved_out_of_the_store(tmp_path):
    api = make_inproc(tmp_path / "data")
    up = upload(api, "05010300.BLF", b"this is not a BLF file " * 200)
    c = jobs.claim(api.ctx, up["job_id"])
    jobs.execute(api.ctx, c)
    job = app_logic.job_status(api.ctx, up["job_id"])
    assert job["state"] == "failed" and job["error"]["status"] == 422
    assert "05010300.BLF" in job["error"]["message"]
    assert not ABSOLUTE.search(str(job["error"])), job["error"]
    store = api.settings.data_dir / "store"
    assert not (store / "dumps" / up["dump_id"]).exists()
    assert (store / "rejected" / up["dump_id"] / "05010300.BLF").exists()
    info = api.client.get(f"/api/v1/dumps/{up['dump_id']}", headers=api.headers("reader"))
    dump = info.json()
    assert dump["state"] == "rejected" and "05010300.BLF" in dump["rejected"]["reason"]
    rejected = api.client.get("/api/v1/dumps", params={"state": "rejected"},
                              headers=api.headers("reader")).json()
    assert rejected["total"] == 1
    # Not retried under the same processing version; retried under a new one.
    assert app_logic.stale_dumps(api.ctx) == []
    with session_scope(api.settings.catalog) as s:
        s.execute(update(Dump).values(rejected={**dump["rejected"],
                                                "processing_version": "0.0.1"}))
    assert app_logic.stale_dumps(api.ctx) == [up["dump_id"]]


def test_a_failing_diagnosis_marks_the_diagnosis_not_the_products(tmp_path):
    api = make_inproc(tmp_path / "data")
    blf = busgen_dump(tmp_path / "04300200.BLF", seconds=20)
    up = upload(api, blf.name, blf.read_bytes())
    c = jobs.claim(api.ctx, up["job_id"])
    ingested = ingest([blf])
    flight = ingested.flights[0]
    # An IMU stream without its rates: the loop cannot rerun filter 1 on this flight.
    flight.streams = {**flight.streams, "imu": flight.streams["imu"][["gps_time_s"]]}
    out = FlightOutput(flight.flight_id, tmp_path / "out", ["wind"], {})
    stages = jobs.Stages(api.ctx, c)
    assert not jobs.diagnose_or_record(api.ctx, c, stages, ingested, [out],
                                       reference_aircraft())
    assert stages.done["diagnosis"].startswith("failed: NavigationInputError")
    keys = jobs.record_flights(api.ctx, _dump(api, up), reference_aircraft(), ingest([blf]))
    published = [jobs.Published(k, f"results/x/{k}/j", ["wind"], ["report"])
                 for k in keys.values()]
    jobs.switch(api.ctx, c, _job(api, up), published, stages.done)
    job = app_logic.job_status(api.ctx, up["job_id"])
    assert job["state"] == "succeeded" and job["error"] is None
    assert job["stages"]["diagnosis"].startswith("failed:") and job["stages"]["publishing"] == 1


def _dump(api, up):
    with session_scope(api.settings.catalog) as s:
        return s.get(Dump, up["dump_id"])


def _job(api, up):
    with session_scope(api.settings.catalog) as s:
        return s.get(Job, up["job_id"])


def test_progress_per_stage_follows_the_pipeline_callback(tmp_path):
    """The pipeline reports (k + f) / n for stage k of n at fraction f of it."""
    api = make_inproc(tmp_path / "data")
    up = upload(api, "05010300.BLF", b"x" * 100)
    c = jobs.claim(api.ctx, up["job_id"])
    stages = jobs.Stages(api.ctx, c)
    cb = stages.callback(0.05, 0.90)
    names = [n for n, _ in default_stages()]
    seen = []
    for k, name in enumerate(names):
        for f in (0.0, 0.3, 0.5, 0.8):
            stages._last["t"] = 0.0  # every report written, not only twice a second
            cb((k + f) / len(names), name)
            job = app_logic.job_status(api.ctx, up["job_id"])
            seen.append(job["progress"])
            assert job["stage"] == name and abs(job["stages"][name] - f) < 1e-3
            assert all(job["stages"][n] == 1.0 for n in names[:k])
    assert seen == sorted(seen) and len(set(seen)) == len(seen)
    assert abs(seen[0] - 0.05) < 1e-3 and seen[-1] < 0.90


def test_a_job_whose_worker_process_died_is_taken_over_at_once(tmp_path):
    """On the same host a dead owner is seen from its pid, not after ``stale_after_s``."""
    import os
    import socket
    import subprocess

    api = make_inproc(tmp_path / "data", stale_after_s=3600, heartbeat_s=600)
    up = upload(api, "05010300.BLF", b"y" * 100)
    first = jobs.claim(api.ctx, up["job_id"])
    assert jobs.claim(api.ctx, up["job_id"]) is None  # its owner (this process) is alive
    dead = subprocess.Popen(["true"])  # a pid that has exited
    dead.wait()
    with session_scope(api.settings.catalog) as s:
        s.execute(update(Job).values(worker=f"{socket.gethostname()}:{dead.pid}:a1"))
    assert jobs.owner_dead(api.ctx, f"{socket.gethostname()}:{dead.pid}:a1")
    assert not jobs.owner_dead(api.ctx, f"{socket.gethostname()}:{os.getpid()}:a1")
    assert not jobs.owner_dead(api.ctx, f"another-host:{dead.pid}:a1")
    out = jobs.reap(api.ctx)
    assert out["requeued"] == [up["job_id"]]
    second = jobs.claim(api.ctx, up["job_id"])
    assert second is not None and second.attempt == first.attempt + 1 == 2


def test_a_queue_the_broker_lost_counts_as_empty(tmp_path):
    """Redis restarted without persistence forgets the queue: its jobs must be re-sent, so a
    missing queue reads as 0 waiting messages, not as "unknown"."""
    import uuid

    from service.app_logic import Context
    from service.settings import Settings
    from tests.service.conftest import REDIS_URL, require_services
    from tests.service.test_scale_out import AMQP_URL, require_rabbitmq

    require_services()
    require_rabbitmq()
    for url in (REDIS_URL, AMQP_URL):
        s = Settings(data_dir=tmp_path, broker_url=url, queue=f"gone-{uuid.uuid4().hex[:8]}")
        assert jobs.broker_queue_length(Context(s)) == 0, url


def test_a_stage_warning_reaches_the_job_and_the_metrics(tmp_path, sample):
    """The sample flight's carrier phase has the accumulated-Doppler sign; declaring the
    other one makes filter 2 warn (and use the data's sign): the job succeeds with the
    warning in its resource, and /metrics counts it."""
    api = make_inproc(tmp_path / "data")
    toml = sample.aircraft.read_text() + "\n[gps]\nphase_sign = 1\n"
    r = api.client.post("/api/v1/uploads",
                        files={"file": (sample.dump.name, sample.dump.read_bytes()),
                               "aircraft": ("aircraft.toml", toml.encode())},
                        headers=api.headers("uploader"))
    assert r.status_code == 202, r.text
    job_id = r.json()["job_id"]
    drain(api, job_id)
    job = api.client.get(f"/api/v1/jobs/{job_id}", headers=api.headers("reader")).json()
    assert job["state"] == "succeeded", job
    assert any("filter2" in w and "phase_sign" in w for w in job["warnings"]), job
    metrics = api.client.get("/metrics").text
    assert "flightmet_jobs_with_warnings 1.0" in metrics
