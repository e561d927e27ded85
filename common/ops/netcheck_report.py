"""netcheck's report: the probe's latency and loss figures, the proof that each impairment applied,
the report JSON (docs/deploy.md) and the exit status."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.modes import Clock
from common.ops.netcheck_lab import NetcheckOptions, _impaired
from common.ops.netcheck_watch import _cut_details, stop_time_ms
from common.ops.netns import NetnsLab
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
            "loss_ports": list(opts.loss_ports),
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
