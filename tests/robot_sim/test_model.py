"""The FR3 MJCF against an independent Denavit-Hartenberg chain, the published limits and the camera mount."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from robot_sim import model as fr3

# Franka's published DH table (Craig's modified convention), typed in again here on purpose:
# a [m], d [m], alpha [rad] of joints 1..7, then the flange.
DH_TABLE = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
]
FLANGE = (0.0, 0.107, 0.0)


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _tx(a):
    T = np.eye(4)
    T[0, 3] = a
    return T


def _tz(d):
    T = np.eye(4)
    T[2, 3] = d
    return T


def dh_chain(q) -> np.ndarray:
    """T_base_flange = prod RotX(alpha) TransX(a) RotZ(q) TransZ(d)."""
    T = np.eye(4)
    for (a, d, alpha), qi in zip(DH_TABLE + [FLANGE], list(q) + [0.0], strict=True):
        T = T @ _rx(alpha) @ _tx(a) @ _rz(qi) @ _tz(d)
    return T


CONFIGS = [
    np.zeros(7) + np.array([0, 0, 0, -1.0, 0, 1.0, 0]),  # q4, q6 moved inside their ranges
    np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4]),  # "ready"
    np.array([0.169, -0.056, 0.267, -2.6327, 0.5049, 4.2014, 2.1085]),  # scenarios' start
    np.array([1.2, 0.7, -1.5, -2.0, 2.1, 2.9, -2.5]),
    np.array([-2.0, -1.2, 2.5, -0.5, -2.3, 0.9, 2.9]),
]


@pytest.fixture(scope="module")
def mj():
    m = fr3.build_model()
    return m, mujoco.MjData(m)


@pytest.mark.parametrize("q", CONFIGS, ids=[f"q{i}" for i in range(len(CONFIGS))])
def test_forward_kinematics_matches_dh_chain(mj, q):
    m, d = mj
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    T = dh_chain(q)
    np.testing.assert_allclose(d.site("flange").xpos, T[:3, 3], atol=1e-9)
    np.testing.assert_allclose(d.site("flange").xmat.reshape(3, 3), T[:3, :3], atol=1e-9)
    # the camera: fixed documented transform on the flange
    Tc = T @ fr3.flange_to_camera()
    np.testing.assert_allclose(d.site("camera").xpos, Tc[:3, 3], atol=1e-9)
    np.testing.assert_allclose(d.site("camera").xmat.reshape(3, 3), Tc[:3, :3], atol=1e-9)


def test_straight_up_pose_height(mj):
    # q = 0 (q4/q6 limits aside): the offsets a4, a5 cancel and the flange is 0.333+0.316+0.384-0.107 high,
    # 0.088 forward; an independent sanity value, not from the chain above.
    T = dh_chain(np.zeros(7))
    np.testing.assert_allclose(T[:3, 3], [0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107], atol=1e-12)


def test_limits_and_masses_are_the_published_ones(mj):
    m, _ = mj
    np.testing.assert_allclose(
        m.jnt_range[:7, 0], [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]
    )
    np.testing.assert_allclose(m.jnt_range[:7, 1], [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], [87, 87, 87, 87, 12, 12, 12])
    assert m.nv == 7 and m.nu == 7
    moving = [m.body(f"link{i}").id for i in range(1, 8)] + [m.body("flange").id]
    arm_mass = m.body_mass[moving].sum()
    assert 14.0 < arm_mass < 20.0  # FR3 links 1-7 ~16 kg, plus the camera
    assert np.all(m.body_inertia[2:] > 0)
    assert m.opt.timestep == pytest.approx(0.001)


def test_camera_axes_are_opencv_and_mujoco_camera_agrees(mj):
    m, d = mj
    d.qpos[:] = CONFIGS[2]
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    R_site = d.site("camera").xmat.reshape(3, 3)
    R_cam = d.cam("eye").xmat.reshape(3, 3)  # MuJoCo camera: looks along -z, y up
    np.testing.assert_allclose(R_cam[:, 2], -R_site[:, 2], atol=1e-9)
    np.testing.assert_allclose(R_cam[:, 1], -R_site[:, 1], atol=1e-9)
    np.testing.assert_allclose(R_cam[:, 0], R_site[:, 0], atol=1e-9)
    np.testing.assert_allclose(d.cam("eye").xpos, d.site("camera").xpos, atol=1e-12)
    # the scenarios' start: optical axis along world +x, image right = world -y, image down = world -z
    np.testing.assert_allclose(R_site, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-4)


def test_fovy_matches_intrinsics():
    assert fr3.fovy_from_intrinsics(910.0, 720) == pytest.approx(math.degrees(2 * math.atan(360 / 910.0)))
