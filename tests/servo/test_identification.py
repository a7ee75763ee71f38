"""Sec. III identification on the fixture twin (encoder quantization on, 1 count noise).

Expected values come from the twin's own configuration (the truth the estimators never
see): compliance N_P^2 / (k r_alpha^2); the cable mode of the two-inertia model
sqrt(k (r_phi^2 / J_phi + r_alpha^2 / J_alpha)) (paper Sec. III: theoretical 54 Hz);
friction percentages as configured.  Tolerances are the issue's (#7).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from servo import id_experiments as X
from servo import id_fragment as F
from servo import identification as ident
from servo.config import LoadEstimate
from servo.sources import ConfigError


def perturb(cfg, seed: int, frac: float = 0.3):
    """A twin whose stiffness and friction values are scaled by up to +-frac (seeded)."""
    rng = np.random.default_rng(seed)

    def u() -> float:
        return 1.0 + frac * rng.uniform(-1.0, 1.0)

    mech = cfg.manipulator.mechanism
    js = {}
    for j in ("theta", "phi"):
        jt = cfg.manipulator.joints[j]
        f = jt.friction
        f2 = f.model_copy(
            update={
                "coulomb_pct": tuple(x * u() for x in f.coulomb_pct),
                "stiction_pct": tuple(x * u() for x in f.stiction_pct),
                "viscous_pct_at_rated_speed": tuple(x * u() for x in f.viscous_pct_at_rated_speed),
            }
        )
        js[j] = jt.model_copy(update={"friction": f2})
    man = cfg.manipulator.model_copy(
        update={
            "mechanism": mech.model_copy(update={"k": mech.k * u()}),
            "joints": cfg.manipulator.joints.model_copy(update=js),
        }
    )
    return cfg.model_copy(update={"manipulator": man})


def compliance_truth_deg(cfg) -> float:
    m = cfg.manipulator.mechanism
    return math.degrees(m.N_P**2 / (m.k * m.r_alpha**2))


def cable_mode_hz(cfg) -> float:
    m = cfg.manipulator.mechanism
    j_phi = m.M_M * m.d3**2 + m.I_M[1]
    j_a = m.N_P**2 * (m.I_P + m.I_PR) + m.I_PS
    return math.sqrt(m.k * (m.r_phi**2 / j_phi + m.r_alpha**2 / j_a)) / (2 * math.pi)


# ---- differentiation and gain ------------------------------------------------------------
def test_algebraic_kernel_exact_on_quadratics():
    dt = 1e-3
    t = dt * np.arange(200)
    x = 3.0 + 2.0 * t + 0.5 * 7.0 * t**2
    a = ident.algebraic_derivative(x, dt, 2, 0.02)
    v = ident.algebraic_derivative(x, dt, 1, 0.02)
    ok = np.isfinite(a)
    np.testing.assert_allclose(a[ok], 7.0, rtol=1e-8)
    np.testing.assert_allclose(v[ok], 2.0 + 7.0 * t[ok], rtol=1e-8)


def test_gain_table_and_noise_immunity(fixture_cfg):
    g = X.run_gain(fixture_cfg, "phi")
    table = fixture_cfg.manipulator.joints.phi.motor.gain_table_ratio
    # paper Sec. III: the disk test recovers the amplifier table (here within 0.5 %)
    np.testing.assert_allclose(g.result.table_ratio, table, rtol=5e-3)
    # issue #7: the algebraic differentiator against central differences on quantized,
    # noisy encoder data (rms acceleration error)
    assert g.rms_error_central > 10 * g.rms_error_algebraic
    assert g.relative_error_algebraic < 0.01
    # the table's ends (0 N m, and 30 N m past the motor's peak) are not measured: the
    # fragment's source says they hold the nearest measured ratio
    frag = F.fragment_from_results("phi", "fixture.toml", gain=g.result)
    _, source = frag.entries["manipulator.joints.phi.motor.gain_table_ratio"]
    lo, hi = min(g.result.torque_command_Nm), max(g.result.torque_command_Nm)
    assert lo > 0 and hi < 30
    assert "the entries at 0, 30 N m lie outside the measured" in source, source


# ---- perturbed twins -------------------------------------------------------------------
SEEDS = [0, 1]
SLOW_SEEDS = [2, 3, 4, 5, 6, 7]


def _check_twin(cfg_base, seed):
    c = perturb(cfg_base, seed)
    msgs = []
    comp = X.run_compliance(c, seed=seed).result
    ec = comp.compliance_deg_per_Nm / compliance_truth_deg(c) - 1
    assert abs(ec) < 0.05, f"compliance off by {ec:+.3%}"
    for j in ("theta", "phi"):
        f = c.manipulator.joints[j].friction
        st = X.run_stiction(c, j, seed=seed).result
        for i, d in enumerate(("positive", "negative")):
            e = st.breakaway_pct[d] / f.stiction_pct[i] - 1
            msgs.append(f"{j} stiction {d} {e:+.3%}")
            assert abs(e) < 0.15, msgs[-1]
        fr = X.run_friction(c, j, seed=seed).result
        for i, d in enumerate(("positive", "negative")):
            e = fr.coulomb_pct[d] / f.coulomb_pct[i] - 1
            assert abs(e) < 0.10, f"{j} Coulomb {d} {e:+.3%}"
            e = fr.viscous_pct_at_rated_speed[d] / f.viscous_pct_at_rated_speed[i] - 1
            assert abs(e) < 0.10, f"{j} viscous {d} {e:+.3%}"
    res = X.run_frequency_response(c, seed=seed).result
    assert abs(res.resonance_hz - cable_mode_hz(c)) < 3.0


@pytest.mark.parametrize("seed", SEEDS)
def test_perturbed_twin_recovered(fixture_cfg, seed):
    _check_twin(fixture_cfg, seed)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SLOW_SEEDS)
def test_perturbed_twin_recovered_more(fixture_cfg, seed):
    _check_twin(fixture_cfg, seed)


def test_nominal_bandwidth_and_cable_mode(fixture_cfg):
    from servo.identification import bandwidth_hz

    r = X.run_frequency_response(fixture_cfg).result
    # paper Sec. III: bandwidth about 10 Hz, peak near 50 Hz, theoretical mode 54 Hz.  The
    # twin's loop is eq. (13)'s C(z) on a plant with the cable and friction: its bandwidth
    # lies between the paper's measured one (the band's floor, 10 Hz - 15 %) and the same
    # C(z)'s on the springless plant, computed here (12.7 Hz at the sweep's frequencies).
    springless = bandwidth_hz(r.frequency_hz, r.nominal_magnitude_db)
    assert 12.0 < springless < 13.0  # C(z) of eq. (13) with the ZOH double integrator
    # the -3 dB reference is the low-frequency gain (CONTRACT): the sweep's first point
    # within 0.1 dB of DC, where the loop does not peak yet (at 1 Hz it is +0.39 dB)
    assert r.frequency_hz[0] == X.LOW_FREQUENCY_HZ
    assert abs(r.nominal_magnitude_db[0]) < 0.1 and abs(r.magnitude_db[0]) < 0.1
    assert 8.5 < r.bandwidth_hz < springless
    assert abs(r.resonance_hz - cable_mode_hz(fixture_cfg)) < 3.0
    assert abs(cable_mode_hz(fixture_cfg) - 54.0) < 1.0
    # peak_db is the closed loop's own peak near the mode (Fig. 4), not its value at the
    # mode: the largest sampled magnitude there, within what the parabola adds
    f, mag = np.asarray(r.frequency_hz), np.asarray(r.magnitude_db)
    near = (f > 0.7 * r.resonance_hz) & (f < 1.3 * r.resonance_hz)
    assert max(mag[near]) <= r.peak_db < max(mag[near]) + 0.5
    assert 0.7 * r.resonance_hz < r.peak_hz < 1.3 * r.resonance_hz


def test_phi_stiction_load_dependence(fixture_cfg):
    v, p, ld = X.run_stiction_load(fixture_cfg)
    coef = fixture_cfg.manipulator.joints.phi.friction.load_coefficient
    assert ld.coefficient == pytest.approx(coef, rel=0.15)
    # and the fragment writes it (it was measured, printed and dropped)
    frag = F.fragment_from_results("phi", "fixture.toml", stiction=v.result, stiction_load=ld)
    value, source = frag.entries["manipulator.joints.phi.friction.load_coefficient"]
    assert value == pytest.approx(ld.coefficient) and "against |load|" in source


# ---- CSV round trip -----------------------------------------------------------------------
def test_csv_identifies_like_the_run(fixture_cfg, tmp_path):
    ds = X.datasheet(fixture_cfg, "phi")
    comp = X.run_compliance(fixture_cfg)
    comp.log.write_csv(tmp_path / "c.csv", "left", "phi")
    rec = ident.read_recording_csv(tmp_path / "c.csv")
    assert list(rec.signals)[:5] == [("left", "zeta", s) for s in ident.CSV_SIGNALS]
    back = X.compliance_from_log(X.JointLog.from_recording(rec, "left", "phi"), ds)
    assert back.compliance_deg_per_Nm == pytest.approx(comp.result.compliance_deg_per_Nm, rel=1e-9)
    fr = X.run_friction(fixture_cfg, "phi", freqs_hz=(0.25, 0.4), cycles=1.0)
    fr.log.write_csv(tmp_path / "f.csv", "left", "phi")
    jl = X.JointLog.from_recording(ident.read_recording_csv(tmp_path / "f.csv"), "left", "phi")
    back_f = X.friction_from_logs(X.split_runs(jl), ds)
    for d in ("positive", "negative"):
        assert back_f.coulomb_pct[d] == pytest.approx(fr.result.coulomb_pct[d], rel=1e-6)
        assert back_f.viscous_pct_at_rated_speed[d] == pytest.approx(
            fr.result.viscous_pct_at_rated_speed[d], rel=1e-6
        )
    sw = X.run_frequency_response(
        fixture_cfg, freqs_hz=[3.0, 10.0, 30.0, 45.0, 54.0, 60.0], refine=False
    )
    sw.log.write_csv(tmp_path / "s.csv", "left", "phi")
    jl = X.JointLog.from_recording(ident.read_recording_csv(tmp_path / "s.csv"), "left", "phi")
    b, a = X.controller_coefficients(fixture_cfg, "phi")
    back_s = X.frequency_response_from_log(jl, b, a, fixture_cfg.servo.period_s)
    np.testing.assert_allclose(back_s.frequency_hz, sw.result.frequency_hz, rtol=1e-3)
    np.testing.assert_allclose(back_s.magnitude_db, sw.result.magnitude_db, atol=0.05)


def test_csv_rejects_unknown_columns(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("t_s,left.phi.speed\n0,1\n1,2\n")
    with pytest.raises(ValueError, match="unknown column"):
        ident.read_recording_csv(p)


# ---- fragment and round trip -------------------------------------------------------------
def _round_trip(fixture_cfg, fixture_path, tmp_path, seed):
    twin = perturb(fixture_cfg, seed)
    fr = X.run_friction(twin, "phi").result
    st = X.run_stiction(twin, "phi").result
    g = X.run_gain(twin, "phi").result
    ld = X.run_load(twin, "phi", friction=fr).result
    frag = F.fragment_from_results(
        "phi", "perturbed twin", friction=fr, stiction=st, gain=g, load=ld
    )
    path = tmp_path / "phi.toml"
    frag.write(path)
    text = path.read_text()
    assert 'source = "derived: identified by mns identify friction --joint phi on' in text
    merged = F.merge_fragments(fixture_path, [path])
    got = merged.manipulator.joints.phi.friction.coulomb_pct
    np.testing.assert_allclose(got, twin.manipulator.joints.phi.friction.coulomb_pct, rtol=0.1)
    # requirement (iv) sine, 60 deg 0.5 Hz, on the perturbed twin (plant unchanged):
    # controller believing the nominal config, the identified one, and the twin's truth
    e_nominal = X.sine_tracking_error(twin, controller_from=fixture_cfg)
    e_ident = X.sine_tracking_error(twin, controller_from=merged)
    # the truth: the twin's own values, its piston table as the measured load included
    ap = twin.air_piston
    table = LoadEstimate(phi_rad=list(ap.phi_rad), torque_Nm=list(ap.torque_Nm))
    ctl = twin.controller.model_copy(update={"load_estimate": table})
    exact = twin.model_copy(update={"controller": ctl})
    e_truth = X.sine_tracking_error(twin, controller_from=exact)
    return e_nominal, e_ident, e_truth


@pytest.mark.parametrize("seed", [0, 11])
def test_fragment_round_trip_as_good_as_truth(fixture_cfg, fixture_path, tmp_path, seed):
    e_nominal, e_ident, e_truth = _round_trip(fixture_cfg, fixture_path, tmp_path, seed)
    assert e_ident <= e_truth * 1.03


@pytest.mark.parametrize("seed", [0, 11])
def test_fragment_round_trip_no_worse_than_nominal(fixture_cfg, fixture_path, tmp_path, seed):
    # with the piston's load measured (the fragment's controller.load_estimate) in place of
    # the 20 % estimate error; friction and gain alone: seed 11 4.51 against 4.27 mrad
    # nominal (the 60 % share rewards the nominal over-compensation; docs/identification.md)
    e_nominal, e_ident, e_truth = _round_trip(fixture_cfg, fixture_path, tmp_path, seed)
    assert e_ident <= e_nominal * 1.001


def _with_piston_scaled(cfg, k: float):
    ap = cfg.air_piston
    return cfg.model_copy(
        update={"air_piston": ap.model_copy(update={"torque_Nm": [k * t for t in ap.torque_Nm]})}
    )


@pytest.mark.parametrize(("seed", "scale"), [(0, 0.7), (11, 1.25)])
def test_load_recovered_on_perturbed_twins(fixture_cfg, seed, scale):
    """The piston's torque table (scaled here: the estimator cannot have read it) within
    1.5 % of its peak over the 60 deg sine's range (measured 0.4-0.7 %)."""
    twin = _with_piston_scaled(perturb(fixture_cfg, seed), scale)
    res = X.run_load(twin, "phi").result
    assert res.ok, res.reason
    pos = np.array(res.position)
    assert pos[0] <= -math.radians(60) and pos[-1] >= math.radians(60)
    truth = np.interp(pos, twin.air_piston.phi_rad, twin.air_piston.torque_Nm)
    err = np.abs(np.array(res.torque_joint_Nm) - truth)
    assert err.max() <= 0.015 * truth.max(), (err.max(), truth.max())


def test_fragment_unknown_key_refused(fixture_path, tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(
        "[manipulator.joints.phi.friction]\ncoulomb = { value = [1.0, 1.0], "
        'source = "derived: test" }\n'
    )
    with pytest.raises(ConfigError, match="coulomb"):
        F.merge_fragments(fixture_path, [p])


def test_load_estimate_tables_are_validated(suite_cfg):
    from pydantic import ValidationError

    from app.routes.experiments import IdentifyIn

    assert not LoadEstimate(phi_rad=[], torque_Nm=[]).measured
    for phi, tq in (([0.0, 1.0, 2.0], []), ([0.0, 1.0], [1.0, 2.0, 3.0]), ([0.0, 0.0], [1.0, 2.0])):
        with pytest.raises(ValidationError):
            LoadEstimate(phi_rad=phi, torque_Nm=tq)
    table = LoadEstimate(phi_rad=[-1.0, 1.0], torque_Nm=[100.0, 100.0])
    ctl = suite_cfg.controller.model_copy(update={"load_estimate": table})
    with pytest.raises(ValidationError, match="no piston"):
        type(suite_cfg).model_validate({**suite_cfg.model_dump(), "controller": ctl.model_dump()})
    with pytest.raises(ValidationError, match="friction as a fragment"):
        IdentifyIn(experiment="load", from_recording="abc")


def test_a_friction_fitted_beside_a_load_writes_the_mean_to_both_directions():
    """Review: with a load in position fitted beside the friction (a live joint), the
    load's constant goes into the Coulomb split (+L one way, -L the other), yet the
    fragment wrote the split: a controller compensating 30 % off each way.  It writes
    the mean then; a split of its own (the load vented) is written as it is."""
    coul = {"positive": 7.75, "negative": 14.24, "positive_backdriven": 5.0,
            "negative_backdriven": 9.0}  # fmt: skip
    visc = dict.fromkeys(coul, 10.0)
    for split, want in ((False, [10.995, 10.995]), (True, [7.75, 14.24])):
        fr = ident.FrictionResult(coul, visc, 0.01, 0.9, 0.01, directions_split=split)
        e = F.fragment_from_results("phi", "suite.toml", friction=fr).entries
        got = e["manipulator.joints.phi.friction.coulomb_pct"]
        assert got[0] == pytest.approx(want), got
        assert ("mean of both directions" in got[1]) == (not split), got[1]


def test_an_identified_gain_table_over_other_torques_is_refused_not_skipped(fixture_cfg):
    """Review 2026-12-21: a gain table of another length than the running one's was
    skipped without a word (the old inverse ran under the identified name); it is said."""
    from servo.experiments import simulator_for

    sim = simulator_for(fixture_cfg)
    F.apply_to_controller(sim, fixture_cfg)  # the same tables: applied
    joints = dict(fixture_cfg.manipulator.joints)
    m = joints["phi"].motor
    short = m.model_copy(update={
        "gain_table_torque_Nm": m.gain_table_torque_Nm[:-1],
        "gain_table_ratio": m.gain_table_ratio[:-1],
    })  # fmt: skip
    joints["phi"] = joints["phi"].model_copy(update={"motor": short})
    other = fixture_cfg.model_copy(update={
        "manipulator": fixture_cfg.manipulator.model_copy(update={"joints": joints}),
    })  # fmt: skip
    with pytest.raises(ValueError, match="phi: the identified gain table"):
        F.apply_to_controller(sim, other)


def test_stiction_of_a_loaded_joint_gives_both_directions_their_mean(fixture_cfg):
    """A constant load adds to one direction's breakaway what it takes from the other's:
    on a joint that carried one (the piston under pressure, gravity on the suite) the
    split is not the friction's, so both directions get their mean, said so; unloaded,
    the directions stand as measured.  Synthetic triangles: breakaway +0.8 / -0.75 N m,
    a load of 2.0 N m."""
    amp, rated = 0.01, 10.0
    t = np.linspace(0.0, 8.0, 8001)
    ph = (t / 2.0) % 1.0
    x = amp * (1 - 4 * np.abs(ph - 0.5))  # triangles, period 2 s
    up = np.gradient(x) > 0
    for load, loaded in ((0.0, False), (2.0, False), (2.0, True)):
        tq = np.where(up, 0.8, -0.75) + load
        r = ident.estimate_breakaway(x, tq, rated, amp, loaded=loaded)
        assert r.ok, r.reason
        b = r.breakaway_pct
        if loaded:
            assert not r.directions_split
            assert b["positive"] == b["negative"] == pytest.approx(7.75, rel=1e-6)
        else:
            assert r.directions_split
            assert (b["positive"], b["negative"]) == pytest.approx(
                (8.0 + 10 * load, 7.5 - 10 * load), rel=1e-6
            )
    frag = F.fragment_from_results("phi", "t", stiction=r)
    value, source = frag.entries["manipulator.joints.phi.friction.stiction_pct"]
    assert value == pytest.approx([7.75, 7.75]) and "mean of both directions" in source
    # the twin's run at the fixture's pressure says so too
    loaded_run = X.run_stiction(fixture_cfg, "phi", positions=[0.0], vent=False)
    assert not loaded_run.result.directions_split


def test_a_fragment_identified_on_a_suite_merges_over_the_suite(suite_path, tmp_path):
    """The suite is the machine's own configuration: a fragment identified there (a live
    stiction run of the right manipulator, here a made-up result) merges over it and
    names its manipulator; it used to be validated as a fixture and refused."""
    from twin.config import load_config

    st = ident.BreakawayResult(
        (0.0,), (0.8,), (0.75,), (0.025,), {"positive": 7.0, "negative": 7.0},
        directions_split=False,
    )  # fmt: skip
    frag = F.fragment_from_results("phi", "suite.toml", stiction=st, manipulator="right")
    path = tmp_path / "phi.toml"
    frag.write(path)
    assert "--joint phi --manipulator right on" in path.read_text()
    merged = load_config(suite_path, [path])
    assert merged.kind == "suite"
    assert list(merged.manipulator.joints["phi"].friction.stiction_pct) == [7.0, 7.0]
    assert list(load_config(suite_path).manipulator.joints["phi"].friction.stiction_pct) != [
        7.0,
        7.0,
    ]


def test_a_fragment_says_what_it_floored():
    """A backdrive factor under the model's floor of 1 is written as 1, with the measured
    value in the source, not replaced without a word."""
    fr = ident.FrictionResult(
        coulomb_pct={"positive": 10.0, "negative": 10.0},
        viscous_pct_at_rated_speed={"positive": 9.0, "negative": 9.0},
        backdrive_factor=0.97,
        inertia_kg_m2=12.0,
        residual_rms_Nm=0.1,
    )
    frag = F.fragment_from_results("phi", "fixture.toml", friction=fr)
    value, source = frag.entries["manipulator.joints.phi.friction.backdrive_factor"]
    assert value == 1.0 and "measured 0.970, below the model's floor 1" in source


@pytest.mark.parametrize("joint", ["phi", "theta"])
def test_the_plants_friction_has_fig5s_power_flow_hysteresis(fixture_cfg, joint):
    """Fig. 5: the friction is higher when the load back-drives the motor than when the
    motor drives (the loop of the friction-velocity plot).  Measured on the twin's plant
    by the large sines: the back-driven friction over the driving one is the configured
    factor (a plant without the hysteresis gives 1.0)."""
    r = X.run_friction(fixture_cfg, joint).result
    assert r.ok, r.reason
    f = fixture_cfg.manipulator.joints[joint].friction
    c = r.coulomb_pct
    drive = 0.5 * (c["positive"] + c["negative"])
    back = 0.5 * (c["positive_backdriven"] + c["negative_backdriven"])
    # the fit's factor (Coulomb and viscous together) is the configured one; the
    # back-driven Coulomb alone reads it within 10 % (Theta's few back-driven samples)
    assert r.backdrive_factor == pytest.approx(f.backdrive_factor, rel=0.05)
    assert back / drive == pytest.approx(f.backdrive_factor, rel=0.1), (back, drive)
    assert back / drive > 1.1
