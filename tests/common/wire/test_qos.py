"""common/wire/qos.py over real Zenoh sessions on loopback: with the lockstep QoS a subscriber that cannot keep
up loses nothing (the run stays a function of scenario and seed); with the realtime QoS the same burst is
dropped in part rather than stalling the publisher."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from common.wire.qos import data_qos
from common.wire.session import build_config, free_tcp_port

BURST = 5_000  # samples put back to back
PAYLOAD = b"t" * 2000  # about a robot/truth sample with its world poses [bytes]
SLOW_S = 0.0002  # the subscriber's time per sample [s]: it needs >= 1 s for the burst, the puts take ~0.05 s


def _burst_to_a_slow_subscriber(clock: str) -> int:
    port = free_tcp_port()
    got = []
    done = threading.Event()

    def on_sample(sample) -> None:
        got.append(len(sample.payload.to_bytes()))
        if sample.attachment is not None:
            done.set()
        time.sleep(SLOW_S)

    with (
        zenoh.open(build_config("peer", listen=[f"tcp/127.0.0.1:{port}"])) as pub_session,
        zenoh.open(build_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as sub_session,
    ):
        sub_session.declare_subscriber("qos/test", on_sample)
        probe = []
        probe_sub = sub_session.declare_subscriber("qos/probe", lambda s: probe.append(1))
        probe_pub = pub_session.declare_publisher("qos/probe")
        end = time.monotonic() + 10.0
        while not probe and time.monotonic() < end:  # until the subscriptions have propagated
            probe_pub.put(b"?")
            time.sleep(0.02)
        probe_sub.undeclare()
        assert probe, "the two sessions never connected"
        pub = pub_session.declare_publisher("qos/test", **data_qos(clock))
        for _ in range(BURST - 1):
            pub.put(PAYLOAD)
        pub.put(PAYLOAD, attachment=b"last")  # under DROP it may be one of those dropped
        end = time.monotonic() + 30.0
        seen = -1
        while not done.is_set() and len(got) != seen and time.monotonic() < end:
            seen = len(got)  # until the last arrived, or nothing more came for 1 s
            done.wait(1.0)
        time.sleep(0.2)
        return len(got)


def test_lockstep_data_publishers_lose_nothing_to_a_slow_subscriber():
    assert _burst_to_a_slow_subscriber("lockstep") == BURST


def test_realtime_data_publishers_drop_rather_than_stall():
    assert _burst_to_a_slow_subscriber("realtime") < BURST


def test_each_clock_has_its_congestion_control_and_nothing_else_is_a_clock():
    assert data_qos("realtime") == {"congestion_control": zenoh.CongestionControl.DROP}
    assert data_qos("lockstep") == {"congestion_control": zenoh.CongestionControl.BLOCK}
    with pytest.raises(ValueError, match="clock"):
        data_qos("sometimes")
