"""``sightline record``: a Zenoh subscriber writing every sample under ``sightline/**`` into MCAP.

The Zenoh callback only copies the sample (key, payload, attachment, timestamp, receive time) into a
queue; one writer thread drains it into a :class:`BagWriter` and flushes the chunk at least every
``flush_interval_s`` even when no sample arrives, so a SIGKILL loses at most about that much.
SIGTERM/SIGINT (and ``--duration``) finish the file properly with the per-key counts.
"""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from common.errors import InvalidArgumentError
from common.recording.bag import BagWriter
from common.transport import add_zenoh_args, config_from_args, keys_from_args

DEFAULT_KEYS = ("sightline/**",)


def _zenoh_time_ns(sample) -> int | None:
    ts = sample.timestamp
    if ts is None:
        return None
    try:
        return int(ts.get_time_as_ntp64().as_nanos())
    except Exception:  # an odd timestamp must not lose the sample
        return None


class Recorder:
    """Records the samples of ``key_exprs`` from an open Zenoh ``session`` into ``writer``.

    ``start()`` declares the subscribers (and the liveliness token if ``liveliness_key``), ``stop()``
    undeclares them, writes what is queued and closes the bag; it returns the per-key counts.
    """

    def __init__(
        self,
        session,
        writer: BagWriter,
        key_exprs: Sequence[str] = DEFAULT_KEYS,
        liveliness_key: str | None = None,
    ):
        if not key_exprs:
            raise InvalidArgumentError("key_exprs", "needs at least one key expression")
        self.session = session
        self.writer = writer
        self.key_exprs = tuple(key_exprs)
        self.liveliness_key = liveliness_key
        self.received = 0
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._subs: list = []
        self._token = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, name="bag-writer", daemon=True)
        self.error: BaseException | None = None

    def _on_sample(self, sample) -> None:
        # runs on a Zenoh thread: copy and hand over, nothing else (receive time taken first)
        log_ns = time.time_ns()
        att = sample.attachment
        self._queue.put(
            (
                str(sample.key_expr),
                sample.payload.to_bytes(),
                None if att is None else att.to_bytes(),
                _zenoh_time_ns(sample),
                log_ns,
            )
        )

    def _write(self, item) -> None:
        key, payload, att, pub_ns, log_ns = item
        self.writer.write(key, payload, log_ns, pub_ns, att)
        self.received += 1

    def _drain(self) -> None:
        timeout = max(0.05, self.writer.flush_interval_s / 2)
        try:
            while not self._stop.is_set():
                try:
                    self._write(self._queue.get(timeout=timeout))
                except queue.Empty:
                    pass
                self.writer.maybe_flush()
        except BaseException as exc:  # keep the error for stop(); the file is still closed there
            self.error = exc

    def start(self) -> Recorder:
        for ke in self.key_exprs:
            self._subs.append(self.session.declare_subscriber(ke, self._on_sample))
        if self.liveliness_key:
            self._token = self.session.liveliness().declare_token(self.liveliness_key)
        self._thread.start()
        return self

    def stop(self, reason: str = "stopped") -> dict[str, int]:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        while True:  # what arrived before the undeclare
            try:
                self._write(self._queue.get_nowait())
            except queue.Empty:
                break
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        return self.writer.close({"reason": reason, "received": str(self.received)})


def _parse_meta(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or not k:
            raise InvalidArgumentError("--meta", f"expected key=value, got {it!r}")
        out[k] = v
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "-o",
        "--output",
        default=None,
        metavar="FILE.mcap",
        help="output file (default: sightline-<time>.mcap)",
    )
    parser.add_argument(
        "--keys", nargs="+", default=list(DEFAULT_KEYS), metavar="GLOB", help="key expressions to record"
    )
    parser.add_argument(
        "--scenario", default=None, help="scenario name or file, stored in the bag's metadata"
    )
    parser.add_argument(
        "--meta", action="append", default=[], metavar="KEY=VALUE", help="extra header metadata"
    )
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    parser.add_argument(
        "--flush-interval", type=float, default=0.5, metavar="S", help="close a chunk at least this often"
    )
    parser.add_argument(
        "--no-foxglove", action="store_true", help="do not add the derived /foxglove/* JSON channels"
    )
    parser.add_argument("--seed", type=int, default=None, help="the run's seed (stored with the scenario)")
    parser.add_argument("--rig", default=None, help="the run's rig preset (stored with the scenario)")
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from common.scenario import scenario_for_run

    keys = keys_from_args(args)
    out = Path(args.output or time.strftime("sightline-%Y%m%d-%H%M%S.mcap"))
    scenario = scenario_for_run(args.scenario, args.seed, args.rig) if args.scenario else None
    meta = {
        "robot_id": keys.robot_id,
        "key_exprs": " ".join(args.keys),
        "command": " ".join(["sightline", "record", *sys.argv[2:]]) if sys.argv else "sightline record",
        "zenoh_mode": args.mode or "peer",
        "zenoh_connect": " ".join(args.connect),
        "zenoh_listen": " ".join(args.listen),
    }
    if scenario is not None:
        meta["scenario"] = scenario.name
    meta.update(_parse_meta(args.meta))
    writer = BagWriter(
        out, meta, scenario, flush_interval_s=args.flush_interval, foxglove_channels=not args.no_foxglove
    )
    stop = threading.Event()
    reason = {"value": "duration"}

    def _on_signal(signum, _frame):
        reason["value"] = signal.Signals(signum).name
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    session = zenoh.open(config_from_args(args))
    try:
        rec = Recorder(session, writer, args.keys, keys.liveliness("recorder")).start()
        print(f"recording {', '.join(args.keys)} -> {out}", flush=True)
        stop.wait(args.duration)
        counts = rec.stop(reason["value"])
    finally:
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    total = sum(counts.values())
    print(f"wrote {out}: {total} samples on {len(counts)} keys ({reason['value']})")
    for k, n in sorted(counts.items()):
        print(f"  {n:8d}  {k}")
    if rec.error is not None:
        print(f"sightline record: writer error: {rec.error}", file=sys.stderr)
        return 1
    return 0
