"""The plan benchmark runs what the worker runs (issue #8, benchmarks); no timing is
asserted here: the figures live in docs/benchmarks.md."""

from __future__ import annotations

import subprocess
import sys

import pytest

from app.loadbench import TARGET_DIRECTIONS
from twin.config import DEFAULT_SUITE, load_suite


def test_the_plan_benchmark_plans_every_target_from_rest_and_while_moving():
    from twin.bench import plan_speed  # noqa: PLC0415

    r = plan_speed(load_suite(DEFAULT_SUITE), TARGET_DIRECTIONS, rounds=1)
    n = len(TARGET_DIRECTIONS)
    assert r["refused"] == 0
    assert r["from_rest"]["n"] == n - 1  # the first one warms up
    assert r["while_moving"]["n"] == n and r["while_moving_but_at_rest"] == 0
    assert 0.0 < r["from_rest"]["median_s"] <= r["from_rest"]["max_s"]
    assert 0.0 < r["cpu_share"] <= 1.0 + 1e-6
    assert r["eta_median_s"] > 0.0


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--only", "plans"], "invalid choice: 'plans'"),
        (["--seconds", "nan"], "--seconds must be in (0, 86400]; got nan"),
        (["--live-seconds", "inf"], "--live-seconds must be in (0, 86400]; got inf"),
        (["--rps", "0"], "--rps in (0, 1000]"),
        (["--repeats", "0"], "--repeats must be in 1..100; got 0"),
    ],
)
def test_mns_bench_refuses_bad_options_with_exit_2(argv, needle):
    p = subprocess.run([sys.executable, "-m", "app.cli", "bench", *argv],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 2 and needle in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not p.stdout


def test_the_retarget_sweep_counts_every_new_target_it_tries():
    from twin.bench import RETARGET_DIRECTIONS, retarget_sweep  # noqa: PLC0415

    r = retarget_sweep(load_suite(DEFAULT_SUITE), RETARGET_DIRECTIONS[:2], fractions=2)
    assert r["starts"] == 3 and r["tried"] == 3 * 2 * 2
    assert r["made"] + r["refused_seam"] + r["refused_other"] == r["tried"]
    assert len(r["seam_refusals"]) == r["refused_seam"]


def test_the_twin_benchmarks_measure_a_loop_that_follows_its_reference():
    """A faulted or braked loop would run faster and mean nothing: the benchmarks' runs
    track their reference and the live twin's raises no alarm (no timing asserted)."""
    from twin.bench import live_twin_speed, twin_speed  # noqa: PLC0415

    cfg = load_suite(DEFAULT_SUITE)
    t = twin_speed(cfg, 2.0)
    assert max(max(row) for row in t["final_tracking_error"]) < 1e-2  # of 0.02-0.5 amplitudes
    assert t["surrogate_refreshes"] > 0 and t["real_time_factor"] > 0
    live = live_twin_speed(cfg, 2.0)
    assert live["mode"] == "moving" and live["alarms"] == [], live


def test_a_benchmark_reports_its_median_run_and_the_range():
    from twin.bench import median_run  # noqa: PLC0415

    runs = [{"real_time_factor": f, "wall_s": 1.0 / f} for f in (210.0, 120.0, 250.0, 190.0)]
    m = median_run(runs)
    assert m["real_time_factor"] == 190.0 and m["wall_s"] == 1.0 / 190.0  # lower middle
    assert m["real_time_factors"] == [210.0, 120.0, 250.0, 190.0]
    assert m["real_time_factor_range"] == [120.0, 250.0]
    assert median_run(runs[:3])["real_time_factor"] == 210.0
