"""End to end through real processes: uvicorn, a Celery worker and beat; embedded and
Redis/PostgreSQL. The service's answers must equal what `flightmet process` wrote."""

from __future__ import annotations

import io
import json
import math
import time

import pandas as pd
import pytest

VOLATILE = {"stage_seconds"}
NAMED_PRODUCTS = {"wind", "temperature", "navigation"}
NAMED_DOCUMENTS = {"report", "radiosonde", "diagnosis"}


def _strict(obj):
    """JSON as the API sends it: NaN and infinities become null (strict JSON)."""
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_strict(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _clean(report: dict) -> dict:
    return _strict({k: v for k, v in report.items() if k not in VOLATILE})


#: the short sample flight takes about a minute through the chain; a stuck job fails here
PROCESS_TIMEOUT_S = 600.0


@pytest.fixture(scope="module")
def processed(stack, sample):
    r = stack.upload(sample.dump, sample.aircraft)
    assert r.status_code == 202, r.text
    up = r.json()
    seen = []
    deadline = time.monotonic() + PROCESS_TIMEOUT_S
    with stack.client("reader") as c:
        while (job := c.get(f"/api/v1/jobs/{up['job_id']}").json())["state"] in (
                "queued", "running", "waiting"):
            # The dump's overall progress; the stage is its flight's job's once it fanned out.
            step = job["children"][0] if job["children"] else job
            seen.append((step["stage"], job["progress"], dict(step["stages"])))
            assert stack.procs["worker"].poll() is None, \
                f"the stack's Celery worker exited ({stack.procs['worker'].returncode}): {job}"
            assert time.monotonic() < deadline, f"job still {job['state']}: {job}"
            time.sleep(0.1)
    assert job["state"] == "succeeded", job
    return up, job, seen


def source_id(stack, fid: str) -> str:
    with stack.client("reader") as c:
        return c.get(f"/api/v1/flights/{fid}").json()["source_flight_id"]


def test_upload_job_succeeds_with_the_flights_of_flightmet_process(processed, stack, sample):
    _, job, _ = processed
    expected = sorted(p.name for p in sample.reference.iterdir() if p.is_dir())
    assert sorted(source_id(stack, f) for f in job["flights"]) == expected
    assert job["progress"] == 1.0 and job["error"] is None
    assert job["stages"]["navigation"] == job["stages"]["wind"] == 1.0


def test_progress_moves_during_navigation(processed):
    _, _, seen = processed
    during = sorted({p for stage, p, _ in seen if stage == "navigation"})
    inside = sorted({st["navigation"] for stage, _, st in seen if stage == "navigation"})
    assert len(during) >= 2 and len(inside) >= 2, seen
    progress = [p for _, p, _ in seen]
    assert progress == sorted(progress)


def test_every_product_equals_the_cli_output(processed, stack, sample):
    """Generic over whatever the chain writes: Parquet products and JSON documents."""
    _, job, _ = processed
    with stack.client("reader") as c:
        for fid in job["flights"]:
            folder = sample.reference / source_id(stack, fid)
            for f in sorted(folder.glob("*.parquet")):
                path = f.stem if f.stem in NAMED_PRODUCTS else f"products/{f.stem}"
                r = c.get(f"/api/v1/flights/{fid}/{path}", params={"format": "parquet"})
                assert r.status_code == 200, (f.name, r.text)
                got = pd.read_parquet(io.BytesIO(r.content))
                pd.testing.assert_frame_equal(got, pd.read_parquet(f), check_dtype=True)
            for f in sorted(folder.glob("*.json")):
                path = f.stem if f.stem in NAMED_DOCUMENTS else f"documents/{f.stem}"
                r = c.get(f"/api/v1/flights/{fid}/{path}")
                assert r.status_code == 200, (f.name, r.text)
                want = json.loads(f.read_text())
                assert _clean(r.json()) == _clean(want), f.name


def test_flight_listing_and_filters(processed, stack):
    _, job, _ = processed
    with stack.client("reader") as c:
        listing = c.get("/api/v1/flights").json()
        flights = listing["flights"]
        assert [f["flight_id"] for f in flights] == job["flights"]
        assert listing["total"] == len(flights) and listing["next_offset"] is None
        f0 = flights[0]
        assert f0["state"] == "succeeded" and f0["current"]
        assert c.get("/api/v1/flights", params={"date_from": f0["date"], "date_to": f0["date"]}
                     ).json()["flights"]
        assert not c.get("/api/v1/flights", params={"processing_version": "0.0.0"}
                         ).json()["flights"]
        assert not c.get("/api/v1/flights", params={"aircraft": "no such aircraft"}
                         ).json()["flights"]
        r = c.get("/api/v1/flights", params={"date_from": "yesterday"})
        assert r.status_code == 422 and "date_from" in r.json()["error"]["message"]


def test_missing_products_are_a_clear_404(processed, stack):
    _, job, _ = processed
    fid = job["flights"][0]
    with stack.client("reader") as c:
        products = c.get("/api/v1/flights").json()["flights"][0]["products"]
        for name in ("wind", "temperature", "radiosonde", "diagnosis"):
            if name in products:
                continue
            r = c.get(f"/api/v1/flights/{fid}/{name}")
            if r.status_code == 200:
                continue
            err = r.json()["error"]
            assert r.status_code == 404 and err["code"] == "not_found"
            assert fid in err["message"] and name in err["message"]


def test_same_dump_twice_same_dump_and_job_unless_asked(processed, stack, sample):
    up, _, _ = processed
    again = stack.upload(sample.dump, sample.aircraft).json()
    assert again["dump_id"] == up["dump_id"] and again["job_id"] == up["job_id"]
    assert again["duplicate"] and not again["new_job"]
    forced = stack.upload(sample.dump, sample.aircraft, reprocess="true").json()
    assert forced["dump_id"] == up["dump_id"] and forced["job_id"] != up["job_id"]
    job = stack.wait_job(forced["job_id"])
    assert job["state"] == "succeeded" and job["flights"] == processed[1]["flights"]


def test_unreadable_dump_fails_with_a_4xx_reason(stack, tmp_path):
    bad = tmp_path / "05010300.BLF"
    bad.write_bytes(b"this is not a BLF file " * 200)
    r = stack.upload(bad)
    assert r.status_code == 202, r.text
    job = stack.wait_job(r.json()["job_id"])
    assert job["state"] == "failed"
    err = job["error"]
    assert err["status"] == 422 and err["code"] == "bad_input"
    assert "05010300.BLF" in err["message"]
    assert err["details"]["contents"]["raw"] == ["05010300.BLF"]
    assert job["attempts"] == 1
    with stack.client("reader") as c:
        dump = c.get(f"/api/v1/dumps/{r.json()['dump_id']}").json()
    assert dump["state"] == "rejected" and "05010300.BLF" in dump["rejected"]["reason"]


def test_health_and_metrics(stack, processed):
    import httpx

    assert httpx.get(f"{stack.url}/healthz").json()["status"] == "ok"
    text = httpx.get(f"{stack.url}/metrics").text
    assert 'flightmet_jobs{state="succeeded"}' in text
    assert "flightmet_http_requests_total" in text


def test_sounding_is_read_matched_and_its_flights_reprocessed(processed, stack, sample):
    assert sample.sounding is not None, "the simulator writes a sounding beside each flight"
    _, job, _ = processed
    with stack.client("uploader") as c:
        r = c.post("/api/v1/soundings", files={"file": (sample.sounding.name,
                                                        sample.sounding.read_bytes())})
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["soundings"][0]["levels"] > 10 and out["soundings"][0]["launch_time"]
        assert {m["flight_id"] for m in out["matched"]} == set(job["flights"])
        assert len(out["jobs"]) == 1
        bad = c.post("/api/v1/soundings", files={"file": ("x.txt", b"no sounding here\n")})
        assert bad.status_code == 422 and "x.txt" in bad.json()["error"]["message"]
    redone = stack.wait_job(out["jobs"][0])
    assert redone["state"] == "succeeded", redone
    with stack.client("reader") as c:
        fid = job["flights"][0]
        flight = c.get("/api/v1/flights").json()["flights"][0]
        r = c.get(f"/api/v1/flights/{fid}/radiosonde")
        if "radiosonde" in flight["documents"]:
            assert r.status_code == 200 and r.json()
        else:
            assert r.status_code == 404 and "radiosonde" in r.json()["error"]["message"]


def test_job_runs_the_closed_loop_like_flightmet_diagnose(sample, tmp_path):
    """With the diagnosis on (the service's default), the job's diagnosis document is the
    one `flightmet diagnose` writes for the same dump: the same effects, statistics and
    estimates (the loop is deterministic)."""
    from processing.diagnostics.run import diagnose
    from tests.service.conftest import make_stack

    # The GPS lag left out of the configuration, so that the loop has a candidate to test.
    aircraft = tmp_path / "aircraft.toml"
    aircraft.write_text(sample.aircraft.read_text().replace("gps_lag = true", "gps_lag = false"))
    stack = make_stack(tmp_path / "stack", diagnose=True)
    try:
        stack.start()
        up = stack.upload(sample.dump, aircraft).json()
        # The products are readable while the diagnosis runs (switched in first).
        with stack.client("reader") as c:
            while (job := c.get(f"/api/v1/jobs/{up['job_id']}").json())["stage"] != \
                    "diagnosis" and job["state"] in ("queued", "running"):
                time.sleep(0.1)
            if job["stage"] == "diagnosis":
                assert job["flights"] and c.get(f"/api/v1/flights/{job['flights'][0]}/wind",
                                                params={"rate": 1}).status_code == 200
        job = stack.wait_job(up["job_id"], timeout=600)
        assert job["state"] == "succeeded", job
        fid = job["flights"][0]
        with stack.client("reader") as c:
            r = c.get(f"/api/v1/flights/{fid}/diagnosis")
        assert r.status_code == 200, r.text
        got = r.json()
    finally:
        stack.stop()
    want = diagnose(sample.dump, tmp_path / "cli", aircraft=aircraft)[0]
    assert want["tested"], "the loop had no candidate"
    assert got["flight_id"] == want["flight_id"]
    assert [i["effect"] for i in got["iterations"]] == [i["effect"] for i in want["iterations"]]
    assert [t["effect"] for t in got["tested"][0]] == [t["effect"] for t in want["tested"][0]]
    for a, b in zip(got["tested"][0], want["tested"][0], strict=True):
        assert a["statistic"] == pytest.approx(b["statistic"], rel=1e-9)
