"""``flightmet up`` supervises its processes: a SIGKILLed worker or beat is started again
with a log line, and the API keeps answering throughout."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid

import httpx

from tests.service.conftest import ROOT, free_port

STARTED = re.compile(r"flightmet up: (\w+) started \(pid (\d+)\)")


class Up:
    """A ``flightmet up`` process and the lines it writes to stderr."""

    def __init__(self, tmp, port: int):
        env = {**os.environ, "FLIGHTMET_QUEUE": f"flightmet-{uuid.uuid4().hex[:8]}",
               "FLIGHTMET_LOG_LEVEL": "WARNING"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "up", "--data", str(tmp), "--port", str(port),
             "--no-sample"], cwd=ROOT, env=env, stderr=subprocess.PIPE, stdout=subprocess.PIPE,
            text=True, start_new_session=True)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip())

    def pid_of(self, name: str, after: int = 0, timeout: float = 60.0) -> tuple[int, int]:
        """The pid of the latest start of ``name`` logged after line ``after``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for i, line in enumerate(self.lines[after:], after):
                m = STARTED.search(line)
                if m and m.group(1) == name:
                    return int(m.group(2)), i + 1
            time.sleep(0.1)
        raise AssertionError(f"{name} not started: {self.lines[-20:]}")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def test_dead_worker_and_beat_are_restarted_and_the_api_stays_up(tmp_path):
    port = free_port()
    up = Up(tmp_path / "data", port)
    try:
        url = f"http://127.0.0.1:{port}/healthz"
        api_pid, _ = up.pid_of("api")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(url, timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        for name in ("worker", "beat"):
            pid, seen = up.pid_of(name)
            os.killpg(pid, signal.SIGKILL)
            t0 = time.monotonic()
            new_pid, _ = up.pid_of(name, after=seen)
            restart_s = time.monotonic() - t0
            assert new_pid != pid and restart_s < 10, (name, restart_s)
            assert any(f"{name} (pid {pid}) exited" in line for line in up.lines)
            assert httpx.get(url, timeout=5).status_code == 200
        assert up.proc.poll() is None
        assert up.pid_of("api")[0] == api_pid  # the API was never restarted
    finally:
        up.stop()


def test_the_embedded_broker_holds_the_job_queue_before_any_process_starts(tmp_path):
    """kombu's SQLAlchemy transport inserts a queue's row on first use, guarded only within one
    process; API, worker and beat starting together once inserted it twice and the worker died
    on the UNIQUE constraint. `prepare` declares it first, so none of them inserts it."""
    import sqlite3

    from service.settings import Settings
    from service.up import prepare

    settings = Settings(data_dir=tmp_path, queue=f"flightmet-{uuid.uuid4().hex[:8]}")
    prepare(settings)
    prepare(settings)  # a restart finds it there
    with sqlite3.connect(tmp_path / "broker.sqlite") as db:
        rows = db.execute("SELECT name FROM kombu_queue").fetchall()
    assert rows == [(settings.queue,)]
