"""control_host/cbf/kernel.py: the compiled filter step against the reference path (use_kernel False) on
consecutive realistic frames; determinism; bad input rejected like the reference path."""

from __future__ import annotations

import numpy as np
import pytest

from control_host.cbf import kernel as cbf_kernel
from control_host.cbf.bench import make_states
from control_host.cbf.filter import CbfFilter
from control_host.cbf.params import CbfParams
from tests.control_host.cbf.test_filter import INTR, tag

pytestmark = pytest.mark.skipif(not cbf_kernel.AVAILABLE, reason="numba is not installed")


@pytest.mark.parametrize("m", [1, 3, 10])
def test_compiled_kernel_matches_the_numpy_path(m):
    """control_host/cbf/kernel.py (numba) and the plain numpy/float path give the same filter step on
    consecutive realistic frames (warm supports, moved supports, cold starts, QP and closed-form cases)."""
    params = CbfParams(d_min=20.0, v_max=(0.3, 0.3, 0.3, 1.0, 1.0, 1.0))
    fast, plain = CbfFilter(params, INTR), CbfFilter(params, INTR)
    plain.use_kernel = False
    kinds = set()
    for v, tgt, occ in make_states(m, 400, 200, seed=m):
        a, b = fast.filter(v, tgt, occ), plain.filter(v, tgt, occ)
        assert not a.nonfinite and not b.nonfinite
        assert set(a.flags) - {"qp_fallback"} == set(b.flags) - {"qp_fallback"}
        np.testing.assert_allclose(
            a.v_cbf, b.v_cbf, rtol=0, atol=1e-6
        )  # OSQP eps 1e-10, ill-conditioned rows
        for j in occ:
            assert a.h[j] == pytest.approx(b.h[j], rel=1e-9, abs=1e-6)
            assert a.psi0[j] == pytest.approx(b.psi0[j], rel=1e-9, abs=1e-6)
            # Delta_j at the returned twist, which agrees to ~1e-8 (OSQP): |dDelta/dV| ~ 1e4 px^2/s per m/s
            assert a.margin[j] == pytest.approx(b.margin[j], rel=1e-6, abs=1e-3)
            scale = 1e-9 * float(np.linalg.norm(b.psi1[j])) + 1e-9  # relative to the row: cold starts differ
            np.testing.assert_allclose(a.psi1[j], b.psi1[j], rtol=0, atol=scale)  # by refinement only
        assert all(np.isfinite(a.v_cbf))
        kinds.add("closed_form" if "closed_form" in a.flags else "qp" if "active" in a.flags else "free")
    # every branch of the screen was exercised (with ten occluders every frame needs the QP)
    assert kinds == {"closed_form", "qp", "free"} if m <= 3 else "qp" in kinds


def test_compiled_kernel_is_deterministic_and_keeps_no_state_in_its_outputs():
    params = CbfParams(d_min=20.0)
    states = make_states(3, 60, 60, seed=7)
    runs = []
    for _ in range(2):
        f = CbfFilter(params, INTR)
        runs.append([f.filter(v, t, o) for v, t, o in states])
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a.v_cbf, b.v_cbf)
        assert a.h == b.h and a.flags == b.flags
    first = runs[0][0]
    kept = {j: x.copy() for j, x in first.psi1.items()}
    runs[0][-1].v_cbf[:] = 99.0  # results are copies, not views of the filter's buffers
    assert all(np.array_equal(first.psi1[j], kept[j]) for j in kept)


@pytest.mark.parametrize("where", ["target_nan", "occluder_inf", "occluder_depth", "twist_nan", "twist_huge"])
def test_compiled_path_rejects_bad_input_like_the_general_path(where):
    target = tag((640.0, 360.0), 50.0, 0.5)
    occ = {4: tag((900.0, 360.0), 30.0, 0.4), 2: tag((300.0, 300.0), 30.0, 0.6)}
    v = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    if where == "target_nan":
        target[1, 0] = np.nan
    elif where == "occluder_inf":
        occ[2][3, 1] = np.inf
    elif where == "occluder_depth":
        occ[4][0, 2] = 0.0
    elif where == "twist_nan":
        v[3] = np.nan
    else:
        v[0] = 2e3
    fast, plain = CbfFilter(CbfParams(), INTR), CbfFilter(CbfParams(), INTR)
    plain.use_kernel = False
    a, b = fast.filter(v, target, occ), plain.filter(v, target, occ)
    assert a.nonfinite and a.flags == b.flags  # the same named reason, e.g. bad_occluders[2]
    np.testing.assert_array_equal(a.v_cbf, np.zeros(6))
