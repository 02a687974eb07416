"""Bearer tokens with roles reader < uploader < admin; only a token's sha256 is stored."""

from __future__ import annotations

import hashlib
import secrets

from sqlalchemy import select

from service.catalog.db import session_scope
from service.catalog.models import ROLES, Token
from service.errors import Forbidden, ServiceError, Unauthorized

TOKEN_PREFIX = "fm_"


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def rank(role: str) -> int:
    return ROLES.index(role)


def create_token(catalog_url: str, role: str, name: str = "") -> str:
    """A new token of ``role``, stored hashed; the plain token is returned once."""
    if role not in ROLES:
        raise ServiceError(f"unknown role {role!r}; roles: {', '.join(ROLES)}")
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    with session_scope(catalog_url) as s:
        s.add(Token(token_sha256=token_hash(token), role=role, name=name))
    return token


def authorise(catalog_url: str, header: str | None, needed: str) -> Token:
    """The token row of an ``Authorization: Bearer`` header with at least role ``needed``."""
    if not header:
        raise Unauthorized("this endpoint needs a token: send 'Authorization: Bearer TOKEN' "
                           "(flightmet token create --role reader)")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise Unauthorized("the Authorization header must be 'Bearer TOKEN'")
    with session_scope(catalog_url) as s:
        row = s.scalar(select(Token).where(Token.token_sha256 == token_hash(token.strip())))
    if row is None or row.revoked_at is not None:
        raise Unauthorized("unknown or revoked token")
    if rank(row.role) < rank(needed):
        raise Forbidden(f"this endpoint needs the role '{needed}'; the token has '{row.role}'")
    return row


def list_tokens(catalog_url: str) -> list[dict]:
    """Every token's id, role, name and dates (never the token itself)."""
    with session_scope(catalog_url) as s:
        return [{"id": t.id, "role": t.role, "name": t.name, "created_at": t.created_at,
                 "revoked_at": t.revoked_at} for t in s.scalars(select(Token).order_by(Token.id))]


def revoke_token(catalog_url: str, token_id: int) -> dict:
    """Revoke a token by its id; it answers 401 from then on."""
    from service.catalog.models import utcnow
    from service.errors import NotFound

    with session_scope(catalog_url) as s:
        row = s.get(Token, token_id)
        if row is None:
            raise NotFound(f"no token with id {token_id}")
        if row.revoked_at is None:
            row.revoked_at = utcnow()
        return {"id": row.id, "role": row.role, "name": row.name, "revoked_at": row.revoked_at}
