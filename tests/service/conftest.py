"""Real-process fixtures for the service tests: a sample dump, its `flightmet process` output,
and stacks of uvicorn + Celery worker + beat on the embedded broker or on Redis/PostgreSQL.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from service import app_logic
from service.auth import create_token
from service.settings import Settings
from service.up import child_env, commands, prepare, stop, wait_healthy

ROOT = Path(__file__).resolve().parents[2]
PG_ADMIN_URLS = ("postgresql+psycopg://postgres@127.0.0.1:5432/test",
                 "postgresql+psycopg://root@127.0.0.1:5432/test")
REDIS_URL = "redis://127.0.0.1:6379/0"
FAST = {"heartbeat_s": 0.5, "stale_after_s": 3.0, "reaper_period_s": 1.0,
        "requeue_queued_after_s": 5.0, "retry_backoff_s": 0.5, "nightly_check_period_s": 3600,
        "max_upload_bytes": 8 * 1024**2, "job_soft_time_limit_s": 120, "job_time_limit_s": 150,
        "broker_visibility_timeout_s": 200, "log_level": "WARNING",
        # The closed loop reruns the chain dozens of times: one e2e test turns it on.
        "diagnose": False}


def zip_folder(folder: Path, archive: Path) -> Path:
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(folder).as_posix())
    return archive


def busgen_dump(path: Path, seconds: float = 60.0, seed: int = 0, start_s: float = 0.0,
                ) -> Path:
    """A hand-made single-file dump (tests/busgen.py), independent of the simulator."""
    from processing.bus.blf import write_blf
    from tests.busgen import make_log

    log = make_log(seconds, seed, start_s)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_blf(path, log.logger_time_s, log.ids, log.payload)
    return path


def two_flight_dump(folder: Path, seconds: float = 20.0, seed: int = 0) -> Path:
    """A zipped drive holding two hand-made flights an hour apart (two logs)."""
    import datetime as dt

    from processing.ingest.flights import gps_to_utc_datetime
    from tests.busgen import TOW0_S, WEEK

    drive = folder / "drive"
    for k in range(2):
        start = gps_to_utc_datetime(WEEK * 604800.0 + TOW0_S) + dt.timedelta(hours=k)
        busgen_dump(drive / f"{start:%m%d%H%M}.BLF", seconds, seed + k, start_s=3600.0 * k)
    return zip_folder(drive, folder / "two-flights.zip")


def other_dump(tmp: Path) -> tuple[Path, Path | None]:
    """A second dump with another flight: the simulator's seed 2."""
    from processing.simulation.run import simulate

    simulate("short", 2, tmp / "sim2")
    return zip_folder(tmp / "sim2" / "drive", tmp / "drive2.zip"), tmp / "sim2" / "aircraft.toml"


@dataclass
class Sample:
    dump: Path
    aircraft: Path | None
    reference: Path  # what `flightmet process` wrote
    sounding: Path | None = None  # the simulator's radiosonde beside the flight


@pytest.fixture(scope="session")
def sample(tmp_path_factory) -> Sample:
    """The 'short' simulated flight zipped as a drive, and `flightmet process`'s output."""
    d = tmp_path_factory.mktemp("sample")
    from processing.simulation.run import simulate

    simulate("short", 1, d / "sim")
    dump = zip_folder(d / "sim" / "drive", d / "drive.zip")
    aircraft = d / "sim" / "aircraft.toml"
    sounding = next(iter(sorted((d / "sim" / "soundings").glob("*"))), None)
    ref = d / "reference"
    cmd = [sys.executable, "-m", "service.cli", "process", str(dump), "--out", str(ref),
           "--aircraft", str(aircraft)]
    subprocess.run(cmd, check=True, cwd=ROOT, timeout=300)
    return Sample(dump, aircraft, ref, sounding)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Stack:
    """uvicorn, a Celery worker and beat as separate processes over one settings object."""

    settings: Settings
    procs: dict = field(default_factory=dict)
    tokens: dict = field(default_factory=dict)
    quiet: bool = False  # the processes' standard output (Celery's banner) discarded

    @property
    def url(self) -> str:
        return f"http://{self.settings.host}:{self.settings.port}"

    @property
    def ctx(self) -> app_logic.Context:
        return app_logic.Context(self.settings)

    def start(self, *names) -> None:
        env = child_env(self.settings)
        cmds = commands(self.settings)
        for n in names or ("api", "worker", "beat"):
            self.procs[n] = subprocess.Popen(
                cmds[n], env=env, cwd=ROOT, start_new_session=True,
                stdout=subprocess.DEVNULL if self.quiet else None)
        if "api" in (names or ("api",)):
            wait_healthy(self.url, 60)

    def kill(self, name: str) -> None:
        """SIGKILL a process and its children (a worker host dying)."""
        p = self.procs.pop(name)
        os.killpg(p.pid, 9)
        p.wait()

    def client(self, role: str = "admin") -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0,
                            headers={"Authorization": f"Bearer {self.tokens[role]}"})

    def upload(self, path: Path, aircraft: Path | None = None, role="uploader", **params):
        files = {"file": (path.name, path.read_bytes())}
        if aircraft:
            files["aircraft"] = ("aircraft.toml", aircraft.read_bytes())
        with self.client(role) as c:
            return c.post("/api/v1/uploads", files=files, params=params)

    def wait_job(self, job_id: str, timeout: float = 90.0, states=("succeeded", "failed")):
        deadline = time.monotonic() + timeout
        with self.client("reader") as c:
            while time.monotonic() < deadline:
                job = c.get(f"/api/v1/jobs/{job_id}").json()
                if job["state"] in states:
                    return job
                time.sleep(0.2)
        raise AssertionError(f"job {job_id} still {job['state']} after {timeout} s: {job}")

    def stop(self) -> None:
        stop(self.procs, timeout=10)
        self.procs.clear()


def make_stack(tmp: Path, **overrides) -> Stack:
    settings = Settings(data_dir=tmp, port=free_port(), queue=f"flightmet-{uuid.uuid4().hex[:8]}",
                        **{**FAST, **overrides})
    prepare(settings)
    stack = Stack(settings)
    for role in ("reader", "uploader", "admin"):
        stack.tokens[role] = create_token(settings.catalog, role, f"test {role}")
    return stack


def _reachable(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=1.0):
            return True
    except OSError:
        return False


def postgres_database() -> tuple[str, callable]:
    """A fresh database on the local PostgreSQL, and a function dropping it."""
    from sqlalchemy import create_engine, text

    name = f"flightmet_test_{uuid.uuid4().hex[:8]}"
    last = None
    for admin in PG_ADMIN_URLS:
        engine = create_engine(admin, isolation_level="AUTOCOMMIT")
        try:
            with engine.connect() as c:
                c.execute(text(f'CREATE DATABASE "{name}"'))
        except Exception as exc:  # noqa: BLE001 - try the next role
            last = exc
            engine.dispose()
            continue

        def drop(engine=engine):
            from service.catalog.db import dispose_all

            dispose_all()
            with engine.connect() as c:
                c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            engine.dispose()

        return admin.rsplit("/", 1)[0] + f"/{name}", drop
    raise RuntimeError(f"cannot create a database on 127.0.0.1:5432 ({last})")


def require_services() -> None:
    """Skip (only outside CI) when Redis or PostgreSQL is not running here."""
    missing = [n for n, port in (("PostgreSQL", 5432), ("Redis", 6379))
               if not _reachable("127.0.0.1", port)]
    if missing and not os.environ.get("CI"):
        pytest.skip(f"{' and '.join(missing)} not reachable on 127.0.0.1 (start them with "
                    "deploy/services.sh); CI runs these tests")
    if missing:
        raise RuntimeError(f"CI: {', '.join(missing)} not reachable on 127.0.0.1")


@contextlib.contextmanager
def running_stack(kind: str, tmp: Path, **overrides):
    """A started stack on the embedded broker or on Redis with PostgreSQL; stopped after."""
    drop = None
    if kind == "redis_postgres":
        require_services()
        url, drop = postgres_database()
        overrides = {"catalog_url": url, "broker_url": REDIS_URL, **overrides}
    s = make_stack(tmp, **overrides)
    try:
        s.start()
        yield s
    finally:
        s.stop()
        if drop:
            drop()


@pytest.fixture(scope="module", params=["embedded", "redis_postgres"])
def stack(request, tmp_path_factory):
    """A running stack, once on the embedded broker and once on Redis with PostgreSQL."""
    with running_stack(request.param, tmp_path_factory.mktemp(request.param)) as s:
        yield s
