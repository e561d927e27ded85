"""netcheck's supervision: the feature probe, bringing the services up, the run loop (cut, control
kill and restart), and what control/cmd and robot/state showed meanwhile."""

from __future__ import annotations

import json
import logging
import signal
import struct
import threading
import time
from pathlib import Path

import numpy as np

from common.ops.netcheck_lab import FEATURE_UDP_PORTS
from common.ops.netns import IngressRule, NetnsLab
from common.ops.procs import ProcessGroup
from common.wire.keys import Keys

log = logging.getLogger("sightline.netcheck")


STOP_LINEAR, STOP_ANGULAR = 2e-3, 1e-2  # "stopped": measured camera speed below these [m/s], [rad/s]
_ATT = struct.Struct("<QQ")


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


def stop_stamp_ns(states: list[tuple[int, float, float]], cut_ns: int) -> int | None:
    """Stamp of the first robot/state at or after the cut after which the camera stays still [ns].

    ``states``: (stamp_ns, |v| [m/s], |w| [rad/s]) in arrival order (measured camera twist).
    """
    after = [s for s in states if s[0] >= cut_ns]
    for i, (stamp, v, w) in enumerate(after):
        if (
            v < STOP_LINEAR
            and w < STOP_ANGULAR
            and all(x[1] < STOP_LINEAR and x[2] < STOP_ANGULAR for x in after[i:])
        ):
            return stamp
    return None


def stop_time_ms(states: list[tuple[int, float, float]], cut_ns: int) -> float | None:
    """Time from the cut to the first robot/state after which the camera stays still [ms]."""
    stamp = stop_stamp_ns(states, cut_ns)
    return None if stamp is None else round((stamp - cut_ns) / 1e6, 1)


class _Watch:
    """Subscriptions of this process's session: robot/state speeds and control/cmd latencies."""

    def __init__(self, session, keys: Keys):
        from common.wire import protocol

        self._lock = threading.Lock()
        self.states: list[tuple[int, float, float]] = []
        self.watchdog: list[tuple[int, str]] = []  # (stamp_ns, robot watchdog state)
        self.slipped_ms: list[tuple[int, float]] = []  # (stamp_ns, CPU time the robot lost so far [ms])
        self.sim_s: list[tuple[int, float]] = []  # (stamp_ns, the robot's sim time [s])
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
            slipped = (m.get("counters") or {}).get("realtime_slipped_ms")
            sim_t = m.get("t")
            with self._lock:
                self.states.append(row)
                self.watchdog.append((row[0], str(m.get("watchdog", ""))))
                if isinstance(slipped, int | float):
                    self.slipped_ms.append((row[0], float(slipped)))
                if isinstance(sim_t, int | float):
                    self.sim_s.append((row[0], float(sim_t)))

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
        ports = f"udp dport {{ {', '.join(map(str, opts.loss_ports))} }}"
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
    stop_ns = stop_stamp_ns(watch.states, cut_ns)  # exact: a rounded stop time can miss its own state
    # wall time the robot process lost between the cut and its stop (its sim froze meanwhile: counted by
    # the robot as realtime_slipped_ms); nonzero means the stop time measures the CPU, not the watchdog
    slip_before = [x for t, x in watch.slipped_ms if t < cut_ns]
    slip_until = [x for t, x in watch.slipped_ms if stop_ns is not None and t <= stop_ns]
    slipped = round(slip_until[-1] - slip_before[-1], 1) if slip_before and slip_until else None
    # the arm's own motion after the cut: robot sim time from its last state before the cut (<= 10 ms
    # early: an upper bound) to the stop; the sim, hence the arm, is frozen while its process is starved
    sim_before = [x for t, x in watch.sim_s if t < cut_ns]
    sim_stop = [x for t, x in watch.sim_s if stop_ns is not None and t <= stop_ns]
    stop_sim_ms = round(1e3 * (sim_stop[-1] - sim_before[-1]), 1) if sim_before and sim_stop else None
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
        "robot_slipped_after_cut_ms": slipped,
        "robot_stop_after_cut_sim_ms": stop_sim_ms,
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
        ports = f"udp dport {{ {', '.join(map(str, FEATURE_UDP_PORTS))} }}"
        lab.set_ingress_rules(
            "control",
            [IngressRule(f"ip saddr {edge_ip}", 100.0, "edge-direct"), IngressRule(ports, 100.0, "cut")],
        )
    else:
        for name in ("relay0", "relay1"):
            pg[name].signal_group(signal.SIGUSR1)
    return time.time_ns()
