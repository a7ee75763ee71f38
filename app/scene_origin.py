"""The 3D scene on an origin of its own, so that the scene cannot freeze the console page.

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

- the console's host (every address it resolves to), port ``settings.scene_port`` (0: a
  free port; the page learns it from ``GET /api/v1/ui/config`` as ``scene_port`` and
  builds the frame's address from the host name it was loaded from);
- the same login: the session cookie (cookies do not carry ports, and two ports of one
  host are one site, so the SameSite=strict cookie goes with the frame's requests); the
  same Origin check on the WebSocket;
- every answer (its errors included: the browser keeps an origin's first choice of
  agent cluster for the tab's life) carries ``Origin-Agent-Cluster: ?1`` and, in place
  of ``X-Frame-Options: SAMEORIGIN`` (which would refuse the console, another origin),
  ``Content-Security-Policy: frame-ancestors`` naming the host asked for on any port
  and either scheme, and ``settings.allowed_origins``.  Any port, because the console's
  port as the browser sees it is not known here (an SSH forward, a proxy), and because
  the other ports of the host are trusted already: the host-only session cookie goes to
  all of them;
- anything else (the API, the pages, the login) is 404 there.

Limits.  Measured in Chromium, whose process model honours the header; Firefox isolates
by site, and two ports of one host are one site, so there the frame may still share the
page's process.  CSP cannot name an IPv6 literal, so a console reached by one (or by a
host name CSP cannot write) frames ``/viser/`` from its own origin, as before.  Behind a
proxy the scene's port must be forwarded too, with the Host header kept, or
``settings.scene_isolated`` turned off.

Its own event loop also keeps the scene's bulk traffic (the whole scene on every
connect: megabytes) out of the loop that answers STOP and the heartbeats.  With
``settings.scene_isolated`` off (one-port TLS proxies), the page embeds ``/viser/`` from
the console's own origin as before, freezes included.
"""

from __future__ import annotations

import logging
import re
import socket
import threading
import time
from typing import Any

import uvicorn
from fastapi import FastAPI
from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app import hosts
from app.limits import MAX_BODY_BYTES
from app.routes import viser_proxy
from app.settings import Settings

# uvicorn's own logger: its default configuration shows it beside "Uvicorn running on"
log = logging.getLogger("uvicorn.error")

START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0
# host names and IPv4 addresses as CSP writes them (it has no syntax for IPv6 literals)
_CSP_HOST = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9.-]{0,251}[A-Za-z0-9])?")


def csp_host(conn: HTTPConnection) -> str | None:
    """The host this request asked for, if a CSP source can name it."""
    host = conn.url.hostname or ""
    return host.lower() if _CSP_HOST.fullmatch(host) else None


def frame_ancestors(conn: HTTPConnection, settings: Settings) -> str:
    """The CSP frame-ancestors of the scene: the host asked for (any port, either scheme)
    and the configured extra origins (a TLS proxy's)."""
    host = csp_host(conn)
    sources = [f"http://{host}:*", f"https://{host}:*"] if host else []
    sources += list(settings.allowed_origins)
    return "frame-ancestors " + (" ".join(sources) if sources else "'none'")


def scene_port_for(conn: HTTPConnection, scene_port: int | None) -> int | None:
    """The scene's own port for a page reached by ``conn`` (None: frame /viser/ from the
    console's origin, when there is no such port or CSP cannot name the host)."""
    return scene_port if scene_port and csp_host(conn) else None


def scene_source(conn: HTTPConnection, scene_port: int | None) -> str:
    """The scene's origin as a CSP source for the console page ('' when none)."""
    port = scene_port_for(conn, scene_port)
    if port is None:
        return ""
    scheme = "https" if conn.url.scheme == "https" else "http"
    return f"{scheme}://{csp_host(conn)}:{port}"


class _FrameHeaders:
    """ASGI middleware of the scene's app: every HTTP answer asks for an agent cluster of
    its own and may be framed by the console only."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = [
            (b"origin-agent-cluster", b"?1"),
            (
                b"content-security-policy",
                frame_ancestors(HTTPConnection(scope), self.settings).encode("latin-1"),
            ),
        ]

        async def send_with(message: Message) -> None:
            if message["type"] == "http.response.start":
                drop = {b"x-frame-options", b"content-security-policy", b"origin-agent-cluster"}
                kept = [(k, v) for k, v in message.get("headers", []) if k.lower() not in drop]
                message = {**message, "headers": kept + extra}
            await send(message)

        await self.app(scope, receive, send_with)


class _QuietConfig(uvicorn.Config):
    """A uvicorn config that leaves logging alone: the stock one, with access_log off,
    empties the shared ``uvicorn.access`` logger, and the console's log goes silent."""

    def configure_logging(self) -> None:
        return None


def _bind(host: str, port: int) -> list[socket.socket]:
    """Sockets bound to every address of ``host`` on one port (uvicorn listens on them),
    so a busy port fails here, by name."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    seen: set[tuple[int, Any]] = set()
    socks: list[socket.socket] = []
    try:
        for family, kind, proto, _, found in infos:
            addr: tuple[Any, ...] = tuple(found)
            if (family, addr[0]) in seen:
                continue
            seen.add((family, addr[0]))
            sock = socket.socket(family, kind, proto)
            socks.append(sock)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            if port == 0 and len(socks) > 1:
                addr = (addr[0], socks[0].getsockname()[1], *addr[2:])
            sock.bind(addr)
    except OSError as exc:
        for sock in socks:
            sock.close()
        raise RuntimeError(
            f"cannot serve the 3D scene on {host} port {port}: {exc.strerror}"
        ) from exc
    return socks


class SceneOrigin:
    """The scene's listener: :meth:`bind` (before viser takes its port), :meth:`start`
    once viser runs, :meth:`stop`."""

    def __init__(self, settings: Settings, console_state: Any) -> None:
        self.settings = settings
        app = FastAPI(openapi_url=None, docs_url=None, redoc_url=None)
        app.include_router(viser_proxy.proxy_router)
        app.add_middleware(_FrameHeaders, settings=settings)
        hosts.install(app, settings)  # as on the console's port (DNS rebinding)
        st = app.state
        # what the proxy reads (its own httpx client: one per event loop)
        st.settings = settings
        st.db = console_state.db
        st.own_origin = True
        # the console's state itself (its worker is set after this is built): the proxy
        # reads the lease there, to know whose scene may steer (viser_proxy.steering_refusal)
        st.console = console_state
        self.app = app
        self.port: int | None = None
        self._socks: list[socket.socket] = []
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    def bind(self) -> int:
        self._socks = _bind(self.settings.host, self.settings.scene_port)
        self.port = int(self._socks[0].getsockname()[1])
        return self.port

    def start(self, viser_port: int) -> int:
        """Serve the proxy of viser's ``viser_port``; the port of the scene's origin."""
        if not self._socks:
            self.bind()
        self.app.state.viser_port = viser_port
        config = _QuietConfig(
            self.app,
            lifespan="off",
            log_config=None,
            access_log=False,
            timeout_graceful_shutdown=2,
            ws_max_size=MAX_BODY_BYTES,  # the scene's client sends clicks and camera moves
            proxy_headers=bool(self.settings.forwarded_allow_ips),  # as mns serve's
            forwarded_allow_ips=self.settings.forwarded_allow_ips or None,
        )
        server = uvicorn.Server(config)
        self._server = server
        self._thread = threading.Thread(
            target=server.run, kwargs={"sockets": self._socks}, name="scene-origin", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("the 3D scene's listener did not start")
            time.sleep(0.01)
        log.info("3D scene on its own origin: port %d (MNS_SCENE_PORT)", self.port)
        assert self.port is not None
        return self.port

    def stop(self, wait: bool = True) -> None:
        """End the listener (its loop notices within 0.1 s); ``wait=False`` only asks, so
        that the console's other shutdown steps overlap it (then ``stop()`` to join)."""
        if self._server is None or self._thread is None:
            for sock in self._socks:  # bound, never served
                sock.close()
            return
        self._server.should_exit = True
        if not wait:
            return
        self._thread.join(STOP_TIMEOUT_S)
        if self._thread.is_alive():
            self._server.force_exit = True
            self._thread.join(STOP_TIMEOUT_S)
        for sock in self._socks:
            sock.close()
