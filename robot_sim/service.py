"""``sightline robot``: the MuJoCo FR3 service over Zenoh (``--driver franka``: the real FR3, franka_service.py).

Subscribes to ``control/cmd``; publishes ``robot/state`` every 10 ms of sim time (100 Hz),
``robot/truth`` every 2 ms (500 Hz), ``robot/world`` once per camera period, ``robot/events``; holds the
liveliness token ``alive/robot``. Fields: docs/protocol.md, section ``robot``.

Clocks:
- ``lockstep``: publish the world of frame k (stamp = sim time) and wait (wall clock, at most
  ``--lockstep-timeout`` s) for a command whose ``frame_stamp_ns`` equals that stamp; apply it and advance
  one camera period. No answer in time -> count a dropout and advance anyway with what the robot has
  (the watchdog runs on sim time, so three missing answers stop the robot as in real time).
- ``realtime``: the sim is paced by the wall clock; commands are applied as they arrive.
Every stamp is sim time in lockstep; in realtime the wall-clock instant the sim time stands for.

At the end of the scenario (``--duration`` or the scenario's ``duration_s`` of sim time) the service
publishes a ``finished`` event and exits 0; SIGTERM/SIGINT end it cleanly (event ``stopped``).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

from common.errors import DecodeError
from common.lifecycle import stop_on_signals
from common.modes import Clock
from common.rig import RIG_PRESETS
from common.scenario import scenario_for_run
from common.wire import protocol
from common.wire.qos import data_qos
from common.wire.session import add_zenoh_args, config_from_args, keys_from_args, set_low_latency_runtime
from robot_sim.link import RobotLink
from robot_sim.sim import STEP_NS, Simulation

log = logging.getLogger("sightline.robot")
TRUTH_EVERY = 2  # physics steps between truth messages (500 Hz)
STATE_EVERY = 10  # physics steps between state messages (100 Hz)
# realtime: a sim further behind the wall clock than this skips the difference (counted as a slip), so its
# stamps never lag the wall clock by more (a starved process must not make every frame look stale)
MAX_BEHIND_NS = 50_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="three-static", help="shipped scenario name or TOML file")
    parser.add_argument("--clock", choices=Clock.values(), default=Clock.REALTIME.value)
    parser.add_argument(
        "--lockstep-timeout",
        type=float,
        default=1.0,
        metavar="S",
        help="lockstep: wall-clock wait for the answer to a frame before a dropout [s]",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="sim time to run [s] (default: the scenario's duration_s)",
    )
    parser.add_argument(
        "--start-wait",
        type=float,
        default=5.0,
        metavar="S",
        help="wait up to S s of wall time for a subscriber of robot/world before starting",
    )
    parser.add_argument("--seed", type=int, default=None, help="run seed (default: the scenario's)")
    parser.add_argument(
        "--rig", choices=RIG_PRESETS, default=None, help="replace the scenario's [rig] by a preset"
    )
    parser.add_argument("--driver", choices=("sim", "franka"), default="sim", help="MuJoCo sim or a real FR3")
    parser.add_argument("--robot-ip", default=None, metavar="IP", help="franka: FCI address of the FR3")
    parser.add_argument("--dry-run", action="store_true", help="franka: connect and stream state, never move")
    parser.add_argument(
        "--dynamics-factor", type=float, default=0.2, help="franka: velocity/acceleration/jerk scale (0..1]"
    )
    parser.add_argument(
        "--no-realtime",
        action="store_true",
        help="franka: allow a kernel without PREEMPT_RT (not for motion)",
    )
    add_zenoh_args(parser)


class RobotNode:
    """Zenoh plumbing around a :class:`Simulation`. The sim is only touched from the thread calling spin."""

    def __init__(self, session, keys, sim: Simulation, lockstep_timeout_s: float = 1.0):
        import zenoh

        self.session, self.keys, self.sim = session, keys, sim
        self.lockstep_timeout_s = lockstep_timeout_s
        self.stop = threading.Event()
        qos = data_qos(sim.clock)  # lockstep: nothing dropped (common/wire/qos.py)
        self.world_pub = session.declare_publisher(
            keys.robot_world, express=True, priority=zenoh.Priority.REAL_TIME, **qos
        )
        self.truth_pub = session.declare_publisher(keys.robot_truth, **qos)
        # control/cmd in, robot/state + robot/events out, alive/robot
        self.link = RobotLink(session, keys, qos=qos)

    # --- publishing -----------------------------------------------------------------------------
    def _publish_tick(self, sim: Simulation) -> None:
        if sim.steps % TRUTH_EVERY == 0:
            self.truth_pub.put(protocol.pack(sim.truth_message()))
        if sim.steps % STATE_EVERY == 0:
            self.link.publish_state(self._state())

    def _state(self) -> dict:
        msg = self.sim.state_message()
        self.link.add_counters(msg["counters"])  # commands dropped before validation
        return msg

    def _flush_events(self) -> None:
        while self.sim.events:
            self.link.publish_event(self.sim.events.pop(0))

    def event(self, name: str, detail="") -> None:
        self.sim._event(name, detail)
        self._flush_events()

    def _drain(self) -> None:
        """Apply every queued command (validated; rejections counted and reported)."""
        for payload in self.link.pending():
            self.sim.receive_command(payload)

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not self.stop.is_set():
            if self.world_pub.matching_status.matching:
                time.sleep(0.2)  # let the other declarations (our cmd subscriber) propagate too
                return True
            time.sleep(0.02)
        return False

    # --- loops ------------------------------------------------------------------------------------
    def spin_lockstep(self) -> None:
        sim = self.sim
        self._publish_tick(sim)
        while not sim.finished and not self.stop.is_set():
            world = sim.world_message()
            stamp = world["stamp_ns"]
            self.world_pub.put(protocol.pack(world))
            deadline = time.monotonic() + self.lockstep_timeout_s
            answered = False
            while not self.stop.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                payload = self.link.wait(min(remaining, 0.1))
                if payload is None:
                    continue
                try:
                    msg = protocol.unpack(payload)
                except DecodeError:
                    sim.handle_command(payload)  # counted as malformed
                    continue
                sim.receive_command(msg)  # takes effect command_latency after its stamp (rig model)
                if msg.get("frame_stamp_ns") == stamp:  # answered (even if the robot rejected it)
                    answered = True
                    break
            self._drain()  # anything else that arrived meanwhile
            if not answered and not self.stop.is_set():
                sim.count_dropout()
            self._flush_events()
            sim.camera_period_step(self._publish_tick)
            self._flush_events()

    def spin_realtime(self) -> None:
        sim = self.sim
        t0 = time.monotonic_ns() - sim.time_ns
        sim.start_wall_clock()
        self._publish_tick(sim)
        while not sim.finished and not self.stop.is_set():
            self._drain()
            behind = time.monotonic_ns() - t0 - sim.time_ns
            if behind > MAX_BEHIND_NS:  # starved: skip the lost wall time instead of living in the past
                slip = behind - STEP_NS
                t0 += slip
                sim.slip_wall_clock(slip)
                behind = STEP_NS
            if behind < STEP_NS:
                time.sleep(max(STEP_NS - behind, 0) * 1e-9)
                continue
            for _ in range(min(behind // STEP_NS, 20)):  # catch up in bounded chunks
                if sim.time_ns >= sim.frame_due_ns(sim.frame_index):
                    self.world_pub.put(protocol.pack(sim.world_message()))
                sim.step(1)
                self._publish_tick(sim)
            self._flush_events()

    def spin(self, clock: str) -> None:
        (self.spin_lockstep if clock == Clock.LOCKSTEP else self.spin_realtime)()
        if self.sim.finished:
            self.link.publish_state(self._state())
            detail = {"t": self.sim.time_s, "counters": self.sim.counters(), "frames": self.sim.frame_index}
            self.event("finished", detail)
        else:
            self.event("stopped", "signal")

    def close(self) -> None:
        self.link.close()
        for ent in (self.world_pub, self.truth_pub):
            try:
                ent.undeclare()
            except Exception:  # already gone with the session
                pass


def run(args: argparse.Namespace) -> int:
    import zenoh

    scenario = scenario_for_run(args.scenario, args.seed, args.rig)
    if args.driver == "franka":  # the real arm: same keys, gate and watchdog (robot_sim/franka_service.py)
        from robot_sim.franka_service import run_franka

        return run_franka(args, scenario)
    if args.duration is not None:
        if not args.duration > 0:
            raise SystemExit("sightline robot: --duration must be > 0")
        scenario = scenario.replace(duration_s=float(args.duration))
    sim = Simulation(scenario, clock=args.clock)
    set_low_latency_runtime()
    session = zenoh.open(config_from_args(args))
    node = RobotNode(session, keys_from_args(args), sim, args.lockstep_timeout)

    stop_on_signals(node.stop)
    try:
        if not node.wait_for_subscribers(args.start_wait):
            log.warning(
                "no subscriber of %s after %.1f s; starting anyway", node.keys.robot_world, args.start_wait
            )
        node.event(
            "started", {"scenario": scenario.name, "clock": args.clock, "duration_s": scenario.duration_s}
        )
        log.info("robot: %s, %s clock, %.1f s", scenario.name, args.clock, scenario.duration_s)
        node.spin(args.clock)
    finally:
        node.close()
        time.sleep(0.05)  # let the last samples leave
        session.close()
        log.warning("robot done at t=%.3f s: %s", sim.time_s, sim.counters())
    return 0
