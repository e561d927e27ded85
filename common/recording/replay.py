"""``sightline replay FILE``: publish a recording back onto Zenoh with its original timing.

Sample k is published at ``t0 + (log_k - log_0) / rate`` (wall clock), with its recorded payload and
attachment. ``--rate 0`` publishes as fast as possible; every publisher is RELIABLE with BLOCK
congestion control so that a fast replay waits for the network instead of dropping samples.
"""

from __future__ import annotations

import argparse
import signal
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from common.errors import InvalidArgumentError
from common.recording.bag import BagReader
from common.recording.keymatch import key_matches
from common.transport import add_zenoh_args, config_from_args


@dataclass
class ReplayStats:
    published: dict[str, int] = field(default_factory=dict)  # samples per key
    passes: int = 0  # completed passes over the bag (--loop)
    max_late_s: float = 0.0  # worst lateness of a publish behind its schedule [s]
    wall_s: float = 0.0


class Replayer:
    """Publishes the samples of ``reader`` (optionally filtered) on ``session``.

    rate: time scale (1 = recorded speed, 2 = twice as fast, 0 = as fast as possible) [-].
    start_s / duration_s: window relative to the first recorded sample of the selected keys [s].
    """

    def __init__(
        self,
        session,
        reader: BagReader,
        rate: float = 1.0,
        start_s: float = 0.0,
        duration_s: float | None = None,
        keys: Sequence[str] | None = None,
        loop: bool = False,
    ):
        if not rate >= 0:
            raise InvalidArgumentError("rate", f"must be >= 0, got {rate}")
        if start_s < 0 or (duration_s is not None and duration_s <= 0):
            raise InvalidArgumentError("start/duration", "start must be >= 0 and duration > 0")
        self.session, self.reader, self.rate, self.loop = session, reader, float(rate), loop
        self.keys = list(keys) if keys else None
        first = next(iter(reader.messages(self.keys)), None)
        t_first = reader.start_ns if first is None else first.log_time_ns
        self.start_ns = t_first + int(start_s * 1e9)
        self.end_ns = None if duration_s is None else self.start_ns + int(duration_s * 1e9)
        self._pubs: dict = {}
        self.stats = ReplayStats()

    def _publisher(self, key: str):
        import zenoh

        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK
            )
            self._pubs[key] = pub
        return pub

    def declare(self) -> None:
        """Declare the publishers up front (so subscribers can match before the first sample)."""
        for k in self.reader.keys:
            if self.keys is None or any(key_matches(g, k) for g in self.keys):
                self._publisher(k)

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Wait until some publisher has a matching subscriber (or the timeout) [s]."""
        self.declare()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(p.matching_status.matching for p in self._pubs.values()):
                return True
            time.sleep(0.01)
        return False

    def run(self, stop: threading.Event | None = None) -> ReplayStats:
        stop = stop or threading.Event()
        t_start = time.monotonic()
        while not stop.is_set():
            self._one_pass(stop)
            if stop.is_set():
                break
            self.stats.passes += 1
            if not self.loop:
                break
        self.stats.wall_s = time.monotonic() - t_start
        return self.stats

    def _one_pass(self, stop: threading.Event) -> None:
        # read (and decompress) the window before the clock starts: decoding a chunk mid-replay takes
        # several ms, which would show up as timing error (bags here are small; ~100 B per sample)
        window = list(self.reader.messages(self.keys, self.start_ns, self.end_ns))
        t0 = time.monotonic()
        log0 = None
        pub_count = self.stats.published
        for m in window:
            if stop.is_set():
                return
            if log0 is None:
                log0 = m.log_time_ns
            if self.rate > 0:
                due = t0 + (m.log_time_ns - log0) * 1e-9 / self.rate
                wait = due - time.monotonic()
                if wait > 0:
                    if stop.wait(wait):
                        return
                else:
                    self.stats.max_late_s = max(self.stats.max_late_s, -wait)
            pub = self._publisher(m.key)
            if m.attachment is not None:
                pub.put(m.payload, attachment=m.attachment)
            else:
                pub.put(m.payload)
            pub_count[m.key] = pub_count.get(m.key, 0) + 1

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="recording (.mcap)")
    parser.add_argument(
        "--rate", type=float, default=1.0, help="time scale; 0 = as fast as possible, lossless"
    )
    parser.add_argument(
        "--start",
        type=float,
        default=0.0,
        metavar="S",
        help="skip the first S seconds (of the selected keys)",
    )
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="replay only S seconds")
    parser.add_argument("--keys", nargs="+", default=None, metavar="GLOB", help="only these key expressions")
    parser.add_argument("--loop", action="store_true", help="replay again and again until interrupted")
    parser.add_argument(
        "--wait-subscribers",
        type=float,
        default=1.0,
        metavar="S",
        help="wait up to S seconds for a subscriber before starting",
    )
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    import zenoh

    reader = BagReader(args.file)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    session = zenoh.open(config_from_args(args))
    try:
        rp = Replayer(session, reader, args.rate, args.start, args.duration, args.keys, args.loop)
        rp.wait_for_subscribers(args.wait_subscribers)
        stats = rp.run(stop)
        time.sleep(0.2)  # let the last samples leave before the session closes
        rp.close()
    finally:
        session.close()
        reader.close()
        for s, h in old.items():
            signal.signal(s, h)
    total = sum(stats.published.values())
    print(
        f"replayed {total} samples on {len(stats.published)} keys in {stats.wall_s:.2f} s "
        f"({stats.passes} pass(es), max lateness {stats.max_late_s * 1e3:.1f} ms)"
    )
    return 0
