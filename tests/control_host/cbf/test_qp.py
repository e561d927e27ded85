"""control_host/cbf/qp.py: (37) when its rows are incompatible -- the minimum-violation twist, the prioritised
relaxation (the most urgent rows kept exactly), and a degenerate row (theta = 0) relaxed to a finite twist."""

from __future__ import annotations

import numpy as np

from control_host.cbf.filter import CbfFilter
from control_host.cbf.params import CbfParams
from tests.control_host.cbf.test_filter import INTR, tag


def test_infeasible_returns_minimum_violation_velocity_and_flags_it():
    params = CbfParams(d_min=20.0, v_max=(0.05, 0.05, 0.05, 0.1, 0.1, 0.1))
    f = CbfFilter(params, INTR)
    target = tag((640.0, 360.0), 50.0, 0.5)
    occ = {
        1: tag((760.0, 360.0), 50.0, 0.4),
        2: tag((520.0, 360.0), 50.0, 0.4),
        3: tag((640.0, 250.0), 50, 0.4),
    }
    v_nom = np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    res = f.filter(v_nom, target, occ)
    assert res.infeasible and "infeasible" in res.flags and not res.nonfinite
    assert not np.allclose(res.v_cbf, v_nom)
    assert np.all(np.abs(res.v_cbf) <= np.asarray(params.v_max) + 1e-9)
    rows = np.stack([res.psi1[j] / np.linalg.norm(res.psi1[j]) for j in sorted(occ)])
    rhs = np.array([(res.margin[j] - res.psi0[j]) / np.linalg.norm(res.psi1[j]) for j in sorted(occ)])

    def violation(v):
        return float(np.sum(np.maximum(rhs - rows @ v, 0.0) ** 2))

    assert max(res.slack.values()) > 0.0
    rng = np.random.default_rng(0)
    for _ in range(300):  # no velocity inside the bounds violates less (up to the penalty weight)
        cand = rng.uniform(-1, 1, 6) * np.asarray(params.v_max)
        assert violation(res.v_cbf) <= violation(cand) + 1e-3


def test_incompatible_rows_keep_the_most_urgent_exactly_and_relax_the_other():
    """Occluders on both sides of the target, both inside d_min: evading one means moving toward the other
    within the speed limits. The nearer one (smaller h, more urgent) is kept exactly and certified; only
    the other is relaxed."""
    f = CbfFilter(CbfParams(d_min=20.0, margin=1.0, v_max=(0.3,) * 6), INTR)
    occ = {1: tag((640 - 50 - 15 - 30, 360), 30, 0.4), 2: tag((640 + 50 + 18 + 30, 360), 30, 0.4)}
    res = f.filter(np.zeros(6), tag((640, 360), 50, 0.5), occ)
    assert res.h[1] < res.h[2] < 0.0
    assert "relaxed" in res.flags and not res.infeasible
    assert res.certified == {1: True, 2: False} and res.slack[1] == 0.0 and res.slack[2] > 0.1
    assert res.psi0[1] + res.psi1[1] @ res.v_cbf - res.margin[1] >= -1e-6 * np.linalg.norm(res.psi1[1])
    assert np.all(np.abs(res.v_cbf) <= 0.3 + 1e-9)


def test_an_occluder_centred_on_the_target_is_relaxed_not_a_solver_failure():
    """theta = 0 (a small occluder exactly centred on the target, d = 0): psi_1 ~ 0, so the normalised row's
    rhs is ~1e14; relaxing it must still give a finite twist within the limits, flagged infeasible (not
    the 'solver_failed' stop it was: the hypothesis case of the literal-construction test)."""
    params = CbfParams(d_min=20.0, margin=50.0, v_max=(0.3, 0.3, 0.3, 1.0, 1.0, 1.0))
    f = CbfFilter(params, INTR)
    target, occ = tag((300.0, 150.0), 59.0, 0.3125), tag((300.0 + 1e-9, 150.0 + 1e-9), 10.0, 0.28125)
    res = f.filter(np.zeros(6), target, {3: occ, 5: occ + [300.0, 0.0, 0.0]})
    assert not res.nonfinite and "solver_failed" not in res.flags, res.flags
    assert res.h[3] < 0.0 and res.slack[3] > 0.0 and not res.certified[3]
    assert np.all(np.isfinite(res.v_cbf)) and np.all(np.abs(res.v_cbf) <= np.asarray(params.v_max) + 1e-9)
