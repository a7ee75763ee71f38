"""The scene's ghost of a planned move belongs to the user who planned it: shown for its
owner, hidden once the lease passes to another user (the shared scene then shows that
operator's plans), kept while the lease is free or its owner's."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest

from twin.config import load_suite
from twin.scene import start_scene

ROOT = Path(__file__).resolve().parents[2]
PLAN = {
    "goal_joints": {
        "left": {"zeta": 0.05, "theta": 0.2, "phi": -0.1},
        "right": {"zeta": 0.04, "theta": -0.2, "phi": 0.1},
    },
    "duration_s": 2.5,
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def scene():  # type: ignore[no-untyped-def]
    server, sc, _ = start_scene(load_suite(ROOT / "configs" / "suite.toml"), _free_port())
    yield sc
    server.stop()


def _lease(holder: str | None, login_tag: str | None = None) -> dict:
    lease = None if holder is None else {"holder": holder}
    if lease is not None and login_tag is not None:
        lease["login_tag"] = login_tag
    return {"mode": "ready", "lease": lease}


def test_the_ghost_is_hidden_when_another_user_takes_the_lease(scene) -> None:  # type: ignore[no-untyped-def]
    scene.show_plan(PLAN, "cli")
    assert scene.plan_shown and all(g.base.visible for g in scene.ghosts.values())
    for state in (_lease(None), _lease("cli"), {"mode": "ready"}):
        scene.update(state)  # free, the owner's, or not said: still the owner's plan
        assert scene.plan_shown and scene.ghosts["left"].base.visible, state
    scene.update(_lease("cli2"))
    assert not scene.plan_shown
    assert not any(g.base.visible for g in scene.ghosts.values())
    assert not scene._eta_label.visible


def test_the_ghost_is_hidden_when_another_login_of_its_owner_takes_the_lease(scene) -> None:  # type: ignore[no-untyped-def]
    """The lease is a login's: the owner's other browser taking it over is another
    operator for the ghost too."""
    scene.show_plan(PLAN, "cli", "tag-a")
    for state in (_lease(None), _lease("cli", "tag-a"), _lease("cli")):
        scene.update(state)  # free, the owning login's, or no tag said
        assert scene.plan_shown, state
    scene.update(_lease("cli", "tag-b"))
    assert not scene.plan_shown and not scene.ghosts["left"].base.visible


def test_a_ghost_of_no_known_owner_and_a_hidden_one_stay_as_they_are(scene) -> None:  # type: ignore[no-untyped-def]
    scene.show_plan(PLAN)  # no owner said (a caller of its own): not tied to a lease
    scene.update(_lease("cli2"))
    assert scene.plan_shown and scene.ghosts["right"].base.visible
    scene.show_plan(None, "cli")
    scene.update(_lease("svc"))
    assert not scene.plan_shown and not scene.ghosts["right"].base.visible


def test_restating_the_choice_keeps_the_rotation_and_fires_no_callback(scene) -> None:  # type: ignore[no-untyped-def]
    """The gizmo's orientation sent again (a view-only browser's gizmo turned back): the
    same rotation (viser sends only a changed value, so it goes as the negated
    quaternion), the same choice, no callback (the console's choice is not retaken)."""
    import numpy as np
    import viser.transforms as vtf

    calls: list[object] = []
    scene.on_direction(calls.append)
    scene.set_choice([1.0, -2.0, 0.5])
    before = np.array(scene.gizmo.wxyz, dtype=float)  # a copy: viser writes in place
    choice = scene.choice
    scene.restate_choice().result(timeout=10)  # on viser's event loop
    after = np.array(scene.gizmo.wxyz, dtype=float)
    assert np.allclose(after, -before)  # a changed value: viser sends it
    r = vtf.SO3(after).as_matrix()
    assert np.allclose(r, vtf.SO3(before).as_matrix(), atol=1e-12)
    assert np.allclose(r[:, 0], choice) and np.allclose(scene.choice, choice)
    scene.restate_choice().result(timeout=10)
    assert np.allclose(np.asarray(scene.gizmo.wxyz, dtype=float), before)
    assert calls == []


def test_viser_answers_only_requests_with_the_consoles_key(scene) -> None:  # type: ignore[no-untyped-def]
    """Viser has no login and checks no Origin: its port refuses an HTTP request or a
    WebSocket handshake without the console proxy's key (a local process, or a page in
    the operator's browser, could otherwise turn the gizmo or ask for a share link)."""
    import http.client

    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from twin import scene_guard

    port = scene.server.get_port()

    def get(headers: dict[str, str]) -> int:
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        c.request("GET", "/", headers=headers)
        return c.getresponse().status

    assert get({}) == 403
    assert get({scene_guard.KEY_HEADER: "a-guess"}) == 403
    assert get({scene_guard.KEY_HEADER: scene_guard.key()}) == 200
    url = f"ws://127.0.0.1:{port}/"
    for headers in ({"Origin": "http://evil.example"}, {scene_guard.KEY_HEADER: "x"}):
        with pytest.raises(InvalidStatus) as refused:
            connect(url, subprotocols=["viser-v1.1.1"], additional_headers=headers).close()  # type: ignore[list-item]
        assert refused.value.response.status_code == 403
    with connect(
        url,
        subprotocols=["viser-v1.1.1"],  # type: ignore[list-item]
        additional_headers={scene_guard.KEY_HEADER: scene_guard.key()},
    ) as ok:
        assert ok.subprotocol is not None


def test_the_contour_and_the_magnet_force_are_drawn_and_follow_the_pose(scene) -> None:  # type: ignore[no-untyped-def]
    """The 0.5 mT contour (the planes through the target) and the force between the
    magnets, equal and opposite, as magnetics computes them for the joints drawn."""
    from twin import magnetics

    home = {
        "mode": "ready",
        "joints": {
            m: {j: {"position": 0.0} for j in ("zeta", "theta", "phi")} for m in ("left", "right")
        },
    }
    scene.update(home)
    assert scene.refresh_contour()
    assert scene._contour.visible
    c = magnetics.field_contour(scene.cfg, np.zeros((2, 3)), n=121)
    far = max(
        float(np.max(np.linalg.norm(ln - np.array(scene.cfg.target.point_m), axis=1)))
        for lines in c.planes.values()
        for ln in lines
    )
    drawn = np.asarray(scene._contour.points).reshape(-1, 3)
    got = float(np.max(np.linalg.norm(drawn - np.array(scene.cfg.target.point_m), axis=1)))
    assert got == pytest.approx(far, rel=1e-5)
    assert not scene.refresh_contour()  # not moved: not drawn again
    f = magnetics.force_torque(scene.cfg, np.zeros((2, 3))).force_N
    arrows = np.array(scene._force.points, copy=True)
    assert scene._force.visible and arrows.shape == (2, 2, 3)
    drawn_f = (arrows[:, 1] - arrows[:, 0]) / 5.0e-4
    np.testing.assert_allclose(drawn_f, f, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(drawn_f[0], -drawn_f[1], rtol=1e-6, atol=1e-3)
    assert f"{np.linalg.norm(f[1]) / 1e3:.2f} kN" in scene._force_label.text
    moved = {
        "mode": "ready",
        "joints": {
            **home["joints"],
            "left": {
                "zeta": {"position": 0.05},
                "theta": {"position": 0.3},
                "phi": {"position": 0.0},
            },
        },
    }
    scene.update(moved)
    assert scene.refresh_contour()
    assert not np.allclose(np.asarray(scene._force.points), arrows)


def test_arrows_of_what_the_state_no_longer_says_are_hidden(scene) -> None:  # type: ignore[no-untyped-def]
    """A fault or a restart clears the target: its arrow goes, not left at the old one."""
    scene.update(
        {
            "mode": "ready",
            "field_T": [0.08, 0.0, 0.0],
            "target": {"direction": [1.0, 0.0, 0.0], "magnitude_T": 0.08},
        }
    )
    assert scene._arrow_command.visible and scene._arrow_actual.visible
    scene.update({"mode": "fault", "field_T": [0.08, 0.0, 0.0], "target": None})
    assert not scene._arrow_command.visible and scene._arrow_actual.visible
    scene.update({"mode": "fault"})
    assert not scene._arrow_actual.visible and "unknown" in scene._field_label.text


def test_a_page_drops_its_own_ghost_not_another_operators(scene) -> None:  # type: ignore[no-untyped-def]
    """A closing tab's "no plan" is for its own ghost: another clinician's newer one
    stays; its owner's, or one of no known owner, goes."""
    scene.show_plan(PLAN, "cli2", "tag-b")
    scene.show_plan(None, "cli", "tag-a")  # cli's tab closes: not its ghost
    assert scene.plan_shown and scene.ghosts["left"].base.visible
    scene.show_plan(None, "cli2", "tag-other")  # another login of the owner: not its own
    assert scene.plan_shown
    scene.show_plan(None, "cli2", "tag-b")
    assert not scene.plan_shown and not scene.ghosts["left"].base.visible
    scene.show_plan(PLAN, "cli2", "tag-b")
    scene.show_plan(None)  # a caller of its own (no owner said): as before
    assert not scene.plan_shown
