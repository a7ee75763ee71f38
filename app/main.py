"""The FastAPI application: settings, storage, the live-loop worker, the routers.

``create_app()`` builds it; ``mns serve`` runs it under uvicorn.  The lifespan opens
the database, starts the worker process (which may compile numba kernels on its first
run), the job runner and the scene (viser, and its own origin), and at the end stops them
all, the database last.
"""

from __future__ import annotations

import asyncio
import gc
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from app import audit as audit_trail
from app import deps, errors, hosts, limits
from app.db import Database
from app.routes import (
    audit,
    auth,
    control,
    experiments,
    field,
    health,
    ik,
    jobs,
    jog,
    pages,
    recordings,
    state,
    stop,
    users,
    vectors,
    viser_proxy,
)
from app.settings import Settings
from app.worker import StateHub, WorkerClient, WorkerConfig

API = "/api/v1"
#: the web process's GIL switch interval, s (CPython's default is 5 ms): the scene's
#: threads (its frames, the contour's 40 ms redraw) hand the GIL back to the event loop,
#: a STOP's, within a millisecond (the worker does the same for its loop)
WEB_GIL_SWITCH_S = 0.001
ROUTERS = (
    health,
    auth,
    state,
    control,
    field,
    jog,
    stop,
    ik,
    experiments,
    jobs,
    audit,
    recordings,
    users,
    vectors,
)


def _start_scene(app: FastAPI, settings: Settings):
    """The viser scene on loopback, fed from the worker's snapshots at 30 Hz; reachable
    by browsers only through the cookie-authenticated proxy under /viser/, on the
    console's origin and (``settings.scene_isolated``) on one of its own, which the
    console page embeds (:mod:`app.scene_origin`)."""
    from twin.scene import start_scene  # noqa: PLC0415 - viser is heavy

    origin = None
    if settings.scene_isolated:
        from app.scene_origin import SceneOrigin  # noqa: PLC0415

        origin = SceneOrigin(settings, app.state)
        origin.bind()  # first: viser moves to another port if it wanted this one
    try:
        server, scene, feeder = start_scene(
            app.state.cfg, settings.viser_port, get_snapshot=lambda: app.state.worker.state
        )
    except Exception:
        if origin is not None:
            origin.stop()
        raise
    viser_proxy.attach(app, scene)
    app.state.viser_port = server.get_port()
    if origin is not None:
        try:
            app.state.scene_port = origin.start(app.state.viser_port)
        except Exception:
            if feeder is not None:
                feeder.stop()
            server.stop()
            raise
    return server, feeder, origin


def worker_config(settings: Settings) -> WorkerConfig:
    return WorkerConfig(
        config_path=str(settings.config_path()),
        twin=settings.twin,
        db_path=str(settings.db_path),
        recordings_dir=str(settings.recordings_dir),
        pose_path=str(settings.pose_path),
        state_rate_hz=settings.state_rate_hz,
        persist_period_s=settings.persist_period_s,
        lag_fault_s=settings.lag_fault_s,
        jog_max_age_s=settings.jog_max_age_s,
        recording_reserve_bytes=settings.recording_reserve_bytes,
        plant=settings.plant,
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from twin.config import load_suite

        settings.ensure_data_dir()
        settings.signing_key()
        sys.setswitchinterval(min(sys.getswitchinterval(), WEB_GIL_SWITCH_S))
        app.state.cfg = load_suite(settings.config_path())
        app.state.db = Database(settings.db_path)
        hub = StateHub()
        hub.attach(asyncio.get_running_loop())
        app.state.hub = hub
        worker = WorkerClient(
            worker_config(settings),
            hub.publish_threadsafe,
            settings.worker_start_timeout_s,
            hang_timeout_s=settings.worker_hang_timeout_s,
        )
        try:
            await asyncio.get_running_loop().run_in_executor(None, worker.start)
        except BaseException:  # the worker spawn kills what it started; the db is ours
            await asyncio.get_running_loop().run_in_executor(None, app.state.db.close)
            raise
        app.state.worker = worker
        app.state.jobs = jobs.JobManager(settings.job_timeout_s)
        scene = None
        try:
            scene = _start_scene(app, settings) if settings.scene else None
            app.state.scene_wired = scene is not None
            # what start-up made (FastAPI, pydantic, viser, scipy, the scene: about 190 000
            # objects) is never garbage; out of the collector's sight, a full collection no
            # longer holds every request, STOP included, for 76-84 ms (measured idle, twice
            # that on a loaded day), as the worker does for its loop
            gc.collect()
            gc.freeze()
            yield
        finally:  # also when the scene failed to start: the worker and the rest end
            gc.unfreeze()  # an app started again in this process freezes its own
            origin = scene[2] if scene is not None else None
            if origin is not None:
                origin.stop(wait=False)  # it winds down while the rest does
            app.state.jobs.close()
            await asyncio.get_running_loop().run_in_executor(None, worker.close)
            if scene is not None:
                server, feeder, _ = scene
                if origin is not None:
                    await asyncio.get_running_loop().run_in_executor(None, origin.stop)
                if feeder is not None:  # it waits for the frame it draws: off the loop
                    await asyncio.get_running_loop().run_in_executor(None, feeder.stop)
                server.stop()
            # the rows kept while the trail failed, then the queued writes, off the loop:
            # they may wait for the disk
            await asyncio.get_running_loop().run_in_executor(
                None, audit_trail.flush_deferred_quietly, app.state.db
            )
            await asyncio.get_running_loop().run_in_executor(None, app.state.db.close)

    app = FastAPI(
        title="Magnetic navigation suite",
        version="1.0",
        description="Console and scripting API of the live digital twin. SI units throughout.",
        lifespan=lifespan,
        # served by app/routes/pages.py behind a login (every endpoint but /health and
        # /auth/token needs one), the reference page without a CDN's scripts
        openapi_url=None,
        docs_url=None,
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.worker = None
    app.state.db = None
    app.state.scene_port = None
    errors.install(app)
    limits.install(app)  # bodies over 1 MiB refused before they are read whole
    hosts.install(app, settings)  # a Host not this server's (DNS rebinding): 400
    app.add_middleware(deps.StampArrival)  # outermost: when each request came (heartbeats)
    for r in ROUTERS:
        app.include_router(r.router, prefix=API)
    # the pages (/, /jog, /login, /static/...), the scene bridge (/api/v1/scene/...) and
    # the scene proxy (/viser/...) carry their own paths
    app.include_router(pages.router)
    app.include_router(viser_proxy.router)
    app.include_router(viser_proxy.proxy_router)
    return app
