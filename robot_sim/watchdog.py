"""Command validation and the command watchdog, like the real robot's.

A command (``control/cmd`` message) is *valid* when it decodes, its twist has 6 finite numbers, its
linear speed |v| <= max_linear_speed [m/s] and angular speed |omega| <= max_angular_speed [rad/s], its
stamp is not stale (now - stamp_ns <= stale_s, and at most future_s ahead of now), and its seq is newer
than the last accepted seq of the same session (a new session id — a restarted controller — is
accepted). Anything else is rejected and counted under ``rejected_<reason>``; it is never applied.

Watchdog (all times on the sim clock, also in lockstep): no valid command for watchdog_s ->
state "stopping" (the controller brakes the joints at a bounded deceleration) -> "stopped" (holding)
once every joint speed is below STOPPED_SPEED. A new valid command resumes tracking ("ok").
Before the first command the robot holds its start configuration ("stopped", no trip counted).

Shared by the simulated robot (robot_sim/sim.py) and the FR3 driver (robot_sim/franka.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.errors import DecodeError
from common.wire.protocol import finite_floats, unpack

STOPPED_SPEED = 1e-3  # every |dq| below this -> stopped [rad/s]
WATCHDOG_OK, WATCHDOG_STOPPING, WATCHDOG_STOPPED = "ok", "stopping", "stopped"


@dataclass(frozen=True)
class Command:
    twist: tuple[float, ...]  # camera frame [m/s, rad/s]
    session: int
    seq: int
    stamp_ns: int  # send time [ns]
    frame_stamp_ns: int  # capture time of the answered frame [ns]
    controller: str = ""


class CommandGate:
    """Validates commands and counts accepted/rejected ones per reason."""

    def __init__(
        self, max_linear_speed: float, max_angular_speed: float, stale_s: float = 0.1, future_s: float = 0.05
    ):
        self.max_lin = max_linear_speed  # [m/s]
        self.max_ang = max_angular_speed  # [rad/s]
        self.stale_ns = int(stale_s * 1e9)
        self.future_ns = int(future_s * 1e9)
        self.last_seq: dict[int, int] = {}
        self.session: int | None = None
        self.counters: dict[str, int] = {"accepted": 0}

    def _reject(self, reason: str) -> None:
        key = f"rejected_{reason}"
        self.counters[key] = self.counters.get(key, 0) + 1

    def check_twist(self, twist) -> str | None:
        """Reason the twist is invalid, or None."""
        try:
            tw = finite_floats(twist, "twist", 6)
        except DecodeError as exc:
            return exc.reason
        if math.hypot(*tw[:3]) > self.max_lin or math.hypot(*tw[3:]) > self.max_ang:
            return "over_speed"
        return None

    def accept_payload(self, payload: bytes, now_ns: int) -> tuple[Command | None, str | None]:
        """Decode and validate a wire command. Returns (command, None) or (None, reason) (counted)."""
        try:
            msg = unpack(payload, ("session", "seq", "stamp_ns", "twist"))
        except DecodeError as exc:
            self._reject(exc.reason)
            return None, exc.reason
        return self.accept(msg, now_ns)

    def accept(self, msg: dict, now_ns: int) -> tuple[Command | None, str | None]:
        """Validate a decoded command map against the clock ``now_ns`` [ns]."""
        reason = None
        session, seq, stamp = msg.get("session"), msg.get("seq"), msg.get("stamp_ns")
        frame_stamp = msg.get("frame_stamp_ns", stamp)
        if not all(
            isinstance(x, int) and not isinstance(x, bool) for x in (session, seq, stamp, frame_stamp)
        ):
            reason = "bad_field"
        else:
            reason = self.check_twist(msg.get("twist"))
            if reason is None:
                if now_ns - stamp > self.stale_ns:
                    reason = "stale"
                elif stamp - now_ns > self.future_ns:
                    reason = "future"
                elif session in self.last_seq and seq <= self.last_seq[session]:
                    reason = "old_seq"
        if reason is not None:
            self._reject(reason)
            return None, reason
        self.last_seq[session] = seq
        self.session = session
        self.counters["accepted"] += 1
        ctrl = msg.get("controller", "")
        return Command(
            tuple(float(x) for x in msg["twist"]),
            session,
            seq,
            stamp,
            frame_stamp,
            ctrl if isinstance(ctrl, str) else "",
        ), None

    def count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1


def command_gate(robot) -> CommandGate:
    """The gate of a robot (the scenario's ``[robot]`` limits): the same for the sim and the FR3 driver."""
    return CommandGate(robot.max_linear_speed, robot.max_angular_speed, stale_s=max(robot.watchdog_s, 0.1))


class Watchdog:
    """State machine ok -> stopping -> stopped, on the sim clock [s]."""

    def __init__(self, timeout_s: float):
        self.timeout_s = timeout_s
        self.state = WATCHDOG_STOPPED
        self.last_valid_s: float | None = None
        self.trips = 0

    def feed(self, t_s: float) -> None:
        self.last_valid_s = t_s
        self.state = WATCHDOG_OK

    def expired(self, t_s: float) -> bool:
        """True exactly when the watchdog trips now (ok -> stopping)."""
        if (
            self.state == WATCHDOG_OK
            and self.last_valid_s is not None
            and t_s - self.last_valid_s > self.timeout_s
        ):
            self.state = WATCHDOG_STOPPING
            self.trips += 1
            return True
        return False

    def mark_stopped(self) -> None:
        self.state = WATCHDOG_STOPPED
