"""control_host/camera_pose.py: the track of robot/state poses the controller looks frames up in."""

from __future__ import annotations

import numpy as np

from control_host.camera_pose import STATE_PERIOD_NS, CameraPoseTrack


def _state(stamp_ns: int, x: float) -> dict:
    return {
        "stamp_ns": stamp_ns,
        "camera": {"p": [x, 0.0, 0.5], "q": [0.0, 0.0, 0.0, 1.0]},
        "camera_twist": [0.0] * 6,
        "watchdog": "ok",
    }


def test_states_delivered_far_ahead_of_their_frames_are_kept_until_the_frames_are_asked_for():
    """A fast replay delivers 20 s of states before the control reaches the first frames: the poses of
    those frames must still be there (pruning follows the captures asked for, not the newest state)."""
    track = CameraPoseTrack(keep_s=2.0, max_keep_s=60.0)
    n = 2000  # 20 s at the 10 ms state period
    for k in range(n):
        assert track.add_state(_state(k * STATE_PERIOD_NS, 0.001 * k))
    for k in (0, 500, 1000, 1999):
        pose = track.at(k * STATE_PERIOD_NS)
        assert pose is not None and pose.source_ns == k * STATE_PERIOD_NS
        assert np.isclose(pose.p_wc[0], 0.001 * k)
    # once a late frame was asked for, states 2 s older than it are dropped at the next state
    track.add_state(_state(n * STATE_PERIOD_NS, 0.001 * n))
    pose = track.at(1000 * STATE_PERIOD_NS)
    assert pose is None or pose.source_ns != 1000 * STATE_PERIOD_NS


def test_states_never_asked_for_are_bounded_by_max_keep():
    track = CameraPoseTrack(keep_s=2.0, max_keep_s=5.0)
    for k in range(1000):  # 10 s of states, no frame ever asks
        track.add_state(_state(k * STATE_PERIOD_NS, 0.0))
    assert len(track) <= 5.0e9 / STATE_PERIOD_NS + 1
