"""Hot-started QP of the MPC's SQP (control_host/mpc/qp.py): same solution as quadprog from any guess,
and a stage-shift of row keys that moves stage n to n-1."""

from __future__ import annotations

import numpy as np
import quadprog

from control_host.mpc import qp as mpc_qp


def _random_qp(rng, n=30, m=60):
    A = rng.standard_normal((n, n))
    H = A @ A.T + n * np.eye(n)
    a = rng.standard_normal(n) * 10.0
    C = rng.standard_normal((m, n))
    c = -np.abs(rng.standard_normal(m))  # x = 0 is feasible: consistent constraints
    return H, a, C, c


def test_hot_start_returns_the_qp_solution_from_exact_perturbed_and_wrong_guesses():
    rng = np.random.default_rng(1)
    hot = 0
    for _ in range(40):
        H, a, C, c = _random_qp(rng)
        ref = quadprog.solve_qp(H, a, C.T, c, 0)
        act = np.sort(ref[5][ref[5] > 0] - 1)
        guesses = [act, act[1:], np.union1d(act, rng.choice(C.shape[0], 3)), rng.choice(C.shape[0], 5)]
        for g in guesses:
            sol = mpc_qp.solve_qp(H, a, C, c, np.unique(g).astype(np.intp))
            np.testing.assert_allclose(sol.x, ref[0], atol=1e-7)
            assert np.all(C @ sol.x >= c - 1e-8)
            assert np.all(sol.mult >= 0.0)
            # stationarity with the returned multipliers: H x - a = C^T y
            np.testing.assert_allclose(H @ sol.x - a, C.T @ sol.mult, atol=1e-6)
            hot += sol.hot
    assert hot >= 40  # at least the exact guesses take the hot path


def test_stage_shift_moves_keys_one_stage_earlier_and_repeats_the_last():
    N, w = 4, 3
    g_blocks = [np.arange(N * w).reshape(N, w)]
    x_blocks = [np.arange(N * 2).reshape(N, 2)]
    n_g, n_x = N * w, N * 2
    shift = mpc_qp.StageShift(g_blocks, x_blocks, n_g, n_x)
    row = g_blocks[0][2, 1]  # stage 2, upper side
    out = shift(np.array([2 * row + 1]))
    assert out.tolist() == [2 * g_blocks[0][1, 1] + 1]
    assert shift(np.array([2 * g_blocks[0][0, 0]])).size == 0  # stage 0 is dropped
    last = 2 * (n_g + x_blocks[0][N - 1, 0])
    assert sorted(shift(np.array([last])).tolist()) == sorted([2 * (n_g + x_blocks[0][N - 2, 0]), last])
