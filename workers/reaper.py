"""The reaper thread of a worker's main process (``service.jobs.reap`` every period)."""

from __future__ import annotations

import logging
import threading

from sqlalchemy.exc import SQLAlchemyError

from service.settings import Settings

log = logging.getLogger(__name__)


class Reaper(threading.Thread):
    """Re-queues lost jobs every ``reaper_period_s``; a catalog or broker fault is logged
    and tried again next period (the reaper must outlive them)."""

    def __init__(self, settings: Settings):
        super().__init__(daemon=True, name="flightmet-reaper")
        self.settings, self.stop = settings, threading.Event()

    def run(self) -> None:
        from service.jobs import reap
        from workers.tasks import context

        while not self.stop.wait(self.settings.reaper_period_s):
            try:
                reap(context())
            except (SQLAlchemyError, OSError) as exc:
                log.warning("reaper pass failed; next period", extra={"error": str(exc)})
