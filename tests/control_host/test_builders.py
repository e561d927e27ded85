"""control_host/builders.py: the controller's parts are built from the scenario as it believes it."""

from __future__ import annotations

import pytest

from common.scenario import load_scenario
from control_host.builders import ROBOT_LIMIT_FRACTION, believed_scenario, build_cbf, robot_limits

SCENARIO = load_scenario("two-static")


def test_believed_scenario_carries_the_seeded_calibration_error():
    hw = SCENARIO.with_rig("hardware")
    a, b = believed_scenario(hw), believed_scenario(hw.with_seed(hw.seed + 1))
    assert a.intrinsics != hw.intrinsics  # the controller's camera is not the truth
    assert a.intrinsics != b.intrinsics  # and its error depends on the seed
    assert abs(a.intrinsics.fx / hw.intrinsics.fx - 1.0) <= 3 * hw.rig.focal_error_rel
    assert a.replace(camera=hw.camera) == hw  # nothing else changes
    ideal = SCENARIO.with_rig("ideal")
    assert believed_scenario(ideal) is ideal


def test_the_cbf_keeps_the_robot_limits_strictly_inside():
    lin, ang = robot_limits(SCENARIO)
    assert lin == pytest.approx(ROBOT_LIMIT_FRACTION * SCENARIO.robot.max_linear_speed)
    assert lin < SCENARIO.robot.max_linear_speed
    assert ang == pytest.approx(ROBOT_LIMIT_FRACTION * SCENARIO.robot.max_angular_speed)
    params = build_cbf(SCENARIO).params
    assert (params.linear_max, params.angular_max) == (lin, ang)
