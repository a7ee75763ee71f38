"""``mns identify`` through its command line (CONTRACT.md keys, exit codes, CSV input)."""

from __future__ import annotations

import json

import pytest

from app.cli import main


def run_cli(capsys, *argv):
    rc = main(["identify", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.parametrize(
    "kind,keys",
    [
        ("compliance", ["compliance_deg_per_Nm"]),
        ("stiction", ["breakaway_pct"]),
        ("friction", ["coulomb_pct", "viscous_pct_at_rated_speed"]),
    ],
)
def test_json_keys_theta_and_phi(capsys, kind, keys):
    joint = "phi" if kind == "compliance" else "theta"
    rc, out, err = run_cli(capsys, kind, "--joint", joint, "--json")
    assert rc == 0, err
    obj = json.loads(out)
    assert out.count("\n") == 1
    for k in keys:
        assert k in obj
    if kind != "compliance":
        assert set(obj[keys[0]]) >= {"positive", "negative"}
    if kind == "friction":  # Fig. 5's points for a plot, bounded, both power flows
        sm = obj["samples"]
        n = len(sm["velocity_motor_rad_s"])
        assert 100 < n <= 600 and len(sm["friction_Nm"]) == len(sm["backdriven"]) == n
        assert any(sm["backdriven"]) and not all(sm["backdriven"])


def test_frequency_response_json_plot_and_csv(capsys, tmp_path):
    png = tmp_path / "bode.png"
    csvp = tmp_path / "fr.csv"
    rc, out, err = run_cli(
        capsys, "frequency-response", "--json", "--plot", str(png), "--save-csv", str(csvp)
    )
    assert rc == 0, err
    obj = json.loads(out)
    for k in ("bandwidth_hz", "resonance_hz", "frequency_hz", "magnitude_db", "phase_deg"):
        assert k in obj
    assert png.stat().st_size > 10_000
    assert "frequency response" in err  # progress on stderr
    rc, out2, err = run_cli(capsys, "frequency-response", "--from-csv", str(csvp), "--json")
    assert rc == 0, err
    back = json.loads(out2)
    assert back["resonance_hz"] == pytest.approx(obj["resonance_hz"], abs=0.05)
    assert back["bandwidth_hz"] == pytest.approx(obj["bandwidth_hz"], rel=1e-3)


def test_gain_json(capsys):
    rc, out, err = run_cli(capsys, "gain", "--json")
    assert rc == 0, err
    obj = json.loads(out)
    assert (
        obj["acceleration_rms_error"]["central_difference"]
        > obj["acceleration_rms_error"]["algebraic"]
    )


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["friction", "--joint", "wrist"], "--joint"),
        (["friction", "--from-csv", "/nonexistent.csv"], "does not exist"),
        (["friction", "--config", "/nonexistent.toml"], "does not exist"),
        (["nothing"], "invalid choice"),
        (["load", "--joint", "theta"], "Phi"),
        (["compliance", "--joint", "theta"], "Phi"),
        (["gain", "--disk-inertia", "0.1"], "gain from a log only"),
        (["gain", "--from-csv", "/x.csv", "--disk-inertia", "-1"], "--disk-inertia must be"),
        (["load", "--from-csv", "/nonexistent.csv"], "--friction-fragment"),
        (["friction", "--friction-fragment", "/x.toml"], "load only"),
        (["friction", "--seed", "-1"], "--seed"),
        (["friction", "--fragment", "/no/such/dir/f.toml"], "does not exist"),
        (["frequency-response", "--save-csv", "/no/such/dir/r.csv"], "does not exist"),
        (["friction", "--plot", "/no/such/dir/p.png"], "does not exist"),
        (["stiction", "--loaded"], "apply to stiction from a log only"),
        (["friction", "--from-csv", "/x.csv", "--no-loaded"], "stiction from a log only"),
    ],
)
def test_bad_input_exit_2_one_line(capsys, argv, needle):
    with pytest.raises(SystemExit) as ei:
        rc = main(["identify", *argv])
        raise SystemExit(rc)
    assert ei.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err


def test_load_from_the_twin_and_from_its_csv_agree(capsys, tmp_path):
    """The load table from the twin run, and from that run's CSV with the friction
    fragment of a vented friction run: the same table, and a fragment for the controller."""
    frag, csvp, fr = tmp_path / "load.toml", tmp_path / "load.csv", tmp_path / "fr.toml"
    rc, out, err = run_cli(
        capsys, "load", "--json", "--fragment", str(frag), "--save-csv", str(csvp)
    )
    assert rc == 0, err
    twin = json.loads(out)
    assert len(twin["position_rad"]) == len(twin["torque_joint_Nm"]) >= 2
    assert "[controller.load_estimate]" in frag.read_text()
    rc, _, err = run_cli(capsys, "friction", "--json", "--fragment", str(fr))
    assert rc == 0, err
    rc, out, err = run_cli(capsys, "load", "--json", "--from-csv", str(csvp),
                           "--friction-fragment", str(fr))  # fmt: skip
    assert rc == 0, err
    log = json.loads(out)
    assert log["source"] == "csv"
    d = [abs(a - b) for a, b in zip(log["torque_joint_Nm"], twin["torque_joint_Nm"], strict=True)]
    assert max(d) < 0.5, d  # N m of about 250 (measured 0.2)


def _log(path, t):
    import numpy as np

    from servo import identification as ident

    t = np.asarray(t, float)
    ident.write_recording_csv(path, t, {}, ["left"])
    return str(path)


@pytest.mark.parametrize(
    "kind", ["gain", "compliance", "frequency-response", "stiction", "friction"]
)
@pytest.mark.parametrize(
    "t,needle",
    [
        ([0.0, 0.0005], "2 rows"),
        ([float("nan")] + [0.0005 * k for k in range(1, 40)], "t_s is not finite at row 0"),
        ([0.0005 * k for k in range(400)], None),  # the right layout, nothing in it
    ],
    ids=["two rows", "nan time", "all zero"],
)
def test_a_log_no_estimate_fits_exits_2_with_one_line(capsys, tmp_path, kind, t, needle):
    """A CSV in the recordings layout that no estimate can use: one line on stderr naming
    why, nothing on stdout (no traceback, no LAPACK message), exit 2 -- or, for a log the
    estimator takes but finds nothing in, its own failed-run exit 1 with its reason, and
    with --json its one JSON object (``success`` false, the ``reason``; review: a failed
    run printed none)."""
    rc, out, err = run_cli(capsys, kind, "--from-csv", _log(tmp_path / "x.csv", t), "--json")
    lines = err.strip().splitlines()
    assert len(lines) == 1, (rc, out, err)
    if needle is not None:
        assert rc == 2 and needle in lines[0] and out == "", (rc, lines, out)
    else:  # the estimator's own reason (exit 1), or the fit's failure named (exit 2)
        assert rc in (1, 2) and lines[0].startswith(f"mns identify: error: {kind}"), (rc, lines)
        if rc == 2:
            assert out == "", out
        else:
            doc = json.loads(out, parse_constant=lambda w: pytest.fail(f"{w} in the JSON"))
            assert doc["success"] is False and doc["kind"] == kind, doc
            assert doc["reason"] and doc["reason"] in lines[0], (doc, lines)


_T = [0.0005 * k for k in range(400)]  # a log's time at the servo rate


@pytest.mark.parametrize(
    "kind", ["gain", "compliance", "frequency-response", "stiction", "friction"]
)
@pytest.mark.parametrize(
    "t,needle",
    [
        ([0.0] * 400, "t_s does not strictly increase at row 1 (line 3)"),
        (_T[:200] + [_T[199]] * 200, "t_s does not strictly increase at row 200 (line 202)"),
        ([-x for x in _T], "t_s does not increase: it goes back at 399"),
        (_T[:50] + [float("inf")] + _T[51:], "t_s is not finite at row 50 (line 52)"),
    ],
    ids=["constant", "stands still", "backwards", "infinite"],
)
def test_a_log_whose_time_does_not_increase_exits_2_naming_the_row(
    capsys, tmp_path, kind, t, needle
):  # fmt: skip
    """Review: a log whose ``t_s`` stood still divided by its zero median step
    (ZeroDivisionError traceback); refused on reading, naming the column and the row."""
    rc, out, err = run_cli(capsys, kind, "--from-csv", _log(tmp_path / "x.csv", t), "--json")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and out == "", (rc, out, err)
    assert lines[0].startswith("mns identify: error: --from-csv: ") and needle in lines[0], lines


def test_a_log_of_runs_one_after_another_is_still_read(tmp_path):
    """A log may hold runs each starting its time again (the frequency response's, one
    run per frequency): a step back begins a run and is not refused."""
    import numpy as np

    from servo import identification as ident

    run = 0.0005 * np.arange(1, 300)
    rec = ident.read_recording_csv(_log(tmp_path / "runs.csv", np.concatenate([run, run])))
    assert rec.t_s.size == 2 * run.size


def test_from_recording_names_what_the_directory_lacks(capsys, tmp_path):
    """Review: a directory without ``data.f64`` was said not to exist."""
    (tmp_path / "rec").mkdir()
    rc, out, err = run_cli(capsys, "friction", "--from-recording", str(tmp_path / "rec"))
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and out == "", (rc, out, err)
    assert "no data.f64 in it" in lines[0] and "does not exist" not in lines[0], lines
    rc, out, err = run_cli(capsys, "friction", "--from-recording", str(tmp_path / "nowhere"))
    assert rc == 2 and "does not exist" in err, err


def test_a_log_the_csv_reader_refuses_is_one_line_exit_2(capsys, tmp_path):
    """Review: a field past the csv module's limit raised csv.Error, no ValueError: a
    traceback instead of one line."""
    p = tmp_path / "huge.csv"
    p.write_text("t_s,left.phi.reference\n" + "1" * 200_000 + ",0\n")
    rc, out, err = run_cli(capsys, "friction", "--from-csv", str(p))
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "not a CSV log" in lines[0], (rc, err)


def test_friction_of_a_log_whose_torque_sign_is_flipped_fails_with_its_reason(capsys, tmp_path):
    """Review: a log whose torque sign disagrees with its encoder's fits a negative
    friction, which the fragment wrote as 0 without a word; now the run fails (exit 1)
    and says why, with its JSON."""
    import csv

    good = tmp_path / "fr.csv"
    rc, _, err = run_cli(capsys, "friction", "--joint", "theta", "--save-csv", str(good))
    assert rc == 0, err
    rows = list(csv.reader(good.open()))
    torques = ("torque_command_Nm", "torque_motor_Nm")
    flip = [i for i, h in enumerate(rows[0]) if h.endswith(torques)]
    for r in rows[1:]:
        for i in flip:
            r[i] = repr(-float(r[i]))
    bad = tmp_path / "flipped.csv"
    with bad.open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    frag = tmp_path / "f.toml"
    rc, out, err = run_cli(capsys, "friction", "--joint", "theta", "--from-csv", str(bad),
                           "--json", "--fragment", str(frag))  # fmt: skip
    assert rc == 1 and "cannot be negative" in err, (rc, err)
    assert json.loads(out)["success"] is False and not frag.exists()


def test_a_window_on_a_log_of_several_runs_is_refused(capsys, tmp_path):
    """Review: --window on a log whose time starts again (several runs, as the twin's
    frequency response writes it) took the rows of the runs between in."""
    csvp = tmp_path / "fr.csv"
    rc, _, err = run_cli(capsys, "frequency-response", "--save-csv", str(csvp))
    assert rc == 0, err
    rc, out, err = run_cli(capsys, "frequency-response", "--from-csv", str(csvp),
                           "--window", "0.1", "0.5")  # fmt: skip
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "goes back" in lines[0], (rc, err)


def test_gain_from_a_log_takes_the_disk_it_was_run_with(capsys, tmp_path):
    """Review: the gain from a log assumed the twin's 0.05 kg m^2 disk; the ratio found
    is J a / u, so a rig's other disk gave a table off in proportion.  --disk-inertia
    names it: the ratios scale with the inertia, the twin's log with its own disk gives
    the twin run's table."""
    csvp = tmp_path / "gain.csv"
    rc, out, err = run_cli(capsys, "gain", "--json", "--save-csv", str(csvp))
    assert rc == 0, err
    twin = json.loads(out)
    rc, out, err = run_cli(capsys, "gain", "--from-csv", str(csvp), "--json")
    assert rc == 0, err
    same = json.loads(out)
    rc, out, err = run_cli(capsys, "gain", "--from-csv", str(csvp), "--json",
                           "--disk-inertia", "0.1")  # fmt: skip
    assert rc == 0, err
    heavier = json.loads(out)
    for a, b in zip(same["ratio"], twin["ratio"], strict=True):
        assert abs(a - b) < 0.01 * abs(b), (same["ratio"], twin["ratio"])
    scale = [h / s for h, s in zip(heavier["ratio"], same["ratio"], strict=True)]
    # (J_rotor + 0.1) / (J_rotor + 0.05), the same at every level
    assert twin["disk_inertia_kg_m2"] == 0.05
    assert max(scale) - min(scale) < 1e-9 and 1.5 < scale[0] < 2.0, scale
