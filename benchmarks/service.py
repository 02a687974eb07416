"""Service throughput, scaling, query latency and worker memory on this machine.

    .venv/bin/python benchmarks/service.py --flights 6

For 1 and 2 worker processes (embedded broker, SQLite catalog, local store): upload N
simulated 'short' flights (different seeds) and time until every job succeeded, then
reprocess them all (forced; decoded streams come from the cache) and time that; report
flights/hour and the 2/1 ratio. Then p50/p99 latency of a 1-hour window of 20 Hz wind in
each format (a 'short' flight is shorter than an hour: the window is then the whole flight,
and the printed row count says so), and the resident memory of each worker process.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.auth import create_token  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.up import child_env, commands, prepare, stop, wait_healthy  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_dumps(n: int, folder: Path, scenario: str = "short") -> list[tuple[Path, Path]]:
    """N zipped drives of a scenario with seeds 1..N, and their aircraft.toml."""
    from processing.simulation.run import simulate

    out = []
    for seed in range(1, n + 1):
        sim = folder / f"sim{seed}"
        simulate(scenario, seed, sim)
        archive = folder / f"drive{seed}.zip"
        with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
            for p in sorted((sim / "drive").rglob("*")):
                if p.is_file():
                    zf.write(p, p.relative_to(sim / "drive").as_posix())
        out.append((archive, sim / "aircraft.toml"))
    return out


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out += [int(c) for c in text]
    return out


def wait_all(client: httpx.Client, job_ids: list[str], timeout: float = 1800.0) -> None:
    deadline = time.monotonic() + timeout
    pending = set(job_ids)
    while pending and time.monotonic() < deadline:
        for j in list(pending):
            state = client.get(f"/api/v1/jobs/{j}").json()["state"]
            if state == "failed":
                raise RuntimeError(f"job {j} failed: {client.get(f'/api/v1/jobs/{j}').json()}")
            if state == "succeeded":
                pending.discard(j)
        time.sleep(0.2)
    if pending:
        raise RuntimeError(f"{len(pending)} job(s) not done after {timeout} s")


def run_once(workers: int, dumps, tmp: Path) -> dict:
    """Upload and reprocess every dump with ``workers`` worker processes."""
    settings = Settings(data_dir=tmp / f"w{workers}", port=free_port(),
                        worker_concurrency=workers, log_level="WARNING")
    prepare(settings)
    token = create_token(settings.catalog, "admin", "benchmark")
    env, cmds = child_env(settings), commands(settings)
    import subprocess

    procs = {n: subprocess.Popen(cmds[n], env=env, start_new_session=True,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for n in ("api", "worker")}
    base = f"http://127.0.0.1:{settings.port}"
    try:
        wait_healthy(base)
        time.sleep(3.0)  # let the worker connect
        client = httpx.Client(base_url=base, timeout=120,
                              headers={"Authorization": f"Bearer {token}"})
        t0 = time.perf_counter()
        jobs = []
        for archive, aircraft in dumps:
            r = client.post("/api/v1/uploads", files={"file": (archive.name,
                                                               archive.read_bytes()),
                                                      "aircraft": ("aircraft.toml",
                                                                   aircraft.read_bytes())})
            jobs.append(r.json()["job_id"])
        wait_all(client, jobs)
        upload_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        out = client.post("/api/v1/reprocess", json={"force": True}).json()
        wait_all(client, out["jobs"])
        reprocess_s = time.perf_counter() - t1
        mem = [round(rss_mib(p), 1) for p in children(procs["worker"].pid)]
        latency = query_latency(client) if workers == 1 else None
        return {"workers": workers, "flights": len(dumps), "upload_s": round(upload_s, 1),
                "upload_flights_per_hour": round(len(dumps) / upload_s * 3600),
                "reprocess_s": round(reprocess_s, 1),
                "reprocess_flights_per_hour": round(len(out["jobs"]) / reprocess_s * 3600),
                "worker_process_rss_mib": mem, "latency": latency}
    finally:
        stop(procs)


def query_latency(client: httpx.Client, n: int = 40) -> dict:
    """p50/p99 of a one-hour window of 20 Hz wind (or the first product) in each format."""
    flight = client.get("/api/v1/flights").json()["flights"][0]
    product = "wind" if "wind" in flight["products"] else (flight["products"] or [None])[0]
    if product is None:
        return {"note": "no product to query yet"}
    path = product if product in ("wind", "temperature", "navigation") else \
        f"products/{product}"
    first = client.get(f"/api/v1/flights/{flight['flight_id']}/{path}",
                       params={"rate": 1, "format": "json"})
    first.raise_for_status()
    start = first.json()["columns"]["gps_time_s"][0] - 0.5
    params = {"start": start, "end": start + 3600.0, "rate": 20}
    out = {"product": product, "rows": None}
    for fmt in ("json", "csv", "parquet"):
        times = []
        for _ in range(n):
            t = time.perf_counter()
            r = client.get(f"/api/v1/flights/{flight['flight_id']}/{path}",
                           params={**params, "format": fmt})
            times.append((time.perf_counter() - t) * 1000)
            r.raise_for_status()
        if fmt == "json":
            out["rows"] = r.json()["rows"]
        times.sort()
        out[fmt] = {"p50_ms": round(statistics.median(times), 1),
                    "p99_ms": round(times[min(len(times) - 1, int(0.99 * len(times)))], 1),
                    "bytes": len(r.content)}
    out["window_s"] = round(out["rows"] / 20.0, 1) if out["rows"] else None
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flights", type=int, default=6)
    p.add_argument("--scenario", default="short",
                   help="simulated scenario of every flight (calibration: 25 min each)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="flightmet-bench-") as tmp:
        tmp = Path(tmp)
        dumps = make_dumps(args.flights, tmp / "dumps", args.scenario)
        one = run_once(1, dumps, tmp)
        two = run_once(2, dumps, tmp)
    summary = {
        "scenario": args.scenario,
        "one_worker": one, "two_workers": two,
        "scaling_2_over_1_upload": round(two["upload_flights_per_hour"]
                                         / one["upload_flights_per_hour"], 2),
        "scaling_2_over_1_reprocess": round(two["reprocess_flights_per_hour"]
                                            / one["reprocess_flights_per_hour"], 2),
    }
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
