"""The console and the jog page in headless Chromium against a real server and twin
(issue 6, "What it must show" 1 and 2).  Screenshots: artifacts/browser/."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.browser.conftest import ARTIFACTS, Server, shot
from tests.keep import keep_sending

pytestmark = pytest.mark.browser

DEG = math.pi / 180


def _wait(pred, timeout: float, what: str, period: float = 0.05):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = pred()
        if last:
            return last
        time.sleep(period)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}; last: {last!r}")


def _state_when(server: Server, pred, what: str, timeout: float = 10.0) -> dict:  # type: ignore[no-untyped-def]
    """The server's first state (polled) for which ``pred`` holds."""

    def hit() -> dict | None:
        s = server.state()
        return s if pred(s) else None

    return _wait(hit, timeout, what)


def _angle(a, b) -> float:  # type: ignore[no-untyped-def]
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.acos(max(-1.0, min(1.0, c)))


@contextlib.contextmanager
def _heartbeats(server: Server, role: str, period_s: float = 0.1) -> Iterator[None]:
    """``role``'s lease heartbeats on a thread of their own while the block runs."""
    with server.api(role) as c:
        with keep_sending(lambda: c.post("/control/heartbeat", json={}), period_s):
            yield


def _ready(server: Server, role: str) -> None:
    """Clear a latched STOP and leave the lease free (as the lease holder would)."""
    _wait(lambda: server.state().get("lease") is None, 5, "a free lease")
    with server.api(role) as c:
        c.post("/control/acquire", json={}).raise_for_status()

        def held() -> bool:
            # heartbeats while waiting: the lease lapses after 0.5 s without them
            c.post("/control/heartbeat", json={})
            return (server.state().get("lease") or {}).get("holder") == role

        _wait(held, 5, "the lease", period=0.1)
        if server.state().get("stop_latched"):
            c.post("/control/heartbeat", json={})
            r = c.post("/reset", json={})
            assert r.status_code == 200, r.text
        c.post("/control/release", json={})


def _twin_ready(page) -> None:  # type: ignore[no-untyped-def]
    """Wait until the scene's WebGL canvas draws something other than a blank page."""
    frame = page.frame_locator("#twin")
    frame.locator("canvas").first.wait_for(state="visible", timeout=60_000)

    def drawn() -> bool:
        img = _pixels(page.locator("#twin").screenshot())
        return float(img.std()) > 10.0

    _wait(drawn, 60, "the 3D scene to render", period=0.5)


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _magnet_mask(img: np.ndarray) -> np.ndarray:
    """Pixels of the magnets' north (red) and south (blue) halves."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    red = (r > 150) & (g < 90) & (b < 90)
    blue = (b > 150) & (r < 90) & (g < 130)
    return red | blue


def test_login_and_the_scene_renders(login) -> None:  # type: ignore[no-untyped-def]
    page = login("clinician", "/")
    _twin_ready(page)
    assert page.locator("#user-name").inner_text().startswith("clinician")
    gl = (
        page.frame_locator("#twin")
        .locator("canvas")
        .first.evaluate("c => !!(c.getContext('webgl2') || c.getContext('webgl'))")
    )
    assert gl, "the scene's canvas has no WebGL context"
    # the grid and the GUI can paint before the magnets' meshes arrive: wait for them
    _wait(lambda: int(_magnet_mask(_pixels(page.locator("#twin").screenshot())).sum()) > 200,
          30, "the magnets drawn (> 200 red or blue pixels)", period=0.5)  # fmt: skip
    shot(page, "console")


def test_preset_preview_go_moves_the_field_and_stop_stops(server: Server, login, suite_cfg) -> None:  # type: ignore[no-untyped-def]
    _ready(server, "clinician")
    page = login("clinician", "/")
    _twin_ready(page)
    _wait(lambda: page.evaluate("window.__mns.stale === false"), 10, "fresh telemetry")
    before = _pixels(page.locator("#twin").screenshot())

    page.click("#preset-anterior-left")  # (-1, 1, 0)/sqrt(2): patient left and anterior
    want = np.array([-1.0, 1.0, 0.0]) / math.sqrt(2)
    page.click("#preview")
    _wait(lambda: page.locator("#eta").inner_text() not in ("–", ""), 30, "the plan's ETA")
    eta = float(page.locator("#eta").inner_text())
    shot(page, "console_preview")
    page.click("#go")

    def arrived() -> dict | None:
        s = server.state()
        b = s.get("field_T")
        return s if s.get("mode") == "ready" and b and _angle(b, want) < 1 * DEG else None

    s = _wait(arrived, eta + 30, "the field to reach the preset within 1 deg")
    assert _angle(s["field_T"], want) < 1 * DEG

    # the scene catches up (30 Hz feed, software WebGL): polled, not a fixed wait
    def changed() -> int:
        after = _pixels(page.locator("#twin").screenshot())
        n = int((_magnet_mask(before) != _magnet_mask(after)).sum())
        return n if n > 200 else 0

    _wait(changed, 30, "more than 200 magnet pixels changed", period=0.5)
    shot(page, "console_after_go")

    # issue 6 item 2: time from the click on a preset to the first motion in telemetry
    m = page.evaluate("window.__mns.metrics")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    latency = {
        "preset_click_to_first_motion_ms": m["firstMotionAt"] - m["presetClickAt"],
        "go_click_to_first_motion_ms": m["firstMotionAt"] - m["goClickAt"],
        "go_click_to_answer_ms": m["goAnsweredAt"] - m["goClickAt"],
        "note": "the test clicks preset, preview and Go back to back; a person adds their own time",
        # the longest silences of the page's own thread while shown, and while it held
        # the lease (where PAGE_ALIVE_LIMIT_S acts)
        "page_thread_max_gap_ms": page.evaluate("window.mnsPageAlive.maxGapMs"),
        "page_thread_max_gap_holding_lease_ms": page.evaluate("window.mnsPageAlive.maxGapHeldMs"),
    }
    (ARTIFACTS / "latency.json").write_text(json.dumps(latency, indent=2))
    print("latency", latency)

    # STOP during a move: back to anterior, then Escape
    page.click("#preset-posterior-right")
    page.click("#preview")
    _wait(lambda: page.locator("#eta").inner_text() not in ("–", ""), 30, "the second plan")
    page.click("#go")
    _wait(lambda: server.state().get("mode") == "moving", 10, "the second move to start")
    page.keyboard.press("Escape")
    s = _wait(
        lambda: (st := server.state()).get("stop_latched") and st.get("mode") == "stopped" and st,
        5,
        "standstill after STOP",
    )
    # at rest as the product defines it (configs/suite.toml safety.standstill_velocity),
    # and still so: the test may read the state a while after the transition
    rest = dict(zip(("zeta", "theta", "phi"), suite_cfg.safety.standstill_velocity, strict=True))
    speeds = {f"{m_}.{j}": s["joints"][m_][j]["velocity"] for m_ in s["joints"] for j in rest}
    moving = {k: v for k, v in speeds.items() if not abs(v) < rest[k.split(".")[1]]}
    assert not moving, json.dumps(
        {"speeds": speeds, "last_stop": s["last_stop"], "alarms": s["alarms"], "t": s["time_s"]}
    )
    _wait(lambda: page.locator("#latched-banner").is_visible(), 5, "the latched banner")
    assert page.locator("#stop").is_enabled()
    # latched: a preview may be looked at, Go waits for the reset (the server would 423)
    page.click("#preset-anterior")
    page.click("#preview")
    _wait(lambda: page.evaluate("!!window.__mns.plan"), 30, "a plan while latched")
    # the plan there and Go disabled, read together
    assert page.evaluate("!!window.__mns.plan && document.getElementById('go').disabled")
    assert "Reset first" in (page.locator("#go").get_attribute("title") or "")
    page.click("#reset")
    _wait(lambda: not server.state().get("stop_latched"), 5, "the reset")
    # the reset holds the joints where they settled: a preview from before it is dropped
    page.click("#preview")
    _wait(lambda: page.locator("#go").is_enabled(), 30, "Go enabled after the reset")
    with page.expect_response(lambda r: r.url.endswith("/api/v1/field/target")) as target:
        page.click("#go")
    assert target.value.status == 200, target.value.text()
    _wait(lambda: server.state().get("mode") == "moving", 10, "the move after the reset")
    _wait(lambda: server.state().get("mode") == "ready", 30, "the move after the reset done")


def _jog_page(server: Server, login):  # type: ignore[no-untyped-def]
    """The jog page of a service login, telemetry fresh, the left Theta chosen (the lease
    free, no STOP latched)."""
    _ready(server, "service")
    page = login("service", "/jog")
    _wait(lambda: page.evaluate("window.__mnsJog.stale === false"), 10, "fresh telemetry")
    page.select_option("#manipulator", "left")
    page.select_option("#joint", "theta")
    return page


def test_hold_to_jog_moves_and_release_stops(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    page = _jog_page(server, login)
    q0 = server.state()["joints"]["left"]["theta"]["position"]
    btn = page.locator("#jog-pos")
    btn.hover()
    page.mouse.down()
    page.wait_for_timeout(1500)
    q_held = server.state()["joints"]["left"]["theta"]["position"]
    page.mouse.up()
    assert q_held - q0 > 0.5 * DEG, f"theta moved only {(q_held - q0) / DEG:.3f} deg while held"
    # a jog lasts 200 ms unless repeated, then the joint brakes: over, and 0.4 s more, in
    # simulated time (the loop may lag wall time here: software WebGL shares the cores)
    s = _state_when(server, lambda s: s["mode"] == "ready", "the jog over")
    t_over = s["time_s"]
    s = _state_when(server, lambda s: s["time_s"] >= t_over + 0.4, "0.4 s of simulated time")
    q1, t1 = s["joints"]["left"]["theta"]["position"], s["time_s"]
    s = _state_when(server, lambda s: s["time_s"] >= t1 + 0.8, "0.8 s of simulated time")
    q2 = s["joints"]["left"]["theta"]["position"]
    assert abs(q2 - q1) < 0.05 * DEG, f"theta drifted {(q2 - q1) / DEG:.3f} deg after release"
    assert abs(s["joints"]["left"]["theta"]["velocity"]) < 1e-3
    page.wait_for_timeout(500)
    shot(page, "jog")


def test_space_stops_a_held_jog_after_the_joint_was_chosen_in_its_select(
    server: Server, login
) -> None:  # type: ignore[no-untyped-def]
    """The select used to choose the joint keeps no keys while the jog is held: Space is
    STOP (it was taken for typing into the select), and ArrowUp does not change the joint
    the page shows while another one moves (the selects are held during the jog)."""
    page = _jog_page(server, login)
    page.focus("#joint")
    page.locator("#jog-pos").hover()
    page.mouse.down()
    _wait(lambda: (server.state().get("lease") or {}).get("holder") == "service", 10, "the lease")
    assert page.locator("#joint").is_disabled()
    page.keyboard.press("ArrowUp")
    assert page.locator("#joint").input_value() == "theta"
    page.keyboard.press(" ")
    s = _state_when(server, lambda s: s.get("stop_latched"), "the STOP of Space")
    page.mouse.up()
    assert s["mode"] in ("stopping", "stopped"), s["mode"]
    _wait(lambda: not page.locator("#joint").is_disabled(), 5, "the selects back")


def test_a_held_enter_on_a_step_button_is_one_step(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """A held key's repeats are not more steps (ten 10 deg steps would be 100 deg)."""
    page = _jog_page(server, login)
    page.fill("#step-size", "0.5")
    sent: list[str] = []
    page.on(
        "request",
        lambda r: sent.append(r.post_data or "") if r.url.endswith("/api/v1/jog") else None,
    )
    page.focus("#step-pos")
    for _ in range(8):  # the first keydown, then seven with repeat set (Playwright)
        page.keyboard.down("Enter")
        page.wait_for_timeout(40)
    page.keyboard.up("Enter")
    page.locator("#jog-msg").filter(has_text="Step of 0.50").wait_for(timeout=5_000)
    page.wait_for_timeout(500)
    assert len([b for b in sent if '"delta"' in b]) == 1, sent


def test_an_admins_take_control_does_not_take_a_held_lease_over_unasked(
    server: Server, login
) -> None:  # type: ignore[no-untyped-def]
    """An admin's page asks for a takeover only when the lease is free: with a clinician
    in control, "Take control" is refused (409) and offers the explicit takeover."""
    _ready(server, "clinician")
    page = login("admin", "/")
    _wait(lambda: page.evaluate("window.__mns.stale === false"), 20, "fresh telemetry")
    with _heartbeats(server, "clinician"):
        with server.api("clinician") as c:
            c.post("/control/acquire", json={}).raise_for_status()
        _wait(
            lambda: (server.state().get("lease") or {}).get("holder") == "clinician",
            5,
            "the clinician's lease",
        )
        _wait(
            lambda: page.evaluate("(window.__mns.state?.lease?.holder) === 'clinician'"),
            5,
            "the page's state naming the holder",
        )
        page.click("#lease-take")
        page.locator("#lease-takeover").wait_for(state="visible", timeout=5_000)
        assert (server.state().get("lease") or {}).get("holder") == "clinician"
    with server.api("clinician") as c:
        c.post("/control/release", json={})


def test_a_step_size_out_of_bounds_is_said_and_sent_nowhere(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """A step jog moves without a hand on the button: 250 typed for 2.5, an empty field
    or a negative size is said beside it and no jog is sent; a good one is sent."""
    page = _jog_page(server, login)
    sent: list[str] = []
    page.on("request", lambda r: sent.append(r.url) if r.url.endswith("/api/v1/jog") else None)
    for bad in ("250", "", "-1", "0", "0.05"):
        page.fill("#step-size", bad)
        page.click("#step-pos")
        # each try's own words (the message names what was typed)
        page.locator("#jog-msg").filter(has_text=f'(got "{bad}")').wait_for(timeout=5_000)
        assert "from 0.1 to 10 °" in page.locator("#jog-msg").inner_text(), bad
    page.wait_for_timeout(300)
    assert sent == [], sent
    page.fill("#step-size", "0.5")
    with page.expect_response(lambda r: r.url.endswith("/api/v1/jog")) as res:
        page.click("#step-pos")
    assert res.value.status == 200
    page.locator("#jog-msg").filter(has_text="Step of 0.50").wait_for(timeout=5_000)


def test_another_login_of_the_holder_says_so_and_can_take_over(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """The lease is bound to the login: a console page of the holder's own account (a
    second login) learns from its refused heartbeat that it is not in control, says so,
    offers the takeover, and takes the lease over to its own login."""
    _ready(server, "clinician")
    # the page first: its login and first scene render take both cores for a moment, and
    # the script's lease lapsed under them (its heartbeats answered later than 0.5 s) in
    # two runs of six on a slow day, so the page then saw a free lease
    page = login("clinician", "/")
    _twin_ready(page)
    with server.api("clinician") as c, _heartbeats(server, "clinician"):
        c.post("/control/acquire", json={}).raise_for_status()
        status = page.locator("#lease-status")
        _wait(lambda: "another login" in status.inner_text(), 10, "the page to see another login")
        page.locator("#lease-takeover").wait_for(state="visible", timeout=5_000)
        assert "Another login of yours is in control" in page.locator("#lease-msg").inner_text()
        page.click("#lease-takeover")
        _wait(lambda: status.inner_text() == "Control: you", 10, "the takeover")
        time.sleep(1.0)  # the page's own heartbeats keep it; the script's now count for nothing
        assert c.post("/control/heartbeat", json={}).status_code == 409
    assert (server.state().get("lease") or {}).get("holder") == "clinician"
    page.click("#lease-release")
    _wait(lambda: server.state().get("lease") is None, 5, "the page to release")


def test_a_frozen_console_page_loses_its_lease(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """The heartbeats come from a Web Worker, which keeps time while the page's thread is
    frozen (its STOP button and keys dead): the worker stops them once the visible page
    has been silent for page_alive_limit_s (3 s), and the lease lapses."""
    _ready(server, "clinician")
    page = login("clinician", "/")
    _wait(lambda: page.evaluate("window.__mns.stale === false"), 10, "fresh telemetry")
    page.click("#lease-take")
    _wait(lambda: page.locator("#lease-status").inner_text() == "Control: you", 10, "the lease")
    time.sleep(1.5)  # three heartbeat timeouts: the page's worker keeps it
    assert (server.state().get("lease") or {}).get("holder") == "clinician"
    # 6 s frozen: the 3 s limit, a heartbeat period and the 0.5 s lease (in simulated
    # time, which may lag a loaded machine's wall time), with room; once the page runs
    # again its worker would renew a lease that had not lapsed yet
    page.evaluate("() => { const t = performance.now(); while (performance.now() - t < 6000) {} }")
    s = _wait(lambda: (st := server.state()).get("lease") is None and st, 5, "the lease to lapse")
    assert any("lease of clinician lost" in a for a in s["alarms"]), s["alarms"]
    assert page.locator("#stop").is_enabled()  # and the page runs again
    # and says why control went, once (the refused heartbeats after it do not hide it)
    msg = page.locator("#lease-msg")
    msg.filter(has_text="did not respond for more than 3 s").wait_for(timeout=5_000)
    time.sleep(1.0)
    assert "Control given up at" in msg.inner_text() and "controlled stop" in msg.inner_text()


_HIDE = """hidden => {
  Object.defineProperty(document, "hidden", { configurable: true, get: () => hidden });
  Object.defineProperty(document, "visibilityState", { configurable: true,
    get: () => (hidden ? "hidden" : "visible") });
  document.dispatchEvent(new Event("visibilitychange"));
}"""


def test_a_console_hidden_too_long_loses_its_lease_and_says_why(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """A hidden console keeps its lease for hidden_heartbeat_limit_s (60 s; here the
    page's config says 2 s, so the test takes seconds), then its worker stops the
    heartbeats, the lease lapses, and the page says why once it is shown again.  Hidden
    for less, nothing is lost.  Headless Chromium never hides a page by itself: the test
    says it is hidden the way the browser would (document.hidden and its event)."""
    limit_s = 2.0

    def short_limit(route) -> None:  # type: ignore[no-untyped-def]
        r = route.fetch()
        body = r.json()
        body["hidden_heartbeat_limit_s"] = limit_s
        route.fulfill(response=r, json=body)

    _ready(server, "clinician")
    page = login("clinician", "/jog")  # any page: then the console, its config shortened
    page.route("**/api/v1/ui/config", short_limit)
    page.goto(server.base + "/")
    _wait(lambda: page.evaluate("window.__mns.stale === false"), 10, "fresh telemetry")
    assert page.locator("#hidden-limit").inner_text() == "2"  # the page says its limit
    page.click("#lease-take")
    _wait(lambda: page.locator("#lease-status").inner_text() == "Control: you", 10, "the lease")
    # hidden for half the limit: the worker's heartbeats keep the lease
    page.evaluate(_HIDE, True)
    time.sleep(limit_s / 2)
    page.evaluate(_HIDE, False)
    time.sleep(1.0)
    assert (server.state().get("lease") or {}).get("holder") == "clinician"
    assert "Control given up" not in page.locator("#lease-msg").inner_text()
    # hidden past the limit: the heartbeats stop and the lease lapses while hidden
    t0 = time.monotonic()
    page.evaluate(_HIDE, True)
    s = _wait(lambda: (st := server.state()).get("lease") is None and st, limit_s + 5, "a lapse")
    assert time.monotonic() - t0 > limit_s  # not before the limit
    assert any("lease of clinician lost" in a for a in s["alarms"]), s["alarms"]
    page.evaluate(_HIDE, False)
    msg = page.locator("#lease-msg")
    msg.filter(has_text="was hidden for more than 2 s").wait_for(timeout=5_000)
    assert "Control given up at" in msg.inner_text() and "Take control again" in msg.inner_text()
    # and shown again, it claims nothing: the lease stays free
    time.sleep(1.0)
    assert server.state().get("lease") is None
    assert page.locator("#lease-status").inner_text() != "Control: you"


def _beats(page) -> dict:  # type: ignore[no-untyped-def]
    """The page's heartbeats answered so far, by way: {"ws": n, "http": n, ...}."""
    return dict(page.evaluate("() => ({...(window.mnsHeartbeats || {})})"))


def test_the_console_heartbeats_over_its_socket_and_over_http_while_it_is_down(  # type: ignore[no-untyped-def]
    server: Server, login
) -> None:
    """The console's Web Worker sends the lease's heartbeats over the telemetry socket
    once the socket has answered one: then none goes over HTTP for the socket's want
    (down or unconfirmed; one goes for a socket answer later than a period, "late").
    When the server drops the socket they go over HTTP at once and back over the new
    socket once it answers; when the socket stays open but answers nothing, over HTTP
    from the next period.  The same lease throughout: nothing stops."""
    _ready(server, "clinician")
    page = login("clinician", "/")
    _wait(lambda: page.evaluate("window.__mns.stale === false"), 10, "fresh telemetry")
    page.click("#lease-take")
    _wait(lambda: page.locator("#lease-status").inner_text() == "Control: you", 10, "the lease")
    _wait(lambda: _beats(page).get("ws", 0) >= 3, 10, "heartbeats over the socket")
    acquired = (server.state().get("lease") or {}).get("acquired_s")
    ages: list[float] = []

    def steady(what: str) -> dict:
        """1.5 s (three lease timeouts) on a socket that answers: no HTTP heartbeat for
        want of the socket."""
        a = _beats(page)
        time.sleep(1.5)
        b = _beats(page)
        for why in ("down", "unconfirmed"):
            assert b.get(f"http_{why}", 0) == a.get(f"http_{why}", 0), (what, a, b)
        assert b.get("http", 0) - a.get("http", 0) == b.get("http_late", 0) - a.get(
            "http_late", 0
        ), (what, a, b)
        assert b["ws"] - a["ws"] >= 4, (what, a, b)
        return b

    def until(pred, timeout: float, what: str):  # type: ignore[no-untyped-def]
        def check():  # type: ignore[no-untyped-def]
            lease = server.state().get("lease") or {}
            ages.append(float(lease.get("heartbeat_age_s", math.inf)))
            return pred()

        return _wait(check, timeout, what)

    first = steady("the first socket")
    with server.api("service") as c:
        r = c.post("/control/fault-injection", json={"fault": "drop_telemetry"})
    assert r.status_code == 200 and r.json()["sockets"] >= 1, r.text
    t0 = time.monotonic()
    fell = until(
        lambda: (b := _beats(page)).get("http_down", 0) > first.get("http_down", 0) and b,
        5,
        "heartbeats over HTTP for the dropped socket",
    )
    fallback_s = time.monotonic() - t0
    # the old socket has closed: the worker reconnects after 0.5 s and the new socket
    # carries them again
    until(lambda: _beats(page)["ws"] > fell["ws"] + 3, 10, "beats on the new socket")
    back_s = time.monotonic() - t0
    second = steady("the new socket")
    with server.api("service") as c:
        r = c.post(
            "/control/fault-injection", json={"fault": "mute_socket_heartbeats", "seconds": 1.5}
        )
    assert r.status_code == 200, r.text
    t1 = time.monotonic()

    def over_http(b: dict) -> int:
        return int(b.get("http_late", 0) + b.get("http_unconfirmed", 0))

    until(lambda: over_http(_beats(page)) > over_http(second), 5, "a heartbeat over HTTP")
    first_late_s = time.monotonic() - t1
    until(
        lambda: over_http(_beats(page)) >= over_http(second) + 4,
        5,
        "heartbeats over HTTP for the silent socket",
    )
    late_s = time.monotonic() - t1
    until(lambda: time.monotonic() - t1 > 1.6, 5, "the socket's silence to end")
    # the socket answers again (its heartbeat unanswered for 1 s was given up, so it must
    # answer one to be confirmed again)
    muted = _beats(page)
    until(lambda: _beats(page)["ws"] > muted["ws"] + 1, 5, "the socket to answer again")
    last = steady("the socket answering again")
    lease = server.state().get("lease") or {}
    gap = float(lease.get("heartbeat_gap_max_s", math.inf))
    print(
        f"socket dropped: first HTTP heartbeat answered {fallback_s:.3f} s after the drop, "
        f"back on a socket {back_s:.3f} s after; socket silent 1.5 s: the first heartbeat "
        f"over HTTP answered {first_late_s:.3f} s after the fault's answer, the fourth "
        f"{late_s:.3f} s after; lease's heartbeat age at most {max(ages):.3f} s "
        f"(simulated; {len(ages)} polls), its longest gap between two heartbeats "
        f"{gap:.3f} s; heartbeats {last}"
    )
    # the supervisor's own record: the lease never came within its timeout of lapsing
    assert lease["heartbeat_gap_max_s"] < lease["timeout_s"], lease
    # the same lease throughout: one lost and taken again would have a later acquired_s
    assert lease.get("holder") == "clinician" and lease.get("acquired_s") == acquired, lease
    assert max(ages) < 0.5, ages
    assert not last.get("http_refused") and not last.get("ws_refused"), last
    page.click("#lease-release")
    _wait(lambda: server.state().get("lease") is None, 5, "the page to release")


def _scene_frame(page, new: bool = False):  # type: ignore[no-untyped-def]
    """The scene's frame (with ``new``: only once its document is not the marked old one)."""
    for f in page.frames:
        if "/viser/" not in f.url:
            continue
        if not new:
            return f
        with contextlib.suppress(Exception):  # a document being replaced does not answer
            if f.evaluate("() => document.readyState !== 'loading' && !window.__oldScene"):
                return f
    if not new:
        raise AssertionError(f"no scene frame in {[f.url for f in page.frames]}")
    return None


def test_a_scene_reload_does_not_freeze_the_console(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """The scene is framed from an origin of its own (app/scene_origin.py), so its work
    runs outside the console page's thread: reloading it while the page holds the lease
    (viser rebuilds the whole scene, as after a reconnect) keeps the page's thread
    answering and the lease held.  Framed from the console's origin, one reload froze
    the page's thread 6.0 s here and the lease lapsed."""
    _ready(server, "clinician")
    page = login("clinician", "/")
    _twin_ready(page)
    console_port = int(server.base.rsplit(":", 1)[1])
    scene_port = page.evaluate("() => Number(new URL(document.getElementById('twin').src).port)")
    assert scene_port and scene_port != console_port, _scene_frame(page).url
    page.click("#lease-take")
    _wait(lambda: page.locator("#lease-status").inner_text() == "Control: you", 10, "the lease")
    lease = server.state()["lease"]
    reloads = []
    for _ in range(2):
        t0 = time.monotonic()
        _scene_frame(page).evaluate("() => { window.__oldScene = true; }")
        page.evaluate("() => { const f = document.getElementById('twin'); f.src = f.src; }")
        # the new document, not the old canvas, is the one awaited (viser rewrites the
        # frame's address, so a marker in the old document tells them apart)
        _wait(lambda: _scene_frame(page, new=True), 30, "the scene's new document")
        _twin_ready(page)
        reloads.append(time.monotonic() - t0)
        # the same lease all along (one that lapsed and was taken again starts anew)
        s = server.state()
        now = s.get("lease") or {}
        assert (now.get("holder"), now.get("acquired_s")) == ("clinician", lease["acquired_s"]), (
            now,
            s["alarms"],
        )
    gap_ms = page.evaluate("window.mnsPageAlive.maxGapHeldMs")
    # the frame's own thread held for 2 s: the page's timers go on
    page.evaluate(
        """() => { window.__gaps = []; let last = performance.now();
        window.__gapTimer = setInterval(() => { const n = performance.now();
          window.__gaps.push(n - last); last = n; }, 50); }"""
    )
    _scene_frame(page).evaluate(
        "() => { const t = performance.now(); while (performance.now() - t < 2000) {} }"
    )
    busy_gap_ms = page.evaluate(
        "() => { clearInterval(window.__gapTimer); return Math.max(...window.__gaps); }"
    )
    with server.api("observer") as c:
        limit_ms = 1000 * c.get("/ui/config").json()["page_alive_limit_s"]
    figures = {
        "scene_reload_s": [round(x, 2) for x in reloads],
        "page_thread_max_gap_holding_lease_ms": gap_ms,
        "page_timer_max_gap_while_the_frame_is_busy_2s_ms": busy_gap_ms,
        "page_alive_limit_ms": limit_ms,
    }
    (ARTIFACTS / "scene_reload.json").write_text(json.dumps(figures, indent=2))
    print("scene reload", figures)
    # the page's thread went on through both reloads, well inside the frozen-page limit
    assert gap_ms < limit_ms / 2, figures
    assert busy_gap_ms < 1000, figures  # a same-origin frame holds them the whole 2 s
    page.click("#lease-release")


def test_clinician_cannot_use_the_jog_controls(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    page = login("clinician", "/jog")
    page.locator("#role-note").wait_for(state="visible", timeout=10_000)
    for sel in ("#jog-pos", "#jog-neg", "#step-pos", "#exp-run", "#id-run"):
        assert page.locator(sel).is_disabled(), sel
    assert page.locator("#stop").is_enabled()
    with server.api("clinician") as c:
        r = c.post("/jog", json={"manipulator": "left", "joint": "phi", "velocity": 0.01})
    assert r.status_code == 403


def test_a_page_whose_login_ends_says_so_and_still_stops(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """An admin's password reset ends every login of the user: the telemetry socket of
    the user's open page closes with ``login_ended``, the page says so and offers a new
    login, and its STOP is still accepted (docs/reliability.md "Logins that end")."""
    page = login("observer", "/")
    _twin_ready(page)
    with server.api("admin") as c:  # the same password again: a new login generation
        r = c.put("/users/observer/password", json={"password": server.passwords["observer"]})
        assert r.status_code == 204, r.text
    with server._tokens_lock:
        server._tokens.pop("observer", None)  # the harness's own login of it ended too
    box = page.locator("#login-ended")
    box.wait_for(state="visible", timeout=10_000)
    assert "password was changed" in box.inner_text()
    assert page.locator("#login-again").get_attribute("href") == "/login?next=%2F"
    assert page.locator("#stop").is_enabled()
    with page.expect_response(lambda r: r.url.endswith("/api/v1/stop")) as stop:
        page.click("#stop")
    assert stop.value.status == 200
    _state_when(server, lambda s: bool(s.get("stop_latched")), "the latched stop")
    _ready(server, "clinician")


def test_a_login_near_its_end_says_so_and_is_renewed_in_place(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """A session ends after 8 h (MNS_SESSION_EXPIRE_S), mid-procedure perhaps: a quarter
    of an hour before (/ui/config login_warning_s) the page says when, and what then
    happens, and takes the password to go on.  The renewal is the same login (the lease
    stays held, its heartbeats are not refused) and the telemetry moves to the new cookie
    without going stale.  The page is told that its login ends in 10 min (GET /auth/me
    answers so until the renewal): the server's part, expires_in, is in tests/app."""
    page = login("service", "/jog")
    told: list[int] = []
    ends_soon = [True]

    def soon(route) -> None:  # type: ignore[no-untyped-def]
        r = route.fetch()
        body = r.json()
        told.append(body["expires_in"])
        if ends_soon[0]:
            body["expires_in"] = 600 - 1 * (len(told) - 1)
        route.fulfill(response=r, json=body)

    page.context.route("**/api/v1/auth/me", soon)
    page.reload()
    page.locator("#mode").filter(has_text="–").wait_for(state="detached", timeout=20_000)
    other = page.context.new_page()  # a second tab of the same browser: the same cookie
    other.goto(server.base + "/jog")
    other.locator("#login-ending").wait_for(state="visible", timeout=20_000)
    page.click("#lease-take")
    _wait(lambda: (server.state().get("lease") or {}).get("holder") == "service", 5, "the lease")
    box = page.locator("#login-ending")
    box.wait_for(state="visible", timeout=5_000)
    words = box.inner_text()
    assert "ends in 9 min" in words or "ends in 10 min" in words, words
    assert "controlled stop" in words
    shot(page, "jog_login_ending")
    page.fill("#login-renew-password", "not-the-password")
    page.click("#login-renew button[type=submit]")
    page.locator("#login-renew-msg").filter(has_text="Wrong password").wait_for(timeout=10_000)
    assert box.is_visible()
    opened = page.evaluate("window.mnsSockets.open")
    ends_soon[0] = False
    page.fill("#login-renew-password", server.passwords["service"])
    page.click("#login-renew button[type=submit]")
    box.wait_for(state="hidden", timeout=10_000)
    _wait(lambda: page.evaluate("window.mnsSockets.open") > opened, 5, "a socket on the new cookie")
    # the other tab is told at once, not at its next question to the server (a minute)
    other.locator("#login-ending").wait_for(state="hidden", timeout=3_000)
    other.close()
    refused = {k: v for k, v in _beats(page).items() if "refused" in k}
    time.sleep(1.5)  # heartbeats over the new socket, the lease still this login's
    assert (server.state().get("lease") or {}).get("holder") == "service"
    assert {k: v for k, v in _beats(page).items() if "refused" in k} == refused
    assert page.locator("#stale-banner").is_hidden()
    assert page.locator("#login-ended").is_hidden()
    assert page.evaluate("window.mnsSockets.closed || 0") == 0  # replaced, never lost
    assert told and told[0] > 8 * 3600 - 120  # the real session had nearly 8 h
    page.click("#lease-release")


_RELOGIN = """async (password) => {
  const m = document.cookie.match(/(?:^|; )mns_csrf=([^;]*)/);
  const csrf = decodeURIComponent((m || [])[1] || "");
  const out = await fetch("/api/v1/auth/logout",
    { method: "POST", headers: { "X-CSRF-Token": csrf } });
  const back = await fetch("/api/v1/auth/login", { method: "POST",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ username: "service", password }) });
  return [out.status, back.status, (await back.json()).continued];
}"""


def test_a_newer_login_in_the_cookie_is_not_taken_for_this_pages(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """Another tab of the browser logs out and in again at once: the page's own login
    ended (its socket closes so), and the cookie holds a newer login of the same user
    by the time the page asks /auth/me.  By name alone that was taken for a renewal
    (the page went on, silently, on the newer login); by /auth/me's ``login`` it is
    this page's login ended, said so, and the page claims no lease."""
    _ready(server, "service")
    page = login("service", "/jog")
    page.locator("#mode").filter(has_text="–").wait_for(state="detached", timeout=20_000)
    page.click("#lease-take")
    _wait(lambda: (server.state().get("lease") or {}).get("holder") == "service", 5, "the lease")
    other = page.context.new_page()  # a second tab: the same cookie
    other.goto(server.base + "/jog")
    out, back, continued = other.evaluate(_RELOGIN, server.passwords["service"])
    assert (out, back, continued) == (204, 200, False)  # a new login, not the old one
    ended = page.locator("#login-ended")
    ended.wait_for(state="visible", timeout=10_000)
    assert "logged out" in ended.inner_text(), ended.inner_text()
    _wait(lambda: page.locator("#lease-take").is_disabled(), 5, "the lease controls disabled")
    # the logout freed the lease, and this page does not take it back
    _wait(lambda: server.state().get("lease") is None, 5, "the lease freed")
    time.sleep(1.0)
    assert server.state().get("lease") is None
    other.close()


def test_a_stop_says_whether_it_was_accepted_and_retries(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """Review: a STOP said nothing until its answer came (the server may wait 30 s on a
    silent live loop), a failed one was said once in a line the next render overwrote.
    Now: "STOP sent" at once beside the button, each try bounded, sent again on a failure
    that may pass, "STOP NOT CONFIRMED" with what to do when none got through; Space is
    STOP on the jog page too, as on the console.  The STOP goes over the telemetry socket
    as well: with POST /stop refused it is accepted that way; only when the socket does
    not answer either is it not confirmed."""
    page = login("service", "/jog")
    page.locator("#mode").filter(has_text="–").wait_for(state="detached", timeout=20_000)
    _wait(lambda: page.evaluate("window.mnsSockets.open >= 1"), 10, "the telemetry socket")
    tries: list[str] = []

    def refuse(route) -> None:  # type: ignore[no-untyped-def]
        tries.append(route.request.url)
        route.abort("connectionreset")

    page.route("**/api/v1/stop", refuse)
    page.click("#stop")
    msg = page.locator("#stop-msg")
    msg.filter(has_text="over the telemetry socket").wait_for(timeout=10_000)
    assert "STOP accepted" in msg.inner_text(), msg.inner_text()
    _state_when(server, lambda s: bool(s.get("stop_latched")), "the socket's latched stop")
    # the POSTs fail at once here, so all three may have failed before the socket's
    # answer came (the page then waits for it): only that the socket's way confirmed it
    assert 1 <= len(tries) <= 3, tries
    _ready(server, "service")
    tries.clear()

    def mute(seconds: float) -> None:  # the socket stays open and answers nothing
        with server.api("admin") as c:
            body = {"fault": "mute_socket_heartbeats", "seconds": seconds}
            assert c.post("/control/fault-injection", json=body).status_code == 200

    mute(5.0)  # the socket's STOP waits 3 s (STOP_TRY_MS), the three POSTs fail at once
    try:
        page.click("#stop")
        page.locator("#stop-msg.stop-failed").wait_for(timeout=20_000)  # (has_text ignores case)
    finally:
        mute(0.001)
    assert "STOP NOT CONFIRMED" in msg.inner_text() and "emergency stop" in msg.inner_text()
    assert len(tries) == 3, tries  # STOP_TRIES
    assert not server.state().get("stop_latched")
    page.unroute("**/api/v1/stop")
    page.evaluate("document.activeElement && document.activeElement.blur()")  # no field
    with page.expect_response(lambda r: r.url.endswith("/api/v1/stop")) as stop:
        page.keyboard.press(" ")
    assert stop.value.status == 200
    msg.filter(has_text="STOP accepted").wait_for(timeout=10_000)
    _state_when(server, lambda s: bool(s.get("stop_latched")), "the latched stop")
    # the jog page lists the alarms in words, as the console does
    page.locator("#alarms li").filter(has_text="STOP by service").wait_for(timeout=5_000)
    _ready(server, "service")


def test_a_user_changes_their_password_on_the_password_page(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """The console's "password" link: the new password twice, the current one checked;
    every login of the user ends (the old password and the page's session are refused),
    and the login page says why."""
    page = login("observer", "/")
    page.click("#password-link")
    page.wait_for_url(server.base + "/password")
    old, new = server.passwords["observer"], f"a-new-long-password-{time.time():.0f}"
    changed = False
    try:
        _wait(lambda: page.locator("#password-submit").is_enabled(), 10, "the login known")
        page.fill("#old-password", old)
        page.fill("#new-password", new)
        page.fill("#new-password-2", new + "x")
        page.click("#password-submit")
        assert "differ" in page.locator("#password-msg").inner_text()
        page.fill("#old-password", "wrong-" + old)
        page.fill("#new-password-2", new)
        page.click("#password-submit")
        _wait(lambda: "wrong" in page.locator("#password-msg").inner_text(), 10, "the refusal")
        assert page.url == server.base + "/password"  # no passwords in any URL
        page.fill("#old-password", old)
        page.click("#password-submit")
        page.wait_for_url(server.base + "/login?changed=1", timeout=10_000)
        changed = True
        assert "log in with the new one" in page.locator("#login-msg").inner_text()
        r = httpx.post(
            server.base + "/api/v1/auth/token", data={"username": "observer", "password": old}
        )
        assert r.status_code == 401
        page.goto(server.base + "/")  # the page's session ended with the change
        page.wait_for_url(server.base + "/login?next=%2F", timeout=10_000)
    finally:
        with server._tokens_lock:
            server._tokens.pop("observer", None)  # the harness's login of it ended too
        if changed:  # the harness's password again, whatever failed above
            r = httpx.post(
                server.base + "/api/v1/auth/token", data={"username": "observer", "password": new}
            )
            back = httpx.post(
                server.base + "/api/v1/auth/password",
                json={"old_password": new, "new_password": old},
                headers={"Authorization": "Bearer " + r.json()["access_token"]},
            )
            assert back.status_code == 204, back.text


def test_stale_telemetry_disables_motion_but_not_stop(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    page = login("clinician", "/")
    _twin_ready(page)  # past the scene's first load, which takes the 2 cores for seconds
    # one evaluation for both, so a long software-WebGL frame between them cannot interleave
    fresh = "window.__mns.stale === false"
    fresh += " && document.getElementById('stale-banner').classList.contains('hidden')"
    _wait(lambda: page.evaluate(fresh), 20, "fresh telemetry with the banner hidden")
    pid = server.worker_pid()
    os.kill(pid, signal.SIGSTOP)
    try:
        try:
            page.locator("#stale-banner").wait_for(state="visible", timeout=10_000)
        except Exception as exc:
            raise AssertionError(f"no stale banner: {_stale_diagnosis(page, server, pid)}") from exc
        assert page.locator("#preview").is_disabled()
        assert page.locator("#go").is_disabled()
        assert page.locator("#stop").is_enabled()
        shot(page, "console_stale")
    finally:
        os.kill(pid, signal.SIGCONT)
    page.locator("#stale-banner").wait_for(state="hidden", timeout=10_000)


def _stale_diagnosis(page, server: Server, pid: int) -> str:  # type: ignore[no-untyped-def]
    """What the page and the server saw, for a failure of the stale-banner test."""
    try:
        status = Path(f"/proc/{pid}/status").read_text().splitlines()
        proc = next((ln for ln in status if ln.startswith("State:")), "?")
    except OSError as exc:
        proc = f"gone ({exc})"
    try:
        pg = page.evaluate(
            "() => ({stale: window.__mns.stale, age_ms: window.__mns.fresh.ageMs(),"
            " time_s: window.__mns.state && window.__mns.state.time_s,"
            " mode: window.__mns.state && window.__mns.state.mode,"
            " published: window.__mns.state && window.__mns.state.published_unix_s,"
            " now_s: Date.now() / 1000})"
        )
    except Exception as exc:  # noqa: BLE001 - a diagnosis, not a check
        pg = f"page did not answer: {exc}"
    try:
        st = server.state()
        srv = {k: st.get(k) for k in ("time_s", "mode", "alarms", "live_loop")}
    except Exception as exc:  # noqa: BLE001
        srv = f"no state: {exc}"
    children = subprocess.run(
        ["ps", "-o", "pid=,stat=,args=", "--ppid", str(server.proc.pid)],
        capture_output=True, text=True, check=False,
    ).stdout  # fmt: skip
    log = (server.data_dir / "server.log").read_text()[-1500:]
    return f"worker {pid} {proc}; page {pg}; server {srv}; children:\n{children}\nlog:\n{log}"


def test_freshness_counts_the_data_age_not_the_arrival(login) -> None:  # type: ignore[no-untyped-def]
    """Telemetry that queued behind a busy page, or a loop re-sending its last state, is not
    fresh: the age comes from the server's publish stamp (clock offset removed) and from the
    Web Worker's receive time, whichever is older."""
    page = login("observer", "/")
    r = page.evaluate(
        """async () => {
        const { freshness } = await import('/static/js/api.js');
        const f = freshness();
        const offset = 3600;  // a server clock one hour ahead of this browser's
        const pub = (ageS) => Date.now() / 1000 + offset - ageS;
        const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
        const out = {};
        out.none = f.ageMs();
        f.update({ time_s: 1.0, published_unix_s: pub(0) });
        out.first = f.ageMs();
        await sleep(300);
        f.update({ time_s: 1.3, published_unix_s: pub(0.3) });   // a backlog: 300 ms old
        out.backlog = f.ageMs();
        f.update({ time_s: 1.3, published_unix_s: pub(0) });     // paused: time_s repeated
        out.repeated = f.ageMs();
        f.update({ time_s: 1.6, published_unix_s: pub(0) });     // fresh again
        out.fresh = f.ageMs();
        // a steady queue behind the page: stamped fresh (the offset window has only such
        // states), but the Web Worker took it off the socket 400 ms ago
        const g = freshness();
        g.update({ time_s: 2.0, published_unix_s: pub(0) }, Date.now() - 400);
        out.queued = g.ageMs();
        g.update({ time_s: 2.1, published_unix_s: pub(0) }, Date.now());
        out.unqueued = g.ageMs();
        return out;
    }"""
    )
    assert r["none"] == float("inf")  # nothing received yet
    assert r["first"] < 50
    assert r["backlog"] > 250, r  # the backlog did not make it fresh
    assert r["repeated"] > 250, r  # nor did a state whose simulated time stood still
    assert r["fresh"] < 50, r
    assert 400 <= r["queued"] < 450, r  # measured on the browser's own clock, no offset
    assert r["unqueued"] < 50, r


def test_a_server_clock_stepped_back_is_not_hours_of_stale_telemetry(login) -> None:  # type: ignore[no-untyped-def]
    """The server's clock stepped back 1 s: every state's stamp is 1 s older, and the
    offset's minimum may only rise at 100 ppm (2 h for that second); a round trip to
    GET /health (its server_unix_s) bounds the offset from below and lifts it at once,
    and never past the truth (a late state stays late)."""
    page = login("observer", "/")
    r = page.evaluate(
        """async () => {
        const { freshness } = await import('/static/js/api.js');
        const f = freshness();
        let offset = 0;  // the server's clock minus this browser's, s
        const pub = (ageS) => Date.now() / 1000 + offset - ageS;
        const out = {};
        f.update({ time_s: 1.0, published_unix_s: pub(0) });
        out.before = f.ageMs();
        const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
        offset = -1.0;  // the server's clock steps back 1 s: fresh states, old stamps
        let t = 1.0;
        for (let i = 0; i < 8; i++) {
            await sleep(50); t += 0.05; f.update({ time_s: t, published_unix_s: pub(0) });
        }
        out.stepped = f.ageMs();
        // a round trip: sent at b1, answered with the server's clock (no latency here)
        const b1 = f.clock();
        f.bound(b1 - 1000 * (Date.now() / 1000 + offset));
        t += 0.05; f.update({ time_s: t, published_unix_s: pub(0) });
        out.bounded = f.ageMs();
        await sleep(150);
        t += 0.05; f.update({ time_s: t, published_unix_s: pub(0.4) });  // a late one stays late
        out.late = f.ageMs();
        // and the page's own probe reads the server's clock
        const h = await (await fetch('/api/v1/health')).json();
        out.server = h.server_unix_s - Date.now() / 1000;
        return out;
    }"""
    )
    assert r["before"] < 50, r
    assert r["stepped"] > 350, r  # the step alone: stale from the step on, as before
    assert r["bounded"] < 50, r
    assert r["late"] >= 140, r
    assert abs(r["server"]) < 5, r  # the server's wall clock (the states' stamp clock)
    # and the page probes it by itself, every CLOCK_PROBE_MS (2 s)
    probe = page.wait_for_event(
        "request", predicate=lambda q: q.url.endswith("/api/v1/health"), timeout=5_000
    )
    assert probe.method == "GET"


def _az_el(az_deg: float, el_deg: float) -> list[float]:
    """The console's direction of an azimuth and elevation (console.js fromAngles)."""
    a, e = math.radians(az_deg), math.radians(el_deg)
    return [-math.cos(e) * math.sin(a), math.cos(e) * math.cos(a), math.sin(e)]


def test_a_saved_vector_is_recalled_and_one_of_the_same_name_replaced_only_when_asked_twice(
    server: Server, login
) -> None:  # type: ignore[no-untyped-def]
    """Saved vectors (issue 6): store one by name, recall it (the choice and strength
    come back); a name that exists, another clinician's too, is replaced only when Save
    is pressed again after the page asked."""
    name = "test-vector-" + str(int(time.time() * 1000) % 100000)
    page = login("clinician", "/")
    _wait(lambda: page.evaluate("window.__mns.stale === false"), 20, "fresh telemetry")
    page.fill("#azimuth", "30")
    page.fill("#elevation", "20")
    page.dispatch_event("#elevation", "change")
    page.fill("#vector-name", name)
    page.click("#vector-save")
    page.locator("#vector-msg").filter(has_text=f'Saved "{name}"').wait_for(timeout=5_000)
    with server.api("clinician") as c:
        saved = {v["name"]: v for v in c.get("/vectors").json()}
    assert name in saved
    assert _angle(saved[name]["direction"], _az_el(30, 20)) < math.radians(0.6)
    # the same name again: asked, not replaced
    page.fill("#azimuth", "-60")
    page.dispatch_event("#azimuth", "change")
    page.fill("#vector-name", name)
    page.click("#vector-save")
    page.locator("#vector-msg").filter(has_text="press Save again to replace it").wait_for(
        timeout=5_000
    )
    with server.api("clinician") as c:
        again = {v["name"]: v for v in c.get("/vectors").json()}
    assert again[name]["direction"] == saved[name]["direction"]
    page.click("#vector-save")
    page.locator("#vector-msg").filter(has_text=f'Saved "{name}"').wait_for(timeout=5_000)
    with server.api("clinician") as c:
        replaced = {v["name"]: v for v in c.get("/vectors").json()}
    assert _angle(replaced[name]["direction"], _az_el(-60, 20)) < math.radians(0.6)
    # recall: the choice comes back
    page.fill("#azimuth", "90")
    page.dispatch_event("#azimuth", "change")
    page.select_option(
        "#vector-list", label=page.locator("#vector-list option", has_text=name).inner_text()
    )
    page.click("#vector-recall")
    _wait(lambda: abs(float(page.input_value("#azimuth")) - (-60)) < 0.6, 5, "the recalled azimuth")
    with server.api("clinician") as c:
        c.delete(f"/vectors/{name}")


def test_a_keyboard_nudge_is_one_degree_from_where_the_choice_points(login) -> None:  # type: ignore[no-untyped-def]
    """Arrow keys nudge the chosen direction by 1 deg in azimuth or elevation, from the
    choice itself (a gizmo's or a saved vector's is not a whole degree): the first
    nudge used to snap to the rounded fields, 0.7 deg off in both."""
    page = login("clinician", "/")
    _wait(lambda: page.evaluate("window.__mns.stale === false"), 20, "fresh telemetry")
    page.evaluate("(d) => { window.__mns.chosen = d; }", _az_el(30.4, 10.3))
    page.locator("body").focus()
    page.keyboard.press("ArrowRight")
    got = page.evaluate("window.__mns.chosen")
    assert _angle(got, _az_el(31.4, 10.3)) < math.radians(0.01), got
    page.keyboard.press("ArrowUp")
    got = page.evaluate("window.__mns.chosen")
    assert _angle(got, _az_el(31.4, 11.3)) < math.radians(0.01), got


def test_a_dead_ended_turn_offers_a_direction_to_aim_at(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """A turn that dead-ends part way: the console says so, offers the direction it
    reaches, and one click on "Aim there" makes it the target, which then plans.  The
    server's twin stands wherever the earlier tests left it, so the test first moves the
    field to A (tests/twin/test_fieldpath.py's DEAD_END start) and then asks the server
    for plans toward seeded random directions (whole degrees, as the page's fields take
    them) until one dead-ends (about one turn in nine from a field pose)."""
    _ready(server, "clinician")
    with server.api("clinician") as c:
        with _heartbeats(server, "clinician"):
            # the lease lapses 0.5 s without heartbeats, and a target answers once its plan
            # has started (0.1-1 s): they go on beside it, as the console's Web Worker does
            c.post("/control/acquire", json={}).raise_for_status()
            r = c.post("/field/target", json={"direction": [0.8315, -0.1058, 0.5453]})
            assert r.status_code == 200, r.text
            _wait(lambda: server.state().get("mode") == "ready", 30, "the first target", 0.1)
        c.post("/control/release", json={})
        rng = np.random.default_rng(5)
        for _ in range(80):
            az, el = int(rng.integers(-180, 180)), int(rng.integers(-89, 90))
            d = [-math.cos(el * DEG) * math.sin(az * DEG), math.cos(el * DEG) * math.cos(az * DEG),
                 math.sin(el * DEG)]  # fmt: skip
            r = c.post("/field/plan", json={"direction": d})
            det = r.json().get("detail", {}) if r.status_code == 422 else {}
            if "turns continuously only" in str(det.get("message")) and det.get(
                "nearest_feasible_direction"
            ):
                break
        else:
            raise AssertionError("no dead-ended turn among 80 seeded directions")
    page = login("clinician", "/")
    _wait(lambda: page.evaluate("window.__mns.stale === false"), 30, "fresh telemetry")
    page.fill("#azimuth", str(az))
    page.fill("#elevation", str(el))
    page.dispatch_event("#elevation", "change")
    page.click("#preview")
    msg = page.locator("#plan-msg")
    _wait(lambda: "Nearest reachable" in msg.inner_text(), 30, "the refusal with an offer")
    assert "turns continuously only" in msg.inner_text()
    assert page.locator("#go").is_disabled()
    shot(page, "console_dead_end")
    page.click("#aim-nearest")
    page.click("#preview")
    _wait(lambda: page.locator("#eta").inner_text() not in ("–", ""), 30, "the offer's plan")
    assert page.locator("#go").is_enabled()


def test_a_field_too_strong_for_its_direction_offers_the_weaker_one(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """Anterior at 100 mT is out of reach (two magnets give at most 83.7 mT across their
    axis): the console says 80 mT reaches it and "Use 80 mT" sets the strength."""
    _ready(server, "clinician")
    page = login("clinician", "/")
    _wait(lambda: page.evaluate("window.__mns.stale === false"), 30, "fresh telemetry")
    page.click("#preset-anterior")
    page.check("input[name=magnitude][value='0.1']")
    page.click("#preview")
    msg = page.locator("#plan-msg")
    _wait(lambda: "80 mT reaches this direction" in msg.inner_text(), 30, "the weaker offer")
    page.click("#use-weaker")
    assert page.locator("input[name=magnitude][value='0.08']").is_checked()
    page.click("#preview")

    def answered() -> str | None:
        if page.locator("#eta").inner_text() not in ("–", ""):
            return "planned"
        t = msg.inner_text()
        # from where the earlier tests left the twin the 80 mT turn may dead-end: refused,
        # but for the path, no longer for the strength
        return "dead end" if "turns continuously only" in t else None

    _wait(answered, 30, "the 80 mT plan")
    assert "reaches this direction" not in msg.inner_text()


def test_stop_keys_work_while_the_scene_has_the_focus(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """Frontend review: after turning the gizmo the focus is in the scene's frame, whose
    keys never reached the console page, so Escape did not STOP.  The scene's page (the
    proxy adds static/js/scene-keys.js) asks the console, which sends the STOP."""
    _ready(server, "clinician")
    page = login("clinician", "/")
    _twin_ready(page)
    frame = page.frame_locator("#twin")
    # the scene's first load done: its frame's thread answers at once (on this 2-core
    # machine its software WebGL and the first scene messages held it for seconds, and a
    # key pressed then waited as long: the CI run of 690d8fe missed the 5 s below)
    body = frame.locator("body")
    quick = 0
    deadline = time.monotonic() + 30
    while quick < 3 and time.monotonic() < deadline:
        t0 = time.monotonic()
        body.evaluate("b => 0")
        quick = quick + 1 if time.monotonic() - t0 < 0.15 else 0
        time.sleep(0.1)
    before = (server.state().get("last_stop") or {}).get("time_s")
    # the focus in the scene's document (as after a drag there): its keys go there, and
    # the console's own key handler never sees them
    body.evaluate("b => { b.tabIndex = -1; b.focus(); }")
    assert page.evaluate("document.activeElement && document.activeElement.id") == "twin"
    page.keyboard.press("Escape")
    try:
        _wait(lambda: page.evaluate("window.__mns.sceneStops") >= 1, 5, "the scene's STOP message")
    except AssertionError as exc:  # where the key went, for the next one reading this
        where = {
            "focus_on_page": page.evaluate("document.activeElement && document.activeElement.id"),
            "frame_has_focus": body.evaluate("b => document.hasFocus()"),
            "stopped_anyway": (server.state().get("last_stop") or {}).get("time_s") != before,
        }
        raise AssertionError(f"{exc}; {where}") from None
    s = _wait(
        lambda: (
            (st := server.state()).get("stop_latched")
            and (st.get("last_stop") or {}).get("time_s") != before
            and st
        ),
        5,
        "the STOP sent from the scene's frame",
    )
    assert s["last_stop"]["reason"], s["last_stop"]
    # left latched: the next test's _ready resets it once this page (its software WebGL
    # taking the cores) is closed; here the lease lapsed between a heartbeat and the reset


def test_a_preview_answered_after_the_choice_changed_is_dropped(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """Frontend review: a preview's answer that came back after the choice changed was
    taken as the plan (Go would send the old direction).  And Go sends once."""
    _ready(server, "clinician")
    page = login("clinician", "/")
    _wait(lambda: page.evaluate("window.__mns.stale === false"), 10, "fresh telemetry")
    page.click("#preset-anterior")
    # the plan request held in the network while the choice changes
    held: list = []
    page.route("**/api/v1/field/plan", held.append)
    page.click("#preview")
    for _ in range(200):
        if held:
            break
        page.wait_for_timeout(50)  # Playwright's events are handled while it waits
    assert held, "the preview sent no plan request"
    page.click("#preset-left")
    held[0].continue_()
    page.unroute("**/api/v1/field/plan")
    _wait(lambda: page.evaluate("window.__mns.planSeq") >= 2, 5, "the choice's change")
    page.wait_for_timeout(3000)  # the held plan's answer comes back meanwhile
    assert page.evaluate("window.__mns.plan") is None  # the late answer was dropped
    assert page.locator("#go").is_disabled()
    # a fresh preview, then Go clicked twice: one command
    targets: list[str] = []
    page.on("request", lambda r: targets.append(r.url) if r.url.endswith("/field/target") else None)
    page.click("#preview")
    _wait(lambda: page.locator("#eta").inner_text() not in ("–", ""), 30, "the plan")
    double = "document.getElementById('go').click(); document.getElementById('go').click()"
    page.evaluate(double)

    def moving_or_withheld() -> str | None:
        if server.state().get("mode") == "moving":
            return "moving"
        msg = page.locator("#plan-msg").inner_text()
        return msg if "nothing sent" in msg else None

    if _wait(moving_or_withheld, 30, "the move") != "moving":
        # the page withheld it (its telemetry stale at that instant: software WebGL on a
        # slow machine): the clinician's second Go, again a double click
        page.evaluate(double)
        _wait(lambda: server.state().get("mode") == "moving", 30, "the move, second Go")
    page.wait_for_timeout(300)
    assert len(targets) == 1, targets  # a double click sends one command
    page.click("#stop")
    _wait(lambda: server.state().get("stop_latched"), 5, "the STOP")
    page.click("#lease-release")  # the next test's _ready resets it


def test_the_jog_page_runs_its_sine_and_identification(server: Server, login) -> None:  # type: ignore[no-untyped-def]
    """Frontend review: the page sent `frequency` (the API's field is `frequency_hz`) and
    `kind` (it is `experiment`): every sine and every identification was refused 422.
    The requests are accepted now (202, a job), and a button is disabled while its job
    runs."""
    page = login("service", "/jog")
    _wait(lambda: page.evaluate("window.__mnsJog.stale === false"), 10, "fresh telemetry")
    page.select_option("#joint", "phi")
    page.select_option("#exp-kind", "sine")
    with page.expect_response(lambda r: r.url.endswith("/api/v1/experiments")) as exp:
        page.click("#exp-run")
    assert exp.value.status == 202, exp.value.text()
    # one job per button: a second click while it runs would start a second job
    assert page.locator("#exp-run").is_disabled()
    page.select_option("#id-kind", "compliance")
    # zeta first (before a job's progress lines take the message over): said, not sent
    page.select_option("#joint", "zeta")
    page.click("#id-run")
    _wait(lambda: "Theta" in page.locator("#id-msg").inner_text(), 5, "the zeta refusal in words")
    page.select_option("#joint", "phi")
    with page.expect_response(lambda r: r.url.endswith("/api/v1/identify")) as ident:
        page.click("#id-run")
    assert ident.value.status == 202, ident.value.text()
    assert page.locator("#id-run").is_disabled()
    _wait(lambda: "done" in page.locator("#exp-msg").inner_text(), 180, "the experiment's end")
    _wait(lambda: page.locator("#exp-run").is_enabled(), 5, "the button back")
    # the identification's result in words, its SI values under "All values"
    _wait(lambda: "done" in page.locator("#id-msg").inner_text(), 180, "the identification's end")
    words = page.locator("#id-summary").inner_text()
    assert words.startswith("Compliance of phi: 0.1") and "°/N·m" in words, words
    assert page.locator("#id-details").is_visible()
    # and its figure: the settled steps, motor angle against torque
    assert page.locator("#id-plot canvas").count() >= 1
    assert "load locked" in page.locator("#id-plot").inner_text()


def test_login_goes_on_only_to_a_page_of_this_origin(server: Server, browser) -> None:  # type: ignore[no-untyped-def]
    """Frontend review: ?next=/\\evil.example passed the one-slash test and the URL
    parser took the backslash for a slash: another origin after the login."""
    ctx = browser.new_context()
    try:
        page = ctx.new_page()
        page.goto(server.base + "/login?next=/%5Cevil.example/x")
        page.fill("#username", "observer")
        page.fill("#password", server.passwords["observer"])
        page.click("#login-submit")
        page.wait_for_url(server.base + "/", timeout=10_000)
        assert page.url == server.base + "/", page.url
    finally:
        ctx.close()


def test_the_api_reference_needs_a_login_and_shows_every_operation(  # type: ignore[no-untyped-def]
    server: Server, login, browser
) -> None:
    """/docs renders /openapi.json (which needs a login) with the console's own script, no
    CDN; a visitor without a login is sent to the login page."""
    ctx = browser.new_context()
    try:
        anon = ctx.new_page()
        anon.goto(server.base + "/docs")
        anon.wait_for_url(server.base + "/login?next=%2Fdocs", timeout=10_000)
    finally:
        ctx.close()
    page = login("observer", "/docs")
    outside: list[str] = []
    page.on("request", lambda r: None if r.url.startswith(server.base) else outside.append(r.url))
    page.locator("details.op").first.wait_for(timeout=10_000)
    bearer = {"Authorization": f"Bearer {server.token('observer')}"}
    doc = httpx.get(server.base + "/openapi.json", headers=bearer, timeout=30).json()
    n_ops = sum(len(item) for item in doc["paths"].values())
    assert page.locator("details.op").count() == n_ops
    page.fill("#filter", "/api/v1/stop")
    assert page.locator("details.op:not(.hidden)").count() == 1
    page.locator("details.op:not(.hidden) > summary").click()
    assert "POST" in page.locator("details.op:not(.hidden)").inner_text()
    assert outside == [], outside
