"""When and how far the SQP (control_host/mpc/sqp.py) extrapolates an accepted full step.

Why: where an occluder is being passed the Gauss-Newton model (no curvature of the distance in the
rotation of nu) under-predicts the step: successive full steps point the same way and shrink by a
factor ~0.6, i.e. linear convergence over 15-30 iterations. From ``EXTRAPOLATE_FROM_ITER`` on, a full
step that ``continues`` the previous one is tried longer, at the ``step_factors`` (the SQP accepts one
only if the merit is lower and no constraint gets more violated), which follows that valley in a few
iterations. The QP, the certificates and the stopping test are unchanged, so a converged point is the
same KKT point of (19).
"""

from __future__ import annotations

import numpy as np

EXTRAPOLATE_FROM_ITER = 3  # extrapolate from this iteration on (most solves converge in 2-3 full steps),
# only along a step that continues the previous one (see continues):
EXTRAPOLATE_MIN_COS = 0.9  # it points the way of the previous full step (cosine) ...
EXTRAPOLATE_MIN_RATIO = 0.3  # ... and is not much shorter than it (fast convergence: nothing to gain)
QUAD_T_MAX = 8.0  # longest extrapolated step, to the merit parabola's minimiser [multiples of the QP step]
QUAD_T_MIN = 1.25  # shorter minimisers are not tried (one polish + merit each)


def step_factors(phi0: float, phi1: float, slope: float) -> tuple[float, ...]:
    """Step lengths to try beyond an accepted full step: the minimiser t* of the parabola through the
    merit at t = 0 (value phi0, slope = grad . d) and t = 1 (phi1), and 2 t*; none if t* is close to 1.
    Why not fixed 2x, 4x: measured, t* reaches the valley's minimum in one try (M = 3 states 102 / 188:
    19 -> 17 / 12 -> 10 iterations to convergence)."""
    curv = 2.0 * (phi1 - phi0 - slope)  # phi(t) ~ phi0 + slope t + curv t^2 / 2
    t_star = QUAD_T_MAX if curv <= 0.0 else min(-slope / curv, QUAD_T_MAX)
    return (t_star, 2.0 * t_star) if t_star > QUAD_T_MIN else ()


def continues(d, d_prev) -> bool:
    """Is the full step d a continuation of the previous full step (the slow, linearly converging valley
    that extrapolation follows)? Measured: without this test 9 of 10 extrapolation tries were rejected,
    each costing a certificate polish and a merit evaluation."""
    if d_prev is None:
        return False
    n0, n1 = float(np.linalg.norm(d_prev)), float(np.linalg.norm(d))
    if n0 == 0.0 or n1 == 0.0:
        return False
    return float(d @ d_prev) >= EXTRAPOLATE_MIN_COS * n0 * n1 and n1 >= EXTRAPOLATE_MIN_RATIO * n0
