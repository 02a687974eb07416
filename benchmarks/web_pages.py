"""Page timings: the flight list over 10,000 flights and a 4-hour flight's page and plots.

Builds a catalog of ``--flights`` flights (each with its own report.json and diagnosis.json)
plus one synthetic flight of ``--hours`` at 20 Hz (tests/web/archive.py: products, the
chain's radiosonde and turbulence analyses, a diagnosis), serves it with uvicorn as
``flightmet up`` does, and times requests over HTTP with a bearer token: the first
(cold: nothing cached) and the median of ``--repeat`` more.

    python -m benchmarks.web_pages [--flights 10000] [--hours 4] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service import app_logic  # noqa: E402
from service.auth import create_token  # noqa: E402
from service.catalog.db import migrate  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.up import wait_healthy  # noqa: E402
from tests.service.conftest import free_port  # noqa: E402
from tests.web.archive import (  # noqa: E402
    START_GPS_S,
    gps_to_utc,
    many_flights,
    publish,
    synthetic_flight,
)

FLIGHT = "20260501T020144Z"


def build(data: Path, flights: int, hours: float) -> tuple[Settings, str]:
    settings = Settings(data_dir=data)
    migrate(settings.catalog)
    ctx = app_logic.Context(settings)
    t0 = time.perf_counter()
    folder = synthetic_flight(data.parent / "folders" / FLIGHT, hours, seed=1)
    res = publish(ctx, folder, FLIGHT, "D-LONG", gps_to_utc(START_GPS_S),
                  gps_to_utc(START_GPS_S + hours * 3600))
    t1 = time.perf_counter()
    many_flights(ctx, flights, res, own_documents=True)
    t2 = time.perf_counter()
    print(f"built: {hours:g}-hour flight in {t1 - t0:.1f} s, {flights} catalog flights with "
          f"their documents in {t2 - t1:.1f} s")
    return settings, create_token(settings.catalog, "reader", "benchmark")


def timed(client: httpx.Client, url: str, repeat: int) -> tuple[float, float, int]:
    """Cold and median warm seconds, and the body's bytes."""
    times, size = [], 0
    for _ in range(repeat + 1):
        t0 = time.perf_counter()
        r = client.get(url)
        times.append(time.perf_counter() - t0)
        if r.status_code != 200:
            raise SystemExit(f"{url}: HTTP {r.status_code}: {r.text[:300]}")
        size = len(r.content)
    return times[0], statistics.median(times[1:]), size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--flights", type=int, default=10_000)
    ap.add_argument("--hours", type=float, default=4.0)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="flightmet-web-bench-") as tmp:
        settings, token = build(Path(tmp) / "data", args.flights, args.hours)
        port = free_port()
        env = {**os.environ, **settings.child_env(), "FLIGHTMET_LOG_LEVEL": "WARNING"}
        api = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory",
                                "service.api:create_app", "--port", str(port),
                                "--log-level", "warning"], env=env, cwd=ROOT)
        try:
            base = f"http://127.0.0.1:{port}"
            wait_healthy(base, 60)
            mid = START_GPS_S + args.hours * 1800
            urls = [
                ("flight list, page 1 (50 rows, newest first)", "/"),
                ("flight list, page 100", "/?page=100"),
                ("flight list, last page", f"/?page={(args.flights + 1 + 49) // 50}"),
                ("flight list, sorted by duration", "/?sort=duration&order=desc"),
                ("flight list, one aircraft and a year, 200 rows",
                 "/?aircraft=D-EFGH&date_from=2021-01-01&date_to=2021-12-31&per_page=200"),
                (f"{args.hours:g}-hour flight page (HTML, SVG figures)", f"/flights/{FLIGHT}"),
                ("  wind series, whole flight, 1200 px", f"/flights/{FLIGHT}/series/wind?px=1200"),
                ("  temperature series, whole flight, 1200 px",
                 f"/flights/{FLIGHT}/series/temperature?px=1200"),
                ("  wind series, 10 min window", f"/flights/{FLIGHT}/series/wind?px=1200"
                 f"&start={mid}&end={mid + 600}"),
                ("  wind series, 10 s window", f"/flights/{FLIGHT}/series/wind?px=1200"
                 f"&start={mid}&end={mid + 10}"),
                ("  download 10 min of wind, CSV", f"/flights/{FLIGHT}/download?product=wind"
                 f"&format=csv&start={mid}&end={mid + 600}"),
            ]
            with httpx.Client(base_url=base, timeout=120,
                              headers={"Authorization": f"Bearer {token}"}) as c:
                print(f"{'request':52s} {'cold s':>8s} {'warm s':>8s} {'bytes':>10s}")
                for label, url in urls:
                    cold, warm, size = timed(c, url, args.repeat)
                    print(f"{label:52s} {cold:8.3f} {warm:8.3f} {size:10d}")
        finally:
            api.terminate()
            api.wait(20)


if __name__ == "__main__":
    main()
