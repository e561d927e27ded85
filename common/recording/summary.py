"""The run summary of ``sightline run`` computed from a bag alone.

One summary function serves both: the bag's samples are fed, in recorded order, through the very
:class:`common.recording.monitor.RunMonitor` that ``sightline run`` uses live. The monitor only needs
``session.declare_subscriber(key, callback)``; :class:`BagSession` provides exactly that and calls the
callbacks with the recorded samples, so the summary fields and their definitions cannot drift apart.
"""

from __future__ import annotations

from collections.abc import Callable

from common.errors import BagError
from common.modes import Clock
from common.recording.bag import BagMessage, BagReader
from common.recording.keymatch import key_matches
from common.wire.keys import DEFAULT_ROBOT_ID, Keys


class _Payload:
    __slots__ = ("_data",)

    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class RecordedSample:
    """What a subscriber callback reads from a Zenoh sample, built from a recorded message."""

    __slots__ = ("key_expr", "payload", "attachment", "timestamp")

    def __init__(self, m: BagMessage):
        self.key_expr = m.key
        self.payload = _Payload(m.payload)
        self.attachment = None if m.attachment is None else _Payload(m.attachment)
        self.timestamp = None


class _Declared:
    def undeclare(self) -> None:
        pass


class BagSession:
    """The subscriber side of a Zenoh session, fed from a bag: ``declare_subscriber`` then ``play``."""

    def __init__(self, reader: BagReader):
        self.reader = reader
        self._subs: list[tuple[str, Callable]] = []

    def declare_subscriber(self, key_expr, handler, **_kw) -> _Declared:
        self._subs.append((str(key_expr), handler))
        return _Declared()

    def play(self, progress: bool = False) -> int:
        """Deliver every recorded sample matching a declared subscriber, in recorded order; returns the count."""
        keys = [k for k in self.reader.keys if any(key_matches(ke, k) for ke, _ in self._subs)]
        total = sum(self.reader.counts.get(k, 0) for k in keys)
        from tqdm import tqdm

        n = 0
        with tqdm(total=total, unit="msg", desc="reading bag", disable=not progress, leave=False) as bar:
            for m in self.reader.messages(keys):
                s = RecordedSample(m)
                for ke, cb in self._subs:
                    if key_matches(ke, m.key):
                        cb(s)
                n += 1
                if n % 2000 == 0:
                    bar.update(2000)
        return n


def robot_id_of(reader: BagReader) -> str:
    """The robot namespace of a bag (metadata ``robot_id``, else from the recorded keys)."""
    rid = reader.info.get("robot_id")
    if rid:
        return rid
    for k in reader.keys:
        parts = k.split("/")
        if len(parts) >= 3 and parts[0] == "sightline" and parts[2] in ("robot", "control", "perception"):
            return parts[1]
    return DEFAULT_ROBOT_ID


def match_shipped_scenario(reader: BagReader, tol_m: float = 1e-3):
    """The shipped scenario whose tags (ids, sizes, positions at t = 0) equal the bag's first robot/world
    message, or None. For bags recorded without ``--scenario`` (``sightline run --record``)."""
    from common.scenario import list_scenarios, load_scenario

    worlds = reader.decoded("/robot/world")
    if not worlds:
        return None
    tags = worlds[0][1].get("tags") or {}
    hits = []
    for name in list_scenarios():
        sc = load_scenario(name)
        if {str(t.id) for t in sc.tags} != set(tags):
            continue
        ok = True
        for t in sc.tags:
            rec = tags[str(t.id)]
            p = rec.get("p") or ()
            ok &= abs(float(rec.get("size_m", -1.0)) - t.size_m) < 1e-9
            ok &= len(p) == 3 and max(abs(float(a) - b) for a, b in zip(p, t.position, strict=True)) < tol_m
        if ok:
            hits.append(sc)
    return hits[0] if len(hits) == 1 else None


def bag_scenario(reader: BagReader, override: str | None = None):
    """The scenario of a bag: ``override`` (name or file) if given, else the bag's metadata, else the
    shipped scenario whose tags match the recorded world (see :func:`match_shipped_scenario`)."""
    from common.scenario import load_scenario

    if override:
        return load_scenario(override)
    sc = reader.scenario() or match_shipped_scenario(reader)
    if sc is None:
        raise BagError(
            str(reader.path),
            "no scenario in the bag's metadata (sightline.scenario) and no shipped scenario matches its "
            "recorded world; pass --scenario NAME|FILE",
        )
    return sc


def recorded_controller(reader: BagReader) -> str:
    """The controller that produced the bag's commands (metadata, else the commands' own field)."""
    return _info_or_first(reader, "controller", "/control/cmd", "controller")


def clock_of(reader: BagReader) -> str:
    """``lockstep`` (stamps are sim time) or ``realtime`` (wall clock): metadata, else the robot/world
    messages' own ``clock`` field, else guessed from the size of the stamps."""
    c = reader.info.get("clock")
    if c:
        return c
    for _m, msg in reader.decoded("/robot/world")[:1]:
        if msg.get("clock") in Clock.values():
            return msg["clock"]
    for m in reader.messages([k for k in reader.keys if k.endswith("/robot/truth")][:1]):
        return (
            Clock.LOCKSTEP if m.publish_time_ns < 10**17 else Clock.REALTIME
        )  # 1e17 ns ~ 3 years after epoch
    return ""


def perception_of(reader: BagReader) -> str:
    """``rendered`` / ``synthetic``: metadata, else the perception/diag messages' ``mode``."""
    return _info_or_first(reader, "perception", "/perception/diag", "mode")


def _info_or_first(reader: BagReader, info_key: str, topic: str, field: str) -> str:
    """The bag's metadata ``info_key``, else ``field`` of the first message on ``topic``, else ""."""
    value = reader.info.get(info_key)
    if value:
        return value
    for _m, msg in reader.decoded(topic)[:1]:
        return str(msg.get(field, ""))
    return ""


def summary_from_bag(reader: BagReader, scenario=None, progress: bool = False) -> dict:
    """The ``sightline run`` summary (same fields, same code) from a recording."""
    from common.recording.monitor import RunMonitor

    scenario = scenario or bag_scenario(reader)
    session = BagSession(reader)
    mon = RunMonitor(
        session,
        Keys(robot_id_of(reader)),
        scenario,
        recorded_controller(reader),
        perception_of(reader),
        clock_of(reader),
    )
    session.play(progress)
    mon.close()
    extra = {
        "recording": str(reader.path),
        "ended_by": "finished" if mon.finished.is_set() else "recording_ended",
        "duration_s": scenario.duration_s,
        "recorded_wall_s": reader.duration_s,
    }
    return mon.summary(extra)
