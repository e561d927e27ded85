"""Initial guesses for the MPC problems: the shifted previous solution (warm) or a consistent cold point.

Stage-major arrays are shifted by one MPC period (the plan computed at k starts at k+1 now), repeating
the last stage. An occluder seen for the first time gets a feasible dual point per stage from the
predicted geometry (:func:`control_host.mpc.model.dual_init`). Also the stacked Euler propagation of
all objects' points (one numpy pass for target and occluders).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.camera import CameraIntrinsics
from control_host.mpc.model import dual_init, propagate_fixed_depth_np, propagate_np
from control_host.mpc.problem import Built


@dataclass(frozen=True)
class WarmStart:
    """The last accepted MPC solution, from which the next solve starts (shifted by one stage)."""

    prob: Built  # the built problem it solved (same object: the IPOPT duals have the same layout)
    ids: tuple[int, ...]  # occluder ids, in the problem's slot order
    V: np.ndarray  # (N,6) the plan [m/s, rad/s]
    blocks: dict[int, np.ndarray]  # {occluder id: (N,5)} (nu_x, nu_y, xi, zeta, delta) per stage
    lam_x: np.ndarray  # IPOPT bound multipliers (zeros after an SQP solve)
    lam_g: np.ndarray  # IPOPT constraint multipliers (zeros after an SQP solve)
    ball: dict[int, np.ndarray] = field(default_factory=dict)  # {id: (N,)} SQP multipliers of ||nu||^2 <= 1
    active: np.ndarray | None = None  # the last QP's active row keys (hot start of the next first QP)

    def same_layout(self, prob: Built, ids) -> bool:
        """Is the next problem the one this solution solved, with the occluders in the same slots?"""
        return self.prob is prob and self.ids == tuple(ids)


def shift(a: np.ndarray) -> np.ndarray:
    """Shift a stage-major array by one stage, repeating the last stage."""
    return np.concatenate((a[1:], a[-1:]), axis=0)


def propagate_objects(objs: list, V_seq: np.ndarray, dt: float, intr: CameraIntrinsics) -> list:
    """Euler (11) of every object's points at once: objs = [(eta_c (Nj,3), w (Nj,3)), ...] centred ->
    list of (N+1,Nj,3) centred (ux, uy, z)."""
    e = np.concatenate([o[0] for o in objs])
    w = np.concatenate([o[1] for o in objs])
    out = propagate_np(e, w, V_seq, dt, intr)
    cuts = np.cumsum([0] + [o[0].shape[0] for o in objs])
    return [out[:, cuts[k] : cuts[k + 1]] for k in range(len(objs))]


def predict_occluders(objs: list, preds: list, V: np.ndarray, dt: float, intr: CameraIntrinsics) -> list:
    """Occluder points (N+1,Nj,2) centred [px] under the plan V, with the problem's own model (the depths
    held at the fixed z(n|k) of ``preds``); objs[0] / preds[0] are the target's and are skipped."""
    N = V.shape[0]
    uv = np.concatenate([o[0][:, :2] for o in objs[1:]])
    w = np.concatenate([o[1] for o in objs[1:]])
    z = np.concatenate([pr[:N, :, 2] for pr in preds[1:]], axis=1)
    out = propagate_fixed_depth_np(uv, w, z, V, dt, intr)
    cuts = np.cumsum([0] + [o[0].shape[0] for o in objs[1:]])
    return [out[:, cuts[k] : cuts[k + 1]] for k in range(len(objs) - 1)]


def ball_guess(prev: WarmStart | None, ids: list, N: int) -> np.ndarray:
    """(M,N) shifted multipliers of ||nu||^2 <= 1 from the previous SQP solve (zero for new occluders)."""
    out = np.zeros((len(ids), N))
    balls = prev.ball if prev is not None else {}
    for j, k in enumerate(ids):
        if k in balls:
            out[j] = shift(balls[k])
    return out


def initial_guess(
    prob: Built, ids: list, prev: WarmStart | None, geo: list, V_seq: np.ndarray | None, d_min: float
):
    """(x0, lam_x0, lam_g0). ``prev``: the previous accepted solution (None = cold); ``geo``: per object
    the predicted centred points (N+1,Nj,3) matching the primal guess (V_seq, or V = 0 when None)."""
    N = prob.idx_V.shape[0]
    nx = prob.lbx.shape[0]
    x0, lam_x0, lam_g0 = np.zeros(nx), np.zeros(nx), np.zeros(prob.lbg.shape[0])
    x0[prob.idx_V] = V_seq if V_seq is not None else 0.0
    for j, oid in enumerate(ids):
        if prev is not None and oid in prev.blocks:
            x0[prob.idx_occ[j]] = shift(prev.blocks[oid])
            continue
        for n in range(N):
            nu, xi, zeta = dual_init(geo[0][n + 1, :, :2], geo[j + 1][n + 1, :, :2])
            delta = float(np.clip(d_min - (-xi - zeta) + 1e-2, 1e-2, d_min - 1e-2))
            x0[prob.idx_occ[j, n]] = (nu[0], nu[1], xi + 1e-3, zeta + 1e-3, delta)
    if prob.idx_states is not None:  # reference: consistent states, lambda and mu
        for o, idx in enumerate(prob.idx_states):
            x0[idx] = geo[o][:, :, :2]
        for j in range(len(ids)):
            for n in range(N):
                nu = x0[prob.idx_occ[j, n, :2]]
                xi, zeta = x0[prob.idx_occ[j, n, 2]], x0[prob.idx_occ[j, n, 3]]
                x0[prob.idx_lam[j][n]] = geo[0][n + 1, :, :2] @ nu + xi
                x0[prob.idx_mu[j][n]] = -geo[j + 1][n + 1, :, :2] @ nu + zeta
    if prev is not None and prev.same_layout(prob, ids):  # IPOPT duals, same layout
        lx, lg = prev.lam_x, prev.lam_g
        lam_x0[prob.idx_V] = shift(lx[prob.idx_V])
        for j in range(len(ids)):
            lam_x0[prob.idx_occ[j]] = shift(lx[prob.idx_occ[j]])
        for blk in prob.idx_g_stage:
            lam_g0[blk] = shift(lg[blk])
    return x0, lam_x0, lam_g0
