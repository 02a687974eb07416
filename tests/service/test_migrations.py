"""Migration 0002 on a catalog written by 0001: flights re-keyed with their results and
sounding matches, a flight taken over by another dump's restored to reprocessing,
configuration version 1 for every dump, duplicate job keys made unique."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import create_engine, text

from service import app_logic
from service.catalog.db import dispose_all, migrate, session_scope
from service.catalog.models import Dump, DumpConfig, Flight, Job, Result, SoundingMatch
from service.identity import flight_key
from service.settings import Settings
from tests.service.conftest import postgres_database, require_services

T = dt.datetime(2030, 1, 10, 2, 0, tzinfo=dt.UTC)
D1, D2 = "1" * 64, "2" * 64
FID = "20300110T020000Z"


def old_catalog(url: str) -> None:
    """What 0001 held after the collision: D2's flight row took over D1's start second."""
    migrate(url, "0001")
    engine = create_engine(url)
    with engine.begin() as c:
        for d in (D1, D2):
            c.execute(text("INSERT INTO dumps (id, filename, size_bytes, storage_key, "
                           "created_at) VALUES (:d, 'x.BLF', 1, :k, :t)"),
                      {"d": d, "k": f"dumps/{d}/x.BLF", "t": T})
            for n in (1, 2):  # the same key twice: 0001 did not forbid it
                c.execute(text(
                    "INSERT INTO jobs (id, dump_id, kind, state, progress, attempts, "
                    "processing_version, config_hash, job_key, force, created_at) VALUES "
                    "(:i, :d, 'upload', 'succeeded', 1, 1, 'v', 'c', :k, 0, :t)"),
                    {"i": f"{d[:4]}{n}", "d": d, "k": f"{d}:v:c",
                     "t": T + dt.timedelta(minutes=n)})
            c.execute(text(
                "INSERT INTO results (flight_id, job_id, dump_id, processing_version, "
                "config_hash, storage_key, products, documents, state, created_at) VALUES "
                "(:f, :j, :d, 'v', 'c', 'k', '[]', '[]', 'current', :t)"),
                {"f": FID, "j": f"{d[:4]}1", "d": d, "t": T})
        c.execute(text("INSERT INTO flights (id, dump_id, aircraft, utc_start, utc_end, "
                       "result_id, updated_at) VALUES (:f, :d, 'J4100', :s, :e, 2, :s)"),
                  {"f": FID, "d": D2, "s": T, "e": T + dt.timedelta(minutes=20)})
        c.execute(text("INSERT INTO soundings (id, file_sha256, storage_key, index_in_file, "
                       "source_format, levels, created_at) VALUES "
                       "('s-0', 'f', 'k', 0, 'igra2', 10, :t)"), {"t": T})
        c.execute(text("INSERT INTO sounding_matches (sounding_id, flight_id, hours_apart) "
                       "VALUES ('s-0', :f, 1.5)"), {"f": FID})
    engine.dispose()


def check_upgraded(url: str, tmp_path) -> None:
    migrate(url)
    new = flight_key("J4100", FID, D2)
    with session_scope(url) as s:
        fl = s.get(Flight, new)
        assert fl is not None and fl.source_flight_id == FID and fl.group_id == new
        assert fl.duration_s == pytest.approx(1200.0)
        results = {r.dump_id: r.flight_id for r in s.query(Result)}
        assert results == {D2: new, D1: flight_key("J4100", FID, D1)}
        assert s.get(SoundingMatch, ("s-0", new)) is not None
        assert {(c.dump_id, c.version) for c in s.query(DumpConfig)} == {(D1, 1), (D2, 1)}
        assert all(d.state == "accepted" and d.config_version == 1 for d in s.query(Dump))
        keys = [j.job_key for j in s.query(Job)]
        assert len(keys) == len(set(keys)) == 4
    ctx = app_logic.Context(Settings(data_dir=tmp_path, catalog_url=url))
    assert D1 in app_logic.stale_dumps(ctx)  # the dump that lost its flight comes back


def test_sqlite_catalog_upgrade(tmp_path):
    url = f"sqlite:///{tmp_path / 'catalog.sqlite'}"
    old_catalog(url)
    check_upgraded(url, tmp_path)
    dispose_all()


def test_postgresql_catalog_upgrade(tmp_path):
    require_services()
    url, drop = postgres_database()
    try:
        old_catalog(url)
        check_upgraded(url, tmp_path)
    finally:
        drop()
