"""The range checks of a scenario, one function per section (beyond the types the schema enforces).

Each check gets a parsed, frozen section (common/scenario.py; this module does not import it: the
schema calls these checks) and ``bad(key, message)``, which raises a
ScenarioError naming the dotted key relative to the section (``occluders[1].motion.stop_s``). The
allowed values are documented for users in docs/scenarios.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NoReturn

from common.camera import DISTORTION_LENGTHS
from common.rig import rig_problems

Bad = Callable[[str, str], NoReturn]
MOTION_TYPES = ("static", "linear", "drag")  # [[occluders]] motion.type
MPC_SOLVERS = ("sqp", "ipopt")  # [control.mpc] solver
TAG36H11_IDS = 587  # the family's codes: ids 0..586


def camera(obj, bad: Bad) -> None:  # obj: CameraSpec
    for k in ("fx", "fy", "width", "height", "rate_hz"):
        if getattr(obj, k) <= 0:
            bad(k, "must be > 0")
    if len(obj.distortion) not in DISTORTION_LENGTHS:
        bad(
            "distortion",
            f"needs {', '.join(map(str, DISTORTION_LENGTHS[1:]))} coefficients (k1, k2, p1, p2, k3, ...)",
        )


def robot(obj, bad: Bad) -> None:  # obj: RobotSpec
    if len(obj.q0) != 7:
        bad("q0", f"needs 7 joint angles, got {len(obj.q0)}")
    for k in ("watchdog_s", "max_linear_speed", "max_angular_speed", "gain"):
        if getattr(obj, k) <= 0:
            bad(k, "must be > 0")
    if len(obj.camera_mount) not in (0, 6):
        bad("camera_mount", "needs 6 numbers: x, y, z [m], roll, pitch, yaw [deg] (or none)")


def motion(obj, bad: Bad) -> None:  # obj: MotionSpec
    if obj.type not in MOTION_TYPES:
        bad("type", f"must be one of {', '.join(MOTION_TYPES)}, got {obj.type!r}")
    if len(obj.velocity) != 3:
        bad("velocity", "needs 3 components [m/s]")
    if obj.stop_s < obj.start_s:
        bad("stop_s", "must be >= start_s")
    if obj.speed_sigma < 0 or obj.correlation_s <= 0:
        bad("speed_sigma", "speed_sigma must be >= 0 and correlation_s > 0")


def tag(obj, bad: Bad) -> None:  # obj: TagSpec
    if not 0 <= obj.id < TAG36H11_IDS:
        bad("id", "tag36h11 ids are 0..586")
    if obj.size_m <= 0:
        bad("size_m", "must be > 0")
    if len(obj.position) != 3:
        bad("position", "needs 3 components [m]")
    if len(obj.rpy_deg) != 3:
        bad("rpy_deg", "needs 3 components [deg]")


def mpc(obj, bad: Bad) -> None:  # obj: MpcSpec
    if obj.horizon < 1:
        bad("horizon", "must be >= 1")
    if obj.dt <= 0:
        bad("dt", "must be > 0")
    if len(obj.r) != 6 or min(obj.r) <= 0:
        bad("r", "needs 6 positive weights")
    if len(obj.v_max) != 6 or min(obj.v_max) <= 0:
        bad("v_max", "needs 6 positive bounds")
    if obj.q <= 0 or obj.q_terminal <= 0 or obj.slack_penalty <= 0:
        bad("q", "q, q_terminal and slack_penalty must be > 0")
    if obj.max_occluders < 0:
        bad("max_occluders", "must be >= 0")
    if obj.solver not in MPC_SOLVERS:
        bad("solver", f"must be one of {', '.join(MPC_SOLVERS)}, got {obj.solver!r}")


def cbf(obj, bad: Bad) -> None:  # obj: CbfSpec
    for k in ("gamma", "delta1", "delta2"):
        if getattr(obj, k) <= 0:
            bad(k, "must be > 0")
    if obj.W < 0 or obj.margin < 0:
        bad("W", "W and margin must be >= 0")
    if obj.velocity_model not in ("paper", "estimated"):
        bad("velocity_model", f"must be paper or estimated, got {obj.velocity_model!r}")
    if obj.margin_model not in ("bound", "heuristic", "none"):
        bad("margin_model", f"must be bound, heuristic or none, got {obj.margin_model!r}")
    if not (
        min(obj.w_error, obj.w_sigma, obj.w_trust_std) >= 0
        and math.isfinite(obj.w_error + obj.w_sigma + obj.w_trust_std)
    ):
        bad("w_error", "w_error, w_sigma and w_trust_std must be finite and >= 0")
    if len(obj.v_max) != 6 or min(obj.v_max) <= 0:
        bad("v_max", "needs 6 positive bounds")


def object_map(obj, bad: Bad) -> None:  # obj: ObjectMapSpec
    if obj.forget_after_frames < 1:
        bad("forget_after_frames", "must be >= 1")
    for k in ("moving_keep_s", "static_speed", "accel_std", "uncertainty_sigmas"):
        if not getattr(obj, k) > 0:
            bad(k, "must be > 0")


def control(obj, bad: Bad) -> None:  # obj: ControlSpec
    if obj.d_min_px <= 0:
        bad("d_min_px", "must be > 0")
    if len(obj.desired_px) != 4 or any(len(c) != 2 for c in obj.desired_px):
        bad("desired_px", "needs 4 corners [[u, v], ...] (TL TR BR BL) [px]")


def rig(obj, bad: Bad) -> None:  # obj: RigSpec
    for key, msg in rig_problems(obj):
        bad(key, msg)


def scenario(obj, bad: Bad) -> None:  # obj: Scenario
    if obj.duration_s <= 0:
        bad("duration_s", "must be > 0")
    ids = [t.id for t in obj.tags]
    if len(set(ids)) != len(ids):
        bad("occluders", f"tag ids must be unique, got {ids}")
    if obj.target.id != 0:
        bad("target.id", "the target is tag 0 (as in the paper)")
