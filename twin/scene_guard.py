"""Viser's port answers only the console's proxy.

Viser has no login and checks no Origin: anything that reaches 127.0.0.1 on its port
(another local process, or any web page the operator's browser opens, since browsers let
pages open WebSockets to any host) could turn the scene's gizmo, which the console takes
as the clinician's choice, or ask viser for a public share link.  The console's proxy
(:mod:`app.routes.viser_proxy`) is the one way in: it checks the login, the role, the
lease and the Origin, and it adds this process's random key in :data:`KEY_HEADER` to
every request it relays.  Viser is made to refuse (403) any HTTP request or WebSocket
handshake without that key.

Viser builds its server inside a closure, with no hook for this; the guard wraps the
``websockets.asyncio.server.serve`` that viser's ``viser.infra._infra`` calls (that
module's view of ``websockets`` only: nothing else in the process is touched) so that
every request first passes :func:`_check`.  A viser release that no longer serves that
way is caught at start: :func:`verify` asks the port without the key and stops the scene
if it is answered (fail closed).
"""

from __future__ import annotations

import hmac
import http.client
import secrets
import types
from http import HTTPStatus
from typing import Any

#: the header the proxy sets on every request it relays to viser
KEY_HEADER = "x-mns-scene-key"
_KEY = secrets.token_urlsafe(32)


def key() -> str:
    """This process's key (made at import, never written anywhere)."""
    return _KEY


class _Shim(types.ModuleType):
    """A module that is ``real`` but for the attributes given."""

    def __init__(self, real: types.ModuleType, **over: Any) -> None:
        super().__init__(real.__name__, real.__doc__)
        self.__dict__.update(over)
        self._real = real

    def __getattr__(self, name: str) -> Any:
        return getattr(self._real, name)


def _check(connection: Any, request: Any) -> Any:
    if hmac.compare_digest(request.headers.get(KEY_HEADER, ""), _KEY):
        return None
    return connection.respond(
        HTTPStatus.FORBIDDEN, "The 3D scene is reached through the console, after login.\n"
    )


def install() -> None:
    """Make viser's servers (those started from now on) refuse requests without the key.

    Raises ``RuntimeError`` if viser does not build its server the way this wraps."""
    try:
        from viser.infra import _infra  # noqa: PLC0415
    except ImportError as exc:  # pragma: no cover - a viser without that module
        raise RuntimeError(f"cannot guard viser's port: {exc}") from exc
    ws = getattr(_infra, "websockets", None)
    if getattr(ws, "_mns_guarded", False):
        return
    try:
        serve = ws.asyncio.server.serve  # type: ignore[union-attr]
    except AttributeError as exc:
        raise RuntimeError(f"cannot guard viser's port: {exc}") from exc

    def guarded_serve(handler: Any, *args: Any, process_request: Any = None, **kw: Any) -> Any:
        def gate(connection: Any, request: Any) -> Any:
            refused = _check(connection, request)
            if refused is not None or process_request is None:
                return refused
            return process_request(connection, request)  # viser's own (may be async)

        return serve(handler, *args, process_request=gate, **kw)

    assert ws is not None
    server = _Shim(ws.asyncio.server, serve=guarded_serve)
    _infra.websockets = _Shim(ws, asyncio=_Shim(ws.asyncio, server=server), _mns_guarded=True)


def verify(port: int, timeout_s: float = 5.0) -> None:
    """Raise ``RuntimeError`` unless viser on ``port`` refuses a request without the key
    and serves one with it."""

    def status(headers: dict[str, str]) -> int:
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s)
        try:
            c.request("GET", "/", headers=headers)
            return c.getresponse().status
        finally:
            c.close()

    without = status({})
    if without != HTTPStatus.FORBIDDEN:
        raise RuntimeError(
            f"viser's port {port} answered {without} to a request without the console's "
            "key: its guard is not in place (a viser release that serves another way?)"
        )
    with_key = status({KEY_HEADER: _KEY})
    if with_key != HTTPStatus.OK:
        raise RuntimeError(f"viser's port {port} answered {with_key} to the console's proxy")
