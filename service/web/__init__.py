"""Web pages for the people who run and use the archive, on the API's application.

``mount(app, ctx)`` adds the pages (``/login``, ``/``, ``/flights/{id}``, ``/jobs``), their
static files under ``/static`` and the redirect to the sign-in page; ``/api/v1`` is untouched.
See docs/web.md.
"""

from __future__ import annotations

from pathlib import Path
from urllib.parse import urlencode

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from service.web.routes import Web, router
from service.web.session import LoginRequired

STATIC = Path(__file__).parent / "static"


def mount(app: FastAPI, ctx) -> Web:
    """Add the pages to ``app`` (the API's application), sharing its context."""
    web = Web(ctx)
    app.state.web = web
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    app.include_router(router(web))

    @app.exception_handler(LoginRequired)
    async def _login(request: Request, exc: LoginRequired):
        # A browser navigating is sent to the sign-in page; a script gets the error schema.
        if "text/html" in request.headers.get("accept", "") and request.method == "GET":
            target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
            return RedirectResponse("/login?" + urlencode({"next": target}), 303)
        return JSONResponse(exc.body(), status_code=exc.status)

    return web
