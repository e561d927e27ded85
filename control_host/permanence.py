"""Object permanence in the control loop (step 3 of control_host/core.py): which camera pose anchors a
frame, and the target and occluders the control law uses when some of them are not in the frame.

``FramePoses``: the frame's camera pose is the robot/state one at the capture (CameraPoseTrack); without
one it is dead-reckoned from the last pose with the last command (``source_ns`` -1), and once a real pose
arrives the map, anchored in that odometry frame, is moved into the world
(x_world = R_real R_odo^T (x_odo - p_odo) + p_real).
``target_now`` / ``occluders_now``: measured tags with the EKF's point velocity w; unseen known ones
re-projected by the object map (control_host/object_map.py) through the frame's pose: the target up to
``estimator.target_timeout_s``, an occluder until the map's forget rule drops it. Each unseen tag's
reason goes into ``unseen`` (the diag), each prediction or forgetting into ``flags``.
"""

from __future__ import annotations

import numpy as np

from control_host.camera_pose import CameraPose, advance
from control_host.object_map import ObjectMap


class FramePoses:
    """The pose each frame is anchored with; re-anchors a dead-reckoned map when real poses start."""

    def __init__(self, object_map: ObjectMap):
        self.object_map = object_map
        self.last: CameraPose | None = None  # the pose of the last frame
        self.is_odometry = False  # the map is anchored in a dead-reckoned frame (no robot/state yet)

    def pose(self, capture_ns: int, given: CameraPose | None, last_twist: np.ndarray) -> CameraPose:
        """The pose for the frame captured at ``capture_ns`` [ns]: ``given`` (robot/state), else the last
        one advanced by ``last_twist`` (camera frame [m/s, rad/s]) over the time since."""
        last = self.last
        if given is not None:
            if self.is_odometry and last is not None:
                odo = _dead_reckon(last, capture_ns, last_twist)
                R = given.R_wc @ odo.R_wc.T
                self.object_map.reanchor(R, given.p_wc - R @ odo.p_wc)
            self.is_odometry = False
            pose = given
        elif last is None:  # the first frame, no state: the map's frame is this camera pose
            self.is_odometry = True
            pose = CameraPose(np.eye(3), np.zeros(3), capture_ns, -1)
        else:
            pose = _dead_reckon(last, capture_ns, last_twist)
        self.last = pose
        return pose


def _dead_reckon(last: CameraPose, capture_ns: int, twist: np.ndarray) -> CameraPose:
    R, p = advance(last.R_wc, last.p_wc, twist, (capture_ns - last.t_ns) * 1e-9)
    return CameraPose(R, p, capture_ns, -1)


def target_now(target_id: int, meas: dict, preds: dict, tracker, timeout_s: float, unseen: dict, flags: list):
    """The target's (eta_bar (4,3), w (4,3)) this frame: measured, else the object map's prediction
    (flag ``target_predicted``) while it is younger than ``timeout_s`` [s]; None: lost."""
    if target_id in meas:
        return meas[target_id], np.asarray(tracker.get(target_id).w, dtype=float)
    pred = preds.get(target_id)
    unseen[str(target_id)] = pred.reason if pred is not None else "out_of_view"
    if pred is None or pred.age_s > timeout_s:
        return None
    flags.append("target_predicted")
    return pred.eta_bar, pred.w


def occluders_now(
    occluder_ids, meas: dict, preds: dict, tracker, object_map: ObjectMap, t: float, unseen: dict, flags: list
) -> dict:
    """{id: (eta_bar, w)} of the occluders to avoid at frame time ``t`` [s]: measured ones with the EKF's
    w, unseen known ones re-projected (forgotten by the map's rule: dropped from the map and the EKF)."""
    occluders: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for j in occluder_ids:
        if j in meas:
            occluders[j] = (meas[j], np.asarray(tracker.get(j).w, dtype=float))
            continue
        if j not in object_map:
            continue  # never seen
        pred = preds.get(j)
        unseen[str(j)] = pred.reason if pred is not None else "out_of_view"
        why = object_map.expired(j, t)
        if why is not None:
            object_map.forget(j, t, why)
            tracker.forget(j)
            flags.append(f"occluder_forgotten:{j}")
            continue
        if pred is not None:  # None: behind the camera, kept in the map, nothing to avoid now
            flags.append(f"occluder_predicted:{j}")
            occluders[j] = (pred.eta_bar, pred.w)  # motion for the CBF: the paper's bound (no w_std)
    return occluders
