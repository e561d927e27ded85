"""The control core's parts, built from the scenario as the controller believes it.

``believed_scenario``: the controller knows the camera with the rig's seeded calibration error
(common/rig.py); the truth is only in the robot and the monitor. The tracker (Remark 1 EKF), the object
map and the CBF-QP (37) are built from that scenario's specs. The CBF keeps the robot's speed limits as
rows of (37), at ``ROBOT_LIMIT_FRACTION`` of what the robot accepts, so the twist it certifies is the
twist sent (control_host/limits.py).
"""

from __future__ import annotations

import dataclasses

from common.rig import controller_intrinsics
from common.scenario import Scenario
from control_host.object_map import ObjectMap

ROBOT_LIMIT_FRACTION = 0.98  # commands stay strictly inside the robot's norm limits (it rejects beyond)


def believed_scenario(scenario: Scenario) -> Scenario:
    """The scenario as the controller knows it: the camera intrinsics with the rig's seeded calibration
    error (common/rig.py); everything else as given."""
    intr = controller_intrinsics(scenario.intrinsics, scenario.rig, scenario.seed)
    if intr is scenario.intrinsics or intr == scenario.intrinsics:
        return scenario
    cam = dataclasses.replace(scenario.camera, fx=intr.fx, fy=intr.fy, cx=intr.cx, cy=intr.cy)
    return scenario.replace(camera=cam)


def robot_limits(scenario: Scenario) -> tuple[float, float]:
    """(linear [m/s], angular [rad/s]) norm limits the core's commands stay within."""
    robot = scenario.robot
    return ROBOT_LIMIT_FRACTION * robot.max_linear_speed, ROBOT_LIMIT_FRACTION * robot.max_angular_speed


def build_tracker(scenario: Scenario):
    """TagTracker (Remark 1 EKF per corner) from the scenario's estimator spec."""
    from control_host.estimation import TagTracker

    return TagTracker(scenario.intrinsics, scenario.control.estimator, target_id=scenario.target.id)


def build_object_map(scenario: Scenario) -> ObjectMap:
    """ObjectMap (object permanence in the world frame) with the estimator's measurement noise."""
    est = scenario.control.estimator
    return ObjectMap(scenario.intrinsics, scenario.control.object_map, est.pixel_noise, est.depth_noise)


def build_cbf(scenario: Scenario):
    """CbfFilter (37) from the scenario's CBF spec and d_min, the robot's limits as rows."""
    from control_host.cbf.filter import CbfFilter
    from control_host.cbf.params import CbfParams

    ctl = scenario.control
    linear_max, angular_max = robot_limits(scenario)
    params = CbfParams.from_spec(
        ctl.cbf,
        ctl.d_min_px,
        sample_period_s=1.0 / scenario.camera.rate_hz,
        linear_max=linear_max,
        angular_max=angular_max,
    )
    return CbfFilter(params, scenario.intrinsics)
