"""Deploy profiles, the router and the relay over real Zenoh sessions and sockets on loopback (no root)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import types

import pytest

zenoh = pytest.importorskip("zenoh")

from common.ops.netcheck_lab import scenario_override_file  # noqa: E402
from common.ops.netcheck_report import probe_report  # noqa: E402
from common.ops.netcheck_watch import _cut_details, stop_time_ms  # noqa: E402
from common.ops.relay import Impairment, UdpRelay, start_in_thread  # noqa: E402
from common.scenario import load_scenario  # noqa: E402
from common.wire.session import build_config, free_tcp_port  # noqa: E402

DEPLOY = __import__("pathlib").Path(__file__).resolve().parents[3] / "deploy"
FEATURES, CMD = "sightline/fr3/perception/features", "sightline/fr3/control/cmd"


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("role", ["robot", "control", "edge", "router"])
def test_deploy_profiles_load_and_keep_multicast_off(role):
    conf = zenoh.Config.from_file(str(DEPLOY / f"{role}.json5"))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    if role in ("control", "edge", "router"):
        assert json.loads(conf.get_json("transport/unicast/max_links")) == 2


def test_features_take_the_udp_link_and_commands_the_tcp_link():
    """The control/edge profiles: best-effort features on the rel=0 UDP link, reliable puts on TCP.

    The UDP link goes through a relay whose counter tells which link carried what.
    """
    tcp, udp = free_tcp_port(), _free_udp_port()
    relay = UdpRelay(("127.0.0.1", 0), ("127.0.0.1", udp), Impairment())
    start_in_thread(relay)
    control_conf = build_config(
        None, [], [f"tcp/127.0.0.1:{tcp}?rel=1", f"udp/127.0.0.1:{udp}?rel=0"], str(DEPLOY / "control.json5")
    )
    control_conf.insert_json5("connect/endpoints", "[]")
    edge_conf = build_config(
        None,
        [f"tcp/127.0.0.1:{tcp}?rel=1", f"udp/127.0.0.1:{relay.listen[1]}?rel=0"],
        [],
        str(DEPLOY / "edge.json5"),
    )
    got = {FEATURES: 0, CMD: 0}
    try:
        with zenoh.open(control_conf) as control, zenoh.open(edge_conf) as edge:
            for key in got:
                control.declare_subscriber(key, lambda s, k=key: got.__setitem__(k, got[k] + 1))
            deadline = time.monotonic() + 5.0
            while len(edge.info.links()) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert sorted(str(lk.reliability) for lk in edge.info.links()) == [
                "Reliability.BEST_EFFORT",
                "Reliability.RELIABLE",
            ]
            time.sleep(0.3)
            before = relay.stats["forwarded"]
            feat = edge.declare_publisher(FEATURES, reliability=zenoh.Reliability.BEST_EFFORT)
            for _ in range(20):
                feat.put(bytes(72))
                time.sleep(0.005)
            time.sleep(0.3)
            via_udp_features = relay.stats["forwarded"] - before
            before = relay.stats["forwarded"]
            cmd = edge.declare_publisher(CMD, reliability=zenoh.Reliability.RELIABLE)
            for _ in range(20):
                cmd.put(b"x")
                time.sleep(0.005)
            time.sleep(0.3)
            via_udp_cmds = relay.stats["forwarded"] - before
    finally:
        relay.stop()
    assert got[FEATURES] == 20 and got[CMD] == 20
    assert via_udp_features >= 20  # every feature frame crossed the UDP relay
    assert via_udp_cmds <= 2  # commands did not (a keep-alive may)


def test_router_forwards_between_clients_and_logs_them(tmp_path):
    port = free_tcp_port()
    log = tmp_path / "router.log"
    with open(log, "w") as out:
        router = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "common.app.cli",
                "router",
                "-l",
                f"tcp/127.0.0.1:{port}",
                "--duration",
                "20",
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 15
        while "up;" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        got = []
        conf = lambda: build_config("client", [f"tcp/127.0.0.1:{port}"], [])  # noqa: E731
        with zenoh.open(conf()) as a, zenoh.open(conf()) as b:
            a.declare_subscriber(CMD, lambda s: got.append(s.payload.to_bytes()))
            token = b.liveliness().declare_token("sightline/fr3/alive/control")
            time.sleep(0.5)
            for i in range(3):
                b.put(CMD, str(i).encode())
            time.sleep(0.5)
            token.undeclare()
            time.sleep(0.3)
        assert got == [b"0", b"1", b"2"]
        text = log.read_text()
        assert text.count("connected: client") >= 2
        assert "service alive: sightline/fr3/alive/control" in text
    finally:
        router.terminate()
        router.wait(timeout=10)


def test_udp_relay_delays_jitters_and_duplicates():
    import threading

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(0.5)
    arrivals: list[tuple[int, float]] = []

    def receive() -> None:  # stamp on arrival, in its own thread
        while True:
            try:
                data = sink.recv(64)
            except TimeoutError:
                return
            arrivals.append((int.from_bytes(data, "little"), time.monotonic()))

    relay = UdpRelay(
        ("127.0.0.1", 0), sink.getsockname(), Impairment(delay_ms=20, jitter_ms=5, duplicate_pct=20), 3
    )
    start_in_thread(relay)
    rx = threading.Thread(target=receive)
    rx.start()
    src = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = {}
    try:
        for i in range(50):
            sent[i] = time.monotonic()
            src.sendto(i.to_bytes(4, "little"), relay.listen)
            time.sleep(0.002)
        rx.join(timeout=5.0)
    finally:
        relay.stop()
    delays = sorted((t - sent[i]) * 1e3 for i, t in arrivals)
    assert delays[0] >= 14.9  # never early: delay - jitter
    assert 17.0 <= delays[len(delays) // 2] <= 30.0
    assert len(arrivals) == 50 + relay.stats["duplicated"] and relay.stats["duplicated"] > 0
    order = [i for i, _ in arrivals]
    assert order != sorted(order)  # 10 ms of jitter over 2 ms spacing reorders


def test_impairment_rejects_jitter_above_delay():
    with pytest.raises(ValueError, match="jitter"):
        Impairment(delay_ms=5, jitter_ms=10)


def test_probe_report_counts_loss_duplicates_and_latency():
    rows = [(0, 0, 1_000_000), (1, 0, 2_000_000), (1, 0, 2_500_000), (3, 0, 4_000_000)]
    r = probe_report(rows)
    assert r["frames_received"] == 3 and r["frames_lost"] == 1 and r["duplicates"] == 1
    assert r["feature_latency_ms"]["max"] == 4.0


def test_stop_time_is_the_first_state_after_which_the_camera_stays_still():
    cut = 1_000_000_000
    states = [
        (cut - 10_000_000, 0.1, 0.1),
        (cut + 50_000_000, 0.05, 0.0),
        (cut + 120_000_000, 0.0, 0.0),
        (cut + 130_000_000, 0.01, 0.0),
        (cut + 150_000_000, 0.0, 0.0),
        (cut + 160_000_000, 0.0, 0.0),
    ]
    assert stop_time_ms(states, cut) == 150.0
    assert stop_time_ms(states[:2], cut) is None


def test_a_stop_is_also_timed_on_the_robots_clock_without_the_cpu_time_it_lost():
    """Robot states every 10 ms of sim time; 80 ms after the cut its process froze for 60 ms (counted)."""
    cut = 1_000_060_040  # [ns], 0.06 ms after a state: the stop time rounds down, before its own state
    watch = types.SimpleNamespace(states=[], slipped_ms=[], sim_s=[], watchdog=[], zero_cmd_stamps=[])
    watch.tracking_cmd_stamps = []
    for k in range(30):  # sim time 0.9 s + 10 ms k; stamps = epoch + sim time, + the slip once it happened
        slipped = 60.0 if k >= 18 else 0.0
        stamp = 40 + int(1e9 * 0.9 + 1e7 * k + 1e6 * slipped)
        moving = k < 22
        watch.states.append((stamp, 0.02 if moving else 0.0, 0.0))
        watch.slipped_ms.append((stamp, slipped))
        watch.sim_s.append((stamp, 0.9 + 0.01 * k))
    d = _cut_details(watch, cut, [cut - 20_000_000])
    assert stop_time_ms(watch.states, cut) == 179.9  # wall clock: includes the 60 ms freeze
    assert d["robot_slipped_after_cut_ms"] == 60.0
    assert d["robot_stop_after_cut_sim_ms"] == 120.0  # sim time from the last state before the cut


def test_scenario_override_file_merges_and_validates(tmp_path):
    path = scenario_override_file(
        "three-static", {"control": {"estimator": {"target_timeout_s": 0.1}}}, 4.0, tmp_path
    )
    sc = load_scenario(path)
    assert sc.duration_s == 4.0 and sc.control.estimator.target_timeout_s == 0.1
    base = load_scenario("three-static")
    assert [o.id for o in sc.occluders] == [o.id for o in base.occluders]
    assert sc.control.d_min_px == base.control.d_min_px


def test_network_thread_callback_runs_on_zenohs_network_threads():
    """``network_thread_callback``: every sample arrives, in order, on Zenoh's own threads (not Python-made
    ones; the default runtime may use more than one rx worker, so not necessarily a single thread)."""
    import threading

    from common.wire.session import network_thread_callback

    port = free_tcp_port()
    seen: list[tuple[bytes, int, bool]] = []
    with (
        zenoh.open(build_config("peer", [], [f"tcp/127.0.0.1:{port}"])) as sub_side,
        zenoh.open(build_config("peer", [f"tcp/127.0.0.1:{port}"], [])) as pub_side,
    ):
        sub_side.declare_subscriber(
            FEATURES,
            network_thread_callback(
                lambda s: seen.append(
                    (
                        s.payload.to_bytes(),
                        threading.get_ident(),
                        isinstance(threading.current_thread(), threading._DummyThread),
                    )
                )
            ),
        )
        pub = pub_side.declare_publisher(FEATURES)
        deadline = time.monotonic() + 5.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        for i in range(20):
            pub.put(bytes([i]) * 72)
            time.sleep(0.002)
        deadline = time.monotonic() + 2.0
        while len(seen) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert [p for p, _, _ in seen] == [bytes([i]) * 72 for i in range(20)]
    assert threading.get_ident() not in {t for _, t, _ in seen}
    assert all(foreign for _, _, foreign in seen)  # Zenoh's own thread, with a kept thread state
