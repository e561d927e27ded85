"""A kinematic closed loop for the MPC: exact rigid-body camera motion and moving tags (model (5)/(22)).

The camera frame moves with the commanded twist V (camera frame) integrated exactly per sub-step
(translation in the world, rotation by the exponential map); tags move with constant world velocities.
Observations are the exact projections, depths and point velocities w = R_wc^T v_world (camera frame),
i.e. what a perfect estimator would give. Used by tests/control_host/mpc/test_solver.py and to record the benchmark states
(control_host/mpc/data/mpc_states_M*.npz, see control_host/mpc/bench.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.camera import CameraIntrinsics


def _rodrigues(phi: np.ndarray) -> np.ndarray:
    """exp([phi]x) (3,3) for a rotation vector phi [rad]."""
    th = float(np.linalg.norm(phi))
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


def square_tag(center, size: float = 0.1) -> np.ndarray:
    """Corners (4,3) of a square tag facing the initial camera (normal -z), TL TR BR BL [m]."""
    c = np.asarray(center, dtype=float)
    h = size / 2.0
    return c + np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])


@dataclass
class KinematicWorld:
    """World = the camera's initial frame. ``tags``: id -> corners (4,3) [m]; ``velocities``: id -> (3,) [m/s]."""

    tags: dict
    velocities: dict
    intr: CameraIntrinsics = field(default_factory=CameraIntrinsics)
    R_wc: np.ndarray = field(default_factory=lambda: np.eye(3))
    p_wc: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t: float = 0.0

    def step(self, V: np.ndarray, dt: float) -> None:
        """Apply the camera twist V (6,) [m/s, rad/s] (camera frame) for dt [s]; tags drift."""
        V = np.asarray(V, dtype=float)
        self.p_wc = self.p_wc + self.R_wc @ V[:3] * dt
        self.R_wc = self.R_wc @ _rodrigues(V[3:] * dt)
        for k, v in self.velocities.items():
            self.tags[k] = self.tags[k] + np.asarray(v) * dt
        self.t += dt

    def observe(self, tag_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(eta_bar (4,3) = (u, v, z) [px, px, m], w (4,3) camera-frame point velocity [m/s])."""
        P = (self.tags[tag_id] - self.p_wc) @ self.R_wc  # rows: R_wc^T (P_w - p)
        uv = self.intr.project_unchecked(P)
        w = np.tile(self.R_wc.T @ np.asarray(self.velocities.get(tag_id, np.zeros(3))), (4, 1))
        return np.column_stack((uv, P[:, 2])), w


def closed_loop(
    mpc,
    world: KinematicWorld,
    desired: np.ndarray,
    steps: int,
    occluder_ids=(),
    substeps: int = 10,
    record: bool = False,
):
    """Run MPC (every dt) + the kinematic world for ``steps`` MPC periods. Returns (results, states)
    where states (if ``record``) is a list of (target, target_w, {id: (eta, w)}) the MPC saw."""
    dt = mpc.params.dt
    results, states = [], []
    for _ in range(steps):
        tgt, tw = world.observe(0)
        occ = {k: world.observe(k) for k in occluder_ids}
        if record:
            states.append((tgt.copy(), tw.copy(), {k: (e.copy(), w.copy()) for k, (e, w) in occ.items()}))
        res = mpc.solve(tgt, tw, occ, desired)
        results.append(res)
        for _ in range(substeps):
            world.step(res.v0, dt / substeps)
    return results, states
