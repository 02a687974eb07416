"""Test-suite wide hooks: how the tests share pytest-xdist workers."""

from __future__ import annotations

from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
#: Tests that start service stacks (uvicorn, Celery worker and beat, a browser) share
#: PostgreSQL, Redis and RabbitMQ: with ``--dist loadgroup`` they run one after another on
#: one worker, as in a serial run, while the science tests take the other workers.
SERVICE_DIRS = (HERE / "service", HERE / "web")


def pytest_collection_modifyitems(config, items):
    for item in items:
        path = Path(str(item.fspath)).resolve()
        if any(d in path.parents for d in SERVICE_DIRS):
            item.add_marker(pytest.mark.xdist_group("service"))
