"""The CBF-QP (37) as an OSQP problem per constraint count: set up once, then update() + warm start."""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

from control_host.cbf.params import CbfParams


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
