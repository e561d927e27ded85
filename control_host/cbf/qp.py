"""The CBF-QP (37): an OSQP problem per constraint count (set up once, then update() + warm start), the exact
quadprog solves, and the prioritised relaxation of incompatible rows."""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

from control_host.cbf import kernel as cbf_kernel
from control_host.cbf.params import CbfParams

MAX_ABS_TWIST = 1.0e3  # a nominal twist beyond this is garbage, not a command [m/s, rad/s]
CERT_TOL = 1e-7  # a row counts as certified at the applied twist if it holds to this [velocity units]


class _Qp:
    """OSQP problem min ||V - V_nom||^2 s.t. rows V >= rhs and lim_rows V <= lim, one per row count."""

    def __init__(self, n_cons: int, lim_rows: np.ndarray, lim: np.ndarray, params: CbfParams):
        self.n_cons = n_cons
        A = sp.csc_matrix(np.vstack((np.ones((n_cons, 6)), lim_rows)))  # the limit rows are constant
        self._pos = np.zeros((n_cons, 6), dtype=int)  # position of every CBF row entry in A.data (CSC)
        for col in range(6):
            for k in range(A.indptr[col], A.indptr[col + 1]):
                if A.indices[k] < n_cons:
                    self._pos[A.indices[k], col] = k
        self.Ax = A.data.copy()
        self.l = np.full(A.shape[0], -np.inf)
        self.u = np.full(A.shape[0], np.inf)
        self.u[n_cons:] = lim
        self.solver = osqp.OSQP()
        self.solver.setup(
            sp.diags(np.full(6, 2.0), format="csc"),
            np.zeros(6),
            A,
            self.l,
            self.u,
            verbose=False,
            eps_abs=params.eps,
            eps_rel=params.eps,
            polishing=True,
            warm_starting=True,
            max_iter=4000,
            polish_refine_iter=5,
        )

    def solve(self, rows: np.ndarray, rhs: np.ndarray, v_nom: np.ndarray, v_warm: np.ndarray):
        self.Ax[self._pos] = rows
        self.l[: self.n_cons] = rhs
        self.solver.update(q=-2.0 * v_nom, l=self.l, Ax=self.Ax)  # u is constant
        self.solver.warm_start(x=v_warm)
        return self.solver.solve(raise_error=False)


def _twist_reach(p: CbfParams) -> float:
    """An upper bound on |V| within the robot limits and v_max [m/s, rad/s] (MAX_ABS_TWIST if unbounded)."""
    parts = []
    for radius, box in (
        (p.linear_max, p.v_max[:3] if p.v_max else None),
        (p.angular_max, p.v_max[3:] if p.v_max else None),
    ):
        b = (
            [MAX_ABS_TWIST]
            + ([radius] if radius is not None else [])
            + ([float(np.linalg.norm(box))] if box else [])
        )
        parts.append(min(b))
    return float(np.hypot(*parts))


class QpSolve:
    """Mixin of CbfFilter: needs self.params, self._lim_rows, self._lim, self._twist_reach, self._v_prev and
    self._qp(n)."""

    def _solve_qp(self, out, v_nom, flags):
        """(37) with the normalised rows of out: OSQP, quadprog if OSQP does not certify it; if the rows
        are incompatible, the prioritised relaxation. Returns (v, infeasible, relaxed row indices)."""
        K = cbf_kernel
        rows_n = np.ascontiguousarray(out[:, K.ROW : K.ROW + 6])
        rhs_n = np.ascontiguousarray(out[:, K.RHS])
        res = self._qp(rows_n.shape[0]).solve(rows_n, rhs_n, v_nom, self._v_prev)
        if res.info.status_val in (1, 2):  # solved / solved inaccurate
            v = np.asarray(res.x[:6], dtype=float)
            if float((rows_n @ v - rhs_n).min()) >= -CERT_TOL * 0.1 and K.in_limits(
                v, self._lim_rows, self._lim, 1e-12
            ):
                return v, False, []
        v = self._exact_qp(rows_n, rhs_n, v_nom)  # OSQP unsure (or infeasible): settle it exactly
        if v is not None:
            flags.append("qp_fallback")
            return v, False, []
        return self._prioritised(out, rows_n, rhs_n, v_nom)

    def _prioritised(self, out, rows_n, rhs_n, v_nom):
        """Incompatible rows: rank them by urgency -- time to h = 0 at V_nom (h / -hdot, hdot the worst
        case at V_nom; 0 for rows already at h <= 0), then h -- and keep greedily every row that is
        compatible (with the limits) with the more urgent rows kept; relax the others by the minimum
        squared amount. Returns (v, infeasible (no row kept), relaxed row indices)."""
        K = cbf_kernel
        m = rows_n.shape[0]
        h = out[:, K.H]
        rate = out[:, K.PSI0] - self.params.gamma * h + out[:, K.PSI1 : K.PSI1 + 6] @ v_nom
        tau = np.where(h <= 0.0, 0.0, np.where(rate < 0.0, h / np.maximum(-rate, 1e-12), np.inf))
        hard: list[int] = []
        for r in np.lexsort((h, tau)).tolist():  # most urgent first
            trial = sorted(hard + [r])
            if self._exact_qp(rows_n[trial], rhs_n[trial], v_nom) is not None:
                hard = trial
        soft = [r for r in range(m) if r not in hard]
        v = self._min_violation(rows_n, rhs_n, v_nom, np.array(hard, dtype=int), np.array(soft, dtype=int))
        return v, not hard, soft

    def _min_violation(self, rows, rhs, v_nom, hard, soft) -> np.ndarray | None:
        """min |V - V_nom|^2 + rho |s|^2 s.t. rows[hard] V >= rhs, rows[soft] V + s >= rhs, s >= 0, limits.

        Solved exactly by quadprog (dense Goldfarb-Idnani); None if the hard rows and limits conflict."""
        import quadprog

        ms = len(soft)
        # a relaxed row asking for more than any twist within the limits can give (|row| = 1, so row . V <=
        # |V|) pulls V the same way with a target at that reach; a larger one only breaks quadprog's
        # conditioning (theta ~ 0: psi_1 ~ 0, the normalised rhs ~ 1e14) and would lose the step
        rhs = rhs.copy()
        rhs[soft] = np.minimum(rhs[soft], self._twist_reach + 1.0)
        G = np.diag(np.r_[np.full(6, 2.0), np.full(ms, 2.0 * self.params.slack_penalty)])
        a = np.r_[2.0 * v_nom, np.zeros(ms)]
        cons = [np.hstack((rows[soft], np.eye(ms))), np.hstack((np.zeros((ms, 6)), np.eye(ms)))]
        b = [rhs[soft], np.zeros(ms)]
        if len(hard):
            cons.append(np.hstack((rows[hard], np.zeros((len(hard), ms)))))
            b.append(rhs[hard])
        if self._lim_rows.shape[0]:
            cons.append(np.hstack((-self._lim_rows, np.zeros((self._lim_rows.shape[0], ms)))))
            b.append(-self._lim)
        try:
            x = quadprog.solve_qp(G, a, np.vstack(cons).T, np.concatenate(b))[0]
        except ValueError:
            return None
        v = np.asarray(x[:6], dtype=float)
        return v if np.all(np.isfinite(v)) else None

    def _exact_qp(self, rows, rhs, v_nom) -> np.ndarray | None:
        """(37) by quadprog (dense dual active set, exact); None if the constraints are inconsistent."""
        import quadprog

        cons, b = [rows], [rhs]
        if self._lim_rows.shape[0]:
            cons.append(-self._lim_rows)
            b.append(-self._lim)
        C = np.vstack(cons)
        if C.shape[0] == 0:
            return v_nom.copy()
        try:
            x = quadprog.solve_qp(2.0 * np.eye(6), 2.0 * v_nom, C.T, np.concatenate(b))[0]
        except ValueError:
            return None
        return x if np.all(np.isfinite(x)) else None
