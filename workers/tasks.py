"""The tasks: run a job, reap lost jobs, the nightly check. Each calls one ``service.jobs``."""

from __future__ import annotations

from service.app_logic import Context
from service.jobs import Transient, nightly, reap, run_job
from service.queue import NIGHTLY, REAP, RUN_JOB
from workers.celery_app import app, settings

_ctx: Context | None = None


def context() -> Context:
    global _ctx
    if _ctx is None:
        settings.use_tmp_dir()
        _ctx = Context(settings)
    return _ctx


@app.task(name=RUN_JOB, bind=True, max_retries=settings.max_attempts)
def run_job_task(self, job_id: str) -> str:
    """One dump through the chain; transient faults retried with exponential backoff."""
    try:
        return run_job(context(), job_id)
    except Transient as exc:
        delay = settings.retry_backoff_s * 2 ** self.request.retries
        raise self.retry(exc=exc, countdown=delay) from exc


@app.task(name=REAP, acks_late=False)
def reap_task() -> dict:
    return reap(context())


@app.task(name=NIGHTLY, acks_late=False)
def nightly_task() -> dict:
    return nightly(context())
