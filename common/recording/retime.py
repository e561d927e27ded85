"""Re-timing recorded samples for live replay: every stamp moved onto the replay's wall clock.

A realtime consumer (``sightline control --clock realtime``, the robot's command gate) judges a message
by how old its stamp is against its own ``time.time_ns()``; a recording's stamps are in the past (or
are sim time), so replayed as they are every frame is stale. :class:`Retimer` maps a recorded stamp
``s`` [ns] onto the replay clock:

    s' = wall_anchor + (s - stamp_anchor) / rate        (rate 1: one offset for every stamp)

``(wall_anchor, stamp_anchor)`` is set when the replay clock starts and moved when it pauses, resumes
or steps (``reanchor``), so a stamp always says "now" for the sample published now; intervals between
stamps are those of the recording divided by ``rate``. What is rewritten (and nothing else):

- feature frames (:data:`FEATURES_ENCODING`): ``capture_time_ns`` of every 72-byte record and of the
  attachment, 16 bytes (``<Q Q`` = frame_seq, capture_time_ns) or 24 (``<Q Q Q``, + the edge's
  ``published_ns``, re-timed too so the host's glass-to-features latency stays the recorded one);
- msgpack maps: the top-level integer fields of :data:`STAMP_FIELDS`. ``t`` (sim time [s]) and
  ``wall_ns`` (a diagnostic send time) are kept: they are not stamps a consumer checks.
"""

from __future__ import annotations

import struct

import msgpack

from common.recording.format import FEATURES_SUFFIX, MSGPACK_ENCODING
from common.wire.features import RECORD_SIZE, attachment_fields, encode_attachment

STAMP_FIELDS = ("stamp_ns", "frame_stamp_ns")
_CAPTURE = struct.Struct("<Q")  # capture_time_ns at byte 4 of a record
_CAPTURE_OFFSET = 4


class Retimer:
    """Maps recorded stamps [ns] onto the replay clock (see the module doc). ``rate`` 0 (as fast as
    possible) keeps one fixed offset instead of scaling."""

    def __init__(self, rate: float = 1.0):
        self.rate = float(rate)
        self.wall_anchor_ns = 0
        self.stamp_anchor_ns = 0

    def reanchor(self, wall_ns: int, stamp_ns: int) -> None:
        """From now on the recorded stamp ``stamp_ns`` maps to the wall time ``wall_ns`` [ns]."""
        self.wall_anchor_ns, self.stamp_anchor_ns = int(wall_ns), int(stamp_ns)

    def stamp(self, s: int) -> int:
        d = s - self.stamp_anchor_ns
        return self.wall_anchor_ns + (d if self.rate in (0.0, 1.0) else int(round(d / self.rate)))

    def apply(self, key: str, encoding: str, payload: bytes, attachment: bytes | None):
        """(payload, attachment) with every stamp re-timed; unchanged if it has none (or is malformed:
        replay republishes what it cannot parse exactly as recorded, the consumer rejects it)."""
        if key.endswith(FEATURES_SUFFIX):
            return self._features(payload), self._attachment(attachment)
        if encoding != MSGPACK_ENCODING:
            return payload, attachment
        try:
            msg = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        except Exception:  # recorded as msgpack but corrupt: replay it as it was
            return payload, attachment
        if not isinstance(msg, dict):
            return payload, attachment
        changed = False
        for f in STAMP_FIELDS:
            v = msg.get(f)
            if isinstance(v, int) and not isinstance(v, bool):
                msg[f] = self.stamp(v)
                changed = True
        return (msgpack.packb(msg, use_bin_type=True) if changed else payload), attachment

    def _features(self, payload: bytes) -> bytes:
        if not payload or len(payload) % RECORD_SIZE:
            return payload
        out = bytearray(payload)
        for off in range(_CAPTURE_OFFSET, len(out), RECORD_SIZE):
            (s,) = _CAPTURE.unpack_from(out, off)
            _CAPTURE.pack_into(out, off, max(0, self.stamp(s)))
        return bytes(out)

    def _attachment(self, attachment: bytes | None) -> bytes | None:
        fields = attachment_fields(attachment) if attachment is not None else None
        if fields is None:
            return attachment
        seq, capture, published = fields
        if published is not None and published < capture:  # malformed: replayed as recorded, rejected there
            return attachment
        # both times move by the same monotonic map, so published >= capture still holds
        return encode_attachment(
            seq, max(0, self.stamp(capture)), None if published is None else max(0, self.stamp(published))
        )
