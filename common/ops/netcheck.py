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
import signal
import struct
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from common.modes import Clock, Controller, Perception
from common.ops.netns import (
    IngressRule,
    NetnsError,
    NetnsLab,
    netns_unavailable_reason,
    nft_unavailable_reason,
)
from common.ops.netproof import (
    Check,
    check_cut,
    check_delay,
    check_jitter,
    check_loss,
    check_path,
    check_relay_count,
    failures,
)
from common.ops.procs import ProcessGroup, sightline_command
from common.ops.relay import read_report as read_relay_report
from common.resources import project_dir
from common.scenario import load_scenario
from common.wire.keys import Keys

log = logging.getLogger("sightline.netcheck")

DEPLOY_DIR = project_dir("deploy")  # Zenoh profiles per role
CMD_PORT, FEATURE_PORT = 7447, 7448  # control host: TCP (rel=1) and UDP (rel=0) listeners
PROBE_TCP_PORT, PROBE_UDP_PORT = 7457, 7458
ROBOT_PORT, MONITOR_PORT = 7447, 7467
RELAY_PORTS = (17448, 17458)  # root namespace: relay to control, relay to probe
STOP_LINEAR, STOP_ANGULAR = 2e-3, 1e-2  # "stopped": measured camera speed below these [m/s], [rad/s]
_ATT = struct.Struct("<QQ")


@dataclass
class NetcheckOptions:
    scenario: str = "three-static"
    controller: str = "hierarchical"
    perception: str = "synthetic"
    clock: str = "realtime"
    loss_pct: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder_pct: float = 0.0
    duplicate_pct: float = 0.0
    cut_after_s: float | None = None  # sim time of the feature-link cut [s]
    kill_control_at_s: float | None = None  # sim time at which the control host is killed [s]
    restart_control_after_s: float = 0.5  # wall time until it is started again [s]
    end_after_resume_s: float | None = (
        None  # end the run this long after the restarted control's first command
    )
    duration_s: float | None = None
    overrides: dict = field(default_factory=dict)  # scenario keys to override, {"estimator": {...}}
    timeout_s: float | None = None
    log_dir: str | None = None
    robot_id: str = "fr3"


# ---------------------------------------------------------------- scenario override file
def scenario_override_file(scenario: str, overrides: dict, duration_s: float | None, out_dir: Path) -> Path:
    """Write ``scenario`` with ``overrides`` merged (and the duration) to a TOML file; returns its path."""
    src = Path(load_scenario(scenario).source or scenario)
    data = tomllib.loads(src.read_text())

    def merge(dst: dict, over: dict) -> None:
        for k, v in over.items():
            if isinstance(v, dict) and isinstance(dst.get(k), dict):
                merge(dst[k], v)
            else:
                dst[k] = v

    merge(data, overrides)
    if duration_s is not None:
        data["duration_s"] = float(duration_s)
    out = Path(out_dir) / f"{data.get('name', 'scenario')}-netcheck.toml"
    out.write_text(tomli_w.dumps(data))
    load_scenario(out)  # validate now, not in three services
    return out


# ---------------------------------------------------------------- the probe (runs in the control host)
def _probe_main(argv: list[str]) -> int:
    """Subscribe to feature frames; on SIGTERM write [(frame_seq, capture_ns, recv_ns)] as JSON."""
    import zenoh

    from common.wire.session import build_config, set_low_latency_runtime

    spec = json.loads(argv[0])
    set_low_latency_runtime()
    rows: list[tuple[int, int, int]] = []
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def on_sample(sample) -> None:
        now = time.time_ns()
        att = sample.attachment
        if att is not None:
            seq, cap = _ATT.unpack(att.to_bytes()[: _ATT.size])
            rows.append((seq, cap, now))

    conf = build_config("peer", [], spec["listen"])
    conf.insert_json5("transport/unicast/max_links", "2")  # TCP + the best-effort UDP link, like the control
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(spec["key"], on_sample)
        token = session.liveliness().declare_token(spec["alive"])
        udp_token = None
        while not stop.wait(0.1):
            if udp_token is None and any(
                lk.reliability == zenoh.Reliability.BEST_EFFORT for lk in session.info.links()
            ):
                # the edge's best-effort (UDP) link is up: from now on features take the impaired path
                udp_token = session.liveliness().declare_token(spec["alive"] + "-udp")
        # write first: closing a session whose peer is cut off can take a lease time
        Path(spec["out"]).write_text(json.dumps(list(rows)))
        token.undeclare()
        sub.undeclare()
    return 0


# ---------------------------------------------------------------- statistics
def _ms_stats(values_ns) -> dict:
    a = np.asarray(list(values_ns), dtype=float) / 1e6
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {
        "p50": round(float(np.median(a)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
        "n": int(a.size),
    }


def probe_report(rows: list, sent_frames: int | None = None) -> dict:
    """Latency capture -> control-host receive [ms] and frames lost, from probe rows."""
    if not rows:
        return {
            "feature_latency_ms": _ms_stats([]),
            "frames_received": 0,
            "frames_lost": None,
            "duplicates": 0,
        }
    seqs = [r[0] for r in rows]
    unique = set(seqs)
    first_arrival: dict[int, int] = {}
    for seq, cap, recv in rows:
        first_arrival.setdefault(seq, recv - cap)
    expected = (max(unique) - min(unique) + 1) if sent_frames is None else sent_frames
    reordered = sum(1 for a, b in zip(seqs, seqs[1:], strict=False) if b < a)
    return {
        "feature_latency_ms": _ms_stats(first_arrival.values()),
        "frames_received": len(unique),
        "frames_lost": int(expected - len(unique)),
        "frames_lost_pct": round(100.0 * (expected - len(unique)) / expected, 2) if expected else None,
        "duplicates": len(seqs) - len(unique),
        "reordered": reordered,
    }


def stop_time_ms(states: list[tuple[int, float, float]], cut_ns: int) -> float | None:
    """Time from the cut to the first robot/state after which the camera stays still [ms].

    ``states``: (stamp_ns, |v| [m/s], |w| [rad/s]) in arrival order (measured camera twist).
    """
    after = [s for s in states if s[0] >= cut_ns]
    for i, (stamp, v, w) in enumerate(after):
        if (
            v < STOP_LINEAR
            and w < STOP_ANGULAR
            and all(x[1] < STOP_LINEAR and x[2] < STOP_ANGULAR for x in after[i:])
        ):
            return round((stamp - cut_ns) / 1e6, 1)
    return None


# ---------------------------------------------------------------- the run
class _Watch:
    """Subscriptions of this process's session: robot/state speeds and control/cmd latencies."""

    def __init__(self, session, keys: Keys):
        from common.wire import protocol

        self._lock = threading.Lock()
        self.states: list[tuple[int, float, float]] = []
        self.watchdog: list[tuple[int, str]] = []  # (stamp_ns, robot watchdog state)
        self.cmd_latency_ns: list[int] = []  # capture -> command sent (stamps of the command) [ns]
        self.cmd_sessions: dict[int, tuple[int, int]] = {}  # session -> (first seq, last seq)
        self.cmd_stamps: list[tuple[int, int, int]] = []  # (session, seq, stamp_ns)
        self.zero_cmd_stamps: list[int] = []  # zero commands the control sent because frames stopped
        self.tracking_cmd_stamps: list[int] = []  # send stamps of commands computed from a frame [ns]

        def on_state(sample) -> None:
            try:
                m = protocol.unpack(sample.payload.to_bytes())
                tw = np.asarray(m.get("camera_twist", [0.0] * 6), dtype=float)
                row = (int(m["stamp_ns"]), float(np.linalg.norm(tw[:3])), float(np.linalg.norm(tw[3:])))
            except Exception:
                return
            with self._lock:
                self.states.append(row)
                self.watchdog.append((row[0], str(m.get("watchdog", ""))))

        def on_cmd(sample) -> None:
            try:
                m = protocol.unpack(sample.payload.to_bytes())
                lat = int(m["stamp_ns"]) - int(m["frame_stamp_ns"])
                sess, seq = int(m["session"]), int(m["seq"])
            except Exception:
                return
            with self._lock:
                if "no_frames" not in (m.get("flags") or []):
                    self.cmd_latency_ns.append(lat)
                    self.tracking_cmd_stamps.append(int(m["stamp_ns"]))
                elif not any(abs(float(x)) > 0.0 for x in m.get("twist", [])):
                    self.zero_cmd_stamps.append(int(m["stamp_ns"]))
                first, _ = self.cmd_sessions.get(sess, (seq, seq))
                self.cmd_sessions[sess] = (min(first, seq), seq)
                self.cmd_stamps.append((sess, seq, int(m["stamp_ns"])))

        self.subs = [
            session.declare_subscriber(keys.robot_state, on_state),
            session.declare_subscriber(keys.control_cmd, on_cmd),
        ]

    def commands_sent(self, until_ns: int | None = None) -> int:
        """Commands the control sent (seq ranges per session), up to ``until_ns`` (send stamp)."""
        with self._lock:
            ranges: dict[int, list[int]] = {}
            for sess, seq, stamp in self.cmd_stamps:
                if until_ns is None or stamp <= until_ns:
                    r = ranges.setdefault(sess, [seq, seq])
                    r[0], r[1] = min(r[0], seq), max(r[1], seq)
            return sum(hi - lo + 1 for lo, hi in ranges.values())

    def resumed_after_s(self, killed_ns: int) -> float | None:
        """Wall time from the kill to the first command of a control session started after it [s]."""
        with self._lock:
            old = {sess for sess, _, stamp in self.cmd_stamps if stamp < killed_ns}
            new = [stamp for sess, _, stamp in self.cmd_stamps if sess not in old and stamp >= killed_ns]
        return round((min(new) - killed_ns) / 1e9, 3) if new else None

    def last_state_ns(self) -> int | None:
        with self._lock:
            return self.states[-1][0] if self.states else None

    def close(self) -> None:
        for s in self.subs:
            try:
                s.undeclare()
            except Exception:
                pass


def _wait_alive(session, keys: Keys, names: list[str], timeout_s: float, pg: ProcessGroup) -> list[str]:
    missing = list(names)
    end = time.monotonic() + timeout_s
    while missing and time.monotonic() < end and not pg.dead():
        for name in list(missing):
            replies = session.liveliness().get(keys.liveliness(name), timeout=0.5)
            if any(getattr(r, "ok", None) is not None for r in replies):
                missing.remove(name)
        if missing:
            time.sleep(0.1)
    return missing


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


def _robot_argv(opts: NetcheckOptions, lab: NetnsLab, scen: list) -> list:
    R = lab.ip("robot")
    args = [*scen, "--clock", opts.clock, "--start-wait", "30", "-c", DEPLOY_DIR / "robot.json5"]
    args += ["-l", f"tcp/{R}:{ROBOT_PORT}", "--robot-id", opts.robot_id]
    return lab.exec_argv("robot", sightline_command("robot", args))


def _control_argv(opts: NetcheckOptions, lab: NetnsLab, scen: list) -> list:
    C, R = lab.ip("control"), lab.ip("robot")
    args = [*scen, "--clock", opts.clock, "--controller", opts.controller, "-c", DEPLOY_DIR / "control.json5"]
    args += ["-l", f"tcp/{C}:{CMD_PORT}?rel=1", "-l", f"udp/{C}:{FEATURE_PORT}?rel=0"]
    args += ["-e", f"tcp/{R}:{ROBOT_PORT}", "--robot-id", opts.robot_id]
    return lab.exec_argv("control", sightline_command("control", args))


def _probe_argv(lab: NetnsLab, keys: Keys, probe_out: Path) -> list:
    """The feature probe, in the control host: stamps every frame on arrival (``--probe``)."""
    C = lab.ip("control")
    spec = {
        "listen": [f"tcp/{C}:{PROBE_TCP_PORT}?rel=1", f"udp/{C}:{PROBE_UDP_PORT}?rel=0"],
        "key": keys.perception_features,
        "alive": keys.liveliness("netprobe"),
        "out": str(probe_out),
    }
    return lab.exec_argv(
        "control", [sys.executable, "-m", "common.ops.netcheck", "--probe", json.dumps(spec)]
    )


def _perception_argv(opts: NetcheckOptions, lab: NetnsLab, scen: list, tcp_too: bool) -> list:
    """The edge: UDP (best effort) to control and probe through the relays; TCP to them too when
    nothing is impaired (the deploy/ topology); TCP to the robot and the monitor."""
    C, R, B = lab.ip("control"), lab.ip("robot"), lab.bridge_ip
    args = [*scen, "--pipeline", opts.perception, "-c", DEPLOY_DIR / "edge.json5"]
    args += ["-e", f"udp/{B}:{RELAY_PORTS[0]}?rel=0", "-e", f"udp/{B}:{RELAY_PORTS[1]}?rel=0"]
    if tcp_too:
        args += ["-e", f"tcp/{C}:{CMD_PORT}?rel=1", "-e", f"tcp/{C}:{PROBE_TCP_PORT}?rel=1"]
    args += ["-e", f"tcp/{R}:{ROBOT_PORT}", "-e", f"tcp/{B}:{MONITOR_PORT}", "--robot-id", opts.robot_id]
    return lab.exec_argv("edge", sightline_command("perception", args))


def _relay_argv(opts: NetcheckOptions, lab: NetnsLab, i: int, relay_loss: float) -> list:
    """Relay i in the root namespace: bridge port RELAY_PORTS[i] -> the control host's UDP port."""
    up = (FEATURE_PORT, PROBE_UDP_PORT)[i]
    return [
        sys.executable,
        "-m",
        "common.ops.relay",
        "--proto",
        "udp",
        "--listen",
        f"{lab.bridge_ip}:{RELAY_PORTS[i]}",
        "--upstream",
        f"{lab.ip('control')}:{up}",
        "--delay-ms",
        str(opts.delay_ms),
        "--jitter-ms",
        str(opts.jitter_ms),
        "--reorder-pct",
        str(opts.reorder_pct),
        "--duplicate-pct",
        str(opts.duplicate_pct),
        "--loss-pct",
        str(relay_loss),
        "--seed",
        str(11 + i),
    ]


def service_argv(
    opts: NetcheckOptions,
    lab: NetnsLab,
    scen_file: Path,
    keys: Keys,
    probe_out: Path,
    tcp_too: bool,
    relay_loss: float,
) -> dict[str, list]:
    """The command line of every process of the lab run: robot, control, probe, perception, relay0/1."""
    scen = ["--scenario", str(scen_file)]
    return {
        "robot": _robot_argv(opts, lab, scen),
        "control": _control_argv(opts, lab, scen),
        "probe": _probe_argv(lab, keys, probe_out),
        "perception": _perception_argv(opts, lab, scen, tcp_too),
        **{f"relay{i}": _relay_argv(opts, lab, i, relay_loss) for i in range(len(RELAY_PORTS))},
    }


def _bring_up(
    opts,
    lab: NetnsLab,
    pg: ProcessGroup,
    session,
    keys: Keys,
    argv: dict,
    rules: list,
    use_nft: bool,
    info: dict,
    work: Path,
) -> None:
    """Relays, probe and control first, then the edge once they listen (its UDP link must be up from the
    start); then the loss rule: the run is impaired, the set-up is not. Raises if a service never lives."""
    for name in ("relay0", "relay1", "probe", "control"):
        pg.spawn(name, argv[name])
    if rules:  # the edge must not reach the control host directly (Zenoh gossip would find it)
        lab.set_ingress_rules("control", rules)
    missing = _wait_alive(session, keys, ["control", "netprobe"], 90.0, pg)
    if not missing:
        pg.spawn("perception", argv["perception"])
        missing = _wait_alive(session, keys, ["perception"], 60.0, pg)
        # both of the edge's links (TCP + UDP) must be up, or best-effort frames fall back to TCP
        if not missing and _wait_alive(session, keys, ["netprobe-udp"], 20.0, pg):
            log.warning("the edge's UDP link did not come up: features may travel over TCP")
            info["udp_link"] = False
        time.sleep(0.3)
    if missing:
        dead = "; ".join(f"{d.name} exited {d.returncode()}: {d.log_tail(3)}" for d in pg.dead())
        raise RuntimeError(f"no liveliness from {missing} (logs in {work}) {dead}")
    if opts.loss_pct and use_nft:
        ports = f"udp dport {{ {FEATURE_PORT}, {PROBE_UDP_PORT} }}"
        rules.append(IngressRule(ports, opts.loss_pct, "feature-loss"))
        lab.set_ingress_rules("control", rules)


def _supervise(
    opts,
    lab: NetnsLab,
    pg: ProcessGroup,
    monitor,
    watch,
    argv: dict,
    use_nft: bool,
    info: dict,
    wall_limit: float,
    t0: float,
):
    """Run until the robot finishes (or a service dies, the time is up, the control resumed), making the
    cut and the control kill/restart on time; ``t0``: when the run started [monotonic s].
    -> (cut_ns, killed_ns): when they happened (wall clock)."""
    cut_ns = killed_ns = killed_at = None
    while True:
        if monitor.finished.wait(timeout=0.05):
            info["ended_by"] = "finished"
            break
        t = monitor.progress_s()
        if opts.cut_after_s is not None and cut_ns is None and t >= opts.cut_after_s:
            cut_ns = _cut(lab, pg, lab.ip("edge"), use_nft)
            info["cut_at_s"] = t
            info["cut_method"] = "nftables netdev ingress" if use_nft else "relay SIGUSR1 (UDP only)"
        if opts.kill_control_at_s is not None and killed_at is None and t >= opts.kill_control_at_s:
            pg["control"].kill()
            killed_at = time.monotonic()
            killed_ns = time.time_ns()
            info["control_killed_at_s"] = t
        if (
            killed_at is not None
            and info["control_restarted_at_s"] is None
            and time.monotonic() - killed_at >= opts.restart_control_after_s
        ):
            pg.spawn("control", argv["control"])
            info["control_restarted_at_s"] = monitor.progress_s()
            info["commands_accepted_at_restart"] = _accepted(monitor)
        if opts.end_after_resume_s is not None and killed_ns is not None:
            resumed = watch.resumed_after_s(killed_ns)
            if resumed is not None and time.time_ns() - killed_ns > (resumed + opts.end_after_resume_s) * 1e9:
                info["ended_by"] = "resumed"
                break
        dead = [s.name for s in pg.dead() if s.name != "control" or killed_at is None]
        if dead:
            info["ended_by"] = f"service_exited:{','.join(dead)}"
            break
        if time.monotonic() - t0 > wall_limit:
            info["ended_by"] = "timeout"
            break
    return cut_ns, killed_ns


def _run_in_lab(opts: NetcheckOptions, lab: NetnsLab) -> dict:
    import zenoh

    from common.recording.monitor import RunMonitor
    from common.wire.session import build_config

    work = Path(opts.log_dir or tempfile.mkdtemp(prefix="sightline-netcheck-"))
    work.mkdir(parents=True, exist_ok=True)
    scen_file = scenario_override_file(opts.scenario, opts.overrides, opts.duration_s, work)
    scenario = load_scenario(scen_file)
    keys = Keys(opts.robot_id)
    use_nft = nft_unavailable_reason() is None
    loss_method = (
        "none" if not opts.loss_pct else ("nftables netdev ingress" if use_nft else "relay (no nftables)")
    )
    relay_loss = opts.loss_pct if (opts.loss_pct and not use_nft) else 0.0
    impaired = _impaired(opts)
    tcp_too = not impaired  # the deploy/ topology (TCP + UDP edge -> control) when nothing is impaired
    # impaired: everything from the edge to the control host goes through the relays (src = bridge)
    rules = (
        [IngressRule(f"ip saddr {lab.ip('edge')}", 100.0, "edge-direct")] if (impaired and use_nft) else []
    )
    probe_out = work / "probe.json"
    argv = service_argv(opts, lab, scen_file, keys, probe_out, tcp_too, relay_loss)
    env = {"MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    R, C, B = lab.ip("robot"), lab.ip("control"), lab.bridge_ip
    monitor_peers = [f"tcp/{R}:{ROBOT_PORT}", f"tcp/{C}:{CMD_PORT}?rel=1", f"tcp/{C}:{PROBE_TCP_PORT}?rel=1"]
    session = zenoh.open(build_config("peer", monitor_peers, [f"tcp/{B}:{MONITOR_PORT}"]))
    monitor = RunMonitor(session, keys, scenario, opts.controller, opts.perception, opts.clock)
    watch = _Watch(session, keys)
    wall_limit = opts.timeout_s or (90.0 + 4.0 * scenario.duration_s)
    t0 = time.monotonic()
    info: dict = {
        "ended_by": None,
        "udp_link": True,
        "cut_at_s": None,
        "control_killed_at_s": None,
        "control_restarted_at_s": None,
    }
    cut_ns = killed_ns = None
    loss_on_ns = time.time_ns()
    nft_counts: dict = {}
    try:
        with ProcessGroup(work, env=env) as pg:
            _bring_up(opts, lab, pg, session, keys, argv, rules, use_nft, info, work)
            loss_on_ns = time.time_ns()  # frames captured from now on cross the loss rule
            pg.spawn("robot", argv["robot"])
            cut_ns, killed_ns = _supervise(opts, lab, pg, monitor, watch, argv, use_nft, info, wall_limit, t0)
            time.sleep(0.3)
            info["logs"] = {
                n: s.log_tail(5) for n, s in pg.services.items() if s.returncode() not in (None, 0)
            }
            pg["probe"].stop()
    finally:
        # what the rules did (the rules in force at the end: loss, or the cut once it was made)
        try:
            nft_counts = {c.rule.name: c for c in lab.ingress_counts("control")}
        except NetnsError as exc:  # never hide the run's own error; the proof then fails on no counts
            log.warning("cannot read the nft counters: %s", exc)
        lab.clear_ingress_drop("control")
        summary = monitor.summary({"wall_time_s": time.monotonic() - t0, "duration_s": scenario.duration_s})
        watch.close()
        monitor.close()
        session.close()
    rows = json.loads(probe_out.read_text()) if probe_out.exists() else []
    relays = {name: read_relay_report(work / f"relay{i}.log") for i, name in enumerate(("control", "probe"))}
    proof, checks = _prove(opts, loss_method, rows, loss_on_ns, cut_ns, info, nft_counts, relays, rules)
    run = LabRun(
        opts,
        lab,
        summary,
        watch,
        rows,
        proof,
        checks,
        loss_method,
        cut_ns,
        killed_ns,
        info,
        tcp_too,
        rules,
        relays,
        work,
    )
    return lab_report(run)


@dataclass(frozen=True)
class LabRun:
    """What one lab run left behind, for its report."""

    opts: NetcheckOptions
    lab: NetnsLab
    summary: dict  # the RunMonitor summary
    watch: object  # the _Watch of control/cmd and robot/state
    rows: list  # the probe's (frame_seq, capture_ns, receive_ns) per feature frame
    proof: dict
    checks: list
    loss_method: str
    cut_ns: int | None
    killed_ns: int | None
    info: dict
    tcp_too: bool
    rules: list
    relays: dict  # relay name -> its report
    work: Path


def lab_report(run: LabRun) -> dict:
    """The netcheck report (JSON fields in docs/deploy.md) of one lab run."""
    opts, summary, watch, rows, cut_ns, killed_ns = (
        run.opts,
        run.summary,
        run.watch,
        run.rows,
        run.cut_ns,
        run.killed_ns,
    )
    received_ns = [recv for _, _, recv in rows]  # wall clock at the control host, in every clock mode
    if opts.clock == Clock.LOCKSTEP:  # capture stamps are sim time: keep the counts, not the latencies
        rows = [(seq, 0, 0) for seq, _, _ in rows]
        watch.cmd_latency_ns.clear()
    counts = summary["counts"]
    rejected = sum(counts.get("commands_rejected", {}).values())
    # commands sent while the robot still ran (the control keeps answering until it is stopped)
    last_state = watch.last_state_ns()
    sent = watch.commands_sent(None if last_state is None else last_state - 20_000_000)
    return {
        "scenario": summary["scenario"],
        "controller": summary["controller"],
        "clock": opts.clock,
        "impairment": {
            "loss_pct": opts.loss_pct,
            "loss_method": run.loss_method,
            "delay_ms": opts.delay_ms,
            "jitter_ms": opts.jitter_ms,
            "reorder_pct": opts.reorder_pct,
            "duplicate_pct": opts.duplicate_pct,
            "cut_after_s": opts.cut_after_s,
            # what each impairment did, as its injector and the receiving host counted it
            "proof": run.proof,
            "checks": [c.as_dict() for c in run.checks],
        },
        "impairment_applied": not failures(run.checks),
        "impairment_failures": failures(run.checks),
        "nft_dropped_packets": run.proof.get("nft_dropped_packets"),
        **probe_report(rows),
        "capture_to_command_ms": _ms_stats(watch.cmd_latency_ns),
        **(
            {"latency_note": "lockstep: stamps are sim time, latencies are not wall-clock"}
            if opts.clock == Clock.LOCKSTEP
            else {}
        ),
        "commands_sent": sent,
        "commands_lost": max(0, sent - counts.get("commands_accepted", 0) - rejected) if sent else None,
        "commands_rejected": counts.get("commands_rejected", {}),
        "robot_stop_after_cut_ms": stop_time_ms(watch.states, cut_ns) if cut_ns else None,
        **(_cut_details(watch, cut_ns, received_ns) if cut_ns else {}),
        "control_sessions": len(watch.cmd_sessions),
        "control_resumed_after_kill_s": watch.resumed_after_s(killed_ns) if killed_ns else None,
        "commands_accepted": counts.get("commands_accepted"),
        "d_min_px": summary["d_min_px"],
        "min_distance_px": summary["min_distance_px"],
        "violation_s": summary["violation_s"],
        "final_feature_error_px": summary["final_feature_error_px"],
        "dropouts": counts.get("dropouts"),
        "watchdog_trips": counts.get("watchdog_trips"),
        "sim_time_s": summary["sim_time_s"],
        **run.info,
        "edge_to_control_links": "tcp+udp" if run.tcp_too else "udp",
        "direct_path_blocked": bool(run.rules),
        # datagrams through each relay: the feature frames took the UDP path
        "relay_forwarded": {name: (r or {}).get("forwarded") for name, r in run.relays.items()},
        "hosts": {r: h.ip for r, h in run.lab.hosts.items()},
        "log_dir": str(run.work),
    }


def _impaired(opts: NetcheckOptions) -> bool:
    """Whether the feature link is impaired in this run (a control-host kill is not a link impairment)."""
    return bool(
        opts.loss_pct
        or opts.delay_ms
        or opts.jitter_ms
        or opts.reorder_pct
        or opts.duplicate_pct
        or opts.cut_after_s is not None
    )


def _prove(
    opts: NetcheckOptions,
    loss_method: str,
    rows: list,
    loss_on_ns: int,
    cut_ns: int | None,
    info: dict,
    nft_counts: dict,
    relays: dict,
    rules: list,
) -> tuple[dict, list[Check]]:
    """What each requested impairment did (counters of nftables and the relays, the probe's frames)
    and the checks that it is visible (common.ops.netproof). ``rows`` are the probe's (seq, capture, recv)."""
    to_probe = relays.get("probe") or {}
    held = to_probe.get("held_ms") or {}
    proof: dict = {
        "nft": {name: c.as_dict() for name, c in nft_counts.items()},
        # packets the impairment's own rules dropped (not the edge-direct block, which only pins the path)
        "nft_dropped_packets": (
            sum(c.dropped for name, c in nft_counts.items() if name != "edge-direct")
            if len(nft_counts) > 1
            else None
        ),
        "edge_direct_dropped_packets": nft_counts["edge-direct"].dropped
        if "edge-direct" in nft_counts
        else None,
        "relay": relays,
        "relay_held_ms": held or None,
    }
    checks: list[Check] = []
    if not _impaired(opts):
        return proof, checks
    if not info.get("udp_link", True):
        checks.append(
            Check("link", False, "the edge's UDP feature link did not come up: nothing was impaired")
        )
    if opts.loss_pct:
        # frames captured once the loss rule was in force (the set-up is not impaired)
        after = [r for r in rows if r[1] >= loss_on_ns] if opts.clock == "realtime" else rows
        lost = probe_report(after).get("frames_lost_pct")
        proof["frames_lost_pct_while_impaired"] = lost
        if loss_method.startswith("nftables"):
            c = nft_counts.get("feature-loss")
            dropped, pct = (c.dropped, c.dropped_pct) if c else (None, None)
            checks.append(check_loss(opts.loss_pct, lost, dropped, pct, "nftables rule"))
        else:
            n = to_probe.get("forwarded", 0) + to_probe.get("dropped", 0)
            dropped = to_probe.get("dropped")
            pct = round(100.0 * dropped / n, 2) if dropped is not None and n else None
            checks.append(check_loss(opts.loss_pct, lost, dropped, pct, "relay"))
    if opts.delay_ms:
        latencies = [recv - cap for _, cap, recv in rows] if opts.clock == "realtime" else []
        p50 = round(float(np.median(latencies)) / 1e6, 3) if latencies else None
        checks.append(check_delay(opts.delay_ms, held.get("p50"), p50))
    if opts.jitter_ms:
        checks.append(check_jitter(opts.jitter_ms, held.get("p10"), held.get("p90")))
    for name, pct in (("reorder", opts.reorder_pct), ("duplicate", opts.duplicate_pct)):
        if pct:
            key = "reordered" if name == "reorder" else "duplicated"
            checks.append(check_relay_count(name, pct, to_probe.get(key), to_probe.get("forwarded")))
    if cut_ns is not None:
        # frames the relay had queued before the cut may still land within its delay
        grace_ns = int((opts.delay_ms + opts.jitter_ms + 50.0) * 1e6)
        after_cut = sum(1 for _, _, recv in rows if recv > cut_ns + grace_ns)
        proof["frames_after_cut"] = after_cut
        cut = nft_counts.get("cut")
        checks.append(check_cut(after_cut, cut.dropped if cut else None, info.get("cut_method", "")))
    if relays.get("probe") is not None or rules:
        checks.append(check_path(to_probe.get("forwarded"), len({r[0] for r in rows})))
    return proof, checks


def _cut_details(watch: _Watch, cut_ns: int, received_ns: list[int]) -> dict:
    """Speed at the cut and when the robot's watchdog went stopping/stopped after it [ms];
    ``received_ns``: when the probe in the control host got each frame [ns, wall clock]."""
    before = [s for s in watch.states if s[0] < cut_ns]
    first = {}
    for stamp, state in watch.watchdog:
        if stamp >= cut_ns and state in ("stopping", "stopped") and state not in first:
            first[state] = round((stamp - cut_ns) / 1e6, 1)
    zeros = [t for t in watch.zero_cmd_stamps if t >= cut_ns]
    late = [t for t in watch.tracking_cmd_stamps if t >= cut_ns]
    last_frame = max((t for t in received_ns if t <= cut_ns), default=None)
    return {
        # the control host's own reaction: zero commands once frames have stopped (target_timeout_s)
        "control_zero_after_cut_ms": round((min(zeros) - cut_ns) / 1e6, 1) if zeros else None,
        # ... counted as the control host counts it, from the last frame it received (a starved edge
        # under load sends at irregular intervals: that frame can be 100-250 ms before the cut)
        "last_frame_before_cut_ms": round((cut_ns - last_frame) / 1e6, 1) if last_frame else None,
        "control_zero_after_last_frame_ms": (
            round((min(zeros) - last_frame) / 1e6, 1) if zeros and last_frame else None
        ),
        # the last command computed from a frame received before the cut, sent after it (a control host
        # that lags its frames keeps the robot moving this long; the watchdog counts from there)
        "last_tracking_command_after_cut_ms": round((max(late) - cut_ns) / 1e6, 1) if late else None,
        "speed_at_cut": {"linear_m_s": before[-1][1], "angular_rad_s": before[-1][2]} if before else None,
        "watchdog_stopping_after_cut_ms": first.get("stopping"),
        "watchdog_stopped_after_cut_ms": first.get("stopped"),
    }


def _accepted(monitor) -> int:
    return int((monitor.last_state.get("counters") or {}).get("accepted", 0))


def _cut(lab: NetnsLab, pg: ProcessGroup, edge_ip: str, use_nft: bool) -> int:
    """Cut the feature link now: everything from the edge and every feature datagram, at the control host.

    Returns the cut time [ns, wall clock]: when nft returned, i.e. when the rule was in force (the
    ``ip netns exec nft`` calls take 10-50 ms on a loaded machine).
    """
    if use_nft:
        ports = f"udp dport {{ {FEATURE_PORT}, {PROBE_UDP_PORT} }}"
        lab.set_ingress_rules(
            "control",
            [IngressRule(f"ip saddr {edge_ip}", 100.0, "edge-direct"), IngressRule(ports, 100.0, "cut")],
        )
    else:
        for name in ("relay0", "relay1"):
            pg[name].signal_group(signal.SIGUSR1)
    return time.time_ns()


# ---------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="three-static")
    parser.add_argument("--controller", choices=Controller.values(), default=Controller.HIERARCHICAL.value)
    parser.add_argument("--perception", choices=Perception.values(), default=Perception.SYNTHETIC.value)
    parser.add_argument("--clock", choices=Clock.values(), default=Clock.REALTIME.value)
    parser.add_argument("--loss", type=float, default=0.0, metavar="PCT", help="feature-link loss [%%]")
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


def exit_code(report: dict) -> int:
    """0 when the run finished and every requested impairment was visible; else 1, with the reason on
    stderr (a run whose impairment did not apply proves nothing about the loop under impairment)."""
    code = 0
    if report["ended_by"] != "finished":
        print(f"netcheck: FAILED: the run ended by {report['ended_by']}", file=sys.stderr)
        code = 1
    for line in report["impairment_failures"]:
        print(f"netcheck: FAILED: impairment not applied: {line}", file=sys.stderr)
        code = 1
    return code


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--probe":
        sys.exit(_probe_main(sys.argv[2:]))
    sys.exit(2)
