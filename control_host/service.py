"""``sightline control``: the control host service, a thin Zenoh adapter around :class:`ControlCore`.

perception/features (72-byte records + 16-byte attachment) -> ControlCore.on_frame -> control/cmd and
control/diag. robot/state (100 Hz) feeds a CameraPoseTrack: each frame gets the camera pose at its capture
time (the object map's anchor, control_host/object_map.py). Every start draws a random session id; ``seq`` grows by one per command. A frame that
cannot be decoded is counted by reason (``bad_length``, ``non_finite``, ``unknown_id``, ...), logged
(rate-limited) and not answered: an undecodable frame never turns into a command.

Clocks: in ``lockstep`` the frames carry sim time, so "now" is the frame's own capture time and the
command's stamp equals it; in ``realtime`` "now" is the wall clock, the MPC runs in its own thread, and if
frames stop for ``target_timeout_s`` the service commands zero at the camera rate (the robot's watchdog
is the second line).
"""

from __future__ import annotations

import argparse
import logging
import queue
import random
import threading
import time

import numpy as np

from common.errors import DecodeError
from common.lifecycle import stop_on_signals
from common.modes import Clock, Controller
from common.rig import RIG_PRESETS
from common.scenario import scenario_for_run
from common.wire import protocol
from common.wire.features import FrameDecoder, attachment_published_ns, decode_attachment
from common.wire.qos import data_qos
from common.wire.session import add_zenoh_args, config_from_args, keys_from_args, set_low_latency_runtime
from control_host.camera_pose import CameraPoseTrack
from control_host.core import ControlCore

log = logging.getLogger("sightline.control")
# lockstep with a live robot (its liveliness token is up): the robot published the state of a frame's capture
# before the frame, so the service waits for it; only a lost state ends the wait (counted: state_timeouts)
LOCKSTEP_STATE_TIMEOUT_S = 10.0  # [s] of wall time
# lockstep without a live robot (states replayed from a bag, or none): a short wait, then dead reckoning
REPLAY_STATE_WAIT_S = 0.2  # [s] of wall time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="three-static", help="shipped scenario name or TOML file")
    parser.add_argument("--controller", choices=Controller.values(), default=Controller.HIERARCHICAL.value)
    parser.add_argument("--clock", choices=Clock.values(), default=Clock.REALTIME.value)
    parser.add_argument(
        "--max-runtime", type=float, default=None, metavar="S", help="exit after S s of wall time"
    )
    parser.add_argument("--seed", type=int, default=None, help="run seed (default: the scenario's)")
    parser.add_argument(
        "--rig", choices=RIG_PRESETS, default=None, help="replace the scenario's [rig] by a preset"
    )
    add_zenoh_args(parser)


class ControlNode:
    """Zenoh plumbing: subscribe, decode, call the core, publish. ``spin`` runs until ``stop`` is set."""

    def __init__(self, session, keys, core: ControlCore, clock: str):
        import zenoh

        self.session, self.keys, self.core, self.clock = session, keys, core, clock
        self.session_id = random.SystemRandom().randrange(1, 2**31)
        self.seq = 0
        self.known_ids = set(core.sizes)
        # repeated ids reach the core, which flags them and holds (ControlCore: duplicate_target)
        self.decoder = FrameDecoder(known_ids=self.known_ids, allow_duplicates=True)
        self.frames_in = 0
        self.frames_missed = 0  # gaps in the edge's frame_seq (or Zenoh miss notifications)
        self.superseded = 0  # realtime: frames skipped because a newer one was already waiting
        self.commands = 0
        self.dropped: dict[str, int] = {}  # frames the core dropped, by reason (stale_frame, out_of_order)
        self._drop_warned = 0.0  # monotonic time of the last drop warning [s]
        self._last_frame_seq: int | None = None
        self._last_capture_ns: int | None = None
        self._last_frame_wall = time.monotonic()
        self.zenoh_missed = 0  # misses reported by Zenoh (advanced publishers with miss detection)
        self.state_timeouts = 0  # lockstep: frames whose capture's robot/state never came (dead-reckoned)
        self.robot_alive = threading.Event()  # the robot's liveliness token is up
        self._q: queue.Queue = queue.Queue()
        self.stop = threading.Event()
        self.cmd_pub = session.declare_publisher(
            keys.control_cmd,
            express=True,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self.diag_pub = session.declare_publisher(keys.control_diag, **data_qos(clock))
        self.sub, self._miss_listener = self._subscribe(keys.perception_features)
        self.poses = CameraPoseTrack()
        self.state_sub = session.declare_subscriber(keys.robot_state, self._on_state)
        self.robot_sub = session.liveliness().declare_subscriber(
            keys.liveliness("robot"), self._on_robot_token, history=True
        )
        self.token = session.liveliness().declare_token(keys.liveliness("control"))

    def _subscribe(self, key: str):
        """Advanced subscriber with a sample-miss listener when available, else a plain one."""

        def on_sample(sample) -> None:
            att = sample.attachment
            self._q.put((sample.payload.to_bytes(), None if att is None else att.to_bytes(), time.time_ns()))

        try:
            import zenoh.ext as zext

            sub = zext.declare_advanced_subscriber(self.session, key, on_sample)
            listener = sub.sample_miss_listener(self._on_miss)
            return sub, listener
        except Exception as exc:  # older zenoh or unstable API missing: the seq gaps still count misses
            log.info("advanced subscriber unavailable (%s); using a plain subscriber", exc)
            return self.session.declare_subscriber(key, on_sample), None

    def _on_state(self, sample) -> None:
        """robot/state -> camera pose track (malformed states are counted there, never raised)."""
        try:
            msg = protocol.unpack(sample.payload.to_bytes())
        except DecodeError:
            self.poses.rejected += 1
            return
        self.poses.add_state(msg)

    def _on_robot_token(self, sample) -> None:
        import zenoh

        (self.robot_alive.set if sample.kind == zenoh.SampleKind.PUT else self.robot_alive.clear)()

    def _on_miss(self, miss) -> None:
        self.zenoh_missed += int(miss.nb)
        log.warning("zenoh reports %d missed feature frame(s)", miss.nb)

    # -- main loop --------------------------------------------------------------------------------------
    def spin(self, max_runtime_s: float | None = None) -> None:
        end = None if max_runtime_s is None else time.monotonic() + max_runtime_s
        while not self.stop.is_set() and (end is None or time.monotonic() < end):
            try:
                item = self._q.get(timeout=self.core.frame_period_s)
            except queue.Empty:
                self._idle()
                continue
            if self.clock == Clock.REALTIME:
                while True:  # answer only the newest frame; older ones are already late
                    try:
                        newer = self._q.get_nowait()
                    except queue.Empty:
                        break
                    self.superseded += 1
                    item = newer
            self.handle(*item)

    def handle(self, payload: bytes, attachment: bytes | None, received_wall_ns: int | None = None) -> None:
        self.frames_in += 1
        try:  # the frame sequence counts misses even when the payload itself is rejected
            self._count_gap(decode_attachment(attachment)[0])
        except DecodeError:
            pass
        decoded = self.decoder.decode(payload, attachment)
        if decoded is None:
            err = self.decoder.last_error
            n = self.decoder.rejected[err.reason]
            if n <= 5 or n % 100 == 0:
                log.warning("rejected feature frame (%s, %d so far): %s", err.reason, n, err.detail)
            self._publish_diag(
                {
                    "stamp_ns": time.time_ns(),
                    "controller": self.core.controller,
                    "flags": [f"rejected_{err.reason}"],
                }
            )
            return
        _frame_seq, capture_ns, records = decoded
        published_ns = attachment_published_ns(attachment)
        if self.clock == Clock.LOCKSTEP:
            # sim time: the frame reaches the host when the edge published it (rig latency), at once
            now_ns = received_ns = capture_ns if published_ns is None else published_ns
        else:
            received_ns = received_wall_ns or time.time_ns()
            now_ns = time.time_ns()
        if self.clock == Clock.LOCKSTEP:
            self._wait_for_state(capture_ns)
        # realtime: the states that came since the capture say what the camera did meanwhile (a lagging host
        # answers 150-300 ms after it); lockstep: the robot waits at the capture, there are none
        latest = self.poses.newest(now_ns) if self.clock == Clock.REALTIME else None
        out = self.core.on_frame(records, capture_ns, now_ns, self.poses.at(capture_ns), latest)
        if not out.publish:
            self._count_drop(out.flags, (now_ns - capture_ns) * 1e-9)
        diag = out.diag
        if out.publish:
            self._last_capture_ns = capture_ns
            self._last_frame_wall = time.monotonic()
            sent_ns = now_ns if self.clock == Clock.LOCKSTEP else time.time_ns()
            self._send(out.twist, sent_ns, capture_ns, list(out.flags))
            # latency breakdown (monitor: latency_ms): capture -> published -> received -> command
            diag = diag.with_latency(published_ns, received_ns, sent_ns)
        self._publish_diag(diag.to_wire())

    def _wait_for_state(self, capture_ns: int) -> None:
        """Lockstep: block until the robot/state of this capture's 10 ms period is in the track, whichever
        of it and the frame arrived first, so the pose (and the run) does not depend on the machine's load.
        A live robot always sent it before the frame (a state that never comes is counted and logged); a
        replay without a robot may not have it (short wait)."""
        if self.robot_alive.is_set():
            if not self.poses.wait_for(capture_ns, LOCKSTEP_STATE_TIMEOUT_S):
                self.state_timeouts += 1
                log.warning(
                    "no robot/state for the frame captured at %.3f s after %.0f s (%d so far): dead-reckoned",
                    capture_ns * 1e-9,
                    LOCKSTEP_STATE_TIMEOUT_S,
                    self.state_timeouts,
                )
        elif len(self.poses):
            self.poses.wait_for(capture_ns, REPLAY_STATE_WAIT_S)

    def _count_drop(self, flags: tuple[str, ...], age_s: float) -> None:
        """Count a dropped frame and warn while it happens (the first, then at most once a second)."""
        reason = flags[0] if flags else "dropped"
        n = self.dropped[reason] = self.dropped.get(reason, 0) + 1
        now = time.monotonic()
        if n > 1 and now - self._drop_warned < 1.0:
            return
        self._drop_warned = now
        hint = ""
        if reason == "stale_frame":
            hint = (
                f" (frame age {age_s:.3f} s > estimator.stale_frame_s {self.core.est.stale_frame_s:g} s; "
                f"clock {self.clock}: a replay with recorded stamps needs --clock lockstep, "
                "or replay without --keep-stamps)"
            )
        log.warning("dropped %d feature frame(s) as %s so far, %d answered%s", n, reason, self.commands, hint)

    def _count_gap(self, frame_seq: int) -> None:
        if self._last_frame_seq is not None and frame_seq > self._last_frame_seq + 1:
            self.frames_missed += frame_seq - self._last_frame_seq - 1
        if self._last_frame_seq is None or frame_seq > self._last_frame_seq:
            self._last_frame_seq = frame_seq

    def _idle(self) -> None:
        """Realtime only: frames stopped -> command zero (once per frame period while it lasts)."""
        if self.clock != Clock.REALTIME or self._last_capture_ns is None:
            return
        if time.monotonic() - self._last_frame_wall > self.core.est.target_timeout_s:
            self._send(np.zeros(6), time.time_ns(), self._last_capture_ns, ["no_frames"])

    def _send(self, twist: np.ndarray, stamp_ns: int, frame_stamp_ns: int, flags: list[str]) -> None:
        self.seq += 1
        msg = {
            "session": self.session_id,
            "seq": self.seq,
            "stamp_ns": int(stamp_ns),
            "frame_stamp_ns": int(frame_stamp_ns),
            "twist": [float(v) for v in twist],
            "controller": self.core.controller,
            "flags": flags,
        }
        self.cmd_pub.put(protocol.pack(msg))
        self.commands += 1

    def _publish_diag(self, diag: dict) -> None:
        body = dict(diag)
        body["counters"] = {
            "frames": self.frames_in,
            "commands": self.commands,
            "missed": self.frames_missed,
            "superseded": self.superseded,
            "zenoh_missed": self.zenoh_missed,
            "states_rejected": self.poses.rejected,
            "state_timeouts": self.state_timeouts,
            "duplicate_frames": self.core.duplicate_frames,
            **{f"dropped_{k}": v for k, v in self.dropped.items()},
            **{f"rejected_{k}": v for k, v in self.decoder.rejected.items()},
        }
        self.diag_pub.put(protocol.pack(body))

    def close(self) -> None:
        ents = (
            self._miss_listener,
            self.sub,
            self.state_sub,
            self.robot_sub,
            self.token,
            self.cmd_pub,
            self.diag_pub,
        )
        for ent in ents:
            try:
                if ent is not None:
                    ent.undeclare()
            except Exception:  # already gone with the session
                pass
        self.core.close()


def run(args: argparse.Namespace) -> int:
    import zenoh

    scenario = scenario_for_run(args.scenario, args.seed, args.rig)
    core = ControlCore(scenario, args.controller, mpc_threaded=(args.clock == Clock.REALTIME))
    core.prebuild()  # before the liveliness token: the launcher starts the robot once we are ready
    set_low_latency_runtime()
    session = zenoh.open(config_from_args(args))
    node = ControlNode(session, keys_from_args(args), core, args.clock)

    stop_on_signals(node.stop)
    log.info("control %s on %s, session %d", args.controller, scenario.name, node.session_id)
    try:
        node.spin(args.max_runtime)
    finally:
        node.close()
        session.close()
        log.warning(
            "control done: frames %d, commands %d, missed %d, superseded %d, dropped %s, rejected %s",
            node.frames_in,
            node.commands,
            node.frames_missed,
            node.superseded,
            node.dropped,
            dict(node.decoder.rejected),
        )
    return 0
