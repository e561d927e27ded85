"""Dense strictly convex QP of the SQP (control_host/mpc/sqp.py), hot-started from a guessed active set.

    minimise 1/2 x^T H x - a^T x   subject to   C x >= c      (H positive definite, C (m, n))

Why: quadprog (Goldfarb-Idnani) starts every QP from the unconstrained minimiser and adds the active
rows one by one: with ~13 near (occluder, stage) pairs (~107 variables, ~50 active rows) that is
~60-90 active-set steps, ~2 ms per QP. Successive SQP iterations (and successive MPC solves, shifted
by one stage) mostly end with the same active set. So the active set of the previous QP is tried
first: one equality-constrained solve (the KKT system of those rows), accepted only if the KKT
conditions of the full QP hold -- every row satisfied, every multiplier of the guessed rows >= 0
(a few add-violated / drop-negative corrections of the guess are tried first, see solve_qp).
For a strictly convex QP those conditions are sufficient, so an accepted guess *is* the QP's unique
solution (the same x quadprog returns, to rounding). Otherwise quadprog solves the QP from scratch.

Tolerances: a row counts as satisfied if C x >= c - FEAS_TOL (1 + |c|), a multiplier as non-negative
if >= -DUAL_TOL (1 + max |y|). A guess that is too large (more rows than variables) or makes the KKT
system singular goes to quadprog directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import quadprog

FEAS_TOL = 1e-9  # relative primal tolerance of an accepted hot start
DUAL_TOL = 1e-9  # relative dual tolerance of an accepted hot start
MAX_REPAIRS = 3  # add-violated / drop-negative corrections of a guessed active set before quadprog
HOT_START = True  # False: every QP cold (quadprog), for A/B measurements


@dataclass(frozen=True)
class QpSolution:
    x: np.ndarray  # (n,) minimiser
    mult: np.ndarray  # (m,) multipliers of C x >= c (>= 0, zero for inactive rows)
    active: np.ndarray  # (k,) indices of the active rows
    hot: bool  # True: the guessed active set was optimal (no quadprog call)


def _kkt(H, a, C, c, active):
    """Solve H x - C_W^T y = a, C_W x = c_W; None if the system is singular or not finite."""
    n, k = H.shape[0], active.shape[0]
    Cw = C[active]
    K = np.zeros((n + k, n + k))
    K[:n, :n] = H
    K[:n, n:] = -Cw.T
    K[n:, :n] = Cw
    try:
        sol = np.linalg.solve(K, np.concatenate((a, c[active])))
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(sol)):
        return None
    return sol[:n], sol[n:]


def solve_qp(H: np.ndarray, a: np.ndarray, C: np.ndarray, c: np.ndarray, guess=None) -> QpSolution:
    """The QP's solution; ``guess``: indices of rows believed active (None or empty: cold quadprog).

    Hot start: the KKT system of the guessed rows is solved; while the result violates a row or has a
    negative multiplier, the violated rows are added and the negative ones dropped (at most
    MAX_REPAIRS times; each is one dense solve, ~0.2 ms at 107 variables). Only a point that meets
    the KKT conditions of the whole QP is returned from this path. Raises ValueError (quadprog's) if
    the constraints are inconsistent."""
    m = C.shape[0]
    if HOT_START and guess is not None and guess.shape[0] and m:
        work = np.asarray(guess, dtype=np.intp)
        ctol = FEAS_TOL * (1.0 + np.abs(c))
        for _ in range(MAX_REPAIRS + 1):
            if work.shape[0] > H.shape[0]:
                break
            out = _kkt(H, a, C, c, work)
            if out is None:
                break
            x, y = out
            viol = C @ x < c - ctol
            neg = y < -DUAL_TOL * (1.0 + float(np.max(np.abs(y), initial=0.0)))
            if not viol.any() and not neg.any():
                mult = np.zeros(m)
                mult[work] = np.maximum(y, 0.0)
                return QpSolution(x, mult, work, True)
            work = np.union1d(work[~neg], np.flatnonzero(viol)).astype(np.intp)
    sol = quadprog.solve_qp(H, a, C.T, c, 0)
    iact = sol[5]
    active = np.sort(iact[iact > 0] - 1).astype(np.intp)
    return QpSolution(sol[0], sol[4], active, False)


def row_keys(rows: np.ndarray, var: np.ndarray, keep, n_g: int) -> np.ndarray:
    """Identity of every QP row, stable across QPs whose variable/row selections differ: constraint
    row g_i's lower side 2i, upper side 2i+1; variable x_k's lower bound 2(n_g+k), upper 2(n_g+k)+1.
    ``keep`` = (lo, hi, blo, bhi) masks over rows / var, in the order the QP stacks them."""
    lo, hi, blo, bhi = keep
    return np.concatenate((2 * rows[lo], 2 * rows[hi] + 1, 2 * (n_g + var[blo]), 2 * (n_g + var[bhi]) + 1))


class StageShift:
    """Maps row keys of one MPC solve to the next (the plan is shifted by one stage, the last stage
    repeated, as the warm start does): key of stage n -> key of stage n-1, stage-0 keys dropped."""

    def __init__(self, g_blocks: list, x_blocks: list, n_g: int, n_x: int):
        """g_blocks / x_blocks: (N, w) index arrays of stage-major constraint rows / variables."""
        self.map = np.full(2 * (n_g + n_x), -1, dtype=np.intp)
        self.last = np.full(2 * (n_g + n_x), -1, dtype=np.intp)  # last stage -> itself (repeated)
        for blocks, off in ((g_blocks, 0), (x_blocks, n_g)):
            for blk in blocks:
                src, dst = 2 * (off + blk[1:]), 2 * (off + blk[:-1])
                for side in (0, 1):
                    self.map[src.ravel() + side] = dst.ravel() + side
                    self.last[2 * (off + blk[-1]) + side] = 2 * (off + blk[-1]) + side

    def __call__(self, keys: np.ndarray) -> np.ndarray:
        moved = self.map[keys]
        kept = self.last[keys]
        return np.concatenate((moved[moved >= 0], kept[kept >= 0]))
