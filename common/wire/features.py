"""The perception edge's feature datagrams: one 72-byte little-endian record per detected tag.

Record layout (``<I Q 8f 3f 4f``, 72 bytes, no padding), as the paper's UDP datagram:

    uint32  tag_id
    uint64  capture_time_ns      # stamp_ns of the world message / image the tag was detected in [ns]
    float32 corners[4][2]        # image corners TL TR BR BL (common/tags.py), absolute pixels [px]
    float32 position[3]          # tag centre in the camera frame (OpenCV: x right, y down, z fwd) [m]
    float32 quaternion[4]        # R_camera_tag as (x, y, z, w), unit norm

A frame is the concatenation of the records of one image; an empty frame is a valid heartbeat. Each
Zenoh sample also carries an attachment so that an empty frame still says which image it answers:
24 bytes ``<Q Q Q`` = (frame_seq, capture_time_ns, published_ns) from the edge (the rig model's
glass-to-features latency made visible), or 16 bytes ``<Q Q`` without the publish time (accepted).

Decoding never trusts the payload: every failure raises :class:`DecodeError` whose ``reason`` is one
of :data:`DECODE_REASONS` (a counter key). :class:`FrameDecoder` counts them for a service's diag.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from common.errors import DecodeError, InvalidArgumentError
from common.tags import quat_to_matrix, tag_corners_local

RECORD = struct.Struct("<IQ8f3f4f")
RECORD_SIZE = RECORD.size  # 72 [bytes]
ATTACHMENT = struct.Struct("<QQ")
ATTACHMENT_SIZE = ATTACHMENT.size  # 16 [bytes]
# the same + the edge's publish time (rig model: glass-to-features latency made visible to the host)
ATTACHMENT_PUBLISHED = struct.Struct("<QQQ")
ATTACHMENT_PUBLISHED_SIZE = ATTACHMENT_PUBLISHED.size  # 24 [bytes]
MAX_TAG_ID = 586  # tag36h11 has ids 0..586
QUAT_NORM_TOL = 1e-3  # |norm(q) - 1| above this is a corrupt quaternion
MAX_RECORDS = 1024  # a frame with more records than this is rejected (bad_length)

DECODE_REASONS = (
    "bad_length",  # payload not a multiple of 72 bytes (or absurdly long)
    "non_finite",  # NaN/inf in a float field
    "unknown_id",  # id above 586 or not in known_ids
    "bad_quaternion",  # |q| not 1 within QUAT_NORM_TOL
    "duplicate_id",  # the same tag id twice in one frame (unless allow_duplicates)
    "mixed_capture_time",  # records of one frame with different capture times
    "bad_attachment",  # attachment missing or neither 16 nor 24 bytes
    "capture_mismatch",  # records' capture time differs from the attachment's
)

_F32_MAX = float(np.finfo(np.float32).max)


@dataclass(frozen=True)
class TagRecord:
    """One detected tag: D_j = (j, {c_j^i}, ^c p_j, ^c q_j) of Section V.A.2."""

    tag_id: int
    capture_ns: int  # capture time of the image [ns]
    corners: tuple[tuple[float, float], ...]  # 4 x (u, v) TL TR BR BL [px]
    position: tuple[float, float, float]  # tag centre, camera frame [m]
    quaternion: tuple[float, float, float, float]  # R_camera_tag (x, y, z, w)

    @classmethod
    def from_arrays(cls, tag_id: int, capture_ns: int, corners, position, quaternion) -> TagRecord:
        """Build from array-likes: corners (4,2) [px], position (3,) [m], quaternion (4,) (x,y,z,w)."""
        c = np.asarray(corners, dtype=float).reshape(4, 2)
        p = np.asarray(position, dtype=float).reshape(3)
        q = np.asarray(quaternion, dtype=float).reshape(4)
        return cls(
            int(tag_id),
            int(capture_ns),
            tuple((float(u), float(v)) for u, v in c),
            (float(p[0]), float(p[1]), float(p[2])),
            (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        )

    @property
    def corners_array(self) -> np.ndarray:
        """(4,2) corners TL TR BR BL [px]."""
        return np.asarray(self.corners, dtype=float)

    @property
    def rotation(self) -> np.ndarray:
        """R_camera_tag (3,3)."""
        return quat_to_matrix(self.quaternion)


def _check_encodable(r: TagRecord) -> None:
    if not 0 <= int(r.tag_id) <= 0xFFFFFFFF:
        raise InvalidArgumentError("tag_id", f"must fit uint32, got {r.tag_id}")
    if not 0 <= int(r.capture_ns) <= 0xFFFFFFFFFFFFFFFF:
        raise InvalidArgumentError("capture_ns", f"must fit uint64, got {r.capture_ns}")
    if len(r.corners) != 4 or any(len(c) != 2 for c in r.corners):
        raise InvalidArgumentError("corners", "needs 4 (u, v) pairs")
    if len(r.position) != 3 or len(r.quaternion) != 4:
        raise InvalidArgumentError("position", "needs 3 position and 4 quaternion components")
    for x in (*(v for c in r.corners for v in c), *r.position, *r.quaternion):
        if not math.isfinite(x) or abs(x) > _F32_MAX:
            raise InvalidArgumentError("record", f"tag {r.tag_id}: {x!r} is not a finite float32")


def encode_record(r: TagRecord) -> bytes:
    """72 bytes of one record. Raises InvalidArgumentError on values that do not fit the format."""
    _check_encodable(r)
    return RECORD.pack(
        int(r.tag_id), int(r.capture_ns), *(v for c in r.corners for v in c), *r.position, *r.quaternion
    )


def encode_frame(records: Iterable[TagRecord]) -> bytes:
    """Concatenated records of one image (b"" = heartbeat)."""
    return b"".join(encode_record(r) for r in records)


def decode_frame(
    payload, known_ids: Iterable[int] | None = None, allow_duplicates: bool = False
) -> list[TagRecord]:
    """Decode a frame. ``known_ids``: if given, any other id is rejected. Raises DecodeError(reason).

    ``allow_duplicates``: several records of one id (several physical tags with that id) are returned
    instead of rejected as ``duplicate_id``; the consumer decides what an ambiguous id means."""
    try:
        data = bytes(payload)
    except Exception:  # a memoryview of something odd, a str, ...
        raise DecodeError("bad_length", f"payload of type {type(payload).__name__}") from None
    n, rest = divmod(len(data), RECORD_SIZE)
    if rest or n > MAX_RECORDS:
        raise DecodeError(
            "bad_length", f"{len(data)} bytes is not a multiple of {RECORD_SIZE} (<= {MAX_RECORDS})"
        )
    known = None if known_ids is None else frozenset(int(i) for i in known_ids)
    out: list[TagRecord] = []
    seen: set[int] = set()
    for k in range(n):
        f = RECORD.unpack_from(data, k * RECORD_SIZE)
        tag_id, capture_ns, floats = f[0], f[1], f[2:]
        if not all(math.isfinite(x) for x in floats):
            raise DecodeError("non_finite", f"record {k} (tag {tag_id})")
        if tag_id > MAX_TAG_ID or (known is not None and tag_id not in known):
            raise DecodeError("unknown_id", f"record {k}: tag {tag_id}")
        q = floats[11:15]
        norm = math.sqrt(sum(x * x for x in q))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise DecodeError("bad_quaternion", f"tag {tag_id}: |q| = {norm:.6g}")
        if tag_id in seen and not allow_duplicates:
            raise DecodeError("duplicate_id", f"tag {tag_id}")
        if out and capture_ns != out[0].capture_ns:
            raise DecodeError("mixed_capture_time", f"tag {tag_id}: {capture_ns} != {out[0].capture_ns}")
        seen.add(tag_id)
        c = floats[0:8]
        out.append(
            TagRecord(
                tag_id,
                capture_ns,
                ((c[0], c[1]), (c[2], c[3]), (c[4], c[5]), (c[6], c[7])),
                (floats[8], floats[9], floats[10]),
                (q[0], q[1], q[2], q[3]),
            )
        )
    return out


def encode_attachment(seq: int, capture_ns: int, published_ns: int | None = None) -> bytes:
    """Sample attachment: 16 bytes (frame_seq, capture_time_ns), or 24 with the edge's publish time
    ``published_ns`` (same clock as the capture time) appended."""
    if not (0 <= int(seq) < 2**64 and 0 <= int(capture_ns) < 2**64):
        raise InvalidArgumentError("attachment", f"seq={seq}, capture_ns={capture_ns} must fit uint64")
    if published_ns is None:
        return ATTACHMENT.pack(int(seq), int(capture_ns))
    if not int(capture_ns) <= int(published_ns) < 2**64:
        raise InvalidArgumentError(
            "attachment", f"published_ns={published_ns} must be >= capture_ns={capture_ns}"
        )
    return ATTACHMENT_PUBLISHED.pack(int(seq), int(capture_ns), int(published_ns))


def decode_attachment(b) -> tuple[int, int]:
    """(frame_seq, capture_time_ns) from a sample attachment. Raises DecodeError('bad_attachment')."""
    if b is None:
        raise DecodeError("bad_attachment", "missing")
    try:
        data = bytes(b)
    except Exception:
        raise DecodeError("bad_attachment", f"of type {type(b).__name__}") from None
    if len(data) == ATTACHMENT_PUBLISHED_SIZE:
        seq, capture_ns, published_ns = ATTACHMENT_PUBLISHED.unpack(data)
        if published_ns < capture_ns:
            raise DecodeError("bad_attachment", f"published {published_ns} before capture {capture_ns}")
        return seq, capture_ns
    if len(data) != ATTACHMENT_SIZE:
        raise DecodeError(
            "bad_attachment", f"{len(data)} bytes, expected {ATTACHMENT_SIZE} or {ATTACHMENT_PUBLISHED_SIZE}"
        )
    seq, capture_ns = ATTACHMENT.unpack(data)
    return seq, capture_ns


def attachment_published_ns(b) -> int | None:
    """The edge's publish time [ns] of a 24-byte attachment, None for a 16-byte one (or a bad one)."""
    try:
        data = bytes(b)
    except Exception:
        return None
    if len(data) != ATTACHMENT_PUBLISHED_SIZE:
        return None
    return ATTACHMENT_PUBLISHED.unpack(data)[2]


def attachment_fields(b) -> tuple[int, int, int | None] | None:
    """(frame_seq, capture_time_ns, published_ns or None) of a 16- or 24-byte attachment, None if it is
    neither (no checks beyond the size: for tools that read recorded attachments as they are; a
    consumer that acts on a frame uses :func:`decode_attachment`)."""
    try:
        data = bytes(b)
    except Exception:
        return None
    if len(data) == ATTACHMENT_PUBLISHED_SIZE:
        return ATTACHMENT_PUBLISHED.unpack(data)
    if len(data) == ATTACHMENT_SIZE:
        return (*ATTACHMENT.unpack(data), None)
    return None


def corner_depths(record: TagRecord, size_m: float) -> np.ndarray:
    """(4,) depth z [m] of each corner (TL TR BR BL) from the record's PnP pose: z of R p_i + t."""
    corners_cam = tag_corners_local(size_m) @ record.rotation.T + np.asarray(record.position, dtype=float)
    return corners_cam[:, 2]


class FrameDecoder:
    """Decodes samples (payload + attachment) and counts every rejection by reason.

    ``decode(payload, attachment)`` -> (seq, capture_ns, records) or None if rejected (counted in
    ``rejected[reason]``; the last error is kept in ``last_error``). A record whose capture time
    differs from the attachment's is ``capture_mismatch``. ``allow_duplicates``: see :func:`decode_frame`.
    """

    def __init__(self, known_ids: Iterable[int] | None = None, allow_duplicates: bool = False):
        self.known_ids = None if known_ids is None else frozenset(int(i) for i in known_ids)
        self.allow_duplicates = bool(allow_duplicates)
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self.last_error: DecodeError | None = None

    def decode(self, payload, attachment) -> tuple[int, int, list[TagRecord]] | None:
        try:
            seq, capture_ns = decode_attachment(attachment)
            records = decode_frame(payload, self.known_ids, self.allow_duplicates)
            if records and records[0].capture_ns != capture_ns:
                raise DecodeError(
                    "capture_mismatch", f"records {records[0].capture_ns} != attachment {capture_ns}"
                )
        except DecodeError as exc:
            self.rejected[exc.reason] += 1
            self.last_error = exc
            return None
        self.accepted += 1
        return seq, capture_ns, records
