"""Who is asking: a bearer token, or a signed session cookie that names a token.

Signing in with a token sets one cookie (HttpOnly, SameSite=Strict, signed with the
service's session secret, expiring after ``session_max_age_s``). It holds the token's row id,
the first characters of its hash and a CSRF value, never the token itself: every request
looks the token up again, so revoking it ends every session made with it. Forms carry the
CSRF value (a hidden field or the ``X-CSRF-Token`` header); a request authorised by an
``Authorization: Bearer`` header needs none, since a browser never adds that header by itself.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer
from sqlalchemy import select

from service.auth import authorise, rank
from service.catalog.db import session_scope
from service.catalog.models import Token
from service.errors import Forbidden, ServiceError

COOKIE = "flightmet_session"
LOGIN_COOKIE = "flightmet_login"
CSRF_FIELD = "csrf"
CSRF_HEADER = "x-csrf-token"


class LoginRequired(ServiceError):
    """A page asked for without a valid session: the browser is sent to /login."""

    status, code = 401, "login_required"


class CsrfFailed(ServiceError):
    status, code = 403, "csrf_failed"


@dataclass
class User:
    """The token behind a request and how it came (``bearer`` or ``session``)."""

    token_id: int
    role: str
    name: str
    via: str
    csrf: str | None = None

    def can(self, role: str) -> bool:
        return rank(self.role) >= rank(role)


def secret_key(settings) -> str:
    """The signing secret: ``session_secret``, else a key file in the data folder.

    Several API hosts must share the secret (set it); one machine keeps it in
    ``<data>/session.key``, made on first use, readable by the service only.
    """
    if settings.session_secret:
        return settings.session_secret
    path = Path(settings.data_dir) / "session.key"
    if not path.exists():
        # written whole under another name, then linked: API processes starting together
        # all end up with the one key that won, never with a half-written file
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".session.key.{os.getpid()}.{secrets.token_hex(4)}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_urlsafe(48))
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass
        finally:
            tmp.unlink()
    key = path.read_text().strip()
    if len(key) < 32:
        raise ServiceError(f"{path} holds no usable session key (delete it to make a new one)")
    return key


class Sessions:
    """Signs and checks the session and sign-in cookies for one application."""

    def __init__(self, settings):
        self.catalog = settings.catalog
        self.max_age_s = settings.session_max_age_s
        key, sha256 = secret_key(settings), {"digest_method": hashlib.sha256}
        self.signer = URLSafeTimedSerializer(key, salt="flightmet-session", signer_kwargs=sha256)
        self.login_signer = URLSafeTimedSerializer(key, salt="flightmet-login",
                                                   signer_kwargs=sha256)

    # -------------------------------------------------------------------- sign in / out

    def sign_in(self, token: str) -> tuple[str, User]:
        """A cookie value for a valid token (any role), or Unauthorized."""
        row = authorise(self.catalog, f"Bearer {token.strip()}", "reader")
        csrf = secrets.token_urlsafe(24)
        value = self.signer.dumps({"tid": row.id, "h": row.token_sha256[:16], "csrf": csrf})
        return value, User(row.id, row.role, row.name, "session", csrf)

    def login_nonce(self) -> tuple[str, str]:
        """A CSRF value for the sign-in form and the signed cookie that vouches for it."""
        nonce = secrets.token_urlsafe(24)
        return nonce, self.login_signer.dumps(nonce)

    def check_login_nonce(self, cookie: str | None, field: str | None) -> None:
        try:
            nonce = self.login_signer.loads(cookie or "", max_age=3600)
        except (BadSignature, SignatureExpired) as exc:
            raise CsrfFailed("the sign-in form expired; load /login again") from exc
        if not field or not hmac.compare_digest(str(nonce), field):
            raise CsrfFailed("the sign-in form's CSRF value does not match")

    # -------------------------------------------------------------------- each request

    def user(self, request, needed: str = "reader") -> User:
        """The user of a request: the bearer header wins, then the cookie."""
        header = request.headers.get("authorization")
        if header:
            row = authorise(self.catalog, header, needed)
            return User(row.id, row.role, row.name, "bearer")
        user = self._from_cookie(request.cookies.get(COOKIE))
        if not user.can(needed):
            raise Forbidden(f"this page needs the role '{needed}'; you are signed in as "
                            f"'{user.role}'")
        return user

    def _from_cookie(self, value: str | None) -> User:
        if not value:
            raise LoginRequired("sign in first")
        try:
            data = self.signer.loads(value, max_age=self.max_age_s)
        except SignatureExpired as exc:
            raise LoginRequired("the session expired; sign in again") from exc
        except BadSignature as exc:
            raise LoginRequired("the session cookie is not valid; sign in again") from exc
        with session_scope(self.catalog) as s:
            row = s.scalar(select(Token).where(Token.id == data.get("tid")))
        if row is None or row.revoked_at is not None or \
                not row.token_sha256.startswith(str(data.get("h"))):
            raise LoginRequired("the token of this session was revoked; sign in again")
        return User(row.id, row.role, row.name, "session", data.get("csrf"))

    @staticmethod
    def check_csrf(user: User, given: str | None) -> None:
        """Forms from a session must carry its CSRF value."""
        if user.via == "bearer":
            return
        if not given or not user.csrf or not hmac.compare_digest(user.csrf, given):
            raise CsrfFailed("the form's CSRF value does not match this session; reload "
                             "the page")

