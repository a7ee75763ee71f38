"""A bounded soak (issue #8): two simulated minutes of random navigation on the live
twin.  The hour runs with ``make soak``; its figures are in docs/reliability.md."""

from __future__ import annotations

import numpy as np

from twin.soak import run


def test_soak_two_minutes(suite_cfg):
    # more STOPs and mid-move replacements than the hour's one in ten each, to meet them
    rep = run(
        suite_cfg, minutes=2.0, seed=3, stop_share=0.2, replace_share=0.5, stop_waiting_share=0.15
    )
    assert rep.targets >= 10, rep  # it really navigated
    assert rep.stops >= 1 and rep.replacements >= 1, rep
    # targets planned ahead as the worker plans them: some joined a moving reference at
    # their tick, and none was refused there (planning_start predicted the reference)
    # and a STOP while one waited for its tick dropped it, nothing started
    assert rep.joined_moving >= 1 and rep.superseded >= 1, rep
    assert rep.stale_plans == 0, rep
    # the reference itself (plans, seams, stops) never leaves the soft limits or the bound
    assert rep.reference_soft_limit_excess_max <= 1e-9, rep
    assert rep.reference_bound_excess_max_m <= 1e-9, rep
    assert rep.nonfinite == 0, rep
    assert rep.hard_limit_crossings == 0, rep
    assert rep.faults == [], rep
    # the load may pass a soft limit by its cable stretch and following error only
    fe = np.array(suite_cfg.safety.following_error_max)
    assert rep.soft_limit_excess_max <= fe.min(), rep
    assert rep.bound_excess_max_m <= fe[0], rep
    assert rep.field_min_during_moves_T >= suite_cfg.target.min_field_during_rotation_T, rep
