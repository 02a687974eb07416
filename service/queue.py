"""The Celery configuration shared by the API (which only sends) and the workers.

Tasks are named, not imported, so the API never loads the chain. The broker carries only
"run job X"; the catalog holds the job's truth (see service/jobs.py).
"""

from __future__ import annotations

import datetime as dt
import os

from celery import Celery

from service.settings import Settings

RUN_JOB = "flightmet.run_job"
REAP = "flightmet.reap"
NIGHTLY = "flightmet.nightly"


def celery_config(settings: Settings) -> dict:
    """Every Celery setting the issue asks for, from the service settings."""
    transport: dict = {"visibility_timeout": settings.broker_visibility_timeout_s}
    if settings.broker.startswith("sqla+"):
        transport = {"connect_args": {"timeout": 30}}
    return {
        "broker_url": settings.broker,
        "broker_transport_options": transport,
        "broker_connection_retry_on_startup": True,
        "task_default_queue": settings.queue,
        "task_serializer": "json",
        "accept_content": ["json"],
        "result_serializer": "json",
        "task_ignore_result": True,
        "result_backend": None,
        "timezone": "UTC",
        "enable_utc": True,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "task_soft_time_limit": settings.job_soft_time_limit_s,
        "task_time_limit": settings.job_time_limit_s,
        "worker_concurrency": settings.worker_concurrency,
        "worker_max_tasks_per_child": settings.worker_max_tasks_per_child,
        "worker_max_memory_per_child": settings.worker_max_memory_per_child_kib,
        "worker_hijack_root_logger": False,
        "worker_send_task_events": False,
        "beat_schedule": {
            "nightly": {"task": NIGHTLY,
                        "schedule": dt.timedelta(seconds=settings.nightly_check_period_s)},
        },
    }


def make_celery(settings: Settings) -> Celery:
    app = Celery("flightmet")
    app.conf.update(celery_config(settings))
    return app


_senders: dict[tuple[str, str, int], Celery] = {}


def enqueue(settings: Settings, job_id: str) -> None:
    """Send "run job ``job_id``" to the workers."""
    key = (settings.broker, settings.queue, os.getpid())
    if key not in _senders:
        _senders[key] = make_celery(settings)
    _senders[key].send_task(RUN_JOB, args=[job_id], queue=settings.queue)
