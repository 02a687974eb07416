"""The pages in process: sessions, CSRF, roles, the flight table, decimation, downloads.

A synthetic 30-minute flight (tests/web/archive.py) with known samples is the truth for the
decimated series and the downloads; 30 catalog flights with known dates, aircraft and
durations are the truth for filtering, sorting and paging.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import re
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
from sqlalchemy import select, update

from service.catalog.db import session_scope
from service.catalog.models import Token
from service.web import data, series
from service.web.session import COOKIE, LOGIN_COOKIE
from tests.service.inproc import make_inproc
from tests.web.archive import (
    DIAGNOSIS_EXAMPLE,
    START_GPS_S,
    gps_to_utc,
    many_flights,
    publish,
    synthetic_flight,
)

FLIGHT = "20260501T020144Z"
HOURS = 0.5
BULK = 30
PNG = b"\x89PNG\r\n\x1a\n" + bytes(range(64))  # served as stored, never decoded


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("web")
    ip = make_inproc(tmp / "data", session_max_age_s=3600)
    folder = synthetic_flight(tmp / "folders" / FLIGHT, HOURS, seed=3)
    (folder / "plots").mkdir()
    (folder / "plots" / "profile_1.png").write_bytes(PNG)
    res = publish(ip.ctx, folder, FLIGHT, "D-TEST", gps_to_utc(START_GPS_S),
                  gps_to_utc(START_GPS_S + HOURS * 3600))
    many_flights(ip.ctx, BULK, res)
    ip.folder = folder
    return ip


def sign_in(ip, role: str, client=None):
    """Sign in through the form; the client then carries the session cookie."""
    c = client or ip.client
    page = c.get("/login")
    csrf = re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)
    r = c.post("/login", data={"token": ip.tokens[role], "csrf": csrf, "next": "/jobs"},
               follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/jobs", r.text
    return r


def csrf_of(html: str) -> str:
    return re.search(r'name="csrf" value="([^"]+)"', html).group(1)


def fresh(ip):
    from fastapi.testclient import TestClient

    return TestClient(ip.client.app, raise_server_exceptions=False)


# ------------------------------------------------------------------------------ sessions

def test_sign_in_sets_a_strict_httponly_signed_expiring_cookie(site):
    c = fresh(site)
    r = sign_in(site, "reader", c)
    cookie = next(h for h in r.headers.get_list("set-cookie") if h.startswith(COOKIE))
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie.replace("Strict", "strict")
    assert "Max-Age=3600" in cookie
    assert site.tokens["reader"] not in cookie  # the token itself never goes to the browser
    assert c.get("/", follow_redirects=False).status_code == 200


def test_processes_starting_together_share_one_session_key(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    from service.settings import Settings
    from service.web.session import secret_key

    settings = Settings(data_dir=tmp_path)
    with ThreadPoolExecutor(8) as pool:
        keys = set(pool.map(lambda _: secret_key(settings), range(16)))
    assert len(keys) == 1 and len(keys.pop()) >= 32
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session.key"]  # no leftovers
    assert (tmp_path / "session.key").stat().st_mode & 0o777 == 0o600


def test_pages_redirect_to_sign_in_and_scripts_get_the_error_schema(site):
    c = fresh(site)
    r = c.get("/flights/x", headers={"accept": "text/html"}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login?next=%2Fflights%2Fx"
    r = c.get("/jobs/live")
    assert r.status_code == 401 and r.json()["error"]["code"] == "login_required"


def test_a_bad_token_or_a_forged_cookie_does_not_sign_in(site):
    c = fresh(site)
    page = c.get("/login")
    r = c.post("/login", data={"token": "fm_nope", "csrf": csrf_of(page.text)},
               follow_redirects=False)
    assert r.status_code == 303 and "error=" in r.headers["location"]
    assert COOKIE not in c.cookies
    c.cookies.set(COOKIE, "eyJ0aWQiOjF9.forged.sig")
    assert c.get("/", headers={"accept": "text/html"}, follow_redirects=False
                 ).status_code == 303


def test_the_sign_in_form_needs_its_csrf_value(site):
    c = fresh(site)
    c.get("/login")
    r = c.post("/login", data={"token": site.tokens["admin"], "csrf": "wrong"})
    assert r.status_code == 403 and r.json()["error"]["code"] == "csrf_failed"
    c2 = fresh(site)  # a form posted from elsewhere has no sign-in cookie at all
    r = c2.post("/login", data={"token": site.tokens["admin"], "csrf": "x"})
    assert r.status_code == 403


def test_revoking_the_token_ends_the_session(site):
    from service.auth import create_token

    ip = site
    token = create_token(ip.settings.catalog, "reader", "to revoke")
    c = fresh(ip)
    page = c.get("/login")
    c.post("/login", data={"token": token, "csrf": csrf_of(page.text)})
    assert c.get("/", follow_redirects=False).status_code == 200
    with session_scope(ip.settings.catalog) as s:
        s.execute(update(Token).where(Token.name == "to revoke")
                  .values(revoked_at=dt.datetime.now(dt.UTC)))
    r = c.get("/", headers={"accept": "text/html"}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/login")


def test_a_session_expires(tmp_path):
    ip = make_inproc(tmp_path, session_max_age_s=1)
    c = fresh(ip)
    sign_in(ip, "reader", c)
    assert c.get("/", follow_redirects=False).status_code == 200
    value = c.cookies[COOKIE]
    time.sleep(2.1)  # itsdangerous checks the signed timestamp to the second
    # a client that keeps the cookie past its Max-Age is refused by the signature's age
    r = fresh(ip).get("/jobs/live", headers={"cookie": f"{COOKIE}={value}"})
    assert r.status_code == 401 and "expired" in r.json()["error"]["message"]


def test_sign_out_needs_csrf_and_clears_the_cookie(site):
    c = fresh(site)
    sign_in(site, "reader", c)
    assert c.post("/logout", data={"csrf": "wrong"}).status_code == 403
    html = c.get("/").text
    r = c.post("/logout", data={"csrf": csrf_of(html)}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login"
    assert COOKIE not in c.cookies
    assert c.get("/jobs/live").status_code == 401
    assert LOGIN_COOKIE  # the sign-in form's own cookie is separate from the session's


# ------------------------------------------------------------------------------ roles, CSRF

def test_bearer_tokens_work_without_a_session_or_csrf(site):
    c = fresh(site)
    h = site.headers("reader")
    assert c.get("/", headers=h).status_code == 200
    assert c.get(f"/flights/{FLIGHT}", headers=h).status_code == 200
    assert c.get("/", headers={"Authorization": "Bearer fm_wrong"}).status_code == 401
    r = c.post("/jobs/reprocess", headers=h, data={"flight_ids": FLIGHT})
    assert r.status_code == 403  # a reader may not reprocess, bearer or not
    r = c.post("/jobs/reprocess", headers=site.headers("admin"), data={"flight_ids": FLIGHT,
                                                                       "force": "1"},
               follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/jobs?new_jobs=1&dumps=1"
    html = c.get(r.headers["location"], headers=site.headers("admin")).text
    assert "1 new job(s) for 1 dump(s)" in html


def test_forms_from_a_session_need_its_csrf_value(site):
    c = fresh(site)
    sign_in(site, "admin", c)
    assert c.post("/jobs/reprocess", data={"csrf": "nope"}).status_code == 403
    r = c.post("/jobs/upload", files={"file": ("x.BLF", b"abc")})
    assert r.status_code == 403 and r.json()["error"]["code"] == "csrf_failed"


def test_what_each_role_is_offered(site):
    c = fresh(site)
    reader = c.get("/jobs", headers=site.headers("reader")).text
    uploader = c.get("/jobs", headers=site.headers("uploader")).text
    admin = c.get("/jobs", headers=site.headers("admin")).text
    assert 'id="upload-form"' not in reader and "Reprocess" not in reader
    assert 'id="upload-form"' in uploader and 'action="/jobs/reprocess"' not in uploader
    assert 'id="upload-form"' in admin and 'action="/jobs/reprocess"' in admin
    r = c.post("/jobs/upload", headers=site.headers("reader"), files={"file": ("x", b"1")})
    assert r.status_code == 403


def test_a_bad_upload_from_the_page_is_a_4xx_in_words(site):
    c = fresh(site)
    r = c.post("/jobs/upload", headers=site.headers("uploader"),
               files={"file": ("notes.txt", b"not a CAN log")})
    assert r.status_code == 422 and "no raw CAN log" in r.json()["error"]["message"]


def test_pages_are_never_framed_and_load_only_from_the_site(site):
    r = fresh(site).get("/", headers=site.headers("reader"))
    csp = r.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "frame-ancestors 'none'" in csp
    assert r.headers["x-content-type-options"] == "nosniff"


def test_the_sign_in_page_reflects_no_text(site):
    html = fresh(site).get("/login?error=<script>x</script>&next=//evil.example").text
    assert "<script>x" not in html and "evil.example" not in html
    assert 'name="next" value="/"' in html


def test_a_page_upload_keeps_the_dump_and_queues_its_job(site, tmp_path):
    from tests.service.conftest import busgen_dump

    dump = busgen_dump(tmp_path / "05030300.BLF", seconds=20.0, seed=7)
    before = len(site.sent)
    r = fresh(site).post("/jobs/upload", headers=site.headers("uploader"),
                         files={"file": (dump.name, dump.read_bytes())})
    assert r.status_code == 202, r.text
    out = r.json()
    assert out["new_job"] and site.sent[before:] == [out["job_id"]]
    live = fresh(site).get("/jobs/live", headers=site.headers("reader")).json()
    assert live["rows"][0]["job_id"] == out["job_id"] and live["rows"][0]["state"] == "queued"


def test_jobs_show_failures_and_warnings_in_words(site):
    from service.catalog.models import Job

    with session_scope(site.settings.catalog) as s:
        dump = s.scalars(select(Job.dump_id)).first()
        for state, msg in (("failed", "05030300.BLF: no GPS fix in the whole log"),
                           ("succeeded", "diagnosis failed: the chain diverged")):
            s.add(Job(id=f"{state[:4]}{'0' * 28}", dump_id=dump, kind="upload", state=state,
                      processing_version="x", config_hash="x", job_key=f"k-{state}",
                      error={"status": 422, "code": "bad_input", "message": msg},
                      created_at=dt.datetime(2030, 1, 1, tzinfo=dt.UTC)))
    html = fresh(site).get("/jobs", headers=site.headers("reader")).text
    assert '<span class="error">05030300.BLF: no GPS fix in the whole log</span>' in html
    assert '<span class="warning">diagnosis failed: the chain diverged</span>' in html


# ------------------------------------------------------------------------------ flight table

def bulk_truth():
    start = dt.datetime(2020, 1, 1, 8, tzinfo=dt.UTC)
    air = ("D-ABCD", "D-EFGH", "N123FM")
    return [{"id": f"bulk{k:06d}", "start": start + dt.timedelta(hours=7 * k),
             "aircraft": air[k % 3], "minutes": 30 + k % 200} for k in range(BULK)]


def ids_in(html: str) -> list[str]:
    return re.findall(r'href="/flights/([A-Za-z0-9]+)"', html)


def test_the_flight_table_filters_sorts_and_pages_like_the_truth(site):
    c, h = fresh(site), site.headers("reader")
    truth = bulk_truth()
    html = c.get("/?aircraft=D-EFGH&sort=duration&order=desc&per_page=25", headers=h).text
    want = [f["id"] for f in sorted((f for f in truth if f["aircraft"] == "D-EFGH"),
                                    key=lambda f: -f["minutes"])]
    assert ids_in(html) == want
    assert f"{len(want)} flights" in html
    day = truth[10]["start"].date()
    html = c.get(f"/?date_from={day}&date_to={day}", headers=h).text
    assert sorted(ids_in(html)) == sorted(f["id"] for f in truth if f["start"].date() == day)
    everything = [f["id"] for f in sorted(truth, key=lambda f: f["start"])] + [FLIGHT]
    pages = [ids_in(c.get(f"/?sort=date&order=asc&per_page=25&page={p}", headers=h).text)
             for p in (1, 2)]
    assert pages[0] + pages[1] == everything and len(pages[0]) == 25
    assert 'aria-sort="ascending"' in c.get("/?sort=date&order=asc", headers=h).text


def test_the_flight_table_shows_health_the_loops_finding_and_refuses_bad_queries(site):
    c, h = fresh(site), site.headers("reader")
    html = c.get("/?aircraft=D-TEST", headers=h).text
    first = json.loads(DIAGNOSIS_EXAMPLE.read_text())["iterations"][0]["effect"]
    assert "h-degraded" in html  # from report.json
    assert f"found {first}" in html  # the example diagnosis's first finding
    for bad in ("sort=colour", "per_page=7", "date_from=yesterday", "order=up", "page=0"):
        assert c.get(f"/?{bad}", headers=h).status_code == 422, bad


@pytest.mark.parametrize(("report", "overall"), [
    ({"stages": {"navigation": {"status": "ok"}, "wind": "failed"}}, "failed"),
    ({"stages": [{"name": "navigation", "status": "ok"}, {"name": "wind", "status": "warning"}]},
     "degraded"),
    ({"stages": {"navigation": {"status": "ok"}, "wind": {"odd": 1}}}, "degraded"),
    ({"stages": {"navigation": {"status": "ok"}, "radiosonde": {"status": "skipped"}}}, "ok"),
    ({"stages": {"navigation": {"status": "ok"}}, "status": "failed"}, "failed"),
    ({"stages": {"navigation": "ok"}}, "ok"), ({}, "unknown"), ({"stages": "garbage"}, "unknown"),
    ({"stages": {}}, "unknown"), (None, "unknown"), (["not", "a", "report"], "unknown"),
])
def test_stage_health_is_read_defensively(report, overall):
    assert data.stage_health(report)["overall"] == overall


def test_warnings_come_from_the_report_or_from_the_stages():
    report = {"stages": {"wind": {"status": "degraded", "reasons": ["probe iced"]},
                         "flexure": {"status": "skipped", "reasons": ["off"]}}}
    health = data.stage_health(report)
    assert data.stage_warnings(report, health) == ["wind: degraded (probe iced)"]
    report["warnings"] = ["wind: degraded (probe iced, 12 % of the flight)"]
    assert data.stage_warnings(report, health) == report["warnings"]


def test_the_flight_page_and_its_job_show_the_stage_warnings(site):
    c, h = fresh(site), site.headers("reader")
    page = c.get(f"/flights/{FLIGHT}", headers=h).text
    assert "wind: degraded (ADP invalid in bursts)" in page and "radiosonde: skipped" in page
    live = c.get("/jobs/live?per_page=200", headers=h).json()["rows"]
    mine = [j for j in live if j["flights"] == [FLIGHT] and j["state"] == "succeeded"]
    assert mine and mine[0]["warning"] == f"{FLIGHT} wind: degraded (ADP invalid in bursts)"


# ------------------------------------------------------------------------------ series

def raw(ip, product: str, column: str):
    t = pq.read_table(ip.folder / f"{product}.parquet", columns=["gps_time_s", column,
                                                                   "qc_flags"])
    return (t["gps_time_s"].to_numpy(), t[column].to_numpy(),
            t["qc_flags"].to_numpy().astype(np.uint64))


def test_the_whole_flight_is_min_and_max_per_pixel_column(site):
    px = 200
    got = fresh(site).get(f"/flights/{FLIGHT}/series/wind?px={px}",
                          headers=site.headers("reader")).json()
    t, w, _ = raw(site, "wind", "w_ms")
    assert got["decimated"] and len(got["t"]) <= 2 * px and got["samples"] == t.size
    col = series.column_index(t, got["start_gps_s"], got["end_gps_s"], px)
    lo = np.array([w[col == k].min() for k in np.unique(col)])
    hi = np.array([w[col == k].max() for k in np.unique(col)])
    sent = np.array(got["series"]["w_ms"], dtype=float)
    # exact to the JSON rounding (6 decimals): every spike survives the decimation
    np.testing.assert_allclose(sent[0::2], lo, atol=1e-6)
    np.testing.assert_allclose(sent[1::2], hi, atol=1e-6)


def test_a_zoom_to_seconds_gets_the_samples_and_their_qc_intervals(site):
    t, u, flags = raw(site, "wind", "u_ms")
    bad = np.flatnonzero(flags & 0b111111)
    burst = bad[bad > 5000][0]  # a 5-s ADP-invalid burst in flight (archive.py)
    a, b = t[burst] - 2.0, t[burst] + 8.0
    got = fresh(site).get(f"/flights/{FLIGHT}/series/wind?px=800&start={a}&end={b}",
                          headers=site.headers("reader")).json()
    inside = (t >= a) & (t < b)
    assert not got["decimated"] and got["samples"] == inside.sum() == 200  # 10 s at 20 Hz
    np.testing.assert_allclose(got["series"]["u_ms"], u[inside], atol=1e-6)
    off = got["offset_s"]
    spans = [(x - off, y - off) for x, y in got["qc"]]
    for ts, f in zip(t[inside], flags[inside], strict=True):
        covered = any(x <= ts < y for x, y in spans)
        assert covered == bool(f & 0b111111), ts  # shaded exactly where flagged


def test_series_refuse_bad_windows_and_unknown_products(site):
    c, h = fresh(site), site.headers("reader")
    assert c.get(f"/flights/{FLIGHT}/series/wind?start=10&end=5", headers=h).status_code == 422
    assert c.get(f"/flights/{FLIGHT}/series/wind?start=nan", headers=h).status_code == 422
    assert c.get(f"/flights/{FLIGHT}/series/wind?px=10", headers=h).status_code == 422
    assert c.get(f"/flights/{FLIGHT}/series/flex", headers=h).status_code == 404
    assert c.get("/flights/nope/series/wind", headers=h).status_code == 404
    empty = c.get(f"/flights/{FLIGHT}/series/wind?start=1&end=2", headers=h).json()
    assert empty["samples"] == 0 and empty["t"] == [] and empty["start_gps_s"] == 1.0


# ------------------------------------------------------------------------------ flight page

def test_the_flight_page_shows_plots_comparison_spectra_and_diagnosis(site):
    html = fresh(site).get(f"/flights/{FLIGHT}", headers=site.headers("reader")).text
    assert 'id="c-wind"' in html and 'id="c-temp"' in html and 'id="c-alt"' in html
    assert "Track (projected" in html and "<svg" in html
    assert "before lag correction" in html and "Temperature profile" in html
    assert "Bias by height (250 m bins)" in html
    assert "-5/3 slope" in html and "EDR" in html
    assert "gps_lag" in html and "Unexplained" in html
    assert "Reprocess this flight" not in html  # readers are not offered it
    r = fresh(site).get("/flights/nope", headers=site.headers("reader"))
    assert r.status_code == 404 and "no flight" in r.text and "<html" in r.text


def test_a_flight_without_a_result_yet_says_so(site):
    from service.catalog.models import Flight

    with session_scope(site.settings.catalog) as s:
        dump = s.scalars(select(Flight.dump_id)).first()
        s.add(Flight(id="20260701T000000Z", dump_id=dump, aircraft="D-WAIT",
                     source_flight_id="20260701T000000Z", group_id="20260701T000000Z",
                     utc_start=dt.datetime(2026, 7, 1, tzinfo=dt.UTC),
                     utc_end=dt.datetime(2026, 7, 1, 1, tzinfo=dt.UTC)))
    c, h = fresh(site), site.headers("reader")
    html = c.get("/flights/20260701T000000Z", headers=h).text
    assert "has no result yet" in html and 'id="charts"' not in html
    assert c.get("/flights/20260701T000000Z/series/wind", headers=h).status_code == 404
    row = c.get("/?aircraft=D-WAIT", headers=h).text
    assert "unknown" in row and "not run" in row


def test_the_bias_by_height_is_the_mean_per_bin():
    from service.web.figures import bias_by_height

    alt = [10.0, 240.0, 260.0, 490.0, 510.0, np.nan]
    sonde = [10.0, 10.0, 9.0, 9.0, 8.0, 8.0]
    before = [10.5, 10.7, 9.1, 9.3, 8.0, 0.0]
    after = [10.1, 9.9, 9.0, 9.2, 7.5, 0.0]
    mid, b, a = bias_by_height(alt, sonde, before, after, 250.0)
    np.testing.assert_allclose(mid, [125.0, 375.0, 625.0])
    np.testing.assert_allclose(b, [0.6, 0.2, 0.0], atol=1e-12)  # (0.5+0.7)/2, (0.1+0.3)/2
    np.testing.assert_allclose(a, [0.0, 0.1, -0.5], atol=1e-12)  # (0.1-0.1)/2, (0+0.2)/2


def test_the_result_figures_are_served_and_nothing_else(site):
    c, h = fresh(site), site.headers("reader")
    assert f'src="/flights/{FLIGHT}/figures/plots/profile_1.png"' in \
        c.get(f"/flights/{FLIGHT}", headers=h).text
    r = c.get(f"/flights/{FLIGHT}/figures/plots/profile_1.png", headers=h)
    assert r.status_code == 200 and r.content == PNG and r.headers["content-type"] == \
        "image/png"
    for bad in ("report.json", "plots/../report.json", "..%2Freport.json", "x/y.png"):
        assert c.get(f"/flights/{FLIGHT}/figures/{bad}", headers=h).status_code == 404, bad


def test_a_window_downloads_as_csv_and_parquet_with_exactly_its_rows(site, tmp_path):
    c, h = fresh(site), site.headers("reader")
    t, _, _ = raw(site, "wind", "u_ms")
    a, b = float(t[1000]), float(t[1000]) + 30.0
    start = gps_to_utc(a).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    r = c.get(f"/flights/{FLIGHT}/download?product=wind&format=csv&start={start}&end={b}",
              headers=h)
    assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
    lines = r.text.strip().splitlines()
    want = int(((t >= a - 1e-6) & (t < b)).sum())  # ISO start to the microsecond
    assert len(lines) - 1 == want == 600
    r = c.get(f"/flights/{FLIGHT}/download?product=temperature&format=parquet&start={a}"
              f"&end={b}", headers=h)
    table = pq.read_table(io.BytesIO(r.content))
    assert table.num_rows == 600 and table["gps_time_s"].to_numpy().min() >= a
    r = c.get(f"/flights/{FLIGHT}/download?product=wind&format=netcdf&start={a}&end={b}",
              headers=h)
    assert r.status_code == 200 and r.headers["content-disposition"].endswith('.nc"')
    import xarray as xr

    (tmp_path / "w.nc").write_bytes(r.content)
    with xr.open_dataset(tmp_path / "w.nc") as ds:
        assert ds.sizes[next(d for d in ds.sizes if "time" in d)] == 600
    assert c.get(f"/flights/{FLIGHT}/download?format=xls", headers=h).status_code == 422
