"""control_host/cbf/distances.py: the relaxed distances of a filter step on both paths -- warm supports that
moved are re-solved and replaced, a new occluder is solved cold, mixed point counts -- against the exact
reference (common.relaxed_distance) and the literal psi construction."""

from __future__ import annotations

import numpy as np
import pytest

from common.relaxed_distance import relaxed_distance
from control_host.cbf import kernel as cbf_kernel
from control_host.cbf.filter import CbfFilter
from control_host.cbf.params import CbfParams
from tests.control_host.cbf.test_filter import INTR, reference_psi, tag


@pytest.mark.parametrize("use_kernel", [False, True])
def test_moved_supports_are_resolved_and_replaced_new_occluders_solved_cold(use_kernel):
    if use_kernel and not cbf_kernel.AVAILABLE:
        pytest.skip("numba is not installed")
    params = CbfParams(d_min=20.0, margin=10.0)
    f = CbfFilter(params, INTR)
    f.use_kernel = use_kernel
    target = tag((600.0, 360.0), 50.0, 0.6)
    right, below = tag((760.0, 360.0), 30.0, 0.4), tag((600.0, 520.0), 30.0, 0.4)
    v = np.zeros(6)
    f.filter(v, target, {1: right})
    first = f._support[1].copy()  # nearest: the target's right edge and the occluder's left edge
    np.testing.assert_array_equal(first, [[0, 1, 1, 0], [1, 0, 0, 1]])
    res = f.filter(v, target, {1: below, 2: right})  # 1 jumped below the target (supports moved), 2 new
    np.testing.assert_array_equal(f._support[1], [[0, 0, 1, 1], [1, 1, 0, 0]])
    np.testing.assert_array_equal(f._support[2], first)
    for j, occ in ((1, below), (2, right)):
        ref = relaxed_distance(target[:, :2], occ[:, :2], params.delta1, params.delta2)
        assert res.h[j] == pytest.approx(ref.value - params.h_offset, rel=1e-9)
    f.filter(v, target, {2: right})
    assert set(f._support) == {2}  # the warm start of an occluder that left the view is dropped


def test_mixed_point_counts_use_the_generic_path():
    params = CbfParams(d_min=20.0, margin=10.0)
    f = CbfFilter(params, INTR)
    target = tag((600.0, 360.0), 50.0, 0.6)
    tri = tag((760.0, 360.0), 30.0, 0.4)[:3]
    quad = tag((400.0, 360.0), 30.0, 0.4)
    v_nom = np.array([0.01, 0.02, 0.0, 0.0, 0.1, 0.0])
    res = f.filter(v_nom, target, {1: tri, 2: quad})
    for j, occ in ((1, tri), (2, quad)):
        h, psi0, psi1 = reference_psi(params, target, occ, v_nom)
        assert res.h[j] == pytest.approx(h, rel=1e-9)
        assert res.psi0[j] == pytest.approx(psi0, rel=1e-6)
        np.testing.assert_allclose(res.psi1[j], psi1, rtol=1e-6, atol=1e-6 * np.abs(psi1).max())
