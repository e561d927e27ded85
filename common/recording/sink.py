"""Where ``sightline record`` puts its samples besides one plain file: split files and a black box.

A sink has the :class:`~common.recording.writer.BagWriter` interface the recorder's writer thread uses
(``write(key, payload, log_time_ns, publish_time_ns, attachment)``, ``maybe_flush()``,
``flush_interval_s``, ``close(end) -> counts``) and ``files``, the bags it wrote.

- :class:`SplitWriter` (``--split-size MB``, ``--split-duration S``): numbered files ``<stem>_000.mcap``,
  ``<stem>_001.mcap``, ... each a complete bag (header metadata with ``split_index``, scenario, counts);
  a file is closed before the sample that would take it past the duration (log time since its first
  sample) or after the flushed file size reached the limit (so a file may exceed it by up to one chunk,
  at most ``size / 8`` uncompressed or one flush interval of data, plus the summary).
- :class:`SnapshotSink` (``--snapshot S``): keeps the last S seconds (receive time) in memory and writes
  them to ``<stem>_snapshot_000.mcap``, ... when a :class:`~common.recording.triggers.TriggerDetector`
  fires on a sample or ``trigger()`` is called (SIGUSR1). Every snapshot holds the whole window before
  its trigger, so two triggers closer than S give overlapping files (a robot whose watchdog trips twice
  in a second still gets the 3 s before the second trip). Every received sample ends in at least one
  snapshot or is counted in ``discarded`` (aged out unsaved, or unsaved in the buffer at close), per key.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Mapping
from pathlib import Path

from common.errors import InvalidArgumentError
from common.recording.triggers import Trigger, TriggerDetector
from common.recording.writer import BagWriter

log = logging.getLogger("sightline.record")
SNAPSHOT_METADATA = "sightline.snapshot"
SPLIT_METADATA = "sightline.split"


def numbered(base: Path, tag: str, i: int) -> Path:
    """``run.mcap`` -> ``run_000.mcap`` (tag "") or ``run_snapshot_000.mcap``."""
    mid = f"_{tag}" if tag else ""
    return base.with_name(f"{base.stem}{mid}_{i:03d}{base.suffix or '.mcap'}")


class SplitWriter:
    """Numbered bags, a new one every ``split_size_mb`` [MB] and/or ``split_duration_s`` [s]."""

    def __init__(
        self,
        base: str | Path,
        metadata: Mapping[str, str] | None = None,
        scenario=None,
        split_size_mb: float | None = None,
        split_duration_s: float | None = None,
        flush_interval_s: float = 0.5,
        foxglove_channels: bool = True,
    ):
        if split_size_mb is None and split_duration_s is None:
            raise InvalidArgumentError("split", "needs --split-size or --split-duration")
        if (split_size_mb is not None and not split_size_mb > 0) or (
            split_duration_s is not None and not split_duration_s > 0
        ):
            raise InvalidArgumentError("split", "--split-size and --split-duration must be > 0")
        self.base = Path(base)
        self.metadata = dict(metadata or {})
        self.scenario = scenario
        self.max_bytes = None if split_size_mb is None else int(split_size_mb * 1e6)
        self.max_ns = None if split_duration_s is None else int(split_duration_s * 1e9)
        self.flush_interval_s = float(flush_interval_s)
        self.foxglove_channels = foxglove_channels
        self.files: list[Path] = []
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._first_log: int | None = None
        self._writer = self._open()

    def _open(self) -> BagWriter:
        path = numbered(self.base, "", len(self.files))
        md = {**self.metadata, "split_index": str(len(self.files))}
        chunk = 1 << 20 if self.max_bytes is None else max(4 << 10, min(1 << 20, self.max_bytes // 8))
        w = BagWriter(path, md, self.scenario, self.flush_interval_s, chunk, self.foxglove_channels)
        self.files.append(path)
        self._first_log = None
        return w

    def _rotate(self) -> None:
        nxt = numbered(self.base, "", len(self.files))
        self._writer.add_metadata(SPLIT_METADATA, {"index": str(len(self.files) - 1), "next": nxt.name})
        self._writer.close({"reason": "split"})
        self._writer = self._open()

    def write(self, key, payload, log_time_ns, publish_time_ns=None, attachment=None) -> None:
        with self._lock:
            w = self._writer
            if self._first_log is not None and (
                (self.max_ns is not None and log_time_ns - self._first_log >= self.max_ns)
                or (self.max_bytes is not None and w.bytes_written >= self.max_bytes)
            ):
                self._rotate()
                w = self._writer
            if self._first_log is None:
                self._first_log = log_time_ns
            w.write(key, payload, log_time_ns, publish_time_ns, attachment)
            self.counts[key] = self.counts.get(key, 0) + 1

    def maybe_flush(self) -> None:
        self._writer.maybe_flush()

    def close(self, end: Mapping[str, str] | None = None) -> dict[str, int]:
        with self._lock:
            self._writer.add_metadata(SPLIT_METADATA, {"index": str(len(self.files) - 1), "next": ""})
            self._writer.close(end)
        return dict(self.counts)


class SnapshotSink:
    """A black-box recorder: the last ``window_s`` [s] in memory, written out on a trigger."""

    def __init__(
        self,
        base: str | Path,
        window_s: float,
        metadata: Mapping[str, str] | None = None,
        scenario=None,
        detector: TriggerDetector | None = None,
        flush_interval_s: float = 0.5,
        foxglove_channels: bool = True,
    ):
        if not window_s > 0:
            raise InvalidArgumentError("--snapshot", f"window must be > 0 s, got {window_s}")
        self.base = Path(base)
        self.window_ns = int(window_s * 1e9)
        self.metadata = dict(metadata or {})
        self.scenario = scenario
        self.detector = detector or TriggerDetector()
        self.flush_interval_s = float(flush_interval_s)
        self.foxglove_channels = foxglove_channels
        self.files: list[Path] = []
        self.snapshots: list[dict] = []  # per file: trigger, counts
        self.counts: dict[str, int] = {}  # received per key
        self.discarded: dict[str, int] = {}  # aged out of the window (or buffered at close) per key
        self._buf: deque = deque()
        self._lock = threading.Lock()
        self._requested: list[Trigger] = []

    def trigger(self, reason: str, detail: str = "") -> None:
        """Ask for a snapshot from any thread (a signal handler): written by the next ``maybe_flush``."""
        with self._lock:
            self._requested.append(Trigger(reason, "", time.time_ns(), detail))

    def write(self, key, payload, log_time_ns, publish_time_ns=None, attachment=None) -> None:
        # [key, payload, log, publish, attachment, saved in a snapshot]
        self._buf.append([key, bytes(payload), log_time_ns, publish_time_ns, attachment, False])
        self.counts[key] = self.counts.get(key, 0) + 1
        horizon = log_time_ns - self.window_ns
        while self._buf and self._buf[0][2] < horizon:
            self._forget(self._buf.popleft())
        fired = self.detector.check(key, payload, log_time_ns)
        if fired is not None:
            self._dump(fired)

    def _forget(self, item: list) -> None:
        if not item[5]:
            self.discarded[item[0]] = self.discarded.get(item[0], 0) + 1

    def maybe_flush(self) -> None:
        with self._lock:
            pending, self._requested = self._requested, []
        for t in pending:
            self._dump(t)

    def _dump(self, trig: Trigger) -> None:
        horizon = trig.log_time_ns - self.window_ns  # a signal may come after the last sample
        items = [it for it in self._buf if it[2] >= horizon]
        if not items:
            log.warning(
                "snapshot trigger %s: nothing received in the last %g s, no file",
                trig.reason,
                self.window_ns * 1e-9,
            )
            return
        path = numbered(self.base, "snapshot", len(self.files))
        md = {**self.metadata, "snapshot_index": str(len(self.files))}
        w = BagWriter(
            path, md, self.scenario, self.flush_interval_s, foxglove_channels=self.foxglove_channels
        )
        for item in items:
            key, payload, log_ns, pub_ns, att, _ = item
            w.write(key, payload, log_ns, pub_ns, att)
            item[5] = True
        info = {
            "reason": trig.reason,
            "key": trig.key,
            "detail": trig.detail,
            "trigger_log_time_ns": str(trig.log_time_ns),
            "window_s": str(self.window_ns * 1e-9),
            "first_log_time_ns": str(items[0][2]),
            "last_log_time_ns": str(items[-1][2]),
        }
        w.add_metadata(SNAPSHOT_METADATA, info)
        counts = w.close({"reason": f"snapshot:{trig.reason}"})
        self.files.append(path)
        self.snapshots.append({**info, "file": str(path), "counts": counts})
        log.warning(
            "snapshot %s (%s %s): %d samples -> %s", trig.reason, trig.key, trig.detail, len(items), path
        )

    def close(self, end: Mapping[str, str] | None = None) -> dict[str, int]:
        self.maybe_flush()
        while self._buf:
            self._forget(self._buf.popleft())
        return dict(self.counts)
