"""Benchmark of the twin's speed against a hand-written scipy peer (issue #8, item 1).

The twin: both manipulators of the suite, full plants (cable stretch, LuGre friction,
amplifier table, quantized encoders) with the magnetic interaction, both servos (CTC +
C(z)) at 2 kHz, following a navigation-like reference on all six joints.  The magnetic
surrogate is refreshed as in the live loop (:class:`twin.live.MagneticCoupling`).

The peer: the same closed loop as an engineer would write it by hand: the controller in
Python at each servo tick, the plant ODE (the same equations, bristle states included)
integrated over each tick by ``scipy.integrate.solve_ivp`` (RK45), the magnetic torque
held over the planner period.  Both run on one core.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.integrate import solve_ivp

from servo import dynamics as D
from servo import kernel as K
from servo.sim import simulator_for
from twin.config import SuiteConfig
from twin.live import MagneticCoupling

#: how often the worker takes the recording's columns, s of simulated time (app.worker)
RECORD_CHUNK_S = 0.25

#: a navigation-like reference: every joint a slow sine (amplitude, frequency)
AMPLITUDES = np.array([0.02, 0.5, 0.35])  # m, rad, rad
FREQUENCIES = np.array([0.1, 0.13, 0.17])  # Hz


def reference(t: np.ndarray) -> np.ndarray:
    """Reference (len(t), 2, 3, 3): position, velocity, acceleration of all six joints."""
    w = 2 * math.pi * FREQUENCIES
    ref = np.empty((t.size, 2, 3, 3))
    base = np.array([0.05, 0.0, 0.0])
    for m, sign in enumerate((1.0, -1.0)):
        ph = w[None, :] * t[:, None]
        ref[:, m, :, 0] = base + sign * AMPLITUDES * np.sin(ph)
        ref[:, m, :, 1] = sign * AMPLITUDES * w * np.cos(ph)
        ref[:, m, :, 2] = -sign * AMPLITUDES * w**2 * np.sin(ph)
    return ref


def reference_path(cfg: SuiteConfig, seconds: float):
    """The benchmark's sines as the twin takes a reference: PVT points every planner
    period, sampled by the compiled cubic Hermite at the servo ticks
    (:class:`twin.live.PVTPath`, as the live loop samples a field plan)."""
    from twin.live import PVTPath  # noqa: PLC0415 - the twin is big

    tk = np.arange(0.0, seconds + 2 * cfg.servo.planner_period_s, cfg.servo.planner_period_s)
    knots = reference(tk)
    return PVTPath(tk, knots[:, :, :, 0].reshape(-1, 6), knots[:, :, :, 1].reshape(-1, 6))


def twin_speed(cfg: SuiteConfig, seconds: float = 20.0) -> dict:
    """Real-time factor of the compiled twin over ``seconds`` of simulated time: the
    magnetic coupling refreshed and the reference sampled from its PVT points at every
    planner block, both servos and plants at the servo rate (no logging, no supervision:
    :func:`live_twin_speed` has those)."""
    sim = simulator_for(cfg, mode="ctc", joints=reference(np.zeros(1))[0, :, :, 0])
    coupling = MagneticCoupling(cfg, sim)
    block = int(round(cfg.servo.planner_period_s / cfg.servo.period_s))
    n_blocks = int(round(seconds / (block * cfg.servo.period_s)))
    path = reference_path(cfg, seconds)
    ref = np.empty((block, 2, 3, 3))
    # warm up (numba's compilation is cached on disk, its loading is not timed)
    sim.run(sim.hold_reference(block), log_every=0)
    coupling.refresh(force=True)
    path.fill(0.0, cfg.servo.period_s, ref)
    sim.time_s = 0.0
    refreshes = 0
    t0 = time.perf_counter()
    for _ in range(n_blocks):
        refreshes += coupling.refresh()
        path.fill(sim.time_s, cfg.servo.period_s, ref)
        sim.run(ref, log_every=0)
    wall = time.perf_counter() - t0
    sim_s = n_blocks * block * cfg.servo.period_s
    err = np.abs(sim.joint_positions - reference(np.array([sim.time_s]))[0, :, :, 0])
    return {
        "simulated_s": sim_s,
        "wall_s": wall,
        "real_time_factor": sim_s / wall,
        "surrogate_refreshes": refreshes,
        "final_tracking_error": err.tolist(),
    }


def live_twin_speed(cfg: SuiteConfig, seconds: float = 20.0) -> dict:
    """Real-time factor of the live twin as the console's worker steps it
    (:meth:`twin.live.LiveTwin.advance`, one planner block a call): the same motion as
    :func:`twin_speed` plus what the live loop adds at each block, the full-rate log
    and recording columns, the supervision (encoders, following error, hard limits,
    saturation), the standstill and progress checks."""
    from twin.live import LiveTwin  # noqa: PLC0415 - the twin is big

    twin = LiveTwin(cfg, joints=reference(np.zeros(1))[0, :, :, 0])
    twin.warm_up()
    block = twin.planner_ticks
    n_blocks = int(round(seconds / (block * cfg.servo.period_s)))
    path = reference_path(cfg, seconds + twin.time_s)
    twin.motion, twin.mode = path, "moving"
    every = max(1, int(round(RECORD_CHUNK_S / cfg.servo.planner_period_s)))
    t0 = time.perf_counter()
    for k in range(n_blocks):
        twin.advance(block)
        if k % every == every - 1:
            twin.recording_chunk()  # as often as the worker takes it for the recorder
    wall = time.perf_counter() - t0
    sim_s = n_blocks * block * cfg.servo.period_s
    return {
        "simulated_s": sim_s,
        "wall_s": wall,
        "real_time_factor": sim_s / wall,
        "mode": twin.mode,
        "alarms": list(twin.alarms),
    }


def reference_blocks(cfg: SuiteConfig, seconds: float) -> list[np.ndarray]:
    """The benchmark's sines as the kernel takes them: one array per planner block of
    servo ticks (:func:`reference` at each tick), ``seconds`` of them."""
    block = int(round(cfg.servo.planner_period_s / cfg.servo.period_s))
    n_blocks = int(round(seconds / (block * cfg.servo.period_s)))
    ticks = cfg.servo.period_s * np.arange(1, n_blocks * block + 1)
    return [reference(ticks[k * block : (k + 1) * block]) for k in range(n_blocks)]


def kernel_speed(cfg: SuiteConfig, seconds: float = 20.0) -> dict:
    """Real-time factor of the kernel alone (magnetic surrogate held)."""
    sim = simulator_for(cfg, mode="ctc", joints=reference(np.zeros(1))[0, :, :, 0])
    refs = reference_blocks(cfg, seconds)
    sim.run(sim.hold_reference(refs[0].shape[0]), log_every=0)
    t0 = time.perf_counter()
    for r in refs:
        sim.run(r, log_every=0)
    wall = time.perf_counter() - t0
    sim_s = sum(r.shape[0] for r in refs) * cfg.servo.period_s
    return {"simulated_s": sim_s, "wall_s": wall, "real_time_factor": sim_s / wall}


def boundary_speed(cfg: SuiteConfig, seconds: float = 2.0) -> dict:
    """Real-time factor of the servo driving the twin's plant through the Plant boundary
    (servo.plant.EmbeddedPlant, one exchange per tick from Python: the path of a real
    drive's adapter, MNS_PLANT=boundary), on the kernel benchmark's motion; with the
    largest difference from the fused kernel's final state (0: the same run)."""
    from servo.plant import EmbeddedPlant  # noqa: PLC0415

    q0 = reference(np.zeros(1))[0, :, :, 0]
    fused = simulator_for(cfg, mode="ctc", joints=q0)
    sim = simulator_for(cfg, mode="ctc", joints=q0)
    sim.attach(EmbeddedPlant(sim))
    refs = reference_blocks(cfg, seconds)
    for r in refs:
        fused.run(r, log_every=0)
    t0 = time.perf_counter()
    for r in refs:
        sim.run(r, log_every=0)
    wall = time.perf_counter() - t0
    sim_s = sum(r.shape[0] for r in refs) * cfg.servo.period_s
    return {
        "simulated_s": sim_s,
        "wall_s": wall,
        "real_time_factor": sim_s / wall,
        "tick_us": wall / sum(r.shape[0] for r in refs) * 1e6,
        "difference_from_fused": float(np.abs(sim.q - fused.q).max()),
    }


def coupling_error(cfg: SuiteConfig, seconds: float = 10.0) -> dict:
    """Largest error of the magnetic torques the kernel used (the refreshed surrogate)
    against the full model (6 Gauss points), after every planner block of the benchmark's
    motion; absolute (N, N·m, N·m) and as a share of each motor's rated torque."""
    from twin.magnetics import joint_torques  # noqa: PLC0415

    sim = simulator_for(cfg, mode="ctc", joints=reference(np.zeros(1))[0, :, :, 0])
    coupling = MagneticCoupling(cfg, sim)
    coupling.refresh(force=True)
    block = int(round(cfg.servo.planner_period_s / cfg.servo.period_s))
    mech = cfg.manipulator.mechanism
    ratio = np.array(
        [mech.N_Z * mech.P, mech.N_T1 * mech.N_T2, mech.N_P * mech.r_phi / mech.r_alpha]
    )
    rated = np.array(
        [cfg.manipulator.joints[j].motor.rated_torque_Nm for j in ("zeta", "theta", "phi")]
    )
    worst = np.zeros(3)
    for _ in range(int(round(seconds / (block * cfg.servo.period_s)))):
        t = sim.time_s + cfg.servo.period_s * np.arange(1, block + 1)
        sim.run(reference(t), log_every=0)
        q = sim.joint_positions
        err = np.abs(sim.external_torques(q.reshape(-1)) - joint_torques(cfg, q)).max(axis=0)
        worst = np.maximum(worst, err)
        coupling.refresh()
    return {"max_error": worst.tolist(), "max_error_pct_of_rated_motor_torque":
            (100 * worst / ratio / rated).tolist()}  # fmt: skip


# --- the peer ----------------------------------------------------------------------------
def peer_speed(cfg: SuiteConfig, seconds: float = 0.2) -> dict:
    """Real-time factor of the scipy ``solve_ivp`` peer over ``seconds``."""
    sim = simulator_for(cfg, mode="ctc", joints=reference(np.zeros(1))[0, :, :, 0])
    coupling = MagneticCoupling(cfg, sim)
    coupling.refresh(force=True)
    n = sim.n
    Ts = cfg.servo.period_s
    mech, fric, motor, ctrl = sim.mech, sim.fric, sim.motor, sim.ctrl
    # the model's own Python bodies (the kernel compiles the same ones)
    mass_t = D.mass_entries_trig.py_func
    bias_tt = D.bias_terms_trig.py_func

    def mass_e(q, p):  # D.mass_entries, whose own body calls the compiled one
        return mass_t(math.sin(q[2]), math.cos(q[2]), p)

    def bias_t(q, qd, p):  # D.bias_terms, the same
        trig = (math.sin(q[2]), math.cos(q[2]), math.sin(q[1]), math.cos(q[1]))
        return bias_tt(q, qd, p, *trig)

    mass_r = D.mass_reduced.py_func
    bias_r = D.bias_reduced.py_func
    to_motor = D.motor_from_gen_force_reduced.py_func
    x = np.concatenate([sim.q.reshape(-1), sim.qd.reshape(-1), np.zeros(3 * n)])
    w = np.zeros((n, 3, 3))  # C(z) states
    res = motor[:, :, K.M_RES]

    def friction(z, v, p_f):
        g = p_f[K.F_FC_POS] + (p_f[K.F_FS_POS] - p_f[K.F_FC_POS]) * math.exp(
            -((v / p_f[K.F_VS]) ** 2)
        )
        zdot = v - p_f[K.F_SIG0] * abs(v) * z / g
        return p_f[K.F_SIG0] * z + p_f[K.F_SIG1] * zdot + p_f[K.F_FV_POS] * v, zdot

    def rhs(_t, xx, tau, ext):
        q = xx[: 4 * n].reshape(n, 4)
        qd = xx[4 * n : 8 * n].reshape(n, 4)
        z = xx[8 * n :].reshape(n, 3)
        dq = qd.copy()
        dqd = np.empty((n, 4))
        dz = np.empty((n, 3))
        for m in range(n):
            p = mech[m]
            cv = [p[D.NZP] * qd[m, 0], p[D.NT] * qd[m, 1], p[D.NP] * (qd[m, 3] - qd[m, 1])]
            f = np.empty(3)
            for j in range(3):
                f[j], dz[m, j] = friction(z[m, j], cv[j], fric[m, j])
            q_theta = p[D.NT] * (tau[m, 1] - f[1]) + (1 - p[D.NP]) * tau[m, 2] + p[D.NP] * f[2]
            Q = np.array([
                p[D.NZP] * (tau[m, 0] - f[0]) + ext[m, 0],
                q_theta + ext[m, 1],
                ext[m, 2],
                p[D.NP] * (tau[m, 2] - f[2]),
            ])  # fmt: skip
            mzz, mzp, mtt, mta, mpp, maa = mass_e(q[m], p)
            M = np.array([[mzz, 0, mzp, 0], [0, mtt, 0, mta], [mzp, 0, mpp, 0], [0, mta, 0, maa]])
            b = np.array(bias_t(q[m], qd[m], p))
            dqd[m] = np.linalg.solve(M, Q - b)
        return np.concatenate([dq.reshape(-1), dqd.reshape(-1), dz.reshape(-1)])

    n_ticks = int(round(seconds / Ts))
    block = int(round(cfg.servo.planner_period_s / Ts))
    t0 = time.perf_counter()
    for k in range(n_ticks):
        if k % block == 0:
            ext = sim.external_torques(x[: 4 * n].reshape(n, 4)[:, :3].reshape(-1))
        r = reference(np.array([(k + 1) * Ts]))[0]
        q = x[: 4 * n].reshape(n, 4)
        tau = np.empty((n, 3))
        for m in range(n):
            p = mech[m]
            ang = np.array(
                [p[D.NZP] * q[m, 0], p[D.NT] * q[m, 1], p[D.NP] * q[m, 3] + (1 - p[D.NP]) * q[m, 1]]
            )
            enc = np.floor(ang / res[m] + 0.5) * res[m]
            qm = np.array([enc[0] / p[D.NZP], enc[1] / p[D.NT], 0.0])
            qm[2] = (enc[2] - qm[1]) / (p[D.NP] * p[D.RHO])
            acc = np.empty(3)
            for j in range(3):
                c = ctrl[m, j]
                e = r[m, j, 0] - qm[j]
                y = c[K.C_B0] * e + w[m, j, 0]
                w[m, j, 0] = c[K.C_B1] * e - c[K.C_A1] * y + w[m, j, 1]
                w[m, j, 1] = c[K.C_B2] * e - c[K.C_A2] * y + w[m, j, 2]
                w[m, j, 2] = c[K.C_B3] * e - c[K.C_A3] * y
                acc[j] = r[m, j, 2] + y
            Mr = np.empty((3, 3))
            br = np.empty(3)
            mass_r(qm, p, Mr)
            bias_r(qm, r[m, :, 1], p, br)
            g = Mr @ acc + br - (1 - ctrl[m, 0, K.C_TMEST]) * ext[m]
            u = np.empty(3)
            to_motor(g, p, u)
            tau[m] = np.clip(u, -motor[m, :, K.M_PEAK], motor[m, :, K.M_PEAK])
        sol = solve_ivp(rhs, (0.0, Ts), x, args=(tau, ext), method="RK45", rtol=1e-6, atol=1e-9)
        x = sol.y[:, -1]
    wall = time.perf_counter() - t0
    sim_s = n_ticks * Ts
    q = x[: 4 * n].reshape(n, 4)[:, :3]
    err = np.abs(q - reference(np.array([sim_s]))[0, :, :, 0])
    return {
        "simulated_s": sim_s,
        "wall_s": wall,
        "real_time_factor": sim_s / wall,
        "final_tracking_error": err.tolist(),
    }


def median_run(runs: list[dict]) -> dict:
    """The run of median real-time factor (the lower middle one of an even number), with
    every run's factor (``real_time_factors``, in the order run) and their range."""
    rtf = [r["real_time_factor"] for r in runs]
    mid = sorted(range(len(runs)), key=rtf.__getitem__)[(len(runs) - 1) // 2]
    return dict(runs[mid], real_time_factors=rtf, real_time_factor_range=[min(rtf), max(rtf)])


def bench(
    cfg: SuiteConfig, seconds: float = 20.0, peer_seconds: float = 0.2, repeats: int = 5
) -> dict:
    """All twin-speed figures with the ratio to the peer.

    The twin, the live twin's loop and the kernel alone are each timed ``repeats``
    times, one of each in turn (so a slow spell of a shared machine meets all three),
    and reported as the run of median factor with the range: one run of 20 simulated
    seconds is 0.1 s of wall time, which one hiccup of the machine can halve.  The
    peer, at about 0.3x, takes long enough to be timed once."""
    runs: dict[str, list[dict]] = {
        "twin": [], "live_twin": [], "kernel_only": [], "through_boundary": []
    }  # fmt: skip
    for _ in range(max(1, int(repeats))):
        runs["twin"].append(twin_speed(cfg, seconds))
        runs["live_twin"].append(live_twin_speed(cfg, seconds))
        runs["kernel_only"].append(kernel_speed(cfg, seconds))
        runs["through_boundary"].append(boundary_speed(cfg, min(seconds, 2.0)))
    twin, live, kern, bnd = (
        median_run(runs[k]) for k in ("twin", "live_twin", "kernel_only", "through_boundary")
    )
    peer = peer_speed(cfg, peer_seconds)
    return {
        "twin": twin,
        "live_twin": live,
        "coupling_error": coupling_error(cfg),
        "kernel_only": kern,
        "through_boundary": bnd,
        "peer_solve_ivp": peer,
        "ratio_twin_to_peer": twin["real_time_factor"] / peer["real_time_factor"],
    }


def plan_speed(cfg: SuiteConfig, directions, rounds: int = 3, moving_after_s: float = 0.5) -> dict:
    """Field plans alone, in one thread at rest: how long the console's planning thread
    needs for ``directions`` (the live benchmark's targets, app.loadbench; the live
    figure, beside a loaded loop, adds what the loop and the web server take from it).

    The ``directions`` in turn, ``rounds`` times, each planned twice:
    from where the previous move came to rest, and ``moving_after_s`` into the previous
    move, joining it 0.1 s ahead (as the worker plans a target that replaces a move).
    The first round's first plan is a warm-up and not counted.  Wall and CPU time of
    :meth:`twin.live.FieldPlanner.plan` only."""
    from twin.live import LiveTwin, Unreachable  # noqa: PLC0415 - the twin is big

    tw = LiveTwin(cfg)
    tw.advance(1)
    tw.warm_up()
    per = float(tw.period_s)
    rest: list[float] = []
    moving: list[float] = []
    cpu: list[float] = []
    etas: list[float] = []
    refused = 0
    still = 0

    def timed(d, start, is_moving: bool) -> dict | None:
        nonlocal refused
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            p = tw.planner.plan(d, None, None, start=start)
        except Unreachable:
            p = None
            refused += 1
        c1 = time.thread_time()  # inside the wall interval: CPU <= wall
        wall = time.perf_counter() - t0
        cpu.append(c1 - c0)
        (moving if is_moving else rest).append(wall)
        return p

    for r in range(rounds):
        for i, d in enumerate(directions):
            p = timed(d, tw.planning_start(0.0), False)
            if r == 0 and i == 0:
                rest.clear()
                cpu.clear()
            if p is None:
                continue
            etas.append(float(p["duration_s"]))
            tw.start_plan(p)
            tw.advance(max(1, round(moving_after_s / per)))
            nxt = directions[(i + 1) % len(directions)]
            # measured, not started: the move goes on to its end
            start = tw.planning_start(0.1)
            still += not np.any(start.v != 0.0)  # the move ended already: say so
            timed(nxt, start, True)
            tw.advance(max(1, round((float(p["duration_s"]) + 0.2) / per)))

    def stats(x: list[float]) -> dict:
        a = np.asarray(x) if x else np.zeros(1)
        return {"n": len(x), "median_s": float(np.median(a)),
                "p95_s": float(np.percentile(a, 95)), "max_s": float(a.max())}  # fmt: skip

    return {
        "name": "plan",
        "from_rest": stats(rest),
        "while_moving": stats(moving),
        "cpu_share": float(sum(cpu) / max(sum(rest) + sum(moving), 1e-12)),
        "eta_median_s": float(np.median(etas)) if etas else None,
        "refused": refused,
        "while_moving_but_at_rest": still,
    }


#: the fault catalogue's moves (tests/app/test_fault_catalogue.py takes them from here):
#: turns of 90 deg and more between the axes, each reachable at 80 mT
RETARGET_DIRECTIONS = ((0.0, 1.0, 0.0), (-1.0, 0.0, 0.3), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0))


def retarget_sweep(cfg: SuiteConfig, directions, fractions: int = 10, lead_s: float = 0.1) -> dict:
    """Mid-move retargets: how many a clinician's change of mind gets refused.

    From home and from the goal of each of ``directions``, each ordered pair (first,
    second) of ``directions``: the move to ``first`` is started, and at ``fractions``
    moments spread over it (5 % to 95 % of its duration) ``second`` is planned ``lead_s``
    ahead, as the worker plans a target that replaces a move.  Counts the plans refused
    because the stop that joins them would leave the limits (``refused_seam``), refused
    for the second target itself (``refused_other``), and made."""
    from twin.live import LiveTwin, SeamUnreachable, Unreachable  # noqa: PLC0415 - big

    per = float(cfg.servo.period_s)
    starts = [np.zeros(6)]
    for d in directions:
        tw = LiveTwin(cfg)
        try:
            starts.append(np.asarray(tw.plan_field(d)["joints"][-1], float))
        except Unreachable:
            continue
    count = {"tried": 0, "made": 0, "refused_seam": 0, "refused_other": 0}
    seam_refusals: list[dict] = []
    for s0 in starts:
        for i, first in enumerate(directions):
            for j, second in enumerate(directions):
                if i == j:
                    continue
                tw = LiveTwin(cfg, joints=s0.reshape(2, 3))
                try:
                    tw.start_plan(tw.plan_field(first))
                except Unreachable:
                    continue
                t_start = tw.time_s
                duration = float(tw.eta_end or t_start) - t_start
                for frac in np.linspace(0.05, 0.95, fractions):
                    n = int(round((t_start + frac * duration - tw.time_s) / per))
                    if n > 0:
                        tw.advance(n)
                    count["tried"] += 1
                    try:
                        tw.planner.plan(second, start=tw.planning_start(lead_s))
                        count["made"] += 1
                    except SeamUnreachable:
                        count["refused_seam"] += 1
                        seam_refusals.append(
                            {"start": s0.round(4).tolist(), "first": list(first),
                             "second": list(second), "fraction": round(float(frac), 3)}
                        )  # fmt: skip
                    except Unreachable:
                        count["refused_other"] += 1
    return {"name": "retarget", "starts": len(starts), **count, "seam_refusals": seam_refusals}
