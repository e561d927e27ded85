"""The bag format: encodings, channel roles, metadata names and the helpers both sides share.

See :mod:`common.recording.bag` (and docs/protocol.md, section ``## recording``) for the layout.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import msgpack

from common.wire.features import attachment_fields

FEATURES_ENCODING = "sightline.features.v1"
ATTACHMENT_ENCODING = "sightline.attachment.v1"
MSGPACK_ENCODING = "msgpack"
BINARY_ENCODING = "application/octet-stream"
ATTACHMENT_SUFFIX = "#attachment"
FEATURES_SUFFIX = "/perception/features"
DOC_SCHEMA_ENCODING = "sightline.doc"  # a schema whose data is a human-readable layout description
FEATURES_SCHEMA_DOC = (
    "Concatenation of 72-byte little-endian records '<I Q 8f 3f 4f': uint32 tag_id, uint64 "
    "capture_time_ns, float32 corners[4][2] px (TL TR BR BL), float32 position[3] m (camera frame, "
    "OpenCV), float32 quaternion[4] (x,y,z,w) R_camera_tag. Empty = heartbeat. The Zenoh attachment "
    "'<Q Q' (frame_seq, capture_time_ns), or '<Q Q Q' with the edge's publish_time_ns appended, is on "
    "the companion channel '<key>#attachment'."
)
ATTACHMENT_SCHEMA_DOC = (
    "The Zenoh attachment bytes of the sample with the same sequence on channel <key> (for feature "
    "frames: 24 bytes '<Q Q Q' = frame_seq, capture_time_ns, published_ns, or 16 bytes '<Q Q' without "
    "published_ns)."
)
HEADER_METADATA = "sightline"
SCENARIO_METADATA = "sightline.scenario"
COUNTS_METADATA = "sightline.counts"
END_METADATA = "sightline.end"
ROLE_RAW, ROLE_ATTACHMENT, ROLE_DERIVED = "raw", "attachment", "derived"


@dataclass(frozen=True)
class BagMessage:
    """One recorded Zenoh sample."""

    key: str
    payload: bytes  # exactly as received
    log_time_ns: int  # receive time, wall clock [ns]
    publish_time_ns: int  # sender's time [ns] (see module doc)
    sequence: int  # 1-based receive count on this key
    encoding: str
    attachment: bytes | None = None


def versions() -> dict[str, str]:
    """Versions of the software that wrote a bag (for the header metadata)."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    from common import __version__

    out = {"sightline": __version__, "python": platform.python_version()}
    for dist in ("mcap", "eclipse-zenoh", "msgpack", "numpy", "mujoco", "casadi"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            pass
    return out


def scenario_metadata(scenario) -> dict[str, str]:
    """The ``sightline.scenario`` record of a Scenario: its name, JSON of all fields and TOML source."""
    data = dataclasses.asdict(scenario)
    data.pop("source", None)
    out = {"name": scenario.name, "json": json.dumps(data)}
    if scenario.source and Path(scenario.source).is_file():
        out["toml"] = Path(scenario.source).read_text()
        out["source"] = scenario.source
    return out


def stamp_of(key: str, payload: bytes, attachment: bytes | None) -> int | None:
    """The sender's own time of a message [ns]: msgpack ``stamp_ns`` or the features' capture time."""
    if key.endswith(FEATURES_SUFFIX):
        fields = attachment_fields(attachment) if attachment is not None else None
        return None if fields is None else int(fields[1])
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # not msgpack: no stamp of its own
        return None
    stamp = msg.get("stamp_ns") if isinstance(msg, dict) else None
    return int(stamp) if isinstance(stamp, int) and not isinstance(stamp, bool) and stamp >= 0 else None


def encoding_for(key: str, payload: bytes) -> str:
    if key.endswith(FEATURES_SUFFIX):
        return FEATURES_ENCODING
    try:
        msgpack.unpackb(payload, raw=False, strict_map_key=False)
        return MSGPACK_ENCODING
    except Exception:
        return BINARY_ENCODING
