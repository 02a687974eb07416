"""Engine and sessions for the catalog; SQLite gets WAL and a busy timeout.

Engines are made per process (a forked Celery child must not share its parent's
connections) and per URL. ``migrate`` brings a database to the newest Alembic revision.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

SQLITE_BUSY_TIMEOUT_MS = 30_000
_engines: dict[tuple[str, int], tuple[Engine, sessionmaker]] = {}
MIGRATIONS = Path(__file__).with_name("migrations")


def _sqlite_pragmas(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()


def make_engine(url: str) -> Engine:
    """A new engine for ``url`` (SQLite: WAL, busy timeout, parent folder created)."""
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(url, pool_pre_ping=True, pool_size=5, max_overflow=5)


def engine_for(url: str) -> tuple[Engine, sessionmaker]:
    """This process's engine and session factory for ``url``."""
    key = (url, os.getpid())
    if key not in _engines:
        engine = make_engine(url)
        _engines[key] = (engine, sessionmaker(bind=engine, expire_on_commit=False))
    return _engines[key]


def dispose_all() -> None:
    """Drop this process's engines (after a fork, or at the end of a test)."""
    for (url, pid), (engine, _) in list(_engines.items()):
        if pid == os.getpid():
            engine.dispose()
        del _engines[(url, pid)]


@contextmanager
def session_scope(url: str) -> Iterator[Session]:
    """A session committed on success and rolled back on any error."""
    _, factory = engine_for(url)
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def alembic_config(url: str):
    """An Alembic configuration for ``url`` using the migrations shipped with the package."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def migrate(url: str, revision: str = "head") -> None:
    """Upgrade the catalog at ``url`` to ``revision``."""
    from alembic import command

    command.upgrade(alembic_config(url), revision)


class CatalogUnavailable(Exception):
    """The catalog cannot be reached or has not been created (or not migrated) yet."""


def require_catalog(url: str) -> None:
    """Raise ``CatalogUnavailable`` unless the catalog answers and is at the newest revision.

    Commands that only make sense against an existing installation (tokens) call this
    rather than creating an empty catalog somewhere by mistake.
    """
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory
    from sqlalchemy.exc import SQLAlchemyError

    where = url.split("@")[-1]
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if not path or path == ":memory:" or not Path(path).exists():
            raise CatalogUnavailable(f"no catalog at {path}: give --data of an installation "
                                     "(started once with flightmet up) or set "
                                     "FLIGHTMET_CATALOG_URL")
    head = ScriptDirectory.from_config(alembic_config(url)).get_current_head()
    try:
        with engine_for(url)[0].connect() as conn:
            current = MigrationContext.configure(conn).get_current_revision()
    except SQLAlchemyError as exc:
        raise CatalogUnavailable(f"the catalog at {where} is unreachable "
                                 f"({type(exc).__name__})") from exc
    if current != head:
        raise CatalogUnavailable(f"the catalog at {where} is at revision {current or 'none'}, "
                                 f"not {head}: run flightmet migrate first")
