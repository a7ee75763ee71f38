"""Identified values as a TOML configuration fragment, and how it merges.

A fragment is a small TOML file in the configuration's own layout (every number a
``{ value, source }`` table, :mod:`servo.sources`) holding only what was identified::

    [manipulator.joints.phi.friction]
    coulomb_pct = { value = [11.0, 10.9], source = "derived: identified by mns identify
    friction --joint phi on 2026-12-13 (fixture.toml)" }   (one line in the file)

How it merges (:func:`merge_fragments`): the base configuration and each fragment are
read with their sources, the fragments' tables are laid over the base key by key (a
fragment's value replaces the base's, tables merge recursively, nothing else changes),
and the result is validated as a whole, so a fragment cannot leave an invalid machine.
Fragments are applied in the order given; the last one wins.

On a real machine the merged configuration is what the controller believes: its friction
compensation (eq. (10), T_f hat) reads ``friction.coulomb_pct`` and
``viscous_pct_at_rated_speed``, its amplifier inverse reads ``motor.gain_table_ratio``.  On
the twin the same configuration also defines the simulated plant, so merging a fragment
into the twin's config would make the plant equal to its own estimate; to test an
identification against a twin, :func:`apply_to_controller` writes the identified values into
a running simulator's controller only and leaves the plant alone.
"""

from __future__ import annotations

import copy
import datetime as _dt
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from servo import identification as ident
from servo import kernel as K
from servo.config import FixtureConfig, validate_model
from servo.sim import JOINTS, Simulator, ctrl_row, motor_row
from servo.sources import ConfigError, load_toml_with_sources


@dataclass(frozen=True)
class Fragment:
    """Identified values: dotted config path -> (value, source)."""

    entries: dict[str, tuple[Any, str]]

    def to_toml(self) -> str:
        """The fragment as TOML text, grouped by table."""
        tables: dict[str, list[str]] = {}
        for path, (value, source) in self.entries.items():
            table, key = path.rsplit(".", 1)
            tables.setdefault(table, []).append(
                f"{key} = {{ value = {_toml_value(value)}, source = {_toml_str(source)} }}"
            )
        out = ["# Identified by mns identify (servo/id_fragment.py); merge over a config."]
        for table, lines in tables.items():
            out.append("")
            out.append(f"[{table}]")
            out.extend(lines)
        return "\n".join(out) + "\n"

    def write(self, path: str | Path) -> None:
        Path(path).write_text(self.to_toml(), encoding="utf-8")

    def merged(self, other: Fragment) -> Fragment:
        return Fragment({**self.entries, **other.entries})


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        x = float(v)
        if not math.isfinite(x):
            raise ValueError(f"cannot write a non-finite value {v!r} to a fragment")
        return repr(round(x, 9))
    return _toml_str(str(v))


def source_text(
    kind: str,
    joint: str,
    config_name: str,
    date: _dt.date | None = None,
    detail: str = "",
    manipulator: str | None = None,
) -> str:
    """``derived: identified by mns identify KIND --joint J [--manipulator M] on DATE
    (config)``."""
    d = (date or _dt.date.today()).isoformat()
    extra = f"; {detail}" if detail else ""
    which = f" --manipulator {manipulator}" if manipulator else ""
    return (
        f"derived: identified by mns identify {kind} --joint {joint}{which} on {d} "
        f"({config_name}){extra}"
    )


def fragment_from_results(
    joint: str,
    config_name: str,
    *,
    friction: ident.FrictionResult | None = None,
    stiction: ident.BreakawayResult | None = None,
    stiction_load: ident.LoadDependence | None = None,
    gain: ident.GainResult | None = None,
    compliance: ident.ComplianceResult | None = None,
    drive: tuple[float, float] | None = None,
    load: ident.LoadResult | None = None,
    date: _dt.date | None = None,
    manipulator: str | None = None,
) -> Fragment:
    """A fragment from the identified results of one joint.

    Parameters
    ----------
    joint : str
    config_name : str
        Named in the sources (which machine / config was identified).
    friction, stiction, gain, compliance : results, optional
    stiction_load : LoadDependence, optional
        Phi's breakaway against load (``mns identify stiction --joint phi``): the
        friction's ``load_coefficient``.
    load : LoadResult, optional
        Phi's measured load (``mns identify load``): the controller's T_m-hat table
        ``controller.load_estimate``.
    drive : (N_P, r_alpha), optional
        Phi's reducer ratio and drum radius (data sheet / drawing), to turn a compliance
        into the cable stiffness ``k = N_P^2 / (C r_alpha^2)`` (C in rad/N·m).
    date : datetime.date, optional
        Default today.
    manipulator : str, optional
        Which manipulator of a suite was identified (named in the sources; the suite's
        ``[manipulator]`` table is both's, so the values apply to both).
    """
    text = functools.partial(source_text, manipulator=manipulator)

    if joint not in JOINTS:
        raise ValueError(f"joint must be one of {JOINTS}; got {joint!r}")
    e: dict[str, tuple[Any, str]] = {}
    fp = f"manipulator.joints.{joint}.friction"
    if friction is not None and friction.ok:
        src = text("friction", joint, config_name, date)
        c, v = friction.coulomb_pct, friction.viscous_pct_at_rated_speed
        cp, cn = c["positive"], c["negative"]
        if not friction.directions_split:  # a fitted load's constant is in the split
            cp = cn = 0.5 * (cp + cn)
            src += "; the mean of both directions (a load fitted beside it)"
        e[f"{fp}.coulomb_pct"] = ([max(0.0, cp), max(0.0, cn)], src)
        e[f"{fp}.viscous_pct_at_rated_speed"] = (
            [max(0.0, v["positive"]), max(0.0, v["negative"])],
            src,
        )
        if math.isfinite(friction.backdrive_factor):
            bd = friction.backdrive_factor
            # the model's floor is 1 (back-driven friction at least the driving one):
            # a measurement below it is written as 1, and the source says what it was
            note = f"; measured {bd:.3f}, below the model's floor 1: written as 1" if bd < 1 else ""
            e[f"{fp}.backdrive_factor"] = (max(1.0, bd), src + note)
    if stiction is not None and stiction.ok:
        src = text("stiction", joint, config_name, date)
        if not stiction.directions_split:
            src += "; the mean of both directions (the joint carried a load)"
        b = stiction.breakaway_pct
        if min(b["positive"], b["negative"]) < 0:
            src += (f"; measured {b['positive']:+.3f} / {b['negative']:+.3f} %, "
                    "a negative one written as 0")  # fmt: skip
        e[f"{fp}.stiction_pct"] = ([max(0.0, b["positive"]), max(0.0, b["negative"])], src)
    if stiction_load is not None and math.isfinite(stiction_load.coefficient):
        k = stiction_load.coefficient
        src = text("stiction", joint, config_name, date,
                   "breakaway against |load|, vented and at pressure"
                   + (f"; measured {k:.4f}, negative: written as 0" if k < 0 else ""))  # fmt: skip
        e[f"{fp}.load_coefficient"] = (max(0.0, k), src)
    if gain is not None and gain.ok:
        lo, hi = min(gain.torque_command_Nm), max(gain.torque_command_Nm)
        held = [t for t in gain.table_torque_Nm if not lo - 1e-9 <= t <= hi + 1e-9]
        # the table's ends are rarely reached by the test (0 N m, and past the motor's
        # peak): they are the nearest measured ratio, and the source says which
        detail = (
            f"the entries at {', '.join(f'{t:g}' for t in held)} N m lie outside the "
            f"measured {lo:.3g}-{hi:.3g} N m and hold the nearest measured ratio"
            if held
            else ""
        )
        src = text("gain", joint, config_name, date, detail)
        e[f"manipulator.joints.{joint}.motor.gain_table_ratio"] = (list(gain.table_ratio), src)
    if compliance is not None and compliance.ok and drive is not None:
        n_p, r_a = drive
        c_rad = math.radians(compliance.compliance_deg_per_Nm)
        src = text(
            "compliance",
            joint,
            config_name,
            date,
            f"k = N_P^2 / (C r_alpha^2) from C = {compliance.compliance_deg_per_Nm:.4f} deg/N m",
        )
        e["manipulator.mechanism.k"] = (n_p**2 / (c_rad * r_a**2), src)
    if load is not None and load.ok:
        if joint != "phi":
            raise ValueError(f"a load table is Phi's (the air piston); got joint {joint!r}")
        src = text("load", joint, config_name, date,
                          f"fit residual {load.residual_rms_Nm:.3g} N m at the motor")  # fmt: skip
        e["controller.load_estimate.phi_rad"] = (list(load.position), src)
        e["controller.load_estimate.torque_Nm"] = (list(load.torque_joint_Nm), src)
    return Fragment(e)


def _deep_merge(base: dict[str, Any], over: dict[str, Any], path: str = "") -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        p = f"{path}.{k}" if path else k
        if isinstance(v, dict):
            if k in out and not isinstance(out[k], dict):
                raise ConfigError(f"fragment table {p} replaces a value of the config")
            out[k] = _deep_merge(out.get(k, {}), v, p)
        else:
            if k not in base:
                raise ConfigError(f"fragment sets {p}, which the config does not have")
            out[k] = v
    return out


def merged_data(config_path: str | Path, fragments: Sequence[str | Path]) -> dict[str, Any]:
    """The configuration's data (with sources) and the fragments laid over it, not yet
    validated (:func:`merge_fragments`; ``twin.config.load_config`` for either kind)."""
    base = load_toml_with_sources(config_path)
    data = copy.deepcopy(base.data)
    for f in fragments:
        data = _deep_merge(data, load_toml_with_sources(f).data)
    return data


def merge_fragments(config_path: str | Path, fragments: Sequence[str | Path]) -> FixtureConfig:
    """The fixture configuration with the fragments laid over it (see the module
    docstring); a suite's: ``twin.config.load_config(path, fragments)``.

    Raises
    ------
    ConfigError
        A fragment that is not TOML, has a number without a source, names a key the config
        does not have, or leaves an invalid configuration.
    """
    data = merged_data(config_path, fragments)
    cfg = validate_model(FixtureConfig, data, Path(config_path).stem)
    assert isinstance(cfg, FixtureConfig)
    return cfg


def apply_to_controller(sim: Simulator, identified: FixtureConfig, manipulator: int = 0) -> None:
    """Give a running twin's controller the identified values, leaving its plant alone.

    Writes the friction compensation (Coulomb and viscous per direction) and the amplifier
    inverse table of every joint of ``identified`` into ``sim``'s controller rows, and a
    measured load estimate (``controller.load_estimate``) as that controller's T_m-hat
    table, which the emulated ``magnetic_estimate_error`` then no longer scales.
    """
    le = identified.controller.load_estimate
    if le is not None and le.measured:
        sim.set_load_estimate(manipulator, le.phi_rad, le.torque_Nm)
    for j, name in enumerate(JOINTS):
        jt = identified.manipulator.joints[name]
        row = ctrl_row(sim.controller, name, jt, sim.period_s)
        for idx in (K.C_FC_POS, K.C_FC_NEG, K.C_FV_POS, K.C_FV_NEG, K.C_VEPS):
            sim.ctrl[manipulator, j, idx] = row[idx]
        mrow = motor_row(jt)
        n = int(mrow[K.M_NTAB])
        if n != int(sim.motor[manipulator, j, K.M_NTAB]) or not np.array_equal(
            mrow[K.M_TAB_T : K.M_TAB_T + n], sim.motor[manipulator, j, K.M_TAB_T : K.M_TAB_T + n]
        ):
            # the inverse shares the plant's abscissa: another one cannot be written, and
            # skipping it silently ran the old inverse under the new name (review)
            raise ValueError(
                f"{name}: the identified gain table is not over the running one's torques "
                f"({n} entries against {int(sim.motor[manipulator, j, K.M_NTAB])}): "
                "identify it at the configuration's gain_table_torque_Nm"
            )
        sim.motor[manipulator, j, K.M_CTAB_R : K.M_CTAB_R + n] = mrow[K.M_CTAB_R : K.M_CTAB_R + n]
