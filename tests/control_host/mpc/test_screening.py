"""control_host/mpc/screening.py: far FOV rows and twist bounds leave the QP, near ones stay; a step
that violates a left-out row is detected."""

from __future__ import annotations

import numpy as np

from control_host.mpc.screening import FOV_SCREEN_PX, V_SCREEN_FRAC, eye_rows, satisfies, screen_rows


def test_eye_rows_selects_identity_rows():
    rows = eye_rows(4, np.array([False, True, False, True]))
    assert np.array_equal(rows, np.eye(4)[[1, 3]])
    assert eye_rows(3, np.zeros(3, bool)).shape == (0, 3)


def _problem():
    # two FOV rows (u in [0, 640] px) and one occlusion row (>= 0), two variables: a twist in [-0.1, 0.1]
    # m/s and a slack bounded below only
    gs = np.array([FOV_SCREEN_PX - 1.0, 320.0, 5.0])  # row values at the iterate [px]
    lbg, ubg = np.array([0.0, 0.0, 0.0]), np.array([640.0, 640.0, np.inf])
    xv, lbx, ubx = np.array([0.099, 0.0]), np.array([-0.1, 0.0]), np.array([0.1, np.inf])
    return gs, lbg, ubg, np.isfinite(lbg), np.isfinite(ubg), xv, lbx, ubx, np.isfinite(lbx), np.isfinite(ubx)


def test_far_rows_are_left_out_near_ones_and_the_rest_kept():
    gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi = _problem()
    k_lo, k_hi, k_blo, k_bhi = screen_rows(gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi, 2, 1)
    assert k_lo.tolist() == [True, False, True]  # row 0 within FOV_SCREEN_PX of 0; the occlusion row stays
    assert k_hi.tolist() == [False, False, False]  # 640 is far from both; the occlusion row has no upper side
    assert k_blo.tolist() == [False, True]  # the twist is far from -0.1 (> V_SCREEN_FRAC of 0.2 m/s)
    assert k_bhi.tolist() == [True, False]  # ... and 1 mm/s from +0.1
    assert 0.099 - (-0.1) > V_SCREEN_FRAC * 0.2


def test_a_step_across_a_left_out_row_is_caught():
    gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi = _problem()
    Jg = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1.0]])  # row 1 moves 1000 px per m/s
    assert satisfies(np.array([-0.05, 0.0]), Jg, gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi)
    big = np.array([-0.19, 0.0])  # within the twist bound, but row 1 goes to 320 - 190 = 130 px: fine
    assert satisfies(big, Jg, gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi)
    Jg[1, 0] = 2000.0  # now row 1 goes to 320 - 380 < 0: a left-out row is violated
    assert not satisfies(big, Jg, gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi)
    assert not satisfies(
        np.array([0.01, 0.0]), Jg, gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi
    )  # twist bound
