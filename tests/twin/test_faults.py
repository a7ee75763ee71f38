"""The twin-level fault catalogue (issue #8): each fault detected within its stated
time, the safe state reached (brakes on, standstill), an alarm in words, and at most
0.05 rad / 5 mm of motion after detection (the collaborative-arm reference figure of
../shared/reference/NOTES.md)."""

from __future__ import annotations

import pytest

from twin.faults import CASES, run_case

#: stated detection times: the drives trip on their own status within one servo
#: period; a torque-limited joint is found by its growing following error
DETECTION_S = {
    "encoder_freeze": 0.0005,
    "encoder_jump": 0.0005,
    "encoder_nan": 0.0005,
    "amplifier_fault": 0.0005,
    "amplifier_saturation": 0.25,
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_fault_detected_and_stopped(name, suite_cfg):
    r = run_case(suite_cfg, name)
    assert r.detected, r
    assert r.detection_time_s <= DETECTION_S[name] + 1e-9, r
    assert r.mode == "fault" and r.brakes_on and r.standstill, r
    m, j = CASES[name][0], CASES[name][1]
    assert f"{('left', 'right')[m]} {('zeta', 'theta', 'phi')[j]}" in r.alarm
    assert r.deviation_rad <= 0.05, r
    assert r.deviation_m <= 0.005, r
    assert r.speed_at_fault > 0.3  # the fault came in a real move, not at rest


def test_the_consoles_drive_faults_are_the_catalogues():
    """The fault-injection endpoint names the catalogue's cases itself (the web process
    does not load the twin): the two lists stay the same."""
    from app.routes.control import DRIVE_FAULTS

    assert set(DRIVE_FAULTS) - {"clear"} == set(CASES)
