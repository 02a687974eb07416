"""Catalog revisions."""
