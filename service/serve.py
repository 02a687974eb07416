"""The API server: uvicorn with requests it cannot parse answered in the error schema.

uvicorn answers a request h11 refuses (``Content-Length: abc``, a malformed request line or
header) with a plain-text 400 before the application sees it; here that answer is the API's
``{"error": {...}}`` like every other 4xx.
Run: ``python -m service.serve --host 127.0.0.1 --port 8000``.
"""

from __future__ import annotations

import argparse
import json

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol


def error_body(message: str) -> bytes:
    return json.dumps({"error": {"status": 400, "code": "malformed_request",
                                 "message": f"the HTTP request could not be parsed: {message}",
                                 "details": None}}).encode()


class SchemaH11Protocol(H11Protocol):
    """h11 protocol whose parse-error answer is a JSON body in the error schema."""

    def send_400_response(self, msg: str) -> None:
        body = error_body(msg)
        headers = [(b"content-type", b"application/json"),
                   (b"content-length", str(len(body)).encode()), (b"connection", b"close")]
        for data in (self.conn.send(h11.Response(status_code=400, headers=headers,
                                                 reason=b"Bad Request")),
                     self.conn.send(h11.Data(data=body)), self.conn.send(h11.EndOfMessage())):
            self.transport.write(data)
        self.transport.close()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--log-level", default="warning")
    p.add_argument("--workers", type=int, default=1, help="API processes")
    p.add_argument("--timeout-graceful-shutdown", type=int, default=30, help="seconds")
    args = p.parse_args(argv)
    uvicorn.run("service.api:create_app", factory=True, host=args.host, port=args.port,
                http=SchemaH11Protocol, log_level=args.log_level, workers=args.workers,
                timeout_graceful_shutdown=args.timeout_graceful_shutdown)


if __name__ == "__main__":
    main()
