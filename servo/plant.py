"""The Plant boundary: what the servo sends to the drives and reads back, each period.

The servo of :mod:`servo.kernel` (stiff joint estimates, computed torque with C(z) or
the PID, the amplifier-table inverse) meets the machine in two exchanges per servo
period Ts, as a servo does with its drives over a cyclic fieldbus:

1. :meth:`Plant.sense`: the absolute motor encoders (motor rad) and the drives' status
   bits (:data:`servo.kernel.ST_DRIVE_TRIP` and the rest), sampled at the period's start;
2. :meth:`Plant.actuate`: the motor torque commands (N·m, what the amplifiers are asked
   for, before their own gain table) and the brake requests, held for the period; the
   call returns when the next period starts.

Nothing else crosses: the servo never reads the plant's state.  The simulated twin is
the embedded default: :meth:`servo.sim.Simulator.run` without a plant fuses servo and
plant in one compiled loop (the benchmark's speed); with a plant attached
(:meth:`servo.sim.Simulator.attach`) it runs the same compiled servo, tick by tick,
against that plant.  :class:`EmbeddedPlant` is the twin's own plant behind the boundary:
a run through it is the fused run to the bit (``tests/servo/test_plant_boundary.py``), which is
what makes the boundary's servo the twin's servo.  A real drive's adapter implements
:class:`Plant` the same way (its :meth:`~Plant.actuate` waits for the bus cycle).

A tick through the boundary costs three dispatches of the compiled kernel from Python
(11 µs against the fused loop's 1.4 µs, 45x real time: ``twin.bench.boundary_speed``):
ample at 1x real time (Ts = 500 µs), not a simulator's speed.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from servo import kernel as K

if TYPE_CHECKING:
    from servo.sim import Simulator


@runtime_checkable
class Plant(Protocol):
    """The drives and the mechanism of n manipulators, three joints each (zeta, theta,
    phi), as the servo sees them.

    Log rows: ``log_row`` (n, 3, servo.kernel.NLOG) or None.  The servo fills its own
    channels (reference, joint estimate, L_TAU_CMD: the command it sent); a plant fills
    what it knows: L_TAU_CMD (the command as its drives took it, clipped), L_TAU_MOTOR,
    L_FRICTION, L_STATUS, and L_POS_LOAD, L_VEL_LOAD, which the live loop's supervision
    reads (the limits, the standstill): a machine without load encoders gives the stiff
    estimate from its motor encoders there.  Every value written must be finite.
    """

    n_manipulators: int
    period_s: float

    def sense(self, enc: np.ndarray, status: np.ndarray, log_row: np.ndarray | None) -> None:
        """Sample the absolute motor encoders into ``enc`` (n, 3), motor rad, and OR the
        drives' status bits (servo.kernel.ST_*) into ``status`` (n, 3) int64."""
        ...

    def actuate(self, torque_Nm: np.ndarray, brake: np.ndarray, log_row: np.ndarray | None) -> None:
        """Command the motor torques ``torque_Nm`` (n, 3), N·m, for one servo period;
        where ``brake`` (n,) is nonzero that manipulator's drives deliver no torque and
        hold their brakes.  A drive's own trip (an encoder or power-stage fault) brakes
        every axis whatever the command (one safety chain).  A command that is not a
        finite number (the servo's state corrupt, e.g. from a NaN encoder reading) is
        such a trip: no torque, brakes on, ST_CMD_INVALID reported, never sent on to
        an amplifier.  Returns at the next period's start; should it raise instead, the
        live loop faults (the drives' own bus watchdog must then stop them)."""
        ...

    def joint_state(self, q: np.ndarray, qd: np.ndarray) -> None:
        """The plant's best knowledge of its state for the console (telemetry, the field
        at the target): ``q``, ``qd`` (n, 4), zeta, theta, phi, alpha in m and rad and
        their rates.  Not the servo's input."""
        ...


class EmbeddedPlant:
    """The simulated twin's plant of ``sim`` (its mechanism, friction, cable, drives and
    encoders, the arrays the fused loop steps), behind the Plant boundary.

    It steps the kernel's plant stages alone (STAGE_SENSE, STAGE_ACTUATE) on the
    simulator's own plant state, so a simulator with it attached is its unattached self,
    reached through the boundary.
    """

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim
        self.n_manipulators = sim.n
        self.period_s = sim.period_s
        self._no_ref = np.zeros((1, sim.n, 3, 3))
        self._log = np.zeros((1, sim.n, 3, K.NLOG))

    def _stage(self, stages: int, seed: int, io: tuple, log_row: np.ndarray | None) -> None:
        log = self._log if log_row is None else log_row[None]
        self.sim._kernel(1, self._no_ref, log, 0 if log_row is None else 1, seed, stages, io)

    def sense(self, enc: np.ndarray, status: np.ndarray, log_row: np.ndarray | None) -> None:
        s = self.sim
        self._stage(K.STAGE_SENSE, s._take_seed(), (enc, status, s.u_io, s.brake_io), log_row)

    def actuate(self, torque_Nm: np.ndarray, brake: np.ndarray, log_row: np.ndarray | None) -> None:
        s = self.sim
        self._stage(K.STAGE_ACTUATE, -1, (s.enc_io, s.status, torque_Nm, brake), log_row)

    def joint_state(self, q: np.ndarray, qd: np.ndarray) -> None:
        q[...] = self.sim.q
        qd[...] = self.sim.qd


def check_plant(plant: object, n: int, period_s: float) -> Plant:
    """``plant`` if it is a Plant of ``n`` manipulators at the servo period ``period_s``;
    else ValueError naming what is wrong."""
    if not isinstance(plant, Plant):
        raise ValueError(
            f"a plant needs sense, actuate, joint_state, n_manipulators and period_s; "
            f"got {type(plant).__name__}"
        )
    if plant.n_manipulators != n:
        raise ValueError(f"the plant has {plant.n_manipulators} manipulators; the servo {n}")
    try:
        same = abs(float(plant.period_s) - period_s) <= 1e-12
    except (TypeError, ValueError):
        same = False
    if not same:
        raise ValueError(f"the plant's period is {plant.period_s} s; the servo's {period_s} s")
    return plant


#: the plant choices of :func:`plant_for` besides a ``module:factory``
EMBEDDED, BOUNDARY = "embedded", "boundary"


def load_factory(spec: str) -> Callable[[Simulator], object]:
    """The ``factory`` of a ``module:factory`` plant, imported (not called: it may open
    a connection to the drives); ValueError naming what is wrong."""
    mod_name, sep, attr = spec.partition(":")
    if not sep or not mod_name or not attr:
        raise ValueError(
            f"plant must be {EMBEDDED!r}, {BOUNDARY!r} or 'module:factory'; got {spec!r}"
        )
    try:
        factory = getattr(importlib.import_module(mod_name), attr)
    except Exception as exc:  # noqa: BLE001 - whatever its import raised, in one line
        raise ValueError(f"plant {spec!r} cannot be loaded: {exc}") from exc
    if not callable(factory):
        raise ValueError(f"plant {spec!r}: not a factory (a callable of the simulator)")
    return factory


def plant_for(spec: str, sim: Simulator) -> Plant | None:
    """The plant ``sim``'s servo drives, by name: ``embedded`` (None: the twin's plant
    fused with the servo, the default), ``boundary`` (the twin's plant through the
    boundary, tick by tick: the path a real drive's adapter takes), or
    ``module:factory``, ``factory(sim)`` returning a :class:`Plant` (a drive adapter).
    ValueError naming what is wrong."""
    if spec == EMBEDDED:
        return None
    if spec == BOUNDARY:
        return EmbeddedPlant(sim)
    factory = load_factory(spec)
    try:
        plant = factory(sim)
    except Exception as exc:  # noqa: BLE001 - a drive that does not answer, say
        raise ValueError(f"plant {spec!r}: its factory failed: {exc}") from exc
    return check_plant(plant, sim.n, sim.period_s)
