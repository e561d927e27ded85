"""robot_sim/link.py: the robot's command intake over real Zenoh sessions on loopback: commands queue in
order, a full queue drops and counts, state/events go out, the liveliness token is declared."""

from __future__ import annotations

import time

import zenoh

from common.wire.keys import Keys
from common.wire.protocol import pack, unpack
from common.wire.session import build_config, free_tcp_port
from robot_sim.link import RobotLink

KEYS = Keys("link")


def _wait(pred, timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def _until_received(send, got: list) -> bool:
    """Send until the subscriber got one (the subscription may still be propagating)."""
    return _wait(lambda: bool(got) or send() or False)


def test_commands_queue_overflow_counts_and_state_goes_out():
    port = free_tcp_port()
    robot = zenoh.open(build_config("peer", listen=[f"tcp/127.0.0.1:{port}"]))
    controller = zenoh.open(build_config("peer", connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        link = RobotLink(robot, KEYS, max_queue=3)
        states, events = [], []
        controller.declare_subscriber(KEYS.robot_state, lambda s: states.append(unpack(s.payload.to_bytes())))
        controller.declare_subscriber(
            KEYS.robot_events, lambda s: events.append(unpack(s.payload.to_bytes()))
        )
        cmd = controller.declare_publisher(KEYS.control_cmd)
        assert _wait(lambda: cmd.matching_status.matching)
        assert link.wait(0.05) is None  # nothing sent yet
        for seq in range(1, 6):
            cmd.put(pack({"seq": seq}))
        assert _wait(lambda: link.overflow == 2)  # 3 queued, 2 dropped before validation
        assert [unpack(p)["seq"] for p in link.pending()] == [1, 2, 3]
        assert list(link.pending()) == []
        cmd.put(pack({"seq": 6}))
        got = link.wait(2.0)
        assert got is not None and unpack(got)["seq"] == 6
        assert link.add_counters({"accepted": 6}) == {"accepted": 6, "rejected_queue_full": 2}
        assert _until_received(lambda: link.publish_state({"t": 1.0}), states)
        assert _until_received(lambda: link.publish_event({"event": "x"}), events)
        assert states[0]["t"] == 1.0 and events[0]["event"] == "x"
        replies = controller.liveliness().get(KEYS.liveliness("robot"))
        assert [str(r.ok.key_expr) for r in replies] == [str(KEYS.liveliness("robot"))]
        link.close()
    finally:
        controller.close()
        robot.close()


def test_no_counter_until_a_command_is_dropped():
    robot = zenoh.open(build_config("peer", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]))
    try:
        link = RobotLink(robot, KEYS)
        assert link.add_counters({"accepted": 0}) == {"accepted": 0}
        link.close()
    finally:
        robot.close()
