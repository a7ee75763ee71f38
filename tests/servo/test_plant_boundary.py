"""The Plant boundary (servo.plant): the servo drives a plant through encoder readings,
drive status, torque commands and brake requests only.

Independent checks: the twin's plant behind the boundary gives the fused loop's run to
the bit (so the boundary's servo is the twin's servo, faults included), and a plant that
is not the twin's code at all (the reduced rigid model of eq. (9) integrated here in
numpy) is driven by the same servo to the tracking spec.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from servo import kernel as K
from servo.dynamics import RHO, accel_reduced, motor_angles, motor_gen_force_reduced
from servo.plant import EmbeddedPlant, Plant
from servo.sim import simulator_for
from twin import bench


def _pair(cfg, mode: str, joints=None, noise: float | None = None):
    """Two identical simulators, the second reaching its own plant through the boundary."""
    timing = (
        cfg.servo if noise is None else cfg.servo.model_copy(update={"encoder_noise_counts": noise})
    )
    a = simulator_for(cfg, mode=mode, joints=joints, timing=timing, seed=3)
    b = simulator_for(cfg, mode=mode, joints=joints, timing=timing, seed=3)
    b.attach(EmbeddedPlant(b))
    return a, b


def _same(a, b) -> None:
    for name in ("q", "qd", "z", "tau_prev", "cstate", "enc_hold", "status", "modes", "time_s"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name


def test_the_twins_plant_behind_the_boundary_is_the_fused_run_to_the_bit(suite_cfg):
    q0 = bench.reference(np.zeros(1))[0, :, :, 0]
    a, b = _pair(suite_cfg, "ctc", joints=q0, noise=0.3)
    refs = bench.reference_blocks(suite_cfg, 0.4)

    def session(sim) -> list[np.ndarray]:
        # one after the other: numba's generator of the encoder noise is the thread's
        logs = [sim.run(r).raw for r in refs]
        return logs + [sim.run(refs[0], log_every=7).raw]  # the boundary logs the same ticks

    for la, lb in zip(session(a), session(b), strict=True):
        assert np.array_equal(la, lb, equal_nan=True)
    _same(a, b)


def test_the_pid_and_the_fixtures_piston_through_the_boundary_are_the_fused_run(fixture_cfg):
    a, b = _pair(fixture_cfg, "pid")
    ref = a.hold_reference(600)
    ref[:, 0, 2, 0] += math.radians(3.0)  # an unshaped step: the PID's derivative works
    assert np.array_equal(a.run(ref).raw, b.run(ref).raw, equal_nan=True)
    _same(a, b)
    assert abs(a.q[0, 2] - ref[-1, 0, 2, 0]) < math.radians(0.75)  # it did move


@pytest.mark.parametrize(
    ("code", "value"),
    [
        (K.FAULT_ENC_FREEZE, 0.0),
        (K.FAULT_ENC_NAN, 0.0),
        (K.FAULT_ENC_JUMP, 1.0),
        (K.FAULT_AMP_OFF, 0.0),
        (K.FAULT_AMP_SAT, 0.5),
    ],
)
def test_drive_faults_through_the_boundary_are_the_fused_runs(suite_cfg, code, value):
    """What a drive reports (status bits) and what the servo does about it (BRAKE on a
    trip, the shared safety chain) cross the boundary as they act in the fused loop."""
    q0 = bench.reference(np.zeros(1))[0, :, :, 0]
    a, b = _pair(suite_cfg, "ctc", joints=q0)
    refs = bench.reference_blocks(suite_cfg, 0.3)
    logs = []
    for k, r in enumerate(refs):
        if k == 3:
            for s in (a, b):
                s.set_fault(1, 2, code, value)
        la, lb = a.run(r), b.run(r)
        assert np.array_equal(la.raw, lb.raw, equal_nan=True)
        logs.append(la.raw)
    _same(a, b)
    tripped = code != K.FAULT_AMP_SAT
    assert (a.modes == K.BRAKE).all() == tripped
    assert bool(a.status[1, 2] & K.ST_DRIVE_TRIP) == tripped
    if tripped:  # one safety chain: from the tick of the trip on, no axis has torque
        raw = np.concatenate(logs)
        status = raw[:, :, :, K.L_STATUS].astype(np.int64)
        first = int(np.argmax((status & K.ST_DRIVE_TRIP).any(axis=(1, 2))))
        assert first > 0
        assert (raw[first:, :, :, K.L_TAU_MOTOR] == 0.0).all()
        assert (raw[: first - 1, :, :, K.L_TAU_MOTOR] != 0.0).any()


class RigidPlant:
    """Not the twin: the reduced rigid model of eq. (9) (no cable, no friction, no
    magnets), with ideal amplifiers and quantized absolute encoders, integrated by RK4
    in numpy.  A stand-in for another machine behind the boundary."""

    def __init__(self, sim, joints: np.ndarray, substeps: int = 4) -> None:
        self.n_manipulators = sim.n
        self.period_s = sim.period_s
        self.p = sim.mech.copy()
        self.res = sim.motor[:, :, K.M_RES].copy()
        self.q = np.array(joints, float).reshape(sim.n, 3)
        self.qd = np.zeros_like(self.q)
        self.substeps = substeps
        self.tripped = np.zeros((sim.n, 3), dtype=bool)  # a drive reporting an invalid frame
        self.brakes_seen = np.zeros(sim.n, dtype=bool)

    def _q4(self, m: int) -> np.ndarray:
        rho = self.p[m, RHO]
        return np.array([*self.q[m], self.q[m, 1] + rho * self.q[m, 2]])

    def sense(self, enc, status, log_row) -> None:
        ang = np.empty(3)
        for m in range(self.n_manipulators):
            motor_angles(self._q4(m), self.p[m], ang)
            enc[m] = np.floor(ang / self.res[m] + 0.5) * self.res[m]
            status[m] |= np.where(self.tripped[m], K.ST_ENC_INVALID, 0)
        if log_row is not None:
            log_row[:, :, K.L_POS_LOAD] = self.q
            log_row[:, :, K.L_VEL_LOAD] = self.qd

    def actuate(self, torque_Nm, brake, log_row) -> None:
        h = self.period_s / self.substeps
        gen = np.empty(3)
        for m in range(self.n_manipulators):
            if brake[m]:  # torque off, the holding brakes on
                self.brakes_seen[m] = True
                self.qd[m] = 0.0
                continue
            motor_gen_force_reduced(np.asarray(torque_Nm[m], float), self.p[m], gen)
            q, qd, p = self.q[m], self.qd[m], self.p[m]
            for _ in range(self.substeps):
                k1 = qd, accel_reduced(q, qd, gen, p)
                x, v = q + 0.5 * h * k1[0], qd + 0.5 * h * k1[1]
                k2 = v, accel_reduced(x, v, gen, p)
                x, v = q + 0.5 * h * k2[0], qd + 0.5 * h * k2[1]
                k3 = v, accel_reduced(x, v, gen, p)
                x, v = q + h * k3[0], qd + h * k3[1]
                k4 = v, accel_reduced(x, v, gen, p)
                q = q + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
                qd = qd + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            self.q[m], self.qd[m] = q, qd
        if log_row is not None:
            log_row[:, :, K.L_TAU_CMD] = torque_Nm
            log_row[:, :, K.L_TAU_MOTOR] = np.where(np.asarray(brake)[:, None] != 0, 0.0, torque_Nm)

    def joint_state(self, q, qd) -> None:
        q[:, :3] = self.q
        q[:, 3] = self.q[:, 1] + self.p[:, RHO] * self.q[:, 2]
        qd[:, :3] = self.qd
        qd[:, 3] = self.qd[:, 1] + self.p[:, RHO] * self.qd[:, 2]


def test_the_servo_drives_a_plant_that_is_not_the_twin_to_the_tracking_spec(suite_cfg):
    """The benchmark's sines on all six joints of a rigid plant of other code: the
    computed-torque servo, its model exact here but for the friction it compensates and
    the plant lacks, tracks within the spec (0.375 mm, 0.375 deg, 0.75 deg)."""
    q0 = bench.reference(np.zeros(1))[0, :, :, 0]
    sim = simulator_for(suite_cfg, mode="ctc", joints=q0)
    plant = RigidPlant(sim, q0)
    assert isinstance(plant, Plant)
    sim.attach(plant)
    worst = np.zeros(3)
    for k, r in enumerate(bench.reference_blocks(suite_cfg, 1.0)):
        log = sim.run(r)
        if k >= 10:  # after 0.2 s
            err = np.abs(log.reference - log.position_load).max(axis=(0, 1))
            worst = np.maximum(worst, err)
    assert worst[0] < 0.375e-3
    assert worst[1] < math.radians(0.375)
    assert worst[2] < math.radians(0.75)
    # the telemetry's state is the plant's
    assert np.allclose(sim.q[:, :3], plant.q)
    assert not plant.brakes_seen.any()


def test_a_trip_reported_by_another_plant_brakes_every_axis(suite_cfg):
    sim = simulator_for(suite_cfg, mode="ctc")
    plant = RigidPlant(sim, np.zeros((2, 3)))
    sim.attach(plant)
    sim.run(sim.hold_reference(20))
    assert not plant.brakes_seen.any()
    plant.tripped[0, 1] = True
    log = sim.run(sim.hold_reference(5))
    assert (sim.modes == K.BRAKE).all()
    assert plant.brakes_seen.all()
    assert (log.torque_motor_Nm == 0.0).all()


class FailingPlant(RigidPlant):
    """A rigid plant whose link breaks after ``ticks`` exchanges, or whose phi encoder of
    the right manipulator reads NaN with no status bit from then on."""

    def __init__(self, sim, ticks: int, how: str) -> None:
        super().__init__(sim, np.zeros((sim.n, 3)))
        self.left, self.how = ticks, how
        self.commands: list[tuple[np.ndarray, np.ndarray]] = []

    def sense(self, enc, status, log_row) -> None:
        super().sense(enc, status, log_row)
        self.left -= 1
        if self.left < 0 and self.how == "raise":
            raise ConnectionError("the drives stopped answering")
        if self.left < 0 and self.how == "nan":
            enc[1, 2] = math.nan

    def actuate(self, torque_Nm, brake, log_row) -> None:
        self.commands.append((np.array(torque_Nm), np.array(brake)))
        super().actuate(torque_Nm, brake, log_row)


def test_a_plant_that_raises_is_sent_brakes_and_the_clock_stands_where_it_was(suite_cfg):
    sim = simulator_for(suite_cfg, mode="ctc")
    plant = FailingPlant(sim, 25, "raise")
    sim.attach(plant)
    with pytest.raises(ConnectionError, match="stopped answering"):
        sim.run(sim.hold_reference(40))
    assert sim.time_s == pytest.approx(25 * sim.period_s)
    torque, brake = plant.commands[-1]
    assert len(plant.commands) == 26 and (brake == 1).all() and (torque == 0.0).all()
    assert (sim.modes == K.BRAKE).all()


def test_a_nan_reading_no_drive_flagged_brakes_and_no_nan_is_sent(suite_cfg):
    """The servo never sends a command that is not a number to a plant: a NaN encoder
    reading is an invalid frame (every axis brakes); a NaN reference is a corrupt servo
    state (the same)."""
    sim = simulator_for(suite_cfg, mode="ctc")
    plant = FailingPlant(sim, 10, "nan")
    sim.attach(plant)
    sim.run(sim.hold_reference(20))
    assert all(np.isfinite(t).all() for t, _ in plant.commands)
    assert (plant.commands[-1][1] == 1).all() and (sim.modes == K.BRAKE).all()
    assert sim.status[1, 2] & K.ST_ENC_INVALID
    # a reference that is not a number
    sim = simulator_for(suite_cfg, mode="ctc")
    plant = FailingPlant(sim, 10**6, "none")
    sim.attach(plant)
    ref = sim.hold_reference(20)
    ref[10:, 0, 1, 2] = math.nan
    log = sim.run(ref)
    assert all(np.isfinite(t).all() for t, _ in plant.commands)
    assert (plant.commands[10][1] == 1).all() and not plant.commands[9][1].any()
    assert sim.status[0, 1] & K.ST_CMD_INVALID and (sim.modes == K.BRAKE).all()
    assert (log.torque_motor_Nm[10:] == 0.0).all()


def test_a_plant_of_another_shape_is_refused(suite_cfg, fixture_cfg):
    sim = simulator_for(suite_cfg, mode="ctc")
    with pytest.raises(ValueError, match="sense, actuate, joint_state"):
        sim.attach(object())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="1 manipulators; the servo 2"):
        sim.attach(EmbeddedPlant(simulator_for(fixture_cfg, mode="ctc")))
    other = RigidPlant(sim, np.zeros((2, 3)))
    other.period_s = 1e-3
    with pytest.raises(ValueError, match="period is 0.001 s"):
        sim.attach(other)
    assert sim.plant is None
    sim.attach(None)
    assert sim.plant is None


def test_the_fused_loop_is_the_one_from_before_the_boundary(suite_cfg):
    """The fused loop's state after 1 s of the benchmark's motion, against the values the
    loop of commit 994194d (one monolithic tick, before the stages) gave: the same to
    the bit here; 1e-8 allows a CPU whose compiled code fuses other products (FMA)."""
    gold = json.loads((Path(__file__).parent / "golden" / "fused_golden.json").read_text())
    sim = simulator_for(suite_cfg, mode="ctc", joints=bench.reference(np.zeros(1))[0, :, :, 0])
    for r in bench.reference_blocks(suite_cfg, 1.0):
        log = sim.run(r)
    for name, got in (("q", sim.q), ("qd", sim.qd), ("z", sim.z)):
        np.testing.assert_allclose(got, gold[name], rtol=0, atol=1e-8, err_msg=name)
    np.testing.assert_allclose(log.torque_motor_Nm[-1], gold["torque_motor_Nm"], rtol=0, atol=1e-6)
