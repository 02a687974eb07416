#!/usr/bin/env bash
# The main job on one machine with no external services: installs into .venv and runs it.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check -e . 2>&1 \
  | grep -v '^WARNING: Location' || true
# The service on one machine with no external services (SQLite catalog, embedded broker,
# local files), a sample simulated flight loaded; Ctrl-C stops it.
# Install time: the sample drive and the chain's compiled code are built once here, so the
# first start shows its first result within seconds.
.venv/bin/flightmet up --prepare "$@"
exec .venv/bin/flightmet up "$@"
