"""A recorded Zenoh session the recording tests share: keys, frames, publishers (real loopback)."""

from __future__ import annotations

import time
from pathlib import Path

import msgpack
import zenoh

from common.wire.features import TagRecord, encode_attachment, encode_frame
from common.wire.session import build_config

TIMING_TOL_INTERVAL_S = 0.002
TIMING_TOL_OFFSET_S = 0.020
ROOT = Path(__file__).resolve().parents[3]
PREFIX = "sightline/test"
K_TRUTH, K_FEAT, K_CMD, K_BIN = (
    f"{PREFIX}/robot/truth",
    f"{PREFIX}/perception/features",
    f"{PREFIX}/control/cmd",
    f"{PREFIX}/raw/blob",
)


def _open(listen: list[str] = (), connect: list[str] = ()):
    return zenoh.open(build_config("peer", connect=connect, listen=listen))


def _wait_matching(pubs, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(p.matching_status.matching for p in pubs):
            return
        time.sleep(0.01)
    raise AssertionError("publishers never matched the subscriber")


def _frame(i: int) -> tuple[bytes, bytes]:
    cap = 1_000_000_000 + i * 33_333_333
    recs = (
        []
        if i % 7 == 3
        else [
            TagRecord.from_arrays(
                0, cap, [[100 + i, 200], [150, 200], [150, 250], [100, 250]], [0, 0, 1], [0, 0, 0, 1]
            )
        ]
    )
    return encode_frame(recs), encode_attachment(i, cap)


def _publish(session, seconds: float) -> dict[str, list]:
    """Publish truth 500 Hz, features + cmd 30 Hz, a binary blob 10 Hz for ``seconds``; returns what was sent."""
    pubs = {k: session.declare_publisher(k) for k in (K_TRUTH, K_FEAT, K_CMD, K_BIN)}
    _wait_matching(pubs.values())
    sent: dict[str, list] = {k: [] for k in pubs}
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < seconds:
        stamp = 1_000_000_000 + i * 2_000_000
        p = msgpack.packb({"v": 1, "t": i * 0.002, "stamp_ns": stamp, "distances": {"1": 40.0 - i * 0.01}})
        pubs[K_TRUTH].put(p)
        sent[K_TRUTH].append((p, None))
        if i % 17 == 0:
            j = len(sent[K_FEAT])
            payload, att = _frame(j)
            pubs[K_FEAT].put(payload, attachment=att)
            sent[K_FEAT].append((payload, att))
            c = msgpack.packb(
                {"v": 1, "seq": j, "stamp_ns": stamp, "frame_stamp_ns": stamp, "twist": [0.01 * j] * 6}
            )
            pubs[K_CMD].put(c)
            sent[K_CMD].append((c, None))
        if i % 50 == 0:
            b = bytes([0xC1, i % 256]) * 5  # 0xC1 is never valid msgpack
            pubs[K_BIN].put(b)
            sent[K_BIN].append((b, None))
        i += 1
        time.sleep(max(0.0, i * 0.002 - (time.monotonic() - t0)))
    for p in pubs.values():
        p.undeclare()
    return sent


def _receive(session, key_expr, out: list):
    return session.declare_subscriber(
        key_expr,
        lambda s: out.append(
            (
                time.monotonic(),
                str(s.key_expr),
                s.payload.to_bytes(),
                None if s.attachment is None else s.attachment.to_bytes(),
            )
        ),
    )


def _has_scenario(name: str) -> bool:
    from common.scenario import list_scenarios

    return name in list_scenarios()
