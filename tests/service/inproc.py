"""An in-process API over a fresh data folder, with jobs recorded instead of sent."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from fastapi.testclient import TestClient

from service import app_logic
from service.api import create_app
from service.auth import create_token
from service.catalog.db import migrate
from service.settings import Settings


@dataclass
class InProc:
    settings: Settings
    ctx: app_logic.Context
    client: TestClient
    tokens: dict
    sent: list = field(default_factory=list)

    def headers(self, role: str | None) -> dict:
        return {"Authorization": f"Bearer {self.tokens[role]}"} if role else {}


def make_inproc(tmp: Path, **overrides) -> InProc:
    settings = Settings(data_dir=tmp, **overrides)
    migrate(settings.catalog)
    sent: list = []
    ctx = app_logic.Context(settings, send=sent.append)
    tokens = {r: create_token(settings.catalog, r) for r in ("reader", "uploader", "admin")}
    client = TestClient(create_app(settings, ctx), raise_server_exceptions=False)
    return InProc(settings, ctx, client, tokens, sent)
