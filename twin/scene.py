"""The viser scene of the digital twin: the room, both manipulators, the field, the limits.

The scene only *shows*; it never moves a magnet.  The transform gizmo at the target lets a
clinician pick a field direction: :class:`Scene` hands that direction to the callbacks
registered with :meth:`Scene.on_direction`, and the console page sends the REST command
(with the same login, lease and audit as any script).

Feeding: :meth:`Scene.update` takes one ``/state`` snapshot (the JSON of ``GET /api/v1/state``)
and is meant to be called at 30-60 Hz from a thread fed by telemetry, never from the servo
loop; it pushes the whole frame inside ``server.atomic()``.  :class:`SceneFeeder` is such a
thread.  World frame of CONTRACT.md: metres, origin at the target, +y up, +z to the head.

Scene tree per manipulator ``m`` (the forward kinematics of ``docs/architecture.md`` as
nested frames, so a frame costs three pose assignments per manipulator)::

    /m/base      R_base = R_y(yaw) R_x(gamma), at base.position_m
    /m/base/carriage         translation (0, 0, zeta - L1): the Phi pivot
    /m/base/carriage/theta   rotation R_z(theta)
    /m/base/carriage/theta/phi          rotation R_y(phi)
    /m/base/carriage/theta/phi/magnet   translation (0, 0, -d3): the magnet centre
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser
import viser.transforms as vtf

from twin import kinematics as kin
from twin import magnetics
from twin.config import MANIPULATORS, SuiteConfig

JOINTS = ("zeta", "theta", "phi")

# Colours (RGB 0-255): chosen to stay apart for the common colour-vision deficiencies.
C_ACTUAL = (255, 140, 0)  # measured field: orange
C_COMMAND = (0, 150, 255)  # commanded target: blue
C_CHOICE = (250, 250, 250)  # the gizmo's choice: white
C_PATH = (200, 60, 200)  # planned rotation of the field: magenta
C_SOFT = (40, 170, 80)
C_HARD = (210, 40, 40)
C_BOUND = (240, 160, 0)
C_NORTH = (200, 40, 40)
C_SOUTH = (40, 80, 200)
C_STEEL = (150, 155, 165)
C_POD = (95, 100, 110)

FIELD_ARROW_M_PER_T = 3.0  # arrow length per tesla: 80 mT draws 24 cm
#: the magnet-magnet force: 400-800 N over navigation poses (80 mT), so 1 kN draws 0.5 m,
#: from 0.25 m off the magnet's centre along the force (clear of its 0.35 m body)
FORCE_ARROW_M_PER_N = 5.0e-4
FORCE_ARROW_START_M = 0.25
#: the 0.5 mT contour: its grid (121^2 per plane, +-4 m: 6.7 cm cells, about 40 ms), and
#: how far a joint (m or rad) moves before it is drawn again
CONTOUR_GRID = 121
CONTOUR_MOVED = 0.01
CONTOUR_PERIOD_S = 1.0


def base_rotation(cfg: SuiteConfig, side: str) -> np.ndarray:
    """R_base = R_y(yaw) R_x(gamma), shape (3, 3)."""
    b = cfg.side(side).base
    return kin.base_rotation(b.yaw_rad, b.gamma_rad)


def magnet_pose(cfg: SuiteConfig, side: str, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """World position (m, shape (3,)) and rotation (shape (3, 3)) of a magnet's centre.

    ``q`` is (zeta m, theta rad, phi rad); :func:`twin.kinematics.magnet_poses` does the work.
    """
    joints = np.zeros((2, 3))
    k = MANIPULATORS.index(side)
    joints[k] = np.asarray(q, dtype=float)
    pose = kin.magnet_poses(cfg, joints)[k]
    return pose.position_m, pose.rotation


def _wxyz(r: np.ndarray) -> np.ndarray:
    return vtf.SO3.from_matrix(r).wxyz


def _wxyz_z(a: float) -> np.ndarray:
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


def _wxyz_y(a: float) -> np.ndarray:
    return np.array([math.cos(a / 2), 0.0, math.sin(a / 2), 0.0])


def rotation_x_to(direction: Sequence[float] | np.ndarray) -> np.ndarray:
    """The smallest rotation (shape (3, 3)) taking +x to the unit vector ``direction``."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    x = np.array([1.0, 0.0, 0.0])
    c = float(x @ d)
    v = np.cross(x, d)
    s = float(np.linalg.norm(v))
    if s < 1e-9:
        return np.eye(3) if c > 0 else kin.rot_y(math.pi)
    k = v / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * (kx @ kx)


def slerp_directions(
    a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray, n: int = 24
) -> np.ndarray:
    """Unit vectors along the great circle from ``a`` to ``b``, shape (n, 3)."""
    u = np.asarray(a, dtype=float)
    v = np.asarray(b, dtype=float)
    u = u / np.linalg.norm(u)
    v = v / np.linalg.norm(v)
    om = math.acos(max(-1.0, min(1.0, float(u @ v))))
    if om < 1e-6:
        return np.repeat(u[None, :], n, axis=0)
    t = np.linspace(0.0, 1.0, n)[:, None]
    if abs(om - math.pi) < 1e-6:  # antipodal: turn about any axis normal to u
        w = np.cross(u, [0.0, 1.0, 0.0] if abs(u[1]) < 0.9 else [1.0, 0.0, 0.0])
        w = w / np.linalg.norm(w)
        return np.cos(t * om) * u + np.sin(t * om) * w
    return (np.sin((1 - t) * om) * u + np.sin(t * om) * v) / math.sin(om)


# --------------------------------------------------------------------------------------
# The snapshot, read leniently: the backend's /state JSON (CONTRACT.md, issue 5).
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneState:
    """What one frame of the scene shows, in SI units."""

    joints: dict[str, tuple[float, float, float]]
    field_T: np.ndarray | None = None
    target_direction: np.ndarray | None = None
    target_magnitude_T: float | None = None
    point_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mode: str = ""
    alarms: tuple[str, ...] = ()
    magnet_force_N: np.ndarray | None = None


def _num(v: Any) -> float | None:
    if isinstance(v, Mapping):
        for key in ("position", "position_load", "q", "value"):
            if key in v:
                return _num(v[key])
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _vec(v: Any) -> np.ndarray | None:
    if isinstance(v, Mapping):
        for key in ("field_T", "B_T", "vector_T", "direction", "value", "force_N"):
            if key in v:
                return _vec(v[key])
        return None
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    return a if a.shape == (3,) and np.all(np.isfinite(a)) else None


def _alarm_text(a: Any) -> str:
    if isinstance(a, Mapping):
        return str(a.get("message") or a.get("text") or a.get("code") or a)
    return str(a)


def parse_snapshot(snapshot: Mapping[str, Any], last: SceneState | None = None) -> SceneState:
    """Read a ``/state`` object; a missing or bad value keeps the last one (or home)."""
    joints: dict[str, tuple[float, float, float]] = {}
    js = snapshot.get("joints") or {}
    for m in MANIPULATORS:
        prev = last.joints[m] if last else (0.0, 0.0, 0.0)
        jm = js.get(m) if isinstance(js, Mapping) else None
        if isinstance(jm, Mapping):
            vals = [_num(jm.get(j)) for j in JOINTS]
            joints[m] = tuple(p if v is None else v for v, p in zip(vals, prev, strict=True))  # type: ignore[assignment]
        else:
            joints[m] = prev
    fld = snapshot.get("field")
    field_T = _vec(snapshot.get("field_T"))
    if field_T is None:
        field_T = _vec(fld)
    tgt = snapshot.get("target")
    direction = mag = None
    point = last.point_m if last else np.zeros(3)
    if isinstance(tgt, Mapping):
        direction = _vec(tgt.get("direction"))
        mag = _num(tgt.get("magnitude_T"))
        p = _vec(tgt.get("point_m"))
        point = p if p is not None else point
    alarms = tuple(_alarm_text(a) for a in (snapshot.get("alarms") or ()))
    force = None
    for key in ("magnet_force_N", "force_N"):
        if key in snapshot:
            force = _vec(snapshot[key])
    if force is None and isinstance(fld, Mapping):
        force = _vec(fld.get("magnet_force_N"))
    return SceneState(
        joints=joints,
        field_T=field_T,
        target_direction=direction,
        target_magnitude_T=mag,
        point_m=point,
        mode=str(snapshot.get("mode", "")),
        alarms=alarms,
        magnet_force_N=force,
    )


def plan_joints(plan: Mapping[str, Any]) -> dict[str, tuple[float, float, float]] | None:
    """Goal joints of both manipulators from a ``/field/plan`` answer, or None."""
    for key in ("goal_joints", "goal", "joints"):
        js = plan.get(key)
        if isinstance(js, list) and js:
            # a PVT path: rows of six joints (left zeta, theta, phi, right ...); last = goal
            try:
                last = np.asarray(js[-1] if isinstance(js[0], list) else js, dtype=float).reshape(
                    -1
                )
            except (TypeError, ValueError):
                continue
            if last.shape == (6,) and np.all(np.isfinite(last)):
                return {
                    "left": (float(last[0]), float(last[1]), float(last[2])),
                    "right": (float(last[3]), float(last[4]), float(last[5])),
                }
            continue
        if isinstance(js, Mapping) and all(isinstance(js.get(m), Mapping) for m in MANIPULATORS):
            out = {}
            for m in MANIPULATORS:
                vals = [_num(js[m].get(j)) for j in JOINTS]
                if any(v is None for v in vals):
                    return None
                out[m] = (vals[0], vals[1], vals[2])
            return out  # type: ignore[return-value]
    return None


def plan_duration_s(plan: Mapping[str, Any]) -> float | None:
    for key in ("duration_s", "eta_s", "duration"):
        if key in plan:
            return _num(plan[key])
    return None


def plan_field_path(plan: Mapping[str, Any]) -> np.ndarray | None:
    """The planned field directions (unit vectors, shape (N, 3)) of a plan, if it has them."""
    for key in ("field_path", "field_path_T", "fields_T", "field_T", "path"):
        fp = plan.get(key)
        if isinstance(fp, Mapping):
            fp = fp.get("field_T") or fp.get("direction") or fp.get("points")
        if fp is None:
            continue
        try:
            a = np.asarray(fp, dtype=float)
        except (TypeError, ValueError):
            continue
        if a.ndim == 2 and a.shape[1] == 3 and len(a) >= 2 and np.all(np.isfinite(a)):
            n = np.linalg.norm(a, axis=1, keepdims=True)
            if np.all(n > 0):
                return a / n
    return None


# --------------------------------------------------------------------------------------
# The scene.
# --------------------------------------------------------------------------------------
@dataclass
class _Arm:
    base: Any
    carriage: Any
    theta: Any
    phi: Any
    magnet: Any
    zeta_marker: Any
    zeta_bound: Any


class Scene:
    """The twin's viser scene.

    Parameters
    ----------
    server : viser.ViserServer
        Listening on loopback only; browsers reach it through ``/viser/`` on the console.
    cfg : SuiteConfig
        The suite (``configs/suite.toml``).
    """

    def __init__(self, server: viser.ViserServer, cfg: SuiteConfig) -> None:
        self.server = server
        self.cfg = cfg
        self._lock = threading.Lock()
        self._callbacks: list[Callable[[np.ndarray], None]] = []
        self._state: SceneState | None = None
        self._choice = np.array([0.0, 1.0, 0.0])
        self._plan_path: np.ndarray | None = None
        #: who showed the ghost (a user name, and the lease's login_tag of their login;
        #: None: not known), and whether it is shown: the lease passing to another user
        #: or login hides it (it is no longer the operator's plan)
        self._plan_owner: str | None = None
        self._plan_owner_login: str | None = None
        self.plan_shown = False
        self.frames = 0
        sc = server.scene
        sc.set_up_direction("+y")
        # A view, not a tool: no viser panel, share button or logo in the clinician's way.
        server.gui.configure_theme(show_logo=False, show_share_button=False)
        server.gui.main_panel.minimize()
        server.initial_camera.position = (1.6, 1.3, 2.2)
        server.initial_camera.look_at = (0.0, -0.1, 0.0)
        server.initial_camera.up = (0.0, 1.0, 0.0)
        with server.atomic():
            self._add_room()
            self.arms = {m: self._add_arm(m, f"/{m}", ghost=False) for m in MANIPULATORS}
            self.ghosts = {m: self._add_arm(m, f"/ghost_{m}", ghost=True) for m in MANIPULATORS}
            for g in self.ghosts.values():
                g.base.visible = False
            self._add_field()
            self._add_labels()
        self.update({})

    # ----------------------------------------------------------------------------- room
    def _add_room(self) -> None:
        sc = self.server.scene
        env = self.cfg.envelope
        tgt = self.cfg.target
        floor_y = -1.0
        table_top = -env.radius_m
        sc.add_grid(
            "/room/floor",
            width=4.0,
            height=4.0,
            plane="xz",
            cell_size=0.25,
            section_size=1.0,
            position=(0.0, floor_y, 0.0),
        )
        sc.add_box(
            "/room/table",
            color=(205, 205, 200),
            dimensions=(0.55, 0.04, 2.1),
            position=(0.0, table_top - 0.02, -0.2),
        )
        sc.add_box(
            "/room/table_leg",
            color=(170, 170, 165),
            dimensions=(0.3, table_top - 0.04 - floor_y, 0.4),
            position=(0.0, (table_top - 0.04 + floor_y) / 2, -0.7),
        )
        # The patient envelope: a cylinder about world z (viser draws cylinders along z).
        sc.add_cylinder(
            "/room/patient",
            radius=env.radius_m,
            height=2 * env.half_length_m,
            color=(230, 190, 170),
            opacity=0.22,
            radial_segments=48,
            cast_shadow=False,
            receive_shadow=False,
        )
        ring = _circle_segments(env.radius_m, 64, plane="xy")
        for i, z in enumerate((-env.half_length_m, 0.0, env.half_length_m)):
            sc.add_line_segments(
                f"/room/patient_ring{i}",
                ring,
                colors=(180, 120, 100),
                thickness=2.0,
                thickness_units="screen",
                position=(0.0, 0.0, z),
            )
        sc.add_label(
            "/room/head_label",
            "head (+z)",
            position=(0.0, 0.3, env.half_length_m),
            anchor="bottom-center",
        )
        # The target and the navigation volume.
        p = tgt.point_m
        sc.add_icosphere("/room/target", radius=0.012, color=(255, 220, 0), position=p)
        sc.add_icosphere(
            "/room/navigation_volume",
            radius=tgt.navigation_radius_m,
            color=(255, 220, 0),
            opacity=0.15,
            subdivisions=3,
            cast_shadow=False,
            receive_shadow=False,
            position=p,
        )
        self._contour = sc.add_line_segments(
            "/room/contour_0p5mT",
            np.zeros((1, 2, 3), dtype=np.float32),
            colors=(250, 90, 160),
            thickness=2.0,
            thickness_units="screen",
            visible=False,
        )
        #: the joints (2, 3) the contour was drawn for (None: not yet)
        self._contour_q: np.ndarray | None = None

    # ------------------------------------------------------------------------------ arm
    def _add_arm(self, side: str, root: str, *, ghost: bool) -> _Arm:
        sc = self.server.scene
        cfg = self.cfg
        mech = cfg.manipulator.mechanism
        lim = cfg.manipulator.joints
        mag = cfg.magnet
        b = cfg.side(side).base
        op = 0.28 if ghost else None
        tint: Callable[[tuple[int, int, int]], tuple[int, int, int]] = (
            (lambda c: (120, 200, 255)) if ghost else (lambda c: c)
        )
        base = sc.add_frame(
            f"{root}/base",
            show_axes=False,
            position=b.position_m,
            wxyz=_wxyz(base_rotation(cfg, side)),
        )
        z_back = -mech.L1 - mech.d1 - mech.d2
        if not ghost:
            # The pod: fixed in the base frame, a column to the floor under the carriage.
            zs = lim.zeta.limits.hard
            length = (zs[1] - zs[0]) + 0.45
            zc = z_back + (zs[0] + zs[1]) / 2 - 0.1
            sc.add_box(
                f"{root}/base/pod_rail",
                color=C_POD,
                dimensions=(0.42, 0.18, length),
                position=(0.0, -0.33, zc),
            )
            sc.add_box(
                f"{root}/base/pod_column",
                color=C_POD,
                dimensions=(0.5, 0.6, 0.5),
                position=(0.0, -0.72, zc - 0.05),
            )
            self._add_zeta_bar(root, side)
        carriage = sc.add_frame(
            f"{root}/base/carriage", show_axes=False, position=(0.0, 0.0, -mech.L1)
        )
        # Carriage body, the Theta drive behind the yoke (moves with zeta, not with theta).
        sc.add_cylinder(
            f"{root}/base/carriage/theta_drive",
            radius=0.2,
            height=0.1,
            color=tint(C_STEEL),
            opacity=op,
            position=(0.0, 0.0, -mech.d1 - 0.12),
        )
        theta = sc.add_frame(f"{root}/base/carriage/theta", show_axes=False)
        # The yoke: a back plate and two arms to the Phi pivot at (0, +-y, 0).
        half = mag.dimension_m[1] / 2 + 0.04
        sc.add_box(
            f"{root}/base/carriage/theta/yoke_back",
            color=tint((120, 125, 135)),
            opacity=op,
            dimensions=(0.16, 2 * half + 0.06, 0.05),
            position=(0.0, 0.0, -mech.d1),
        )
        for s, sgn in (("a", 1.0), ("b", -1.0)):
            sc.add_box(
                f"{root}/base/carriage/theta/yoke_arm_{s}",
                color=tint((120, 125, 135)),
                opacity=op,
                dimensions=(0.1, 0.04, mech.d1 + 0.05),
                position=(0.0, sgn * half, -mech.d1 / 2 + 0.02),
            )
        phi = sc.add_frame(f"{root}/base/carriage/theta/phi", show_axes=False)
        magnet = sc.add_frame(
            f"{root}/base/carriage/theta/phi/magnet", show_axes=False, position=(0.0, 0.0, -mech.d3)
        )
        mroot = f"{root}/base/carriage/theta/phi/magnet"
        jdir = np.asarray(mag.polarization_T, dtype=float)
        jdir = jdir / np.linalg.norm(jdir)
        if mag.shape == "cuboid":
            a, bb, c = mag.dimension_m
            k = int(np.argmax(np.abs(jdir)))
            if abs(jdir[k]) > 0.99:
                # North half red, south half blue, split across the polarization axis.
                dims = [a, bb, c]
                dims[k] /= 2
                for name, sgn, col in (("north", 1.0, C_NORTH), ("south", -1.0, C_SOUTH)):
                    off = np.zeros(3)
                    off[k] = sgn * np.sign(jdir[k]) * [a, bb, c][k] / 4
                    sc.add_box(
                        f"{mroot}/{name}",
                        color=tint(col),
                        opacity=op,
                        dimensions=np.array(dims),
                        position=off,
                    )
            else:
                sc.add_box(f"{mroot}/body", color=tint(C_NORTH), opacity=op, dimensions=(a, bb, c))
            face = c / 2 + 0.012
        else:
            d, h = mag.dimension_m
            sc.add_cylinder(
                f"{mroot}/body", radius=d / 2, height=h, color=tint(C_NORTH), opacity=op
            )
            a = d
            face = h / 2 + 0.012
        # The magnetization arrow, drawn on the face toward the patient.
        sc.add_arrows(
            f"{mroot}/magnetization",
            points=np.array([[-0.4 * a * jdir, 0.4 * a * jdir]]) + np.array([0.0, 0.0, face]),
            colors=(255, 255, 255) if not ghost else (200, 230, 255),
            shaft_radius=0.012,
            head_radius=0.03,
            head_length=0.05,
        )
        if not ghost:
            self._add_rotary_limits(root)
        zm = zb = None
        if not ghost:
            zm = sc.add_icosphere(
                f"{root}/base/zeta_marker",
                radius=0.018,
                color=(20, 20, 20),
                position=(0.0, 0.2, 0.0),
            )
            zb = sc.add_box(
                f"{root}/base/zeta_phi_bound",
                color=C_BOUND,
                dimensions=(0.06, 0.01, 0.006),
                position=(0.0, 0.2, 0.0),
            )
        return _Arm(base, carriage, theta, phi, magnet, zm, zb)

    def _add_zeta_bar(self, root: str, side: str) -> None:
        """The zeta travel (soft green, hard red) as a bar above the carriage in the base frame."""
        sc = self.server.scene
        mech = self.cfg.manipulator.mechanism
        lim = self.cfg.manipulator.joints.zeta.limits
        y = 0.2
        s0, s1 = (v - mech.L1 for v in lim.soft)
        h0, h1 = (v - mech.L1 for v in lim.hard)
        sc.add_line_segments(
            f"{root}/base/zeta_hard",
            np.array([[[0.0, y, h0], [0.0, y, s0]], [[0.0, y, s1], [0.0, y, h1]]]),
            colors=C_HARD,
            thickness=5.0,
            thickness_units="screen",
        )
        sc.add_line_segments(
            f"{root}/base/zeta_soft",
            np.array([[[0.0, y, s0], [0.0, y, s1]]]),
            colors=C_SOFT,
            thickness=5.0,
            thickness_units="screen",
        )

    def _add_rotary_limits(self, root: str) -> None:
        """Arcs of the theta and phi limits with pointers that turn with the joint."""
        sc = self.server.scene
        mech = self.cfg.manipulator.mechanism
        j = self.cfg.manipulator.joints
        # Theta: in the carriage's xy plane behind the yoke; 0 rad points along +x... of the
        # base, the arc is drawn on a radius of 0.26 m.
        r = 0.26
        zt = -mech.d1 - 0.18
        for name, rng, col in (
            ("hard", j.theta.limits.hard, C_HARD),
            ("soft", j.theta.limits.soft, C_SOFT),
        ):
            sc.add_line_segments(
                f"{root}/base/carriage/theta_{name}",
                _arc_segments(r + (0.02 if name == "hard" else 0.0), rng, plane="xy", z=zt),
                colors=col,
                thickness=4.0,
                thickness_units="screen",
            )
        sc.add_line_segments(
            f"{root}/base/carriage/theta/theta_pointer",
            np.array([[[0.0, 0.0, zt], [r + 0.05, 0.0, zt]]]),
            colors=(20, 20, 20),
            thickness=4.0,
            thickness_units="screen",
        )
        # Phi: in the theta frame's zx plane about the pivot, toward the patient (+z).
        r = 0.28
        for name, rng, col in (
            ("hard", j.phi.limits.hard, C_HARD),
            ("soft", j.phi.limits.soft, C_SOFT),
        ):
            sc.add_line_segments(
                f"{root}/base/carriage/theta/phi_{name}",
                _arc_segments(r + (0.02 if name == "hard" else 0.0), rng, plane="zx", z=0.0),
                colors=col,
                thickness=4.0,
                thickness_units="screen",
            )
        sc.add_line_segments(
            f"{root}/base/carriage/theta/phi/phi_pointer",
            np.array([[[0.0, 0.0, 0.18], [0.0, 0.0, r + 0.05]]]),
            colors=(20, 20, 20),
            thickness=4.0,
            thickness_units="screen",
        )

    # ---------------------------------------------------------------------------- field
    def _add_field(self) -> None:
        sc = self.server.scene
        p = self.cfg.target.point_m
        zero = np.zeros((1, 2, 3), dtype=np.float32)
        kw: dict[str, Any] = {"shaft_radius": 0.008, "head_radius": 0.02, "head_length": 0.035}
        self._arrow_actual = sc.add_arrows("/field/actual", zero, colors=C_ACTUAL, **kw)
        self._arrow_command = sc.add_arrows("/field/command", zero, colors=C_COMMAND, **kw)
        self._path = sc.add_line_segments(
            "/field/planned_path",
            zero,
            colors=C_PATH,
            thickness=4.0,
            thickness_units="screen",
            visible=False,
        )
        self._force = sc.add_arrows(
            "/field/magnet_force",
            zero,
            colors=(90, 90, 90),
            shaft_radius=0.01,
            head_radius=0.025,
            head_length=0.04,
            visible=False,
        )
        # The gizmo: rotations only; its +x axis is the chosen direction (white arrow).
        self.gizmo = sc.add_transform_controls(
            "/choice",
            scale=0.22,
            disable_axes=True,
            disable_sliders=True,
            depth_test=False,
            position=p,
            wxyz=_wxyz(rotation_x_to(self._choice)),
        )
        sc.add_arrows(
            "/choice/arrow",
            np.array([[[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]]),
            colors=C_CHOICE,
            shaft_radius=0.006,
            head_radius=0.016,
            head_length=0.03,
        )

        @self.gizmo.on_update
        def _(_event: Any) -> None:
            r = vtf.SO3(np.asarray(self.gizmo.wxyz)).as_matrix()
            d = r[:, 0] / np.linalg.norm(r[:, 0])
            self._choice = d
            for cb in list(self._callbacks):
                cb(d.copy())

    def _add_labels(self) -> None:
        sc = self.server.scene
        self._alarm_label = sc.add_label(
            "/labels/alarms",
            "",
            position=(0.0, 0.75, 0.0),
            anchor="bottom-center",
            font_screen_scale=1.3,
        )
        self._eta_label = sc.add_label(
            "/labels/eta", "", position=(0.0, 0.55, 0.0), anchor="bottom-center", visible=False
        )
        self._field_label = sc.add_label(
            "/labels/field", "", position=(0.05, -0.12, 0.12), anchor="top-left"
        )
        self._force_label = sc.add_label("/labels/magnet_force", "", visible=False)
        self._legend = sc.add_label(
            "/labels/legend",
            "field: orange actual, blue target, white chosen, magenta planned path",
            position=(0.0, -0.9, 1.1),
            anchor="top-center",
            font_screen_scale=0.8,
        )
        self._arm_labels = {
            m: sc.add_label(f"/labels/{m}", m, position=(0.0, 0.0, 0.0), anchor="bottom-center")
            for m in MANIPULATORS
        }

    # ------------------------------------------------------------------------- public
    def on_direction(self, cb: Callable[[np.ndarray], None]) -> Callable[[np.ndarray], None]:
        """Register ``cb(direction)``, called with a unit vector (shape (3,)) when the gizmo turns.

        The callback must not move anything by itself: forward the choice to the console
        page, which sends ``POST /api/v1/field/target`` with the user's login and lease.
        """
        self._callbacks.append(cb)
        return cb

    @property
    def choice(self) -> np.ndarray:
        """The direction the gizmo points at now (unit vector, shape (3,))."""
        return self._choice.copy()

    def set_choice(self, direction: Sequence[float] | np.ndarray) -> None:
        """Turn the gizmo to ``direction`` (a preset chosen on the page); fires no callback."""
        d = np.asarray(direction, dtype=float)
        scale = float(np.max(np.abs(d))) if d.shape == (3,) else math.nan
        if not (scale > 0 and math.isfinite(scale)):
            raise ValueError(f"direction must be a finite non-zero vector; got {d.tolist()}")
        d = d / scale  # its norm cannot overflow (a norm of 1e200s is inf, d / inf is 0)
        self._choice = d / float(np.linalg.norm(d))
        self.gizmo.wxyz = _wxyz(rotation_x_to(self._choice))

    def restate_choice(self) -> concurrent.futures.Future:
        """Send the gizmo's orientation to every scene again, unchanged; fires no callback.

        A view-only user's browser turns its own gizmo while the proxy drops the turn
        (:mod:`app.routes.viser_proxy`): this turns it back to the operator's choice, so
        no page shows a direction the console never took.  Viser sends an orientation
        only when it changes: this sends the quaternion's negative, the same rotation.
        It runs on viser's event loop, where viser applies the gizmo's turns, so a turn
        the steering user makes at that moment is not overwritten; that user's browser,
        if dragging then, gets the orientation it last sent.  Returns the future of it."""

        async def restate() -> None:
            self.gizmo.wxyz = -np.asarray(self.gizmo.wxyz, dtype=float)

        return asyncio.run_coroutine_threadsafe(restate(), self.server.get_event_loop())

    def set_contour(self, lines_m: Sequence[np.ndarray] | None) -> None:
        """Show the 0.5 mT line as polylines (m, each of shape (K, 3)); None or no line
        hides it."""
        segs = [
            np.stack([ln[:-1], ln[1:]], axis=1)
            for ln in (np.asarray(x, dtype=np.float32).reshape(-1, 3) for x in lines_m or ())
            if len(ln) >= 2
        ]
        if not segs:
            self._contour.visible = False
            return
        with self.server.atomic():
            self._contour.points = np.concatenate(segs)
            self._contour.visible = True

    def refresh_contour(self) -> bool:
        """Draw the 0.5 mT contour (:func:`twin.magnetics.field_contour`, the planes
        through the target) for the joints last drawn, if they moved more than
        ``CONTOUR_MOVED`` since it was last drawn; whether it was.  About 40 ms: run it
        off the frame thread (:class:`SceneFeeder` does, once a second)."""
        st = self._state
        if st is None:
            return False
        q = np.array([st.joints[m] for m in MANIPULATORS], dtype=float)
        if not np.all(np.isfinite(q)):
            return False
        last = self._contour_q
        if last is not None and float(np.max(np.abs(q - last))) < CONTOUR_MOVED:
            return False
        c = magnetics.field_contour(self.cfg, q, n=CONTOUR_GRID)
        self.set_contour([ln for lines in c.planes.values() for ln in lines])
        self._contour_q = q
        return True

    def show_plan(
        self,
        plan: Mapping[str, Any] | None,
        owner: str | None = None,
        owner_login: str | None = None,
    ) -> None:
        """Show the ghost of a planned pose of both magnets with its ETA (a ``/field/plan``
        answer) for ``owner`` (the user who planned it) in their login ``owner_login``
        (the lease's ``login_tag`` for it), or hide it with None.  The ghost is hidden
        when the lease passes to another user, or to another login of its owner
        (:meth:`update`)."""
        joints = plan_joints(plan) if plan else None
        cur, cur_login = self._plan_owner, self._plan_owner_login
        theirs = (
            cur is not None
            and owner is not None
            and (cur != owner or None not in (cur_login, owner_login) and cur_login != owner_login)
        )
        if not plan and theirs:
            return  # a page drops its own ghost, not another operator's newer one
        with self.server.atomic():
            self._plan_owner = owner
            self._plan_owner_login = owner_login
            self.plan_shown = bool(plan) and joints is not None
            if not plan or joints is None:
                for g in self.ghosts.values():
                    g.base.visible = False
                self._eta_label.visible = False
                self._plan_path = None
                self._path.visible = False
                return
            for m, g in self.ghosts.items():
                self._pose_arm(g, joints[m])
                g.base.visible = True
            eta = plan_duration_s(plan)
            self._eta_label.text = "planned move" + (
                f": ETA {eta:.1f} s" if eta is not None else ""
            )
            self._eta_label.visible = True
            self._plan_path = plan_field_path(plan)
            d = _vec(plan.get("direction"))
            if (
                self._plan_path is None
                and d is not None
                and self._state
                and self._state.field_T is not None
            ):
                self._plan_path = slerp_directions(self._state.field_T, d)
            self._draw_path()

    def _draw_path(self) -> None:
        path = self._plan_path
        if path is None or len(path) < 2:
            self._path.visible = False
            return
        p = np.asarray(self._state.point_m if self._state else self.cfg.target.point_m)
        mag = (
            self._state.target_magnitude_T if self._state else None
        ) or self.cfg.target.field_magnitude_T
        pts = p + path * mag * FIELD_ARROW_M_PER_T
        self._path.points = np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)
        self._path.visible = True

    def _pose_arm(self, arm: _Arm, q: tuple[float, float, float]) -> None:
        zeta, theta, phi = q
        mech = self.cfg.manipulator.mechanism
        arm.carriage.position = (0.0, 0.0, zeta - mech.L1)
        arm.theta.wxyz = _wxyz_z(theta)
        arm.phi.wxyz = _wxyz_y(phi)
        if arm.zeta_marker is not None:
            arm.zeta_marker.position = (0.0, 0.2, zeta - mech.L1)
            zmax = self.cfg.manipulator.zeta_phi_bound.zeta_max(phi)
            arm.zeta_bound.position = (0.0, 0.2, zmax - mech.L1)
            over = zeta > zmax + 1e-4
            arm.zeta_marker.color = C_HARD if over else (20, 20, 20)

    def update(self, snapshot: Mapping[str, Any]) -> None:
        """Draw one ``/state`` snapshot (call at 30-60 Hz from a telemetry thread)."""
        lease = snapshot.get("lease")
        holder = lease.get("holder") if isinstance(lease, Mapping) else None
        tag = lease.get("login_tag") if isinstance(lease, Mapping) else None
        owner, owner_login = self._plan_owner, self._plan_owner_login
        if self.plan_shown and owner is not None and holder is not None:
            other_login = None not in (tag, owner_login) and tag != owner_login
            if holder != owner or other_login:
                self.show_plan(None)  # another operator's now: not their plan
        with self._lock:
            st = parse_snapshot(snapshot, self._state)
            self._state = st
            forces = self._forces(st)
            with self.server.atomic():
                for m, arm in self.arms.items():
                    self._pose_arm(arm, st.joints[m])
                    pos, _ = magnet_pose(self.cfg, m, st.joints[m])
                    self._arm_labels[m].position = tuple(pos + np.array([0.0, 0.3, 0.0]))
                p = st.point_m
                # what the state no longer says is not drawn as it was (a fault or a
                # restart clears the target; review 2026-12-21: the old arrow stayed)
                self._arrow_actual.visible = st.field_T is not None
                if st.field_T is not None:
                    self._arrow_actual.points = np.array(
                        [[p, p + st.field_T * FIELD_ARROW_M_PER_T]], dtype=np.float32
                    )
                    b = float(np.linalg.norm(st.field_T))
                    self._field_label.text = f"|B| {b * 1e3:.1f} mT"
                else:
                    self._field_label.text = "|B| unknown"
                n = (
                    0.0
                    if st.target_direction is None
                    else float(np.linalg.norm(st.target_direction))
                )
                self._arrow_command.visible = n > 0
                if st.target_direction is not None and n > 0:
                    mag = st.target_magnitude_T or self.cfg.target.field_magnitude_T
                    d = st.target_direction / n * mag * FIELD_ARROW_M_PER_T
                    self._arrow_command.points = np.array([[p, p + d]], dtype=np.float32)
                self._draw_force(st, forces)
                text = " | ".join(st.alarms)
                if st.mode in ("stopped", "stopping", "fault"):
                    text = (f"{st.mode.upper()}" + (f": {text}" if text else "")).strip()
                self._alarm_label.text = text
                if st.mode == "moving" and self._plan_path is not None:
                    self._draw_path()
            self.frames += 1

    def _forces(self, st: SceneState) -> np.ndarray | None:
        """Force on each magnet from the other, N, rows left, right (0.2 ms, magpylib's
        surface-charge quadrature of :func:`twin.magnetics.force_torque`), or the
        snapshot's own force on the right magnet; None for unknown joints."""
        if st.magnet_force_N is not None:
            return np.stack([-st.magnet_force_N, st.magnet_force_N])
        q = np.array([st.joints[m] for m in MANIPULATORS], dtype=float)
        if not np.all(np.isfinite(q)):
            return None
        return magnetics.force_torque(self.cfg, q).force_N

    def _draw_force(self, st: SceneState, forces: np.ndarray | None) -> None:
        if forces is None or not np.all(np.isfinite(forces)):
            self._force.visible = False
            self._force_label.visible = False
            return
        arrows = []
        for k, m in enumerate(MANIPULATORS):
            pos, _ = magnet_pose(self.cfg, m, st.joints[m])
            f = forces[k]
            n = float(np.linalg.norm(f))
            u = f / n if n > 0 else np.zeros(3)
            start = pos + FORCE_ARROW_START_M * u
            arrows.append([start, start + f * FORCE_ARROW_M_PER_N])
        self._force.points = np.array(arrows, dtype=np.float32)
        self._force.visible = True
        pull = float(np.linalg.norm(forces[1]))
        self._force_label.text = f"magnet-magnet force {pull / 1e3:.2f} kN"
        self._force_label.position = tuple(np.array(arrows[1][1], dtype=float) + (0.0, 0.08, 0.0))
        self._force_label.visible = True


def _circle_segments(r: float, n: int, *, plane: str) -> np.ndarray:
    return _arc_segments(r, (0.0, 2 * math.pi), plane=plane, z=0.0, n=n)


#: Radial growth of a limit arc per turn, m: a range of more than a turn (Theta's +-270
#: deg) is drawn as a spiral, so its ends stay apart and the overlap shows (the hard arc
#: is drawn 0.02 m out, clear of the soft one's +-0.009 m).
SPIRAL_PITCH_M = 0.012


def _arc_segments(
    r: float, rng: Sequence[float], *, plane: str, z: float, n: int = 48
) -> np.ndarray:
    """Line segments (shape (n, 2, 3)) of an arc of radius r over angles rng (rad).

    plane "xy": angle about +z from +x (theta); "zx": angle about +y from +z (phi).  A
    range wider than a turn spirals outward by :data:`SPIRAL_PITCH_M` per turn, about r.
    """
    a0, a1 = float(rng[0]), float(rng[1])
    turns = (a1 - a0) / (2 * math.pi)
    n = max(n, int(math.ceil(48 * turns)))
    a = np.linspace(a0, a1, n + 1)
    rr = np.full_like(a, r)
    if turns > 1.0:
        rr = r + SPIRAL_PITCH_M * ((a - a0) / (2 * math.pi) - turns / 2)
    if plane == "xy":
        pts = np.stack([rr * np.cos(a), rr * np.sin(a), np.full_like(a, z)], axis=1)
    else:
        pts = np.stack([rr * np.sin(a), np.zeros_like(a), rr * np.cos(a) + z], axis=1)
    return np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)


class SceneFeeder(threading.Thread):
    """A daemon thread that feeds :meth:`Scene.update` from a snapshot getter at ``rate_hz``.

    ``get_snapshot`` returns the latest ``/state`` dict (or None when there is none yet); it
    is called from this thread, so it must be cheap and thread-safe (e.g. read a reference
    the telemetry task keeps up to date).
    """

    def __init__(
        self,
        scene: Scene,
        get_snapshot: Callable[[], Mapping[str, Any] | None],
        rate_hz: float = 30.0,
    ) -> None:
        super().__init__(name="scene-feeder", daemon=True)
        self.scene = scene
        self.get_snapshot = get_snapshot
        self.period = 1.0 / rate_hz
        #: not ``_stop``: threading.Thread has a method of that name, which join() calls
        self._halt = threading.Event()
        #: the 0.5 mT contour is drawn again once a second, if the magnets moved, on a
        #: thread of its own: its 40 ms would hold up a frame
        self._contours = threading.Thread(
            target=self._draw_contours, name="scene-contour", daemon=True
        )

    def start(self) -> None:
        super().start()
        self._contours.start()

    def _draw_contours(self) -> None:
        while not self._halt.wait(CONTOUR_PERIOD_S):
            try:
                self.scene.refresh_contour()
            except Exception:  # noqa: BLE001 - a bad contour must not kill the view
                import logging

                logging.getLogger(__name__).exception("contour update failed")

    def run(self) -> None:
        next_t = time.monotonic()
        while not self._halt.is_set():
            snap = self.get_snapshot()
            if snap is not None:
                try:
                    self.scene.update(snap)
                except Exception:  # noqa: BLE001 - a bad frame must not kill the view
                    import logging

                    logging.getLogger(__name__).exception("scene update failed")
            next_t += self.period
            self._halt.wait(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 1.0:
                next_t = time.monotonic()

    def stop(self, timeout_s: float = 2.0) -> None:
        """End both threads and wait (up to ``timeout_s`` each) for the frame or contour
        they are drawing: stopped before viser is, they queue nothing on its closed
        connections."""
        self._halt.set()
        for t in (self, self._contours):
            if t.is_alive() and t is not threading.current_thread():
                t.join(timeout_s)


def start_scene(
    cfg: SuiteConfig, port: int, get_snapshot: Callable[[], Mapping[str, Any] | None] | None = None
) -> tuple[viser.ViserServer, Scene, SceneFeeder | None]:
    """Start viser on 127.0.0.1:``port`` (it moves to the next free port if busy: read
    ``server.get_port()``), answering only requests that carry the console proxy's key
    (:mod:`twin.scene_guard`), build the scene and, with a getter, the feeder thread."""
    from twin import scene_guard  # noqa: PLC0415

    scene_guard.install()  # viser has no login: only the console's proxy gets in
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        scene_guard.verify(server.get_port())
    except Exception:
        server.stop()
        raise
    scene = Scene(server, cfg)
    feeder = None
    if get_snapshot is not None:
        feeder = SceneFeeder(scene, get_snapshot)
        feeder.start()
    return server, scene, feeder
