"""The catalog database: SQLAlchemy models, engine set-up and Alembic migrations."""

from service.catalog.db import migrate, session_scope

__all__ = ["migrate", "session_scope"]
