"""The replay timeline: when each recorded sample is due, for one or several bags.

``log``: the receive time at the recorder (``log_time``). ``stamp``: the sender's own stamp
(``publish_time``: sim time in a lockstep bag, so a lockstep run replays at the robot's pace and not at
the pace the lockstep protocol happened to run); a sample without a stamp of its own (``publish_time ==
log_time``) takes the time of the sample before it in the file. Several bags are merged by these times.
"""

from __future__ import annotations

from collections.abc import Sequence

from common.errors import InvalidArgumentError
from common.modes import Clock
from common.recording.bag import BagMessage, BagReader

TIMELINES = ("auto", "log", "stamp")


def timeline_of(readers: Sequence[BagReader], timeline: str) -> str:
    if timeline not in TIMELINES:
        raise InvalidArgumentError("timeline", f"expected one of {', '.join(TIMELINES)}, got {timeline!r}")
    """The timeline to replay ``readers`` on: ``timeline``, or for ``auto`` ``stamp`` if every bag is a
    lockstep bag (stamps = sim time), else ``log``."""
    if timeline != "auto":
        return timeline
    from common.recording.summary import clock_of

    return "stamp" if all(clock_of(r) == Clock.LOCKSTEP for r in readers) else "log"


def timed_messages(
    reader: BagReader, keys: Sequence[str] | None, timeline: str
) -> list[tuple[int, BagMessage]]:
    """(timeline time [ns], message) of one bag in file order (see the module doc)."""
    out: list[tuple[int, BagMessage]] = []
    last: int | None = None
    pending: list[int] = []  # indices of stampless samples before the first stamped one
    for m in reader.messages(keys):
        if timeline == "log":
            t = m.log_time_ns
        elif m.publish_time_ns != m.log_time_ns:  # the sample carries a stamp of its own
            t = last = m.publish_time_ns
            for j in pending:
                out[j] = (t, out[j][1])
            pending.clear()
        elif last is not None:
            t = last
        else:
            pending.append(len(out))
            t = m.log_time_ns
        out.append((t, m))
    return out
