"""Every data endpoint needs a token, and a strong enough role; tokens are stored hashed."""

from __future__ import annotations

import subprocess
import sys

import pytest
from sqlalchemy import select

from service.catalog.db import session_scope
from service.catalog.models import Token
from tests.service.conftest import ROOT
from tests.service.inproc import make_inproc

ENDPOINTS = [  # (method, path, role needed)
    ("POST", "/api/v1/uploads", "uploader"),
    ("GET", "/api/v1/jobs/abc", "reader"),
    ("GET", "/api/v1/flights", "reader"),
    ("GET", "/api/v1/flights/F/wind", "reader"),
    ("GET", "/api/v1/flights/F/temperature", "reader"),
    ("GET", "/api/v1/flights/F/navigation", "reader"),
    ("GET", "/api/v1/flights/F/report", "reader"),
    ("GET", "/api/v1/flights/F/radiosonde", "reader"),
    ("GET", "/api/v1/flights/F/diagnosis", "reader"),
    ("POST", "/api/v1/soundings", "uploader"),
    ("POST", "/api/v1/reprocess", "admin"),
]
WEAKER = {"uploader": "reader", "admin": "uploader"}


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    return make_inproc(tmp_path_factory.mktemp("auth"))


@pytest.mark.parametrize(("method", "path", "role"), ENDPOINTS)
def test_no_token_is_401(api, method, path, role):
    r = api.client.request(method, path)
    assert r.status_code == 401
    err = r.json()["error"]
    assert err["code"] == "unauthorized" and "Bearer" in err["message"]


@pytest.mark.parametrize(("method", "path", "role"), ENDPOINTS)
def test_unknown_token_is_401(api, method, path, role):
    r = api.client.request(method, path, headers={"Authorization": "Bearer fm_nope"})
    assert r.status_code == 401


@pytest.mark.parametrize(("method", "path", "role"),
                         [e for e in ENDPOINTS if e[2] != "reader"])
def test_too_weak_role_is_403(api, method, path, role):
    r = api.client.request(method, path, headers=api.headers(WEAKER[role]))
    assert r.status_code == 403
    assert role in r.json()["error"]["message"]


def test_health_and_metrics_need_no_token(api):
    assert api.client.get("/healthz").status_code == 200
    assert api.client.get("/metrics").status_code == 200


def test_tokens_are_stored_hashed(api):
    with session_scope(api.settings.catalog) as s:
        stored = [t.token_sha256 for t in s.scalars(select(Token))]
    for token in api.tokens.values():
        assert token not in stored and len(stored[0]) == 64


def test_token_create_command_prints_a_working_token(api):
    out = subprocess.run([sys.executable, "-m", "service.cli", "token", "create", "--role",
                          "reader", "--data", str(api.settings.data_dir)], cwd=ROOT,
                         capture_output=True, text=True, check=True, timeout=60)
    token = out.stdout.strip()
    assert token.startswith("fm_")
    r = api.client.get("/api/v1/flights", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 200
    r = api.client.post("/api/v1/reprocess", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 403


def flightmet(*args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60)


def test_token_list_and_revoke(api):
    data = str(api.settings.data_dir)
    token = flightmet("token", "create", "--role", "reader", "--name", "to revoke",
                      "--data", data).stdout.strip()
    h = {"Authorization": f"Bearer {token}"}
    assert api.client.get("/api/v1/flights", headers=h).status_code == 200
    listing = flightmet("token", "list", "--data", data).stdout
    assert token not in listing
    line = next(row for row in listing.splitlines() if row.endswith("to revoke"))
    tid = line.split()[0]
    assert "active" in line
    out = flightmet("token", "revoke", tid, "--data", data)
    assert out.returncode == 0 and "revoked" in out.stdout
    assert api.client.get("/api/v1/flights", headers=h).status_code == 401
    assert "revoked" in next(row for row in flightmet("token", "list", "--data", data)
                             .stdout.splitlines() if row.endswith("to revoke"))
    assert flightmet("token", "revoke", "999999", "--data", data).returncode == 2


def test_token_commands_refuse_without_a_catalog(tmp_path):
    import os

    empty = tmp_path / "not-an-installation"
    for cmd in (["create", "--role", "admin"], ["list"], ["revoke", "1"]):
        out = flightmet("token", *cmd, "--data", str(empty))
        assert out.returncode == 2 and "no catalog" in out.stderr and not out.stdout
    assert not (empty / "catalog.sqlite").exists()
    env = {**os.environ, "FLIGHTMET_CATALOG_URL":
           "postgresql+psycopg://nobody@127.0.0.1:1/none?connect_timeout=2"}
    out = flightmet("token", "create", "--role", "admin", env=env)
    assert out.returncode == 2 and "unreachable" in out.stderr and not out.stdout
