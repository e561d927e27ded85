"""Which simple rows enter the SQP's QP (control_host/mpc/sqp.py): FOV rows (19i) and twist bounds (19h).

Why: quadprog's cost per active-set step is O(n m) in the number m of rows, and ~60 % of the rows are
FOV rows and twist bounds far from active. FOV rows farther than ``FOV_SCREEN_PX`` from their bound and
twist bounds farther than ``V_SCREEN_FRAC`` of their range are left out. Not a different QP: if the
step of the reduced QP violates a left-out row (``satisfies``), the full QP is solved instead (a
solution of a relaxation that satisfies all constraints is the solution of the full QP).
"""

from __future__ import annotations

import numpy as np

FOV_SCREEN_PX = 50.0  # a FOV row enters the QP when its margin is below this [px]
V_SCREEN_FRAC = 0.25  # a twist bound enters the QP when the margin is below this fraction of its range


def eye_rows(n: int, mask: np.ndarray) -> np.ndarray:
    """Rows of the n x n identity selected by a boolean mask."""
    out = np.zeros((int(np.count_nonzero(mask)), n))
    out[np.arange(out.shape[0]), np.flatnonzero(mask)] = 1.0
    return out


def screen_rows(gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi, n_fov: int, n_twist: int):
    """Masks (lower rows, upper rows, lower bounds, upper bounds) of the reduced QP.

    ``gs`` rows at the iterate with bounds ``lbg``/``ubg`` (the first ``n_fov`` are FOV rows [px]),
    ``lo``/``hi`` which of their sides are finite; ``xv`` the QP variables with bounds ``lbx``/``ubx``
    (the first ``n_twist`` are the twists [m/s, rad/s]), ``blo``/``bhi`` which bounds are finite."""
    k_lo, k_hi = lo.copy(), hi.copy()
    k_lo[:n_fov] &= (gs[:n_fov] - lbg[:n_fov]) < FOV_SCREEN_PX
    k_hi[:n_fov] &= (ubg[:n_fov] - gs[:n_fov]) < FOV_SCREEN_PX
    rng = np.where(blo & bhi, ubx - lbx, np.inf)
    k_blo, k_bhi = blo.copy(), bhi.copy()
    k_blo[:n_twist] &= (xv[:n_twist] - lbx[:n_twist]) < V_SCREEN_FRAC * rng[:n_twist]
    k_bhi[:n_twist] &= (ubx[:n_twist] - xv[:n_twist]) < V_SCREEN_FRAC * rng[:n_twist]
    return (k_lo, k_hi, k_blo, k_bhi)


def satisfies(d, Jg, gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi, tol=1e-9) -> bool:
    """Does the step d satisfy every linearised row (gs + Jg d) and bound (xv + d) of the full QP?"""
    lin = gs + Jg @ d
    xn = xv + d
    return bool(
        np.all(lin[lo] >= lbg[lo] - tol)
        and np.all(lin[hi] <= ubg[hi] + tol)
        and np.all(xn[blo] >= lbx[blo] - tol)
        and np.all(xn[bhi] <= ubx[bhi] + tol)
    )
