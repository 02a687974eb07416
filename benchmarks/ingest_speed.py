"""Ingest speed: a 4-hour simulated dump read and decoded, against the per-frame baseline.

    python benchmarks/ingest_speed.py [--drive DIR] [--baseline-files N]

(a) the baseline a user would write: python-can's BLFReader, then cantools'
``decode_message`` per frame; (b) flightmet's reader (``processing.ingest.flights.ingest``:
BLF as columns, vectorised decode, stream assembly, clock alignment). Each runs in its own
process so its peak resident memory is its own. The baseline runs on the first
``--baseline-files`` files (default 1, an hour of flight) to keep the run short; frames per
second are compared, which is what the ratio means.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def baseline(files: list[str]) -> dict:
    import can
    import cantools

    from processing.bus.codec import default_dbc_path

    db = cantools.database.load_file(str(default_dbc_path()))
    known = {m.frame_id for m in db.messages}
    t0 = time.perf_counter()
    n = 0
    for f in files:
        for msg in can.BLFReader(f):
            if msg.arbitration_id in known and len(msg.data) == 8:
                db.decode_message(msg.arbitration_id, msg.data)
            n += 1
    return {"frames": n, "seconds": time.perf_counter() - t0}


def ours(drive: str) -> dict:
    from processing.ingest.flights import ingest

    t0 = time.perf_counter()
    result = ingest(drive)
    dt = time.perf_counter() - t0
    frames = sum(r.get("frames", 0) for r in result.report["files"])
    return {"frames": frames, "seconds": dt, "flights": len(result.flights),
            "rows": result.flights[0].report["rows"]}


def _child(kind: str, arg: str) -> dict:
    """Run one side in a fresh interpreter; add its peak RSS."""
    code = (
        "import json, sys\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from benchmarks.ingest_speed import baseline, ours\n"
        f"r = {kind}({arg})\n"
        "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0]\n"
        "r['peak_rss_mb'] = int(hwm.split()[1]) / 1024\n"
        "print(json.dumps(r))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drive", help="an existing drive; default: simulate 'long' (4 h)")
    ap.add_argument("--baseline-files", type=int, default=1)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    tmp = None
    if args.drive:
        drive = Path(args.drive)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="flightmet-bench-")
        t0 = time.perf_counter()
        # In its own process, so the simulation's memory is not counted in the readers' peaks.
        subprocess.run([sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1]); "
                        "from processing.simulation.run import simulate; "
                        "simulate('long', int(sys.argv[2]), sys.argv[3])",
                        str(ROOT), str(args.seed), tmp.name], check=True, cwd=ROOT)
        print(f"simulated the 4-hour 'long' flight in {time.perf_counter() - t0:.1f} s")
        drive = Path(tmp.name) / "drive"
    files = sorted(str(p) for p in drive.glob("*.BLF"))
    size_mb = sum(Path(f).stat().st_size for f in files) / 1e6
    print(f"drive: {len(files)} BLF files, {size_mb:.1f} MB")
    # Three runs of (b), each in a fresh process (imports included); the median is reported.
    runs = sorted((_child("ours", repr(str(drive))) for _ in range(3)),
                  key=lambda r: r["seconds"])
    b = runs[1]
    a = _child("baseline", repr(files[: args.baseline_files]))
    fa = a["frames"] / a["seconds"]
    fb = b["frames"] / b["seconds"]
    print(f"(a) python-can BLFReader + cantools per frame: {a['frames']:,} frames in "
          f"{a['seconds']:.1f} s = {fa:,.0f} frames/s, peak RSS {a['peak_rss_mb']:.0f} MB")
    print(f"(b) flightmet ingest (decode + streams + clock): {b['frames']:,} frames in "
          f"{b['seconds']:.2f} s (median of 3; fastest {runs[0]['seconds']:.2f} s) = "
          f"{fb:,.0f} frames/s, peak RSS {b['peak_rss_mb']:.0f} MB")
    print(f"ratio (b)/(a): {fb / fa:.1f}x")
    if tmp:
        tmp.cleanup()


if __name__ == "__main__":
    main()
