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
    damping: float = 1e-6  # pseudo-inverse damping lambda^2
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
        if nv != N_JOINTS:
            raise ValueError(f"the arm must be the only jointed body (nv={nv})")
        self._jac = np.zeros((6, nv))
        self._jacdot = np.zeros((6, nv))
        self._M = np.zeros((nv, nv))
        self._eye6 = np.eye(6) * self.g.damping
        self._skew = np.zeros((3, 3))
        self._y = np.zeros(6)
        self._bid = int(model.site_bodyid[self.sid])
        self.posture = np.array(posture if posture is not None else data.qpos[:N_JOINTS], dtype=float)
        self.hold_q = self.posture.copy()
        self.mode = MODE_HOLD
        self.twist_cam = np.zeros(6)  # commanded camera twist V_cbf [m/s, rad/s]
        self.tau = np.zeros(N_JOINTS)  # last applied torque [N m]
        self.measured_cam = np.zeros(6)  # J dq in the camera frame [m/s, rad/s]
        self._meas2 = self.measured_cam.reshape(2, 3)  # views, for row-wise rotation
        self._tw2 = self.twist_cam.reshape(2, 3)
        self.dt = model.opt.timestep
        self._qlo = Q_MIN + self.g.limit_margin
        self._qhi = Q_MAX - self.g.limit_margin
        self._two_a = 2.0 * np.minimum(DDQ_MAX, self.g.accel_limit)
        self._qdd_cap = 2.0 * DDQ_MAX  # transient bound on commanded joint acceleration [rad/s^2]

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
        """Joint torques [N m] for the current state (written into and returned as ``self.tau``)."""
        m, d, g = self.m, self.d, self.g
        q = d.qpos[:N_JOINTS]
        dq = d.qvel[:N_JOINTS]
        J = self._jac
        mujoco.mj_jacSite(m, d, J[:3], J[3:], self.sid)
        R = d.site_xmat[self.sid].reshape(3, 3)
        v_world = J @ dq
        v2 = v_world.reshape(2, 3)
        np.matmul(v2, R, out=self._meas2)  # rows R^T v, R^T omega: camera frame
        if self.mode == MODE_TRACK:
            jd = self._jacdot
            mujoco.mj_jacDot(m, d, jd[:3], jd[3:], d.site_xpos[self.sid], self._bid)
            v_ref = self._tw2 @ R.T  # rows R v, R omega (world frame)
            wx, wy, wz = v_world[3:].tolist()
            W = self._skew
            W[0, 1], W[0, 2], W[1, 2], W[1, 0], W[2, 0], W[2, 1] = -wz, wy, -wx, wz, -wy, wx
            # rows omega x (R v), omega x (R omega) - K (J dq - V_ref)
            a2 = v_ref @ W.T - g.gain * (v2 - v_ref)
            a_task = a2.ravel() - jd @ dq
            qdd_post = g.posture_kp * (self.posture - q) - g.posture_kd * dq
            # J^+ a + (I - J^+ J) qdd_post with J^+ = J^T (J J^T + lambda^2 I)^-1: one 6x6 Cholesky solve
            A = J @ J.T
            A += self._eye6
            mujoco.mju_cholFactor(A, 0.0)
            mujoco.mju_cholSolve(self._y, A, a_task - J @ qdd_post)
            qdd = self._saturate(q, dq, qdd_post + self._y @ J)
        elif self.mode == MODE_BRAKE:
            qdd = np.minimum(np.maximum(dq * (-1.0 / self.dt), -g.brake_decel), g.brake_decel)
        else:
            qdd = g.hold_kp * (self.hold_q - q) - g.hold_kd * dq
            qdd = np.minimum(np.maximum(qdd, -DDQ_MAX), DDQ_MAX)
        mujoco.mj_fullM(m, d, self._M)
        tau = self._M @ qdd
        tau += d.qfrc_bias
        np.minimum(np.maximum(tau, -TAU_MAX, out=tau), TAU_MAX, out=self.tau)
        return self.tau

    def _saturate(self, q: np.ndarray, dq: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Bound qdd so that the next dq respects velocity limits and the position-limit braking envelope."""
        hi = np.minimum(DQ_MAX, np.sqrt(np.maximum(self._qhi - q, 0.0) * self._two_a))
        lo = np.minimum(DQ_MAX, np.sqrt(np.maximum(q - self._qlo, 0.0) * self._two_a))
        dq_next = np.maximum(np.minimum(dq + qdd * self.dt, hi), -lo)
        qdd = (dq_next - dq) * (1.0 / self.dt)
        return np.minimum(np.maximum(qdd, -self._qdd_cap), self._qdd_cap)
