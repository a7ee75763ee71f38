"""The compiled inner loop: servo controllers and full plants of n manipulators.

One call of :func:`run` advances every manipulator by ``n_ticks`` servo periods.  Per
tick and manipulator:

1. the absolute motor encoders are read (quantized, optionally noisy or faulted);
2. joint positions follow from them under the stiff assumption (Sec. IV);
3. the controller computes motor torques: computed torque, eq. (10), with the linear
   loop C(z) (mode ``CTC``), a parallel PID (``PID``), a given torque (``TORQUE``) or
   torque off with the holding brakes on (``BRAKE``);
4. the amplifier delivers the commanded torque times its gain table, saturated;
5. the full plant of eqs. (4)-(7) (cable stretch included) advances ``substeps`` RK4
   steps, with LuGre friction at each motor shaft updated exactly for the bristle state
   (exponential update at frozen velocity) and held over the sub-step, and with the
   magnetic joint torques of a first-order surrogate ``T0 + J (q_all - q_lin)`` at the
   joints of the tick's start (held over its sub-steps, as the torque command is).

Steps 1, 4 and 5 are the plant's (the drives and the mechanism), 2 and 3 the servo's;
they meet only at the Plant boundary (:mod:`servo.plant`), and each side can run alone
(``stages``), so that the servo that drives the twin can drive another plant.

Everything is preallocated; nothing in the loop allocates or calls Python.  Array layouts
are given by the index constants below; :mod:`servo.sim` builds them from configs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from servo import dynamics as _dynamics_module
from servo.dynamics import (
    CDAMP,
    NP,
    NT,
    NZP,
    RALPHA,
    RHO,
    RPHI,
    bias_reduced,
    bias_terms_trig,
    joints_from_motors,
    mass_entries_trig,
    mass_reduced,
    motor_angles,
    motor_from_gen_force_reduced,
    spring_torque,
)
from servo.numba_cache import invalidate_on_change

# controller modes
CTC, PID, TORQUE, BRAKE = 0, 1, 2, 3

# friction parameters, fric[m, j, :]
(
    F_FC_POS,
    F_FC_NEG,
    F_FS_POS,
    F_FS_NEG,
    F_FV_POS,
    F_FV_NEG,
    F_VS,
    F_SIG0,
    F_SIG1,
    F_BACKDRIVE,
    F_RIPPLE,
    F_RIPPLE_PERIOD,
    F_LOADCOEF,
    F_BRAKE,
) = range(14)
NFRIC = 14

# motor / amplifier parameters, motor[m, j, :]
NTAB = 8
M_PEAK, M_RES, M_NTAB = 0, 1, 2
M_TAB_T = 3
M_TAB_R = M_TAB_T + NTAB
M_CTAB_R = M_TAB_R + NTAB  # the controller's (identified) table, same torques
M_JUMP = M_CTAB_R + NTAB  # largest plausible encoder change in one servo period, motor rad
NMOTOR = M_JUMP + 1

# controller parameters, ctrl[m, j, :]
(
    C_B0,
    C_B1,
    C_B2,
    C_B3,
    C_A1,
    C_A2,
    C_A3,
    C_KP,
    C_KI,
    C_KD,
    C_TAUD,
    C_ILIM,
    C_FC_POS,
    C_FC_NEG,
    C_FV_POS,
    C_FV_NEG,
    C_FCOMP,
    C_TMEST,
    C_VEPS,
) = range(19)
NCTRL = 19

# controller state, cstate[m, j, :]
S_W1, S_W2, S_W3, S_INT, S_DF, S_EPREV = range(6)
NCSTATE = 6

# log channels, log[k, m, j, :]
(
    L_REF,
    L_POS_MOTOR,
    L_POS_LOAD,
    L_TAU_CMD,
    L_TAU_MOTOR,
    L_VEL_LOAD,
    L_FRICTION,
    L_VEL_REF,
    L_STATUS,
) = range(9)
NLOG = 9

# the stages of a tick (``stages`` of :func:`run`, OR-ed): the drives' encoders (the
# plant), the servo, the drives' amplifiers and the mechanism (the plant).  They meet
# only in ``enc_io`` (encoder readings, motor rad) and the drives' ``status`` (plant to
# servo), and ``u_io`` (torque commands, N·m) and ``brake_io`` (servo to plant): the
# Plant boundary of :mod:`servo.plant`.  ALL is the embedded twin, fused in one loop.
STAGE_SENSE, STAGE_SERVO, STAGE_ACTUATE = 1, 2, 4
STAGE_ALL = STAGE_SENSE | STAGE_SERVO | STAGE_ACTUATE

# faults, fault[m, j, :]: code and value
FAULT_NONE, FAULT_ENC_FREEZE, FAULT_ENC_JUMP, FAULT_ENC_NAN, FAULT_AMP_OFF, FAULT_AMP_SAT = range(6)

# status bits, status[m, j], OR-ed over a run: what the drives report
# (an absolute encoder's frame counter stops / its frame is invalid; the amplifier's
# fault output; the commanded torque clipped at the amplifier's peak)
ST_ENC_STALE, ST_ENC_INVALID, ST_AMP_FAULT, ST_AMP_SATURATED, ST_ENC_JUMP = 1, 2, 4, 8, 16
#: the controller's torque command was not a number (a corrupt servo state): the drive
#: got no torque for that tick and trips, as on an invalid encoder frame
ST_CMD_INVALID = 32
#: status bits on which the drive itself brakes at once (safe torque off and holding
#: brakes), as servo drives do on an encoder or power-stage fault
ST_DRIVE_TRIP = ST_ENC_STALE | ST_ENC_INVALID | ST_AMP_FAULT | ST_ENC_JUMP | ST_CMD_INVALID


@njit(cache=True, nogil=True, inline="always")
def _table(x, motor, j, col):
    """Piecewise-linear gain-table lookup at |commanded torque| x."""
    n = int(motor[j, M_NTAB])
    if x <= motor[j, M_TAB_T]:
        return motor[j, col]
    for i in range(1, n):
        t1 = motor[j, M_TAB_T + i]
        if x <= t1:
            t0 = motor[j, M_TAB_T + i - 1]
            r0 = motor[j, col + i - 1]
            r1 = motor[j, col + i]
            return r0 + (r1 - r0) * (x - t0) / (t1 - t0)
    return motor[j, col + n - 1]


@njit(cache=True, nogil=True, inline="always")
def amp_inverse(x, motor, j, col):
    """The command u >= 0 whose delivered torque u * ratio(u) is x >= 0, with ratio the
    piecewise-linear table ``col`` over the commanded torques: exact (the quadratic of
    the segment it falls in).  Looking the ratio up at x instead (the desired torque)
    misses by up to 0.5 % on the table's 5-10 N·m slope."""
    n = int(motor[j, M_NTAB])
    t_prev = 0.0
    r_prev = motor[j, col]
    for i in range(n):
        t1 = motor[j, M_TAB_T + i]
        r1 = motor[j, col + i]
        if t1 > t_prev and x <= t1 * r1:
            s = (r1 - r_prev) / (t1 - t_prev)  # ratio = r_prev + s (u - t_prev)
            b = r_prev - s * t_prev
            if abs(s) < 1e-15:
                return x / b
            # s u^2 + b u - x = 0, the root of the increasing branch (b > 0)
            return 2.0 * x / (b + math.sqrt(b * b + 4.0 * s * x))
        t_prev = t1
        r_prev = r1
    return x / r_prev  # past the table: its last ratio


@njit(cache=True, nogil=True, inline="always")
def _smooth_sign(v, eps):
    return math.tanh(v / eps)


@njit(cache=True, nogil=True, inline="always")
def _external(m, pm, q_all, tm0, q_lin, jac, n_man, piston_phi, piston_tau, piston_n, out):
    """Magnetic (and air-piston) generalized forces on manipulator m, shape (3,); the
    piston's from table row ``pm`` (m: the plant's, n_man + m: its controller's estimate)."""
    for i in range(3):
        acc = tm0[m, i]
        for k in range(3 * n_man):
            acc += jac[m, i, k] * (q_all[k] - q_lin[k])
        out[i] = acc
    n = piston_n[pm]
    if n >= 2:
        phi = q_all[3 * m + 2]
        if phi <= piston_phi[pm, 0]:
            out[2] += piston_tau[pm, 0]
        elif phi >= piston_phi[pm, n - 1]:
            out[2] += piston_tau[pm, n - 1]
        else:
            for i in range(1, n):
                if phi <= piston_phi[pm, i]:
                    ph0, ph1 = piston_phi[pm, i - 1], piston_phi[pm, i]
                    t0, t1 = piston_tau[pm, i - 1], piston_tau[pm, i]
                    out[2] += t0 + (phi - ph0) / (ph1 - ph0) * (t1 - t0)
                    break


@njit(cache=True, nogil=True, inline="always")
def _block_solve(m_ii, m_ij, m_jj, r_i, r_j, lock_i, lock_j):
    """One 2x2 block of the mass matrix solved for (qdd_i, qdd_j), a locked coordinate
    held (qdd = 0)."""
    if lock_i and lock_j:
        return 0.0, 0.0
    if lock_i:
        return 0.0, r_j / m_jj
    if lock_j:
        return r_i / m_ii, 0.0
    det = m_ii * m_jj - m_ij * m_ij
    return (m_jj * r_i - m_ij * r_j) / det, (m_ii * r_j - m_ij * r_i) / det


@njit(cache=True, nogil=True, inline="always")
def _accel(q, qd, Q, p, locked, s, c, st, ct, out):
    """qdd of the full model with locked coordinates held (qdd = 0): the model's
    scalars (:func:`servo.dynamics.mass_entries`, :func:`servo.dynamics.bias_terms`),
    no matrix in memory (10 % of the kernel's time against the 4x4 arrays), from
    s, c = sin, cos(phi) and st, ct = sin, cos(theta) of ``q``."""
    m_zz, m_zp, m_tt, m_ta, m_pp, m_aa = mass_entries_trig(s, c, p)
    b0, b1, b2, b3 = bias_terms_trig(q, qd, p, s, c, st, ct)
    # block (zeta, phi) = (0, 2) and block (theta, alpha) = (1, 3)
    out[0], out[2] = _block_solve(
        m_zz, m_zp, m_pp, Q[0] - b0, Q[2] - b2, locked[0] != 0, locked[2] != 0
    )
    out[1], out[3] = _block_solve(
        m_tt, m_ta, m_aa, Q[1] - b1, Q[3] - b3, locked[1] != 0, locked[3] != 0
    )


#: largest angle increment within an RK4 step taken by :func:`_trig_step`'s series, rad
#: (its first omitted terms, d^9 / 9! and d^8 / 8!, are then below 3e-21)
TRIG_STEP_MAX = 0.01


@njit(cache=True, nogil=True, inline="always")
def _trig_step(x0, s0, c0, x):
    """sin(x), cos(x) from s0, c0 = sin, cos(x0) for x near x0: the angle-sum formula
    with the series of the increment (an RK4 stage moves an angle by qdot h / 2 or
    qdot h, about 1e-4 rad), exact to rounding; math.sin and math.cos past
    TRIG_STEP_MAX.  Three of the four stages of each sub-step then need no
    transcendental call."""
    d = x - x0
    if abs(d) > TRIG_STEP_MAX:
        return math.sin(x), math.cos(x)
    d2 = d * d
    sd = d * (1.0 - d2 / 6.0 * (1.0 - d2 / 20.0 * (1.0 - d2 / 42.0)))
    cd = 1.0 - d2 / 2.0 * (1.0 - d2 / 12.0 * (1.0 - d2 / 30.0))
    return s0 * cd + c0 * sd, c0 * cd - s0 * sd


# the loop's arithmetic: division by zero gives inf or NaN instead of raising (no check
# at each of its divisions; servo.config refuses at load every value the loop divides by
# that could be zero, a non-finite torque command trips the drives (ST_CMD_INVALID) and a
# non-finite plant state brakes in twin.live's supervision); products and sums may fuse
# (FMA) and a division may become a reciprocal's product (1.2x the kernel's speed,
# measured; in one run the state after 5 s of the benchmark's motion was within 4e-9 of
# the strict arithmetic's, rounding that can also move an encoder count at a boundary).
# No assumption that values are finite: the fault checks stay exact.
@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract", "arcp"})
def run(
    n_ticks,
    period,
    substeps,
    mode,
    ref,
    log,
    log_every,
    q,
    qd,
    z,
    tau_prev,
    cstate,
    enc_hold,
    mech,
    fric,
    motor,
    ctrl,
    locked,
    friction_on,
    tm0,
    q_lin,
    jac,
    piston_phi,
    piston_tau,
    piston_n,
    fault,
    noise_counts,
    seed,
    status,
    stages,
    enc_io,
    u_io,
    brake_io,
):
    """Advance all manipulators by ``n_ticks`` servo periods: the servo and the
    embedded plant (``stages`` = STAGE_ALL), or one side of the Plant boundary.

    Parameters
    ----------
    n_ticks : int
    period : float
        Servo period Ts, s.
    substeps : int
        Plant RK4 steps per servo period.
    mode : ndarray of int64, shape (n,)
        Controller mode per manipulator (CTC, PID, TORQUE, BRAKE).
    ref : ndarray, shape (n_ticks, n, 3, 3)
        Per tick, manipulator and joint: reference position, velocity, acceleration
        (m or rad and derivatives).  In TORQUE mode ``ref[..., 0]`` is the motor torque.
    log : ndarray, shape (n_log, n, 3, NLOG)
        Filled every ``log_every`` ticks (the first at tick ``log_every - 1``).
    q, qd : ndarray, shape (n, 4)
        Full plant state (zeta, theta, phi, alpha), updated in place.
    z : ndarray, shape (n, 3)
        LuGre bristle states at the motor shafts, rad, in place.
    tau_prev : ndarray, shape (n, 3)
        Delivered motor torques of the last tick, N·m, in place.
    cstate : ndarray, shape (n, 3, NCSTATE)
        Controller states, in place.
    enc_hold : ndarray, shape (n, 3)
        Last good encoder readings (motor rad), for the freeze fault, in place.
    mech : ndarray, shape (n, NPARAM)
    fric : ndarray, shape (n, 3, NFRIC)
    motor : ndarray, shape (n, 3, NMOTOR)
    ctrl : ndarray, shape (n, 3, NCTRL)
    locked : ndarray of int64, shape (n, 4)
        Nonzero holds a plant coordinate fixed (the fixture's absent Zeta; a locked load).
    friction_on : int
        Nonzero: friction and the cable's damper act; 0: a conservative plant (the
        energy checks), which the closed loop of eq. (13) does not keep stable.
    tm0, q_lin, jac : ndarray, shapes (n, 3), (3 n,), (n, 3, 3 n)
        Magnetic surrogate: generalized forces T0 + J (q_all - q_lin).
    piston_phi, piston_tau : ndarray, shape (2 n, K); piston_n : ndarray of int64, (2 n,)
        The air-piston torque tables on Phi (fixture), empty when piston_n < 2: row m the
        plant's, row n + m the controller's estimate (scaled by 1 - C_TMEST).
    fault : ndarray, shape (n, 3, 2)
        Fault code and value per joint (FAULT_*).
    noise_counts : float
        Encoder noise, standard deviation in counts.
    seed : int
        Seed of the encoder noise (deterministic runs); < 0 leaves the generator as is.
    status : ndarray of int64, shape (n, 3)
        Drive status bits (ST_*), OR-ed in place.
    stages : int
        The stages to run (STAGE_*, OR-ed): STAGE_ALL for the twin; STAGE_SENSE or
        STAGE_ACTUATE alone for the embedded plant behind the boundary, STAGE_SERVO alone
        for the servo in front of it (one tick per call, :mod:`servo.plant`).  A stage
        run alone logs its own channels only.
    enc_io : ndarray, shape (n, 3)
        Encoder readings, motor rad: written by SENSE, read by SERVO.
    u_io : ndarray, shape (n, 3)
        Motor torque commands, N·m: written by SERVO, read by ACTUATE.
    brake_io : ndarray of int64, shape (n,)
        Brake requests (nonzero: torque off, holding brakes on): written by SERVO (its
        BRAKE mode), read by ACTUATE.

    Returns
    -------
    n_logged : int
    """
    n = q.shape[0]
    if seed >= 0:
        np.random.seed(seed)  # noqa: NPY002 - numba supports only the legacy API
    h = period / substeps
    M3 = np.empty((3, 3))
    b3 = np.empty(3)
    rhs3 = np.empty(3)
    g3 = np.empty(3)
    u3 = np.empty(3)
    qm = np.empty(3)
    ang = np.empty(3)
    v3 = np.empty(3)
    ext = np.empty(3)
    ext_est = np.empty(3)
    tau_cmd = np.empty((n, 3))
    tau_del = np.empty((n, 3))
    ffric = np.zeros((n, 3))
    Q = np.empty(4)
    k1q = np.empty(4)
    k1v = np.empty(4)
    k2q = np.empty(4)
    k2v = np.empty(4)
    k3q = np.empty(4)
    k3v = np.empty(4)
    k4q = np.empty(4)
    k4v = np.empty(4)
    qs = np.empty(4)
    vs = np.empty(4)
    q_all = np.empty(3 * n)
    q_meas_all = np.empty(3 * n)
    qm_all = np.empty((n, 3))
    qd_start = np.empty((n, 3))
    cv = np.empty(3)
    n_logged = 0
    sensing = (stages & STAGE_SENSE) != 0
    serving = (stages & STAGE_SERVO) != 0
    actuating = (stages & STAGE_ACTUATE) != 0
    for k in range(n_ticks):
        # ---- 1: the drives' encoders (plant) ----------------------------------------------
        for m in range(n if sensing else 0):
            p = mech[m]
            motor_angles(q[m], p, ang)
            for j in range(3):
                res = motor[m, j, M_RES]
                a = ang[j]
                if noise_counts > 0.0:
                    a += noise_counts * res * np.random.standard_normal()  # noqa: NPY002
                e = math.floor(a / res + 0.5) * res
                code = int(fault[m, j, 0])
                if code == FAULT_ENC_FREEZE:
                    e = enc_hold[m, j]
                    status[m, j] |= ST_ENC_STALE
                elif code == FAULT_ENC_JUMP:
                    e += fault[m, j, 1]
                elif code == FAULT_ENC_NAN:
                    e = math.nan
                    status[m, j] |= ST_ENC_INVALID
                if code != FAULT_ENC_FREEZE:
                    last = enc_hold[m, j]
                    if math.isfinite(last) and abs(e - last) > motor[m, j, M_JUMP]:
                        status[m, j] |= ST_ENC_JUMP
                    enc_hold[m, j] = e
                enc_io[m, j] = e
        # ---- 2: stiff joint estimates (servo) ---------------------------------------------
        for m in range(n if serving else 0):
            for j in range(3):
                if not math.isfinite(enc_io[m, j]):  # a frame no drive flagged: invalid
                    status[m, j] |= ST_ENC_INVALID
                if status[m, j] & ST_DRIVE_TRIP:
                    # the drives share one safety chain: every axis brakes
                    for mm in range(n):
                        mode[mm] = BRAKE
            joints_from_motors(enc_io[m], mech[m], qm)
            for j in range(3):
                qm_all[m, j] = qm[j]
                q_meas_all[3 * m + j] = qm[j]
        # ---- 3: controllers (servo) -----------------------------------------------------------
        corrupt = False
        for m in range(n if serving else 0):
            p = mech[m]
            md = mode[m]
            for j in range(3):
                qm[j] = qm_all[m, j]
            if md == CTC:
                # linear loop C(z) per joint on e = r - q (DF2T, b0 = 0 for matched C(z))
                for j in range(3):
                    e = ref[k, m, j, 0] - qm[j]
                    c = ctrl[m, j]
                    s = cstate[m, j]
                    y = c[C_B0] * e + s[S_W1]
                    s[S_W1] = c[C_B1] * e - c[C_A1] * y + s[S_W2]
                    s[S_W2] = c[C_B2] * e - c[C_A2] * y + s[S_W3]
                    s[S_W3] = c[C_B3] * e - c[C_A3] * y
                    g3[j] = ref[k, m, j, 2] + y  # r_ddot + v
                    v3[j] = ref[k, m, j, 1]  # desired velocities (Sec. IV)
                mass_reduced(qm, p, M3)
                bias_reduced(qm, v3, p, b3)
                _external(
                    m, n + m, q_meas_all, tm0, q_lin, jac, n, piston_phi, piston_tau, piston_n,
                    ext_est,
                )  # fmt: skip
                # friction compensation at the motor shafts from desired velocities
                cv[0] = p[NZP] * v3[0]
                cv[1] = p[NT] * v3[1]
                cv[2] = p[NP] * p[RHO] * v3[2]
                fz = 0.0
                ft = 0.0
                fp = 0.0
                for j in range(3):
                    c = ctrl[m, j]
                    sg = _smooth_sign(cv[j], c[C_VEPS])
                    if sg >= 0.0:
                        f = c[C_FC_POS] * sg + c[C_FV_POS] * cv[j]
                    else:
                        f = c[C_FC_NEG] * sg + c[C_FV_NEG] * cv[j]
                    f *= c[C_FCOMP]
                    if j == 0:
                        fz = f
                    elif j == 1:
                        ft = f
                    else:
                        fp = f
                tm_scale = 1.0 - ctrl[m, 0, C_TMEST]
                for i in range(3):
                    acc = 0.0
                    for jj in range(3):
                        acc += M3[i, jj] * g3[jj]
                    rhs3[i] = acc + b3[i] - tm_scale * ext_est[i]
                rhs3[0] += p[NZP] * fz
                rhs3[1] += p[NT] * ft
                rhs3[2] += p[RHO] * p[NP] * fp
                motor_from_gen_force_reduced(rhs3, p, u3)
            elif md == PID:
                for j in range(3):
                    c = ctrl[m, j]
                    s = cstate[m, j]
                    e = ref[k, m, j, 0] - qm[j]
                    # derivative of the error (a backward difference), its first-order
                    # filter tau_d pole-zero matched (below), integrator with clamping
                    # anti-windup
                    de = (e - s[S_EPREV]) / period
                    s[S_EPREV] = e
                    # pole-zero matched first-order filter, as servo.pid documents it:
                    # D = alpha D + (1 - alpha) de, alpha = exp(-Ts / tau)
                    a_f = 1.0 - math.exp(-period / c[C_TAUD])
                    s[S_DF] += a_f * (de - s[S_DF])
                    s[S_INT] += c[C_KI] * e * period
                    lim = c[C_ILIM]
                    if s[S_INT] > lim:
                        s[S_INT] = lim
                    elif s[S_INT] < -lim:
                        s[S_INT] = -lim
                    u3[j] = c[C_KP] * e + s[S_INT] + c[C_KD] * s[S_DF]
            elif md == TORQUE:
                for j in range(3):
                    u3[j] = ref[k, m, j, 0]
            else:
                for j in range(3):
                    u3[j] = 0.0
            for j in range(3):
                u = u3[j]
                if md == CTC or md == PID:
                    # amplifier table inverse (Sec. III): the command whose delivered
                    # torque, by the controller's table, is u
                    u_amp = amp_inverse(abs(u), motor[m], j, M_CTAB_R)
                    u = u_amp if u >= 0.0 else -u_amp
                if not math.isfinite(u):
                    # a corrupt servo state (a NaN reading, a reference that is not a
                    # number): nothing is sent, and every axis brakes, now
                    u = 0.0
                    status[m, j] |= ST_CMD_INVALID
                    corrupt = True
                u_io[m, j] = u
            brake_io[m] = 1 if md == BRAKE else 0
        if corrupt:
            for m in range(n):
                mode[m] = BRAKE
                brake_io[m] = 1
        # ---- 4: amplifiers (plant) ------------------------------------------------------------
        # one safety chain: a tripped drive (an encoder fault, an amplifier off, a command
        # that is not a number) and no drive delivers torque, every axis brakes (the
        # servo brakes too, at once or at its next tick, from the drives' status)
        chain = False
        for m in range(n if actuating else 0):
            for j in range(3):
                q_all[3 * m + j] = q[m, j]
                qd_start[m, j] = qd[m, j]
                if not math.isfinite(u_io[m, j]):  # NaN or +-inf: never sent on
                    status[m, j] |= ST_CMD_INVALID
                if int(fault[m, j, 0]) == FAULT_AMP_OFF:
                    status[m, j] |= ST_AMP_FAULT
                if status[m, j] & ST_DRIVE_TRIP:
                    chain = True
        for m in range(n if actuating else 0):
            for j in range(3):
                u = u_io[m, j]
                peak = motor[m, j, M_PEAK]
                if int(fault[m, j, 0]) == FAULT_AMP_SAT:
                    peak = min(peak, fault[m, j, 1])
                if not math.isfinite(u) or chain:
                    u = 0.0
                elif u > peak:
                    u = peak
                    status[m, j] |= ST_AMP_SATURATED
                elif u < -peak:
                    u = -peak
                    status[m, j] |= ST_AMP_SATURATED
                tau_cmd[m, j] = u
                d = u * _table(abs(u), motor[m], j, M_TAB_R)
                tau_del[m, j] = 0.0 if brake_io[m] != 0 else d
        # ---- 5: the mechanism (plant) ---------------------------------------------------------
        for m in range(n if actuating else 0):
            p = mech[m]
            braking = chain or brake_io[m] != 0
            # the magnetic (and piston) forces at the tick's joints, held over its sub-steps
            _external(m, m, q_all, tm0, q_lin, jac, n, piston_phi, piston_tau, piston_n, ext)
            for _ in range(substeps):
                # friction at the contacts (velocities referred to the motor shafts)
                if friction_on != 0 or braking:
                    cv[0] = p[NZP] * qd[m, 0]
                    cv[1] = p[NT] * qd[m, 1]
                    cv[2] = p[NP] * (qd[m, 3] - qd[m, 1])
                    ks = spring_torque(q[m], p)
                    for j in range(3):
                        fr = fric[m, j]
                        v = cv[j]
                        if j == 0 and locked[m, 0] != 0:
                            ffric[m, j] = 0.0
                            continue
                        pos_dir = v > 0.0 or (v == 0.0 and z[m, j] >= 0.0)
                        backdriven = tau_del[m, j] * v < 0.0
                        bd = fr[F_BACKDRIVE] if backdriven else 1.0
                        xs = v / fr[F_VS]
                        xs *= xs
                        # the Stribeck term is below 1e-7 of (fs - fc) past 4 vs: the
                        # stiction (its ripple and its load share) only below that
                        stribeck = xs < 16.0
                        fs = 0.0
                        if friction_on != 0:
                            fc = (fr[F_FC_POS] if pos_dir else fr[F_FC_NEG]) * bd
                            fv = (fr[F_FV_POS] if pos_dir else fr[F_FV_NEG]) * bd
                            if stribeck:
                                fs = fr[F_FS_POS] if pos_dir else fr[F_FS_NEG]
                                if j == 0:
                                    x = p[NZP] * q[m, 0]
                                elif j == 1:
                                    x = p[NT] * q[m, 1]
                                else:
                                    x = p[NP] * (q[m, 3] - q[m, 1])
                                fs *= 1.0 + fr[F_RIPPLE] * math.sin(
                                    2.0 * math.pi * x / fr[F_RIPPLE_PERIOD]
                                )
                                if j == 2:
                                    load = abs(ks) / p[NP]
                                else:
                                    load = abs(tau_del[m, j])
                                fs += fr[F_LOADCOEF] * load
                        else:
                            fc = 0.0
                            fv = 0.0
                        if braking:
                            fc += fr[F_BRAKE]
                            fs += fr[F_BRAKE]
                        gv = fc + (fs - fc) * math.exp(-xs) if stribeck else fc
                        if gv < 1e-9:
                            gv = 1e-9
                        sig0 = fr[F_SIG0]
                        z0 = z[m, j]
                        av = sig0 * abs(v) / gv
                        if av > 0.0:
                            zss = gv / sig0 if v > 0.0 else -gv / sig0
                            ah = av * h
                            # exact update at frozen v; settled to rounding past ah = 40
                            z1 = zss + (z0 - zss) * math.exp(-ah) if ah < 40.0 else zss
                        else:
                            z1 = z0
                        z[m, j] = z1
                        zdot = (z1 - z0) / h
                        ffric[m, j] = sig0 * z1 + fr[F_SIG1] * zdot + fv * v
                else:
                    for j in range(3):
                        ffric[m, j] = 0.0
                tz = tau_del[m, 0] - ffric[m, 0]
                tt = tau_del[m, 1] - ffric[m, 1]
                tp = tau_del[m, 2]
                fp_ = ffric[m, 2]
                Q[0] = p[NZP] * tz + ext[0]
                Q[1] = p[NT] * tt + (1.0 - p[NP]) * tp + p[NP] * fp_ + ext[1]
                Q[2] = ext[2]
                Q[3] = p[NP] * (tp - fp_)
                if friction_on != 0:
                    # cable damper in parallel with the spring of eq. (2), on the
                    # stretch rate phi_dot r_phi + r_alpha (theta_dot - alpha_dot)
                    fd = p[CDAMP] * (qd[m, 2] * p[RPHI] + p[RALPHA] * (qd[m, 1] - qd[m, 3]))
                    Q[1] -= fd * p[RALPHA]
                    Q[2] -= fd * p[RPHI]
                    Q[3] += fd * p[RALPHA]
                # RK4 on (q, qd) with Q held over the sub-step
                lk = locked[m]
                th0 = q[m, 1]
                ph0 = q[m, 2]
                st0 = math.sin(th0)
                ct0 = math.cos(th0)
                sp0 = math.sin(ph0)
                cp0 = math.cos(ph0)
                _accel(q[m], qd[m], Q, p, lk, sp0, cp0, st0, ct0, k1v)
                for i in range(4):
                    k1q[i] = qd[m, i]
                    qs[i] = q[m, i] + 0.5 * h * k1q[i]
                    vs[i] = qd[m, i] + 0.5 * h * k1v[i]
                sp, cp = _trig_step(ph0, sp0, cp0, qs[2])
                st, ct = _trig_step(th0, st0, ct0, qs[1])
                _accel(qs, vs, Q, p, lk, sp, cp, st, ct, k2v)
                for i in range(4):
                    k2q[i] = vs[i]
                    qs[i] = q[m, i] + 0.5 * h * k2q[i]
                    vs[i] = qd[m, i] + 0.5 * h * k2v[i]
                sp, cp = _trig_step(ph0, sp0, cp0, qs[2])
                st, ct = _trig_step(th0, st0, ct0, qs[1])
                _accel(qs, vs, Q, p, lk, sp, cp, st, ct, k3v)
                for i in range(4):
                    k3q[i] = vs[i]
                    qs[i] = q[m, i] + h * k3q[i]
                    vs[i] = qd[m, i] + h * k3v[i]
                sp, cp = _trig_step(ph0, sp0, cp0, qs[2])
                st, ct = _trig_step(th0, st0, ct0, qs[1])
                _accel(qs, vs, Q, p, lk, sp, cp, st, ct, k4v)
                for i in range(4):
                    k4q[i] = vs[i]
                    if lk[i] != 0:
                        qd[m, i] = 0.0
                        continue
                    q[m, i] += h / 6.0 * (k1q[i] + 2.0 * k2q[i] + 2.0 * k3q[i] + k4q[i])
                    qd[m, i] += h / 6.0 * (k1v[i] + 2.0 * k2v[i] + 2.0 * k3v[i] + k4v[i])
            for j in range(3):
                tau_prev[m, j] = tau_del[m, j]
        # ---- log ---------------------------------------------------------------------------
        if log_every > 0 and (k + 1) % log_every == 0 and n_logged < log.shape[0]:
            for m in range(n):
                for j in range(3):
                    lg = log[n_logged, m, j]
                    if serving:
                        lg[L_REF] = ref[k, m, j, 0]
                        lg[L_VEL_REF] = ref[k, m, j, 1]
                        lg[L_POS_MOTOR] = qm_all[m, j]
                        lg[L_TAU_CMD] = u_io[m, j]  # what was sent (the drive's, clipped, below)
                    if actuating:
                        # the load at the instant the encoders were read (the mechanism
                        # does not move between sensing and actuation)
                        lg[L_POS_LOAD] = q_all[3 * m + j]
                        lg[L_VEL_LOAD] = qd_start[m, j]
                        lg[L_TAU_CMD] = tau_cmd[m, j]
                        lg[L_TAU_MOTOR] = tau_del[m, j]
                        lg[L_FRICTION] = ffric[m, j]
                        lg[L_STATUS] = status[m, j]
            n_logged += 1
    return n_logged


# numba's cache tracks this file only; the dynamics are compiled into the kernel
invalidate_on_change(__name__, [_dynamics_module.__file__])
