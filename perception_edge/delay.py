"""The edge's glass-to-features latency (rig model, common/rig.py): when a frame's features go out.

On the paper's rig a frame captured at t reached the host at about t + 75 ms (camera exposure, readout
and USB 3, detection on the Jetson, UDP), pipelined: the next frame was already on its way meanwhile.
:class:`DelayedPublisher` does the same: ``submit(capture_ns, send)`` computes the frame's publish time
``capture_ns + latency`` (seeded :class:`common.rig.EdgeLatency`) and

* ``lockstep``: calls ``send(published_ns)`` at once with that stamp (sim time: nothing waits);
* ``realtime``: hands the frame to a thread that calls ``send(time.time_ns())`` once the wall clock has
  reached it (at once if processing took longer: the real latency is then what it was). The render and
  detection time counts as part of the latency, as the Jetson's did.

Publish times never go backwards (jitter cannot reorder frames). ``published_ns`` travels to the host
in the 24-byte feature attachment (common/wire/features.py), so the control knows the frame's age.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

from common.rig import EdgeLatency

Send = Callable[[int], None]


class DelayedPublisher:
    def __init__(self, latency: EdgeLatency | None, clock: str = "realtime"):
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, got {clock!r}")
        self.latency = latency
        self.clock = clock
        self._last_due = 0
        self._cond = threading.Condition()
        self._queue: collections.deque[tuple[int, Send]] = collections.deque()
        self._closed = False
        self._thread: threading.Thread | None = None
        self.max_late_ms = 0.0  # realtime: worst publish later than its due time [ms]

    def due_ns(self, capture_ns: int) -> int:
        """The publish time [ns] of a frame captured at ``capture_ns`` (monotonic over frames)."""
        lat = 0.0 if self.latency is None else self.latency.next_s()
        due = max(int(capture_ns) + int(round(lat * 1e9)), self._last_due)
        self._last_due = due
        return due

    def submit(self, capture_ns: int, send: Send) -> None:
        due = self.due_ns(capture_ns)
        if self.clock == "lockstep":
            send(due)
            return
        if self.latency is None or due <= time.time_ns():
            self._note_late(due)
            send(time.time_ns())
            return
        with self._cond:
            if self._thread is None:
                self._thread = threading.Thread(target=self._loop, name="edge-latency", daemon=True)
                self._thread.start()
            self._queue.append((due, send))
            self._cond.notify()

    def _note_late(self, due: int) -> None:
        self.max_late_ms = max(self.max_late_ms, (time.time_ns() - due) * 1e-6)

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                due, send = self._queue[0]
                wait = (due - time.time_ns()) * 1e-9
                if wait > 0:
                    self._cond.wait(wait)
                    continue  # re-check: closed, or the head is due now
                self._queue.popleft()
            self._note_late(due)
            send(time.time_ns())

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
