"""The pages in a real browser (Debian's Chromium driven by Playwright) against `flightmet up`.

One walk through what a user does: sign in with the keyboard, find the sample flight that
`flightmet up` loads, open it, see the QC shading, zoom a plot down to seconds, download the
window, upload a dump with its aircraft.toml and watch its job reach done without a reload,
sign out. Accessibility basics are checked on every page (labels, alt text, contrast).
Screenshots (and the downloaded window) are written to out/web-screenshots/ (gitignored).
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import tomli_w

from processing.config import reference_aircraft
from tests.service.conftest import FAST, ROOT, busgen_dump, free_port

CHROMIUM = Path("/usr/bin/chromium")
LAUNCH_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
               "--no-first-run", "--disable-background-networking",
               "--disable-component-update", "--disable-sync"]
JOB_TIMEOUT_S = 900  # the sample's first processing on a loaded 2-core machine
#: The service tests' short timings, with time limits a loaded machine stays within.
SETTINGS = {**FAST, "job_soft_time_limit_s": JOB_TIMEOUT_S, "job_time_limit_s": 960,
            "broker_visibility_timeout_s": 1000}
#: Test artefacts, kept after the run (the folder is gitignored).
SCREENSHOTS = ROOT / "out" / "web-screenshots"
#: WCAG 2 AA contrast for body text.
MIN_CONTRAST = 4.5


@dataclass
class Up:
    url: str
    token: str
    sample_job: str
    proc: subprocess.Popen
    shots: Path
    data: Path


def _reader(stream, q: queue.Queue) -> None:
    for line in stream:
        q.put(line)


def _wait_line(q: queue.Queue, pattern: str, deadline: float, seen: list) -> re.Match:
    rx = re.compile(pattern)
    while time.monotonic() < deadline:
        try:
            line = q.get(timeout=1.0)
        except queue.Empty:
            continue
        seen.append(line)
        if m := rx.search(line):
            return m
    raise AssertionError(f"flightmet up never printed {pattern!r}; it printed: {seen}")


@pytest.fixture(scope="module")
def up(tmp_path_factory):
    """`flightmet up` on a fresh data folder (short timings, no closed loop), stopped after."""
    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            raise RuntimeError("CI: /usr/bin/chromium missing (deploy/test.sh installs it)")
        pytest.skip("Debian's chromium is not installed (deploy/test.sh installs it)")
    tmp = tmp_path_factory.mktemp("up")
    port = free_port()
    env = {**os.environ, **{f"FLIGHTMET_{k.upper()}": str(v) for k, v in SETTINGS.items()}}
    cmd = [sys.executable, "-m", "service.cli", "up", "--data", str(tmp / "data"),
           "--port", str(port)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(proc.stdout, lines), daemon=True).start()
    seen: list = []
    try:
        deadline = time.monotonic() + 240
        token = _wait_line(lines, r"admin token \(shown once\): (\S+)", deadline, seen)[1]
        job = _wait_line(lines, r"sample flight uploaded: job (\w+)", deadline, seen)[1]
        shots = SCREENSHOTS
        shutil.rmtree(shots, ignore_errors=True)
        shots.mkdir(parents=True)
        yield Up(f"http://127.0.0.1:{port}", token, job, proc, shots, tmp / "data")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def wait_job(up: Up, job_id: str) -> dict:
    deadline = time.monotonic() + JOB_TIMEOUT_S
    with httpx.Client(base_url=up.url, headers={"Authorization": f"Bearer {up.token}"}) as c:
        while time.monotonic() < deadline:
            job = c.get(f"/api/v1/jobs/{job_id}").json()
            if job["state"] in ("succeeded", "failed"):
                return job
            time.sleep(1.0)
    raise AssertionError(f"job {job_id} not done after {JOB_TIMEOUT_S} s: {job}")


@pytest.fixture(scope="module")
def browser(up):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=LAUNCH_ARGS)
        try:
            yield b
        finally:
            b.close()


ACCESSIBILITY_JS = (Path(__file__).with_name("accessibility.js")).read_text()


def check_accessibility(page) -> None:
    got = page.evaluate(ACCESSIBILITY_JS, MIN_CONTRAST)
    assert got == {"unlabelled": [], "noAlt": [], "lowContrast": []}, (page.url, got)


def shot(up: Up, page, name: str, **kw) -> Path:
    path = up.shots / f"{name}.png"
    page.screenshot(path=str(path), **kw)
    print(f"screenshot: {path}")
    return path


def window_span(page) -> float:
    a, b = (float(x) for x in page.get_attribute("#charts", "data-window").split(","))
    return b - a


def wait_until(page, expression: str, timeout_s: float = 30.0):
    """Poll ``expression`` until truthy (the pages' CSP forbids Playwright's in-page eval)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := page.evaluate(expression):
            return value
        time.sleep(0.1)
    raise AssertionError(f"{expression} still false after {timeout_s} s on {page.url}")


def wait_reload(page, before: str) -> None:
    wait_until(page, f"document.getElementById('charts').dataset.loaded !== '{before}'")


def upload_files(tmp: Path) -> tuple[Path, Path]:
    dump = busgen_dump(tmp / "05020300.BLF", seconds=60.0, seed=5)
    cfg = reference_aircraft()
    aircraft = tmp / "aircraft.toml"
    aircraft.write_text(tomli_w.dumps({"aircraft": {"name": "browser test"}, "positions": {
        "gps1": list(cfg.gps1_m), "gps2": list(cfg.gps2_m), "probe": list(cfg.probe_m)}}))
    return dump, aircraft


def test_a_user_signs_in_reads_a_flight_uploads_and_signs_out(up, browser, tmp_path):
    page = browser.new_page(viewport={"width": 1280, "height": 900}, accept_downloads=True)
    errors: list = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)

    # sign in with the keyboard: the skip link first, the token field focused
    page.goto(up.url + "/")
    assert page.url.startswith(up.url + "/login")
    assert page.evaluate("document.activeElement.id") == "token"
    page.keyboard.press("Shift+Tab")
    page.keyboard.press("Shift+Tab")
    assert page.evaluate("document.activeElement.className") == "skip"
    assert page.evaluate("document.activeElement.getBoundingClientRect().left") >= 0  # shown
    check_accessibility(page)
    page.focus("#token")
    page.keyboard.type(up.token)
    shot(up, page, "01-sign-in")
    page.keyboard.press("Enter")
    page.wait_for_url(up.url + "/")

    # the sample flight in the list once its job is done
    job = wait_job(up, up.sample_job)
    assert job["state"] == "succeeded", job
    flight = job["flights"][0]
    page.reload()
    link = page.locator(f'#flights a[href="/flights/{flight}"]')
    assert link.count() == 1
    check_accessibility(page)
    shot(up, page, "02-flights")

    # open it: plots drawn, QC shading on the wind plots
    link.click()
    page.wait_for_selector("#charts[data-loaded]", state="attached", timeout=30_000)
    wind = page.locator("#c-wind")
    assert int(wind.get_attribute("data-qc-intervals")) > 0
    assert wind.get_attribute("data-decimated") == "true"
    assert int(wind.get_attribute("data-points")) <= 2 * 1280
    check_accessibility(page)
    shot(up, page, "03-flight", full_page=True)

    # zoom by dragging across the end of the wind plot (the landing roll is QC-flagged):
    # a window of seconds gets the samples themselves and their shading
    whole = window_span(page)
    box = page.locator("#c-wind .u-over").bounding_box()
    y = box["y"] + box["height"] / 2
    loaded = page.get_attribute("#charts", "data-loaded")
    page.mouse.move(box["x"] + 0.88 * box["width"], y)
    page.mouse.down()
    page.mouse.move(box["x"] + 0.995 * box["width"], y, steps=8)
    page.mouse.up()
    wait_reload(page, loaded)
    dragged = window_span(page)
    assert 0.10 * whole < dragged < 0.13 * whole  # 11.5 % of the width dragged
    assert dragged < 60.0
    assert wind.get_attribute("data-decimated") == "false"
    assert wind.get_attribute("data-points") == wind.get_attribute("data-samples")
    assert int(wind.get_attribute("data-qc-intervals")) > 0
    page.locator("#c-wind").scroll_into_view_if_needed()
    shot(up, page, "04-zoomed-to-seconds")
    # the zoom buttons work from the keyboard
    loaded = page.get_attribute("#charts", "data-loaded")
    page.focus("#zoom-in")
    page.keyboard.press("Enter")
    wait_reload(page, loaded)
    assert abs(window_span(page) - dragged / 4) < 0.5

    # download the plotted window as CSV: every row inside it
    start, end = page.input_value("#dl-start"), page.input_value("#dl-end")
    with page.expect_download() as got:
        page.click("#download")
    csv_path = tmp_path / got.value.suggested_filename
    got.value.save_as(csv_path)
    rows = list(csv.DictReader(io.StringIO(csv_path.read_text())))
    times = [dt.datetime.fromisoformat(r["time"]) for r in rows]
    t0, t1 = dt.datetime.fromisoformat(start), dt.datetime.fromisoformat(end)
    assert len(rows) > 100 and t0 <= min(times) and max(times) < t1  # 20 Hz for > 5 s
    shutil.copy(csv_path, up.shots / csv_path.name)

    # upload a dump with its aircraft.toml; the job row moves to done without a reload
    dump, aircraft = upload_files(tmp_path)
    page.goto(up.url + "/jobs")
    page.evaluate("window.stillTheSamePage = true")
    page.set_input_files("#upload-file", str(dump))
    page.set_input_files("#upload-aircraft", str(aircraft))
    page.click("#upload-button")
    wait_until(page, "document.getElementById('upload-status').dataset.jobId", 60.0)
    new_job = page.get_attribute("#upload-status", "data-job-id")
    assert page.evaluate("document.getElementById('upload-progress').value") == 100
    states = []
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while time.monotonic() < deadline:
        row = page.locator(f"#job-{new_job}")
        state = row.get_attribute("data-state") if row.count() else None
        if state and (not states or states[-1] != state):
            states.append(state)
            if state == "running":
                shot(up, page, "05-job-running", full_page=True)
        if state in ("succeeded", "failed"):
            break
        time.sleep(0.2)
    print(f"job states seen on the page: {states}")
    assert states[-1] == "succeeded", (states, page.locator(f"#job-{new_job}").inner_text())
    assert page.evaluate("window.stillTheSamePage") is True  # no reload
    check_accessibility(page)
    shot(up, page, "06-job-done", full_page=True)

    # sign out: the pages need signing in again
    page.click("#signout")
    page.wait_for_url(re.compile(r".*/login$"))
    page.goto(up.url + "/jobs")
    assert "/login" in page.url
    shot(up, page, "07-signed-out")
    assert errors == []


def test_a_flight_with_every_document_reads_in_the_browser(up, browser, tmp_path):
    """A synthetic flight with radiosonde, turbulence and diagnosis documents and a report
    figure, put in the running service's catalog; the page fetched with a bearer header."""
    from service import app_logic
    from service.settings import Settings
    from tests.web.archive import (
        DIAGNOSIS_EXAMPLE,
        START_GPS_S,
        gps_to_utc,
        publish,
        synthetic_flight,
    )

    fid = "20260601T100000Z"
    folder = synthetic_flight(tmp_path / fid, 0.3, seed=4, start_gps_s=START_GPS_S + 86400)
    shutil.copy(DIAGNOSIS_EXAMPLE.with_name("iteration_1.png"), folder / "iteration_1.png")
    ctx = app_logic.Context(Settings(data_dir=up.data))
    publish(ctx, folder, fid, "D-DOCS", gps_to_utc(START_GPS_S + 86400),
            gps_to_utc(START_GPS_S + 86400 + 0.3 * 3600))
    context = browser.new_context(viewport={"width": 1280, "height": 900},
                                  extra_http_headers={"Authorization": f"Bearer {up.token}"})
    page = context.new_page()
    errors: list = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.goto(f"{up.url}/flights/{fid}")
    page.wait_for_selector("#charts[data-loaded]", state="attached", timeout=30_000)
    assert page.locator("section[aria-labelledby=sonde-h] svg").count() == 4  # 2 profiles
    assert page.locator("section[aria-labelledby=turb-h] svg text", has_text="-5/3 slope"
                        ).count() == 1
    assert "gps_lag" in page.inner_text("#found")
    img = page.locator("img[src$='iteration_1.png']")
    img.scroll_into_view_if_needed()
    wait_until(page, "[...document.images].every((i) => i.complete)")
    assert img.evaluate("i => i.naturalWidth") > 100
    check_accessibility(page)
    shot(up, page, "08-flight-with-documents", full_page=True)
    assert errors == []
    context.close()
