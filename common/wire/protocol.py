"""msgpack message helpers. Every msgpack message is a map with a ``v`` schema version field.

Fields, units and frames of each message are documented in docs/protocol.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import msgpack

from common.errors import DecodeError

SCHEMA_VERSION = 1


def pack(message: Mapping) -> bytes:
    """Encode a message map (adds ``v``). Numpy arrays must be converted with ``.tolist()`` first."""
    body = dict(message)
    body.setdefault("v", SCHEMA_VERSION)
    return msgpack.packb(body, use_bin_type=True)


def unpack(payload: bytes, required: tuple[str, ...] = ()) -> dict:
    """Decode a msgpack map, checking ``v`` and the required fields. Raises DecodeError."""
    try:
        msg = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated exception types
        raise DecodeError("bad_msgpack", str(exc)) from None
    if not isinstance(msg, dict):
        raise DecodeError("not_a_map", type(msg).__name__)
    if msg.get("v") != SCHEMA_VERSION:
        raise DecodeError("bad_version", f"v={msg.get('v')!r}, expected {SCHEMA_VERSION}")
    missing = [k for k in required if k not in msg]
    if missing:
        raise DecodeError("missing_field", ",".join(missing))
    return msg


def finite_floats(values, name: str, length: int | None = None) -> list[float]:
    """Validate a list of finite numbers from a decoded message. Raises DecodeError."""
    if not isinstance(values, (list, tuple)):
        raise DecodeError("bad_field", f"{name} is not a list")
    if length is not None and len(values) != length:
        raise DecodeError("bad_field", f"{name} has {len(values)} entries, expected {length}")
    out = []
    for x in values:
        if not isinstance(x, (int, float)) or isinstance(x, bool):
            raise DecodeError("bad_field", f"{name} has a non-number")
        fx = float(x)
        if not math.isfinite(fx):
            raise DecodeError("non_finite", name)
        out.append(fx)
    return out


def now_ns() -> int:
    """Wall clock [ns] (CLOCK_REALTIME): the stamp of every message in the realtime clock mode."""
    return time.time_ns()
