"""Generated values where the schema cannot constrain them: aircraft.toml documents with
every key given values of every TOML type (non-finite numbers included), and product
queries with non-finite, extreme and malformed times, rates and variables. Every answer is
a 2xx or a 4xx in the error schema; the counts are printed."""

from __future__ import annotations

import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from processing.config_checks import RANGES
from tests.service.inproc import make_inproc
from tests.service.test_queries import FID, T0, store_result, wind_table

TOML_CASES = 400
QUERY_CASES = 400
COUNTS = {"toml": 0, "toml_5xx": 0, "query": 0, "query_5xx": 0}
_state: dict = {}

scalars = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**20, 10**20),
                    st.booleans(), st.text(max_size=20), st.dates(), st.datetimes())
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=3)),
    max_leaves=8)
KEYS = sorted({*RANGES, ("aircraft", "name"), ("bus", "dbc"), ("imu", "gyro_arw_deg_sqrt_h"),
               ("imu", "meas_mode"), ("model", "gps_lag"), ("model", "wing_flex")})
GOOD = {"aircraft": {"name": "fuzz"},
        "positions": {"gps1": [-4.0, -9.0, -0.6], "gps2": [-4.0, 9.0, -0.6],
                      "probe": [-2.6, 8.4, 0.4]}}


@st.composite
def documents(draw):
    doc = {t: dict(v) for t, v in GOOD.items()}
    for table, key in draw(st.lists(st.sampled_from(KEYS), min_size=1, max_size=4)):
        if draw(st.booleans()):
            doc.setdefault(table, {})
            if isinstance(doc[table], dict):
                doc[table][key] = draw(values)
        else:
            doc[table] = draw(values)  # a table replaced by any value
    return doc


def api():
    if "api" not in _state:
        import tempfile
        from pathlib import Path

        a = store_result(make_inproc(Path(tempfile.mkdtemp(prefix="flightmet-fuzz-"))),
                         {"wind": wind_table()})
        _state["api"] = a
    return _state["api"]


def assert_4xx_in_schema(r) -> None:
    assert r.status_code < 500, r.text[:500]
    if r.status_code >= 400:
        err = r.json()["error"]
        assert err["status"] == r.status_code and err["message"]


@settings(max_examples=TOML_CASES, deadline=None, suppress_health_check=list(HealthCheck))
@given(doc=documents())
def test_generated_aircraft_files(doc):
    a = api()
    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):
        return  # not representable in TOML (e.g. a key tomli_w refuses)
    r = a.client.put(f"/api/v1/dumps/{'d' * 64}/config", content=text.encode(),
                     headers={**a.headers("admin"), "Content-Type": "text/plain"})
    COUNTS["toml"] += 1
    COUNTS["toml_5xx"] += r.status_code >= 500
    assert_4xx_in_schema(r)
    assert r.status_code in (202, 409, 422), r.text[:300]


times = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                  st.sampled_from(["nan", "NaN", "inf", "-inf", "+inf", "1e309", "-0",
                                   "2030-01-10T02:00:00Z", "2030-01-10T02:00:00+05:00",
                                   "2030-01-10", "9999-12-31T23:59:59Z", "0001-01-01",
                                   "2030-02-30T00:00:00Z", "", " ", "1e-400",
                                   repr(T0), repr(T0 + 30)]),
                  st.text(max_size=30))


@settings(max_examples=QUERY_CASES, deadline=None, suppress_health_check=list(HealthCheck))
@given(start=st.none() | times, end=st.none() | times,
       rate=st.none() | st.sampled_from(["1", "5", "20", "0", "-1", "nan", "inf", "1e400",
                                         "2.5", "x"]),
       fmt=st.none() | st.sampled_from(["json", "csv", "parquet", "xml", ""]),
       vars=st.none() | st.sampled_from(["u_ms", "u_ms,v_ms", "nope", ",", "u_ms,,", "qc_flags"]))
def test_generated_query_values(start, end, rate, fmt, vars):
    a = api()
    params = {k: v for k, v in (("start", start), ("end", end), ("rate", rate),
                                ("format", fmt), ("vars", vars)) if v is not None}
    r = a.client.get(f"/api/v1/flights/{FID}/wind", params=params, headers=a.headers("reader"))
    COUNTS["query"] += 1
    COUNTS["query_5xx"] += r.status_code >= 500
    assert_4xx_in_schema(r)


def test_generated_counts():
    print(f"generated values: {COUNTS}")
    assert COUNTS["toml"] >= TOML_CASES * 0.9 and COUNTS["query"] >= QUERY_CASES
    assert COUNTS["toml_5xx"] == COUNTS["query_5xx"] == 0
