"""``flightmet up``: API, worker and beat on one machine with no external services.

The catalog is SQLite, storage a local folder and the broker kombu's SQLAlchemy transport
on SQLite, all under ``--data``. On the first start an admin token is printed and a sample
simulated flight is uploaded, so a new user sees results at once. The three processes are
supervised: one that exits is started again (``Supervisor``) and the others keep running.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
import uuid
import zipfile
from pathlib import Path

import httpx
from sqlalchemy import func, select

from service import app_logic
from service.auth import create_token
from service.catalog.db import migrate, session_scope
from service.catalog.models import Dump, Token
from service.settings import Settings
from service.storage import file_sha256_and_size

log = logging.getLogger(__name__)
THREAD_PINS = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "NUMBA_NUM_THREADS": "1"}


def prepare(settings: Settings) -> None:
    """Folders, the catalog at the newest migration, and a WAL-mode broker database."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    settings.work_dir.mkdir(parents=True, exist_ok=True)
    migrate(settings.catalog)
    if settings.broker.startswith("sqla+sqlite:///"):
        with sqlite3.connect(settings.broker.split("///", 1)[1]) as db:
            db.execute("PRAGMA journal_mode=WAL")
    if settings.broker.startswith("sqla+"):
        declare_broker_queue(settings)


def declare_broker_queue(settings: Settings) -> None:
    """Create kombu's tables and the job queue's row once, before API, worker and beat start.

    kombu's SQLAlchemy transport creates a queue's row on first use and guards that only
    within one process: API, worker and beat starting together can insert it twice, and the
    worker dies on the UNIQUE constraint ("Unrecoverable error: IntegrityError").
    """
    from kombu import Connection

    from service.queue import celery_config

    options = celery_config(settings)["broker_transport_options"]
    with Connection(settings.broker, transport_options=options) as conn:
        conn.default_channel.queue_declare(queue=settings.queue)


def child_env(settings: Settings) -> dict[str, str]:
    return {**os.environ, **settings.child_env(), **THREAD_PINS}


def commands(settings: Settings) -> dict[str, list[str]]:
    """The command line of each process ``up`` runs."""
    py = sys.executable
    return {
        "api": [py, "-m", "service.serve", "--host", settings.host, "--port",
                str(settings.port), "--log-level", "warning"],
        "worker": [py, "-m", "celery", "-A", "workers.celery_app", "worker", "-Q",
                   settings.queue, "--concurrency", str(settings.worker_concurrency),
                   "--loglevel", settings.log_level,
                   "-n", f"flightmet-{settings.node}-{uuid.uuid4().hex[:6]}@%h"],
        "beat": [py, "-m", "celery", "-A", "workers.celery_app", "beat", "--loglevel",
                 settings.log_level, "--schedule",
                 str(settings.data_dir / "celerybeat-schedule")],
    }


def stop(procs: dict[str, subprocess.Popen], timeout: float = 15.0) -> None:
    """SIGTERM each child (a warm shutdown), then SIGKILL its group after ``timeout``."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for p in procs.values():
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def wait_healthy(base_url: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base_url}/healthz", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"the API did not answer at {base_url} within {timeout:.0f} s")


def first_token(settings: Settings) -> str | None:
    """An admin token when the catalog has none yet (printed once, stored hashed)."""
    with session_scope(settings.catalog) as s:
        if s.scalar(select(func.count()).select_from(Token)):
            return None
    return create_token(settings.catalog, "admin", "first start")


def sample_files(settings: Settings) -> tuple[Path, str] | None:
    """The sample drive (the 'short' scenario, seed 1) zipped, and its aircraft.toml text;
    simulated once into ``data_dir/sample`` and kept there."""
    from processing.errors import BadInput
    from processing.simulation.run import simulate

    folder = settings.data_dir / "sample"
    archive, aircraft = folder / "sample-short-1.zip", folder / "aircraft.toml"
    if not archive.exists():
        tmp = Path(tempfile.mkdtemp(dir=settings.work_dir))
        try:
            simulate("short", 1, tmp / "sim")
        except (BadInput, ValueError, OSError) as exc:
            log.warning("no sample flight: the simulator failed", extra={"error": str(exc)})
            return None
        folder.mkdir(parents=True, exist_ok=True)
        zip_folder(tmp / "sim" / "drive", tmp / archive.name)
        os.replace(tmp / "sim" / "aircraft.toml", aircraft)
        os.replace(tmp / archive.name, archive)
        shutil.rmtree(tmp, ignore_errors=True)
    return archive, aircraft.read_text()


def prepare_sample(settings: Settings) -> float:
    """What the first start needs, built ahead (at install): the sample drive, and the
    chain's compiled code (numba's on-disk cache) from one run of the chain over it.
    Returns the seconds it took."""
    from processing.pipeline import process

    t0 = time.perf_counter()
    prepare(settings)
    files = sample_files(settings)
    if files is not None:
        with tempfile.TemporaryDirectory(dir=settings.work_dir) as out:
            process([files[0]], out, aircraft=app_logic.parse_aircraft_text(files[1]))
    return time.perf_counter() - t0


def sample_upload(ctx: app_logic.Context) -> dict | None:
    """Upload the sample flight, when the catalog holds no dump yet."""
    with session_scope(ctx.catalog) as s:
        if s.scalar(select(func.count()).select_from(Dump)):
            return None
    files = sample_files(ctx.settings)
    if files is None:
        return None
    archive = app_logic.upload_path(ctx, files[0].name)
    archive.parent.mkdir(parents=True)
    shutil.copyfile(files[0], archive)
    sha, size = file_sha256_and_size(archive)
    try:
        return app_logic.accept_upload(ctx, archive, sha, size, archive.name, files[1],
                                       False, None)
    finally:
        app_logic.discard_upload(archive)


def zip_folder(folder: Path, archive: Path) -> None:
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(folder).as_posix())


class Supervisor:
    """Keeps API, worker and beat running: a child that exits is started again, with a log
    line, after a back-off that doubles while it keeps dying (1 s up to 30 s) and resets
    once it has run a minute. The others are never stopped because one died."""

    BACKOFF_S = (1.0, 30.0)
    HEALTHY_AFTER_S = 60.0

    def __init__(self, settings: Settings, names=("api", "worker", "beat")):
        self.settings, self.names = settings, names
        self.procs: dict[str, subprocess.Popen] = {}
        self.started: dict[str, float] = {}
        self.delay = dict.fromkeys(names, self.BACKOFF_S[0])
        self.due: dict[str, float] = {}
        self.restarts = dict.fromkeys(names, 0)

    def start(self, name: str) -> None:
        self.procs[name] = subprocess.Popen(commands(self.settings)[name],
                                            env=child_env(self.settings),
                                            start_new_session=True)
        self.started[name] = time.monotonic()
        say(f"{name} started (pid {self.procs[name].pid})")

    def start_all(self) -> None:
        for name in self.names:
            self.start(name)

    def check(self) -> None:
        """Restart what has exited (once its back-off is over)."""
        now = time.monotonic()
        for name in self.names:
            p = self.procs.get(name)
            if p is not None and p.poll() is not None:
                ran = now - self.started[name]
                if ran > self.HEALTHY_AFTER_S:
                    self.delay[name] = self.BACKOFF_S[0]
                say(f"{name} (pid {p.pid}) exited with status {p.returncode} after {ran:.0f} s;"
                    f" restarting in {self.delay[name]:.0f} s")
                log.warning("child exited; restarting", extra={
                    "child": name, "pid": p.pid, "status": p.returncode,
                    "restart_in_s": self.delay[name]})
                del self.procs[name]
                self.due[name] = now + self.delay[name]
                self.delay[name] = min(self.delay[name] * 2, self.BACKOFF_S[1])
            if name not in self.procs and now >= self.due.get(name, 0.0):
                self.restarts[name] += 1
                self.start(name)

    def stop(self) -> None:
        stop(self.procs)


def say(text: str) -> None:
    print(f"flightmet up: {text}", file=sys.stderr, flush=True)


def run(settings: Settings, sample: bool = True) -> int:
    """Start everything, print where it is, supervise until SIGINT or SIGTERM."""
    prepare(settings)
    sup = Supervisor(settings)
    sup.start_all()
    stopping = {"flag": False}

    def on_signal(signum, _frame):
        stopping["flag"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    base = f"http://{settings.host}:{settings.port}"
    try:
        wait_healthy(base)
        _announce(settings, base, sample)
        while not stopping["flag"]:
            sup.check()
            time.sleep(0.5)
        return 0
    finally:
        sup.stop()


def _announce(settings: Settings, base: str, sample: bool) -> None:
    token = first_token(settings)
    print(f"flightmet up: API {base}  (OpenAPI {base}/docs, metrics {base}/metrics)")
    print(f"flightmet up: pages {base}/  (sign in with a token; docs/web.md)")
    print(f"flightmet up: data in {settings.data_dir}")
    if token:
        print(f"flightmet up: admin token (shown once): {token}")
    else:
        print("flightmet up: new tokens with: flightmet token create --role reader "
              f"--data {settings.data_dir}")
    if sample:
        out = sample_upload(app_logic.Context(settings))
        if out:
            print(f"flightmet up: sample flight uploaded: job {out['job_id']} "
                  f"(GET {base}/api/v1/jobs/{out['job_id']})")
    sys.stdout.flush()
