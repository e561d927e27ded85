"""IBVS law V = -lambda L^+ e: descent direction, bounds, and convergence on the true kinematics."""

import numpy as np
import pytest

from common.camera import CameraIntrinsics, image_interaction_matrix
from common.errors import InvalidArgumentError
from control_host.ibvs import Ibvs, scale_to_bounds

INTR = CameraIntrinsics()
DESIRED = np.array([[580.0, 295.0], [716.0, 295.0], [716.0, 431.0], [580.0, 431.0]])


def _eta(points_cam: np.ndarray) -> np.ndarray:
    return np.column_stack((INTR.project(points_cam), points_cam[:, 2]))


def _tag(center, size=0.1):
    h = size / 2
    return np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]]) + np.asarray(center)


def test_twist_decreases_the_error_in_first_order():
    pts = _tag([0.08, -0.05, 0.9])
    ib = Ibvs(INTR, DESIRED, gain=0.5)
    res = ib.step(_eta(pts))
    L = image_interaction_matrix(_eta(pts), INTR).reshape(8, 6)
    de = L @ res.twist
    assert res.rank == 6
    assert float(res.error_px @ de) < 0.0  # d/dt |e|^2 / 2 < 0
    # L L^+ is a projector: the achievable part of -lambda e is reproduced exactly
    np.testing.assert_allclose(de, -0.5 * L @ np.linalg.pinv(L) @ res.error_px, atol=1e-9)


def test_bounds_scale_uniformly_and_keep_direction():
    v = np.array([0.4, -0.1, 0.0, 0.0, 2.0, 0.0])
    vb, scaled = scale_to_bounds(v, np.array([0.15, 0.15, 0.15, 0.5, 0.5, 0.5]))
    assert scaled
    assert np.all(np.abs(vb) <= np.array([0.15, 0.15, 0.15, 0.5, 0.5, 0.5]) + 1e-12)
    np.testing.assert_allclose(vb / np.linalg.norm(vb), v / np.linalg.norm(v))
    assert scale_to_bounds(v * 1e-3, np.ones(6))[1] is False


def test_converges_on_the_true_point_kinematics():
    """Integrate P' = -v - w x P for a static tag: the corners reach the desired ones."""
    pts = _tag([0.12, 0.06, 1.1])
    ib = Ibvs(INTR, DESIRED, gain=1.0, v_max=[0.15, 0.15, 0.15, 0.5, 0.5, 0.5])
    dt = 1.0 / 30.0
    first = None
    for _ in range(300):
        res = ib.step(_eta(pts))
        first = np.linalg.norm(res.error_px) if first is None else first
        v, w = res.twist[:3], res.twist[3:]
        pts = pts + dt * (-v - np.cross(w, pts))
    final = np.linalg.norm(ib.step(_eta(pts)).error_px)
    assert first > 100.0
    assert final < 0.5


def test_rejects_bad_input():
    ib = Ibvs(INTR, DESIRED, gain=0.5)
    bad = _eta(_tag([0, 0, 1.0]))
    bad[0, 0] = np.nan
    with pytest.raises(InvalidArgumentError):
        ib.step(bad)
    with pytest.raises(InvalidArgumentError):
        Ibvs(INTR, DESIRED, gain=0.0)
