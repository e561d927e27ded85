"""The camera twist the robot really executed: measured from robot/state where there is one, modelled else.

The EKF (Remark 1) propagates every tracked point with the camera twist V over each frame interval, and
the CBF and MPC act on features predicted with the twist of the interval after the capture (eq. 5). Any
error in that V becomes object velocity in the EKF (w_hat absorbs d eta/dt - J V), which the estimated
velocity model of the CBF then trusts as known motion. The command timeline (command_timeline.py) models
V from the commands sent (latency, then the velocity loop's lag); it cannot know that the robot's
watchdog stopped it, that it lagged, or that its process lost the CPU. So where robot/state gives the
camera's pose at both ends of an interval, :func:`mean_twist` is the measured mean twist over it, in the
camera frame at its start (x_world = R_wc x_cam + p_wc, the body-frame convention of ``advance``):

    v = R_0^T (p_1 - p_0) / T,     omega = log(R_0^T R_1) / T      # [m/s], [rad/s], T = t_1 - t_0 [s]

(exact for the displacement; a stop shows up as zero, a stalled simulation as the motion it really did).
:func:`executed_timeline` restarts the command model from the last measured state before the capture
(its measured twist, the twist the robot reported tracking -- zero once its watchdog tripped), so only
the gap after that state (<= one 10 ms state period, plus the prediction horizon) is modelled.

A control host that lags its frames answers long after the capture (150-300 ms on a starved 2-core VM,
against 75-80 ms on a quiet one): the robot/states that arrived meanwhile say what the camera did since
the capture, and a model of the commands sent would not (the robot may have braked on its watchdog,
stalled, or tracked them late). So with the newest state at answer time (``latest``,
``CameraPoseTrack.newest``) the camera's motion from the capture to that state is its measured mean
twist, and the command model restarts from that state: only the gap after it is modelled. (In the netns
lab with the host starved, 20 ms +- 5 ms delay, the margin was the same with and without it, 23.8-26.2 px
against 24.9-26.1 px: there the robot obeyed every command, and the model was right.)
Without a measured pose (dead-reckoned, ``source_ns`` -1) both fall back to the command timeline.
"""

from __future__ import annotations

import cv2
import numpy as np

from control_host.camera_pose import CameraPose
from control_host.command_timeline import CommandTimeline

MODELLED, MEASURED = "modelled", "measured"


def measured(pose: CameraPose | None) -> bool:
    """The pose comes from a robot/state (not dead-reckoned) and carries that state's twist."""
    return pose is not None and pose.source_ns >= 0 and pose.twist is not None


def mean_twist(pose_0: CameraPose | None, pose_1: CameraPose | None) -> np.ndarray | None:
    """Mean camera twist (6,) [m/s, rad/s] from pose_0 to pose_1 (both measured, t_1 > t_0), in the
    camera frame of pose_0; None if either is not measured, the interval is empty or not finite."""
    if not (measured(pose_0) and measured(pose_1)):
        return None
    dt = (pose_1.t_ns - pose_0.t_ns) * 1e-9  # [s]
    if dt <= 0.0:
        return None
    v = pose_0.R_wc.T @ (pose_1.p_wc - pose_0.p_wc) / dt
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(pose_0.R_wc.T @ pose_1.R_wc))
    out = np.r_[v, rvec.reshape(3) / dt]
    return out if np.all(np.isfinite(out)) else None


def measured_since(pose: CameraPose | None, latest: CameraPose | None) -> np.ndarray | None:
    """The camera's measured mean twist (6,) [m/s, rad/s] from the capture (``pose``) to ``latest``, a
    measured state newer than both the capture and the state the pose came from; else None."""
    if not (measured(pose) and measured(latest)):
        return None
    if latest.t_ns <= pose.t_ns or latest.source_ns <= pose.source_ns:
        return None
    return mean_twist(pose, latest)


def executed_timeline(
    timeline: CommandTimeline, pose: CameraPose | None, latest: CameraPose | None = None
) -> tuple[CommandTimeline, int | None]:
    """The twist model for predictions past this frame's capture, and the stamp [ns] of the newest state
    whose measured motion it uses (None: none). Measured from the capture to the newest state ``latest``
    and restarted there, if there is one newer than the capture; else restarted at the measured state the
    pose came from (``pose.source_ns``) with its measured and applied twist; the timeline itself if the
    pose is not measured."""
    if not measured(pose):
        return timeline, None
    moved = measured_since(pose, latest)
    if moved is not None:
        restarted = timeline.anchored(latest.t_ns * 1e-9, latest.twist, latest.applied)
        return restarted.after_measured(pose.t_ns * 1e-9, moved), int(latest.source_ns)
    return timeline.anchored(pose.source_ns * 1e-9, pose.twist, pose.applied), None
