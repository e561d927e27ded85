"""Derived JSON channels (JSON schema) so that a bag opens in Foxglove with plottable signals.

Foxglove does not decode msgpack or our binary frames, so the writer adds, beside the raw channels:

| topic | from | content |
|---|---|---|
| ``/foxglove/features`` | perception/features | ``{capture_time_ns, frame_seq, tags: [{id, corners: [{u, v}] x4, position: {x,y,z}}]}`` [px, m] |
| ``/foxglove/cmd`` | control/cmd | ``{frame_stamp_ns, seq, vx, vy, vz, wx, wy, wz, controller, flags}`` [m/s, rad/s] |
| ``/foxglove/diag`` | control/diag | ``{h: {id: h_j}, active, mpc_ms, cbf_ms, flags}`` |
| ``/foxglove/distances`` | robot/truth (every 5th: 100 Hz) | ``{t, distances: {id: d_j [px]}, min_px}`` |

They are views: never replayed and never counted. Plot e.g. ``/foxglove/distances.min_px`` or
``/foxglove/features.tags[:]{id==0}.corners[0].u``.
"""

from __future__ import annotations

import math

import msgpack

from common.wire.features import RECORD, RECORD_SIZE, attachment_fields

TRUTH_DECIMATION = 5  # /foxglove/distances gets every 5th truth sample (500 Hz -> 100 Hz)
_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR_LIST = {"type": "array", "items": {"type": "string"}}
_NUM_MAP = {"type": "object", "additionalProperties": _NUM}

SCHEMAS = {
    "/foxglove/features": {
        "type": "object",
        "properties": {
            "capture_time_ns": _INT,
            "frame_seq": _INT,
            "tags": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "id": _INT,
                        "corners": {
                            "type": "array",
                            "items": {"type": "object", "properties": {"u": _NUM, "v": _NUM}},
                        },
                        "position": {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}},
                    },
                },
            },
        },
    },
    "/foxglove/cmd": {
        "type": "object",
        "properties": {
            **{k: _NUM for k in ("vx", "vy", "vz", "wx", "wy", "wz")},
            "frame_stamp_ns": _INT,
            "seq": _INT,
            "controller": {"type": "string"},
            "flags": _STR_LIST,
        },
    },
    "/foxglove/diag": {
        "type": "object",
        "properties": {
            "h": _NUM_MAP,
            "active": _STR_LIST,
            "mpc_ms": _NUM,
            "cbf_ms": _NUM,
            "flags": _STR_LIST,
        },
    },
    "/foxglove/distances": {
        "type": "object",
        "properties": {"t": _NUM, "distances": _NUM_MAP, "min_px": _NUM},
    },
}
for _name, _schema in SCHEMAS.items():
    _schema["title"] = _name


def _finite(x):
    """JSON has no NaN/inf: map them to None."""
    try:
        fx = float(x)
    except (TypeError, ValueError):
        return None
    return fx if math.isfinite(fx) else None


def _features(payload: bytes, attachment: bytes | None) -> dict | None:
    n, rest = divmod(len(payload), RECORD_SIZE)
    if rest:
        return None
    tags = []
    for k in range(n):
        f = RECORD.unpack_from(payload, k * RECORD_SIZE)
        c = f[2:10]
        tags.append(
            {
                "id": f[0],
                "corners": [{"u": _finite(c[2 * i]), "v": _finite(c[2 * i + 1])} for i in range(4)],
                "position": {"x": _finite(f[10]), "y": _finite(f[11]), "z": _finite(f[12])},
            }
        )
    fields = attachment_fields(attachment) if attachment else None
    seq, capture = (None, None) if fields is None else fields[:2]
    return {"capture_time_ns": capture, "frame_seq": seq, "tags": tags}


def _msgpack(payload: bytes) -> dict | None:
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # a corrupt sample gets no derived view
        return None
    return msg if isinstance(msg, dict) else None


def derive(
    key: str, payload: bytes, attachment: bytes | None, sequence: int = 1
) -> list[tuple[str, dict, dict]]:
    """(topic, JSON schema, JSON object) views of one raw sample (empty for keys without a view).

    ``sequence``: the sample's 1-based count on its key; the 500 Hz truth gets a view for every
    TRUTH_DECIMATION-th sample only (100 Hz is plenty for a plot; the raw channel keeps all)."""
    try:
        if key.endswith("/perception/features"):
            obj = _features(payload, attachment)
            topic = "/foxglove/features"
        elif key.endswith("/control/cmd"):
            m = _msgpack(payload)
            tw = m.get("twist") if m else None
            if not isinstance(tw, list) or len(tw) != 6:
                return []
            obj = dict(zip(("vx", "vy", "vz", "wx", "wy", "wz"), map(_finite, tw), strict=True))
            obj.update(
                frame_stamp_ns=m.get("frame_stamp_ns"),
                seq=m.get("seq"),
                controller=str(m.get("controller", "")),
                flags=[str(f) for f in m.get("flags") or []],
            )
            topic = "/foxglove/cmd"
        elif key.endswith("/control/diag"):
            m = _msgpack(payload)
            if m is None:
                return []
            obj = {
                "h": {str(k): _finite(v) for k, v in (m.get("h") or {}).items()},
                "active": [str(a) for a in m.get("active") or []],
                "mpc_ms": _finite(m.get("mpc_ms")),
                "cbf_ms": _finite(m.get("cbf_ms")),
                "flags": [str(f) for f in m.get("flags") or []],
            }
            topic = "/foxglove/diag"
        elif key.endswith("/robot/truth"):
            if (sequence - 1) % TRUTH_DECIMATION:
                return []
            m = _msgpack(payload)
            if m is None:
                return []
            d = {str(k): _finite(v) for k, v in (m.get("distances") or {}).items()}
            vals = [v for v in d.values() if v is not None]
            obj = {"t": _finite(m.get("t")), "distances": d, "min_px": min(vals) if vals else None}
            topic = "/foxglove/distances"
        else:
            return []
    except (AttributeError, TypeError, ValueError):  # malformed message: raw channel keeps it anyway
        return []
    return [] if obj is None else [(topic, SCHEMAS[topic], obj)]
