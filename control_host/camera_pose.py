"""The camera's world pose as the control host knows it: from ``robot/state``, or dead-reckoned.

The object map (control_host/object_map.py) anchors every tag it has seen in the world frame and
re-projects it through the camera pose of the current frame. That pose comes from the robot's
``robot/state`` (``camera.p``, ``camera.q``, ``camera_twist``, 100 Hz): :class:`CameraPoseTrack` keeps the
recent states (thread-safe: the Zenoh callback adds, the control loop reads) and answers "the pose at
the capture time t" with the latest state stamped <= t, extrapolated to t with that state's measured
camera twist (at most :data:`MAX_EXTRAPOLATION_S`; a frame at 33 ms is answered from the 30 ms state).
Only states at or before the capture are used. In lockstep the service waits (bounded) for the state of
the capture's 10 ms period (:meth:`CameraPoseTrack.wait_for`), so a run does not depend on which of the
robot's and the edge's messages arrived first; the diag records the state used (``camera_pose_stamp_ns``)
and ``sightline rerun`` uses that same state.

The pose also carries that state's measured twist and the twist the robot was tracking (zero once its
watchdog stops it): the executed camera motion the EKF and the CBF's prediction use
(control_host/executed_twist.py).

When no state is recent enough the core dead-reckons from the last pose with the command it sent
(:func:`advance`): flagged, never fatal.

Frames: world z up (robot base); camera OpenCV (x right, y down, z optical axis). A pose is
(R_wc, p_wc): x_world = R_wc x_cam + p_wc.
"""

from __future__ import annotations

import bisect
import threading
from dataclasses import dataclass

import numpy as np

from common.tags import quat_to_matrix

MAX_EXTRAPOLATION_S = 0.1  # a state older than this [s] before the capture does not give its pose
KEEP_S = 2.0  # states kept before the latest capture asked for [s]
MAX_KEEP_S = 120.0  # never older than this before the newest state, asked for or not (bounded memory) [s]
STATE_PERIOD_NS = 10_000_000  # robot/state comes every 10 ms of sim time (docs/protocol.md)


@dataclass(frozen=True)
class CameraPose:
    """World pose of the camera at time ``t_ns`` and where it came from."""

    R_wc: np.ndarray  # (3,3) camera axes in the world frame
    p_wc: np.ndarray  # (3,) optical centre in the world [m]
    t_ns: int  # time the pose is for [ns]
    source_ns: int  # stamp of the robot/state it was extrapolated from [ns] (-1: dead-reckoned)
    # that state's measured camera twist, camera frame [m/s, rad/s] (None: dead-reckoned)
    twist: np.ndarray | None = None
    # the twist the robot was tracking at that state [m/s, rad/s]: zero when its watchdog had stopped it
    # (state "stopping"/"stopped"); None: not reported
    applied: np.ndarray | None = None

    def to_world(self, points_cam: np.ndarray) -> np.ndarray:
        """(N,3) camera-frame points [m] -> world [m]."""
        return np.asarray(points_cam, dtype=float) @ self.R_wc.T + self.p_wc

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(N,3) world points [m] -> camera frame [m]."""
        return (np.asarray(points_world, dtype=float) - self.p_wc) @ self.R_wc

    def vector_to_camera(self, v_world: np.ndarray) -> np.ndarray:
        """A world-frame velocity (3,) or (N,3) [m/s] in camera axes."""
        return np.asarray(v_world, dtype=float) @ self.R_wc


def _rotation(omega_dt: np.ndarray) -> np.ndarray:
    """exp([omega dt]x) (Rodrigues) for a rotation vector (3,) [rad]."""
    th = float(np.linalg.norm(omega_dt))
    k = np.array(
        [[0.0, -omega_dt[2], omega_dt[1]], [omega_dt[2], 0.0, -omega_dt[0]], [-omega_dt[1], omega_dt[0], 0.0]]
    )
    if th < 1e-9:
        return np.eye(3) + k
    return np.eye(3) + np.sin(th) / th * k + (1.0 - np.cos(th)) / th**2 * (k @ k)


def advance(R_wc: np.ndarray, p_wc: np.ndarray, twist_cam, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Pose after dt_s [s] under the camera-frame twist (v [m/s], omega [rad/s]) held constant (first order
    in the translation, exact in the rotation)."""
    tw = np.asarray(twist_cam, dtype=float).reshape(6)
    return R_wc @ _rotation(tw[3:] * dt_s), p_wc + R_wc @ (tw[:3] * dt_s)


def pose_from_state(msg: dict) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None] | None:
    """(stamp_ns, R_wc, p_wc, camera_twist, applied) from a decoded robot/state message, or None if
    malformed. ``applied``: ``applied_twist``, zero unless ``watchdog`` is "ok" (a robot-side stop);
    None if the state reports neither."""
    try:
        cam = msg["camera"]
        p = np.asarray(cam["p"], dtype=float).reshape(3)
        R = quat_to_matrix(cam["q"])
        twist = np.asarray(msg.get("camera_twist", [0.0] * 6), dtype=float).reshape(6)
        stamp = int(msg["stamp_ns"])
        applied = msg.get("applied_twist")
        applied = None if applied is None else np.asarray(applied, dtype=float).reshape(6)
        watchdog = msg.get("watchdog")
    except Exception:  # malformed state: the caller counts it
        return None
    if watchdog is not None and watchdog != "ok":
        applied = np.zeros(6)  # stopping or stopped: the robot brakes whatever was commanded
    finite = np.all(np.isfinite(p)) and np.all(np.isfinite(R)) and np.all(np.isfinite(twist))
    if not (finite and (applied is None or np.all(np.isfinite(applied)))):
        return None
    return stamp, R, p, twist, applied


class CameraPoseTrack:
    """Recent robot/state camera poses; :meth:`at` gives the pose at a capture time. Thread-safe."""

    def __init__(self, keep_s: float = KEEP_S, max_keep_s: float = MAX_KEEP_S):
        self.keep_ns = int(keep_s * 1e9)
        self.max_keep_ns = int(max_keep_s * 1e9)
        self._asked_ns: int | None = None  # latest capture :meth:`at` was asked for
        self._lock = threading.Condition()
        self._stamps: list[int] = []
        self._states: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = []
        self.rejected = 0  # malformed or non-finite states

    def __len__(self) -> int:
        return len(self._stamps)

    def add_state(self, msg: dict) -> bool:
        """Add a decoded robot/state message; False (and counted) if it carries no usable pose."""
        got = pose_from_state(msg)
        if got is None:
            with self._lock:
                self.rejected += 1
            return False
        stamp, R, p, twist, applied = got
        with self._lock:
            i = bisect.bisect_right(self._stamps, stamp)
            if i > 0 and self._stamps[i - 1] == stamp:
                return True  # duplicate
            self._stamps.insert(i, stamp)
            self._states.insert(i, (R, p, twist, applied))
            # Pruned behind the captures being asked for, not behind the newest state: a fast replay
            # (`bag replay --rate 0`) delivers the states long before the control reaches their frames.
            newest = self._stamps[-1]
            keep_from = newest - self.max_keep_ns
            if self._asked_ns is not None:
                keep_from = max(keep_from, min(newest, self._asked_ns) - self.keep_ns)
            cut = bisect.bisect_left(self._stamps, keep_from)
            if cut:
                del self._stamps[:cut]
                del self._states[:cut]
            self._lock.notify_all()
        return True

    def wait_for(self, t_ns: int, timeout_s: float) -> bool:
        """Block until a state stamped in (t_ns - one state period, ...] is in the track; False on timeout."""
        with self._lock:
            return self._lock.wait_for(
                lambda: bool(self._stamps) and self._stamps[-1] > int(t_ns) - STATE_PERIOD_NS, timeout_s
            )

    def newest(self, before_ns: int) -> CameraPose | None:
        """The pose of the newest state stamped <= ``before_ns``, at its own stamp (not extrapolated), or
        None. Unlike :meth:`at` it does not move the pruning horizon (it is asked with "now")."""
        with self._lock:
            i = bisect.bisect_right(self._stamps, int(before_ns)) - 1
            if i < 0:
                return None
            stamp = self._stamps[i]
            R, p, twist, applied = self._states[i]
        return CameraPose(R, p, stamp, stamp, twist, applied)

    def at(self, t_ns: int, source_ns: int | None = None) -> CameraPose | None:
        """The pose at t_ns from the latest state stamped <= t_ns (extrapolated with its twist), or None.

        ``source_ns``: use the state with exactly that stamp instead (a rerun repeating the live choice).
        """
        with self._lock:
            self._asked_ns = max(int(t_ns), self._asked_ns or int(t_ns))
            i = bisect.bisect_right(self._stamps, int(t_ns)) - 1
            if source_ns is not None:
                j = bisect.bisect_left(self._stamps, int(source_ns))
                i = j if j < len(self._stamps) and self._stamps[j] == int(source_ns) else -1
            if i < 0:
                return None
            stamp = self._stamps[i]
            R, p, twist, applied = self._states[i]
        dt = (int(t_ns) - stamp) * 1e-9
        if dt > MAX_EXTRAPOLATION_S:
            return None
        R_t, p_t = advance(R, p, twist, dt)
        return CameraPose(R_t, p_t, int(t_ns), stamp, twist, applied)
