"""Fault injection on the service: workers SIGKILLed at random moments across the stages of
running jobs, a broker restart and a catalog (PostgreSQL) restart during jobs, on Redis and on
RabbitMQ. Prints the counts and the recovery time per fault.

    nice -n 10 .venv/bin/python benchmarks/fault_injection.py --kills 20

The broker and the catalog that are restarted are private instances started by this script
on free ports (redis-server, rabbitmq-server, PostgreSQL's initdb/pg_ctl run as the
``postgres`` user), so nothing else on the machine is disturbed. Dumps are hand-made 20 s
logs (tests/busgen.py), half of them drives with two flights, so a dump's job fans out into
flights' jobs and a kill lands in the dump's job (ingest) or in a flight's (the chain). A
killed worker is started again at once, as its supervisor would. ``--kills`` counts
effective kills: a kill that landed after its job had ended is not counted (and not retried
beyond twice the number asked).

Recovery time: for a SIGKILL, from the kill to the job claimed again by a live worker; for a
broker or catalog restart, from the service being back to the next job progress written.
At the end every dump's job must have succeeded exactly once (one flight's job per flight,
one result per flight's job, from its last attempt), no flight may point at an incomplete
result folder, every dump uploaded must be in the catalog and in the store.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sqlalchemy import select  # noqa: E402

from service.catalog.db import dispose_all, session_scope  # noqa: E402
from service.catalog.models import Dump, Flight, Job, Result  # noqa: E402
from tests.service.conftest import (  # noqa: E402
    busgen_dump,
    free_port,
    make_stack,
    two_flight_dump,
)

PG_BIN = next(iter(sorted(Path("/usr/lib/postgresql").glob("*/bin"))), None)


def wait_port(port: int, timeout: float = 60.0) -> None:
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"nothing listening on 127.0.0.1:{port} after {timeout:.0f} s")


class PrivateRedis:
    def __init__(self, root: Path):
        self.port, self.proc = free_port(), None

    url = property(lambda self: f"redis://127.0.0.1:{self.port}/0")

    def start(self) -> None:
        self.proc = subprocess.Popen(["redis-server", "--port", str(self.port), "--bind",
                                      "127.0.0.1", "--save", "", "--appendonly", "no"],
                                     stdout=subprocess.DEVNULL)
        wait_port(self.port)

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)


class PrivateRabbit:
    def __init__(self, root: Path):
        self.port, self.dir = free_port(), root / "rabbit"
        self.node = f"fm{uuid.uuid4().hex[:6]}@localhost"
        (self.dir / "mnesia").mkdir(parents=True)
        (self.dir / "log").mkdir()
        (self.dir / "plugins").write_text("[].\n")
        for p in (self.dir, self.dir / "mnesia", self.dir / "log", self.dir / "plugins"):
            shutil.chown(p, "rabbitmq", "rabbitmq")  # rabbitmq-server drops to that user
        self.env = {**os.environ, "RABBITMQ_NODENAME": self.node,
                    "RABBITMQ_NODE_PORT": str(self.port),
                    "RABBITMQ_DIST_PORT": str(free_port()),
                    "RABBITMQ_MNESIA_BASE": str(self.dir / "mnesia"),
                    "RABBITMQ_LOG_BASE": str(self.dir / "log"),
                    "RABBITMQ_ENABLED_PLUGINS_FILE": str(self.dir / "plugins"),
                    "RABBITMQ_CONFIG_FILE": str(self.dir / "none")}

    url = property(lambda self: f"amqp://guest:guest@127.0.0.1:{self.port}//")

    def start(self) -> None:
        subprocess.run(["rabbitmq-server", "-detached"], env=self.env, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_port(self.port, 120)

    def stop(self) -> None:
        subprocess.run(["rabbitmqctl", "-n", self.node, "stop"], env=self.env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120)


class PrivatePostgres:
    def __init__(self, root: Path):
        self.port, self.dir = free_port(), root / "pg"
        self.dir.mkdir()
        shutil.chown(self.dir, "postgres", "postgres")
        self._pg("initdb", "-D", str(self.dir), "-A", "trust", "-U", "postgres")

    url = property(lambda self: f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres")

    def _pg(self, tool: str, *args: str) -> None:
        subprocess.run(["runuser", "-u", "postgres", "--", str(PG_BIN / tool), *args],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def start(self) -> None:
        self._pg("pg_ctl", "-D", str(self.dir), "-w", "-l", str(self.dir / "log"), "-o",
                 f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1", "start")

    def stop(self) -> None:
        self._pg("pg_ctl", "-D", str(self.dir), "-m", "fast", "-w", "stop")


EXITS = {"worker": 0}


def supervise(stack) -> None:
    """Start the worker again when it exited by itself (as ``flightmet up`` or systemd's
    Restart= would); counted, since an exit is itself a fault to report."""
    p = stack.procs.get("worker")
    if p is not None and p.poll() is not None:
        EXITS["worker"] += 1
        print(f"  worker exited by itself (status {p.returncode}); started again", flush=True)
        stack.procs.pop("worker")
        stack.start("worker")


def jobs_now(stack) -> list[Job]:
    try:
        with session_scope(stack.settings.catalog) as s:
            return list(s.scalars(select(Job)))
    except Exception:  # noqa: BLE001 - the catalog may be the thing restarting
        return []


ACTIVE = ("queued", "running", "waiting")


def feed(stack, dumps: list[Path], rng: random.Random, keep: int = 2) -> None:
    """Keep at least ``keep`` dumps' jobs not ended (forced reprocessing of a dump)."""
    supervise(stack)
    active = [j for j in jobs_now(stack) if j.state in ACTIVE and j.parent_id is None]
    for _ in range(keep - len(active)):
        r = stack.upload(rng.choice(dumps), reprocess="true")
        if r.status_code != 202:
            raise RuntimeError(f"upload refused: {r.text}")


def kill_once(stack, dumps, rng) -> tuple[float, str]:
    """SIGKILL the worker while a job is in a randomly chosen stage; restart it; the time
    until that job is claimed again."""
    target = rng.choice(["ingest", "navigation", "filter2", "flexure", "temperature", "wind",
                         "turbulence", "radiosonde", "publishing", "any"])
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        feed(stack, dumps, rng)
        running = [j for j in jobs_now(stack) if j.state == "running"
                   and (target == "any" or j.stage == target)]
        if running:
            break
        time.sleep(0.05)
    else:
        running = [j for j in jobs_now(stack) if j.state == "running"]
        if not running:
            return float("nan"), "none running"
    job = rng.choice(running)
    where = f"{job.stage or '?'} ({'flight' if job.parent_id else 'dump'}'s job)"
    time.sleep(rng.uniform(0.0, 0.5))
    stack.kill("worker")
    t0 = time.monotonic()
    with session_scope(stack.settings.catalog) as s:
        at_kill = s.get(Job, job.id)
    stack.start("worker")
    if at_kill.state != "running":  # it finished before the kill landed: no recovery
        return float("nan"), f"{where}, ended before the kill"
    while time.monotonic() - t0 < 300:
        with session_scope(stack.settings.catalog) as s:
            now = s.get(Job, job.id)
        if now.attempts > job.attempts or now.state != "running":
            return time.monotonic() - t0, where
        time.sleep(0.1)
    return float("inf"), where


def restart_once(stack, service, dumps, rng) -> float:
    """Restart a broker or the catalog while jobs run; time to the next progress written."""
    feed(stack, dumps, rng)
    deadline = time.monotonic() + 120
    while not any(j.state == "running" for j in jobs_now(stack)):
        if time.monotonic() > deadline:
            break
        time.sleep(0.1)
    service.stop()
    time.sleep(2.0)
    service.start()
    t0 = time.monotonic()
    dispose_all()
    seen = {j.id: (j.progress, j.state) for j in jobs_now(stack)}
    while time.monotonic() - t0 < 600:
        supervise(stack)
        now = {j.id: (j.progress, j.state) for j in jobs_now(stack)}
        if now and any(seen.get(k) != v for k, v in now.items()):
            return time.monotonic() - t0
        if not seen:
            seen = now
        time.sleep(0.2)
    return float("inf")


def audit(stack, dumps_uploaded: set[str]) -> dict:
    """Exactly once, no duplicate or half-visible result, no lost dump."""
    store = stack.settings.data_dir / "store"
    with session_scope(stack.settings.catalog) as s:
        jobs = list(s.scalars(select(Job)))
        results = list(s.scalars(select(Result)))
        flights = list(s.scalars(select(Flight)))
        dumps = {d.id: d for d in s.scalars(select(Dump))}
    by_job: dict[str, list[Result]] = {}
    for r in results:
        by_job.setdefault(r.job_id, []).append(r)
    kids: dict[str, list[Job]] = {}
    for j in jobs:
        if j.parent_id is not None:
            kids.setdefault(j.parent_id, []).append(j)
    parents = [j for j in jobs if j.parent_id is None]
    out = {"dump_jobs": len(parents), "flight_jobs": len(jobs) - len(parents),
           "succeeded_once": 0, "failed": 0, "not_finished": 0, "duplicate_results": 0,
           "results_of_dead_attempts": 0, "half_visible": 0, "lost_dumps": 0}
    for p in parents:
        mine = kids.get(p.id, [])
        once = p.state == "succeeded" and all(k.state == "succeeded" for k in mine)
        per_flight = {}
        for k in mine:
            per_flight[k.flight_id] = per_flight.get(k.flight_id, 0) + 1
            got = by_job.get(k.id, [])
            want = 0 if k.stage == "already current" else 1
            out["duplicate_results"] += max(0, len(got) - want)
            out["results_of_dead_attempts"] += sum(
                not r.storage_key.endswith((f"-a{k.attempts}", f"-a{k.attempts}-d"))
                for r in got)
            once = once and len(got) == want
        out["duplicate_results"] += sum(n - 1 for n in per_flight.values())
        once = once and (p.stage == "already current" or
                         sorted(per_flight) == sorted(p.flights or []))
        out["succeeded_once"] += once
        out["failed"] += p.state == "failed"
        out["not_finished"] += p.state in ACTIVE
    current = {r.id: r for r in results}
    for fl in flights:
        r = current.get(fl.result_id)
        if r is None:
            continue
        folder = store / r.storage_key
        complete = (folder / "report.json").is_file() and all(
            (folder / f"{p}.parquet").is_file() for p in r.products)
        out["half_visible"] += not complete
    for d in dumps_uploaded:
        row = dumps.get(d)
        out["lost_dumps"] += row is None or not (store / row.storage_key).is_file()
    return out


def run_broker(kind: str, root: Path, kills: int, seed: int) -> dict:
    rng = random.Random(seed)
    root.mkdir(parents=True)
    pg = PrivatePostgres(root)
    broker = (PrivateRedis if kind == "redis" else PrivateRabbit)(root)
    pg.start()
    try:
        broker.start()
    except Exception:
        pg.stop()
        raise
    dumps = [busgen_dump(root / f"d{i}" / "04300200.BLF", seconds=20, seed=100 + i)
             for i in range(2)]
    dumps += [two_flight_dump(root / f"d{i}", seconds=20, seed=100 + 2 * i) for i in (2, 3)]
    # Kills are deliberate here, and each kills both jobs of the 2-process worker: a job
    # may die many times, which production's max_attempts (3) would end as worker_lost.
    stack = make_stack(root / "data", catalog_url=pg.url, broker_url=broker.url,
                       job_pause_s=0.3, requeue_queued_after_s=5.0, max_attempts=50)
    stack.quiet = True
    uploaded = set()
    rec = {"kill": [], "broker_restart": [], "catalog_restart": []}
    stages = []
    try:
        stack.start()
        for d in dumps:
            uploaded.add(stack.upload(d).json()["dump_id"])
        tries = 0
        while len(rec["kill"]) < kills and tries < 2 * kills:
            tries += 1
            t, stage = kill_once(stack, dumps, rng)
            print(f"  {kind}: kill {tries} in {stage}: recovered in {t:.1f} s", flush=True)
            if t == t:  # a kill that landed after its job ended is not one
                rec["kill"].append(t)
                stages.append(stage)
        rec["broker_restart"].append(restart_once(stack, broker, dumps, rng))
        print(f"  {kind}: broker restart: {rec['broker_restart'][-1]:.1f} s", flush=True)
        rec["catalog_restart"].append(restart_once(stack, pg, dumps, rng))
        print(f"  {kind}: catalog restart: {rec['catalog_restart'][-1]:.1f} s", flush=True)
        deadline = time.monotonic() + 900
        while any(j.state in ACTIVE for j in jobs_now(stack)) \
                and time.monotonic() < deadline:
            supervise(stack)
            time.sleep(1.0)
        counts = audit(stack, uploaded)
    finally:
        stack.stop()
        broker.stop()
        pg.stop()
        dispose_all()
    counts["kills"] = len(rec["kill"])
    counts["kill_attempts"] = tries
    counts["worker_exits_by_itself"] = EXITS["worker"]
    EXITS["worker"] = 0
    return {"counts": counts, "recovery_s": rec, "kill_stages": stages}


def summary(values: list[float]) -> str:
    ok = [v for v in values if v == v]
    if not ok:
        return "n/a"
    return f"median {statistics.median(ok):.1f} s, max {max(ok):.1f} s (n={len(ok)})"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=20, help="effective SIGKILLs per broker")
    p.add_argument("--brokers", nargs="+", default=["redis", "rabbitmq"])
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    root = Path(tempfile.mkdtemp(prefix="flightmet-faults-"))
    os.chmod(root, 0o755)
    rows = []
    for kind in args.brokers:
        print(f"{kind}: {args.kills} worker kills, a broker restart, a catalog restart")
        out = run_broker(kind, root / kind, args.kills, args.seed)
        print(f"{kind}: counts {out['counts']}")
        print(f"{kind}: kill stages {out['kill_stages']}")
        for fault, values in out["recovery_s"].items():
            print(f"{kind}: recovery after {fault}: {summary(values)}")
        rows.append((kind, out))
    print_table(rows)
    shutil.rmtree(root, ignore_errors=True)


def print_table(rows) -> None:
    """One line per broker: the faults, the audit and the recovery per kind of fault."""
    print("\n| broker | SIGKILLs | broker restarts | catalog restarts | dumps' jobs completed "
          "exactly once | duplicates | half-visible results | lost dumps | recovery after "
          "SIGKILL | after broker restart | after catalog restart |")
    print("|" + " --- |" * 11)
    for kind, out in rows:
        c, r = out["counts"], out["recovery_s"]
        print(f"| {kind} | {c['kills']} | {len(r['broker_restart'])} | "
              f"{len(r['catalog_restart'])} | {c['succeeded_once']} of {c['dump_jobs']} "
              f"({c['flight_jobs']} flights' jobs) | {c['duplicate_results']} | "
              f"{c['half_visible']} | {c['lost_dumps']} | {summary(r['kill'])} | "
              f"{summary(r['broker_restart'])} | {summary(r['catalog_restart'])} |")


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    main()
