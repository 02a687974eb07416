"""Time from ``flightmet up`` on an empty data folder to the sample flight's first result.

Prints the seconds to: the API answering, the sample job queued, the flight listed with a
result (products readable). ``--cold`` points numba's cache at an empty folder (as after a
fresh install); ``--prepare`` first runs the install step of deploy/demo.sh
(``flightmet up --prepare``) and prints its time.
Run: ``python benchmarks/first_result.py --cold --prepare``.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", help="data folder (default: a new temporary one)")
    p.add_argument("--timeout", type=float, default=900.0)
    p.add_argument("--cold", action="store_true", help="an empty numba cache")
    p.add_argument("--prepare", action="store_true", help="run the install step first")
    args = p.parse_args()
    data = Path(args.data or tempfile.mkdtemp(prefix="flightmet-first-"))
    port = free_port()
    env = {**os.environ, "FLIGHTMET_QUEUE": f"flightmet-{uuid.uuid4().hex[:8]}"}
    if args.cold:
        env["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="flightmet-numba-")
    if args.prepare:
        t = time.monotonic()
        subprocess.run([sys.executable, "-m", "service.cli", "up", "--prepare", "--data",
                        str(data)], cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL)
        print(f"install_step_s: {time.monotonic() - t:.1f}")
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "up", "--data", str(data),
                             "--port", str(port)], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    marks = {}
    try:
        token = None
        base = f"http://127.0.0.1:{port}"
        while time.monotonic() - t0 < args.timeout:
            for line in list(lines):
                if (m := re.search(r"admin token \(shown once\): (\S+)", line)):
                    token = m.group(1)
                    marks.setdefault("api_up_s", time.monotonic() - t0)
                if "sample flight uploaded" in line:
                    marks.setdefault("sample_queued_s", time.monotonic() - t0)
            if token:
                r = httpx.get(f"{base}/api/v1/flights", timeout=10,
                              headers={"Authorization": f"Bearer {token}"})
                done = [f for f in r.json().get("flights", []) if f["products"]]
                if done:
                    fid = done[0]["flight_id"]
                    w = httpx.get(f"{base}/api/v1/flights/{fid}/wind", timeout=30,
                                  params={"rate": 1, "format": "csv"},
                                  headers={"Authorization": f"Bearer {token}"})
                    marks["first_result_s"] = time.monotonic() - t0
                    marks["wind_rows"] = w.text.count("\n") - 1
                    break
            time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    for k, v in marks.items():
        print(f"{k}: {v:.1f}" if isinstance(v, float) else f"{k}: {v}")
    if "first_result_s" not in marks:
        print(f"no result within {args.timeout:.0f} s")


if __name__ == "__main__":
    main()
