"""The catalog's tables: the truth about dumps, jobs, flights, results, soundings, tokens.

The broker only carries "run job X"; state, attempts and heartbeat live here, so a message a
broker loses (embedded transports on a hard kill, Redis past its visibility timeout) is found
by the reaper and sent again.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    TypeDecorator,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

#: "waiting": a dump's job whose flights run as child jobs of their own (``parent_id``)
JOB_STATES = ("queued", "running", "waiting", "succeeded", "failed")
ROLES = ("reader", "uploader", "admin")


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator):
    """A UTC timestamp, aware on the way out on every database (SQLite keeps no zone)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is not None and value.tzinfo is not None:
            value = value.astimezone(dt.UTC)
            if dialect.name == "sqlite":
                value = value.replace(tzinfo=None)
        return value

    def process_result_value(self, value, dialect):
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=dt.UTC)
        return value


class Base(DeclarativeBase):
    type_annotation_map = {dt.datetime: UTCDateTime()}


class AircraftConfigRow(Base):
    """An aircraft.toml as uploaded, content-addressed."""

    __tablename__ = "aircraft_configs"
    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    text: Mapped[str] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Dump(Base):
    """An uploaded thumb-drive dump; its id is the sha256 of its bytes."""

    __tablename__ = "dumps"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    filename: Mapped[str] = mapped_column(String(255))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    storage_key: Mapped[str] = mapped_column(String(500))
    aircraft_sha256: Mapped[str | None] = mapped_column(
        ForeignKey("aircraft_configs.sha256"), nullable=True)
    uploaded_by: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    #: the configuration version in force (``dump_configs``); changed only by an admin
    config_version: Mapped[int] = mapped_column(Integer, default=1, server_default="1")
    #: "accepted", or "rejected" when the chain found it unreadable (moved out of the store)
    state: Mapped[str] = mapped_column(String(12), default="accepted",
                                       server_default="accepted", index=True)
    rejected: Mapped[dict | None] = mapped_column(JSON, nullable=True)


class DumpConfig(Base):
    """One configuration version of a dump: version 1 at upload, later ones by an admin."""

    __tablename__ = "dump_configs"
    dump_id: Mapped[str] = mapped_column(ForeignKey("dumps.id"), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    aircraft_sha256: Mapped[str | None] = mapped_column(
        ForeignKey("aircraft_configs.sha256"), nullable=True)
    config_hash: Mapped[str] = mapped_column(String(64))
    created_by: Mapped[int | None] = mapped_column(Integer, nullable=True)
    reason: Mapped[str] = mapped_column(String(500), default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Job(Base):
    """One run of the chain over one dump, with its own state, attempts and heartbeat.

    A dump's job ingests and records the flights, then waits for one child job per flight
    (``parent_id`` set, ``flight_id`` its flight), each a task of its own on any worker.
    """

    __tablename__ = "jobs"
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    dump_id: Mapped[str] = mapped_column(ForeignKey("dumps.id"), index=True)
    parent_id: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    flight_id: Mapped[str | None] = mapped_column(String(120), nullable=True)
    kind: Mapped[str] = mapped_column(String(20), default="process")
    state: Mapped[str] = mapped_column(String(12), default="queued", index=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    stage: Mapped[str | None] = mapped_column(String(100), nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    processing_version: Mapped[str] = mapped_column(String(40))
    config_hash: Mapped[str] = mapped_column(String(64))
    #: unique: a second insert of the same key is a no-op (see ``app_logic.ensure_job``)
    job_key: Mapped[str] = mapped_column(String(200), unique=True)
    #: the configuration this job runs with (a later admin change does not affect it)
    aircraft_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    config_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    #: per-stage progress: {stage: fraction done}
    stages: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    force: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    flights: Mapped[list | None] = mapped_column(JSON, nullable=True)
    #: "flight: stage: status (reasons)" per degraded stage or stage warning
    warnings: Mapped[list | None] = mapped_column(JSON, nullable=True)
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    enqueued_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    started_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)


class Flight(Base):
    """One copy of a flight, as one dump holds it; ``result_id`` points at what readers see.

    The key is the aircraft, the UTC start second and the dump (``flight_key``): two dumps
    never share a row. Copies of the same flight in several dumps (overlapping in time, same
    aircraft) share a ``group_id``; the longest complete copy is the group's ``primary``.
    """

    __tablename__ = "flights"
    id: Mapped[str] = mapped_column(String(120), primary_key=True)
    dump_id: Mapped[str] = mapped_column(ForeignKey("dumps.id"), index=True)
    #: the chain's own flight id (UTC start, e.g. 20260430T020000Z), unique within a dump
    source_flight_id: Mapped[str] = mapped_column(String(40))
    group_id: Mapped[str] = mapped_column(String(120), index=True)
    is_primary: Mapped[int] = mapped_column(Integer, default=1)
    duration_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    complete: Mapped[int] = mapped_column(Integer, default=1)
    aircraft: Mapped[str] = mapped_column(String(200))
    utc_start: Mapped[dt.datetime] = mapped_column(index=True)
    utc_end: Mapped[dt.datetime]
    lat_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    lon_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    result_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    __table_args__ = (Index("ix_flights_dump_source", "dump_id", "source_flight_id",
                            unique=True),)


class Result(Base):
    """One complete, immutable result folder of one flight (a version and configuration)."""

    __tablename__ = "results"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    flight_id: Mapped[str] = mapped_column(String(120), index=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"))
    dump_id: Mapped[str] = mapped_column(String(64))
    processing_version: Mapped[str] = mapped_column(String(40))
    config_hash: Mapped[str] = mapped_column(String(64))
    storage_key: Mapped[str] = mapped_column(String(500))
    products: Mapped[list] = mapped_column(JSON)
    documents: Mapped[list] = mapped_column(JSON)
    state: Mapped[str] = mapped_column(String(12), default="current")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    superseded_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    __table_args__ = (Index("ix_results_flight_job", "flight_id", "job_id", unique=True),)


class SoundingRow(Base):
    """One radiosonde sounding from an uploaded file."""

    __tablename__ = "soundings"
    id: Mapped[str] = mapped_column(String(80), primary_key=True)
    file_sha256: Mapped[str] = mapped_column(String(64), index=True)
    storage_key: Mapped[str] = mapped_column(String(500))
    index_in_file: Mapped[int] = mapped_column(Integer)
    station_id: Mapped[str | None] = mapped_column(String(40), nullable=True)
    station_name: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lat_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    lon_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    launch_time: Mapped[dt.datetime | None] = mapped_column(nullable=True, index=True)
    source_format: Mapped[str] = mapped_column(String(40))
    levels: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class SoundingMatch(Base):
    """A sounding near a flight in time and place."""

    __tablename__ = "sounding_matches"
    sounding_id: Mapped[str] = mapped_column(ForeignKey("soundings.id"), primary_key=True)
    flight_id: Mapped[str] = mapped_column(ForeignKey("flights.id"), primary_key=True)
    distance_km: Mapped[float | None] = mapped_column(Float, nullable=True)
    hours_apart: Mapped[float] = mapped_column(Float)


class Token(Base):
    """An API token: only its sha256 is kept."""

    __tablename__ = "tokens"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(12))
    name: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)


class NightlyRun(Base):
    """One night's reprocessing; the primary key makes two beat processes run it once."""

    __tablename__ = "nightly_runs"
    night: Mapped[str] = mapped_column(String(10), primary_key=True)
    trigger: Mapped[str] = mapped_column(String(20), default="beat")
    started_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    jobs: Mapped[int] = mapped_column(Integer, default=0)
    removed_results: Mapped[int] = mapped_column(Integer, default=0)
