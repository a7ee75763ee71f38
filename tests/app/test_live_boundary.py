"""The live loop with its servo driving the twin's plant through the Plant boundary
(MNS_PLANT=boundary, servo.plant), in a worker of a real app: its own module, so that no
other live server shares the machine's two cores with it (their loops run SCHED_FIFO)."""

from __future__ import annotations

import math

from conftest import REAL, make_settings, running_app
from test_live_experiment import live_step

DEG = math.pi / 180


def test_the_live_loop_through_the_plant_boundary_meets_the_step_spec(tmp_path):
    """MNS_PLANT=boundary: the worker's servo drives the twin's plant through servo.plant's
    boundary, tick by tick from Python, at real time; the paper's step spec holds and
    the loop keeps up (no lag fault; the bound is this shared test machine's, 5 s)."""
    settings = make_settings(tmp_path / "data", twin=REAL, plant="boundary")
    with running_app(settings) as api:
        assert api.state()["loop"]["plant"] == "boundary"
        m = live_step(api, "theta")["result"]["metrics"]
        assert m["rise_time_s"] <= 0.100 and m["settling_time_s"] <= 0.300
        assert m["steady_state_error"] <= 0.375 * DEG
        loop = api.state()["loop"]
        assert loop["plant"] == "boundary"
        assert loop["max_lag_s"] < settings.lag_fault_s, loop
