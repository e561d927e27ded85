"""common/wire/features.py: the 72-byte feature records, attachments and the fuzz-safe decoder."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import DecodeError, InvalidArgumentError
from common.tags import matrix_to_quat, quat_to_matrix, tag_corners_local
from common.wire.features import (
    DECODE_REASONS,
    RECORD_SIZE,
    FrameDecoder,
    TagRecord,
    corner_depths,
    decode_attachment,
    decode_frame,
    encode_attachment,
    encode_frame,
)


def _record(tag_id=0, capture_ns=123_456_789_012, seed=0) -> TagRecord:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return TagRecord.from_arrays(
        tag_id, capture_ns, rng.uniform(0, 1280, size=(4, 2)), rng.uniform(-1, 1, size=3) + [0, 0, 2], q
    )


def _f32(x) -> float:
    return float(np.float32(x))


def test_record_is_72_bytes_and_frame_is_concatenation():
    assert RECORD_SIZE == 72
    recs = [_record(i, seed=i) for i in range(4)]
    payload = encode_frame(recs)
    assert len(payload) == 72 * 4
    assert payload[72:144] == encode_frame([recs[1]])
    assert encode_frame([]) == b"" and decode_frame(b"") == []


def test_round_trip_exact_to_float32():
    recs = [_record(i, capture_ns=2**63 + 17, seed=10 + i) for i in (0, 3, 586)]
    out = decode_frame(encode_frame(recs))
    assert [r.tag_id for r in out] == [0, 3, 586]
    for r, o in zip(recs, out, strict=True):
        assert o.capture_ns == r.capture_ns  # uint64 exact
        assert o.corners == tuple((_f32(u), _f32(v)) for u, v in r.corners)
        assert o.position == tuple(_f32(x) for x in r.position)
        assert o.quaternion == tuple(_f32(x) for x in r.quaternion)
    # a decoded record re-encodes to the same bytes (float32 is a fixed point)
    assert encode_frame(out) == encode_frame(recs)


def test_field_layout_little_endian():
    r = TagRecord(7, 42, ((1, 2), (3, 4), (5, 6), (7, 8)), (0.1, 0.2, 1.5), (0.0, 0.0, 0.0, 1.0))
    b = encode_frame([r])
    assert struct.unpack_from("<I", b, 0)[0] == 7
    assert struct.unpack_from("<Q", b, 4)[0] == 42
    assert struct.unpack_from("<8f", b, 12) == (1, 2, 3, 4, 5, 6, 7, 8)
    assert struct.unpack_from("<3f", b, 44) == pytest.approx((0.1, 0.2, 1.5))
    assert struct.unpack_from("<4f", b, 56) == (0, 0, 0, 1)


def _corrupt(payload: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(payload)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda p: p[:-1], "bad_length"),
        (lambda p: p + b"\0" * 5, "bad_length"),
        (lambda p: _corrupt(p, 12, "<f", math.nan), "non_finite"),
        (lambda p: _corrupt(p, 48, "<f", math.inf), "non_finite"),
        (lambda p: _corrupt(p, 0, "<I", 587), "unknown_id"),
        (lambda p: _corrupt(p, 56, "<f", 3.0), "bad_quaternion"),
        (lambda p: p + p, "duplicate_id"),
        (lambda p: p + encode_frame([_record(1, capture_ns=5)]), "mixed_capture_time"),
    ],
)
def test_rejections_have_reasons(mutate, reason):
    payload = encode_frame([_record(0)])
    with pytest.raises(DecodeError) as ei:
        decode_frame(mutate(payload))
    assert ei.value.reason == reason and reason in DECODE_REASONS


def test_known_ids_filter():
    payload = encode_frame([_record(0), _record(2)])
    assert len(decode_frame(payload, known_ids={0, 1, 2})) == 2
    with pytest.raises(DecodeError) as ei:
        decode_frame(payload, known_ids={0, 1})
    assert ei.value.reason == "unknown_id"


def test_encode_rejects_unencodable_values():
    with pytest.raises(InvalidArgumentError):
        encode_frame([TagRecord(0, 1, ((0, 0),) * 4, (0, 0, math.nan), (0, 0, 0, 1))])
    with pytest.raises(InvalidArgumentError):
        encode_frame([TagRecord(0, -1, ((0, 0),) * 4, (0, 0, 1), (0, 0, 0, 1))])
    with pytest.raises(InvalidArgumentError):
        encode_frame([TagRecord(0, 1, ((0, 1e39),) * 4, (0, 0, 1), (0, 0, 0, 1))])


def test_attachment_round_trip_and_errors():
    assert len(encode_attachment(3, 2**64 - 1)) == 16
    assert decode_attachment(encode_attachment(3, 2**64 - 1)) == (3, 2**64 - 1)
    for bad in (None, b"", b"\0" * 15, b"\0" * 17):
        with pytest.raises(DecodeError) as ei:
            decode_attachment(bad)
        assert ei.value.reason == "bad_attachment"


def test_frame_decoder_counts_reasons():
    dec = FrameDecoder(known_ids={0, 1})
    good = encode_frame([_record(0, capture_ns=99)])
    assert dec.decode(good, encode_attachment(1, 99))[0:2] == (1, 99)
    assert dec.decode(b"", encode_attachment(2, 100)) == (2, 100, [])  # heartbeat
    assert dec.decode(good, encode_attachment(3, 98)) is None
    assert dec.decode(good[:10], encode_attachment(4, 99)) is None
    assert dec.decode(good, None) is None
    assert dec.accepted == 2
    assert dict(dec.rejected) == {"capture_mismatch": 1, "bad_length": 1, "bad_attachment": 1}


def test_corner_depths_from_pose():
    R = quat_to_matrix([0.2, -0.1, 0.05, 0.97])
    p = np.array([0.1, -0.05, 1.0])
    r = TagRecord.from_arrays(0, 0, np.zeros((4, 2)), p, matrix_to_quat(R))
    expected = (tag_corners_local(0.12) @ R.T + p)[:, 2]
    assert np.allclose(corner_depths(r, 0.12), expected, atol=1e-12)
    assert not np.allclose(expected, 1.0)  # tilted: the corners really differ in depth


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=400), st.one_of(st.none(), st.sets(st.integers(0, 600), max_size=5)))
def test_fuzz_arbitrary_bytes_only_raise_decode_error(payload, known):
    try:
        out = decode_frame(payload, known)
    except DecodeError as exc:
        assert exc.reason in DECODE_REASONS
    else:
        assert len(payload) == RECORD_SIZE * len(out)
        for r in out:
            assert all(math.isfinite(x) for x in r.position)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(min_size=RECORD_SIZE, max_size=RECORD_SIZE), max_size=4), st.integers(0, 71))
def test_fuzz_record_sized_garbage(chunks, flip):
    # mostly well-formed length so that the field checks (not only bad_length) are exercised
    payload = b"".join(chunks)
    try:
        decode_frame(payload)
    except DecodeError as exc:
        assert exc.reason in DECODE_REASONS
    try:
        decode_attachment(payload[:16] if flip % 2 else payload[:flip])
    except DecodeError as exc:
        assert exc.reason == "bad_attachment"


def test_repeated_ids_rejected_by_default_passed_on_when_allowed():
    payload = encode_frame([_record(0), _record(0), _record(1)])
    with pytest.raises(DecodeError) as ei:
        decode_frame(payload)
    assert ei.value.reason == "duplicate_id"
    assert [r.tag_id for r in decode_frame(payload, allow_duplicates=True)] == [0, 0, 1]
    strict, lenient = FrameDecoder(), FrameDecoder(allow_duplicates=True)
    att = encode_attachment(1, 123_456_789_012)
    assert strict.decode(payload, att) is None and strict.rejected["duplicate_id"] == 1
    seq, cap, recs = lenient.decode(payload, att)
    assert (seq, cap, len(recs)) == (1, 123_456_789_012, 3) and not lenient.rejected
