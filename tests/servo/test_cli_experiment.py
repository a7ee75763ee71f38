"""``mns experiment`` through the command line, as a script would call it (CONTRACT.md)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from app.cli import main


def _run(args, capsys):
    rc = main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_step_json(capsys, tmp_path):
    png = tmp_path / "step.png"
    rc, out, err = _run(
        [
            "experiment",
            "step",
            "--joint",
            "phi",
            "--amplitude-deg",
            "3",
            "--duration",
            "0.5",
            "--sample-rate",
            "500",
            "--json",
            "--plot",
            str(png),
        ],
        capsys,
    )
    assert rc == 0
    d = json.loads(out)  # exactly one JSON object on stdout
    assert d["kind"] == "step" and d["joint"] == "phi" and d["controller"] == "ctc"
    assert d["unit"] == "rad" and d["manipulator"] == "left"
    assert set(d["metrics"]) == {
        "rise_time_s",
        "settling_time_s",
        "overshoot_pct",
        "steady_state_error",
        "max_tracking_error",
        "torque_rms_Nm",
        "torque_hf_rms_Nm",
    }
    t = d["samples"]["t_s"]
    assert t[1] - t[0] == pytest.approx(1 / 500, rel=1e-9)
    assert d["sample_rate_hz"] == pytest.approx(500, rel=1e-12)  # the rate as taken
    assert d["samples"]["reference"][-1] == pytest.approx(math.radians(3), rel=1e-12)
    assert png.stat().st_size > 1000


@pytest.mark.parametrize(
    "args",
    [
        ["experiment", "step", "--joint", "zeta", "--amplitude-mm", "5"],  # no zeta on the fixture
        ["experiment", "step", "--joint", "phi", "--amplitude-deg", "90"],  # beyond the limits
        ["experiment", "step", "--joint", "phi", "--amplitude-deg", "3", "--manipulator", "middle"],
        ["experiment", "step", "--joint", "phi", "--amplitude-deg", "3", "--amplitude-mm", "3"],
        ["experiment", "step", "--joint", "phi"],  # amplitude required
        ["experiment", "sine", "--joint", "phi", "--amplitude-deg", "10"],  # frequency required
        ["experiment", "step", "--joint", "phi", "--amplitude-mm", "3"],  # wrong unit
        # too short for the metrics' high-pass, or longer than any experiment
        ["experiment", "step", "--joint", "phi", "--amplitude-deg", "3", "--duration", "0.001"],
        ["experiment", "step", "--joint", "phi", "--amplitude-deg", "3", "--duration", "1e9"],
        ["experiment", "sine", "--joint", "phi", "--amplitude-deg", "3", "--frequency", "1e-12"],
        [
            "experiment",
            "sine",
            "--joint",
            "phi",
            "--amplitude-deg",
            "3",
            "--frequency",
            "0.5",
            "--cycles",
            "100000000",
        ],
        # a plot it could not write, said before the run
        ["experiment", "step", "--joint", "phi", "--amplitude-deg", "3", "--plot", "/tmp/x.txt"],
        # a plot into a directory that is not there: said before the run, not after it
        ["experiment", "step", "--joint", "phi", "--amplitude-deg", "3", "--plot", "/no/x.png"],
        ["experiment", "step", "--joint", "phi", "--amplitude-deg", "3", "--plot", "/tmp"],
    ],
)
def test_bad_arguments_exit_2_one_line(args, capsys):
    try:
        rc = main(args)
    except SystemExit as exc:  # argparse
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1


def test_help_via_subprocess():
    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "experiment", "sine", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and "--frequency" in r.stdout and "--cycles" in r.stdout


def test_suite_run_has_the_magnetic_surrogate(capsys):
    # issue #3 item 5: on the suite the CLI hands twin.magnetics' surrogate to the servo;
    # the run equals run_experiment with that surrogate, and differs from one without it
    # (the coaxial attraction pulls zeta with 171 N at home)
    import functools

    from servo.experiments import run_experiment
    from twin.config import DEFAULT_SUITE, load_config
    from twin.magnetics import magnetic_surrogate

    args = ["experiment", "step", "--joint", "zeta", "--amplitude-mm", "5", "--duration", "0.6"]
    rc, out, _ = _run([*args, "--config", str(DEFAULT_SUITE), "--json"], capsys)
    assert rc == 0
    got = json.loads(out)["metrics"]["steady_state_error"]
    cfg = load_config(DEFAULT_SUITE)
    kw = dict(kind="step", joint="zeta", amplitude=0.005, duration=0.6)
    with_mag = run_experiment(cfg, surrogate=functools.partial(magnetic_surrogate, cfg), **kw)
    without = run_experiment(cfg, **kw)
    assert got == pytest.approx(with_mag.metrics.steady_state_error, rel=1e-12)
    assert abs(got - without.metrics.steady_state_error) > 1e-6


def test_a_sample_rate_off_the_servo_grid_is_said_as_taken(capsys):
    """Contract review: 300 Hz on the 2 kHz servo takes every 7th sample (285.7 Hz), and
    the JSON said nothing of it; it says the rate as taken now."""
    rc, out, _ = _run(
        ["experiment", "step", "--joint", "phi", "--amplitude-deg", "3", "--duration", "0.5",
         "--sample-rate", "300", "--json"],
        capsys,
    )  # fmt: skip
    assert rc == 0
    d = json.loads(out)
    assert d["sample_rate_hz"] == pytest.approx(2000 / 7, rel=1e-12)
    t = d["samples"]["t_s"]
    assert t[1] - t[0] == pytest.approx(1 / d["sample_rate_hz"], rel=1e-9)
