"""The two processes of ``sightline bench transport`` (common/wire/bench.py): sender and receiver.

Started as ``python -m common.wire.bench_peer '<json spec>'`` so that each gets its own ZENOH_RUNTIME
(read once, at the first zenoh.open of a process); prints ``RESULT <json>`` when done.
"""

from __future__ import annotations

import ctypes
import json
import os
import queue
import socket
import struct
import sys
import threading
import time

from common.wire.session import build_config, network_thread_callback

RECORD_BYTES = 72  # one tag record on perception/features [B]
KEY = "sightline/bench/transport"
_HEAD = struct.Struct("<QQ")  # (seq, send monotonic ns): also the feature attachment layout
_STOP_SEQ = 2**63
RECEIVERS = ("thread", "queue", "fifo", "direct", "direct-queue")


try:  # which CPU a stamp was taken on (vDSO getcpu, < 1 us): tells same-CPU from cross-CPU wake-ups
    _getcpu = ctypes.CDLL(None).sched_getcpu
except (OSError, AttributeError):  # not glibc/Linux: report -1

    def _getcpu() -> int:
        return -1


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


def _recv(
    endpoint: str,
    udp_port: int,
    count: int,
    batching: bool,
    timeout_s: float,
    lowlatency: bool = False,
    receiver: str = "thread",
) -> dict:
    """Receiver: a Zenoh subscriber and a UDP socket thread in one process, stamping arrivals.

    Each arrival is kept as (latency [ns], CPU it was stamped on).
    """
    import zenoh

    lat = {"zenoh": [], "udp": []}
    done = {"zenoh": threading.Event(), "udp": threading.Event()}

    def arrival(kind: str, head: bytes, now: int) -> None:
        seq, sent = _HEAD.unpack_from(head)
        if seq == _STOP_SEQ:
            done[kind].set()
        else:
            lat[kind].append((seq, now - sent, _getcpu()))

    def udp_loop(sock: socket.socket) -> None:
        while not done["udp"].is_set():
            try:
                data = sock.recv(65536)
            except (TimeoutError, OSError):
                return
            arrival("udp", data, time.monotonic_ns())

    def on_sample(sample) -> None:
        arrival("zenoh", sample.attachment.to_bytes(), time.monotonic_ns())

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", udp_port))
    sock.settimeout(timeout_s)
    thread = threading.Thread(target=udp_loop, args=(sock,), daemon=True)
    thread.start()
    with zenoh.open(
        _zenoh_config(endpoint, listen=True, batching=batching, lowlatency=lowlatency)
    ) as session:
        deadline = time.monotonic() + timeout_s
        q: queue.Queue = queue.Queue()

        def to_queue(sample) -> None:
            q.put((sample.attachment.to_bytes(), sample.payload.to_bytes()))

        if receiver == "direct":
            sub = session.declare_subscriber(KEY, network_thread_callback(on_sample))
        elif receiver == "direct-queue":
            sub = session.declare_subscriber(KEY, network_thread_callback(to_queue))
        elif receiver == "fifo":
            sub = session.declare_subscriber(KEY, zenoh.handlers.FifoChannel(256))
        elif receiver == "queue":
            sub = session.declare_subscriber(KEY, to_queue)
        else:
            sub = session.declare_subscriber(KEY, on_sample)
        print("READY", flush=True)
        if receiver == "fifo":  # the main thread blocks in recv (GIL released) until a sample is queued
            while not done["zenoh"].is_set() and time.monotonic() < deadline:
                on_sample(sub.recv())
        elif receiver in ("queue", "direct-queue"):  # the control host's pattern: get with a timeout
            while not done["zenoh"].is_set() and time.monotonic() < deadline:
                try:
                    head, _ = q.get(timeout=0.033)
                except queue.Empty:
                    continue
                arrival("zenoh", head, time.monotonic_ns())
        else:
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
        cpu = {"zenoh": [], "udp": []}
        put_ns = []
        for seq in range(warmup + count):
            _HEAD.pack_into(datagram, 0, seq, time.monotonic_ns())
            udp.sendto(datagram, ("127.0.0.1", udp_port))
            cpu["udp"].append(_getcpu())
            time.sleep(half_period_s)
            t0 = time.monotonic_ns()
            pub.put(payload, attachment=_HEAD.pack(seq, t0))
            put_ns.append(time.monotonic_ns() - t0)
            cpu["zenoh"].append(_getcpu())
            time.sleep(half_period_s)
        for _ in range(5):  # the stop markers may be lost (udp/ locator, raw UDP)
            _HEAD.pack_into(datagram, 0, _STOP_SEQ, 0)
            udp.sendto(datagram, ("127.0.0.1", udp_port))
            pub.put(b"", attachment=_HEAD.pack(_STOP_SEQ, 0))
            time.sleep(0.02)
    udp.close()
    return {"cpu": cpu, "put_ns": put_ns[warmup:]}


def _child_main(argv: list[str]) -> int:
    spec = json.loads(argv[0])
    role = spec.pop("role")
    cpu = spec.pop("cpu", None)
    if cpu is not None:  # before zenoh starts its threads: they inherit the affinity
        os.sched_setaffinity(0, {cpu})
    rt_priority = spec.pop("rt_priority", 0)
    if (
        rt_priority
    ):  # SCHED_FIFO, also inherited by the threads zenoh starts (a woken thread preempts CFS work)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
    fn = {"recv": _recv, "send": _send}[role]
    out = fn(**spec)
    print("RESULT " + json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
