"""``mns ik`` through its command line (CONTRACT.md)."""

from __future__ import annotations

import json
import math

import magpylib as magpy
import numpy as np

from app.cli import main
from twin.magnetics import to_magpylib

KEYS = {
    "direction", "point_m", "magnitude_target_T", "success", "reason",
    "nearest_feasible_direction", "joints", "magnets", "field_T", "direction_error_rad",
    "solve_time_s",
}  # fmt: skip


def _json(capsys, argv):
    rc = main(argv)
    out = capsys.readouterr().out
    return rc, json.loads(out), out


def test_one_target_json(capsys):
    rc, r, out = _json(capsys, ["ik", "--direction", "0", "2", "0", "--json"])
    assert rc == 0 and out.count("\n") == 1
    assert set(r) == KEYS
    assert r["direction"] == [0.0, 1.0, 0.0] and r["magnitude_target_T"] == 0.08
    assert set(r["joints"]) == {"left", "right"}
    assert set(r["joints"]["left"]) == {"zeta", "theta", "phi"}
    # the field computed from the magnets list at point_m is what field_T reports
    B = magpy.getB(to_magpylib(r["magnets"]), r["point_m"], sumup=True)
    np.testing.assert_allclose(B, r["field_T"], rtol=1e-9, atol=1e-12)
    assert math.degrees(r["direction_error_rad"]) <= 0.5
    m = r["magnets"][0]
    assert m["shape"] == "cuboid" and len(m["dimension_m"]) == 3 and len(m["rotation"]) == 3


def test_directions_file_current_and_failure(capsys, tmp_path):
    f = tmp_path / "dirs.json"
    f.write_text(json.dumps([[1, 0, 0], [0, 0, -1]]))
    cur = tmp_path / "cur.json"
    cur.write_text(
        json.dumps({m: {"zeta": 0.1, "theta": 0.2, "phi": 0.1} for m in ("left", "right")})
    )
    rc, r, _ = _json(capsys, ["ik", "--directions", str(f), "--current", str(cur), "--json"])
    assert rc == 0 and len(r["results"]) == 2 and all(x["success"] for x in r["results"])
    rc, r, _ = _json(capsys, ["ik", "--direction", "0", "1", "0", "--magnitude-T", "0.1", "--json"])
    assert rc == 1 and not r["success"] and len(r["nearest_feasible_direction"]) == 3


def test_bad_input_exits_2_with_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("[[1, 0]]")
    for argv in (
        ["ik", "--direction", "0", "0", "0"],
        ["ik", "--direction", "0", "1", "0", "--point", "0", "0", "1"],
        ["ik", "--directions", str(bad)],
        ["ik", "--direction", "0", "1", "0", "--current", str(tmp_path / "missing.json")],
        ["ik", "--direction", "0", "1", "0", "--config", str(tmp_path / "none.toml")],
    ):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse errors
            rc = exc.code
        cap = capsys.readouterr()
        assert rc == 2, argv
        assert cap.out == "" and cap.err.count("\n") == 1, (argv, cap.err)


def test_current_joints_that_are_not_the_contract_form_exit_2_naming_the_field(capsys, tmp_path):
    home = {j: 0.0 for j in ("zeta", "theta", "phi")}
    for left, needle in (
        ({**home, "psi": 1.0}, "joints.left must have zeta, theta and phi"),
        ({**home, "zeta": "a"}, "joints.left.zeta must be a number; got 'a'"),
        ({**home, "zeta": True}, "joints.left.zeta must be a number; got True"),
    ):
        f = tmp_path / "current.json"
        f.write_text(json.dumps({"left": left, "right": home}))
        rc = main(["ik", "--direction", "0", "1", "0", "--current", str(f)])
        cap = capsys.readouterr()
        assert rc == 2 and cap.out == "" and needle in cap.err.strip(), cap.err


def test_a_huge_direction_is_still_a_direction(capsys):
    """Its norm overflows to inf (1e200 squared); the unit vector must not become 0."""
    rc, r, _ = _json(capsys, ["ik", "--direction", "0", "1e200", "0", "--json"])
    assert rc == 0 and r["direction"] == [0.0, 1.0, 0.0] and r["success"], r["reason"]


def test_a_magnitude_past_the_cap_exits_2_naming_it(capsys):
    rc = main(["ik", "--direction", "1", "0", "0", "--magnitude-T", "1e300", "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "magnitude_T must be in (0, 0.2] T" in err[0], err
