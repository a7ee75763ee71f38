"""The app for the browser tests: ``create_app()`` plus the pages, the viser proxy and the
scene, wired the way ``app/main.py`` should wire them (if it does already, unchanged).

``uvicorn --factory tests.browser.server_app:make_app``.  The viser port comes from
``MNS_VISER_PORT`` (viser moves to the next free port if it is busy; the proxy reads
``app.state.viser_port``).
"""

from __future__ import annotations

from fastapi import FastAPI

from app.main import create_app


def make_app() -> FastAPI:
    """The console exactly as ``mns serve`` builds it (pages, proxy and scene included)."""
    return create_app()
