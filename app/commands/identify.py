"""``mns identify {gain,compliance,frequency-response,stiction,friction,load}`` (CONTRACT.md;
``load`` is an addition: the fixture's air-piston torque on Phi as the controller's T_m-hat).

Runs the paper's Sec. III experiment on a simulated twin of the configuration (or reads a
log in the recordings' CSV layout with ``--from-csv``) and prints what it identified.  With
``--json`` exactly one JSON object goes to stdout; progress goes to stderr.  ``--fragment``
writes the identified values as a TOML fragment (:mod:`servo.id_fragment`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from app.commands import output_path, plot_path
from app.worker import plain
from servo.sources import ConfigError

KINDS = ("gain", "compliance", "frequency-response", "stiction", "friction", "load")
DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "fixture.toml"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "identify",
        help="run a Sec. III identification experiment on the twin or a recorded log",
        description="Identify gain, compliance, frequency response, stiction or friction "
        "(paper Sec. III), or Phi's position-dependent load (the air piston, for the "
        "controller's T_m-hat), on a simulated twin of --config, or from a recorded CSV log. "
        "Percentages are of the motor's rated torque.",
    )
    p.add_argument("kind", choices=KINDS)
    p.add_argument("--joint", choices=("theta", "phi"), default="phi")
    p.add_argument("--manipulator", choices=("left", "right"), default="left")
    p.add_argument(
        "--config",
        type=Path,
        default=DEFAULT_CONFIG,
        help="fixture configuration (default configs/fixture.toml)",
    )
    p.add_argument(
        "--from-csv",
        type=Path,
        default=None,
        metavar="FILE",
        help="identify from a log in the recordings' CSV layout instead",
    )
    p.add_argument(
        "--from-recording",
        type=Path,
        default=None,
        metavar="DIR",
        help="identify from a console recording's directory (its float64 rows) instead",
    )
    p.add_argument(
        "--window",
        type=float,
        nargs=2,
        default=None,
        metavar=("T0", "T1"),
        help="with --from-csv: only the rows with T0 <= t_s <= T1 (s; a live experiment's "
        "window in a session's recording)",
    )
    p.add_argument(
        "--load-degree",
        type=int,
        default=None,
        help="friction: a polynomial load in position of this degree is fitted beside the "
        "friction (-1: none, the load removed; a live suite's gravity and magnetics need "
        "one: the default with --from-recording, 6; else -1)",
    )
    p.add_argument(
        "--loaded",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="stiction from a log: the joint carried a load (the piston under pressure; "
        "gravity and the other magnet on the suite), so the two directions are given their "
        "mean, not split (default: yes with --from-recording, no with --from-csv)",
    )
    p.add_argument(
        "--friction-fragment",
        type=Path,
        default=None,
        metavar="TOML",
        help="load: the joint's friction, as mns identify friction --fragment wrote it "
        "(vented); needed from a log, optional on the twin (which otherwise identifies it)",
    )
    p.add_argument(
        "--disk-inertia",
        type=float,
        default=None,
        metavar="KG_M2",
        help="gain from a log: the inertia of the disk on the motor shaft, kg m^2 (default "
        "the twin's test disk, 0.05); the ratio found scales with it",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", type=plot_path, default=None, metavar="PNG")
    p.add_argument(
        "--fragment",
        type=output_path,
        default=None,
        metavar="TOML",
        help="write the identified values as a config fragment",
    )
    p.add_argument(
        "--save-csv",
        type=output_path,
        default=None,
        metavar="FILE",
        help="write the twin run's log in the recordings' CSV layout",
    )
    p.add_argument(
        "--noise-counts",
        type=float,
        default=1.0,
        help="encoder noise of the twin, counts rms (default 1)",
    )
    p.add_argument("--seed", type=int, default=0, help="the twin's noise seed (>= 0)")
    p.set_defaults(func=run)


def _fail(msg: str, code: int = 2) -> int:
    print(f"mns identify: error: {msg}", file=sys.stderr)
    return code


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from servo import id_experiments as X
    from servo import identification as ident
    from servo.config import FixtureConfig, load_fixture
    from twin.config import load_config

    if not 0 <= args.seed < 2**31:
        return _fail(f"--seed must be in [0, 2**31); got {args.seed}")
    if args.noise_counts < 0 or not math.isfinite(args.noise_counts):
        return _fail(f"--noise-counts must be >= 0; got {args.noise_counts}")
    if args.from_csv is not None and args.from_recording is not None:
        return _fail("--from-csv and --from-recording exclude each other")
    if args.window is not None and args.from_csv is None and args.from_recording is None:
        return _fail("--window applies to --from-csv or --from-recording only")
    if args.window is not None and not (
        all(math.isfinite(x) for x in args.window) and args.window[0] < args.window[1]
    ):
        return _fail(f"--window needs finite T0 < T1; got {args.window}")
    if args.load_degree is None:  # a console recording is of a live suite's joint
        args.load_degree = X.LIVE_LOAD_DEGREE if args.from_recording is not None else -1
    if args.loaded is None:
        args.loaded = args.from_recording is not None
    elif args.kind != "stiction" or (args.from_csv is None and args.from_recording is None):
        return _fail("--loaded / --no-loaded apply to stiction from a log only")
    if not -1 <= args.load_degree <= 8 or args.load_degree == 0:
        return _fail(f"--load-degree must be -1 or 1..8; got {args.load_degree}")
    if args.kind == "load" and args.joint != "phi":
        return _fail("load: the air piston acts on Phi; use --joint phi")
    if args.kind == "compliance" and args.joint != "phi":
        # Sec. III: "the total compliance on Phi"; Theta's motor drives it rigidly, so a
        # locked-load test there measures the encoder's quantization (review)
        return _fail("compliance: the cable's compliance is Phi's (Sec. III); use --joint phi")
    if args.disk_inertia is not None and not (
        args.kind == "gain" and (args.from_csv is not None or args.from_recording is not None)
    ):
        return _fail("--disk-inertia applies to gain from a log only (the twin's disk is known)")
    if args.disk_inertia is not None and not (
        math.isfinite(args.disk_inertia) and 0.0 < args.disk_inertia <= 100.0
    ):
        return _fail(f"--disk-inertia must be in (0, 100] kg m^2; got {args.disk_inertia}")
    if args.friction_fragment is not None and args.kind != "load":
        return _fail("--friction-fragment applies to load only")
    if (
        args.kind == "load"
        and (args.from_csv is not None or args.from_recording is not None)
        and args.friction_fragment is None
    ):
        return _fail("load from a log needs --friction-fragment TOML (the vented friction run's)")
    try:
        # a recording's data sheet may come from the suite's configuration; the twin runs
        # of Sec. III are the fixture's
        from_log = args.from_csv is not None or args.from_recording is not None
        # Any: a fixture for the twin runs (checked below), a suite's data sheet for a log
        cfg: Any = load_config(args.config) if from_log else load_fixture(args.config)
    except ConfigError as exc:
        return _fail(str(exc))
    if not from_log and not isinstance(cfg, FixtureConfig):
        return _fail("--config must be a fixture configuration")
    if not from_log and args.manipulator != "left":
        return _fail("the fixture has one manipulator, 'left'")
    ds = X.datasheet(cfg, args.joint)
    rec = None
    jl = None
    if from_log:
        try:
            if args.from_recording is not None:
                from app.recordings import DATA_FILE, read_recording  # noqa: PLC0415

                if not args.from_recording.is_dir():
                    raise FileNotFoundError(args.from_recording)
                if not (args.from_recording / DATA_FILE).is_file():
                    return _fail(
                        f"--from-recording {str(args.from_recording)!r}: no {DATA_FILE} in it "
                        "(not a recording's directory, or nothing recorded yet)"
                    )
                rec = read_recording(args.from_recording)
            else:
                rec = ident.read_recording_csv(args.from_csv)
            jl = X.JointLog.from_recording(rec, args.manipulator, args.joint)
            if args.window is not None:
                t0, t1 = args.window
                back = np.flatnonzero(np.diff(jl.t_s) <= 0)
                if back.size:  # a log of several runs, each from t = 0 again
                    return _fail(
                        f"--window {t0:g} {t1:g}: t_s goes back at row {int(back[0]) + 1} (a "
                        "log of several runs): a window needs one run's time; cut it first"
                    )
                keep = np.flatnonzero((jl.t_s >= t0) & (jl.t_s <= t1))
                if keep.size < 10:
                    return _fail(f"--window {t0:g} {t1:g}: no rows in it")
                jl = jl.sliced(slice(int(keep[0]), int(keep[-1]) + 1))
                ident.check_time(jl.t_s, f"--window {t0:g} {t1:g}")
        except FileNotFoundError:
            return _fail(f"{str(args.from_csv or args.from_recording)!r} does not exist")
        except (OSError, ValueError) as exc:
            return _fail(f"{'--from-csv' if args.from_csv else '--from-recording'}: {exc}")
    if jl is None:
        return _identify(args, cfg, ds, None)
    try:
        return _identify(args, cfg, ds, jl)
    except ValueError as exc:  # numpy's LinAlgError too: a log the estimate cannot fit
        src = "--from-csv" if args.from_csv else "--from-recording"
        return _fail(f"{args.kind} from {src}: the log does not fit the estimate ({exc})")


def _identify(args: argparse.Namespace, cfg: Any, ds: Any, jl: Any) -> int:
    """The estimate (of the twin's own run when ``jl`` is None, else of the log) and its
    outputs; returns the exit code."""
    from servo import id_experiments as X
    from servo import id_fragment as F
    from servo import identification as ident

    common = dict(noise_counts=args.noise_counts, seed=args.seed, progress=_progress)
    jl_is_log = jl is not None  # (jl is the twin run's log below otherwise)
    out: dict[str, Any] = {
        "kind": args.kind,
        "config": str(args.config),
        "manipulator": args.manipulator,
        "joint": args.joint,
        "source": "twin" if jl is None else ("recording" if args.from_recording else "csv"),
        "rated_torque_Nm": ds.rated_torque_Nm,
        "rated_speed_rad_s": ds.rated_speed_rad_s,
    }
    frag_kw: dict[str, Any] = {}
    plot: Any = None
    log_for_csv = None
    ok, reason = True, ""
    kind = args.kind
    if kind == "gain":
        if jl is not None:
            res = ident.estimate_gain(
                jl.t_s,
                jl.position_motor * ds.gear_ratio,
                jl.torque_command_Nm,
                ds.rotor_inertia_kg_m2
                + (X.GAIN_DISK_INERTIA_KG_M2 if args.disk_inertia is None else args.disk_inertia),
                grid_Nm=cfg.manipulator.joints[args.joint].motor.gain_table_torque_Nm,
            )
            extra: dict[str, Any] = {}
        else:
            g = X.run_gain(cfg, args.joint, **common)
            res = g.result
            extra = {
                "acceleration_rms_error": {
                    "algebraic": g.rms_error_algebraic,
                    "central_difference": g.rms_error_central,
                },
                "acceleration_relative_error_algebraic": g.relative_error_algebraic,
                "disk_inertia_kg_m2": g.disk_inertia_kg_m2,
            }
            log_for_csv = X.JointLog(
                g.t_s,
                np.zeros_like(g.t_s),
                g.angle_motor_rad / ds.gear_ratio,
                g.angle_motor_rad / ds.gear_ratio,
                g.torque_command_Nm,
                np.zeros_like(g.t_s),
            )
        out.update(
            torque_command_Nm=list(res.torque_command_Nm),
            ratio=list(res.ratio),
            table_torque_Nm=list(res.table_torque_Nm),
            table_ratio=list(res.table_ratio),
            **extra,
        )
        ok, reason = res.ok, res.reason
        frag_kw["gain"] = res
        plot = ("gain", res)
    elif kind == "compliance":
        if jl is None:
            r = X.run_compliance(cfg, args.joint, **common)
            jl, cres = r.log, r.result
            log_for_csv = jl
        else:
            cres = X.compliance_from_log(jl, ds)
        out.update(
            compliance_deg_per_Nm=cres.compliance_deg_per_Nm,
            residual_rms_deg=cres.residual_rms_deg,
            points={
                "torque_Nm": list(cres.torque_Nm),
                "angle_motor_deg": list(cres.angle_motor_deg),
            },
        )
        ok, reason = cres.ok, cres.reason
        mech = cfg.manipulator.mechanism
        if args.joint == "phi":
            frag_kw["compliance"] = cres
            frag_kw["drive"] = (mech.N_P, mech.r_alpha)
        plot = ("compliance", cres)
    elif kind == "frequency-response":
        b, a = X.controller_coefficients(cfg, args.joint)
        if jl is None:
            r = X.run_frequency_response(cfg, args.joint, **common)
            jl, fr = r.log, r.result
            log_for_csv = jl
        else:
            fr = X.frequency_response_from_log(jl, b, a, cfg.servo.period_s)
        out.update(
            bandwidth_hz=X.json_number(fr.bandwidth_hz),
            resonance_hz=X.json_number(fr.resonance_hz),
            peak_db=X.json_number(fr.peak_db),
            peak_hz=X.json_number(fr.peak_hz),
            frequency_hz=list(fr.frequency_hz),
            magnitude_db=list(fr.magnitude_db),
            phase_deg=list(fr.phase_deg),
            nominal={
                "magnitude_db": list(fr.nominal_magnitude_db),
                "phase_deg": list(fr.nominal_phase_deg),
            },
        )
        ok, reason = fr.ok, fr.reason
        plot = ("frequency-response", fr)
    elif kind == "stiction":
        amp = math.radians(0.25 if args.joint == "phi" else 0.1)
        if jl is None:
            r = X.run_stiction(cfg, args.joint, **common)
            jl, st = r.log, r.result
            log_for_csv = jl
            if args.joint == "phi":
                p = X.run_stiction(
                    cfg,
                    "phi",
                    vent=False,
                    noise_counts=args.noise_counts,
                    seed=args.seed + 1,
                    progress=_progress,
                )
                ld = ident.estimate_load_dependence([p.result], st)
                frag_kw["stiction_load"] = ld
                out["load_dependence"] = {
                    "coefficient": X.json_number(ld.coefficient),
                    "breakaway_at_zero_load_pct": 100
                    * ld.breakaway_at_zero_load_Nm
                    / ds.rated_torque_Nm,
                    "load_Nm": list(ld.load_Nm),
                    "mean_breakaway_pct": [
                        100 * x / ds.rated_torque_Nm for x in ld.mean_breakaway_Nm
                    ],
                }
        else:
            st = ident.estimate_breakaway(
                jl.position_motor, jl.torque_motor_Nm, ds.rated_torque_Nm, amp,
                loaded=bool(args.loaded),
            )  # fmt: skip
        out.update(X.stiction_json(st, ds))
        ok, reason = st.ok, st.reason
        frag_kw["stiction"] = st
        plot = ("stiction", st)
    elif kind == "load":
        fr_given = None
        if args.friction_fragment is not None:
            try:
                fr_given = _friction_of_fragment(args.friction_fragment, args.joint)
            except (OSError, ConfigError, KeyError, TypeError, ValueError) as exc:
                return _fail(f"--friction-fragment: {exc}")
        if jl is None:
            # the twin identifies its vented friction first, unless a fragment gives it
            r = X.run_load(cfg, args.joint, friction=fr_given, **common)
            jl, lres = r.log, r.result
            log_for_csv = jl
        else:
            assert fr_given is not None  # checked above: a log needs the fragment
            lres = X.load_from_logs(X.split_runs(jl), ds, fr_given)
        ok, reason = lres.ok, lres.reason
        out.update(
            position_rad=list(lres.position),
            torque_joint_Nm=list(lres.torque_joint_Nm),
            residual_rms_Nm=X.json_number(lres.residual_rms_Nm),
            samples=lres.samples,
        )
        frag_kw["load"] = lres
        plot = ("load", lres)
    else:
        if jl is None:
            r = X.run_friction(cfg, args.joint, **common)
            jl, fr_res = r.log, r.result
            log_for_csv = jl
        else:
            fr_res = X.friction_from_logs(X.split_runs(jl), ds, load_degree=args.load_degree)
        ok, reason = fr_res.ok, fr_res.reason
        if ok:
            out.update(X.friction_json(fr_res))
        frag_kw["friction"] = fr_res
        plot = ("friction", (fr_res, ds))
    if not ok:
        if args.json:  # exactly one JSON object, a failed run's too (CONTRACT.md)
            failed = plain({**out, "success": False, "reason": str(reason)})
            print(json.dumps(failed, allow_nan=False))
        return _fail(f"{kind}: {reason}", 1)
    out["success"] = True
    if args.save_csv is not None and log_for_csv is not None:
        log_for_csv.write_csv(args.save_csv, args.manipulator, args.joint)
    if args.fragment is not None:
        frag = F.fragment_from_results(
            args.joint,
            Path(args.config).name,
            # a suite's log names its manipulator (the twin runs are the fixture's one)
            manipulator=args.manipulator if jl_is_log else None,
            **frag_kw,
        )
        frag.write(args.fragment)
        out["fragment"] = str(args.fragment)
    if args.plot is not None:
        _plot(plot, args.plot, args.joint)
    if args.json:
        print(json.dumps(plain(out), allow_nan=False))  # not finite: null, numpy: plain
    else:
        _print_human(out)
    return 0


def _friction_of_fragment(path: Path, joint: str) -> Any:
    """The friction model of a fragment written by ``mns identify friction --fragment``."""
    from servo import identification as ident
    from servo.sources import load_toml_with_sources

    f = load_toml_with_sources(path).data["manipulator"]["joints"][joint]["friction"]
    return ident.friction_from_values(
        f["coulomb_pct"], f["viscous_pct_at_rated_speed"], f.get("backdrive_factor", 1.0)
    )


def _print_human(out: dict[str, Any]) -> None:
    k = out["kind"]
    j = out["joint"]
    if k == "gain":
        pairs = ", ".join(
            f"{t:.1f} N m: {r:.3f}"
            for t, r in zip(out["torque_command_Nm"], out["ratio"], strict=False)
        )
        print(f"gain {j}: delivered/commanded {pairs}")
        if "acceleration_rms_error" in out:
            e = out["acceleration_rms_error"]
            print(
                f"acceleration rms error: algebraic {e['algebraic']:.3g} rad/s^2, "
                f"central differences {e['central_difference']:.3g} rad/s^2"
            )
    elif k == "compliance":
        print(
            f"compliance {j}: {out['compliance_deg_per_Nm']:.4f} deg/N m "
            f"(residual {out['residual_rms_deg']:.4f} deg)"
        )
    elif k == "frequency-response":
        print(
            f"frequency response {j}: bandwidth {out['bandwidth_hz']} Hz, "
            f"resonance {out['resonance_hz']} Hz"
        )
    elif k == "load":
        pairs = ", ".join(
            f"{math.degrees(p):.0f} deg: {t:.1f} N m"
            for p, t in zip(out["position_rad"], out["torque_joint_Nm"], strict=False)
        )
        print(f"load on {j} (joint N m): {pairs} (fit residual {out['residual_rms_Nm']} N m)")
    elif k == "stiction":
        b = out["breakaway_pct"]
        split = "" if out.get("directions_split", True) else " (both: their mean; loaded)"
        print(
            f"stiction {j}: breakaway +{b['positive']:.2f} % / -{b['negative']:.2f} % "
            f"of rated torque{split}"
        )
        if "load_dependence" in out:
            print(f"load dependence: {out['load_dependence']['coefficient']} N m per N m of load")
    else:
        c, v = out["coulomb_pct"], out["viscous_pct_at_rated_speed"]
        print(
            f"friction {j}: Coulomb +{c['positive']:.2f} % / -{c['negative']:.2f} %, "
            f"viscous at rated speed +{v['positive']:.2f} % / -{v['negative']:.2f} %, "
            f"backdrive factor {out['backdrive_factor']}"
        )


def _plot(plot: Any, path: Path, joint: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kind, res = plot
    if kind == "frequency-response":
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.4, 5.2), sharex=True)
        f = np.asarray(res.frequency_hz)
        a1.semilogx(f, res.nominal_magnitude_db, "b-", label="nominal (springless)")
        a1.semilogx(f, res.magnitude_db, "r.-", label="actual (twin)")
        a1.axhline(res.magnitude_db[0] - 3, color="0.6", lw=0.8, ls=":")
        a1.set_ylabel("magnitude, dB")
        a1.legend(loc="lower left", fontsize=8)
        a1.set_title(
            f"{joint} reference to measured position: bandwidth "
            f"{res.bandwidth_hz:.1f} Hz, cable mode {res.resonance_hz:.1f} Hz",
            fontsize=9,
        )
        a2.semilogx(f, res.nominal_phase_deg, "b-")
        a2.semilogx(f, res.phase_deg, "r.-")
        a2.set_ylabel("phase, deg")
        a2.set_xlabel("frequency, Hz")
        for a in (a1, a2):
            a.grid(True, which="both", lw=0.3)
    elif kind == "friction":
        from servo.identification import REGIMES, friction_model

        fr, ds = res
        fig, ax = plt.subplots(figsize=(6.4, 4.4))
        v = np.asarray(fr.velocity_motor_rad_s)
        y = np.asarray(fr.friction_Nm)
        rg = np.asarray(fr.regime)
        vl = v / ds.gear_ratio
        ax.plot(vl, 100 * y / ds.rated_torque_Nm, ".", ms=1.5, color="0.6", label="measured")
        colors = ("C0", "C1", "C2", "C3")
        for r, name in enumerate(REGIMES):
            m = rg == r
            if not m.any():
                continue
            o = np.argsort(v[m])
            fit = friction_model(v[m][o], rg[m][o], fr, ds.rated_torque_Nm, ds.rated_speed_rad_s)
            ax.plot(
                vl[m][o],
                100 * fit / ds.rated_torque_Nm,
                "-",
                color=colors[r],
                label=f"fit, {name.replace('_', ' ')}",
            )
        ax.set_xlabel(f"{joint} load velocity, rad/s")
        ax.set_ylabel("friction, % of rated motor torque")
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=7)
    elif kind == "gain":
        fig, ax = plt.subplots(figsize=(6.4, 4))
        ax.plot(res.torque_command_Nm, res.ratio, "o-", label="identified")
        ax.plot(res.table_torque_Nm, res.table_ratio, "s", mfc="none", label="table grid")
        ax.set_xlabel("|commanded torque|, N m")
        ax.set_ylabel("delivered / commanded")
        ax.grid(True, lw=0.3)
        ax.legend()
    elif kind == "compliance":
        fig, ax = plt.subplots(figsize=(6.4, 4))
        T = np.asarray(res.torque_Nm)
        ax.plot(T, res.angle_motor_deg, "o", label="settled steps")
        ax.plot(
            T,
            res.compliance_deg_per_Nm * T + res.offset_deg,
            "-",
            label=f"fit {res.compliance_deg_per_Nm:.4f} deg/N m",
        )
        ax.set_xlabel("motor torque, N m")
        ax.set_ylabel("motor shaft angle, deg")
        ax.grid(True, lw=0.3)
        ax.legend()
    elif kind == "load":
        fig, ax = plt.subplots(figsize=(6.4, 4))
        ax.plot(np.degrees(res.position), res.torque_joint_Nm, "o-", label="identified table")
        ax.set_xlabel(f"{joint}, deg")
        ax.set_ylabel("load torque on the joint, N m")
        ax.set_title(f"fit residual {res.residual_rms_Nm:.3g} N m at the motor", fontsize=9)
        ax.grid(True, lw=0.3)
        ax.legend()
    else:
        fig, ax = plt.subplots(figsize=(6.4, 4))
        p = np.degrees(res.position)
        ax.plot(p, res.positive_Nm, "o-", label="positive")
        ax.plot(p, res.negative_Nm, "s-", label="negative")
        ax.set_xlabel(f"{joint}, deg")
        ax.set_ylabel("breakaway torque, N m")
        ax.grid(True, lw=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
