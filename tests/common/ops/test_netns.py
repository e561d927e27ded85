"""Separate hosts in network namespaces: the lab itself, the impairments, and the loop under impairment.

Needs root and ``ip netns`` (skipped with the reason otherwise); loss tests also need nftables. Every
service runs in its own namespace and talks over the veth links only (see common/ops/netns.py,
common/ops/netcheck.py). Runs are short (scenario override files in a tmp dir) to keep this file's share of
the suite within ~3 minutes.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass

import numpy as np
import pytest

from common.ops.netcheck_lab import realtime_scheduling
from common.ops.netns import (
    IngressRule,
    NetnsLab,
    list_lab_namespaces,
    netns_unavailable_reason,
    nft_unavailable_reason,
)
from common.ops.netproof import check_delay, check_jitter, check_loss
from common.ops.relay import read_report as read_relay_report
from common.scenario import load_scenario

pytestmark = pytest.mark.netns

_REASON = netns_unavailable_reason()
needs_netns = pytest.mark.skipif(_REASON is not None, reason=f"network namespaces unavailable: {_REASON}")
_NFT = nft_unavailable_reason()
needs_nft = pytest.mark.skipif(_NFT is not None, reason=f"no loss injection: {_NFT}")

SENDER = textwrap.dedent(
    """
    import json, os, struct, sys, time, zenoh
    from common.wire.session import build_config
    endpoints, n, ready, go, period = sys.argv[1].split(","), int(sys.argv[2]), *sys.argv[3:5], float(sys.argv[5])
    conf = build_config("peer", endpoints, [])
    conf.insert_json5("transport/unicast/max_links", str(len(endpoints)))
    with zenoh.open(conf) as s:
        # BLOCK, not the services' DROP: a starved sender waits (it left up to 17 of 200 unsent at load 12)
        pub = s.declare_publisher("sightline/fr3/perception/features", express=True,
                                  reliability=zenoh.Reliability.BEST_EFFORT,
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        want_udp = sum(e.startswith("udp/") for e in endpoints)
        def links():
            return [(str(lk.dst), str(lk.reliability)) for lk in s.info.links()]
        def udp_up():
            return sum(lk.reliability == zenoh.Reliability.BEST_EFFORT for lk in s.info.links()) >= want_udp
        deadline = time.monotonic() + 20.0
        while not (len(links()) >= len(endpoints) and udp_up()) and time.monotonic() < deadline:
            time.sleep(0.05)
        if not udp_up():  # never send over a fallback link: the test would measure the wrong path
            sys.exit(f"the UDP link did not come up in 20 s; links: {links()}")
        time.sleep(0.3)
        open(ready, "w").write(json.dumps(links()))
        deadline = time.monotonic() + 30.0
        while not os.path.exists(go) and time.monotonic() < deadline:  # the test sets the impairment
            time.sleep(0.01)
        def udp_out():  # datagrams this host's kernel sent (per namespace)
            rows = [x.split() for x in open("/proc/net/snmp") if x.startswith("Udp:")]
            return int(rows[1][rows[0].index("OutDatagrams")])
        out0 = udp_out()
        for i in range(n):
            pub.put(bytes(288), attachment=struct.pack("<QQ", i, time.time_ns()))
            time.sleep(period)
        if not udp_up():
            sys.exit(f"the UDP link went down while sending; links: {links()}")
        time.sleep(0.3)
        # 183-200 datagrams for 200 frames at load ~12 before SCHED_RR (none queued, no send errors)
        print(f"the kernel sent {udp_out() - out0} datagrams for {n} frames", flush=True)
    """
)


@pytest.fixture(scope="module")
def lab():
    if _REASON is not None:
        pytest.skip(f"network namespaces unavailable: {_REASON}")
    with NetnsLab(("edge", "control", "robot")) as lab:
        yield lab
    assert not [ns for ns in list_lab_namespaces() if ns.startswith(f"sightline{lab.owner}-")]


@dataclass(frozen=True)
class ProbeRun:
    """What one edge -> control-host run of ``n`` frames gave: probe rows, nft counters, relay stats."""

    rows: list  # [(frame_seq, capture_ns, receive_ns)] as the probe in the control host got them
    counts: dict  # nft rule name -> RuleCount, at the end of the run
    relay: dict | None  # the relay's exit report (forwarded, held_ms, ...)
    links: list  # the sender's links when it started sending: [(destination locator, reliability)]
    n: int
    udp_rx: dict  # the control host's kernel UDP counters over the run (RcvbufErrors: datagrams it dropped)
    udp_tx: dict  # the edge's (OutDatagrams: datagrams that left it)

    @property
    def frames_lost_pct(self) -> float:
        return 100.0 * (self.n - len({r[0] for r in self.rows})) / self.n

    def latency_ms(self) -> np.ndarray:
        return np.array([r[2] - r[1] for r in self.rows]) / 1e6


def _probe_frames(
    lab: NetnsLab,
    tmp_path,
    n: int,
    relay_args: list[str] | None = None,
    links: tuple[str, ...] = ("tcp", "udp"),
    rules: list[IngressRule] | None = None,
    period_s: float = 0.01,
) -> ProbeRun:
    """Send n frames, one per ``period_s``, edge -> probe in the control host, over ``links`` (via a relay
    when given, under SCHED_RR: it stands for the network, which a loaded host does not slow down).

    ``rules`` (nft, control host ingress) are set once the sender's links are up (a lost handshake
    would leave the UDP link down for ~10 s: Zenoh retries the endpoint with back-off) and stay for
    the frames; their counters are read after the last frame.
    """
    from common.ops.procs import ProcessGroup

    c, b = lab.ip("control"), lab.bridge_ip
    out, ready, go = tmp_path / "rows.json", tmp_path / "ready", tmp_path / "go"
    listen = {"tcp": f"tcp/{c}:7457?rel=1", "udp": f"udp/{c}:7458?rel=0"}
    spec = {
        "listen": [listen[x] for x in links],
        "key": "sightline/fr3/perception/features",
        "alive": "sightline/fr3/alive/netprobe",
        "out": str(out),
    }
    via = {"tcp": listen["tcp"], "udp": f"udp/{b}:17458?rel=0" if relay_args is not None else listen["udp"]}
    endpoints = [via[x] for x in links]
    counts: dict = {}
    with ProcessGroup(tmp_path / "logs") as pg:
        probe = pg.spawn(
            "probe",
            lab.exec_argv(
                "control", [sys.executable, "-m", "common.ops.netcheck", "--probe", json.dumps(spec)]
            ),
        )
        if relay_args is not None:
            relay_argv = [sys.executable, "-m", "common.ops.relay", "--listen", f"{b}:17458", "--upstream"]
            pg.spawn("relay", [*realtime_scheduling(), *relay_argv, f"{c}:7458", *relay_args])
        time.sleep(1.0)
        # the sender is the test's instrument, not the system under test: SCHED_RR, not starved of CPU
        send = [
            *realtime_scheduling(),
            sys.executable,
            "-c",
            SENDER,
            ",".join(endpoints),
            n,
            ready,
            go,
            period_s,
        ]
        sender = pg.spawn("sender", lab.exec_argv("edge", send))
        try:
            deadline = time.monotonic() + 40.0
            while not ready.exists():
                assert sender.alive(), f"sender exited {sender.returncode()}: {sender.log_tail(3)}"
                assert time.monotonic() < deadline, "the sender's links did not come up"
                time.sleep(0.05)
            if rules:
                lab.set_ingress_rules("control", rules)
            udp_before = {r: _udp_counters(lab, r) for r in ("control", "edge")}
            go.touch()
            assert sender.popen.wait(timeout=60) == 0, sender.log_tail(3)
            counts = {c.rule.name: c for c in lab.ingress_counts("control")}
            udp_rx, udp_tx = (
                {k: v - udp_before[r][k] for k, v in _udp_counters(lab, r).items()}
                for r in ("control", "edge")
            )
        finally:
            lab.clear_ingress_drop("control")
        probe.stop()
        if relay_args is not None:
            pg["relay"].stop()
    relay = read_relay_report(tmp_path / "logs" / "relay.log") if relay_args is not None else None
    return ProbeRun(
        json.loads(out.read_text()), counts, relay, json.loads(ready.read_text()), n, udp_rx, udp_tx
    )


def _udp_counters(lab: NetnsLab, role: str) -> dict:
    """The kernel's UDP counters in ``role``'s namespace (/proc/net/snmp, per namespace)."""
    lines = [x.split() for x in lab.ns_run(role, ["cat", "/proc/net/snmp"]).stdout.splitlines()]
    names, values = [x for x in lines if x[0] == "Udp:"][:2]
    return {k: int(v) for k, v in zip(names[1:], values[1:], strict=True)}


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
    from common.ops.netns import cleanup_stale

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
@needs_nft  # the counters on the two ports show which link carried the frames
def test_features_cross_namespaces_over_zenoh_udp(lab, tmp_path):
    """The deploy/ topology (TCP + UDP link): best-effort frames travel on the UDP link, not TCP."""
    rules = [
        IngressRule(f"udp dport 7458 {FRAME_DATAGRAM}", 0.0, "udp-frames", accept_rest=True),
        IngressRule(f"tcp dport 7457 {FRAME_DATAGRAM}", 0.0, "tcp-frames", accept_rest=True),
        IngressRule("tcp dport 7457", 0.0, "tcp"),
    ]
    run = _probe_frames(lab, tmp_path, 100, rules=rules)
    received, udp_frames = len({r[0] for r in run.rows}), run.counts["udp-frames"].matched
    # every frame that reached the host came in its own UDP datagram, and every such datagram was delivered
    assert received == udp_frames and run.udp_rx["RcvbufErrors"] == 0, (received, run.counts, run.udp_rx)
    assert run.counts["tcp-frames"].matched == 0, run.counts  # nothing frame-sized on TCP: acks, keep-alives
    assert received >= 95, (received, run.counts, run.udp_tx)
    assert np.median(run.latency_ms()) < 10.0


@needs_netns
def test_relay_adds_delay_and_jitter(lab, tmp_path):
    # at the camera's 30 Hz: frames 10 ms apart are reordered by +-5 ms of jitter, and Zenoh drops a
    # best-effort frame that arrives after a later one (11 of 150 at load ~12, all the gaps, no inversion)
    relay = ["--delay-ms", "20", "--jitter-ms", "5"]
    run = _probe_frames(lab, tmp_path, 150, relay_args=relay, period_s=1 / 30)
    lat_ms = run.latency_ms()
    assert len(run.rows) >= 140
    assert lat_ms.min() >= 14.5  # 20 - 5 ms, minus nothing: the relay never sends early
    assert 18.0 <= np.median(lat_ms) <= 30.0
    assert np.percentile(lat_ms, 90) - np.percentile(lat_ms, 10) >= 4.0  # it jitters
    # the proof netcheck reports: the relay's own hold times, and the frames arrived through it
    held = run.relay["held_ms"]
    assert held["min"] >= 14.9 and 18.0 <= held["p50"] <= 25.0, held
    assert run.relay["forwarded"] >= len(run.rows), run.relay
    for check in (
        check_delay(20.0, held["p50"], float(np.median(lat_ms))),
        check_jitter(5.0, held["p10"], held["p90"]),
    ):
        assert check.ok, check.line


FRAME_DATAGRAM = "meta length > 300"  # [B] IP length: a frame datagram is ~346 B, keep-alives < 100 B


def _pinned_loss_rules(lab: NetnsLab, port: int, percent: float) -> list[IngressRule]:
    """Loss on the frame datagrams to ``udp dport port`` at the control host; everything else from the edge
    is dropped, so a frame that reaches the host crossed the loss rule (the edge has one UDP link only)."""
    return [
        IngressRule(f"udp dport {port} {FRAME_DATAGRAM}", percent, "feature-loss", accept_rest=True),
        IngressRule(f"udp dport {port}", 0.0, "link-control", accept_rest=True),  # keep-alives
        IngressRule(f"ip saddr {lab.ip('edge')}", 100.0, "edge-other"),
    ]


@needs_netns
@needs_nft
def test_nftables_ingress_loss_drops_the_requested_fraction(lab, tmp_path):
    # one UDP link only, loss on once it is up (a lost handshake is not resent: the UDP link stayed down)
    run = _probe_frames(lab, tmp_path, 200, links=("udp",), rules=_pinned_loss_rules(lab, 7458, 30.0))
    assert [rel for _, rel in run.links] == ["Reliability.BEST_EFFORT"], run.links
    loss = run.counts["feature-loss"]
    assert run.counts["edge-other"].matched == 0, run.counts  # nothing came by another path
    received = len({r[0] for r in run.rows})
    # the frames that reached the host's ingress all crossed the rule, and every frame it let through
    # arrived: the frames lost there are exactly the ones it dropped (one frame per datagram)
    assert received == loss.matched - loss.dropped, (received, loss, run.udp_rx)
    assert run.udp_rx["RcvbufErrors"] == 0, run.udp_rx
    # the edge's Zenoh under load ~12 did not hand 0-17 of the 200 frames to its kernel (UDP
    # OutDatagrams, no send errors): not network loss, so the fraction is of the frames on the wire
    assert loss.matched >= 150, (loss, run.udp_tx)  # enough for 30 % +- 4 sigma below
    lost_pct = 100.0 * (loss.matched - received) / loss.matched
    assert 15.0 <= lost_pct <= 45.0, lost_pct
    check = check_loss(30.0, lost_pct, loss.dropped, loss.dropped_pct, "nftables rule")
    assert check.ok, check.line


# ---------------------------------------------------------------- the loop across namespaced hosts
def _netcheck(lab, tmp_path, ended_by: str = "finished", **kw) -> dict:
    from common.ops.netcheck import run_netcheck
    from common.ops.netcheck_lab import NetcheckOptions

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
    assert r["impairment_applied"] and r["impairment"]["checks"] == []  # nothing asked, nothing to prove


@needs_netns
@needs_nft
@pytest.mark.slow
def test_ten_percent_feature_loss_keeps_the_margin(lab, tmp_path):
    r = _netcheck(lab, tmp_path, loss_pct=10.0, duration_s=8.0)
    assert r["udp_link"] and r["direct_path_blocked"]
    assert r["impairment"]["loss_method"] == "nftables netdev ingress"
    assert 4.0 <= r["frames_lost_pct"] <= 18.0, r["frames_lost_pct"]  # the loss really happened
    # ... and the proof says so: the loss rule dropped ~10 % of what it matched, nothing bypassed it
    assert r["impairment_applied"], r["impairment_failures"]
    loss = r["impairment"]["proof"]["nft"]["feature-loss"]
    assert 5.0 <= loss["dropped_pct"] <= 15.0 and r["nft_dropped_packets"] == loss["dropped_packets"], loss
    assert [c["impairment"] for c in r["impairment"]["checks"]] == ["loss", "path"]
    for oid, d in r["min_distance_px"].items():
        assert d >= r["d_min_px"] - 2.0, (oid, d)


@needs_netns
@needs_nft
@pytest.mark.slow
def test_netcheck_whose_loss_rule_misses_the_feature_path_exits_1():
    """End to end: ``sightline netcheck`` with the loss rule on a port no frame uses fails the run."""
    argv = [sys.executable, "-m", "common.app.cli", "netcheck", "--loss", "30", "--loss-port", "7459"]
    p = subprocess.run([*argv, "--duration", "2", "--json"], capture_output=True, text=True, timeout=240)
    r = json.loads(p.stdout)
    assert r["ended_by"] == "finished" and r["impairment"]["loss_ports"] == [7459], p.stderr[-2000:]
    assert r["impairment"]["proof"]["nft"]["feature-loss"]["matched_packets"] == 0  # the rule saw nothing
    assert r["frames_received"] >= 30 and r["frames_lost_pct"] < 15.0  # the frames went by unimpaired
    assert p.returncode == 1 and not r["impairment_applied"]
    assert "netcheck: FAILED: impairment not applied: loss 30.0 % not applied" in p.stderr, p.stderr[-2000:]


@needs_netns
@needs_nft  # nftables keeps the edge from reaching the control host around the relay
@pytest.mark.slow
def test_twenty_ms_delay_with_jitter_keeps_the_margin(lab, tmp_path):
    r = _netcheck(lab, tmp_path, delay_ms=20.0, jitter_ms=5.0, duration_s=8.0)
    assert r["udp_link"] and r["direct_path_blocked"]
    assert r["relay_forwarded"]["control"] >= 0.9 * r["frames_received"]  # every frame took the relay
    assert r["feature_latency_ms"]["p50"] >= 18.0  # the delay really happened (capture -> control host)
    assert r["capture_to_command_ms"]["p50"] >= 18.0
    assert r["impairment_applied"], r["impairment_failures"]
    held = r["impairment"]["proof"]["relay_held_ms"]  # the delay the relay itself added
    assert held["min"] >= 14.9 and 18.0 <= held["p50"] <= 25.0 and held["p90"] - held["p10"] >= 4.0, held
    assert [c["impairment"] for c in r["impairment"]["checks"]] == ["delay", "jitter", "path"]
    for oid, d in r["min_distance_px"].items():
        assert d >= r["d_min_px"] - 2.0, (oid, d)


@needs_netns
@pytest.mark.slow
def test_cutting_the_feature_link_stops_the_robot_within_200_ms(lab, tmp_path):
    r = _netcheck(lab, tmp_path, cut_after_s=3.0, duration_s=4.5)
    assert r["cut_at_s"] is not None
    assert r["impairment_applied"], r["impairment_failures"]
    assert r["impairment"]["proof"]["frames_after_cut"] == 0
    if r["cut_method"].startswith("nftables"):  # the cut rule dropped the frames sent after it
        assert r["nft_dropped_packets"] > 0, r["impairment"]["proof"]["nft"]
    else:
        assert r["impairment"]["proof"]["relay"]["probe"]["dropped"] > 0
    why = {k: v for k, v in r.items() if k.startswith(("robot_", "watchdog_", "last_", "command"))}
    # the arm's motion after the cut, on the robot's clock (sim time: the arm is frozen while its process
    # is; a starved robot at load ~12 made a stop 231 ms of wall time; the VM stalls even SCHED_RR) ...
    assert r["robot_stop_after_cut_sim_ms"] is not None and r["robot_stop_after_cut_sim_ms"] <= 200.0, why
    # ... and the wall-clock stop exceeds it by no more than the CPU time the robot counted as lost
    slipped = r["robot_slipped_after_cut_ms"]
    assert r["robot_stop_after_cut_ms"] <= r["robot_stop_after_cut_sim_ms"] + slipped + 0.2, why
    # the robot's share of it: braking watchdog_s after the last command it got (the control host's last,
    # computed from a frame received before the cut; a host that lags its frames sends it after the cut),
    # + the command latency, seen in the next 10 ms robot/state
    sc = load_scenario("three-static")
    last_cmd_ms = max(r["last_tracking_command_after_cut_ms"] or 0.0, 0.0)
    budget_ms = 1e3 * (sc.robot.watchdog_s + sc.rig.command_latency_s) + 10.0 + slipped + 1.0
    assert r["watchdog_stopping_after_cut_ms"] <= last_cmd_ms + budget_ms, why
    # and the control host, seeing no frames, commands zero once the target times out (0.5 s here)
    timeout_ms = 1e3 * sc.control.estimator.target_timeout_s
    assert r["control_zero_after_cut_ms"] is not None
    # counted, as the control host counts it, from the last frame it received: one frame period (33 ms)
    # before the cut on a quiet machine, up to ~235 ms seen under load ~11 (the edge starved of CPU)
    zero_ms = r["control_zero_after_last_frame_ms"]
    assert timeout_ms - 50.0 <= zero_ms <= timeout_ms + 250.0, (zero_ms, r["last_frame_before_cut_ms"])


@needs_netns
@pytest.mark.slow
def test_killing_and_restarting_the_control_host_resumes_control(lab, tmp_path):
    # the restarted control needs ~5 s to start (more under load): end 2 s after its first command
    r = _netcheck(lab, tmp_path, "resumed", kill_control_at_s=2.0, duration_s=40.0, end_after_resume_s=2.0)
    assert r["control_sessions"] == 2  # the restarted controller (new session id) ...
    assert r["control_resumed_after_kill_s"] is not None
    assert r["commands_accepted"] - r["commands_accepted_at_restart"] >= 20  # ... is obeyed by the robot
    assert r["watchdog_trips"] >= 1  # and meanwhile the watchdog stopped the arm
