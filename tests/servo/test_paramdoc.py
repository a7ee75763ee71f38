"""docs/parameters.md is generated from the configs and kept up to date (issue #2)."""

from __future__ import annotations

import numpy as np

from servo import paramdoc
from servo.sources import load_toml_with_sources


def test_parameters_md_is_up_to_date(repo_root, fixture_path, suite_path):
    """Regenerate with ``python -m servo.paramdoc > docs/parameters.md`` when this fails."""
    committed = (repo_root / "docs" / "parameters.md").read_text(encoding="utf-8")
    assert committed == paramdoc.render(fixture_path, suite_path), (
        "docs/parameters.md is stale: run `python -m servo.paramdoc > docs/parameters.md`"
    )


def test_every_sourced_number_is_listed_with_its_source(fixture_path, suite_path):
    for path in (fixture_path, suite_path):
        sources = load_toml_with_sources(path).sources
        rows = {r.name: r for r in paramdoc.parameter_rows(path)}
        for name, src in sources.items():
            assert name in rows, f"{path.name}: {name} missing from the document"
            assert rows[name].source == src


def test_units_of_the_mechanism_and_limits_are_known(fixture_path):
    rows = {r.name: r for r in paramdoc.parameter_rows(fixture_path)}
    mech = [r for n, r in rows.items() if n.startswith("manipulator.mechanism.")]
    assert mech and all(r.unit for r in mech), [r.name for r in mech if not r.unit]
    assert rows["manipulator.mechanism.P"].unit == "rad/m"  # eq. (4): P in rad/m
    assert rows["manipulator.joints.zeta.limits.velocity_max"].unit == "m/s"
    assert rows["manipulator.joints.phi.limits.velocity_max"].unit == "rad/s"


def test_derivations_reproduce_the_papers_numbers(fixture_cfg):
    """The config's k and inertias give the paper's Sec. III values: compliance
    0.15 deg/N·m (measured) and cable mode 54 Hz (theoretical); issue #2 asks 50-58 Hz."""
    np.testing.assert_allclose(paramdoc.compliance_deg_per_Nm(fixture_cfg), 0.15, rtol=1e-6)
    full, est = paramdoc.cable_mode_hz(fixture_cfg)
    assert 50.0 <= full <= 58.0
    np.testing.assert_allclose(full, 54.0, rtol=0.01)
    np.testing.assert_allclose(est, full, rtol=0.01)  # the two-inertia estimate holds
