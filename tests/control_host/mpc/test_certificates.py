"""Certificates of the dual distance (18) used by the MPC's SQP: exact optimal ones equal the polygon
distance; the cheap ones for far pairs (kept nu) stay valid lower bounds inside the unit ball."""

from __future__ import annotations

import numpy as np

from control_host.mpc.certificates import exact_certificates
from control_host.mpc.sqp import SCREEN_MARGIN_PX, GaussNewtonSqp


def _square(c, h, rot):
    a = rot + np.array([0.25, 0.75, 1.25, 1.75]) * np.pi
    return np.column_stack((c[0] + h * np.sqrt(2) * np.cos(a), c[1] + h * np.sqrt(2) * np.sin(a)))


def _distance(a, b) -> float:
    """Brute force: minimum over vertex-edge pairs of both polygons (separated convex polygons)."""

    def seg(p, q, x):
        d = q - p
        t = np.clip(np.dot(x - p, d) / np.dot(d, d), 0.0, 1.0)
        return float(np.linalg.norm(p + t * d - x))

    best = np.inf
    for P, Q in ((a, b), (b, a)):
        for i in range(len(P)):
            for x in Q:
                best = min(best, seg(P[i], P[(i + 1) % len(P)], x))
    return best


def _pairs(rng, S):
    gam, lam = [], []
    for _ in range(S):
        c = rng.uniform(-200, 200, 2)
        gam.append(_square(c, 40.0, rng.uniform(0, np.pi)))
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        lam.append(_square(c + direction * rng.uniform(130, 220), 30.0, rng.uniform(0, np.pi)))
    return np.array(gam), np.array(lam)


def test_exact_certificates_give_the_polygon_distance_and_satisfy_eq_20():
    rng = np.random.default_rng(3)
    gam, lam = _pairs(rng, 40)
    nu, xi, zeta, delta = exact_certificates(gam, lam, 20.0)
    for s in range(40):
        assert abs(-xi[s] - zeta[s] - _distance(gam[s], lam[s])) < 1e-9
    assert np.all(np.abs(np.linalg.norm(nu, axis=1) - 1.0) < 1e-12)
    assert np.all(-xi - zeta >= 20.0 - delta - 1e-12) and np.all((delta >= 0) & (delta <= 20.0))


def test_kept_certificates_of_far_pairs_stay_in_the_ball_and_below_the_distance():
    rng = np.random.default_rng(4)
    gam, lam = _pairs(rng, 40)
    nu_exact = exact_certificates(gam, lam, 20.0)[0]
    # a previous QP step left nu slightly off the unit circle and rotated
    rot = rng.uniform(-0.05, 0.05, 40)
    c, s_ = np.cos(rot), np.sin(rot)
    nu_old = np.column_stack(
        (c * nu_exact[:, 0] - s_ * nu_exact[:, 1], s_ * nu_exact[:, 0] + c * nu_exact[:, 1])
    )
    nu_old *= rng.uniform(0.98, 1.02, 40)[:, None]
    sqp = GaussNewtonSqp.__new__(GaussNewtonSqp)
    sqp.d_min = 20.0
    out = sqp._certify(gam, lam, nu_old, full=False)
    assert np.all(np.linalg.norm(out[:, :2], axis=1) <= 1.0 + 1e-12)  # (19e)
    bound = -out[:, 2] - out[:, 3]
    for s in range(40):
        d = _distance(gam[s], lam[s])
        assert bound[s] <= d + 1e-9  # weak duality: a lower bound of the distance
        if bound[s] < 20.0 + SCREEN_MARGIN_PX:
            assert abs(bound[s] - d) < 1e-9  # near pairs get the exact certificate
    assert np.all(bound >= 20.0 - out[:, 4] - 1e-9)  # (20)
