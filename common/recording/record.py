"""``sightline record``: a Zenoh subscriber writing every sample under ``sightline/**`` into MCAP.

The Zenoh callback only copies the sample (key, payload, attachment, timestamp, receive time) into a
queue; one writer thread drains it into a :class:`BagWriter` and flushes the chunk at least every
``flush_interval_s`` even when no sample arrives, so a SIGKILL loses at most about that much.
SIGTERM/SIGINT (and ``--duration``) finish the file properly with the per-key counts.

``--split-size`` / ``--split-duration`` write numbered files and ``--snapshot S`` keeps only the last S
seconds in memory until a trigger (see :mod:`common.recording.sink`); SIGUSR1 triggers a snapshot.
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
from common.recording.keymatch import key_matches
from common.recording.sink import SnapshotSink, SplitWriter
from common.recording.triggers import TRIGGER_KINDS, TriggerDetector
from common.wire.session import add_zenoh_args, config_from_args, keys_from_args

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
        trigger_key: str | None = None,
    ):
        if not key_exprs:
            raise InvalidArgumentError("key_exprs", "needs at least one key expression")
        self.session = session
        self.writer = writer
        self.key_exprs = tuple(key_exprs)
        self.liveliness_key = liveliness_key
        # a snapshot trigger key the key expressions do not cover gets its own subscriber
        if trigger_key and not any(key_matches(ke, trigger_key) for ke in self.key_exprs):
            self.key_exprs += (trigger_key,)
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


def _make_writer(args: argparse.Namespace, out: Path, meta: dict, scenario):
    """The sink of the flags: a BagWriter, numbered split files, or the black box."""
    split = args.split_size is not None or args.split_duration is not None
    if split and args.snapshot is not None:
        raise InvalidArgumentError("--snapshot", "cannot be combined with --split-size/--split-duration")
    fox = not args.no_foxglove
    if args.snapshot is not None:
        kinds = tuple(k.strip() for k in args.snapshot_on.split(",") if k.strip())
        bad = [k for k in kinds if k not in TRIGGER_KINDS]
        if bad or not kinds:
            raise InvalidArgumentError(
                "--snapshot-on", f"expected some of {','.join(TRIGGER_KINDS)}, got {bad}"
            )
        d_min = scenario.control.d_min_px if scenario is not None else None
        meta = {**meta, "snapshot_s": str(args.snapshot), "snapshot_on": ",".join(kinds)}
        detector = TriggerDetector(d_min, kinds)
        return SnapshotSink(out, args.snapshot, meta, scenario, detector, args.flush_interval, fox)
    if split:
        return SplitWriter(
            out, meta, scenario, args.split_size, args.split_duration, args.flush_interval, fox
        )
    return BagWriter(out, meta, scenario, flush_interval_s=args.flush_interval, foxglove_channels=fox)


def _describe(writer, out: Path) -> str:
    if isinstance(writer, SnapshotSink):
        name = out.with_name(f"{out.stem}_snapshot_NNN{out.suffix}")
        return f"{name} (last {writer.window_ns * 1e-9:g} s on a trigger)"
    if isinstance(writer, SplitWriter):
        return f"{out.with_name(f'{out.stem}_NNN{out.suffix}')} (split)"
    return str(out)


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
    g = parser.add_argument_group("splitting and black box")
    g.add_argument("--split-size", type=float, default=None, metavar="MB", help="new numbered file every MB")
    g.add_argument(
        "--split-duration", type=float, default=None, metavar="S", help="new numbered file every S seconds"
    )
    g.add_argument(
        "--snapshot",
        type=float,
        default=None,
        metavar="S",
        help="black box: keep the last S seconds in memory, write them out on a trigger",
    )
    g.add_argument(
        "--snapshot-on",
        default=",".join(TRIGGER_KINDS),
        metavar="KINDS",
        help=f"comma-separated snapshot triggers out of {','.join(TRIGGER_KINDS)} (default: all)",
    )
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
    writer = _make_writer(args, out, meta, scenario)
    stop = threading.Event()
    reason = {"value": "duration"}

    def _on_signal(signum, _frame):
        reason["value"] = signal.Signals(signum).name
        stop.set()

    def _on_usr1(_signum, _frame):
        if isinstance(writer, SnapshotSink):
            writer.trigger("SIGUSR1")

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    old[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, _on_usr1)
    session = zenoh.open(config_from_args(args))
    try:
        trigger_key = keys.record_trigger if isinstance(writer, SnapshotSink) else None
        rec = Recorder(session, writer, args.keys, keys.liveliness("recorder"), trigger_key).start()
        print(f"recording {', '.join(rec.key_exprs)} -> {_describe(writer, out)}", flush=True)
        stop.wait(args.duration)
        counts = rec.stop(reason["value"])
    finally:
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    total = sum(counts.values())
    if isinstance(writer, SnapshotSink):
        print(
            f"received {total} samples on {len(counts)} keys ({reason['value']}); {len(writer.files)} snapshot(s)"
        )
        for snap in writer.snapshots:
            n = sum(snap["counts"].values())
            print(
                f"  {snap['file']}: {n} samples, trigger {snap['reason']} {snap['key']} {snap['detail']}".rstrip()
            )
        print(f"  {sum(writer.discarded.values())} samples outside every snapshot (discarded)")
    else:
        files = getattr(writer, "files", [out])
        print(f"wrote {' '.join(map(str, files))}: {total} samples on {len(counts)} keys ({reason['value']})")
    for k, n in sorted(counts.items()):
        print(f"  {n:8d}  {k}")
    if rec.error is not None:
        print(f"sightline record: writer error: {rec.error}", file=sys.stderr)
        return 1
    return 0
