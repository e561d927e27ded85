"""What makes a black-box recorder (``sightline record --snapshot S``) write its buffer.

:class:`TriggerDetector` looks at each recorded sample (by key suffix, any robot id):

- ``watchdog``: a ``robot/events`` message with ``event == "watchdog_trip"``;
- ``violation``: an occlusion violation begins, i.e. on ``robot/truth`` some ``distances`` value
  d_j < ``d_min_px`` [px] (with no d_min known: d_j <= 0, an overlap), or on ``control/diag`` some
  ``h`` value h_j < 0 [px^2] (the CBF's safe set of eq. (32) left); rising edge only, per key, so a
  violation that lasts fires once;
- ``key``: any sample on ``record/trigger`` (its payload, as text, is the detail);
- ``signal``: SIGUSR1 (sent by the recorder's signal handler, not seen here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgpack

TRIGGER_KINDS = ("watchdog", "violation", "key", "signal")


@dataclass(frozen=True)
class Trigger:
    reason: str  # watchdog_trip, occlusion_violation, record_trigger, SIGUSR1
    key: str  # the key of the sample that fired ("" for a signal)
    log_time_ns: int  # receive time of that sample [ns]
    detail: str = ""


def _decode(payload: bytes):
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # a malformed sample fires nothing; it is still recorded
        return None
    return msg if isinstance(msg, dict) else None


def _values(m) -> list[float]:
    if not isinstance(m, dict):
        return []
    out = []
    for v in m.values():
        if isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v):
            out.append(float(v))
    return out


class TriggerDetector:
    """Fires :class:`Trigger` on the samples listed in the module doc; ``kinds`` selects which."""

    def __init__(self, d_min_px: float | None = None, kinds: tuple[str, ...] = TRIGGER_KINDS):
        self.d_min_px = d_min_px
        self.kinds = tuple(kinds)
        self._violating: dict[str, bool] = {}

    def check(self, key: str, payload: bytes, log_time_ns: int) -> Trigger | None:
        if key.endswith("/record/trigger"):
            if "key" in self.kinds:
                return Trigger(
                    "record_trigger", key, log_time_ns, bytes(payload[:200]).decode("utf-8", "replace")
                )
            return None
        if key.endswith("/robot/events"):
            if "watchdog" not in self.kinds:
                return None
            msg = _decode(payload)
            if msg is not None and msg.get("event") == "watchdog_trip":
                return Trigger("watchdog_trip", key, log_time_ns, str(msg.get("detail", "")))
            return None
        if "violation" not in self.kinds:
            return None
        if key.endswith("/robot/truth"):
            msg = _decode(payload)
            if msg is None:
                return None
            ds = _values(msg.get("distances"))
            bad = [d for d in ds if (d < self.d_min_px if self.d_min_px is not None else d <= 0.0)]
            detail = f"min distance {min(bad):.2f} px < d_min {self.d_min_px}" if bad else ""
        elif key.endswith("/control/diag"):
            msg = _decode(payload)
            if msg is None:
                return None
            hs = _values(msg.get("h"))
            bad = [h for h in hs if h < 0.0]
            detail = f"min h {min(bad):.2f} px^2 < 0" if bad else ""
        else:
            return None
        was = self._violating.get(key, False)
        self._violating[key] = bool(bad)
        if bad and not was:
            return Trigger("occlusion_violation", key, log_time_ns, detail)
        return None
