"""Configuration: values checked before anything is queued; a dump's configuration changes
only by an admin's new version (with its own job), never by a re-upload."""

from __future__ import annotations

import shutil
import threading

import pytest
from sqlalchemy import func, select

from processing.config import ConfigError, parse_aircraft
from processing.config_checks import check_tables
from service import app_logic
from service.catalog.db import session_scope
from service.catalog.models import Dump, Job
from service.storage import file_sha256_and_size
from tests.service.conftest import busgen_dump
from tests.service.inproc import make_inproc

POSITIONS = "[positions]\ngps1 = [-4.0, -9.0, -0.6]\ngps2 = [-4.0, 9.0, -0.6]\n" \
            "probe = [-2.6, 8.4, 0.4]\n"
GOOD = f'[aircraft]\nname = "test aircraft"\n{POSITIONS}'
BAD = {  # TOML text -> what the error must name
    "nan_slope": (f"{GOOD}[probe]\na1_deg = nan\n", "a1_deg"),
    "inf_in_model": (f"{GOOD}[model]\ngps_lag = {{lag_s = inf}}\n", "gps_lag.lag_s"),
    "not_a_vector": (GOOD.replace("[-4.0, -9.0, -0.6]", '"not a vector"'), "gps1"),
    "two_numbers": (GOOD.replace("[-4.0, -9.0, -0.6]", "[1.0, 2.0]"), "gps1"),
    "lever_arm_in_mm": (GOOD.replace("[-2.6, 8.4, 0.4]", "[-2600.0, 8400.0, 400.0]"), "probe"),
    "positions_not_table": ('positions = 3\n', "[positions]"),
    "recovery_above_one": (f"{GOOD}[temperature]\nrecovery = 1.7\n", "recovery"),
    "slope_as_text": (f'{GOOD}[probe]\na1_deg = "12.8"\n', "a1_deg"),
    "latency_as_bool": (f"{GOOD}[clock]\ngps_min_latency_ms = true\n", "gps_min_latency_ms"),
    "name_as_number": (GOOD.replace('"test aircraft"', "5"), "name"),
    "dbc_outside": (f'{GOOD}[bus]\ndbc = "/etc/passwd"\n', "dbc"),
    "imu_unknown": (f"{GOOD}[imu]\nwarp_drive = 1.0\n", "warp_drive"),
    "imu_wrong_kind": (f'{GOOD}[imu]\ngyro_arw_deg_sqrt_h = "fast"\n', "gyro_arw_deg_sqrt_h"),
    "not_toml": ("[positions\n", "not valid TOML"),
}


def test_good_configuration_passes_the_checks():
    import tomllib

    check_tables(tomllib.loads(GOOD), "good.toml")
    assert parse_aircraft(tomllib.loads(GOOD), "good.toml").name == "test aircraft"


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_value_is_refused_naming_it(case):
    text, named = BAD[case]
    with pytest.raises((ConfigError, app_logic.BadUpload)) as err:
        app_logic.parse_aircraft_text(text, "aircraft.toml")
    assert named in str(err.value) and "aircraft.toml" in str(err.value)


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    return make_inproc(tmp_path_factory.mktemp("config"))


@pytest.fixture(scope="module")
def blf(tmp_path_factory):
    return busgen_dump(tmp_path_factory.mktemp("blf") / "04300200.BLF", seconds=20)


def post(api, blf, aircraft: str | None, role="uploader"):
    files = {"file": (blf.name, blf.read_bytes())}
    if aircraft is not None:
        files["aircraft"] = ("aircraft.toml", aircraft.encode())
    return api.client.post("/api/v1/uploads", files=files, headers=api.headers(role))


def counts(api) -> tuple[int, int]:
    with session_scope(api.settings.catalog) as s:
        return (s.scalar(select(func.count()).select_from(Dump)),
                s.scalar(select(func.count()).select_from(Job)))


@pytest.mark.parametrize("case", ["nan_slope", "not_a_vector", "imu_wrong_kind"])
def test_bad_configuration_upload_is_422_and_nothing_is_queued(tmp_path, blf, case):
    api = make_inproc(tmp_path)
    r = post(api, blf, BAD[case][0])
    assert r.status_code == 422, r.text
    assert BAD[case][1] in r.json()["error"]["message"]
    assert counts(api) == (0, 0) and not api.sent


def test_reupload_with_another_configuration_is_409_and_changes_nothing(api, blf):
    first = post(api, blf, GOOD)
    assert first.status_code == 202
    dump_id, job_id = first.json()["dump_id"], first.json()["job_id"]
    r = post(api, blf, GOOD.replace("test aircraft", "someone else's"))
    assert r.status_code == 409 and r.json()["error"]["code"] == "conflict"
    assert f"/api/v1/dumps/{dump_id}/config" in r.json()["error"]["message"]
    again = post(api, blf, GOOD)  # the same configuration again: the same job
    assert again.status_code == 202 and again.json()["job_id"] == job_id
    assert again.json()["duplicate"] is True
    info = api.client.get(f"/api/v1/dumps/{dump_id}", headers=api.headers("reader")).json()
    assert info["config_version"] == 1 and len(info["configs"]) == 1


def test_admin_adds_a_configuration_version_with_its_own_job(api, blf):
    dump_id = file_sha256_and_size(blf)[0]
    url = f"/api/v1/dumps/{dump_id}/config"
    other = GOOD.replace("[-4.0, 9.0, -0.6]", "[-4.0, 9.2, -0.6]")
    h = {"Content-Type": "application/toml"}
    assert api.client.put(url, content=other, headers={**h, **api.headers("uploader")}
                          ).status_code == 403
    r = api.client.put(url, content=BAD["nan_slope"][0], headers={**h, **api.headers("admin")})
    assert r.status_code == 422 and "a1_deg" in r.json()["error"]["message"]
    before = counts(api)
    r = api.client.put(url, params={"reason": "gps2 re-surveyed"}, content=other,
                       headers={**h, **api.headers("admin")})
    assert r.status_code == 202, r.text
    out = r.json()
    assert out["config_version"] == 2 and counts(api) == (before[0], before[1] + 1)
    job = api.client.get(f"/api/v1/jobs/{out['job_id']}", headers=api.headers("reader")).json()
    assert job["config_version"] == 2 and job["config_hash"] == out["config_hash"]
    info = api.client.get(f"/api/v1/dumps/{dump_id}", headers=api.headers("reader")).json()
    assert [c["version"] for c in info["configs"]] == [1, 2]
    assert info["configs"][1]["reason"] == "gps2 re-surveyed"
    r = api.client.put(url, content=other, headers={**h, **api.headers("admin")})
    assert r.status_code == 409  # the same configuration twice is not a new version
    missing = api.client.put("/api/v1/dumps/nope/config", content=other,
                             headers={**h, **api.headers("admin")})
    assert missing.status_code == 404


def test_concurrent_identical_uploads_make_one_dump_and_one_job(tmp_path, blf):
    api = make_inproc(tmp_path / "data")
    sha, size = file_sha256_and_size(blf)
    out, errors = [], []

    def one(i):
        tmp = app_logic.upload_path(api.ctx, blf.name)
        tmp.parent.mkdir(parents=True)
        shutil.copy(blf, tmp)
        try:
            out.append(app_logic.accept_upload(api.ctx, tmp, sha, size, blf.name, GOOD,
                                               False, None))
        except Exception as exc:  # noqa: BLE001 - collected and reported below
            errors.append(exc)
        finally:
            app_logic.discard_upload(tmp)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert sorted(o["duplicate"] for o in out) == [False] + [True] * 5
    assert len({o["job_id"] for o in out}) == 1 and counts(api) == (1, 1)
