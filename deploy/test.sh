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
# numba compiles the filters' kernels into __pycache__ on first use (about a minute): one
# short flight through the chain compiles them once, beside the schemathesis run, so the
# workers and the service stacks' Celery workers load them instead of each compiling its own.
warm="$(mktemp -d)"
( .venv/bin/flightmet simulate --scenario short --out "$warm" >/dev/null \
  && .venv/bin/flightmet process "$warm/drive" --aircraft "$warm/aircraft.toml" \
     --out "$warm/out" >/dev/null ) &
warm_pid=$!
# Two pytest-xdist workers by default (PYTEST_WORKERS=0: serial). The service and browser
# tests form one group (tests/conftest.py) that one worker runs in order, so two service
# stacks never share the brokers and databases at once. Schemathesis gives all its
# generated cases one node id, which xdist runs once: that file runs serially first.
workers="${PYTEST_WORKERS:-2}"
if [ "$workers" = 0 ]; then
  wait "$warm_pid"
  exec .venv/bin/python -m pytest -q "$@"
fi
.venv/bin/python -m pytest -q -p no:xdist tests/service/test_schema.py
wait "$warm_pid"
rm -rf "$warm"
exec .venv/bin/python -m pytest -q -n "$workers" --dist loadgroup \
  --ignore=tests/service/test_schema.py "$@"
