"""Compiled hot path of one CBF filter step (numba): relaxed distances from warm supports and the rows of (37).

Why compiled: at M = 3 a filter step is ~130 tiny numpy and Python operations of ~1 us each, while the
arithmetic is a few thousand flops. numba (LLVM) turns the per-pair support check of the relaxed QP (23)
(common/support_kkt.py, the one implementation of its support KKT system, shared with the reference
solver common/relaxed_solver.py), the Danskin gradient, psi_0 / psi_1 of (33) and the margin Delta_j of
Remark 6 into a few loop nests called once per step. The reference path (CbfFilter.use_kernel False:
relaxed distances by common/relaxed_solver.py) gives the same numbers
(tests/control_host/cbf/test_kernel.py checks they agree to 1e-9) and solves the pairs the kernel could not.

Layout (all float64, C-contiguous; written in place, nothing allocated per call):
    allp  (P,3)        target points then occluder points, (u [px], v [px], z [m]), P = N0 + M N
    sup   (M,2,N0|N)   last frame's 0/1 supports: [:,0] of alpha (target), [:,1] of beta (occluder)
    coef  (9,12)       Jbar of eq. (21) = features @ coef, features (1/z, u_x/z, u_y/z, u_x u_y, u_x^2,
                       u_y^2, u_x, u_y, 1); columns 0-5 the u-row, 6-11 the v-row (cbf.CbfFilter._jcoef)
    prm   (13,)        cx, cy [px], delta1, delta2, h_offset [px^2], gamma [1/s], W [m/s], margin, T [s],
                       fx, fy [px], margin model (0 none, 1 heuristic, 2 bound), velocity model (0 paper, 1 est.)
    motion (P,10)      per point w_hat (3) [m/s], its error bound W_p [m/s] (ball) and the error
                       ellipsoid's shape Q11, Q22, Q33, Q12, Q13, Q23 [m^2/s^2] (margin.MOTION_COLS)
    lim   (K,6), (K,)  polyhedral speed limits: lim_rows . V <= lim (control_host/limits.py)
    sol   (M,4+N0+N)   theta_x, theta_y [px], h_tilde [px^2], alpha (N0), beta (N), how (1 warm, 2 new, 0 not)
    out   (M,OUT_COLS) h [px^2], psi_0 [px^2/s], Delta [px^2/s], |psi_1|, rhs, lhs, row (6), psi_1 (6),
                       robust term of psi_0 [px^2/s]:
                       the normalised row of (37) is row . V >= rhs, lhs = row . V_nom - rhs
"""

from __future__ import annotations

import math

import numpy as np

from common.support_kkt import NUMBA, compiled, stacked_supports
from control_host.cbf import margin as cbf_margin
from control_host.cbf.margin import DELTA, LHS, NORM, OUT_COLS, PSI0, PSI1, RHS, ROBUST, ROW, H  # noqa: F401


def _jacobians(allp, coef, prm, jac):
    """Per point p: jac[p, :12] = Jbar_p of eq. (21) = features @ coef (u-row, v-row), jac[p, 14] = |Sbar_p|_F^2
    (Sbar_p: its first three columns); columns 12-13 are left to the margin (control_host/cbf/margin.py)."""
    cx, cy = prm[0], prm[1]
    feat = np.empty(9)
    p_all = allp.shape[0]
    for p in range(p_all):  # jac[p] = (Jbar u-row (6), v-row (6), Jbar V_nom (2), |Sbar|_F^2)
        ux = allp[p, 0] - cx
        uy = allp[p, 1] - cy
        iz = 1.0 / allp[p, 2]
        feat[0] = iz
        feat[1] = ux * iz
        feat[2] = uy * iz
        feat[3] = ux * uy
        feat[4] = ux * ux
        feat[5] = uy * uy
        feat[6] = ux
        feat[7] = uy
        feat[8] = 1.0
        for c in range(12):
            acc = 0.0
            for f in range(9):
                acc += feat[f] * coef[f, c]
            jac[p, c] = acc
        fro = 0.0
        for c in range(3):
            fro += jac[p, c] * jac[p, c] + jac[p, 6 + c] * jac[p, 6 + c]
        jac[p, 14] = fro


def _rows(allp, n0, m, n, coef, prm, motion, sol, jac, out):
    """h (32), psi_0 / psi_1 (33), the robust term and the normalised row of (37) (then _margins: Delta_j,
    rhs, lhs at a twist).

    motion (P,10): per point (w_hat (3) [m/s], W_p [m/s], Q (6) [m^2/s^2]) -- the paper's model passes
    w_hat = 0, W_p = W, Q = 0.
    prm[12] (velocity model): 0 the paper's psi_0 = gamma h - W sqrt(N0 + Nj) |dF/deta S_j| (33a);
    1 estimated: psi_0 = gamma h - dF/deta S_j w_hat - sum_p (|g_p| W_p + sqrt(g_p Q_p g_p^T)),
    g_p = dF/deta_p Sbar_p (per point: the support function of the ball plus the ellipsoid)."""
    h_off, gamma, w_bound = prm[4], prm[5], prm[6]
    estimated = prm[12] != 0.0
    _jacobians(allp, coef, prm, jac)
    w_robust = 2.0 * w_bound * math.sqrt(n0 + n)
    g = np.empty(6)
    for k in range(m):
        lo = n0 + k * n
        thx, thy = sol[k, 0], sol[k, 1]
        psi = np.zeros(6)
        q = 0.0
        known = 0.0
        rob = 0.0
        for j in range(n0 + n):  # Danskin weights: alpha on the target, -beta on the occluder's points
            if j < n0:
                p, wt = j, sol[k, 3 + j]
            else:
                p, wt = lo + j - n0, -sol[k, 3 + j]
            if wt == 0.0:
                continue
            for c in range(6):  # g = theta^T Jbar_p
                g[c] = thx * jac[p, c] + thy * jac[p, 6 + c]
                psi[c] += wt * g[c]
            gs2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
            q += wt * wt * gs2
            if estimated:  # theta^T Sbar_p = g[:3]
                known += wt * (g[0] * motion[p, 0] + g[1] * motion[p, 1] + g[2] * motion[p, 2])
                gq = (
                    g[0] * g[0] * motion[p, 4]
                    + g[1] * g[1] * motion[p, 5]
                    + g[2] * g[2] * motion[p, 6]
                    + 2.0
                    * (g[0] * g[1] * motion[p, 7] + g[0] * g[2] * motion[p, 8] + g[1] * g[2] * motion[p, 9])
                )
                rob += abs(wt) * (math.sqrt(gs2) * motion[p, 3] + math.sqrt(max(gq, 0.0)))
        h = sol[k, 2] - h_off  # (32)
        out[k, H] = h
        if estimated:
            out[k, ROBUST] = 2.0 * rob
            out[k, PSI0] = gamma * h - 2.0 * known - 2.0 * rob
        else:
            out[k, ROBUST] = w_robust * math.sqrt(q)  # |dF/deta S_j| = 2 sqrt(q)
            out[k, PSI0] = gamma * h - out[k, ROBUST]  # (33a)
        nrm2 = 0.0
        for c in range(6):
            psi[c] *= 2.0  # (33b)
            out[k, PSI1 + c] = psi[c]
            nrm2 += psi[c] * psi[c]
        nrm = math.sqrt(nrm2)
        sc = nrm if nrm > 1e-12 else 1.0
        for c in range(6):
            out[k, ROW + c] = psi[c] / sc
        out[k, NORM] = nrm


def _valid(allp, v_nom, max_twist):
    """Every number finite, every depth > 0, sum |V_nom| <= max_twist (what CbfFilter.filter checks)."""
    total = 0.0
    for c in range(v_nom.shape[0]):
        total += abs(v_nom[c])
    if not (total <= max_twist):  # also False for NaN
        return False
    for p in range(allp.shape[0]):
        if not (math.isfinite(allp[p, 0]) and math.isfinite(allp[p, 1]) and allp[p, 2] > 0.0):
            return False
        if not math.isfinite(allp[p, 2]):
            return False
    return True


def _in_limits(v, lim_rows, lim, tol):
    """lim_rows . v <= lim + tol for every limit row (the polyhedral speed limits, control_host/limits.py)."""
    for r in range(lim_rows.shape[0]):
        acc = 0.0
        for c in range(6):
            acc += lim_rows[r, c] * v[c]
        if acc > lim[r] + tol:
            return False
    return True


def _screen(m, v_nom, out, lim_rows, lim, closed_form, feas_tol, vout):
    """The cases of (37) that need no QP. Returns (status, k):
    0: V_nom keeps every row and limit (vout = V_nom, exact); 1: only row k is violated and its projection
    keeps the others and the limits (vout = that projection: (37)'s KKT point with one active row);
    2: a QP is needed; -1: a non-finite row (degenerate geometry)."""
    total = 0.0
    k = 0
    n_viol = 0
    for j in range(m):
        total += out[j, LHS]
        if out[j, LHS] < out[k, LHS]:
            k = j
        if out[j, LHS] < -feas_tol:
            n_viol += 1
    if not math.isfinite(total):
        return -1, k
    if not _in_limits(v_nom, lim_rows, lim, 0.0):
        return 2, k
    if n_viol == 0:
        for c in range(6):
            vout[c] = v_nom[c]
        return 0, k
    if not closed_form or n_viol != 1 or out[k, NORM] <= 1e-12:
        return 2, k
    lhs_min = out[k, LHS]
    for c in range(6):
        vout[c] = v_nom[c] - lhs_min * out[k, ROW + c]
    if not _in_limits(vout, lim_rows, lim, 0.0):
        return 2, k
    for j in range(m):
        acc = -out[j, RHS]
        for c in range(6):
            acc += out[j, ROW + c] * vout[c]
        if acc < -feas_tol:
            return 2, k
    return 1, k


_in_limits = compiled(_in_limits)
_jacobians = compiled(_jacobians)
_rows = compiled(_rows)
_valid = compiled(_valid)
_screen = compiled(_screen)

AVAILABLE = NUMBA
_warm = False


def warm_up() -> None:
    """Compile (or load from numba's on-disk cache) every kernel now, on a tiny frame, so that a service's
    first real filter step does not pay ~0.3 s (cache) to ~3 s (first compile after a change)."""
    global _warm
    if _warm or not AVAILABLE:
        return
    allp = np.array([[0.0, 0.0, 1.0], [10.0, 0.0, 1.0], [100.0, 0.0, 1.0], [110.0, 0.0, 1.0]])
    sup = np.ones((1, 2, 2))
    v = np.zeros(6)
    coef = np.zeros((9, 12))
    prm = np.array([0.0, 0.0, 0.1, 0.1, 400.2, 5.0, 0.0, 0.0, 1.0 / 30.0, 900.0, 900.0, 2.0, 0.0])
    motion = np.zeros((4, cbf_margin.MOTION_COLS))
    lim_rows, lim = np.zeros((1, 6)), np.ones(1)
    sol, jac, out, vout = np.empty((1, 8)), np.empty((4, 15)), np.empty((1, OUT_COLS)), np.empty(6)
    pt = np.empty((4, cbf_margin.PT_COLS))
    flags = np.array([1e3, 1.0, 1e-9, 1.0])
    stacked_supports(allp, 2, 1, 2, sup, True, 0.1, 0.1, sol)
    _valid(allp, v, flags[0])
    _rows(allp, 2, 1, 2, coef, prm, motion, sol, jac, out)
    cbf_margin.margins(allp, 2, 1, 2, v, prm, motion, sol, jac, out, pt)
    cbf_margin.margin_slopes(
        allp, 2, 1, 2, v, prm, motion, sol, jac, out, pt, np.zeros(1), 1e-5, v.copy(), np.empty((1, 6))
    )
    _screen(1, v, out, lim_rows, lim, True, 1e-9, vout)
    _warm = True


def pair_solve(allp, n0, m, n, sup, sol) -> bool:
    """Relaxed distance (23) of every pair (delta1 = delta2 = 0.1) by the support check / search; True if
    all solved (for tests of the margin on the kernel's layout)."""
    return stacked_supports(allp, n0, m, n, sup, True, 0.1, 0.1, sol) == 0


rows = _rows
supports = stacked_supports  # the relaxed distances: common/support_kkt.py, the one support KKT system
margins = cbf_margin.margins
in_limits = _in_limits
screen = _screen
