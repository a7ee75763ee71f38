"""A broken configuration fails at load with one line naming the field, the value and
the rule (issue #2, STYLE.md: "suite.left.phi.gear_ratio must be > 0; got -120").

Each case edits the text of the real ``configs/fixture.toml`` or ``configs/suite.toml``
into ``tmp_path`` (one fault per file) and loads it through the public loaders
(:func:`servo.config.load_fixture`, :func:`twin.config.load_suite`).  Every edit must
match exactly once, so a change to the configs that makes a case vacuous fails here
instead of passing silently.  When the ``mns experiment`` command exists the same
faults are also checked through the CLI: exit code 2 and one line on stderr
(CONTRACT.md).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from servo.config import load_fixture
from servo.sources import ConfigError
from twin.config import load_suite

MAX_LINE = 600  # characters: one readable line, not a dump (at most three errors joined)


def _sub(pattern: str, repl: str) -> Callable[[str], str]:
    """An edit replacing the one match of ``pattern`` (multiline regex)."""

    def edit(text: str) -> str:
        new, n = re.subn(pattern, repl, text, flags=re.M)
        assert n == 1, f"edit {pattern!r} matched {n} times; the config changed shape"
        return new

    return edit


def _in_section(header: str, pattern: str, repl: str) -> Callable[[str], str]:
    """An edit replacing the one match of ``pattern`` inside the TOML table ``[header]``."""

    def edit(text: str) -> str:
        head = re.search(rf"^\[{re.escape(header)}\]\s*$", text, flags=re.M)
        assert head, f"no table [{header}]"
        nxt = re.search(r"^\[", text[head.end() :], flags=re.M)
        end = head.end() + (nxt.start() if nxt else len(text) - head.end())
        body, n = re.subn(pattern, repl, text[head.end() : end], flags=re.M)
        assert n == 1, f"edit {pattern!r} matched {n} times in [{header}]"
        return text[: head.end()] + body + text[end:]

    return edit


def _append(extra: str) -> Callable[[str], str]:
    return lambda text: text + extra


@dataclass(frozen=True)
class Fault:
    id: str
    config: str  # "fixture" or "suite"
    edit: Callable[[str], str]
    field: str  # the dotted field the message must name
    value: str | None  # how the offending value must appear (None: there is none)
    rule: str  # the rule the message must state


F, S = "fixture", "suite"
MECH = "manipulator.mechanism"

FAULTS = [
    Fault(
        "missing field",
        F,
        _sub(r"^M_Q .*\n", ""),
        f"fixture.{MECH}.M_Q",
        None,
        "is required but missing",
    ),
    Fault(
        "missing table",
        S,
        _sub(r"^\[safety\]\n(?:.+\n)+", ""),
        "suite.safety",
        None,
        "is required but missing",
    ),
    Fault(
        "negative mass",
        F,
        _sub(r"^(M_M +)= \{ value = 300\.0", r"\1= { value = -300.0"),
        f"fixture.{MECH}.M_M",
        "-300.0",
        "must be greater than 0",
    ),
    Fault(
        "zero inertia",
        F,
        _sub(r"^(I_Qz +)= \{ value = 3\.0", r"\1= { value = 0.0"),
        f"fixture.{MECH}.I_Qz",
        "0.0",
        "must be greater than 0",
    ),
    Fault(
        "negative principal inertia",
        S,
        _sub(r"value = \[5\.728, 5\.728", "value = [5.728, -5.728"),
        f"suite.{MECH}.I_M.1",
        "-5.728",
        "must be greater than 0",
    ),
    Fault(
        "not a number",
        F,
        _sub(r"^(M_M +)= \{ value = 300\.0", r"\1= { value = nan"),
        f"fixture.{MECH}.M_M",
        "nan",
        "must be a finite number",
    ),
    Fault(
        "Phi ratio not above 1",
        F,
        _sub(r"^(N_P +)= \{ value = 10\.0", r"\1= { value = 1.0"),
        f"fixture.{MECH}.N_P",
        "1.0",
        "must be greater than 1",
    ),
    Fault(
        "soft limits outside hard",
        F,
        _in_section(
            "manipulator.joints.phi.limits",
            r"^soft = \{ value = \[[^\]]*\]",
            "soft = { value = [-1.3, 1.3]",
        ),
        "fixture.manipulator.joints.phi.limits.soft",
        "[-1.3, 1.3]",
        "must lie within hard",
    ),
    Fault(
        "hard limits crossed",
        S,
        _in_section(
            "manipulator.joints.zeta.limits",
            r"^hard = \{ value = \[-0\.02, 0\.24\]",
            "hard = { value = [0.24, -0.02]",
        ),
        "suite.manipulator.joints.zeta.limits.hard",
        "[0.24, -0.02]",
        "must be increasing",
    ),
    Fault(
        "jog faster than the velocity limit",
        F,
        _in_section(
            "manipulator.joints.theta.limits",
            r"^jog_velocity_max = \{ value = 0\.2",
            "jog_velocity_max = { value = 9.0",
        ),
        "fixture.manipulator.joints.theta.limits.jog_velocity_max",
        "9.0 > 5.5",
        "must be <= velocity_max",
    ),
    Fault(
        "unknown key",
        F,
        _sub(r"^(M_M .*\n)", r'\1M_X = { value = 1.0, source = "assumed: x" }\n'),
        f"fixture.{MECH}.M_X",
        "1.0",
        "is not a known setting",
    ),
    Fault(
        "unknown table",
        S,
        _append('\n[extras]\nnote = "x"\n'),
        "suite.extras",
        "a table",
        "is not a known setting",
    ),
    Fault(
        "bare number without source",
        F,
        _sub(r"^(M_M +)= \{ value = 300\.0, source = \"[^\"]*\" \}", r"\1= 300.0"),
        f"fixture.{MECH}.M_M",
        "300.0",
        "must state its source",
    ),
    Fault(
        "bad source kind",
        S,
        _sub(r"^(M_M += \{ value = 300\.0, source = \")paper", r"\1guess"),
        f"suite.{MECH}.M_M.source",
        "'guess Sec. I",
        "must begin with one of paper, derived, assumed",
    ),
    Fault(
        "wrong type: text for a number",
        F,
        _sub(r"^(M_M +)= \{ value = 300\.0", r'\1= { value = "heavy"'),
        f"fixture.{MECH}.M_M",
        "'heavy'",
        "must be a valid number",
    ),
    Fault(
        "wrong type: fraction for an integer",
        F,
        _in_section(
            "manipulator.joints.phi.motor",
            r"encoder_bits( +)= \{ value = 20",
            r"encoder_bits\1= { value = 20.5",
        ),
        "fixture.manipulator.joints.phi.motor.encoder_bits",
        "20.5",
        "must be a valid integer",
    ),
    Fault(
        "wrong kind",
        F,
        _sub(r'^kind = "fixture"', 'kind = "suite"'),
        "fixture.kind",
        "'suite'",
        "must be 'fixture'",
    ),
    Fault(
        "gain table not increasing",
        F,
        _in_section(
            "manipulator.joints.theta.motor",
            r"gain_table_torque_Nm = \{ value = \[0\.0, 2\.5, 5\.0",
            "gain_table_torque_Nm = { value = [0.0, 5.0, 5.0",
        ),
        "fixture.manipulator.joints.theta.motor.gain_table_torque_Nm",
        "[0.0, 5.0, 5.0, 7.5, 10.0, 20.0, 30.0]",
        "must be strictly increasing",
    ),
    Fault(
        "gain table lengths differ",
        S,
        _in_section(
            "manipulator.joints.phi.motor",
            r"gain_table_ratio( +)= \{ value = \[0\.96, ",
            r"gain_table_ratio\1= { value = [",
        ),
        "suite.manipulator.joints.phi.motor.gain_table_torque_Nm",
        "[0.0, 2.5",
        "must have the same length",
    ),
    Fault(
        "peak torque under rated",
        F,
        _in_section(
            "manipulator.joints.phi.motor",
            r"peak_torque_Nm( +)= \{ value = 28\.6",
            r"peak_torque_Nm\1= { value = 5.0",
        ),
        "fixture.manipulator.joints.phi.motor.peak_torque_Nm",
        "5.0 < 9.55",
        "must be >= rated_torque_Nm",
    ),
    Fault(
        "servo period too long",
        S,
        _sub(r"^period_s = \{ value = 0\.0005", "period_s = { value = 0.02"),
        "suite.servo.period_s",
        "0.02",
        "must be <= 0.01 s",
    ),
    Fault(
        "stiction ripple of 100 %",
        F,
        _in_section(
            "manipulator.joints.phi.friction",
            r"^stiction_ripple = \{ value = 0\.1",
            "stiction_ripple = { value = 1.0",
        ),
        "fixture.manipulator.joints.phi.friction.stiction_ripple",
        "1.0",
        "must be less than 1",
    ),
    Fault(
        "air piston table not increasing",
        F,
        _sub(
            r"^(phi_rad = \{ value = \[)-1\.1519173063162575, -0\.9424777960769379",
            r"\1-0.9424777960769379, -1.1519173063162575",
        ),
        "fixture.air_piston.phi_rad",
        "[-0.9424777960769379, -1.1519173063162575",
        "must be strictly increasing",
    ),
    Fault(
        "fixture with Zeta enabled",
        F,
        _in_section("manipulator.joints.zeta", r"^enabled = false", "enabled = true"),
        "manipulator.joints.zeta.enabled",
        None,
        "the fixture has no Zeta joint",
    ),
    Fault(
        "suite with Zeta disabled",
        S,
        _sub(
            r"^(\[manipulator\.joints\.zeta\.motor\])",
            "[manipulator.joints.zeta]\nenabled = false\n\n\\1",
        ),
        "manipulator.joints.zeta.enabled",
        None,
        "the suite's manipulators have a Zeta joint",
    ),
    Fault(
        "magnet mass against M_M",
        S,
        _sub(r"^density_kg_m3 = \{ value = 7500\.0", "density_kg_m3 = { value = 5000.0"),
        "manipulator.mechanism.M_M",
        "200.0 kg",
        "must match",
    ),
    Fault(
        "pod tilt beyond 45 deg",
        S,
        _in_section("left.base", r"^gamma_rad = \{ value = 0\.0", "gamma_rad = { value = 1.2"),
        "suite.left.base.gamma_rad",
        "1.2",
        "must be less than or equal to 0.785",
    ),
    Fault(
        "negative envelope radius",
        S,
        _sub(r"^radius_m = \{ value = 0\.25", "radius_m = { value = -0.25"),
        "suite.envelope.radius_m",
        "-0.25",
        "must be greater than 0",
    ),
    Fault(
        "polarization beyond NdFeB",
        S,
        _sub(r"^polarization_T = \{ value = \[1\.40,", "polarization_T = { value = [2.0,"),
        "suite.magnet",
        "2.000",
        "|polarization_T| must be in (0, 1.45] T",
    ),
    Fault(
        "not TOML",
        F,
        _append("\nthis line is not toml\n"),
        "fixture.toml",
        "line ",
        "is not valid TOML",
    ),
]

LOADERS = {F: load_fixture, S: load_suite}


def _write(tmp_path: Path, src: Path, fault: Fault) -> Path:
    text = src.read_text(encoding="utf-8")
    out = tmp_path / f"{fault.config}.toml"
    out.write_text(fault.edit(text), encoding="utf-8")
    return out


def _check_message(msg: str, fault: Fault) -> None:
    assert "\n" not in msg, f"more than one line: {msg!r}"
    assert len(msg) <= MAX_LINE, f"{len(msg)} characters: {msg!r}"
    assert "Traceback" not in msg and "pydantic" not in msg.lower(), msg
    assert fault.field in msg, f"field {fault.field!r} not named in {msg!r}"
    if fault.value is not None:
        assert fault.value in msg, f"value {fault.value!r} not shown in {msg!r}"
    assert fault.rule in msg, f"rule {fault.rule!r} not stated in {msg!r}"


@pytest.fixture
def sources(fixture_path: Path, suite_path: Path) -> dict[str, Path]:
    return {F: fixture_path, S: suite_path}


def test_unbroken_configs_load(sources):
    """Control: the real files load, so each fault below is the only thing wrong."""
    assert load_fixture(sources[F]).kind == "fixture"
    assert load_suite(sources[S]).kind == "suite"


@pytest.mark.parametrize("fault", FAULTS, ids=[f.id for f in FAULTS])
def test_broken_config_names_field_value_and_rule(fault: Fault, sources, tmp_path):
    path = _write(tmp_path, sources[fault.config], fault)
    with pytest.raises(ConfigError) as info:
        LOADERS[fault.config](path)
    _check_message(str(info.value), fault)


@pytest.mark.parametrize("config", [F, S])
def test_missing_file(config: str, tmp_path):
    path = tmp_path / "nowhere" / f"{config}.toml"
    with pytest.raises(ConfigError) as info:
        LOADERS[config](path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg and "does not exist" in msg, msg


@pytest.mark.parametrize("config", [F, S])
def test_a_file_that_is_not_text(config: str, tmp_path):
    path = tmp_path / f"{config}.toml"
    path.write_bytes(b"\x7fELF\x02\x01\x01\x00\xff\xfe binary")
    with pytest.raises(ConfigError) as info:
        LOADERS[config](path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg and "UTF-8" in msg, msg


# --- through the CLI (CONTRACT.md: exit 2, one line on stderr) --------------------------
CLI_FAULTS = [
    f for f in FAULTS if f.id in {"negative mass", "bare number without source", "not TOML"}
]


@pytest.mark.parametrize("fault", CLI_FAULTS, ids=[f.id for f in CLI_FAULTS])
def test_cli_exits_2_with_one_line(fault: Fault, sources, tmp_path, repo_root):
    """``mns experiment step ... --config BROKEN`` exits 2 with the loader's one line."""
    path = _write(tmp_path, sources[F], fault)
    argv = ["experiment", "step", "--joint", "phi", "--amplitude-deg", "3", "--config", str(path)]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", *argv],
        capture_output=True,
        text=True,
        cwd=repo_root,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    _check_message(lines[0], fault)
