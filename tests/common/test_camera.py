"""common/camera.py: J and S of eq. (4) against finite differences of rigid-body kinematics.

The reference is independent of the camera module: a world point moving at a constant world velocity is
observed by a camera whose pose follows a constant body twist, integrated exactly with the SE(3)
exponential (scipy.linalg.expm); eta_bar(t) = (fx x/z + cx, fy y/z + cy, z) is differenced centrally.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from common.camera import (
    CameraIntrinsics,
    feature_rates,
    image_interaction_matrix,
    image_point_velocity_matrix,
    interaction_matrix,
    point_velocity_matrix,
)
from common.errors import InvalidArgumentError

INTR = CameraIntrinsics(fx=910.4, fy=780.0, cx=600.3, cy=402.5, width=1280, height=720)


def _hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _camera_pose(t, twist):
    """Pose (R_wc, p_wc) at time t of a camera starting at identity with a constant body twist."""
    xi = np.zeros((4, 4))
    xi[:3, :3] = _hat(twist[3:])
    xi[:3, 3] = twist[:3]
    T = expm(t * xi)
    return T[:3, :3], T[:3, 3]


def _eta_bar(t, p_world0, u_world, twist, intr):
    R, p = _camera_pose(t, twist)
    P = R.T @ (p_world0 + t * u_world - p)  # point in the camera frame at time t
    return np.array([intr.fx * P[0] / P[2] + intr.cx, intr.fy * P[1] / P[2] + intr.cy, P[2]])


finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(
    v=st.lists(finite, min_size=3, max_size=3),
    om=st.lists(finite, min_size=3, max_size=3),
    u=st.lists(finite, min_size=3, max_size=3),
    xy=st.lists(st.floats(-0.4, 0.4), min_size=2, max_size=2),
    z=st.floats(0.2, 3.0),
)
def test_rates_match_rigid_body_finite_differences(v, om, u, xy, z):
    twist = np.r_[v, om]
    p0 = np.array([xy[0], xy[1], z])  # camera starts at the world origin, so P_cam(0) = p0
    u_world = 0.3 * np.asarray(u)
    h = 1e-6
    fd = (_eta_bar(h, p0, u_world, twist, INTR) - _eta_bar(-h, p0, u_world, twist, INTR)) / (2 * h)
    eta0 = _eta_bar(0.0, p0, u_world, twist, INTR)
    w_cam = u_world  # R(0) = I: the point's own velocity in the camera frame
    J = interaction_matrix(eta0[None], INTR)[0]
    S = point_velocity_matrix(eta0[None], INTR)[0]
    model = J @ twist - S @ w_cam
    scale = np.maximum(np.abs(fd), [1.0, 1.0, 1e-3])
    assert np.all(np.abs(model - fd) <= 1e-6 * scale), (model, fd)
    np.testing.assert_allclose(
        feature_rates(eta0[None], twist, w_cam[None], INTR)[0], model, rtol=1e-12, atol=1e-9
    )


def test_each_twist_column_separately():
    """Column k of J is the rate for the unit twist e_k (catches sign/axis swaps a sum could hide)."""
    p0 = np.array([0.12, -0.07, 0.8])
    eta0 = _eta_bar(0.0, p0, np.zeros(3), np.zeros(6), INTR)
    J = interaction_matrix(eta0[None], INTR)[0]
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1.0
        h = 1e-6
        fd = (_eta_bar(h, p0, np.zeros(3), e, INTR) - _eta_bar(-h, p0, np.zeros(3), e, INTR)) / (2 * h)
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-6, atol=1e-6)


def test_image_rows_are_the_first_two_rows():
    eta = np.array([[100.0, 50.0, 1.0], [900.0, 700.0, 0.3]])
    np.testing.assert_array_equal(image_interaction_matrix(eta, INTR), interaction_matrix(eta, INTR)[:, :2])
    np.testing.assert_array_equal(
        image_point_velocity_matrix(eta, INTR), point_velocity_matrix(eta, INTR)[:, :2]
    )


def test_reduces_to_paper_form_with_one_focal_length_and_centred_pixels():
    f = 800.0
    intr = CameraIntrinsics(fx=f, fy=f, cx=0.0, cy=0.0)
    ux, uy, z = 120.0, -45.0, 0.9
    J = interaction_matrix([[ux, uy, z]], intr)[0]
    paper = np.array(
        [
            [-f / z, 0, ux / z, ux * uy / f, -(f * f + ux * ux) / f, uy],
            [0, -f / z, uy / z, (f * f + uy * uy) / f, -ux * uy / f, -ux],
            [0, 0, -1, -uy * z / f, ux * z / f, 0],
        ]
    )
    np.testing.assert_allclose(J, paper, rtol=1e-14)


@settings(max_examples=200, deadline=None)
@given(
    pts=st.lists(
        st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(0.05, 10.0)), min_size=1, max_size=10
    )
)
def test_project_backproject_round_trip(pts):
    P = np.array(pts)
    uv = INTR.project(P)
    np.testing.assert_allclose(INTR.backproject(uv, P[:, 2]), P, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(INTR.project_unchecked(P), uv)


@pytest.mark.parametrize(
    "call, argument",
    [
        (lambda: INTR.project([[0.0, 0.0, -1.0]]), "points_cam"),
        (lambda: INTR.project([[0.0, 0.0]]), "points_cam"),
        (lambda: INTR.project([[np.nan, 0.0, 1.0]]), "points_cam"),
        (lambda: INTR.backproject([[1.0, 2.0]], [0.0]), "depth"),
        (lambda: INTR.backproject([[1.0, 2.0]], [1.0, 2.0]), "depth"),
        (lambda: interaction_matrix([[1.0, 2.0, 0.0]], INTR), "eta_bar"),
        (lambda: point_velocity_matrix([[1.0, 2.0]], INTR), "eta_bar"),
        (lambda: feature_rates([[1.0, 2.0, 1.0]], [0.0] * 5, [[0.0, 0.0, 0.0]], INTR), "twist"),
        (lambda: feature_rates([[1.0, 2.0, 1.0]], [0.0] * 6, [[0.0, np.inf, 0.0]], INTR), "point_velocity"),
        (lambda: CameraIntrinsics(fx=-1.0), "fx"),
        (lambda: CameraIntrinsics(cx=np.nan), "cx"),
    ],
)
def test_bad_input_names_the_argument(call, argument):
    with pytest.raises(InvalidArgumentError) as err:
        call()
    assert err.value.argument == argument
