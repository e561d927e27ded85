"""The FR3 behind franky-control: the real arm with the simulated robot's gate, watchdog and limits.

franky runs libfranka's 1 kHz loop in C++ (Ruckig trajectory generation, real-time preemption); from
Python this driver only hands it a camera twist target at the camera rate, so Python jitter never
reaches the 1 kHz loop. Frames and formulas (O: robot base, F: flange, EE: franky's end effector,
C: camera, OpenCV axes):

    T_O_F = T_O_EE T_F_EE^-1,    T_O_C = T_O_F T_F_C          # T_F_C: [robot].camera_mount (hand-eye)
    v_O = R_OC v_C,   w_O = R_OC w_C                          # camera twist -> base-frame twist of C
    v_C = R_OC^T (v_EE + w x (p_C - p_EE)),  w_C = R_OC^T w   # measured EE twist -> camera twist

Each command becomes ``CartesianVelocityMotion(RobotVelocity(Twist(v_O, w_O)), duration=watchdog_s,
ee_frame=T_EE_C)``, queued asynchronously (franky blends it into the running motion). The duration
is the arm-side watchdog: if this process stops sending, the motion ends after ``watchdog_s``. The
Python watchdog (robot_sim/watchdog.py, the same as the sim's) stops the arm with
``CartesianVelocityStopMotion`` when no valid command arrived for ``watchdog_s``.

``dry_run``: connect and stream state; every command is validated and counted, none is sent.
Not run against a real FR3 (no robot here): see docs/hardware.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import SightlineError
from robot_sim.model import N_JOINTS, flange_to_camera


class DriverError(SightlineError):
    """The FR3 cannot be reached or refused a command; the message is the one line the user sees."""


def camera_pose(T_O_EE: np.ndarray, T_F_EE: np.ndarray, T_F_C: np.ndarray) -> np.ndarray:
    """4x4 T_O_C of the camera from franky's end-effector pose and frame, and the hand-eye mount."""
    return T_O_EE @ np.linalg.inv(T_F_EE) @ T_F_C


def twist_to_base(R_OC: np.ndarray, twist_cam) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame twist (v, w) [m/s, rad/s] -> base-frame (v_O, w_O) of the camera origin."""
    t = np.asarray(twist_cam, dtype=float)
    return R_OC @ t[:3], R_OC @ t[3:]


def camera_twist(T_O_C: np.ndarray, p_EE, v_EE, w_EE) -> np.ndarray:
    """Measured base-frame EE twist -> camera-frame twist (6,) [m/s, rad/s] (rigid body)."""
    R, p_C = T_O_C[:3, :3], T_O_C[:3, 3]
    w = np.asarray(w_EE, dtype=float)
    v_C = np.asarray(v_EE, dtype=float) + np.cross(w, p_C - np.asarray(p_EE, dtype=float))
    return np.concatenate((R.T @ v_C, R.T @ w))


@dataclass(frozen=True)
class ArmState:
    q: np.ndarray  # (7,) [rad]
    dq: np.ndarray  # (7,) [rad/s]
    tau: np.ndarray  # (7,) measured joint torques [N m]
    T_O_C: np.ndarray  # 4x4 camera pose in the base frame
    camera_twist: np.ndarray  # (6,) measured, camera frame [m/s, rad/s]


class FrankaArm:
    """franky.Robot with the camera mount. Raises DriverError (one line) for everything franky raises."""

    def __init__(self, robot_ip: str, camera_mount=(), dynamics_factor: float = 0.2, realtime: bool = True):
        try:
            import franky
        except ImportError:
            raise DriverError("--driver franka needs franky-control: pip install -e '.[franka]'") from None
        self._franky = franky
        self.T_F_C = flange_to_camera(tuple(camera_mount))
        config = franky.RealtimeConfig.Enforce if realtime else franky.RealtimeConfig.Ignore
        try:
            self.robot = franky.Robot(robot_ip, realtime_config=config)
            self.robot.relative_dynamics_factor = dynamics_factor
            self.robot.recover_from_errors()
        except franky.Exception as exc:
            raise DriverError(f"cannot connect to the FR3 at {robot_ip}: {exc}") from None
        self.moving = False

    def state(self) -> ArmState:
        try:
            s = self.robot.state
            vel = self.robot.current_cartesian_velocity.end_effector_twist
        except self._franky.Exception as exc:
            raise DriverError(f"lost the FR3: {exc}") from None
        T_O_EE = np.asarray(s.O_T_EE.matrix)
        T_O_C = camera_pose(T_O_EE, np.asarray(s.F_T_EE.matrix), self.T_F_C)
        tw = camera_twist(T_O_C, T_O_EE[:3, 3], np.asarray(vel.linear), np.asarray(vel.angular))
        return ArmState(
            np.asarray(s.q, dtype=float)[:N_JOINTS],
            np.asarray(s.dq, dtype=float)[:N_JOINTS],
            np.asarray(s.tau_J, dtype=float)[:N_JOINTS],
            T_O_C,
            tw,
        )

    def send_twist(self, twist_cam, T_O_C: np.ndarray, hold_s: float) -> None:
        """Track the camera twist (camera frame) for ``hold_s`` unless a newer one replaces it."""
        fk = self._franky
        v_O, w_O = twist_to_base(T_O_C[:3, :3], twist_cam)
        T_EE_C = np.linalg.inv(np.asarray(self.robot.state.F_T_EE.matrix)) @ self.T_F_C
        motion = fk.CartesianVelocityMotion(
            fk.RobotVelocity(fk.Twist(v_O, w_O)),
            duration=fk.Duration(int(hold_s * 1e3)),
            ee_frame=fk.Affine(T_EE_C),
        )
        try:
            self.robot.move(motion, asynchronous=True)
        except fk.Exception as exc:
            raise DriverError(f"the FR3 refused the motion: {exc}") from None
        self.moving = True

    def stop(self) -> None:
        """Decelerate to rest (the Python watchdog's stop)."""
        fk = self._franky
        try:
            self.robot.move(fk.CartesianVelocityStopMotion(), asynchronous=True)
        except fk.Exception:
            self.robot.stop()  # no motion to blend into: preempt whatever runs
        self.moving = False

    def poll(self) -> str | None:
        """A reflex or error of the running motion (text), else None."""
        try:
            self.robot.poll_motion()
        except self._franky.Exception as exc:
            self.moving = False
            return str(exc)
        return None
