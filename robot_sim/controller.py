"""Cartesian velocity tracking of the commanded camera twist (paper, end of Section IV), at 1 kHz.

With J the world-frame Jacobian of the camera site (6x7: linear velocity of the camera origin, angular
velocity), e = J dq - V_ref the twist error and V_ref = Ad(R) V_cbf the commanded camera-frame twist
mapped to the world frame at the camera site (R = R_world_cam; the camera site is rigidly attached
to the flange, so this *is* the flange motion that moves the camera with V_cbf):

    tau = C dq + G + D J^+ (-K e - Jdot dq + dV_ref) + D N qdd_posture                  # [N m]

C dq + G = MuJoCo's ``qfrc_bias``, D = ``mj_fullM``, Jdot from ``mj_jacDot``. dV_ref holds the
rotation of the frame: d/dt (R v) = omega x (R v) for a constant camera-frame command. J^+ = W J^T (J W J^T + lambda^2 I)^-1 is a weighted damped
pseudo-inverse (W: joint weights going to ~0 within ``limit_band`` of a position limit, so the task moves
to the other joints; lambda grows when the smallest singular value of the weighted Jacobian drops below
``singular_sigma``), N = I - J^+ J, and qdd_posture a PD pull of the redundant joint towards the posture.
The task acceleration is bounded (``task_accel_max``), joint speeds while tracking stay below
``track_speed_fraction`` x the FR3 limits, and the camera speed is capped at the commanded speed +
``speed_margin``: a command the arm cannot follow (singularity, limits) degrades into slow,
smooth motion instead of violent motion.

Saturation, in this order: the joint acceleration is limited so that the next joint velocity stays within
the velocity limits and within the braking envelope of the position limits (|dq| <= sqrt(2 a (q_lim - q)));
then tau is clipped to the torque limits. In ``brake`` mode the task is dropped and the joints decelerate
at a bounded rate; in ``hold`` mode a joint PD holds the stop configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from robot_sim.model import DDQ_MAX, DQ_MAX, N_JOINTS, Q_MAX, Q_MIN, TAU_MAX

MODE_TRACK, MODE_BRAKE, MODE_HOLD = 0, 1, 2
SINGULAR_CHECK_EVERY = 4  # physics steps between smallest-singular-value checks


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
    limit_band: float = 0.3  # joints closer than this to a limit are weighted down [rad]
    min_weight: float = 1e-3  # weight of a joint at its limit margin
    singular_sigma: float = 0.05  # below this smallest singular value the damping grows
    max_damping: float = 2.5e-3  # lambda^2 at a singularity (lambda = 0.05)
    task_accel_max: tuple[float, float] = (2.0, 6.0)  # bound on the task accel [m/s^2, rad/s^2]
    speed_margin: tuple[float, float] = (0.05, 0.2)  # camera speed cap above the command [m/s, rad/s]
    track_speed_fraction: float = 0.6  # joint speeds while tracking are kept below this x DQ_MAX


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
        self._a_lin_max, self._a_ang_max = self.g.task_accel_max
        self._k = SINGULAR_CHECK_EVERY
        self._speed_margin = np.array(self.g.speed_margin)
        self._cmd_speed = np.zeros(2)  # |v|, |omega| of the command
        self.damping_now = self.g.damping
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
        self._dq_track = self.g.track_speed_fraction * DQ_MAX  # joint speed budget while tracking [rad/s]
        self._qdd_cap = 2.0 * DDQ_MAX  # transient bound on commanded joint acceleration [rad/s^2]

    # --- mode switches ---------------------------------------------------------------------------
    def track(self, twist_cam: np.ndarray) -> None:
        self.twist_cam[:] = twist_cam
        self._cmd_speed[:] = np.sqrt((self._tw2 * self._tw2).sum(axis=1))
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
            # rows omega x (R v) - Jdot dq - K (J dq - V_ref): task acceleration, linear and angular
            a2 = v_ref @ W.T - g.gain * (v2 - v_ref) - (jd @ dq).reshape(2, 3)
            # bounded: a large error (a command the arm cannot follow) must not become violent motion
            (x0, x1, x2), (y0, y1, y2) = a2.tolist()
            n_lin, n_ang = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
            if n_lin > self._a_lin_max:
                a2[0] *= self._a_lin_max / n_lin
            if n_ang > self._a_ang_max:
                a2[1] *= self._a_ang_max / n_ang
            qdd_post = g.posture_kp * (self.posture - q) - g.posture_kd * dq
            # weighted damped pseudo-inverse J^+ = W J^T (J W J^T + lambda^2 I)^-1: joints near a position
            # limit get a small weight (the task moves to the others); lambda grows near singularities
            d_hi = np.maximum(self._qhi - q, 0.0)  # distances to the limit margins [rad]
            d_lo = np.maximum(q - self._qlo, 0.0)
            w = np.minimum(np.maximum(np.minimum(d_hi, d_lo) * (1.0 / g.limit_band), g.min_weight), 1.0)
            JW = J * w
            A = JW @ J.T
            self._k += 1
            if self._k >= SINGULAR_CHECK_EVERY:  # sigma_min changes slowly: check every few steps
                self._k = 0
                s2 = float(np.linalg.eigvalsh(A)[0]) / g.singular_sigma**2  # (sigma_min / sigma_0)^2
                self.damping_now = g.damping + (g.max_damping * (1.0 - s2) if s2 < 1.0 else 0.0)
            A.flat[::7] += self.damping_now
            mujoco.mju_cholFactor(A, 0.0)
            mujoco.mju_cholSolve(self._y, A, a2.ravel() - J @ qdd_post)
            qdd = self._saturate(dq, qdd_post + self._y @ JW, J, d_hi, d_lo)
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

    def _saturate(self, dq: np.ndarray, qdd: np.ndarray, J: np.ndarray, d_hi: np.ndarray, d_lo: np.ndarray):
        """Bound qdd so that the next dq respects the velocity limits, the position-limit braking envelope
        |dq| <= sqrt(2 a d) (d: distance to the limit margin) and a Cartesian speed cap (commanded speed
        + ``speed_margin``): near singularities the camera must not move much faster than commanded."""
        hi = np.minimum(self._dq_track, np.sqrt(d_hi * self._two_a))
        lo = np.minimum(self._dq_track, np.sqrt(d_lo * self._two_a))
        dq_next = np.maximum(np.minimum(dq + qdd * self.dt, hi), -lo)
        v = (J @ dq_next).reshape(2, 3)
        speed = np.sqrt((v * v).sum(axis=1))  # |v| [m/s], |omega| [rad/s] of the camera
        cap = self._cmd_speed + self._speed_margin
        if speed[0] > cap[0] or speed[1] > cap[1]:
            dq_next *= min(cap[0] / max(speed[0], 1e-12), cap[1] / max(speed[1], 1e-12))
        qdd = (dq_next - dq) * (1.0 / self.dt)
        return np.minimum(np.maximum(qdd, -self._qdd_cap), self._qdd_cap)
