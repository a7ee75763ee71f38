"""Issue 7, must-show 4: a log recorded by the console identifies to the same values as
the twin run that produced it.

The live twin runs the friction and stiction experiments on a suite joint (accelerated,
in this process); the console's recorder (app.recordings) writes the session, its CSV
export is what a user downloads, and ``mns identify --from-csv --window`` reads it.  The
reference is the estimate from the loop's own signals (the twin's in-memory log).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app import recordings
from app.db import Database
from servo import id_experiments as X
from servo import identification as ident
from twin.live import LiveTwin

ROOT = Path(__file__).resolve().parents[2]


def _session(suite_cfg, tmp_path: Path, kind: str, joint: str, **opts):
    db = Database(tmp_path / "mns.sqlite3")
    rec = recordings.Recorder(db, tmp_path / "recordings")
    twin = LiveTwin(suite_cfg)
    twin.advance(twin.planner_ticks)
    twin.hold()
    twin.recording_chunk()
    rec_id = rec.start("svc", twin.time_s)
    T = twin.start_identification(kind, "right", joint, **opts)
    n = int(round(T / twin.period_s)) + 4 * twin.planner_ticks
    for _ in range(0, n, 50):  # the worker's chunks: a few ticks at a time, recorded as it goes
        twin.advance(50)
        rec.append(twin.recording_chunk())
    res = twin.experiment_result()
    rec.stop()
    assert res is not None and res["source"] == "live"
    csv = tmp_path / "session.csv"
    path = recordings.get_path(db, rec_id)
    assert path is not None
    with open(csv, "wb") as f:
        for block in recordings.iter_csv(path):
            f.write(block)
    return twin, res, csv, path


def _identify(*argv: str) -> dict:
    p = subprocess.run(
        [sys.executable, "-m", "app.cli", "identify", *argv, "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_friction_from_the_console_csv_matches_the_twin_run(suite_cfg, suite_path, tmp_path):
    twin, res, csv, rec_dir = _session(
        suite_cfg, tmp_path, "friction", "phi", frequencies_hz=(0.25, 0.4), cycles=1
    )
    ds = X.datasheet(suite_cfg, "phi")
    ref = X.friction_from_logs([twin.identification_log()], ds, load_degree=res["load_degree"])
    assert ref.ok, ref.reason
    t0, t1 = res["window_s"]
    common = ["--config", str(suite_path), "--manipulator", "right", "--joint", "phi"]
    window = ["--window", repr(t0), repr(t1), "--load-degree", str(res["load_degree"])]
    from_csv = _identify("friction", "--from-csv", str(csv), *common, *window)
    from_rec = _identify("friction", "--from-recording", str(rec_dir), *common, *window)
    assert from_csv["source"] == "csv" and from_rec["source"] == "recording"
    for d in ("positive", "negative"):
        want_c, want_v = ref.coulomb_pct[d], ref.viscous_pct_at_rated_speed[d]
        # the float64 rows are the loop's own: the same numbers
        assert from_rec["coulomb_pct"][d] == pytest.approx(want_c, rel=1e-9, abs=1e-9)
        # the CSV's 10 significant digits: the same to well under the 10 %
        assert from_csv["coulomb_pct"][d] == pytest.approx(want_c, rel=1e-4)
        assert from_csv["viscous_pct_at_rated_speed"][d] == pytest.approx(want_v, rel=1e-4)
    # and the live estimate is the machine's friction (its mean: a constant load on a live
    # joint reads as a directional split; see docs/identification.md)
    f = suite_cfg.manipulator.joints["phi"].friction
    c = from_csv["coulomb_pct"]
    assert 0.5 * (c["positive"] + c["negative"]) == pytest.approx(np.mean(f.coulomb_pct), rel=0.1)
    v = from_csv["viscous_pct_at_rated_speed"]
    assert 0.5 * (v["positive"] + v["negative"]) == pytest.approx(
        np.mean(f.viscous_pct_at_rated_speed), rel=0.1
    )


def test_stiction_from_the_console_csv_matches_the_twin_run(suite_cfg, suite_path, tmp_path):
    twin, res, csv, _ = _session(suite_cfg, tmp_path, "stiction", "theta")
    ds = X.datasheet(suite_cfg, "theta")
    jl = twin.identification_log()
    ref = ident.estimate_breakaway(
        jl.position_motor, jl.torque_motor_Nm, ds.rated_torque_Nm, res["amplitude"]
    )
    assert ref.ok, ref.reason
    t0, t1 = res["window_s"]
    out = _identify(
        "stiction", "--from-csv", str(csv), "--config", str(suite_path),
        "--manipulator", "right", "--joint", "theta", "--window", repr(t0), repr(t1),
    )  # fmt: skip
    for d in ("positive", "negative"):
        assert out["breakaway_pct"][d] == pytest.approx(ref.breakaway_pct[d], rel=1e-4)
    f = suite_cfg.manipulator.joints["theta"].friction
    assert out["breakaway_pct"]["positive"] == pytest.approx(f.stiction_pct[0], rel=0.15)
    assert out["breakaway_pct"]["negative"] == pytest.approx(f.stiction_pct[1], rel=0.15)


def test_live_identification_refuses_what_needs_a_rig(suite_cfg):
    twin = LiveTwin(suite_cfg)
    twin.advance(twin.planner_ticks)
    twin.hold()
    for kind in ("gain", "compliance", "frequency-response"):
        with pytest.raises(ValueError, match="needs its rig"):
            twin.start_identification(kind, "left", "phi")
    with pytest.raises(ValueError, match="theta or phi"):
        twin.start_identification("friction", "left", "zeta")
    with pytest.raises(ValueError, match="does not fit"):
        twin.start_identification("friction", "left", "phi", amplitude=2.0)
    # a sine too small for the fit's speed threshold (near a soft limit, the room left)
    # is refused before it runs, not failed after it with "too few samples"
    with pytest.raises(ValueError, match="too slow for the friction fit: it needs at least"):
        twin.start_identification("friction", "left", "phi", amplitude=math.radians(4.0))
    assert twin.mode == "ready"
