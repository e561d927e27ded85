"""``sightline bag diff A B``: did a change alter what is on these keys? Counts and largest differences.

For every raw key of either bag (or those matching ``--keys``): the sample counts, and the i-th sample
of A is compared with the i-th of B (samples pair by order on their key). Comparable values:

- msgpack maps: every leaf, by dotted path (``twist[0]``, ``h.1``, ``counters.frames``); numbers give
  a largest absolute difference |a - b| per path, anything else (strings, flags, None) must be equal;
- feature frames: every record field by tag id (``tag0.corners[3]``, ``tag2.position[2]``,
  ``tag0.capture_time_ns``) plus the attachment (``attachment.frame_seq``, ...);
- anything else: the bytes.

The bags are equal (exit 0) when every count matches, every numeric difference is <= ``tolerance``
(absolute, in the field's unit) and nothing else differs; else exit 1. Fields that no algorithm
produces (``session``: random per start; solve and detection times; wall clock send times) are
ignored by default (:data:`DEFAULT_IGNORED`, matched against the path and its last component);
``--ignore GLOB`` adds paths (``[`` is literal: ``twist[1]``, ``twist[*]``, ``tag*.capture_time_ns``).
"""

from __future__ import annotations

import fnmatch
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import msgpack

from common.recording.bag import BagMessage, BagReader
from common.recording.format import FEATURES_SUFFIX, MSGPACK_ENCODING
from common.recording.keymatch import key_matches
from common.wire.features import RECORD, RECORD_SIZE, attachment_fields

DEFAULT_IGNORED = (
    "session",
    "mpc_ms",
    "cbf_ms",
    "wall_ns",
    "detect_ms_median",
    "render_ms_median",
)
_RECORD_FIELDS = (
    ("capture_time_ns", 1, 2),
    ("corners", 2, 10),
    ("position", 10, 13),
    ("quaternion", 13, 17),
)


def leaves(m: BagMessage) -> Iterator[tuple[str, object]]:
    """(path, value) of every comparable value of a sample (see the module doc)."""
    if m.key.endswith(FEATURES_SUFFIX) and len(m.payload) % RECORD_SIZE == 0:
        for rec in RECORD.iter_unpack(m.payload):
            tag = f"tag{rec[0]}"
            for name, lo, hi in _RECORD_FIELDS:
                if hi - lo == 1:
                    yield f"{tag}.{name}", rec[lo]
                else:
                    for j, v in enumerate(rec[lo:hi]):
                        yield f"{tag}.{name}[{j}]", v
        fields = attachment_fields(m.attachment) if m.attachment is not None else None
        if fields is not None:
            seq, cap, published = fields
            yield "attachment.frame_seq", seq
            yield "attachment.capture_time_ns", cap
            if published is not None:
                yield "attachment.published_ns", published
        return
    if m.encoding == MSGPACK_ENCODING:
        try:
            obj = msgpack.unpackb(m.payload, raw=False, strict_map_key=False)
        except Exception:  # corrupt sample: compare its bytes
            obj = None
        else:
            yield from _walk(obj, "")
            return
    yield "<bytes>", m.payload


def _walk(obj, path: str) -> Iterator[tuple[str, object]]:
    if isinstance(obj, dict):
        for k in sorted(obj, key=str):
            yield from _walk(obj[k], f"{path}.{k}" if path else str(k))
    elif isinstance(obj, (list, tuple)) and obj and all(isinstance(v, (int, float, list, dict)) for v in obj):
        for i, v in enumerate(obj):
            yield from _walk(v, f"{path}[{i}]")
    else:  # leaves, and lists of strings (flags) compared whole
        yield path, obj


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclass
class KeyDiff:
    key: str
    count_a: int = 0
    count_b: int = 0
    max_abs: dict[str, float] = field(default_factory=dict)  # path -> largest |a - b|
    mismatches: dict[str, int] = field(default_factory=dict)  # path -> samples with unequal non-numbers
    first_mismatch: dict[str, tuple[int, object, object]] = field(default_factory=dict)  # (index, a, b)

    def differs(self, tolerance: float) -> bool:
        return (
            self.count_a != self.count_b
            or bool(self.mismatches)
            or any(not (d <= tolerance) for d in self.max_abs.values())
        )

    def as_dict(self, tolerance: float) -> dict:
        return {
            "key": self.key,
            "count_a": self.count_a,
            "count_b": self.count_b,
            "differs": self.differs(tolerance),
            "max_abs_diff": {k: (None if math.isnan(v) else v) for k, v in sorted(self.max_abs.items())},
            "mismatches": dict(sorted(self.mismatches.items())),
            "first_mismatch": {
                k: {"index": i, "a": repr(a), "b": repr(b)}
                for k, (i, a, b) in sorted(self.first_mismatch.items())
            },
        }


@dataclass(frozen=True)
class BagDiff:
    a: str
    b: str
    tolerance: float
    ignored: tuple[str, ...]
    keys: tuple[KeyDiff, ...]

    @property
    def equal(self) -> bool:
        return not any(k.differs(self.tolerance) for k in self.keys)

    def as_dict(self) -> dict:
        return {
            "a": self.a,
            "b": self.b,
            "tolerance": self.tolerance,
            "ignored": list(self.ignored),
            "equal": self.equal,
            "keys": [k.as_dict(self.tolerance) for k in self.keys],
        }


def _compare(kd: KeyDiff, i: int, ma: BagMessage, mb: BagMessage, ignored: Sequence[str]) -> None:
    la, lb = dict(leaves(ma)), dict(leaves(mb))
    for path in la.keys() | lb.keys():
        if _ignored(path, ignored):
            continue
        va, vb = la.get(path, _MISSING), lb.get(path, _MISSING)
        if _is_number(va) and _is_number(vb):
            fa, fb = float(va), float(vb)
            if math.isnan(fa) and math.isnan(fb):
                d = 0.0
            elif fa == fb:  # also equal infinities
                d = 0.0
            else:
                d = abs(fa - fb)  # NaN vs a number -> NaN: never within tolerance
            old = kd.max_abs.get(path, 0.0)
            if not math.isnan(old) and (math.isnan(d) or d > old):
                kd.max_abs[path] = d
            else:
                kd.max_abs[path] = old
        elif va != vb:
            kd.mismatches[path] = kd.mismatches.get(path, 0) + 1
            kd.first_mismatch.setdefault(path, (i, va, vb))


def _ignored(path: str, globs: Sequence[str]) -> bool:
    """``path`` or its last component (``counters.mpc_ms`` -> ``mpc_ms``) matches a glob; ``[`` is
    literal (``twist[1]``, ``twist[*]``)."""
    leaf = path.rsplit(".", 1)[-1]
    for g in globs:
        pat = g.replace("[", "[[]")
        if fnmatch.fnmatchcase(path, pat) or fnmatch.fnmatchcase(leaf, pat):
            return True
    return False


class _Missing:
    def __repr__(self) -> str:
        return "<absent>"


_MISSING = _Missing()


def diff_bags(
    path_a,
    path_b,
    keys: Sequence[str] | None = None,
    tolerance: float = 0.0,
    ignore: Sequence[str] = (),
    default_ignored: bool = True,
) -> BagDiff:
    """Compare two bags (see the module doc). Raises BagError for unreadable files."""
    ignored = tuple(DEFAULT_IGNORED if default_ignored else ()) + tuple(ignore)
    with BagReader(path_a) as ra, BagReader(path_b) as rb:
        names = sorted(
            k for k in set(ra.keys) | set(rb.keys) if keys is None or any(key_matches(g, k) for g in keys)
        )
        out = []
        for key in names:
            kd = KeyDiff(key)
            ia = ra.messages([key]) if key in ra.keys else iter(())
            ib = rb.messages([key]) if key in rb.keys else iter(())
            i = 0
            while True:
                ma, mb = next(ia, None), next(ib, None)
                kd.count_a += ma is not None
                kd.count_b += mb is not None
                if ma is None and mb is None:
                    break
                if ma is not None and mb is not None:
                    _compare(kd, i, ma, mb, ignored)
                i += 1
            out.append(kd)
    return BagDiff(str(path_a), str(path_b), float(tolerance), ignored, tuple(out))


def format_diff(d: BagDiff, verbose: bool = False) -> str:
    """Human-readable report: one line per key, then its differing fields (all fields if verbose)."""
    lines = [f"A: {d.a}", f"B: {d.b}", f"tolerance {d.tolerance:g}; ignored: {', '.join(d.ignored) or '-'}"]
    for k in d.keys:
        status = "DIFFERS" if k.differs(d.tolerance) else "same"
        lines.append(f"{status:8s} {k.key}: {k.count_a} vs {k.count_b} samples")
        for path, v in sorted(k.max_abs.items()):
            if verbose or not (v <= d.tolerance):
                lines.append(f"           max |a-b| {v:.6g}  {path}")
        absent: dict[tuple[str, str], int] = {}  # (prefix, side) -> samples: a tag seen in one bag only
        for path, n in sorted(k.mismatches.items()):
            i, a, b = k.first_mismatch[path]
            if a is _MISSING or b is _MISSING:
                side = "B only" if a is _MISSING else "A only"
                prefix = path.split(".", 1)[0]
                absent[(prefix, side)] = max(absent.get((prefix, side), 0), n)
                continue
            lines.append(f"           {n} unequal  {path} (first at #{i}: {a!r} vs {b!r})")
        for (prefix, side), n in sorted(absent.items()):
            lines.append(f"           {n} samples with {prefix}* in {side}")
    lines.append("bags are equal" if d.equal else "bags differ")
    return "\n".join(lines)
