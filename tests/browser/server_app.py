"""The app for the browser tests: ``create_app()`` plus the pages, the viser proxy and the
scene, wired the way ``app/main.py`` should wire them (if it does already, unchanged).

``uvicorn --factory tests.browser.server_app:make_app``.  The viser port comes from
``MNS_VISER_PORT`` (viser moves to the next free port if it is busy; the proxy reads
``app.state.viser_port``).
"""

from __future__ import annotations

import os
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.routing import Mount

from app.main import create_app
from app.routes import pages, viser_proxy


def make_app() -> FastAPI:
    app = create_app()
    paths = {getattr(r, "path", None) for r in app.router.routes}
    if "/viser/{path:path}" not in paths:
        # the pages and the proxy go before any catch-all static mount at "/"
        mounts = [r for r in app.router.routes if isinstance(r, Mount) and r.path in ("", "/")]
        for m in mounts:
            app.router.routes.remove(m)
        app.include_router(pages.router)
        app.include_router(viser_proxy.router)
    if getattr(app.state, "scene_wired", False):
        return app
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a: FastAPI) -> AsyncIterator[None]:
        from twin.scene import start_scene

        async with inner(a):
            port = int(os.environ.get("MNS_VISER_PORT", "8090"))
            server, scene, feeder = start_scene(
                a.state.cfg, port, get_snapshot=lambda: a.state.worker.state
            )
            viser_proxy.attach(a, scene)
            a.state.viser_port = server.get_port()
            try:
                yield
            finally:
                if feeder is not None:
                    feeder.stop()
                server.stop()

    app.router.lifespan_context = lifespan
    return app
