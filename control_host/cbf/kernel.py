"""Compiled hot path of one CBF filter step (numba): relaxed distances from warm supports and the rows of (37).

Why compiled: at M = 3 a filter step is ~130 tiny numpy and Python operations of ~1 us each, while the
arithmetic is a few thousand flops. numba (LLVM) turns the per-pair support check of the relaxed QP (23),
the Danskin gradient, psi_0 / psi_1 of (33) and the margin Delta_j of Remark 6 into one loop nest called
once per step. The plain-numpy path in control_host/cbf/filter.py computes the same numbers (tests/control_host/cbf/test_filter.py
checks they agree to 1e-9) and remains the one used when numba is missing or a support moved.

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

from common.relaxed_distance import KKT_TOL  # the plain path's acceptance of the support formulas
from control_host.cbf import margin as cbf_margin
from control_host.cbf.margin import DELTA, LHS, NORM, OUT_COLS, PSI0, PSI1, RHS, ROBUST, ROW, H  # noqa: F401

try:  # numba is a declared dependency; the numpy path stays usable without it (and is the reference)
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba cannot be installed
    njit = None

SEARCH_MAX_POINTS = 5  # exhaustive support search up to this many points per set (31 x 31 systems)


def _pair(allp, n0, lo, n, sa, sb, d1, d2, sol, k):
    """Support system of pair k for supports sa (N0,), sb (N,) (0/1): centroids c_S, c_T,
    A = I + Sigma_S / d1 + Sigma_T / d2, theta = A^-1 (c_S - c_T), the weight formulas
    alpha_i = 1/|S| - (eta_0^i - c_S).theta / d1, beta_l = 1/|T| + (eta_j^l - c_T).theta / d2, written to
    sol[k]; returns whether they satisfy the KKT conditions of (23) exactly (then sol[k] is its unique
    solution). Same formulas as control_host.cbf.support.check_supports_stacked."""
    i1, i2 = 1.0 / d1, 1.0 / d2
    ns = nt = 0.0
    sx = sy = tx = ty = 0.0
    for i in range(n0):
        if sa[i] > 0.0:
            ns += 1.0
            sx += allp[i, 0]
            sy += allp[i, 1]
    for l in range(n):
        if sb[l] > 0.0:
            nt += 1.0
            tx += allp[lo + l, 0]
            ty += allp[lo + l, 1]
    if ns == 0.0 or nt == 0.0:
        return False
    sx /= ns
    sy /= ns
    tx /= nt
    ty /= nt
    axx = ayy = 1.0
    axy = 0.0
    for i in range(n0):
        if sa[i] > 0.0:
            rx, ry = allp[i, 0] - sx, allp[i, 1] - sy
            axx += rx * rx * i1
            axy += rx * ry * i1
            ayy += ry * ry * i1
    for l in range(n):
        if sb[l] > 0.0:
            rx, ry = allp[lo + l, 0] - tx, allp[lo + l, 1] - ty
            axx += rx * rx * i2
            axy += rx * ry * i2
            ayy += ry * ry * i2
    bx, by = sx - tx, sy - ty
    det = axx * ayy - axy * axy
    thx = (ayy * bx - axy * by) / det
    thy = (axx * by - axy * bx) / det
    a0, b0 = 1.0 / ns, 1.0 / nt
    for i in range(n0):  # early exit: most candidate supports of the exhaustive search fail here
        f = a0 - ((allp[i, 0] - sx) * thx + (allp[i, 1] - sy) * thy) * i1
        if sa[i] > 0.0:
            if not f >= -KKT_TOL:
                return False
            sol[k, 3 + i] = f if f > 0.0 else 0.0
        else:
            if not f <= KKT_TOL:
                return False
            sol[k, 3 + i] = 0.0
    for l in range(n):
        f = b0 + ((allp[lo + l, 0] - tx) * thx + (allp[lo + l, 1] - ty) * thy) * i2
        if sb[l] > 0.0:
            if not f >= -KKT_TOL:
                return False
            sol[k, 3 + n0 + l] = f if f > 0.0 else 0.0
        else:
            if not f <= KKT_TOL:
                return False
            sol[k, 3 + n0 + l] = 0.0
    sol[k, 0] = thx
    sol[k, 1] = thy
    sol[k, 2] = bx * thx + by * thy + d1 / ns + d2 / nt  # dual identity, exact at the support solution
    return True


def _search(allp, n0, lo, n, sa, sb, d1, d2, sol, k):
    """Exhaustive support search for pair k: every nonempty (S, T) until one passes the KKT check
    (the QP (23) is strictly convex, so the supports passing it give its unique solution). Cost
    (2^N0 - 1)(2^N - 1) support systems at most (225 for two tags); sa, sb hold the winner."""
    for ms in range(1, 1 << n0):
        for i in range(n0):
            sa[i] = 1.0 if (ms >> i) & 1 else 0.0
        for mt in range(1, 1 << n):
            for l in range(n):
                sb[l] = 1.0 if (mt >> l) & 1 else 0.0
            if _pair(allp, n0, lo, n, sa, sb, d1, d2, sol, k):
                return True
    return False


def _supports(allp, n0, m, n, sup, have, d1, d2, sol):
    """Relaxed distance (23) of every pair: last frame's supports (have) checked exactly, else (or if they
    moved) the exhaustive search when N0, N <= SEARCH_MAX_POINTS. sol[k, -1] = 1 (warm supports held),
    2 (new supports in sup[k]) or 0 (not solved: the caller re-solves). Returns the count of 0s."""
    bad = 0
    for k in range(m):
        lo = n0 + k * n
        if have and _pair(allp, n0, lo, n, sup[k, 0], sup[k, 1], d1, d2, sol, k):
            sol[k, 3 + n0 + n] = 1.0
        elif (
            n0 <= SEARCH_MAX_POINTS
            and n <= SEARCH_MAX_POINTS
            and _search(allp, n0, lo, n, sup[k, 0], sup[k, 1], d1, d2, sol, k)
        ):
            sol[k, 3 + n0 + n] = 2.0
        else:
            sol[k, 3 + n0 + n] = 0.0
            bad += 1
    return bad


def _rows(allp, n0, m, n, coef, prm, motion, sol, jac, out):
    """h (32), psi_0 / psi_1 (33), the robust term and the normalised row of (37) (then _margins: Delta_j,
    rhs, lhs at a twist).

    motion (P,10): per point (w_hat (3) [m/s], W_p [m/s], Q (6) [m^2/s^2]) -- the paper's model passes
    w_hat = 0, W_p = W, Q = 0.
    prm[12] (velocity model): 0 the paper's psi_0 = gamma h - W sqrt(N0 + Nj) |dF/deta S_j| (33a);
    1 estimated: psi_0 = gamma h - dF/deta S_j w_hat - sum_p (|g_p| W_p + sqrt(g_p Q_p g_p^T)),
    g_p = dF/deta_p Sbar_p (per point: the support function of the ball plus the ellipsoid)."""
    cx, cy, h_off, gamma, w_bound = prm[0], prm[1], prm[4], prm[5], prm[6]
    estimated = prm[12] != 0.0
    p_all = allp.shape[0]
    feat = np.empty(9)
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


def _pair_solve(allp, n0, m, n, sup, sol):
    """Relaxed distance (23) of every pair by the support check / exhaustive search; True if all solved."""
    return _supports(allp, n0, m, n, sup, True, 0.1, 0.1, sol) == 0


def _compile(fn):
    """njit with numba's on-disk cache; without it where no cache directory is writable (a read-only
    install without NUMBA_CACHE_DIR): then each process compiles once, ~3 s, in warm_up()).
    numba's cache does not notice a change of a callee in another file: compiled functions here call
    only functions of this file (the margins live wholly in control_host/cbf/margin.py)."""
    try:
        return njit(cache=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return njit(fn)


if njit is not None:
    _in_limits = _compile(_in_limits)
    _pair = _compile(_pair)
    _search = _compile(_search)
    _supports = _compile(_supports)
    _rows = _compile(_rows)
    _valid = _compile(_valid)
    _screen = _compile(_screen)
    _pair_solve = _compile(_pair_solve)

AVAILABLE = njit is not None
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
    _supports(allp, 2, 1, 2, sup, True, 0.1, 0.1, sol)
    _valid(allp, v, flags[0])
    _rows(allp, 2, 1, 2, coef, prm, motion, sol, jac, out)
    cbf_margin.margins(allp, 2, 1, 2, v, prm, motion, sol, jac, out, pt)
    _screen(1, v, out, lim_rows, lim, True, 1e-9, vout)
    _pair_solve(allp, 2, 1, 2, sup, sol)
    _warm = True


rows = _rows
supports = _supports
margins = cbf_margin.margins
in_limits = _in_limits
pair_solve = _pair_solve
screen = _screen
