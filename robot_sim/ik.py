"""Inverse kinematics of the camera site (damped least squares on the MuJoCo model).

Used to design scenario start configurations (``robot.q0``) from a desired camera pose, and by tests.
"""

from __future__ import annotations

import mujoco
import numpy as np

from robot_sim.model import N_JOINTS, Q_MAX, Q_MIN, build_model


def _rot_error(R: np.ndarray, R_des: np.ndarray) -> np.ndarray:
    """Axis-angle vector (world frame) rotating R onto R_des [rad]."""
    E = R_des @ R.T
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, E.ravel())
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def camera_ik(
    p_des,
    R_des,
    q_seed,
    model: mujoco.MjModel | None = None,
    iterations: int = 300,
    tol: float = 1e-9,
    posture_weight: float = 0.1,
) -> tuple[np.ndarray, float]:
    """Joint angles that put the camera site at (p_des [m], R_des = R_world_cam).

    Returns (q [rad], residual norm [m/rad]). Joint limits are respected (clipped with a 0.05 rad margin);
    the redundancy is resolved towards the seed in the null space (``posture_weight``).
    """
    m = model or build_model()
    d = mujoco.MjData(m)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "camera")
    q = np.clip(np.asarray(q_seed, dtype=float), Q_MIN + 0.05, Q_MAX - 0.05)
    seed = q.copy()
    jp = np.zeros((3, m.nv))
    jr = np.zeros((3, m.nv))
    err = np.inf
    for _ in range(iterations):
        d.qpos[:N_JOINTS] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        e = np.concatenate(
            (np.asarray(p_des) - d.site_xpos[sid], _rot_error(d.site_xmat[sid].reshape(3, 3), R_des))
        )
        err = float(np.linalg.norm(e))
        if err < tol:
            break
        mujoco.mj_jacSite(m, d, jp, jr, sid)
        J = np.vstack((jp, jr))[:, :N_JOINTS]
        J_pinv = J.T @ np.linalg.inv(J @ J.T + 1e-6 * np.eye(6))
        null = np.eye(N_JOINTS) - J_pinv @ J
        dq = J_pinv @ e + null @ (posture_weight * (seed - q))
        q = np.clip(q + dq, Q_MIN + 0.05, Q_MAX - 0.05)
    return q, err
