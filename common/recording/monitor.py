"""RunMonitor: watches a running loop over Zenoh and computes the run summary (``sightline run``, netcheck).

Subscribes to robot/truth (>= 500 Hz of sim time: exact d(T, O_j) between camera frames too),
robot/state, robot/events, control/diag and perception/diag. Thread-safe: Zenoh callbacks append under a
lock; :meth:`summary` can be called at any time.

Summary fields (units in the names): ``min_distance_px`` per occluder id and the time of the minimum,
``violation_s`` (sim time during which any d_j < d_min), ``final_feature_error_px`` (RMS over the four
target corners and the truth samples of the last second, against the desired corners),
``target_detected_fraction`` (frames whose feature frame contained the target / answered frames),
``timing_ms`` for ``mpc`` and ``cbf`` (mean, min, max, std, median, p99, n), ``unseen_frames`` (per tag id
the answered frames it was known but not detected, by reason: ``covered_by:<id>``, ``out_of_view``,
``missed``; from the control diag's ``unseen``), counts of frames, commands,
dropouts, watchdog trips and every flag, the robot events, and a 100 Hz ``series`` of the distances for
the Fig. 6-style plots. ``cbf_changed_fraction``: answered frames in which the CBF-QP changed the nominal
twist; ``latency_ms``: p50/p99 of each stage capture -> features published -> received at the host ->
command published -> applied by the robot; ``final_camera_speed_mps``: |v| of the camera at the end.
"""

from __future__ import annotations

import math
import threading
from collections import Counter

import numpy as np

from common.errors import DecodeError
from common.scenario import Scenario
from common.wire import protocol
from common.wire.keys import Keys

SERIES_DT_S = 0.01  # decimation of the stored distance series [s]
CBF_CHANGED_TOL = 1e-6  # |V_cbf - V_nominal| above this counts as "the CBF changed the command" [m/s, rad/s]
# latency_ms stages: capture -> features published (edge), published -> received (host), received ->
# command published (control), command -> applied (robot)
LATENCY_STAGES = (
    "capture_to_published",
    "published_to_received",
    "received_to_command",
    "command_to_applied",
)


def _p50_p99(values: list[float]) -> dict:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"p50": None, "p99": None, "n": 0}
    return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


def timing_stats(values_ms: list[float]) -> dict:
    """mean/min/max/std/median/p99/n of a list of times [ms] (NaNs for an empty list)."""
    a = np.asarray([v for v in values_ms if v is not None and math.isfinite(v)], dtype=float)
    if a.size == 0:
        return {"mean": None, "min": None, "max": None, "std": None, "median": None, "p99": None, "n": 0}
    return {
        "mean": float(a.mean()),
        "min": float(a.min()),
        "max": float(a.max()),
        "std": float(a.std()),
        "median": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "n": int(a.size),
    }


def _speed(twist) -> float | None:
    """|v| [m/s] of a (6,) camera twist, None if missing."""
    if not twist or len(twist) < 3:
        return None
    return float(np.linalg.norm(np.asarray(twist[:3], dtype=float)))


class RunMonitor:
    """Collects what a run did. ``finished`` is set when the robot reports ``finished``."""

    def __init__(
        self, session, keys: Keys, scenario: Scenario, controller: str, perception: str = "", clock: str = ""
    ):
        self.scenario, self.controller, self.perception, self.clock = scenario, controller, perception, clock
        self.d_min = float(scenario.control.d_min_px)
        self.desired = np.asarray(scenario.control.desired_px, dtype=float)
        self.target_key = str(scenario.target.id)
        self.occluder_keys = [str(t.id) for t in scenario.occluders]
        self._lock = threading.Lock()
        self.finished = threading.Event()
        self.watchdog_stopped = threading.Event()
        self.t = 0.0  # latest sim time seen [s]
        # truth
        self._truth_t: list[float] = []
        self._truth_d: dict[str, list[float]] = {k: [] for k in self.occluder_keys}
        self._truth_err: list[float] = []  # per truth sample: mean squared corner error [px^2]
        self._last_series_t = -math.inf
        self._series_t: list[float] = []
        self._series_d: dict[str, list[float]] = {k: [] for k in self.occluder_keys}
        # control
        self.diag_frames = 0
        self.answered_frames = 0
        self.target_frames = 0
        self.mpc_ms: list[float] = []
        self.cbf_ms: list[float] = []
        self.flags: Counter[str] = Counter()
        self.last_control_counters: dict = {}
        self.cbf_changed = 0  # answered frames whose command the CBF-QP changed (|V_cbf - V_nom| > tol)
        # latency breakdown [ms] (realtime: wall clock; lockstep: the rig model's sim-time stamps)
        self._lat: dict[str, list[float]] = {k: [] for k in LATENCY_STAGES}
        self._applied_seen: set[int] = set()
        self.unseen: dict[str, Counter[str]] = {}  # per tag id: frames by reason unseen (object map)
        self.dead_reckoned_frames = 0  # frames whose camera pose was dead-reckoned (no robot/state)
        # robot
        self.last_state: dict = {}
        self.states = 0
        self.events: list[dict] = []
        self.watchdog_trip_t: float | None = None
        self.frames_published: int | None = None  # world messages of the run (the robot's finished event)
        self.watchdog_stopped_t: float | None = None
        self.perception_diag: dict = {}
        self.decode_errors: Counter[str] = Counter()
        self._subs = [
            session.declare_subscriber(keys.robot_truth, self._wrap(self._on_truth)),
            session.declare_subscriber(keys.robot_state, self._wrap(self._on_state)),
            session.declare_subscriber(keys.robot_events, self._wrap(self._on_event)),
            session.declare_subscriber(keys.control_diag, self._wrap(self._on_diag)),
            session.declare_subscriber(keys.perception_diag, self._wrap(self._on_pdiag)),
        ]

    def _wrap(self, fn):
        def cb(sample):
            try:
                msg = protocol.unpack(sample.payload.to_bytes())
            except DecodeError as exc:
                with self._lock:
                    self.decode_errors[exc.reason] += 1
                return
            try:
                with self._lock:
                    fn(msg)
            except Exception as exc:  # a malformed message must not kill the monitor
                with self._lock:
                    self.decode_errors[f"{fn.__name__}:{type(exc).__name__}"] += 1

        return cb

    # -- callbacks (under the lock) -------------------------------------------------------------------
    def _on_truth(self, m: dict) -> None:
        t = float(m["t"])
        self.t = max(self.t, t)
        dist = m.get("distances", {})
        self._truth_t.append(t)
        for k in self.occluder_keys:
            d = dist.get(k, dist.get(int(k)) if k.isdigit() else None)
            self._truth_d[k].append(math.nan if d is None else float(d))
        corners = m.get("tags", {}).get(self.target_key)
        if corners is not None:
            e = np.asarray(corners, dtype=float).reshape(4, 2) - self.desired
            self._truth_err.append(float(np.mean(np.sum(e * e, axis=1))))
        else:
            self._truth_err.append(math.nan)
        if t - self._last_series_t >= SERIES_DT_S - 1e-9:
            self._last_series_t = t
            self._series_t.append(t)
            for k in self.occluder_keys:
                self._series_d[k].append(self._truth_d[k][-1])

    def _on_state(self, m: dict) -> None:
        self.states += 1
        self.last_state = m
        lc = m.get("last_command")
        if isinstance(lc, dict) and lc.get("seq") is not None and lc.get("applied_ns") is not None:
            key = int(lc["seq"])
            if key not in self._applied_seen:
                self._applied_seen.add(key)
                self._lat["command_to_applied"].append(1e-6 * (int(lc["applied_ns"]) - int(lc["stamp_ns"])))
        self.t = max(self.t, float(m.get("t", 0.0)))
        wd = m.get("watchdog")
        if wd == "stopped" and self.watchdog_stopped_t is None and self.watchdog_trip_t is not None:
            self.watchdog_stopped_t = float(m.get("t", 0.0))
            self.watchdog_stopped.set()

    def _on_event(self, m: dict) -> None:
        ev = {"t": m.get("t"), "event": m.get("event"), "detail": m.get("detail")}
        self.events.append(ev)
        if ev["event"] == "watchdog_trip" and self.watchdog_trip_t is None:
            self.watchdog_trip_t = float(m.get("t") or 0.0)
        if ev["event"] == "finished":
            detail = m.get("detail")
            if isinstance(detail, dict) and isinstance(detail.get("frames"), int):
                self.frames_published = detail["frames"]
            self.finished.set()

    def _on_diag(self, m: dict) -> None:
        self.diag_frames += 1
        for f in m.get("flags") or []:
            self.flags[str(f)] += 1
        if m.get("mpc_ms") is not None:
            self.mpc_ms.append(float(m["mpc_ms"]))
        if m.get("cbf_ms") is not None:
            self.cbf_ms.append(float(m["cbf_ms"]))
        if m.get("published_ns") is not None and m.get("frame_stamp_ns") is not None:
            cap, pub = int(m["frame_stamp_ns"]), int(m["published_ns"])
            self._lat["capture_to_published"].append(1e-6 * (pub - cap))
            if m.get("received_ns") is not None:
                self._lat["published_to_received"].append(1e-6 * (int(m["received_ns"]) - pub))
                if m.get("command_ns") is not None:
                    self._lat["received_to_command"].append(
                        1e-6 * (int(m["command_ns"]) - int(m["received_ns"]))
                    )
        if "seen" in m:
            self.answered_frames += 1
            vn, vc = m.get("v_nominal"), m.get("v_cbf")
            if vn is not None and vc is not None and len(vn) == len(vc) == 6:
                if max(abs(float(a) - float(b)) for a, b in zip(vn, vc, strict=True)) > CBF_CHANGED_TOL:
                    self.cbf_changed += 1
            if int(self.target_key) in (int(i) for i in m["seen"]):
                self.target_frames += 1
        if m.get("counters"):
            self.last_control_counters = dict(m["counters"])
        if m.get("camera_pose_stamp_ns") == -1:
            self.dead_reckoned_frames += 1
        for tag, reason in (m.get("unseen") or {}).items():
            self.unseen.setdefault(str(tag), Counter())[str(reason)] += 1

    def _on_pdiag(self, m: dict) -> None:
        self.perception_diag = m

    # -- results --------------------------------------------------------------------------------------
    def progress_s(self) -> float:
        return self.t

    def diags_missing(self) -> int:
        """Frames of the finished run whose control/diag has not arrived yet (0 before the robot finished:
        in lockstep every world message is answered by exactly one diag, whatever the load)."""
        with self._lock:
            if self.frames_published is None:
                return 0
            return max(self.frames_published - self.diag_frames, 0)

    def summary(self, extra: dict | None = None) -> dict:
        with self._lock:
            t = np.asarray(self._truth_t, dtype=float)
            mins, min_t = {}, {}
            violated = np.zeros(t.size, dtype=bool)
            for k in self.occluder_keys:
                d = np.asarray(self._truth_d[k], dtype=float)
                ok = np.isfinite(d)
                if ok.any():
                    i = int(np.nanargmin(np.where(ok, d, np.inf)))
                    mins[k], min_t[k] = float(d[i]), float(t[i])
                else:
                    mins[k], min_t[k] = None, None
                violated |= ok & (d < self.d_min)
            dt = np.diff(t, append=t[-1] if t.size else 0.0) if t.size else np.zeros(0)
            violation_s = float(np.sum(dt[violated])) if t.size else 0.0
            err = np.asarray(self._truth_err, dtype=float)
            last = (t >= (t[-1] - 1.0)) if t.size else np.zeros(0, dtype=bool)
            final = err[last & np.isfinite(err)]
            final_err = float(np.sqrt(final.mean())) if final.size else None
            counters = dict(self.last_state.get("counters", {}) or {})
            out = {
                "scenario": self.scenario.name,
                "controller": self.controller,
                "perception": self.perception,
                "clock": self.clock,
                "d_min_px": self.d_min,
                "min_distance_px": mins,
                "min_distance_t_s": min_t,
                "violation_s": violation_s,
                "final_feature_error_px": final_err,
                "target_detected_fraction": (self.target_frames / self.answered_frames)
                if self.answered_frames
                else 0.0,
                "timing_ms": {"mpc": timing_stats(self.mpc_ms), "cbf": timing_stats(self.cbf_ms)},
                "counts": {
                    "truth_samples": int(t.size),
                    "states": self.states,
                    "frames": self.diag_frames,
                    "frames_answered": self.answered_frames,
                    "frames_with_target": self.target_frames,
                    "frames_pose_dead_reckoned": self.dead_reckoned_frames,
                    "commands": int(self.last_control_counters.get("commands", 0)),
                    "commands_accepted": int(counters.get("accepted", 0)),
                    "commands_rejected": {k[9:]: v for k, v in counters.items() if k.startswith("rejected_")},
                    "dropouts": int(counters.get("dropouts", 0)),
                    "watchdog_trips": int(counters.get("watchdog_trips", 0)),
                    "realtime_slipped_ms": counters.get("realtime_slipped_ms"),
                    "control": self.last_control_counters,
                    "monitor_decode_errors": dict(self.decode_errors),
                    "flags": dict(sorted(self.flags.items())),
                },
                "cbf_changed_fraction": (self.cbf_changed / self.answered_frames)
                if self.answered_frames
                else 0.0,
                "latency_ms": {k: _p50_p99(v) for k, v in self._lat.items()},
                "final_camera_speed_mps": _speed(self.last_state.get("camera_twist")),
                "unseen_frames": {k: dict(sorted(c.items())) for k, c in sorted(self.unseen.items())},
                "sim_time_s": self.t,
                "finished": self.finished.is_set(),
                "watchdog": {
                    "tripped": self.watchdog_trip_t is not None,
                    "trip_t_s": self.watchdog_trip_t,
                    "stopped_t_s": self.watchdog_stopped_t,
                    "final_state": self.last_state.get("watchdog"),
                    "final_camera_twist": self.last_state.get("camera_twist"),
                },
                "events": list(self.events),
                "perception_diag": self.perception_diag,
                "series": {
                    "t": [round(x, 4) for x in self._series_t],
                    "distance_px": {
                        k: [None if math.isnan(x) else round(x, 3) for x in v]
                        for k, v in self._series_d.items()
                    },
                },
            }
        if extra:
            out.update(extra)
        return out

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
