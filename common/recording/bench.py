"""``sightline bench recording [--json]``: bag write/read cost, recorder throughput, replay timing.

- write: BagWriter.write per sample (truth-like 300-byte msgpack, zstd chunks) with and without the
  Foxglove views, against the plain ``mcap.writer.Writer.add_message`` of the same bytes (reference) [us];
- read: BagReader.messages per sample against ``mcap.reader.make_reader(...).iter_messages`` [us];
- record: a burst of samples published as fast as one Zenoh session can (RELIABLE + BLOCK) to a
  Recorder in a second session on loopback: samples recorded / sent and the rate [1/s];
- replay: a 500 Hz, 1 s recording replayed at rate 1 to a subscriber: error of the inter-sample
  intervals and of the arrival times (constant latency removed) [ms].
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np

from common.recording.bag import BagReader, BagWriter

KEY = "sightline/bench/robot/truth"


def _payload(i: int) -> bytes:
    rng = np.random.default_rng(i)
    tags = {str(k): (rng.uniform(0, 1280, (4, 2))).tolist() for k in range(2)}
    return msgpack.packb(
        {"v": 1, "t": i * 0.002, "stamp_ns": i * 2_000_000, "tags": tags, "distances": {"1": 30.0}}
    )


def bench_write_read(n: int, tmp: Path) -> dict:
    from mcap.reader import make_reader
    from mcap.writer import Writer

    payloads = [_payload(i) for i in range(n)]
    out = {}
    for name, fox in (("bagwriter", False), ("bagwriter_foxglove", True)):
        t = time.perf_counter()
        with BagWriter(tmp / f"{name}.mcap", foxglove_channels=fox) as w:
            for i, p in enumerate(payloads):
                w.write(KEY, p, 1_000 + i)
        out[f"write_us_{name}"] = 1e6 * (time.perf_counter() - t) / n
    t = time.perf_counter()
    with open(tmp / "ref.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel(KEY, "msgpack", 0)
        for i, p in enumerate(payloads):
            w.add_message(cid, 1_000 + i, p, 1_000 + i)
        w.finish()
    out["write_us_reference_mcap"] = 1e6 * (time.perf_counter() - t) / n
    t = time.perf_counter()
    with BagReader(tmp / "bagwriter.mcap") as r:
        m = sum(1 for _ in r.messages())
    out["read_us_bagreader"] = 1e6 * (time.perf_counter() - t) / m
    t = time.perf_counter()
    with open(tmp / "ref.mcap", "rb") as f:
        m = sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))
    out["read_us_reference_mcap"] = 1e6 * (time.perf_counter() - t) / m
    out["bytes_per_sample"] = (tmp / "bagwriter.mcap").stat().st_size / n
    return out


def _sessions():
    import zenoh

    from common.wire.session import build_config, free_tcp_port

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    return zenoh.open(build_config("peer", listen=[ep])), zenoh.open(build_config("peer", connect=[ep]))


def bench_record(n: int, tmp: Path) -> dict:
    import zenoh

    from common.recording.record import Recorder

    a, b = _sessions()
    try:
        rec = Recorder(a, BagWriter(tmp / "rec.mcap"), ["sightline/**"]).start()
        pub = b.declare_publisher(
            KEY, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK
        )
        while not pub.matching_status.matching:
            time.sleep(0.01)
        p = _payload(0)
        t = time.perf_counter()
        for _ in range(n):
            pub.put(p)
        sent_s = time.perf_counter() - t
        deadline = time.monotonic() + 10
        while rec.received + rec._queue.qsize() < n and time.monotonic() < deadline:
            time.sleep(0.05)
        counts = rec.stop()
        total_s = time.perf_counter() - t
    finally:
        b.close()
        a.close()
    return {
        "record_sent": n,
        "record_recorded": counts.get(KEY, 0),
        "record_publish_rate_hz": n / sent_s,
        "record_write_rate_hz": n / total_s,
    }


def bench_replay(tmp: Path) -> dict:
    from common.recording.replay import Replayer

    path = tmp / "replay.mcap"
    with BagWriter(path) as w:
        t0 = time.time_ns()
        for i in range(500):
            w.write(KEY, _payload(i), t0 + i * 2_000_000)
    a, b = _sessions()
    got: list[float] = []
    try:
        sub = a.declare_subscriber(KEY, lambda s: got.append(time.monotonic()))
        with BagReader(path) as r:
            rp = Replayer(b, r, rate=1.0)
            rp.wait_for_subscribers(5.0)
            time.sleep(0.2)
            rp.run()
            time.sleep(0.3)
            rp.close()
        sub.undeclare()
    finally:
        b.close()
        a.close()
    rx = np.asarray(got)
    rec = np.arange(len(rx)) * 2e-3
    iv = np.abs(np.diff(rx) - 2e-3) * 1e3
    err = (rx - rx[0]) - rec
    err = np.abs(err - np.median(err)) * 1e3
    return {
        "replay_samples": int(len(rx)),
        "replay_interval_err_ms_median": float(np.median(iv)),
        "replay_interval_err_ms_p99": float(np.percentile(iv, 99)),
        "replay_arrival_err_ms_median": float(np.median(err)),
        "replay_arrival_err_ms_p99": float(np.percentile(err, 99)),
        "replay_arrival_err_ms_max": float(err.max()),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--samples", type=int, default=20000, help="samples for write/read/record")
    parser.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="sightline-bench-rec-") as d:
        tmp = Path(d)
        res = {**bench_write_read(args.samples, tmp), **bench_record(args.samples, tmp), **bench_replay(tmp)}
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        for k, v in res.items():
            print(f"{k:36s} {v:.4g}" if isinstance(v, float) else f"{k:36s} {v}")
    return 0
