"""``sightline robot --driver franka --robot-ip IP``: the FR3 on the same keys as the simulated robot.

Subscribes to ``control/cmd``; publishes ``robot/state`` at 100 Hz from the real joint state and
``robot/events``; holds ``alive/robot``. Commands pass the same :class:`CommandGate` and
:class:`Watchdog` as the sim's (robot_sim/watchdog.py, built from the scenario's ``[robot]`` limits),
on the wall clock. There is no ``robot/world`` or ``robot/truth``: the world is real, the edge sees it
through a camera source (``sightline perception --source realsense``).

``--dry-run``: connect, stream state, validate and count commands, move nothing. After a reflex
(``robot_error`` event) commands are counted as ``refused_robot_error`` until the driver is restarted.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from common.lifecycle import stop_on_signals
from common.tags import matrix_to_quat
from common.wire.session import config_from_args, keys_from_args
from robot_sim.franka import DriverError, FrankaArm
from robot_sim.link import RobotLink
from robot_sim.watchdog import STOPPED_SPEED, WATCHDOG_OK, WATCHDOG_STOPPING, Watchdog, command_gate

log = logging.getLogger("sightline.robot.franka")
STATE_PERIOD_S = 0.01  # robot/state at 100 Hz [s]


class FrankaNode:
    def __init__(self, session, keys, arm: FrankaArm, robot_spec, dry_run: bool):
        self.session, self.keys, self.arm, self.dry_run = session, keys, arm, dry_run
        self.gate, self.watchdog = command_gate(robot_spec), Watchdog(robot_spec.watchdog_s)
        self.stop = threading.Event()
        self.applied = np.zeros(6)
        self.faulted = False  # a reflex / motion error happened
        self.link = RobotLink(session, keys)  # control/cmd in, robot/state + robot/events out, alive/robot

    def event(self, name: str, detail="") -> None:
        self.link.publish_event(
            {"t": time.time(), "stamp_ns": time.time_ns(), "event": name, "detail": detail}
        )

    def _drain(self, state) -> None:
        for payload in self.link.pending():
            cmd, reason = self.gate.accept_payload(payload, time.time_ns())
            if cmd is None:
                self.event("command_rejected", reason)
                continue
            self.watchdog.feed(time.monotonic())
            if self.dry_run:
                self.gate.count("refused_dry_run")
                continue
            if self.faulted:  # after a reflex nothing moves until the operator restarts the driver
                self.gate.count("refused_robot_error")
                continue
            self.arm.send_twist(cmd.twist, state.T_O_C, self.watchdog.timeout_s)
            self.applied = np.asarray(cmd.twist)

    def _state_message(self, s) -> dict:
        c = self.link.add_counters(dict(self.gate.counters))  # + commands dropped before validation
        c["watchdog_trips"] = self.watchdog.trips
        return {
            "t": time.time(),
            "stamp_ns": time.time_ns(),
            "q": s.q.tolist(),
            "dq": s.dq.tolist(),
            "tau": s.tau.tolist(),
            "camera": {"p": s.T_O_C[:3, 3].tolist(), "q": matrix_to_quat(s.T_O_C[:3, :3]).tolist()},
            "camera_twist": s.camera_twist.tolist(),
            "applied_twist": self.applied.tolist() if self.watchdog.state == WATCHDOG_OK else [0.0] * 6,
            "watchdog": self.watchdog.state,
            "driver": "franka-dry-run" if self.dry_run else "franka",
            "counters": c,
        }

    def spin(self) -> None:
        wd = self.watchdog
        next_state = time.monotonic()
        while not self.stop.is_set():
            s = self.arm.state()
            self._drain(s)
            now = time.monotonic()
            if wd.expired(now):
                self.arm.stop()
                self.applied = np.zeros(6)
                self.event("watchdog_trip", f"no valid command for {wd.timeout_s:.3f} s")
            elif wd.state == WATCHDOG_STOPPING and float(np.max(np.abs(s.dq))) < STOPPED_SPEED:
                wd.mark_stopped()
            error = self.arm.poll() if self.arm.moving else None
            if error:  # a reflex: the arm stopped itself; no automatic recovery (the operator decides)
                self.faulted = True
                wd.mark_stopped()
                self.applied = np.zeros(6)
                self.event("robot_error", error)
                log.error("FR3 motion error: %s", error)
            if now >= next_state:
                self.link.publish_state(self._state_message(s))
                next_state += STATE_PERIOD_S
            time.sleep(max(0.0, min(0.002, next_state - time.monotonic())))

    def close(self) -> None:
        self.link.close()


def run_franka(args, scenario) -> int:
    import zenoh

    if not args.robot_ip:
        raise DriverError("--driver franka needs --robot-ip IP (the FCI address of the FR3's control box)")
    arm = FrankaArm(args.robot_ip, scenario.robot.camera_mount, args.dynamics_factor, not args.no_realtime)
    session = zenoh.open(config_from_args(args))
    node = FrankaNode(session, keys_from_args(args), arm, scenario.robot, args.dry_run)
    stop_on_signals(node.stop)
    try:
        node.event("started", {"driver": "franka", "robot_ip": args.robot_ip, "dry_run": args.dry_run})
        log.warning("FR3 at %s up%s", args.robot_ip, " (dry run: no motion)" if args.dry_run else "")
        node.spin()
    except DriverError:
        arm.stop()
        raise
    finally:
        if arm.moving:
            arm.stop()
        node.event("stopped", "signal")
        node.close()
        time.sleep(0.05)
        session.close()
    return 0
