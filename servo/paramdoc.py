"""Generate ``docs/parameters.md`` from the two configuration files.

Every parameter of ``configs/fixture.toml`` and ``configs/suite.toml`` is listed with its
dotted name, value, unit (where the name or the model states it) and source, followed by
the derivations of the chosen values (cable mode, Phi compliance, motors, friction),
computed from the configuration itself so the document cannot drift from it::

    python -m servo.paramdoc > docs/parameters.md

``tests/servo/test_paramdoc.py`` fails when the committed document is out of date.
Only :mod:`servo` is imported (imports run ``app -> twin -> servo``): the suite is read
as sourced TOML, not through :mod:`twin.config`.
"""

from __future__ import annotations

import math
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from servo import dynamics as dyn
from servo.config import FixtureConfig, load_fixture
from servo.sources import load_toml_with_sources

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "configs" / "fixture.toml"
SUITE = ROOT / "configs" / "suite.toml"

# Units of the mechanism's symbols (servo.config.Mechanism, eqs. (1)-(7)).
MECHANISM_UNITS = {
    "M_M": "kg", "M_Q": "kg", "M_OC": "kg", "I_M": "kg·m²", "I_Qz": "kg·m²",
    "d1": "m", "d2": "m", "d3": "m", "L1": "m",
    "N_Z": "1", "P": "rad/m", "I_Z": "kg·m²", "I_ZR": "kg·m²", "I_LS": "kg·m²",
    "N_T1": "1", "N_T2": "1", "I_T": "kg·m²", "I_TR1": "kg·m²", "I_TR2": "kg·m²",
    "I_TS": "kg·m²", "N_P": "1", "I_P": "kg·m²", "I_PR": "kg·m²", "I_PS": "kg·m²",
    "r_phi": "m", "r_alpha": "m", "k": "N/m", "cable_damping_ratio": "1",
}  # fmt: skip

# Units by the last component of the name (STYLE.md: units in the name where ambiguous).
NAME_UNITS = {
    "coulomb_pct": "% of rated torque",
    "stiction_pct": "% of rated torque",
    "viscous_pct_at_rated_speed": "% of rated torque at rated speed",
    "encoder_bits": "bit/rev",
    "gain_table_ratio": "delivered / commanded torque",
    "encoder_noise_counts": "counts",
    "substeps": "per servo period",
    "stiction_ripple": "fraction",
    "load_coefficient": "fraction of load torque",
    "backdrive_factor": "factor",
    "magnitude_tolerance": "fraction",
    "magnetic_estimate_error": "fraction",
    "friction_compensation": "fraction",
    "following_error_max": "m, rad, rad",
    "soft_limit_slowdown_zone": "m, rad, rad",
    "zeta_max_at_phi0": "m",
    "drop": "m",
    "phi_ref": "rad",
    "zeros": "rad/s",
    "poles": "rad/s",
    "W1": "1",
    "W2": "1",
    "W3_gain": "1",
    "W4_gain": "1",
}

SUFFIX_UNITS = (  # longest first
    ("_Nms_per_rad", "N·m·s/rad"),
    ("_Nm_per_rad", "N·m/rad"),
    ("_kg_m3", "kg/m³"),
    ("_rad_s", "rad/s"),
    ("_Nm", "N·m"),
    ("_psi", "psi"),
    ("_rad", "rad"),
    ("_m", "m"),
    ("_s", "s"),
    ("_T", "T"),
)

# Joint limits: the unit depends on the joint (zeta translates, theta and phi rotate).
LIMIT_UNITS = {
    "hard": ("m", "rad"),
    "soft": ("m", "rad"),
    "velocity_max": ("m/s", "rad/s"),
    "acceleration_max": ("m/s²", "rad/s²"),
    "jog_velocity_max": ("m/s", "rad/s"),
}

# PID gains act on the joint error (m or rad) and give motor torque (N·m).
PID_UNITS = {
    "kp": ("N·m/m", "N·m/rad"),
    "ki": ("N·m/(m·s)", "N·m/(rad·s)"),
    "kd": ("N·m·s/m", "N·m·s/rad"),
}

# The paper's measured friction (Sec. III), % of rated motor torque.
PAPER_FRICTION = {
    "theta": {"stiction": "< 1.5", "coulomb": "4.4", "viscous": "26"},
    "phi": {"stiction": "< 14 (load dependent)", "coulomb": "11", "viscous": "10"},
}


@dataclass(frozen=True)
class Row:
    name: str
    value: Any
    unit: str
    source: str


def unit_of(name: str) -> str:
    """Unit of the dotted parameter ``name``, or "" where none is known."""
    parts = name.split(".")
    leaf = parts[-1]
    if "mechanism" in parts:
        return MECHANISM_UNITS.get(leaf, "")
    if "limits" in parts and leaf in LIMIT_UNITS:
        return LIMIT_UNITS[leaf][0 if "zeta" in parts else 1]
    if "pid" in parts and leaf in PID_UNITS:
        return PID_UNITS[leaf][0 if "zeta" in parts else 1]
    if "ctc" in parts and leaf == "gain":
        return "C(s) gain (rad/s² per rad, s-domain)"
    if leaf in NAME_UNITS:
        return NAME_UNITS[leaf]
    for suffix, unit in SUFFIX_UNITS:
        if leaf.endswith(suffix):
            return unit
    return ""


def _rows(node: dict[str, Any], prefix: str, sources: dict[str, str], out: list[Row]) -> None:
    for key, val in node.items():
        name = f"{prefix}.{key}" if prefix else key
        if isinstance(val, dict) and set(val) == {"value", "source"}:
            out.append(Row(name, val["value"], unit_of(name), sources[name]))
        elif isinstance(val, dict):
            _rows(val, name, sources, out)
        else:  # a setting that is not a number (kind, name, shape, enabled)
            out.append(Row(name, val, "", "setting"))


def parameter_rows(path: Path) -> list[Row]:
    """Every parameter of a config file in file order, with value, unit and source."""
    sourced = load_toml_with_sources(path)  # checks that every number has a source
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    out: list[Row] = []
    _rows(raw, "", sourced.sources, out)
    return out


def _num(x: Any) -> str:
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, float):
        return f"{x:.10g}"
    if isinstance(x, list):
        return "[" + ", ".join(_num(v) for v in x) + "]"
    return str(x)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _table(rows: list[Row]) -> list[str]:
    lines = ["| parameter | value | unit | source |", "|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| `{r.name}` | {_cell(_num(r.value))} | {_cell(r.unit)} | {_cell(r.source)} |"
        )
    return lines


# --- derivations -----------------------------------------------------------------------
def cable_mode_hz(cfg: FixtureConfig) -> tuple[float, float]:
    """(full-model cable mode at home, two-inertia estimate), Hz.

    The full model of eqs. (4)-(7) linearized at home (q = 0, motors free, no control):
    the largest frequency of ``M^-1 K`` over theta, phi, alpha (the fixture has no Zeta),
    K from central differences of the bias terms.  The estimate is the drum
    ``J_A = N_P^2 (I_P + I_PR) + I_PS`` on ``k r_alpha^2`` against the magnet
    ``J_phi = M_M d3^2 + I_y`` on ``k r_phi^2``: ``w^2 = k r_alpha^2/J_A + k r_phi^2/J_phi``.
    """
    m = cfg.manipulator.mechanism
    p = dyn.pack_mechanism(m, cfg.base.gamma_rad)
    q0, qd0 = np.zeros(4), np.zeros(4)
    M = np.empty((4, 4))
    dyn.mass_full(q0, p, M)
    K = np.empty((4, 4))
    h = 1e-6
    a, b = np.empty(4), np.empty(4)
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        dyn.bias_full(q0 + e, qd0, p, a)
        dyn.bias_full(q0 - e, qd0, p, b)
        K[:, j] = (a - b) / (2 * h)
    ix = np.ix_([1, 2, 3], [1, 2, 3])
    lam = np.linalg.eigvals(np.linalg.solve(M[ix], K[ix])).real
    full = math.sqrt(lam.max()) / (2 * math.pi)
    ja = m.N_P**2 * (m.I_P + m.I_PR) + m.I_PS
    jphi = m.M_M * m.d3**2 + m.I_M[1]
    est = math.sqrt(m.k * m.r_alpha**2 / ja + m.k * m.r_phi**2 / jphi) / (2 * math.pi)
    return full, est


def compliance_deg_per_Nm(cfg: FixtureConfig) -> float:
    """Phi motor-shaft rotation per N·m of motor torque, magnet plate locked (Sec. III):
    ``N_P^2 / (k r_alpha^2)`` rad/N·m, in deg/N·m."""
    m = cfg.manipulator.mechanism
    return math.degrees(m.N_P**2 / (m.k * m.r_alpha**2))


def _derivations(cfg: FixtureConfig) -> list[str]:
    m = cfg.manipulator.mechanism
    j = cfg.manipulator.joints
    full, est = cable_mode_hz(cfg)
    comp = compliance_deg_per_Nm(cfg)
    rho = m.r_phi / m.r_alpha
    ja = m.N_P**2 * (m.I_P + m.I_PR) + m.I_PS
    jphi = m.M_M * m.d3**2 + m.I_M[1]
    c_rad = math.radians(0.15)
    k_from_c = m.N_P**2 / (c_rad * m.r_alpha**2)
    L = [
        "## Derivations of the chosen values",
        "",
        "Computed by `servo/paramdoc.py` from `configs/fixture.toml` (the suite's mechanism,",
        "motors and friction are the same numbers).",
        "",
        "### Phi compliance, 0.15 deg/N·m (paper Sec. III, measured; theory 0.14)",
        "",
        "With the magnet plate locked (phi and theta held), a Phi motor torque T_P puts",
        "N_P T_P on the drum (eq. (7) at rest), which stretches the cable by",
        "r_alpha dalpha = N_P T_P / (k r_alpha); the motor shaft turns N_P dalpha, so the",
        "motor-shaft compliance is c = N_P² / (k r_alpha²).  All drive-train compliance is",
        "lumped into the cable's k, as the paper does.  Solving for k:",
        "",
        f"- k = N_P² / (c r_alpha²) = {m.N_P:g}² / ({c_rad:.6g} rad/N·m × {m.r_alpha:g}² m²)"
        f" = {k_from_c:.6g} N/m (config: {m.k:.6g} N/m)",
        f"- back from the config: c = {comp:.4f} deg/N·m",
        "",
        "### Cable mode, 54 Hz (paper Sec. III: theoretical 54 Hz, measured about 50 Hz)",
        "",
        "Given k from the compliance and r_phi / r_alpha, the motor-side inertia sets the",
        "mode; I_P (motor rotor) and I_PS (drum, reducer output) were chosen for 54 Hz:",
        "",
        f"- drum side J_A = N_P² (I_P + I_PR) + I_PS = {ja:.4g} kg·m² on"
        f" k r_alpha² = {m.k * m.r_alpha**2:.5g} N·m/rad",
        f"- magnet side J_phi = M_M d3² + I_y = {jphi:.4g} kg·m² on"
        f" k r_phi² = {m.k * m.r_phi**2:.5g} N·m/rad",
        f"- two-inertia estimate sqrt(k r_alpha²/J_A + k r_phi²/J_phi) / 2 pi = {est:.2f} Hz",
        f"- full model of eqs. (4)-(7) linearized at home, uncontrolled (theta, phi, alpha"
        f" free): {full:.2f} Hz",
        "",
        "### Motors (the paper gives neither rated torque nor speed)",
        "",
        "AC servos rated at 3000 rpm (the paper's 4000 rpm is only the range of its gain",
        "test, Sec. III), peak torque 3 × rated.  The drive ratios make requirement (iv)",
        "(0.5 Hz sines of 90 deg on Theta and 60 deg on Phi) run below rated speed:",
        "",
        "| joint | rated / peak torque | drive ratio | peak load speed of req. (iv) |"
        " motor speed | rated speed |",
        "|---|---|---|---|---|---|",
    ]
    w = math.pi  # 0.5 Hz
    for name, amp_deg, ratio in (
        ("theta", 90.0, m.N_T1 * m.N_T2),
        ("phi", 60.0, m.N_P * rho),
    ):
        v = math.radians(amp_deg) * w
        mot = j[name].motor
        L.append(
            f"| {name} | {mot.rated_torque_Nm:g} / {mot.peak_torque_Nm:g} N·m | {ratio:g} |"
            f" {v:.3g} rad/s | {v * ratio:.4g} rad/s | {mot.rated_speed_rad_s:.4g} rad/s |"
        )
    ap = cfg.air_piston
    worst = max(
        abs(t) + m.M_M * dyn.G_STANDARD * m.d3 * abs(math.sin(ph))
        for ph, t in zip(ap.phi_rad, ap.torque_Nm, strict=True)
    )
    L += [
        "",
        f"Phi load: the air piston (up to {max(ap.torque_Nm):g} N·m at {ap.pressure_psi:g} psi)"
        f" plus gravity M_M g d3 sin(phi) is at most {worst:.0f} N·m on the table's points,"
        f" {worst / (m.N_P * rho):.2f} N·m at the motor through N_P r_phi/r_alpha ="
        f" {m.N_P * rho:g} (rated {j['phi'].motor.rated_torque_Nm:g} N·m, peak"
        f" {j['phi'].motor.peak_torque_Nm:g} N·m): the Phi motor is sized so that holding"
        f" the worst static load takes about its rated torque"
        f" ({100 * worst / (m.N_P * rho) / j['phi'].motor.rated_torque_Nm:.0f} %).",
        "",
        "### Friction (paper Sec. III, percentages of rated motor torque)",
        "",
        "Referred to the motor shaft; (positive, negative) direction of motor velocity.",
        "Viscous b = (viscous % × rated torque) / rated speed; the LuGre bristle stiffness",
        "sigma_0 gives the pre-sliding displacement Coulomb / sigma_0.",
        "",
        "| joint | stiction % | Coulomb % | viscous % at rated speed | paper (stiction, Coulomb,"
        " viscous) | Coulomb N·m | viscous b N·m·s/rad | pre-sliding mrad |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ("zeta", "theta", "phi"):
        f, mot = j[name].friction, j[name].motor
        paper = PAPER_FRICTION.get(name)
        ptxt = (
            f"{paper['stiction']}, {paper['coulomb']}, {paper['viscous']}"
            if paper
            else "not measured (no Zeta on the fixture)"
        )
        fc = max(f.coulomb_pct) / 100 * mot.rated_torque_Nm
        b = max(f.viscous_pct_at_rated_speed) / 100 * mot.rated_torque_Nm / mot.rated_speed_rad_s
        L.append(
            f"| {name} | {_num(list(f.stiction_pct))} | {_num(list(f.coulomb_pct))} |"
            f" {_num(list(f.viscous_pct_at_rated_speed))} | {ptxt} | {fc:.4g} | {b:.4g} |"
            f" {1e3 * fc / f.bristle_stiffness_Nm_per_rad:.3g} |"
        )
    L += [
        "",
        "Stiction is at or below Coulomb on every joint unloaded, as in all the paper's",
        "tests.  The direction of power flow multiplies Coulomb and viscous loss by",
        "`backdrive_factor` while the load back-drives the motor (Fig. 5's loops;",
        "`tests/servo/test_identification.py::test_the_plants_friction_has_fig5s_power_flow_hysteresis`);",
        "Phi's stiction (not its Coulomb level) grows by `load_coefficient` × the load torque",
        "at the motor (Sec. III: load dependent on Phi), so at 36 psi its breakaway can pass",
        "the Coulomb level (8 + 3.0 = 11.0 % at the piston's peak).  The percentages are",
        "checked by simulated tests (issue #2, item 6).",
    ]
    return L


def render(fixture_path: Path = FIXTURE, suite_path: Path = SUITE) -> str:
    """The whole of ``docs/parameters.md``."""
    cfg = load_fixture(fixture_path)
    L = [
        "# Parameters",
        "",
        "<!-- generated by `python -m servo.paramdoc > docs/parameters.md`; do not edit -->",
        "",
        "Every number of the two configurations, with its source: `paper` (section),",
        "`derived` (from what, how) or `assumed` (why plausible).  SI units unless the name",
        "says otherwise; joint order zeta, theta, phi.  `setting` marks values that are not",
        "numbers.  One fixture config and one suite config serve every test, figure and",
        "benchmark.",
        "",
    ]
    for title, path in (("Fixture", fixture_path), ("Suite", suite_path)):
        L += [f"## {title}: `configs/{path.name}`", ""]
        L += _table(parameter_rows(path))
        L.append("")
    L += _derivations(cfg)
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    sys.stdout.write(render())
    return 0


if __name__ == "__main__":
    sys.exit(main())
