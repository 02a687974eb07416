#!/usr/bin/env bash
# Runs the whole test suite on a fresh machine: installs into .venv, lints, tests.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[dev]" 2>&1 \
  | grep -v '^WARNING: Location' || true
.venv/bin/ruff check .
# A real browser for tests/web: Debian's Chromium (Playwright drives it; it never downloads one).
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium \
    chromium-driver >/dev/null
fi
# PostgreSQL, Redis and RabbitMQ for the service tests: started here when they are down.
bash deploy/services.sh
# PYTEST_WORKERS=N runs N pytest workers (pytest-xdist). Serial by default: on a fresh
# clone (numba's cache empty) one parallel run waited on a service stack whose Celery
# worker had died, which a serial run has not shown.
exec .venv/bin/python -m pytest -q -n "${PYTEST_WORKERS:-0}" "$@"
