"""`sightline control` over real Zenoh sessions on loopback: commands answer frames, bad frames are counted.

The ControlNode runs on its own session (peer, tcp/127.0.0.1, multicast off) in a thread; the test
publishes feature frames (72-byte records + 16-byte attachment) from a second session, as the edge does.
"""

import threading
import time

import numpy as np
import pytest

from common.scenario import load_scenario
from common.tags import matrix_to_quat
from common.wire import protocol
from common.wire.features import TagRecord, encode_attachment, encode_frame
from common.wire.keys import Keys
from common.wire.session import build_config, free_tcp_port
from control_host.core import ControlCore
from control_host.service import ControlNode

SCENARIO = load_scenario("one-static")
KEYS = Keys("svctest")


def _target_record(capture_ns: int, shift_px: float = 0.0) -> TagRecord:
    """Tag 0 facing the camera 0.8 m ahead, its corners projected (plus an image shift)."""
    intr = SCENARIO.intrinsics
    h = SCENARIO.target.size_m / 2
    pts = np.array([[-h, -h, 0.8], [h, -h, 0.8], [h, h, 0.8], [-h, h, 0.8]])
    corners = intr.project(pts) + shift_px
    R = np.diag([1.0, -1.0, -1.0])  # tag z towards the camera, tag y up = image -y
    return TagRecord.from_arrays(0, capture_ns, corners, (0.0, 0.0, 0.8), matrix_to_quat(R))


@pytest.fixture(scope="module")
def loop():
    import zenoh

    p_ctl, p_edge = free_tcp_port(), free_tcp_port()
    ctl_session = zenoh.open(build_config("peer", [f"tcp/127.0.0.1:{p_edge}"], [f"tcp/127.0.0.1:{p_ctl}"]))
    edge = zenoh.open(build_config("peer", [f"tcp/127.0.0.1:{p_ctl}"], [f"tcp/127.0.0.1:{p_edge}"]))
    node = ControlNode(ctl_session, KEYS, ControlCore(SCENARIO, "ibvs"), clock="lockstep")
    thread = threading.Thread(target=node.spin, daemon=True)
    thread.start()
    cmds, diags = [], []
    subs = [
        edge.declare_subscriber(
            KEYS.control_cmd, lambda s: cmds.append(protocol.unpack(s.payload.to_bytes()))
        ),
        edge.declare_subscriber(
            KEYS.control_diag, lambda s: diags.append(protocol.unpack(s.payload.to_bytes()))
        ),
    ]
    pub = edge.declare_publisher(KEYS.perception_features)
    deadline = time.monotonic() + 10
    while not list(edge.liveliness().get(KEYS.liveliness("control"), timeout=0.5)):
        assert time.monotonic() < deadline, "no control liveliness token"
    time.sleep(0.3)
    yield pub, cmds, diags, node
    node.stop.set()
    thread.join(5)
    for s in subs:
        s.undeclare()
    node.close()
    ctl_session.close()
    edge.close()


def _wait(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not pred():
        time.sleep(0.01)
    return pred()


def test_frames_are_answered_and_bad_frames_counted_not_answered(loop):
    pub, cmds, diags, node = loop
    t0 = 1_000_000_000
    period = 33_333_333
    for k in range(3):  # valid frames, frame_seq 1..3
        cap = t0 + k * period
        pub.put(encode_frame([_target_record(cap, 30.0)]), attachment=encode_attachment(k + 1, cap))
    assert _wait(lambda: len(cmds) == 3)
    assert [c["frame_stamp_ns"] for c in cmds] == [t0, t0 + period, t0 + 2 * period]
    assert [c["seq"] for c in cmds] == [1, 2, 3] and len({c["session"] for c in cmds}) == 1
    assert all(c["controller"] == "ibvs" and len(c["twist"]) == 6 for c in cmds)
    assert np.linalg.norm(cmds[0]["twist"]) > 0  # it servoes towards the desired corners

    cap = t0 + 3 * period
    pub.put(b"\x00" * 71, attachment=encode_attachment(4, cap))  # bad_length
    bad = bytearray(encode_frame([_target_record(cap)]))
    bad[12:16] = np.float32(np.nan).tobytes()  # first corner u = NaN
    pub.put(bytes(bad), attachment=encode_attachment(5, cap))  # non_finite
    pub.put(encode_frame([_target_record(cap)]))  # no attachment: bad_attachment
    cap = t0 + 10 * period
    pub.put(encode_frame([_target_record(cap)]), attachment=encode_attachment(10, cap))  # seq gap 6..9
    assert _wait(lambda: len(cmds) == 4)
    time.sleep(0.2)
    assert len(cmds) == 4  # none of the bad frames got a command
    assert cmds[-1]["frame_stamp_ns"] == cap and cmds[-1]["seq"] == 4
    assert _wait(lambda: diags and diags[-1]["frame_stamp_ns"] == cap)
    counters = diags[-1]["counters"]
    assert counters["rejected_bad_length"] == 1
    assert counters["rejected_non_finite"] == 1
    assert counters["rejected_bad_attachment"] == 1
    assert counters["missed"] == 4  # frame_seq 6, 7, 8, 9 never arrived
    assert counters["frames"] == 7 and counters["commands"] == 4


def test_heartbeat_frame_without_target_is_answered_with_prediction_then_zero(loop):
    pub, cmds, _diags, _node = loop
    n0 = len(cmds)
    t0 = 5_000_000_000
    pub.put(encode_frame([_target_record(t0, 30.0)]), attachment=encode_attachment(100, t0))
    for k in range(1, 25):  # empty frames (heartbeats) for 0.8 s > target_timeout_s
        cap = t0 + k * 33_333_333
        pub.put(b"", attachment=encode_attachment(100 + k, cap))
    assert _wait(lambda: len(cmds) == n0 + 25)
    flags = [c["flags"] for c in cmds[n0:]]
    assert "target_predicted" in flags[1]
    assert "target_lost" in flags[-1] and cmds[-1]["twist"] == [0.0] * 6


def test_rendered_frame_with_two_target_tags_is_flagged_and_not_servoed_on(loop):
    # the edge's real detector on a rendered image holding two tags with the target's id: both are
    # reported, and the control host answers with a zero twist flagged duplicate_target (over Zenoh)
    from perception_edge.detect import TagDetector
    from perception_edge.render import TagRenderer
    from perception_edge.scene import facing_rotation
    from perception_edge.world import WorldView, camera_tag

    pub, cmds, diags, node = loop
    intr, size = SCENARIO.intrinsics, SCENARIO.target.size_m
    sizes = {t.id: t.size_m for t in SCENARIO.tags}

    def frame(xs):
        tags = [
            camera_tag(0, size, facing_rotation(0.2, 0.1), (x, 0.02, 0.8), np.eye(3), np.zeros(3)) for x in xs
        ]
        image = TagRenderer(seed=1).render(WorldView(0, 0, intr, tuple(tags)))
        return TagDetector(sizes).detect(image, intr)

    n0 = len(cmds)
    t0 = 20_000_000_000
    twins = frame([-0.12, 0.12])
    assert [d.tag_id for d in twins] == [0, 0]
    pub.put(encode_frame([d.to_record(t0) for d in twins]), attachment=encode_attachment(200, t0))
    assert _wait(lambda: len(cmds) == n0 + 1)
    assert cmds[-1]["twist"] == [0.0] * 6 and "duplicate_target" in cmds[-1]["flags"]
    one = frame([0.05])
    cap = t0 + 33_333_333
    pub.put(encode_frame([d.to_record(cap) for d in one]), attachment=encode_attachment(201, cap))
    assert _wait(lambda: len(cmds) == n0 + 2)
    assert np.linalg.norm(cmds[-1]["twist"]) > 0 and "duplicate_target" not in cmds[-1]["flags"]
    assert _wait(lambda: diags and diags[-1].get("frame_stamp_ns") == cap)
    assert diags[-1]["counters"]["duplicate_frames"] == 1
    assert "rejected_duplicate_id" not in diags[-1]["counters"]  # decoded, then judged by the core


def test_lockstep_waits_for_the_robot_state_of_a_frame_that_came_first():
    """Lockstep with a live robot (its liveliness token up): a frame that overtook the robot/state of its
    capture waits for that state, however late it comes, and is anchored with it (not dead-reckoned)."""
    import zenoh

    p_ctl, p_rob = free_tcp_port(), free_tcp_port()
    ctl_session = zenoh.open(build_config("peer", [f"tcp/127.0.0.1:{p_rob}"], [f"tcp/127.0.0.1:{p_ctl}"]))
    rob = zenoh.open(build_config("peer", [f"tcp/127.0.0.1:{p_ctl}"], [f"tcp/127.0.0.1:{p_rob}"]))
    token = rob.liveliness().declare_token(KEYS.liveliness("robot"))
    node = ControlNode(ctl_session, KEYS, ControlCore(SCENARIO, "ibvs"), clock="lockstep")
    thread = threading.Thread(target=node.spin, daemon=True)
    thread.start()
    diags = []
    sub = rob.declare_subscriber(
        KEYS.control_diag, lambda s: diags.append(protocol.unpack(s.payload.to_bytes()))
    )
    features, states = (
        rob.declare_publisher(KEYS.perception_features),
        rob.declare_publisher(KEYS.robot_state),
    )
    try:
        assert node.robot_alive.wait(10.0)
        assert _wait(lambda: list(rob.liveliness().get(KEYS.liveliness("control"), timeout=0.5)), 10.0)
        time.sleep(0.3)  # the control's subscribers reach this session
        cap = 2_000_000_000
        features.put(encode_frame([_target_record(cap, 30.0)]), attachment=encode_attachment(1, cap))
        time.sleep(0.5)  # the frame is waiting for its state
        assert not diags
        R = np.diag([1.0, -1.0, -1.0])
        state = {"stamp_ns": cap, "camera": {"p": [0.4, 0.0, 0.5], "q": list(matrix_to_quat(R))}}
        states.put(protocol.pack(state | {"camera_twist": [0.0] * 6}))
        assert _wait(lambda: diags)
        assert diags[0]["camera_pose_stamp_ns"] == cap
        assert diags[0]["counters"]["state_timeouts"] == 0
    finally:
        node.stop.set()
        thread.join(5)
        for ent in (sub, features, states, token):
            ent.undeclare()
        node.close()
        ctl_session.close()
        rob.close()
