"""The robot's end of the Zenoh link, shared by the simulated (service.py) and the real FR3 (franka_service.py).

``control/cmd`` samples go into a bounded queue: the Zenoh thread only enqueues, the robot's loop
decodes and validates them (the CommandGate, robot_sim/watchdog.py) when it takes them. A full queue
drops the sample and counts it (``rejected_queue_full`` in robot/state's counters: commands lost before
validation). The link also owns the ``robot/state`` and ``robot/events`` publishers and the liveliness
token ``alive/robot``; what goes into the messages is each robot's.
"""

from __future__ import annotations

import queue
from collections.abc import Iterator

from common.wire import protocol

MAX_QUEUE = 256  # commands buffered between the Zenoh thread and the robot's loop


class RobotLink:
    """Command intake, state/events publishers and liveliness of one robot on a Zenoh session."""

    def __init__(self, session, keys, max_queue: int = MAX_QUEUE, qos: dict | None = None):
        """``qos``: publisher options of robot/state and robot/events (common/wire/qos.py data_qos)."""
        self.commands: queue.Queue[bytes] = queue.Queue(max_queue)
        self.overflow = 0  # commands dropped because the queue was full
        self.state_pub = session.declare_publisher(keys.robot_state, **(qos or {}))
        self.events_pub = session.declare_publisher(keys.robot_events, **(qos or {}))
        self.sub = session.declare_subscriber(keys.control_cmd, self._on_cmd)
        self.token = session.liveliness().declare_token(keys.liveliness("robot"))

    def _on_cmd(self, sample) -> None:  # Zenoh thread: only enqueue
        try:
            self.commands.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            self.overflow += 1

    def pending(self) -> Iterator[bytes]:
        """Every command payload queued now, oldest first."""
        while True:
            try:
                yield self.commands.get_nowait()
            except queue.Empty:
                return

    def wait(self, timeout_s: float) -> bytes | None:
        """The next command payload, waiting up to ``timeout_s`` [s]; None if none came."""
        try:
            return self.commands.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def add_counters(self, counters: dict) -> dict:
        """``counters`` with ``rejected_queue_full`` once a command was dropped (robot/state)."""
        if self.overflow:
            counters["rejected_queue_full"] = self.overflow
        return counters

    def publish_state(self, msg: dict) -> None:
        self.state_pub.put(protocol.pack(msg))

    def publish_event(self, msg: dict) -> None:
        self.events_pub.put(protocol.pack(msg))

    def close(self) -> None:
        for ent in (self.token, self.sub, self.state_pub, self.events_pub):
            try:
                ent.undeclare()
            except Exception:  # already gone with the session
                pass
