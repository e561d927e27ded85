"""control_host/mpc/extrapolation.py: the merit parabola's minimiser and which steps continue a valley."""

from __future__ import annotations

import numpy as np
import pytest

from control_host.mpc.extrapolation import QUAD_T_MAX, QUAD_T_MIN, continues, step_factors


def test_factors_are_the_parabola_minimiser_and_twice_it():
    # phi(t) = 10 - 4 t + 0.5 t^2: phi(1) = 6.5, minimiser t* = 4
    assert step_factors(10.0, 6.5, -4.0) == pytest.approx((4.0, 8.0))
    # non-convex along the step: the longest step
    assert step_factors(10.0, 7.0, -2.0) == (QUAD_T_MAX, 2 * QUAD_T_MAX)
    # minimiser near the full step: nothing to gain
    t = 1.2
    assert t < QUAD_T_MIN and step_factors(10.0, 10.0 - 1.0 + 1.0 / (2 * t), -1.0) == ()


def test_continues_needs_the_same_direction_and_a_similar_length():
    d_prev = np.array([1.0, 0.0, 0.0])
    assert continues(np.array([0.6, 0.1, 0.0]), d_prev)
    assert not continues(np.array([0.6, 0.6, 0.0]), d_prev)  # 45 degrees off
    assert not continues(np.array([0.2, 0.0, 0.0]), d_prev)  # shrank to 20 %: converging fast
    assert not continues(np.array([0.6, 0.0, 0.0]), None)
    assert not continues(np.zeros(3), d_prev)
