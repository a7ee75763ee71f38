"""The 3D scene on an origin of its own, so that the scene can never freeze the console.

Why.  A frame of the page's own origin runs on the page's thread.  The viser client is
heavy (a large bundle, shaders compiled in software WebGL where there is no GPU), and a
reload of the scene's frame froze the console page's thread for 6.0 s while it held the
lease: its STOP button and keys were dead for those seconds, and the frozen-page rule
(``PAGE_ALIVE_LIMIT_S``) let the lease lapse and stopped the motion.  Viser resends the
whole scene on every reconnect, so that was a false stop waiting to happen mid-move.
Measured in Debian's Chromium 156 (headless): a 2 s busy loop in a frame stalls the
parent page's timers 2.0 s when the frame is same-origin, 2.0 s when it is on another
port without the header below, and at most 53 ms on another port with
``Origin-Agent-Cluster: ?1`` (the browser then gives the frame an agent cluster, and a
process, of its own; a frame of another site got 51 ms).

What.  A second listener of the console process, in its own thread with its own event
loop, serving only the scene proxy (``/viser/...``, :mod:`app.routes.viser_proxy`):

- the console's host, port ``settings.scene_port`` (0: a free port; the page learns it
  from ``GET /api/v1/ui/config`` as ``scene_port`` and builds the frame's address from
  the host name it was loaded from);
- the same login: the session cookie (cookies do not carry ports, and two ports of one
  host are one site, so the SameSite=strict cookie goes with the frame's requests); the
  same Origin check on the WebSocket;
- its answers carry ``Origin-Agent-Cluster: ?1`` and, in place of
  ``X-Frame-Options: SAMEORIGIN`` (which would refuse the console, another origin),
  ``Content-Security-Policy: frame-ancestors`` naming the console's origin
  (``settings.port`` on the host asked for, and ``settings.allowed_origins``);
- anything else (the API, the pages, the login) is 404 there.

Its own event loop also keeps the scene's bulk traffic (the whole scene on every
connect: megabytes) out of the loop that answers STOP and the heartbeats.  With
``settings.scene_isolated`` off (one-port TLS proxies), the page embeds ``/viser/`` from
the console's own origin as before, freezes included.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from typing import Any

import uvicorn
from fastapi import FastAPI
from starlette.requests import HTTPConnection

from app.routes import viser_proxy
from app.settings import Settings

log = logging.getLogger(__name__)

START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0


def _host_source(conn: HTTPConnection) -> tuple[str, str]:
    """(scheme, host) of a request as a CSP source writes them (IPv6 in brackets)."""
    host = conn.url.hostname or "127.0.0.1"
    if ":" in host:
        host = f"[{host}]"
    scheme = "https" if conn.url.scheme in ("https", "wss") else "http"
    return scheme, host


def console_origins(conn: HTTPConnection, settings: Settings) -> list[str]:
    """The origins that may frame the scene: the console on the host this request asked
    for, and the configured extra origins (a TLS proxy's)."""
    scheme, host = _host_source(conn)
    return [f"{scheme}://{host}:{settings.port}", *settings.allowed_origins]


def scene_source(conn: HTTPConnection, scene_port: int | None) -> str:
    """The scene's origin as the console page at ``conn`` reaches it ('' when the scene
    is served from the console's own origin)."""
    if not scene_port:
        return ""
    scheme, host = _host_source(conn)
    return f"{scheme}://{host}:{scene_port}"


def _bind(host: str, port: int) -> socket.socket:
    """A bound socket (uvicorn listens on it), so a busy port fails here, by name."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    family, kind, proto, _, addr = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        raise RuntimeError(
            f"cannot serve the 3D scene on {host} port {port}: {exc.strerror}"
        ) from exc
    return sock


class SceneOrigin:
    """The scene's listener: :meth:`start` returns its port, :meth:`stop` ends it."""

    def __init__(self, settings: Settings, console_state: Any) -> None:
        self.settings = settings
        app = FastAPI(openapi_url=None, docs_url=None, redoc_url=None)
        app.include_router(viser_proxy.proxy_router)
        st = app.state
        # what the proxy reads (its own httpx client: one per event loop)
        st.settings = settings
        st.db = console_state.db
        st.viser_port = console_state.viser_port
        hook = getattr(console_state, "cookie_user", None)
        if hook is not None:
            st.cookie_user = hook
        st.frame_ancestors = lambda conn: console_origins(conn, settings)
        self.app = app
        self.port: int | None = None
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> int:
        sock = _bind(self.settings.host, self.settings.scene_port)
        self.port = int(sock.getsockname()[1])
        config = uvicorn.Config(
            self.app,
            lifespan="off",
            log_config=None,  # the console's logging stays as it is
            access_log=False,
            timeout_graceful_shutdown=2,
        )
        server = uvicorn.Server(config)
        self._server = server
        self._thread = threading.Thread(
            target=server.run, kwargs={"sockets": [sock]}, name="scene-origin", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                sock.close()
                raise RuntimeError("the 3D scene's listener did not start")
            time.sleep(0.01)
        log.info("3D scene on its own origin, port %d", self.port)
        return self.port

    def stop(self, wait: bool = True) -> None:
        """End the listener (its loop notices within 0.1 s); ``wait=False`` only asks, so
        that the console's other shutdown steps overlap it (then ``stop()`` to join)."""
        if self._server is None or self._thread is None:
            return
        self._server.should_exit = True
        if not wait:
            return
        self._thread.join(STOP_TIMEOUT_S)
        if self._thread.is_alive():
            self._server.force_exit = True
            self._thread.join(STOP_TIMEOUT_S)
