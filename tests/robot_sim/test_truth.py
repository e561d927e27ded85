"""Ground truth of the simulated lab: projected corners, depths and distances against independent math."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.scenario import load_scenario
from common.tags import quat_to_matrix, tag_corners_world, world_to_camera
from common.wire import protocol
from robot_sim.sim import Simulation
from robot_sim.truth import distances


@pytest.fixture(scope="module")
def sim():
    s = Simulation(load_scenario("three-static"))
    for _ in range(20):  # move a little so that nothing is at its start value
        s.set_command([0.02, -0.01, 0.01, 0.02, -0.03, 0.05])
        s.camera_period_step()
    return s


def test_truth_corners_are_the_pinhole_projection_of_the_world_message(sim):
    world = protocol.unpack(protocol.pack(sim.world_message()))  # as a subscriber sees it
    truth = sim.truth_message()
    intr = sim.intr
    cam = world["camera"]
    for key, tag in world["tags"].items():
        P = world_to_camera(tag_corners_world(tag["size_m"], tag["p"], tag["q"]), cam["p"], cam["q"])
        np.testing.assert_allclose(truth["depth"][key], P[:, 2], atol=1e-9)
        np.testing.assert_allclose(truth["tags"][key], intr.project(P), atol=1e-6)
    # corner order TL TR BR BL: an upright tag facing the camera has TL left of TR and above BL
    tl, tr, br, bl = np.asarray(truth["tags"]["0"])
    assert tl[0] < tr[0] and tl[1] < bl[1] and br[0] > bl[0]
    # the camera pose in the message is the camera site (optical axis along the site z)
    R = quat_to_matrix(cam["q"])
    np.testing.assert_allclose(R @ [0, 0, 1], sim.data.site("camera").xmat.reshape(3, 3)[:, 2], atol=1e-9)


def _dense(quad: np.ndarray, n: int = 40) -> np.ndarray:
    """Points on the boundary and inside a convex quad (bilinear grid)."""
    s = np.linspace(0, 1, n)
    a, b = np.meshgrid(s, s)
    a, b = a.ravel()[:, None], b.ravel()[:, None]
    return (1 - a) * (1 - b) * quad[0] + a * (1 - b) * quad[1] + a * b * quad[2] + (1 - a) * b * quad[3]


@pytest.mark.parametrize("shift", [(300.0, 0.0), (150.0, 40.0), (90.0, 90.0), (40.0, 10.0), (0.0, 0.0)])
def test_distances_match_a_brute_force_on_dense_points(shift):
    target = np.array([[580.0, 295.0], [716.0, 295.0], [716.0, 431.0], [580.0, 431.0]])
    occluder = np.array([[0.0, 0.0], [100.0, 8.0], [95.0, 110.0], [-6.0, 100.0]]) + [716.0, 300.0] + shift
    occluder -= [100.0, 0.0]
    uv = np.stack([target, occluder])
    z = np.ones((2, 4))
    (d,) = distances(uv, z)
    A, B = _dense(target), _dense(occluder)
    brute = float(np.min(np.linalg.norm(A[:, None] - B[None, :], axis=2)))
    assert d <= brute + 1e-9  # the exact distance is a lower bound of any sampled one
    assert d == pytest.approx(brute, abs=3.5)  # the grid is ~3.5 px coarse


def test_behind_the_camera_is_infinitely_far():
    uv = np.zeros((2, 4, 2))
    z = np.array([[1.0] * 4, [1.0, 1.0, -0.2, 1.0]])
    assert distances(uv, z) == [math.inf]
