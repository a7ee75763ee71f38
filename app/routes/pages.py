"""The browser pages: the navigation console, the service jog page, the login, their files.

Plain HTML, CSS and JavaScript from ``static/`` (no build step).  The pages themselves are
public (they hold no data); every number on them comes from the authenticated API.
``GET /api/v1/ui/config`` gives the pages what they show from ``configs/suite.toml``
(limits, jog speeds, magnitudes, the stale-telemetry threshold), in SI.

Wiring (``app/main.py``): ``app.include_router(pages.router)``; the suite is read from
``app.state.cfg`` when set, else loaded from the settings' config path.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response

from app.deps import CurrentUser
from app.scene_origin import scene_port_for, scene_source

router = APIRouter()

STATIC = Path(__file__).resolve().parent.parent.parent / "static"
_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".json": "application/json",
    ".txt": "text/plain; charset=utf-8",
}
# Scripts and styles are local files; the pages frame only the scene, from the console's
# origin or from the scene's own (app/scene_origin.py).
_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; connect-src 'self'; worker-src 'self'; "
    "frame-src 'self'{scene}; frame-ancestors 'none'; base-uri 'none'; form-action 'self'"
)


def _file(path: Path, *, csp: str | None = None) -> Response:
    headers = {"cache-control": "no-cache", "x-content-type-options": "nosniff"}
    if csp is not None:
        headers["content-security-policy"] = csp
        headers["referrer-policy"] = "same-origin"
    media = _TYPES.get(path.suffix.lower(), "application/octet-stream")
    return FileResponse(path, media_type=media, headers=headers)


def _scene_port(request: Request) -> int | None:
    return getattr(request.app.state, "scene_port", None)


def _page(name: str, request: Request) -> Response:
    scene = scene_source(request, _scene_port(request))
    return _file(STATIC / name, csp=_CSP.format(scene=f" {scene}" if scene else ""))


@router.get("/", include_in_schema=False)
async def console_page(request: Request) -> Response:
    return _page("index.html", request)


@router.get("/console", include_in_schema=False)
async def console_alias() -> RedirectResponse:
    return RedirectResponse("/", status_code=307)


@router.get("/jog", include_in_schema=False)
async def jog_page(request: Request) -> Response:
    return _page("jog.html", request)


@router.get("/openapi.json", include_in_schema=False)
async def openapi_document(request: Request, user: CurrentUser) -> JSONResponse:
    """The OpenAPI document (CONTRACT.md), for any login (bearer or session cookie)."""
    return JSONResponse(request.app.openapi(), headers={"cache-control": "no-cache"})


@router.get("/docs", include_in_schema=False)
async def docs_page(request: Request) -> Response:
    """The API reference: /openapi.json rendered by static/js/docs.js (a page, like the
    others: it holds no data and sends a visitor without a login to /login)."""
    return _page("docs.html", request)


@router.get("/login", include_in_schema=False)
async def login_page(request: Request) -> Response:
    return _page("login.html", request)


@router.get("/password", include_in_schema=False)
async def password_page(request: Request) -> Response:
    """Change one's own password (``POST /api/v1/auth/password``)."""
    return _page("password.html", request)


@router.get("/static/{path:path}", include_in_schema=False)
async def static_file(path: str) -> Response:
    parts = [p for p in path.split("/") if p not in ("", ".")]
    if not parts or any(p == ".." or p.startswith(".") or "\\" in p for p in parts):
        raise HTTPException(404, {"code": "not_found", "message": "no such file"})
    f = STATIC.joinpath(*parts)
    if not f.is_file():
        raise HTTPException(404, {"code": "not_found", "message": "no such file"})
    return _file(f)


@lru_cache(maxsize=4)
def _load_suite(path: str) -> Any:
    from twin.config import load_suite

    return load_suite(path)


def _suite(request: Request) -> Any:
    cfg = getattr(request.app.state, "cfg", None)
    if cfg is not None and getattr(cfg, "kind", "") == "suite":
        return cfg
    settings = getattr(request.app.state, "settings", None)
    if settings is None:
        from app.settings import Settings

        settings = Settings()  # type: ignore[call-arg]
    return _load_suite(str(settings.config_path()))


def ui_config(cfg: Any) -> dict[str, Any]:
    """What the pages need from the suite, SI units (m, rad, s, T)."""
    man = cfg.manipulator
    joints: dict[str, Any] = {}
    for j in ("zeta", "theta", "phi"):
        lim = man.joints[j].limits
        joints[j] = {
            "unit": "m" if j == "zeta" else "rad",
            "soft": list(lim.soft),
            "hard": list(lim.hard),
            "velocity_max": lim.velocity_max,
            "jog_velocity_max": lim.jog_velocity_max,
        }
    b = man.zeta_phi_bound
    return {
        "manipulators": list(cfg.manipulator_names),
        "joints": joints,
        "zeta_phi_bound": {
            "zeta_max_at_phi0": b.zeta_max_at_phi0,
            "drop": b.drop,
            "phi_ref": b.phi_ref,
            "formula": "zeta <= zeta_max_at_phi0 - drop (1 - cos phi) / (1 - cos phi_ref)",
        },
        "target": {
            "point_m": list(cfg.target.point_m),
            "field_magnitude_T": cfg.target.field_magnitude_T,
            "field_magnitude_choices_T": list(cfg.target.field_magnitude_choices_T),
            "direction_tolerance_rad": cfg.target.direction_tolerance_rad,
            "navigation_radius_m": cfg.target.navigation_radius_m,
        },
        "safety": {
            "stale_telemetry_s": cfg.safety.stale_telemetry_s,
            "heartbeat_timeout_s": cfg.safety.heartbeat_timeout_s,
        },
        "hidden_heartbeat_limit_s": HIDDEN_HEARTBEAT_LIMIT_S,
        "page_alive_limit_s": PAGE_ALIVE_LIMIT_S,
        "login_warning_s": LOGIN_WARNING_S,
    }


# How long before a login expires the pages say so and offer to renew it (assumed: a
# quarter of an hour, time to bring a move to its end or to type a password).
LOGIN_WARNING_S = 900.0

# How long the console keeps its lease while its tab is hidden (the page says so).
HIDDEN_HEARTBEAT_LIMIT_S = 60.0
# How long a visible page's own thread may be silent (frozen: its STOP button and keys
# dead) before its heartbeat worker stops the heartbeats; then the lease lapses and the
# supervisor stops the motion (static/js/telemetry-worker.js).  Measured in the browser
# test's move (software WebGL): the longest silence while holding the lease 0.2-1.0 s,
# 1.0 s with two CPU hogs beside it (2.5 s during the scene's first load, before the lease,
# and a reload of the scene froze it 6 s, while the scene was framed from the console's
# origin; now it has its own: app/scene_origin.py, docs/reliability.md).
PAGE_ALIVE_LIMIT_S = 3.0


@router.get("/api/v1/ui/config", tags=["pages"])
async def get_ui_config(request: Request, user: CurrentUser) -> dict[str, Any]:
    """Limits, jog speeds, field magnitudes and timing the pages show (SI units)."""
    # the port of the scene's own origin (null: frame /viser/ from this origin)
    scene_port = scene_port_for(request, _scene_port(request))
    return {**ui_config(_suite(request)), "scene_port": scene_port}
