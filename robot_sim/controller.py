"""Cartesian velocity tracking of the commanded camera twist (paper, end of Section IV), at 1 kHz.

With J the world-frame Jacobian of the camera site (6x7: linear velocity of the camera origin, angular
velocity), e = J dq - V_ref the twist error and V_ref = Ad(R) V_cbf the commanded camera-frame twist
mapped to the world frame at the camera site (R = R_world_cam; the camera site is rigidly attached
to the flange, so this *is* the flange motion that moves the camera with V_cbf):

    tau = C dq + G + D J^+ (-K e - Jdot dq + dV_ref) + D N qdd_posture                  # [N m]

C dq + G = MuJoCo's ``qfrc_bias``, D = ``mj_fullM``, Jdot from ``mj_jacDot``. dV_ref holds the
rotation of the frame: d/dt (R v) = omega x (R v) for a constant camera-frame command. J^+ is a damped
pseudo-inverse, N = I - J^+ J, and qdd_posture a PD pull of the redundant joint towards the posture.

Saturation, in this order: the joint acceleration is limited so that the next joint velocity stays within
the velocity limits and within the braking envelope of the position limits (|dq| <= sqrt(2 a (q_lim - q)));
then tau is clipped to the torque limits. In ``brake`` mode the task is dropped and the joints decelerate
at a bounded rate; in ``hold`` mode a joint PD holds the stop configuration.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from robot_sim.model import DDQ_MAX, DQ_MAX, N_JOINTS, Q_MAX, Q_MIN, TAU_MAX

MODE_TRACK, MODE_BRAKE, MODE_HOLD = 0, 1, 2


@dataclass(frozen=True)
class ControllerGains:
    gain: float = 20.0  # K = gain I_6 [1/s]
    damping: float = 1e-4  # pseudo-inverse damping lambda^2
    posture_kp: float = 10.0  # null-space posture stiffness [1/s^2]
    posture_kd: float = 6.0  # null-space posture damping [1/s]
    hold_kp: float = 400.0  # hold mode joint stiffness [1/s^2]
    hold_kd: float = 40.0  # hold mode joint damping [1/s]
    brake_decel: float = 5.0  # brake mode joint deceleration [rad/s^2] (< DDQ_MAX)
    limit_margin: float = 0.05  # distance kept from joint position limits [rad]
    accel_limit: float = 8.0  # joint acceleration bound in tracking [rad/s^2]


class VelocityController:
    """Computes the joint torques each physics step; holds preallocated buffers (one set of mj_* calls)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        site: str = "camera",
        gains: ControllerGains | None = None,
        posture=None,
    ):
        self.m, self.d = model, data
        self.g = gains or ControllerGains()
        self.sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        nv = model.nv
        self._jac = np.zeros((6, nv))
        self._jacdot = np.zeros((6, nv))
        self._M = np.zeros((nv, nv))
        self._eye6 = np.eye(6) * self.g.damping
        self._skew = np.zeros((3, 3))
        self._bid = int(model.site_bodyid[self.sid])
        self.posture = np.array(posture if posture is not None else data.qpos[:N_JOINTS], dtype=float)
        self.hold_q = self.posture.copy()
        self.mode = MODE_HOLD
        self.twist_cam = np.zeros(6)  # commanded camera twist V_cbf [m/s, rad/s]
        self.tau = np.zeros(N_JOINTS)  # last applied torque [N m]
        self.measured_cam = np.zeros(6)  # J dq in the camera frame [m/s, rad/s]
        self.dt = model.opt.timestep
        self._qlo = Q_MIN + self.g.limit_margin
        self._qhi = Q_MAX - self.g.limit_margin
        self._a_lim = np.minimum(DDQ_MAX, self.g.accel_limit)

    # --- mode switches ---------------------------------------------------------------------------
    def track(self, twist_cam: np.ndarray) -> None:
        self.twist_cam[:] = twist_cam
        self.mode = MODE_TRACK

    def brake(self) -> None:
        self.twist_cam[:] = 0.0
        self.mode = MODE_BRAKE

    def hold(self, q=None) -> None:
        self.hold_q[:] = self.d.qpos[:N_JOINTS] if q is None else q
        self.twist_cam[:] = 0.0
        self.mode = MODE_HOLD

    # --- one control step (call between mj_step1 and mj_step2) -----------------------------------
    def compute(self) -> np.ndarray:
        m, d, g = self.m, self.d, self.g
        q = d.qpos[:N_JOINTS]
        dq = d.qvel[:N_JOINTS]
        jac = self._jac
        mujoco.mj_jacSite(m, d, jac[:3], jac[3:], self.sid)
        J = jac[:, :N_JOINTS]
        R = d.site_xmat[self.sid].reshape(3, 3)
        v_world = J @ dq
        self.measured_cam[:] = (v_world.reshape(2, 3) @ R).ravel()  # rows R^T v, R^T omega
        if self.mode == MODE_TRACK:
            jd = self._jacdot
            mujoco.mj_jacDot(m, d, jd[:3], jd[3:], d.site_xpos[self.sid], self._bid)
            v_ref = self.twist_cam.reshape(2, 3) @ R.T  # rows R v, R omega (world frame)
            W = self._skew
            W[0, 1], W[0, 2], W[1, 2] = -v_world[5], v_world[4], -v_world[3]
            W[1, 0], W[2, 0], W[2, 1] = v_world[5], -v_world[4], v_world[3]
            dv_ref = v_ref @ W.T  # rows omega x (R v), omega x (R omega)
            a_task = (dv_ref - g.gain * (v_world.reshape(2, 3) - v_ref)).ravel() - jd[:, :N_JOINTS] @ dq
            qdd_post = g.posture_kp * (self.posture - q) - g.posture_kd * dq
            # J^+ a + (I - J^+ J) qdd_post with J^+ = J^T (J J^T + lambda^2 I)^-1: one 6x6 solve
            qdd = qdd_post + J.T @ np.linalg.solve(J @ J.T + self._eye6, a_task - J @ qdd_post)
            qdd = self._saturate(q, dq, qdd)
        elif self.mode == MODE_BRAKE:
            qdd = np.clip(-dq / self.dt, -g.brake_decel, g.brake_decel)
        else:
            qdd = g.hold_kp * (self.hold_q - q) - g.hold_kd * dq
            qdd = np.clip(qdd, -DDQ_MAX, DDQ_MAX)
        mujoco.mj_fullM(m, d, self._M)
        tau = self._M[:N_JOINTS, :N_JOINTS] @ qdd + d.qfrc_bias[:N_JOINTS]
        np.clip(tau, -TAU_MAX, TAU_MAX, out=self.tau)
        return self.tau

    def _saturate(self, q: np.ndarray, dq: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Bound qdd so that the next dq respects velocity limits and the position-limit braking envelope."""
        a = self._a_lim
        hi = np.minimum(DQ_MAX, np.sqrt(2.0 * a * np.maximum(self._qhi - q, 0.0)))
        lo = -np.minimum(DQ_MAX, np.sqrt(2.0 * a * np.maximum(q - self._qlo, 0.0)))
        dq_next = np.clip(dq + qdd * self.dt, lo, hi)
        return np.clip((dq_next - dq) / self.dt, -DDQ_MAX * 2.0, DDQ_MAX * 2.0)
