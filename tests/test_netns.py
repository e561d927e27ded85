"""Separate hosts in network namespaces: the lab itself, the impairments, and the loop under impairment.

Needs root and ``ip netns`` (skipped with the reason otherwise); loss tests also need nftables. Every
service runs in its own namespace and talks over the veth links only (see common/netns.py,
common/netcheck.py). Runs are short (scenario override files in a tmp dir) to keep this file's share of
the suite within ~3 minutes.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from common.netns import NetnsLab, list_lab_namespaces, netns_unavailable_reason, nft_unavailable_reason
from common.scenario import load_scenario

pytestmark = pytest.mark.netns

_REASON = netns_unavailable_reason()
needs_netns = pytest.mark.skipif(_REASON is not None, reason=f"network namespaces unavailable: {_REASON}")
_NFT = nft_unavailable_reason()
needs_nft = pytest.mark.skipif(_NFT is not None, reason=f"no loss injection: {_NFT}")

SENDER = textwrap.dedent(
    """
    import struct, sys, time, zenoh
    from common.transport import build_config
    conf = build_config("peer", sys.argv[1].split(","), [])
    conf.insert_json5("transport/unicast/max_links", "2")
    with zenoh.open(conf) as s:
        pub = s.declare_publisher("sightline/fr3/perception/features", express=True,
                                  reliability=zenoh.Reliability.BEST_EFFORT)
        deadline = time.monotonic() + 20.0  # wait for the UDP link, else best effort falls back to TCP
        while len(s.info.links()) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        for i in range(int(sys.argv[2])):
            pub.put(bytes(288), attachment=struct.pack("<QQ", i, time.time_ns()))
            time.sleep(0.01)
        time.sleep(0.3)
    """
)


@pytest.fixture(scope="module")
def lab():
    if _REASON is not None:
        pytest.skip(f"network namespaces unavailable: {_REASON}")
    with NetnsLab(("edge", "control", "robot")) as lab:
        yield lab
    assert not [ns for ns in list_lab_namespaces() if ns.startswith(f"sightline{lab.owner}-")]


def _probe_frames(lab: NetnsLab, tmp_path, n: int, relay_args: list[str] | None) -> list:
    """Send n frames edge -> probe in the control host (via a relay when given); returns probe rows."""
    from common.procs import ProcessGroup

    c, b = lab.ip("control"), lab.bridge_ip
    out = tmp_path / "rows.json"
    spec = {
        "listen": [f"tcp/{c}:7457?rel=1", f"udp/{c}:7458?rel=0"],
        "key": "sightline/fr3/perception/features",
        "alive": "sightline/fr3/alive/netprobe",
        "out": str(out),
    }
    endpoints = [
        f"tcp/{c}:7457?rel=1",
        f"udp/{b}:17458?rel=0" if relay_args is not None else f"udp/{c}:7458?rel=0",
    ]
    with ProcessGroup(tmp_path / "logs") as pg:
        probe = pg.spawn(
            "probe",
            lab.exec_argv("control", [sys.executable, "-m", "common.netcheck", "--probe", json.dumps(spec)]),
        )
        if relay_args is not None:
            pg.spawn(
                "relay",
                [
                    sys.executable,
                    "-m",
                    "common.relay",
                    "--listen",
                    f"{b}:17458",
                    "--upstream",
                    f"{c}:7458",
                    *relay_args,
                ],
            )
        time.sleep(1.0)
        sender = pg.spawn(
            "sender", lab.exec_argv("edge", [sys.executable, "-c", SENDER, ",".join(endpoints), n])
        )
        sender.popen.wait(timeout=60)
        probe.stop()
    return json.loads(out.read_text())


def test_lab_is_removed_even_when_the_body_fails():
    if _REASON is not None:
        pytest.skip(f"network namespaces unavailable: {_REASON}")
    with pytest.raises(RuntimeError, match="boom"), NetnsLab(("a", "b"), subnet_id=251) as lab:
        assert len(list_lab_namespaces()) >= 2
        raise RuntimeError("boom")
    assert not [ns for ns in list_lab_namespaces() if ns in {h.ns for h in lab.hosts.values()}]
    assert subprocess.run(["ip", "link", "show", lab.bridge], capture_output=True).returncode != 0


@needs_netns
def test_labs_of_dead_processes_are_cleaned_up():
    from common.netns import cleanup_stale

    dead = subprocess.Popen(["true"])
    dead.wait()  # a pid that no longer exists
    ns = f"sightline{dead.pid}-orphan"
    subprocess.run(["ip", "netns", "add", ns], check=True)
    try:
        assert ns in cleanup_stale()
        assert ns not in list_lab_namespaces()
    finally:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


@needs_netns
def test_hosts_are_isolated_except_over_the_veth_links(lab):
    code = "import socket,sys; s=socket.socket(); s.settimeout(1); sys.exit(s.connect_ex((sys.argv[1], 9)))"
    # the control host's own loopback is not the edge's; its veth address is reachable (refused = reached)
    r = lab.ns_run("edge", [sys.executable, "-c", code, lab.ip("control")], check=False)
    assert r.returncode == 111  # ECONNREFUSED from the control host's kernel
    r = lab.ns_run("edge", [sys.executable, "-c", code, "10.201.254.99"], check=False)
    assert r.returncode != 111  # no route / unreachable: nothing else exists


@needs_netns
def test_features_cross_namespaces_over_zenoh_udp(lab, tmp_path):
    rows = _probe_frames(lab, tmp_path, 100, relay_args=None)
    seqs = {r[0] for r in rows}
    assert len(seqs) >= 95
    lat_ms = np.array([r[2] - r[1] for r in rows]) / 1e6
    assert np.median(lat_ms) < 10.0


@needs_netns
def test_relay_adds_delay_and_jitter(lab, tmp_path):
    rows = _probe_frames(lab, tmp_path, 150, relay_args=["--delay-ms", "20", "--jitter-ms", "5"])
    lat_ms = np.array([r[2] - r[1] for r in rows]) / 1e6
    assert len(rows) >= 140
    assert lat_ms.min() >= 14.5  # 20 - 5 ms, minus nothing: the relay never sends early
    assert 18.0 <= np.median(lat_ms) <= 30.0
    assert np.percentile(lat_ms, 90) - np.percentile(lat_ms, 10) >= 4.0  # it jitters


@needs_netns
@needs_nft
def test_nftables_ingress_loss_drops_the_requested_fraction(lab, tmp_path):
    lab.set_ingress_drop("control", 30.0, "udp dport 7458")
    try:
        rows = _probe_frames(lab, tmp_path, 200, relay_args=None)
        dropped = lab.dropped_packets("control")
    finally:
        lab.clear_ingress_drop("control")
    got = len({r[0] for r in rows}) / 200
    assert 0.55 <= got <= 0.85, got
    assert dropped is not None and dropped >= 30


# ---------------------------------------------------------------- the loop across namespaced hosts
def _netcheck(lab, tmp_path, ended_by: str = "finished", **kw) -> dict:
    from common.netcheck import NetcheckOptions, run_netcheck

    report = run_netcheck(NetcheckOptions(log_dir=str(tmp_path / "run"), **kw), lab=lab)
    assert report["ended_by"] == ended_by, report
    return report


@needs_netns
@pytest.mark.slow
def test_three_static_hierarchical_across_three_hosts(lab, tmp_path):
    """Lockstep (deterministic, as the closed-loop tests): the closed-loop margins hold across hosts."""
    r = _netcheck(lab, tmp_path, clock="lockstep")
    assert r["sim_time_s"] >= 14.9
    for oid, d in r["min_distance_px"].items():
        assert d >= r["d_min_px"] - 1.0, (oid, d)
    assert r["final_feature_error_px"] <= 5.0
    assert r["frames_lost"] == 0 and r["dropouts"] == 0


@needs_netns
@needs_nft
@pytest.mark.slow
def test_ten_percent_feature_loss_keeps_the_margin(lab, tmp_path):
    r = _netcheck(lab, tmp_path, loss_pct=10.0, duration_s=8.0)
    assert r["udp_link"] and r["direct_path_blocked"]
    assert r["impairment"]["loss_method"] == "nftables netdev ingress"
    assert 4.0 <= r["frames_lost_pct"] <= 18.0, r["frames_lost_pct"]  # the loss really happened
    for oid, d in r["min_distance_px"].items():
        assert d >= r["d_min_px"] - 2.0, (oid, d)


@needs_netns
@needs_nft  # nftables keeps the edge from reaching the control host around the relay
@pytest.mark.slow
def test_twenty_ms_delay_with_jitter_keeps_the_margin(lab, tmp_path):
    r = _netcheck(lab, tmp_path, delay_ms=20.0, jitter_ms=5.0, duration_s=8.0)
    assert r["udp_link"] and r["direct_path_blocked"]
    assert r["relay_forwarded"]["control"] >= 0.9 * r["frames_received"]  # every frame took the relay
    assert r["feature_latency_ms"]["p50"] >= 18.0  # the delay really happened (capture -> control host)
    assert r["capture_to_command_ms"]["p50"] >= 18.0
    for oid, d in r["min_distance_px"].items():
        assert d >= r["d_min_px"] - 2.0, (oid, d)


@needs_netns
@pytest.mark.slow
def test_cutting_the_feature_link_stops_the_robot_within_200_ms(lab, tmp_path):
    r = _netcheck(lab, tmp_path, cut_after_s=3.0, duration_s=4.5)
    assert r["cut_at_s"] is not None
    assert r["robot_stop_after_cut_ms"] is not None and r["robot_stop_after_cut_ms"] <= 200.0, r
    # and the control host, seeing no frames, commands zero once the target times out (0.5 s here)
    timeout_ms = 1e3 * load_scenario("three-static").control.estimator.target_timeout_s
    assert r["control_zero_after_cut_ms"] is not None
    # counted from the last frame the control received, up to one frame period (33 ms) before the cut
    assert timeout_ms - 50.0 <= r["control_zero_after_cut_ms"] <= timeout_ms + 250.0


@needs_netns
@pytest.mark.slow
def test_killing_and_restarting_the_control_host_resumes_control(lab, tmp_path):
    # the restarted control needs ~5 s to start here (imports, MPC build), more under load: the run ends
    # 2 s after its first command, at the latest at 40 s of sim
    r = _netcheck(lab, tmp_path, "resumed", kill_control_at_s=2.0, duration_s=40.0, end_after_resume_s=2.0)
    assert r["control_sessions"] == 2  # the restarted controller (new session id) ...
    assert r["control_resumed_after_kill_s"] is not None
    assert r["commands_accepted"] - r["commands_accepted_at_restart"] >= 20  # ... is obeyed by the robot
    assert r["watchdog_trips"] >= 1  # and meanwhile the watchdog stopped the arm
