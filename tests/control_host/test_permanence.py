"""control_host/permanence.py: a frame's camera pose (given, dead-reckoned, re-anchored) and the unseen
target and occluders taken from the object map (real ObjectMap and TagTracker, exact projections)."""

from __future__ import annotations

import numpy as np

from common.camera import CameraIntrinsics
from common.scenario import EstimatorSpec, ObjectMapSpec
from control_host.camera_pose import CameraPose
from control_host.estimation import TagTracker
from control_host.object_map import ObjectMap
from control_host.permanence import FramePoses, occluders_now, target_now

INTR = CameraIntrinsics()
R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera looking along world +x
FRAME_NS = 33_333_333


def _corners(center, size=0.07) -> np.ndarray:
    h = size / 2
    return np.asarray(center, dtype=float) + np.array([[0, h, h], [0, -h, h], [0, -h, -h], [0, h, -h]])


def _eta(pose: CameraPose, world: np.ndarray) -> np.ndarray:
    cam = pose.to_camera(world)
    return np.column_stack((INTR.project(cam), cam[:, 2]))


def test_dead_reckoning_then_reanchoring_keeps_the_map_in_the_world():
    world_pose = CameraPose(R0, np.array([0.4, 0.0, 0.5]), 0, 0)
    tag = _corners([1.0, 0.02, 0.52])
    m = ObjectMap(INTR, ObjectMapSpec(), pixel_noise=0.5, depth_noise=0.01)
    poses = FramePoses(m)
    still = np.zeros(6)
    first = poses.pose(0, None, still)  # no robot/state: the map's frame is this camera
    assert first.source_ns == -1 and poses.is_odometry and np.array_equal(first.R_wc, np.eye(3))
    for k in range(5):
        pose = poses.pose(k * FRAME_NS, None, still)
        m.observe(1, _eta(world_pose, tag), pose, k * FRAME_NS * 1e-9)
    assert poses.pose(5 * FRAME_NS, None, still).source_ns == -1  # still dead-reckoned
    real = CameraPose(R0, world_pose.p_wc, 6 * FRAME_NS, 6 * FRAME_NS)
    assert poses.pose(6 * FRAME_NS, real, still) is real and not poses.is_odometry
    pred = m.predict({}, real, 6 * FRAME_NS * 1e-9)[1]  # the map moved into the world frame
    assert np.abs(pred.eta_bar[:, :2] - _eta(world_pose, tag)[:, :2]).max() < 1.0  # [px]


def test_dead_reckoning_advances_with_the_last_command():
    poses = FramePoses(ObjectMap(INTR, ObjectMapSpec(), 0.5, 0.01))
    poses.pose(0, CameraPose(R0, np.zeros(3), 0, 0), np.zeros(6))
    ahead = poses.pose(1_000_000_000, None, np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))  # 0.1 m/s along z_cam
    assert ahead.source_ns == -1 and np.allclose(ahead.p_wc, [0.1, 0.0, 0.0])  # z_cam = world +x


def test_unseen_target_is_predicted_until_the_timeout_and_occluders_until_forgotten():
    pose = CameraPose(R0, np.array([0.4, 0.0, 0.5]), 0, 0)
    target, occluder = _corners([1.0, 0.0, 0.5]), _corners([0.9, -0.15, 0.5])
    est = EstimatorSpec()
    m = ObjectMap(INTR, ObjectMapSpec(forget_after_frames=3), est.pixel_noise, est.depth_noise)
    tracker = TagTracker(INTR, est, target_id=0)
    for k in range(5):
        t = k * FRAME_NS * 1e-9
        meas = {0: _eta(pose, target), 1: _eta(pose, occluder)}
        tracker.predict_all(t, np.zeros(6))
        for j, eta in meas.items():
            tracker.update(j, eta, t)
            m.observe(j, eta, pose, t)
    flags, unseen = [], {}
    t = 5 * FRAME_NS * 1e-9
    meas = {0: _eta(pose, target)}
    got = occluders_now((1,), meas, m.predict(meas, pose, t), tracker, m, t, unseen, flags)
    assert flags == ["occluder_predicted:1"] and unseen == {"1": "missed"}
    assert np.abs(got[1][0][:, :2] - _eta(pose, occluder)[:, :2]).max() < 1.0
    flags = []
    for k in range(6, 10):  # missed for more than forget_after_frames
        t = k * FRAME_NS * 1e-9
        got = occluders_now((1,), meas, m.predict(meas, pose, t), tracker, m, t, {}, flags)
    assert got == {} and 1 not in m and tracker.get(1) is None
    assert flags.count("occluder_forgotten:1") == 1 and flags[0] == "occluder_predicted:1"
    flags, unseen = [], {}
    preds = m.predict({}, pose, t, exact=(0,))
    eta, _w = target_now(0, {}, preds, tracker, 1.0, unseen, flags)
    assert flags == ["target_predicted"] and unseen == {"0": "missed"}
    assert np.abs(eta[:, :2] - _eta(pose, target)[:, :2]).max() < 1.0
    assert target_now(0, {}, preds, tracker, preds[0].age_s / 2, {}, []) is None  # too old: lost
