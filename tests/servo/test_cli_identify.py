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
        (["load", "--from-csv", "/nonexistent.csv"], "--friction-fragment"),
        (["friction", "--friction-fragment", "/x.toml"], "load only"),
        (["friction", "--seed", "-1"], "--seed"),
        (["friction", "--fragment", "/no/such/dir/f.toml"], "does not exist"),
        (["frequency-response", "--save-csv", "/no/such/dir/r.csv"], "does not exist"),
        (["friction", "--plot", "/no/such/dir/p.png"], "does not exist"),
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
