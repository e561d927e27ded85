"""``sightline netcheck``: run a scenario across network-namespace hosts with an impaired feature link.

Topology (common.ops.netns): three namespaces ``edge``, ``control``, ``robot`` on a bridge whose root-side
address hosts the relays and this process's monitor session. Each service runs in its own namespace
with the deploy/ profile of its role (``-c deploy/<role>.json5``; explicit ``-l/-e`` for the lab's IPs):

    robot   listens tcp/ROBOT:7447                        (commands, state, world, truth: TCP)
    control listens tcp/CONTROL:7447?rel=1, udp/CONTROL:7448?rel=0, connects to the robot
    probe   (in the control host) listens tcp/CONTROL:7457?rel=1, udp/CONTROL:7458?rel=0
    edge    connects tcp to the robot, and udp (best effort, the feature link) to control and probe
            THROUGH the relays in the root namespace (common.ops.relay)

With an impairment the edge reaches the control host over the UDP link only (deploy/ adds a TCP
link next to it, as here in unimpaired runs), and nftables drops everything the edge sends to the
control host directly: Zenoh's gossip otherwise tells the edge the control host's own locators and
it may open a direct TCP link around the relay (seen in this harness: frames unimpaired). Loss is
switched on once the links are up, so that no link handshake or declaration is lost (neither is
resent over UDP; a lost handshake leaves the UDP link down for ~10 s).

Proof: ``report["impairment"]["proof"]`` holds what each injector did (nft matched/dropped packets
per rule, the relays' counters and hold times, frames lost at the control host while impaired,
frames after a cut) and ``["checks"]`` one common.ops.netproof check per requested impairment;
``impairment_applied`` is False when one did not show, and the CLI then exits 1 with the reason.

Impairments of the feature link: ``--loss`` by nftables on the control host's netdev ingress (UDP
feature ports; without nft: the relay drops instead, reported as ``loss_method``), ``--delay-ms`` /
``--jitter-ms`` by the relays, ``--cut-after S`` drops everything from the edge at the control host
from sim time S on. The probe stamps each feature frame on arrival at the control host (capture ->
receive latency; frame_seq gaps = frames lost). Everything else comes from the RunMonitor summary
(min_distance_px per occluder, d_min_px, ...), robot/state (stop time after a cut) and control/cmd.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from common.modes import Clock, Controller, Perception
from common.ops.netcheck_lab import (
    CMD_PORT,
    FEATURE_UDP_PORTS,
    MONITOR_PORT,
    PROBE_TCP_PORT,
    ROBOT_PORT,
    NetcheckOptions,
    _impaired,
    realtime_scheduling,
    scenario_override_file,
    service_argv,
)
from common.ops.netcheck_report import LabRun, _prove, exit_code, lab_report
from common.ops.netcheck_watch import _bring_up, _probe_main, _supervise, _Watch
from common.ops.netns import (
    IngressRule,
    NetnsError,
    NetnsLab,
    netns_unavailable_reason,
    nft_unavailable_reason,
)
from common.ops.procs import ProcessGroup
from common.ops.relay import read_report as read_relay_report
from common.scenario import Scenario, load_scenario
from common.wire.keys import Keys

log = logging.getLogger("sightline.netcheck")


def run_netcheck(opts: NetcheckOptions, lab: NetnsLab | None = None) -> dict:
    """Run one impaired scenario across namespaced hosts; returns the report (see module docstring)."""
    reason = netns_unavailable_reason() if lab is None else None
    if reason:
        raise NetnsError(["ip", "netns", "add"], f"netcheck needs network namespaces: {reason}")
    own_lab = lab is None
    lab = lab or NetnsLab(("edge", "control", "robot"))
    if own_lab:
        lab.__enter__()
    try:
        return _run_in_lab(opts, lab)
    finally:
        if own_lab:
            lab.__exit__(None, None, None)


@dataclass(frozen=True)
class _Plan:
    """What a lab run is set up with: its files, how each impairment is made, every command line."""

    work: Path  # logs, the scenario override file, the probe's rows
    scenario: Scenario
    keys: Keys
    use_nft: bool  # nftables makes loss and the cut; without it the relays do
    loss_method: str
    tcp_too: bool  # the deploy/ topology (TCP + UDP edge -> control): only when nothing is impaired
    rules: list  # nft ingress rules at the control host from the start (the edge-direct block)
    probe_out: Path
    argv: dict  # process name -> command line


def _plan(opts: NetcheckOptions, lab: NetnsLab) -> _Plan:
    work = Path(opts.log_dir or tempfile.mkdtemp(prefix="sightline-netcheck-"))
    work.mkdir(parents=True, exist_ok=True)
    scen_file = scenario_override_file(opts.scenario, opts.overrides, opts.duration_s, work)
    use_nft = nft_unavailable_reason() is None
    if tuple(opts.loss_ports) != FEATURE_UDP_PORTS and not use_nft:
        raise NetnsError(["nft"], f"--loss-port needs nftables: {nft_unavailable_reason()}")
    loss_method = (
        "none" if not opts.loss_pct else ("nftables netdev ingress" if use_nft else "relay (no nftables)")
    )
    impaired = _impaired(opts)
    # impaired: everything from the edge to the control host goes through the relays (src = bridge)
    rules = (
        [IngressRule(f"ip saddr {lab.ip('edge')}", 100.0, "edge-direct")] if (impaired and use_nft) else []
    )
    keys, probe_out = Keys(opts.robot_id), work / "probe.json"
    relay_loss = opts.loss_pct if (opts.loss_pct and not use_nft) else 0.0
    argv = service_argv(opts, lab, scen_file, keys, probe_out, not impaired, relay_loss)
    return _Plan(
        work, load_scenario(scen_file), keys, use_nft, loss_method, not impaired, rules, probe_out, argv
    )


def _monitor_session(lab: NetnsLab):
    """This process's Zenoh session, in the root namespace: peers of the robot, control and probe."""
    import zenoh

    from common.wire.session import build_config

    R, C, B = lab.ip("robot"), lab.ip("control"), lab.bridge_ip
    peers = [f"tcp/{R}:{ROBOT_PORT}", f"tcp/{C}:{CMD_PORT}?rel=1", f"tcp/{C}:{PROBE_TCP_PORT}?rel=1"]
    return zenoh.open(build_config("peer", peers, [f"tcp/{B}:{MONITOR_PORT}"]))


def _run_in_lab(opts: NetcheckOptions, lab: NetnsLab) -> dict:
    from common.recording.monitor import RunMonitor

    plan = _plan(opts, lab)
    session = _monitor_session(lab)
    monitor = RunMonitor(session, plan.keys, plan.scenario, opts.controller, opts.perception, opts.clock)
    watch = _Watch(session, plan.keys)
    wall_limit = opts.timeout_s or (90.0 + 4.0 * plan.scenario.duration_s)
    t0 = time.monotonic()
    info: dict = {
        "ended_by": None,
        "udp_link": True,
        "cut_at_s": None,
        "control_killed_at_s": None,
        "control_restarted_at_s": None,
        "robot_scheduling": " ".join(realtime_scheduling()) or "default (chrt not permitted)",
    }
    cut_ns = killed_ns = None
    loss_on_ns = time.time_ns()
    nft_counts: dict = {}
    env = {"MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    try:
        with ProcessGroup(plan.work, env=env) as pg:
            _bring_up(opts, lab, pg, session, plan.keys, plan.argv, plan.rules, plan.use_nft, info, plan.work)
            loss_on_ns = time.time_ns()  # frames captured from now on cross the loss rule
            pg.spawn("robot", plan.argv["robot"])
            cut_ns, killed_ns = _supervise(
                opts, lab, pg, monitor, watch, plan.argv, plan.use_nft, info, wall_limit, t0
            )
            time.sleep(0.3)
            info["logs"] = {
                n: s.log_tail(5) for n, s in pg.services.items() if s.returncode() not in (None, 0)
            }
            pg["probe"].stop()
    finally:
        nft_counts = _read_nft_counts(lab)  # the rules in force at the end: loss, or the cut once made
        summary = monitor.summary(
            {"wall_time_s": time.monotonic() - t0, "duration_s": plan.scenario.duration_s}
        )
        watch.close()
        monitor.close()
        session.close()
    return _report(opts, lab, plan, summary, watch, loss_on_ns, cut_ns, killed_ns, info, nft_counts)


def _read_nft_counts(lab: NetnsLab) -> dict:
    """What the control host's ingress rules did (rule name -> RuleCount), then remove them."""
    counts: dict = {}
    try:
        counts = {c.rule.name: c for c in lab.ingress_counts("control")}
    except NetnsError as exc:  # never hide the run's own error; the proof then fails on no counts
        log.warning("cannot read the nft counters: %s", exc)
    lab.clear_ingress_drop("control")
    return counts


def _report(opts, lab, plan: _Plan, summary, watch, loss_on_ns, cut_ns, killed_ns, info, nft_counts) -> dict:
    """The proof of each impairment from the probe's rows, the relays' and nft's counters; the report."""
    rows = json.loads(plan.probe_out.read_text()) if plan.probe_out.exists() else []
    relays = {n: read_relay_report(plan.work / f"relay{i}.log") for i, n in enumerate(("control", "probe"))}
    proof, checks = _prove(
        opts, plan.loss_method, rows, loss_on_ns, cut_ns, info, nft_counts, relays, plan.rules
    )
    run = LabRun(
        opts,
        lab,
        summary,
        watch,
        rows,
        proof,
        checks,
        plan.loss_method,
        cut_ns,
        killed_ns,
        info,
        plan.tcp_too,
        plan.rules,
        relays,
        plan.work,
    )
    return lab_report(run)


# ---------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="three-static")
    parser.add_argument("--controller", choices=Controller.values(), default=Controller.HIERARCHICAL.value)
    parser.add_argument("--perception", choices=Perception.values(), default=Perception.SYNTHETIC.value)
    parser.add_argument("--clock", choices=Clock.values(), default=Clock.REALTIME.value)
    parser.add_argument("--loss", type=float, default=0.0, metavar="PCT", help="feature-link loss [%%]")
    parser.add_argument(
        "--loss-port",
        type=int,
        action="append",
        default=None,
        metavar="PORT",
        help=(
            "UDP port the loss rule matches at the control host (repeatable; default: the feature ports "
            f"{', '.join(map(str, FEATURE_UDP_PORTS))}); another port misdirects the rule: the run must "
            "then fail with 'impairment not applied' (a self-test of the proof)"
        ),
    )
    parser.add_argument("--delay-ms", type=float, default=0.0, metavar="D", help="added feature delay [ms]")
    parser.add_argument("--jitter-ms", type=float, default=0.0, metavar="J", help="+- uniform jitter [ms]")
    parser.add_argument("--reorder-pct", type=float, default=0.0)
    parser.add_argument("--duplicate-pct", type=float, default=0.0)
    parser.add_argument(
        "--cut-after", type=float, default=None, metavar="S", help="cut the feature link at sim time S"
    )
    parser.add_argument(
        "--kill-control-at",
        type=float,
        default=None,
        metavar="S",
        help="kill the control host at sim time S and start it again 1 s later",
    )
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="override the scenario duration"
    )
    parser.add_argument("--log-dir", default=None)
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    opts = NetcheckOptions(
        scenario=args.scenario,
        controller=args.controller,
        perception=args.perception,
        clock=args.clock,
        loss_pct=args.loss,
        loss_ports=tuple(args.loss_port) if args.loss_port else FEATURE_UDP_PORTS,
        delay_ms=args.delay_ms,
        jitter_ms=args.jitter_ms,
        reorder_pct=args.reorder_pct,
        duplicate_pct=args.duplicate_pct,
        cut_after_s=args.cut_after,
        kill_control_at_s=args.kill_control_at,
        duration_s=args.duration,
        log_dir=args.log_dir,
    )
    report = run_netcheck(opts)
    if args.json:
        print(json.dumps(report, indent=1, default=str))
    else:
        lat = report["feature_latency_ms"]
        print(f"{report['scenario']} / {report['controller']} over namespaces: ended by {report['ended_by']}")
        print(
            f"  feature latency capture->control [ms]: p50 {lat['p50']} p99 {lat['p99']} max {lat['max']}; "
            f"frames lost {report['frames_lost']} ({report.get('frames_lost_pct')} %)"
        )
        print(
            f"  capture->command [ms]: {report['capture_to_command_ms']}; commands lost {report['commands_lost']}"
        )
        if report["robot_stop_after_cut_ms"] is not None or opts.cut_after_s is not None:
            print(f"  robot stopped {report['robot_stop_after_cut_ms']} ms after the cut")
        print(f"  min distance [px]: {report['min_distance_px']} (d_min {report['d_min_px']})")
        for check in report["impairment"]["checks"]:
            print(f"  {'ok' if check['ok'] else 'FAILED'}: {check['line']}")
    return exit_code(report)


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--probe":
        sys.exit(_probe_main(sys.argv[2:]))
    sys.exit(2)
