"""``sightline bench transport``: one-way latency of feature frames between two processes on loopback.

A sender process publishes frames of ``72 * tags`` bytes (the perception/features wire size) every
``period_us``; a receiver process stamps each arrival. Both read ``time.monotonic_ns()``, i.e.
CLOCK_MONOTONIC, which is one system-wide clock on Linux, so ``t_recv - t_send`` is a true one-way
latency [us] without clock synchronisation. The same sender/receiver pair runs over a raw UDP socket
in the same invocation: that is the floor no middleware can beat on this machine.

Zenoh settings that matter (see docs/benchmarks.md ``## transport``): express (no batching wait),
priority REAL_TIME, congestion control DROP, ZENOH_RUNTIME handover (common.wire.session.LOW_LATENCY_RUNTIME),
the locator (tcp/ or udp/), the lowlatency unicast transport, and above all the number of thread
wake-ups per sample, which is what a sample costs on a small VM (each wake-up 15-50 us here):

* raw UDP: 1 (the receiving thread);
* Zenoh, standard transport: +1 on the sender (``put`` queues the message and wakes the tx task);
  ``--lowlatency`` writes from the calling thread instead;
* Zenoh, receiver: the network thread, +1 if the Python code runs on another thread
  (``--receiver thread``: zenoh-python's default for a plain callable; ``queue``: that callback feeding
  a queue.Queue read by the main thread, as control_host/service.py does, +2; ``fifo``: a FifoChannel
  read by the main thread), +0 for ``direct`` (common.wire.session.network_thread_callback: the callback
  runs on the network thread), +1 for ``direct-queue`` (that callback feeding the main thread's queue).

``--layout`` pins both processes: ``same-cpu`` (the receiver only runs once the sender sleeps) or
``split-cpu`` (every wake-up is a cross-CPU one, as between two hosts); ``free`` leaves placement to the
scheduler, which on this 2-vCPU VM puts the raw-UDP receiver on the sender's CPU almost always and the
Zenoh network thread there only sometimes (reported as ``same_cpu_fraction``).

Children are started as ``python -m common.wire.bench_peer <spec>`` (common/wire/bench_peer.py) so that each gets its own
ZENOH_RUNTIME (read once, at the first zenoh.open of a process).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys

import numpy as np

from common.machine import cpu_model
from common.wire.bench_peer import RECEIVERS, RECORD_BYTES, _free_udp_port
from common.wire.session import LOW_LATENCY_RUNTIME, free_tcp_port

LAYOUTS = ("free", "same-cpu", "split-cpu")


# ---------------------------------------------------------------- child roles


# ---------------------------------------------------------------- orchestration
def _spawn(spec: dict, runtime: str | None) -> subprocess.Popen:
    env = dict(os.environ)
    env.pop("ZENOH_RUNTIME", None)
    if runtime:
        env["ZENOH_RUNTIME"] = runtime
    return subprocess.Popen(
        [sys.executable, "-m", "common.wire.bench_peer", json.dumps(spec)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )


def _result(proc: subprocess.Popen, timeout_s: float) -> dict:
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    for line in out.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"bench child failed (exit {proc.returncode})")


def _pair(recv_spec: dict, send_spec: dict, runtime: str | None, timeout_s: float) -> dict:
    recv = _spawn(recv_spec, runtime)
    try:
        line = recv.stdout.readline()
        if not line.startswith("READY"):
            raise RuntimeError("bench receiver did not start")
        sent = _result(_spawn(send_spec, runtime), timeout_s)
        return {"recv": _result(recv, timeout_s), "send": sent}
    finally:
        if recv.poll() is None:
            recv.kill()
            recv.wait()


def _stats(arrivals: list, sent: int, send_cpu: list[int] | None = None) -> dict:
    """Latency statistics [us] of (seq, latency ns, receiver CPU) arrivals.

    ``same_cpu_fraction``: share of samples stamped on the CPU the sender was on just after sending
    (the receiving thread was woken on the sender's CPU, and ran once the sender slept).
    """
    if not arrivals:
        return {"median_us": None, "p99_us": None, "max_us": None, "received": 0, "sent": sent}
    us = np.asarray([a[1] for a in arrivals], dtype=float) / 1e3
    out = {
        "median_us": round(float(np.median(us)), 1),
        "p99_us": round(float(np.percentile(us, 99)), 1),
        "max_us": round(float(us.max()), 1),
        "received": int(us.size),
        "sent": sent,
    }
    if send_cpu:
        same = [a[2] >= 0 and a[0] < len(send_cpu) and a[2] == send_cpu[a[0]] for a in arrivals]
        out["same_cpu_fraction"] = round(sum(same) / len(same), 2)
    return out


def _layout_cpus(layout: str) -> tuple[int | None, int | None]:
    """(sender CPU, receiver CPU) for a layout; None = not pinned."""
    if layout == "free":
        return None, None
    cpus = sorted(os.sched_getaffinity(0))
    if layout == "same-cpu":
        return cpus[-1], cpus[-1]
    if len(cpus) < 2:
        raise ValueError("layout split-cpu needs 2 CPUs")
    return cpus[0], cpus[-1]


def measure(
    tags: int = 4,
    count: int = 2000,
    warmup: int = 200,
    period_us: float = 1000.0,
    locator: str = "tcp",
    runtime: str = "low-latency",
    express: bool = True,
    priority: str = "real_time",
    congestion: str = "drop",
    batching: bool = True,
    lowlatency: bool = False,
    receiver: str = "thread",
    layout: str = "free",
    rt_priority: int = 0,
) -> dict:
    """One UDP-floor run and one Zenoh run with the given settings; latencies [us].

    ``rt_priority`` > 0 runs both processes SCHED_FIFO at that priority (needs root or CAP_SYS_NICE).
    """
    send_cpu, recv_cpu = _layout_cpus(layout)
    timeout_s = 30.0 + (count + warmup) * period_us * 1e-6 * 3
    udp_port = _free_udp_port()
    endpoint = f"{locator}/127.0.0.1:{free_tcp_port() if locator == 'tcp' else _free_udp_port()}"
    opts = {
        "express": express,
        "priority": priority,
        "congestion": congestion,
        "batching": batching,
        "lowlatency": lowlatency,
    }
    common = {"endpoint": endpoint, "udp_port": udp_port, "count": count, "rt_priority": rt_priority}
    recv = {"role": "recv", **common, "batching": batching, "lowlatency": lowlatency}
    recv |= {"timeout_s": timeout_s, "receiver": receiver, "cpu": recv_cpu}
    send = {"role": "send", **common, "warmup": warmup, "period_us": period_us, "tags": tags}
    send |= {"opts": opts, "cpu": send_cpu}
    lat = _pair(recv, send, _runtime_env(runtime), timeout_s)
    got, sent = lat["recv"], lat["send"]
    z = _stats(got["zenoh"], count, sent["cpu"]["zenoh"])
    u = _stats(got["udp"], count, sent["cpu"]["udp"])
    if sent["put_ns"]:  # the publisher.put call itself, on the sender [us]
        z["put_median_us"] = round(float(np.median(sent["put_ns"])) / 1e3, 1)
    ratio = round(z["median_us"] / u["median_us"], 2) if z["median_us"] and u["median_us"] else None
    return {
        "zenoh": z,
        "udp": u,
        "median_ratio": ratio,
        "goal_met": bool(ratio is not None and ratio <= 2.0 and z["p99_us"] <= 1000.0),
        "settings": {
            "payload_bytes": RECORD_BYTES * tags,
            "tags": tags,
            "count": count,
            "period_us": period_us,
            "locator": locator,
            "runtime": runtime,
            "zenoh_runtime": _runtime_env(runtime) or "(zenoh default)",
            "clock": "CLOCK_MONOTONIC (time.monotonic_ns) in both processes",
            "receiver": receiver,
            "layout": layout,
            "rt_priority": rt_priority,
            **opts,
        },
        "machine": {
            "cpus": os.cpu_count(),
            "processor": cpu_model(),
            "python": platform.python_version(),
            "load_avg_1min": round(os.getloadavg()[0], 2),
        },
    }


def aggregate(runs: list[dict]) -> dict:
    """Several ``measure`` results of one setting: medians/p99s are the median over runs (noisy machine)."""
    if len(runs) == 1:
        return runs[0]
    out = dict(runs[-1])
    for kind in ("zenoh", "udp"):
        keys = ("median_us", "p99_us", "max_us", "put_median_us", "same_cpu_fraction")
        vals = {k: [r[kind][k] for r in runs if r[kind].get(k) is not None] for k in keys}
        out[kind] = {
            k: (round(float(np.median(v)), 2 if k == "same_cpu_fraction" else 1) if v else None)
            for k, v in vals.items()
            if v or k in keys[:3]
        }
        out[kind]["received"] = sum(r[kind]["received"] for r in runs)
        out[kind]["sent"] = sum(r[kind]["sent"] for r in runs)
    z, u = out["zenoh"], out["udp"]
    out["median_ratio"] = (
        round(z["median_us"] / u["median_us"], 2) if z["median_us"] and u["median_us"] else None
    )
    out["goal_met"] = bool(
        out["median_ratio"] is not None and out["median_ratio"] <= 2.0 and z["p99_us"] <= 1000.0
    )
    out["runs"] = [
        {
            "zenoh": r["zenoh"],
            "udp": r["udp"],
            "median_ratio": r["median_ratio"],
            "load_avg_1min": r["machine"]["load_avg_1min"],
        }
        for r in runs
    ]
    out["settings"] = {**out["settings"], "repeat": len(runs)}
    return out


def repeated(repeat: int, **settings) -> dict:
    """``measure`` ``repeat`` times and aggregate."""
    return aggregate([measure(**settings) for _ in range(max(1, repeat))])


def sweep(repeat: int, base: dict, table=None) -> list[dict]:
    """Every row of ``table`` (default SWEEP), interleaved: run r of every row before run r+1 of any,
    so that a slow spell of the shared machine does not land on one row only."""
    table = SWEEP if table is None else table
    runs: dict[str, list[dict]] = {label: [] for label, _ in table}
    for _ in range(max(1, repeat)):
        for label, over in table:
            runs[label].append(measure(**{**base, **over}))
    return [{"label": label, **aggregate(runs[label])} for label, _ in table]


def _runtime_env(runtime: str) -> str | None:
    """ZENOH_RUNTIME for a runtime choice: 'low-latency', 'default' or a literal RON string."""
    if runtime == "low-latency":
        return LOW_LATENCY_RUNTIME
    if runtime == "default":
        return None
    return runtime


SWEEP = [  # (label, overrides): what each Zenoh knob buys, one at a time
    (
        "defaults (default runtime, express off, DATA, BLOCK), tcp/",
        {"runtime": "default", "express": False, "priority": "data", "congestion": "block"},
    ),
    ("express", {"runtime": "default", "express": True, "priority": "data", "congestion": "block"}),
    ("express+rt+drop", {"runtime": "default"}),
    ("+ low-latency runtime (the services' publisher settings)", {}),
    ("+ udp/ locator (the services' feature link)", {"locator": "udp"}),
    (
        "udp/, receiver: callback -> queue.Queue -> main thread (control host)",
        {"locator": "udp", "receiver": "queue"},
    ),
    ("udp/, receiver: FifoChannel, main thread recv()", {"locator": "udp", "receiver": "fifo"}),
    ("udp/, receiver: direct callback (network thread)", {"locator": "udp", "receiver": "direct"}),
    (
        "udp/, receiver: direct callback -> queue.Queue -> main thread",
        {"locator": "udp", "receiver": "direct-queue"},
    ),
    ("lowlatency transport (QoS off), tcp/", {"lowlatency": True}),
    ("lowlatency transport, tcp/, direct callback", {"lowlatency": True, "receiver": "direct"}),
    (
        "lowlatency transport, udp/, direct callback",
        {"lowlatency": True, "locator": "udp", "receiver": "direct"},
    ),
    (
        "lowlatency, tcp/, direct, both on one CPU",
        {"lowlatency": True, "receiver": "direct", "layout": "same-cpu"},
    ),
    (
        "lowlatency, tcp/, direct, sender and receiver on 2 CPUs",
        {"lowlatency": True, "receiver": "direct", "layout": "split-cpu"},
    ),
    ("services' settings, udp/, sender and receiver on 2 CPUs", {"locator": "udp", "layout": "split-cpu"}),
]
# Not in the table: batching off (transport/link/tx/queue/batching/enabled: false) stalled delivery for
# seconds and lost 95-98 % of the frames in zenoh 1.10.2; `--no-batching` still measures it.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--tags", type=int, default=4, help="tags per frame (72 B each)")
    parser.add_argument("--count", type=int, default=2000, help="measured frames")
    parser.add_argument("--warmup", type=int, default=200, help="frames sent before measuring")
    parser.add_argument("--period-us", type=float, default=1000.0, help="send period [us]")
    parser.add_argument("--locator", choices=("tcp", "udp"), default="tcp")
    parser.add_argument(
        "--runtime",
        default="low-latency",
        help="ZENOH_RUNTIME: 'low-latency' (common.wire.session.LOW_LATENCY_RUNTIME), 'default', or a RON string",
    )
    parser.add_argument("--no-express", dest="express", action="store_false")
    parser.add_argument("--priority", choices=("real_time", "data"), default="real_time")
    parser.add_argument("--congestion", choices=("drop", "block"), default="drop")
    parser.add_argument("--no-batching", dest="batching", action="store_false")
    parser.add_argument(
        "--lowlatency", action="store_true", help="Zenoh lowlatency unicast transport (turns QoS off)"
    )
    parser.add_argument(
        "--receiver",
        choices=RECEIVERS,
        default="thread",
        help="how the subscriber hands samples to Python: thread (zenoh-python's callback thread, default), "
        "queue (that callback -> queue.Queue -> main thread), fifo (FifoChannel, main thread recv), "
        "direct (Callback(indirect=False), on the network thread), direct-queue (direct -> queue.Queue)",
    )
    parser.add_argument(
        "--layout",
        choices=LAYOUTS,
        default="free",
        help="free (scheduler places threads), same-cpu (both processes pinned to one CPU), "
        "split-cpu (sender and receiver pinned to different CPUs, like two hosts)",
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="run sender and receiver SCHED_FIFO at this priority (1-99; root/CAP_SYS_NICE), 0 = normal",
    )
    parser.add_argument(
        "--sweep", action="store_true", help="run each setting of the sweep table, interleaved"
    )
    parser.add_argument("--repeat", type=int, default=3, help="independent runs; report the median over runs")


def run(args: argparse.Namespace) -> int:
    base = {
        "tags": args.tags,
        "count": args.count,
        "warmup": args.warmup,
        "period_us": args.period_us,
        "locator": args.locator,
        "runtime": args.runtime,
        "express": args.express,
        "priority": args.priority,
        "congestion": args.congestion,
        "batching": args.batching,
        "lowlatency": args.lowlatency,
        "receiver": args.receiver,
        "layout": args.layout,
        "rt_priority": args.rt_priority,
    }
    if args.sweep:
        out: dict | list = sweep(args.repeat, base)
    else:
        out = repeated(args.repeat, **base)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in out if isinstance(out, list) else [out]:
            z, u = r["zenoh"], r["udp"]
            print(
                f"{r.get('label', 'zenoh')}: zenoh median {z['median_us']} us p99 {z['p99_us']} us "
                f"(put {z.get('put_median_us')} us, same CPU {z.get('same_cpu_fraction')}) | "
                f"udp median {u['median_us']} us p99 {u['p99_us']} us (same CPU {u.get('same_cpu_fraction')}) | "
                f"ratio {r['median_ratio']}"
            )
    return 0
