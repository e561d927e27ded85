"""``sightline bench transport``: one-way latency of feature frames between two processes on loopback.

A sender process publishes frames of ``72 * tags`` bytes (the perception/features wire size) every
``period_us``; a receiver process stamps each arrival. Both read ``time.monotonic_ns()``, i.e.
CLOCK_MONOTONIC, which is one system-wide clock on Linux, so ``t_recv - t_send`` is a true one-way
latency [us] without clock synchronisation. The same sender/receiver pair runs over a raw UDP socket
in the same invocation: that is the floor no middleware can beat on this machine.

Zenoh settings that matter (see docs/benchmarks.md ``## transport``): express (no batching wait),
priority REAL_TIME, congestion control DROP, ZENOH_RUNTIME handover (common.transport.LOW_LATENCY_RUNTIME),
and the locator (tcp/ or udp/).

Children are started as ``python -m common.bench_transport <role> ...`` so that each gets its own
ZENOH_RUNTIME (read once, at the first zenoh.open of a process).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import struct
import subprocess
import sys
import time

import numpy as np

from common.bench import cpu_model
from common.transport import LOW_LATENCY_RUNTIME, build_config, free_tcp_port

RECORD_BYTES = 72  # one tag record on perception/features [B]
KEY = "sightline/bench/transport"
_HEAD = struct.Struct("<QQ")  # (seq, send monotonic ns): also the feature attachment layout
_STOP_SEQ = 2**63


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _payload(tags: int) -> bytearray:
    return bytearray(os.urandom(RECORD_BYTES * tags))


def _zenoh_config(endpoint: str, listen: bool, batching: bool, lowlatency: bool = False):
    conf = build_config("peer", [] if listen else [endpoint], [endpoint] if listen else [])
    if lowlatency:  # Zenoh's low-latency unicast transport: no tx pipeline thread; needs QoS off
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    if not batching:
        conf.insert_json5("transport/link/tx/queue/batching/enabled", "false")
    for key, value in json.loads(os.environ.get("SIGHTLINE_BENCH_ZENOH", "{}")).items():
        conf.insert_json5(
            key, json.dumps(value)
        )  # extra settings to try, e.g. {"transport/qos/enabled": false}
    return conf


# ---------------------------------------------------------------- child roles
def _recv(
    endpoint: str, udp_port: int, count: int, batching: bool, timeout_s: float, lowlatency: bool = False
) -> dict:
    """Receiver: a Zenoh subscriber and a UDP socket thread in one process, stamping arrivals."""
    import threading

    import zenoh

    lat = {"zenoh": [], "udp": []}
    done = {"zenoh": threading.Event(), "udp": threading.Event()}

    def arrival(kind: str, head: bytes, now: int) -> None:
        seq, sent = _HEAD.unpack_from(head)
        if seq == _STOP_SEQ:
            done[kind].set()
        else:
            lat[kind].append(now - sent)

    def udp_loop(sock: socket.socket) -> None:
        while not done["udp"].is_set():
            try:
                data = sock.recv(65536)
            except (TimeoutError, OSError):
                return
            arrival("udp", data, time.monotonic_ns())

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", udp_port))
    sock.settimeout(timeout_s)
    thread = threading.Thread(target=udp_loop, args=(sock,), daemon=True)
    thread.start()
    with zenoh.open(
        _zenoh_config(endpoint, listen=True, batching=batching, lowlatency=lowlatency)
    ) as session:
        sub = session.declare_subscriber(
            KEY, lambda sample: arrival("zenoh", sample.attachment.to_bytes(), time.monotonic_ns())
        )
        print("READY", flush=True)
        done["zenoh"].wait(timeout_s)
        done["udp"].wait(1.0)
        sub.undeclare()
    sock.close()
    return {"zenoh": lat["zenoh"][-count:], "udp": lat["udp"][-count:]}


def _send(
    endpoint: str, udp_port: int, count: int, warmup: int, period_us: float, tags: int, opts: dict
) -> dict:
    """Sender: alternates a UDP datagram and a Zenoh put, half a period apart, so both see the same load."""
    import zenoh

    payload = bytes(_payload(tags))
    datagram = bytearray(_HEAD.size) + bytearray(payload)
    half_period_s = period_us * 0.5e-6
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    conf = _zenoh_config(endpoint, listen=False, batching=opts["batching"], lowlatency=opts["lowlatency"])
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(
            KEY,
            express=opts["express"],
            priority=zenoh.Priority.REAL_TIME if opts["priority"] == "real_time" else zenoh.Priority.DATA,
            congestion_control=zenoh.CongestionControl.DROP
            if opts["congestion"] == "drop"
            else zenoh.CongestionControl.BLOCK,
        )
        deadline = time.monotonic() + 10.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)
        for seq in range(warmup + count):
            _HEAD.pack_into(datagram, 0, seq, time.monotonic_ns())
            udp.sendto(datagram, ("127.0.0.1", udp_port))
            time.sleep(half_period_s)
            pub.put(payload, attachment=_HEAD.pack(seq, time.monotonic_ns()))
            time.sleep(half_period_s)
        for _ in range(5):  # the stop markers may be lost (udp/ locator, raw UDP)
            _HEAD.pack_into(datagram, 0, _STOP_SEQ, 0)
            udp.sendto(datagram, ("127.0.0.1", udp_port))
            pub.put(b"", attachment=_HEAD.pack(_STOP_SEQ, 0))
            time.sleep(0.02)
    udp.close()
    return {}


def _child_main(argv: list[str]) -> int:
    spec = json.loads(argv[0])
    role = spec.pop("role")
    fn = {"recv": _recv, "send": _send}[role]
    out = fn(**spec)
    print("RESULT " + json.dumps(out), flush=True)
    return 0


# ---------------------------------------------------------------- orchestration
def _spawn(spec: dict, runtime: str | None) -> subprocess.Popen:
    env = dict(os.environ)
    env.pop("ZENOH_RUNTIME", None)
    if runtime:
        env["ZENOH_RUNTIME"] = runtime
    return subprocess.Popen(
        [sys.executable, "-m", "common.bench_transport", json.dumps(spec)],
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
        _result(_spawn(send_spec, runtime), timeout_s)
        return _result(recv, timeout_s)
    finally:
        if recv.poll() is None:
            recv.kill()
            recv.wait()


def _stats(lat_ns: list[int], sent: int) -> dict:
    if not lat_ns:
        return {"median_us": None, "p99_us": None, "max_us": None, "received": 0, "sent": sent}
    us = np.asarray(lat_ns, dtype=float) / 1e3
    return {
        "median_us": round(float(np.median(us)), 1),
        "p99_us": round(float(np.percentile(us, 99)), 1),
        "max_us": round(float(us.max()), 1),
        "received": int(us.size),
        "sent": sent,
    }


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
) -> dict:
    """One UDP-floor run and one Zenoh run with the given settings; latencies [us]."""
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
    lat = _pair(
        {
            "role": "recv",
            "endpoint": endpoint,
            "udp_port": udp_port,
            "count": count,
            "batching": batching,
            "lowlatency": lowlatency,
            "timeout_s": timeout_s,
        },
        {
            "role": "send",
            "endpoint": endpoint,
            "udp_port": udp_port,
            "count": count,
            "warmup": warmup,
            "period_us": period_us,
            "tags": tags,
            "opts": opts,
        },
        _runtime_env(runtime),
        timeout_s,
    )
    zen, udp = lat["zenoh"], lat["udp"]
    z, u = _stats(zen, count), _stats(udp, count)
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
            **opts,
        },
        "machine": {"cpus": os.cpu_count(), "processor": cpu_model(), "python": platform.python_version()},
    }


def repeated(repeat: int, **settings) -> dict:
    """``measure`` ``repeat`` times; medians/p99s are the median over runs (this machine is noisy)."""
    runs = [measure(**settings) for _ in range(max(1, repeat))]
    if len(runs) == 1:
        return runs[0]
    out = dict(runs[-1])
    for kind in ("zenoh", "udp"):
        vals = {
            k: [r[kind][k] for r in runs if r[kind][k] is not None] for k in ("median_us", "p99_us", "max_us")
        }
        out[kind] = {k: (round(float(np.median(v)), 1) if v else None) for k, v in vals.items()}
        out[kind]["received"] = sum(r[kind]["received"] for r in runs)
        out[kind]["sent"] = sum(r[kind]["sent"] for r in runs)
    z, u = out["zenoh"], out["udp"]
    out["median_ratio"] = (
        round(z["median_us"] / u["median_us"], 2) if z["median_us"] and u["median_us"] else None
    )
    out["goal_met"] = bool(
        out["median_ratio"] is not None and out["median_ratio"] <= 2.0 and z["p99_us"] <= 1000.0
    )
    out["runs"] = [{"zenoh": r["zenoh"], "udp": r["udp"], "median_ratio": r["median_ratio"]} for r in runs]
    out["settings"] = {**out["settings"], "repeat": len(runs)}
    return out


def _runtime_env(runtime: str) -> str | None:
    """ZENOH_RUNTIME for a runtime choice: 'low-latency', 'default' or a literal RON string."""
    if runtime == "low-latency":
        return LOW_LATENCY_RUNTIME
    if runtime == "default":
        return None
    return runtime


SWEEP = [  # (label, overrides): what each Zenoh knob buys, one at a time from the defaults
    ("defaults", {"runtime": "default", "express": False, "priority": "data", "congestion": "block"}),
    ("express", {"runtime": "default", "express": True, "priority": "data", "congestion": "block"}),
    ("express+rt+drop", {"runtime": "default"}),
    ("low-latency runtime", {}),
    ("low-latency runtime, udp/", {"locator": "udp"}),
    ("low-latency runtime, lowlatency transport (QoS off)", {"lowlatency": True}),
    ("low-latency runtime, lowlatency transport, udp/", {"lowlatency": True, "locator": "udp"}),
    ("low-latency runtime, no batching", {"batching": False}),
]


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
        help="ZENOH_RUNTIME: 'low-latency' (common.transport.LOW_LATENCY_RUNTIME), 'default', or a RON string",
    )
    parser.add_argument("--no-express", dest="express", action="store_false")
    parser.add_argument("--priority", choices=("real_time", "data"), default="real_time")
    parser.add_argument("--congestion", choices=("drop", "block"), default="drop")
    parser.add_argument("--no-batching", dest="batching", action="store_false")
    parser.add_argument(
        "--lowlatency", action="store_true", help="Zenoh lowlatency unicast transport (turns QoS off)"
    )
    parser.add_argument("--sweep", action="store_true", help="run each setting of the sweep table")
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
    }
    if args.sweep:
        results = [{"label": label, **repeated(args.repeat, **{**base, **over})} for label, over in SWEEP]
        out: dict | list = results
    else:
        out = repeated(args.repeat, **base)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in out if isinstance(out, list) else [out]:
            z, u = r["zenoh"], r["udp"]
            print(
                f"{r.get('label', 'zenoh')}: zenoh median {z['median_us']} us p99 {z['p99_us']} us | "
                f"udp median {u['median_us']} us p99 {u['p99_us']} us | ratio {r['median_ratio']}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
