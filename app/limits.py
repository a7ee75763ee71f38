"""The most a request's body may hold: ``MAX_BODY_BYTES``, then 413 ``invalid``.

FastAPI reads and parses a JSON body on the event loop before any dependency runs, the
login check included, so without a bound anyone who can reach the port could make the
server hold a body of any size in memory and stall the loop (STOP's loop) parsing it.
The largest legitimate body is ``POST /ik`` with its 500 directions, about 40 kB.

A pure ASGI wrapper of ``receive``: a declared ``Content-Length`` over the bound is
refused at the first chunk of the body, and a chunked one as soon as its bytes pass it;
the refusal goes through the app's own error handlers (JSON, audited like any other).
A request that never reads its body is not affected.
"""

from __future__ import annotations

from typing import Any

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: bytes; 25 times the largest body a client sends (``POST /ik``, 500 directions)
MAX_BODY_BYTES = 1 << 20


def _too_large(n: int | None, limit: int) -> HTTPException:
    size = f"{n} bytes" if n is not None else "more"
    return HTTPException(413, f"the request body holds {size}; at most {limit} bytes are read")


class BodyLimit:
    """Refuse request bodies over ``max_bytes`` (HTTP only; WebSocket frames are bounded
    by the server's ``ws_max_size``)."""

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared: int | None = None
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None  # the server itself refuses a malformed length
        limit = self.max_bytes
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":  # a disconnect passes as it is
                if declared is not None and declared > limit:
                    raise _too_large(declared, limit)
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise _too_large(None, limit)
            return msg

        await self.app(scope, limited, send)


def install(app: Any, max_bytes: int = MAX_BODY_BYTES) -> None:
    app.add_middleware(BodyLimit, max_bytes=max_bytes)
