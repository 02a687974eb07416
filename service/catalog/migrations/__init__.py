"""Alembic migrations of the catalog (a package so that installs carry them)."""
