"""The Celery application: ``celery -A workers.celery_app worker`` (and ``beat``).

Configuration comes from ``service.queue.celery_config`` (acks late, reject on worker lost,
prefetch 1, time limits, per-child limits, JSON, UTC) and the beat schedule (the nightly
check); each worker's main process runs the reaper (``workers.reaper``). Logs are JSON
lines like the rest of flightmet.
"""

from __future__ import annotations

import logging
import sys

from celery.signals import setup_logging, worker_process_init, worker_ready

import workers  # noqa: F401 - pins the thread counts before numpy is imported
from service.catalog.db import dispose_all
from service.cli import JsonLogFormatter
from service.queue import make_celery
from service.settings import get_settings

settings = get_settings()
app = make_celery(settings)
app.conf.include = ["workers.tasks"]


@setup_logging.connect
def _json_logs(**_kwargs) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLogFormatter())
    logging.basicConfig(level=settings.log_level, handlers=[handler], force=True)


@worker_process_init.connect
def _fresh_connections(**_kwargs) -> None:
    """A forked child opens its own catalog connections."""
    dispose_all()


@worker_ready.connect
def _start_reaper(**_kwargs) -> None:
    """The reaper runs in each worker's main process, not as a queued task: a task would
    wait behind the jobs of busy pool processes, and a lost job would wait with it."""
    from workers.reaper import Reaper

    Reaper(settings).start()
