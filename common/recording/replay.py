"""``sightline replay FILE [FILE ...]``: publish recordings back onto Zenoh as a live stream.

Timeline: the samples of every file are merged in time order and sample k is published at
``t0 + (t_k - t_0) / rate`` (wall clock). ``t`` is the sender's stamp (``publish_time``: sim time in a
lockstep bag) for lockstep bags and the receive time (``log_time``) for realtime bags (``--timeline
auto``, the default; ``log`` / ``stamp`` force one). A sample without a stamp of its own takes the
time of the sample before it. ``--rate 0`` publishes as fast as possible; every publisher is RELIABLE
with BLOCK congestion control so that a fast replay waits for the network instead of dropping samples.

Stamps: by default every stamp a consumer checks (feature capture times in payload and attachment,
``stamp_ns``, ``frame_stamp_ns``) is re-timed onto the replay's wall clock by one offset
(:mod:`common.recording.retime`), so ``sightline control --clock realtime`` accepts the frames;
``--keep-stamps`` publishes the recorded bytes unchanged (what a lockstep consumer wants).

Control: ``--start-paused``; pause/resume/step from the terminal keys or the Zenoh queryable
``sightline/<robot_id>/replay/control`` (:mod:`common.recording.replay_control`); on resume or step
the stamps are re-anchored so that the next sample is "now" again. ``--remap-robot-id [OLD=]NEW``
publishes ``sightline/OLD/...`` as ``sightline/NEW/...``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from common.errors import InvalidArgumentError
from common.recording.bag import BagMessage, BagReader
from common.recording.replay_control import KeyboardControl, QueryableControl, ReplayControl, ReplayProgress
from common.recording.retime import Retimer
from common.recording.timeline import TIMELINES, timed_messages, timeline_of
from common.wire.keys import ROOT, Keys
from common.wire.session import add_zenoh_args, config_from_args


@dataclass
class ReplayStats:
    published: dict[str, int] = field(default_factory=dict)  # samples per (published) key
    passes: int = 0  # completed passes over the window (--loop)
    max_late_s: float = 0.0  # worst lateness of a publish behind its schedule [s]
    paused_s: float = 0.0  # time spent paused [s]
    wall_s: float = 0.0


def parse_remap(spec: str | None) -> tuple[str | None, str] | None:
    """``NEW`` (any robot id -> NEW) or ``OLD=NEW`` -> (OLD or None, NEW). Raises InvalidArgumentError."""
    if not spec:
        return None
    old, sep, new = spec.rpartition("=") if "=" in spec else ("", "", spec)
    try:
        Keys(new)
        if sep:
            Keys(old)
    except InvalidArgumentError:
        raise InvalidArgumentError(
            "--remap-robot-id", f"expected [OLD=]NEW robot ids, got {spec!r}"
        ) from None
    return (old or None, new)


def remap_key(key: str, remap: tuple[str | None, str] | None) -> str:
    """``sightline/<id>/rest`` -> ``sightline/<new>/rest`` if ``id`` matches the remap's OLD (or any)."""
    if remap is None:
        return key
    parts = key.split("/", 2)
    if len(parts) < 2 or parts[0] != ROOT or (remap[0] is not None and parts[1] != remap[0]):
        return key
    parts[1] = remap[1]
    return "/".join(parts)


class Replayer:
    """Publishes the samples of one or more bags (optionally filtered) on ``session``.

    rate: time scale (1 = recorded speed, 2 = twice as fast, 0 = as fast as possible) [-].
    start_s / duration_s: window relative to the first selected sample, on the timeline [s].
    retime: re-time the stamps onto the wall clock (False = publish the recorded bytes).
    """

    def __init__(
        self,
        session,
        readers: BagReader | Sequence[BagReader],
        rate: float = 1.0,
        start_s: float = 0.0,
        duration_s: float | None = None,
        keys: Sequence[str] | None = None,
        loop: bool = False,
        retime: bool = True,
        timeline: str = "auto",
        remap_robot_id: str | None = None,
        control: ReplayControl | None = None,
        on_publish: Callable[[], None] | None = None,
    ):
        if not rate >= 0:
            raise InvalidArgumentError("rate", f"must be >= 0, got {rate}")
        if start_s < 0 or (duration_s is not None and duration_s <= 0):
            raise InvalidArgumentError("start/duration", "start must be >= 0 and duration > 0")
        self.readers = [readers] if isinstance(readers, BagReader) else list(readers)
        if not self.readers:
            raise InvalidArgumentError("readers", "needs at least one bag")
        self.session, self.rate, self.loop = session, float(rate), loop
        self.keys = list(keys) if keys else None
        self.timeline = timeline_of(self.readers, timeline)
        self.remap = parse_remap(remap_robot_id)
        self.retimer = Retimer(self.rate) if retime else None
        self.control = control or ReplayControl()
        self.on_publish = on_publish
        items: list[tuple[int, BagMessage]] = []
        for r in self.readers:  # decoded before the clock starts: a chunk mid-replay costs ms
            items.extend(timed_messages(r, self.keys, self.timeline))
        items.sort(key=lambda it: it[0])  # stable: file order among equal times, bags in given order
        t_first = items[0][0] if items else 0
        start_ns = t_first + int(start_s * 1e9)
        end_ns = None if duration_s is None else start_ns + int(duration_s * 1e9)
        self.window = [it for it in items if it[0] >= start_ns and (end_ns is None or it[0] < end_ns)]
        # the stamp clock minus the timeline clock: 0 on the stamp timeline, ~ -latency on the log
        # timeline of a realtime bag (median: a stamp 0 = "none yet" must not set it)
        d = sorted(
            m.publish_time_ns - t for t, m in self.window if m.publish_time_ns not in (0, m.log_time_ns)
        )
        self._stamp_minus_t = d[len(d) // 2] if d else 0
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
        for k in sorted({m.key for _, m in self.window}):
            self._publisher(remap_key(k, self.remap))

    def wait_for_subscribers(self, timeout_s: float, notice: Callable[[str], None] | None = None) -> bool:
        """Wait until some publisher has a matching subscriber (or the timeout) [s]; ``notice`` is told
        once if that takes more than a second (a controller still building its problems)."""
        self.declare()
        t0 = time.monotonic()
        told = False
        while time.monotonic() - t0 < timeout_s:
            if any(p.matching_status.matching for p in self._pubs.values()):
                return True
            if notice is not None and not told and time.monotonic() - t0 > 1.0:
                notice(f"waiting up to {timeout_s:g} s for a subscriber (--wait-subscribers)")
                told = True
            time.sleep(0.01)
        return False

    def run(self, stop: threading.Event | None = None) -> ReplayStats:
        if stop is not None:
            self.control.stop_event = stop
        t_start = time.monotonic()
        while not self.control.stopped:
            if not self._one_pass():
                break
            self.stats.passes += 1
            if not self.loop:
                break
        self.stats.wall_s = time.monotonic() - t_start
        return self.stats

    def _anchor(self, t_ns: int) -> tuple[float, int]:
        """The schedule (and the stamps) restart here: timeline time ``t_ns`` is now."""
        mono = time.monotonic()
        if self.retimer is not None:
            self.retimer.reanchor(time.time_ns(), t_ns + self._stamp_minus_t)
        return mono, t_ns

    def _one_pass(self) -> bool:
        """One pass over the window; False if stopped before its end."""
        ctl, window = self.control, self.window
        t_first = window[0][0] if window else 0
        ctl.progress = ReplayProgress(0, len(window), 0.0)
        anchor: tuple[float, int] | None = None
        i = 0
        while i < len(window):
            if ctl.stopped:
                return False
            t, m = window[i]
            if ctl.paused:
                if ctl.take_step():
                    self._anchor(t)
                    self._publish(m, t, t_first)
                    i += 1
                else:
                    p0 = time.monotonic()
                    ctl.wait(0.1)
                    self.stats.paused_s += time.monotonic() - p0
                anchor = None  # resume re-anchors: the stamps say "now" again
                continue
            fresh = anchor is None
            if fresh:
                anchor = self._anchor(t)
            if self.rate > 0:
                due = anchor[0] + (t - anchor[1]) * 1e-9 / self.rate
                wait = due - time.monotonic()
                if wait > 0 and ctl.wait(wait):
                    continue  # a command or stop: look again before publishing
                if not fresh:  # late = behind the schedule, also after oversleeping
                    self.stats.max_late_s = max(self.stats.max_late_s, time.monotonic() - due)
            self._publish(m, t, t_first)
            i += 1
        return True

    def _publish(self, m: BagMessage, t: int, t_first: int) -> None:
        key = remap_key(m.key, self.remap)
        payload, att = m.payload, m.attachment
        if self.retimer is not None:
            payload, att = self.retimer.apply(m.key, m.encoding, payload, att)
        pub = self._publisher(key)
        if att is not None:
            pub.put(payload, attachment=att)
        else:
            pub.put(payload)
        self.stats.published[key] = self.stats.published.get(key, 0) + 1
        prog = self.control.progress
        prog.published += 1
        prog.position_s = (t - t_first) * 1e-9
        if self.on_publish is not None:
            self.on_publish()

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE", help="recording(s) (.mcap), merged in time order")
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
        "--keep-stamps",
        action="store_true",
        help="publish the recorded stamps unchanged (default: re-timed to now, as a live stream)",
    )
    parser.add_argument(
        "--timeline",
        choices=TIMELINES,
        default="auto",
        help="schedule by the senders' stamps (stamp) or receive times (log); auto: stamp for lockstep bags",
    )
    parser.add_argument("--start-paused", action="store_true", help="wait for resume/step before publishing")
    parser.add_argument(
        "--remap-robot-id",
        default=None,
        metavar="[OLD=]NEW",
        help="publish sightline/OLD/... as sightline/NEW/...",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--wait-subscribers",
        type=float,
        default=30.0,
        metavar="S",
        help="wait up to S seconds for a subscriber before starting (starts at once when one matches)",
    )
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    import zenoh
    from tqdm import tqdm

    readers = [BagReader(f) for f in args.files]
    stop = threading.Event()
    control = ReplayControl(args.start_paused, stop)

    def _on_signal(*_):
        stop.set()
        control.wake()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    remap = parse_remap(args.remap_robot_id)
    robot_id = remap[1] if remap else args.robot_id
    control_key = Keys(robot_id).replay_control
    session = zenoh.open(config_from_args(args))
    keyboard = KeyboardControl(control)
    queryable = None
    bar = None
    try:
        rp = Replayer(
            session,
            readers,
            args.rate,
            args.start,
            args.duration,
            args.keys,
            args.loop,
            retime=not args.keep_stamps,
            timeline=args.timeline,
            remap_robot_id=args.remap_robot_id,
            control=control,
        )
        bar = tqdm(
            total=None if args.loop else len(rp.window),
            unit="msg",
            desc="replay",
            disable=True if args.no_progress else None,  # None: only on a terminal
            file=sys.stderr,
        )
        rp.on_publish = lambda: bar.update(1)
        queryable = QueryableControl(session, control_key, control)
        keyboard.start()
        if args.start_paused:
            print(f"paused: press space, or `get {control_key}?cmd=resume`", file=sys.stderr, flush=True)
        if not rp.wait_for_subscribers(
            args.wait_subscribers, lambda t: print(t, file=sys.stderr, flush=True)
        ):
            print("no subscriber matched; replaying anyway", file=sys.stderr, flush=True)
        stats = rp.run()
        time.sleep(0.2)  # let the last samples leave before the session closes
        rp.close()
    finally:
        if bar is not None:
            bar.close()
        keyboard.close()
        if queryable is not None:
            queryable.close()
        session.close()
        for r in readers:
            r.close()
        for s, h in old.items():
            signal.signal(s, h)
    total = sum(stats.published.values())
    print(
        f"replayed {total} samples on {len(stats.published)} keys in {stats.wall_s:.2f} s "
        f"({stats.passes} pass(es), {rp.timeline} timeline, stamps {'kept' if args.keep_stamps else 're-timed'}, "
        f"max lateness {stats.max_late_s * 1e3:.1f} ms)"
    )
    return 0
