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
