"""The Host a request names must be one this server answers to (DNS rebinding).

Binding to 127.0.0.1 keeps other machines out, not other web pages: a page the operator
opens can point a name of its own at 127.0.0.1 and then talk to the console as its own
origin (its requests carry ``Host: evil.example:8000``), so the same-origin rules of the
browser no longer apply to it: it could try passwords, lock accounts out, and flood the
audit trail with refused logins.  Requests whose Host is not one of :func:`allowed_hosts`
are refused with 400 ``invalid`` before anything else reads them, HTTP and WebSocket
alike.  One path is never refused for its Host: ``POST /api/v1/stop`` (a STOP is never
turned away for a header; it still needs a login).

The server answers to ``127.0.0.1``, ``localhost`` and ``::1``, and to the address it
is bound to; and always to the hosts of ``allowed_origins`` and to
``allowed_hosts`` (``MNS_ALLOWED_HOSTS``, a JSON list; ``["*"]`` turns the check off).
Bound to every address (``--host 0.0.0.0``) with no ``allowed_hosts``, any Host is
answered (the server cannot know its names) and ``mns serve`` says so.
"""

from __future__ import annotations

import json
from typing import Any
from urllib.parse import urlsplit

from starlette.types import ASGIApp, Receive, Scope, Send

from app.settings import Settings

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
ALWAYS_PATHS = ("/api/v1/stop",)
WILDCARD_BINDS = ("0.0.0.0", "::", "")


def _name(host_header: str) -> str:
    """The host of a Host header without its port, lower case, without a final dot
    (``[::1]:8000`` -> ``::1``, ``LocalHost.:80`` -> ``localhost``)."""
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1 : h.find("]")] if "]" in h else h
    h = h.rsplit(":", 1)[0] if h.count(":") == 1 else h
    return h.rstrip(".") if h != "." else h


def allowed_hosts(settings: Settings) -> set[str] | None:
    """The host names this server answers to; None: any (the check is off)."""
    # an entry may carry a port ("console.ward:8443"): the Host's port is not compared
    extra = {_name(h) for h in settings.allowed_hosts if h.strip()}
    if "*" in extra:
        return None
    bind = settings.host.strip().lower()
    if bind in WILDCARD_BINDS and not extra:
        return None
    out = set(LOOPBACK_HOSTS) | extra
    if bind not in WILDCARD_BINDS:
        out.add(bind.strip("[]").rstrip("."))  # 127.0.0.2, ::ffff:127.0.0.1 and a LAN IP too
    for o in settings.allowed_origins:
        name = urlsplit(o).hostname
        if name:
            out.add(name.lower())
    return out


class HostCheck:
    """Pure ASGI: 400 for a Host this server does not answer to (HTTP and WebSocket)."""

    def __init__(self, app: ASGIApp, hosts: set[str] | None) -> None:
        self.app = app
        self.hosts = hosts

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.hosts is None or scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        host = ""
        for k, v in scope.get("headers") or ():
            if k == b"host":
                host = v.decode("latin-1")
                break
        if _name(host) in self.hosts or scope.get("path") in ALWAYS_PATHS:
            await self.app(scope, receive, send)
            return
        message = (
            f"this server does not answer to the host {host!r} (a name pointed at it from "
            "elsewhere?); allowed: MNS_ALLOWED_HOSTS"
        )
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": "host not allowed"})
            return
        body = json.dumps({"detail": {"code": "invalid", "message": message}}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 400,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


def install(app: Any, settings: Settings) -> None:
    app.add_middleware(HostCheck, hosts=allowed_hosts(settings))
