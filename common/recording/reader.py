"""BagReader: a finished Sightline bag -> recorded samples, metadata and the scenario (layout in
:mod:`common.recording.bag`). Not thread-safe: one reader per thread."""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import msgpack
from mcap.reader import make_reader
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC

from common.errors import BagError
from common.recording.format import (
    ATTACHMENT_SUFFIX,
    COUNTS_METADATA,
    HEADER_METADATA,
    ROLE_ATTACHMENT,
    ROLE_RAW,
    SCENARIO_METADATA,
    BagMessage,
)
from common.recording.keymatch import key_matches


class BagReader:
    """Reads a finished Sightline bag. Raises :class:`BagError` (naming the file and the problem)
    for a missing, foreign, truncated/unfinished or corrupt file."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        p = str(self.path)
        if not self.path.is_file():
            raise BagError(p, "no such file")
        with open(self.path, "rb") as f:
            head = f.read(8)
        if head != MCAP_MAGIC:
            raise BagError(p, f"not an MCAP file (bad magic {head[:8]!r})")
        self._file = open(self.path, "rb")  # noqa: SIM115 - closed by close()/__del__
        self._reader = make_reader(self._file, validate_crcs=True)
        try:
            self._summary = self._reader.get_summary()
            self.header = self._reader.get_header()
        except Exception as exc:
            self.close()
            raise BagError(
                p,
                f"truncated or unfinished MCAP (no valid footer/summary: {type(exc).__name__} {exc}); "
                f"rewrite it with `sightline bag recover {p}`",
            ) from None
        if self._summary is None:
            self.close()
            raise BagError(p, f"MCAP without a summary section; rewrite it with `sightline bag recover {p}`")
        try:
            self.metadata: dict[str, dict[str, str]] = {
                m.name: dict(m.metadata) for m in self._reader.iter_metadata()
            }
        except Exception as exc:
            self.close()
            raise BagError(p, f"corrupt metadata section ({type(exc).__name__}: {exc})") from None
        if HEADER_METADATA not in self.metadata:
            self.close()
            raise BagError(
                p,
                f"not a Sightline bag (no '{HEADER_METADATA}' metadata; written by {self.header.library!r})",
            )
        self.channels = dict(self._summary.channels)  # id -> mcap Channel
        self.schemas = dict(self._summary.schemas)
        stats = self._summary.statistics
        self.start_ns = int(stats.message_start_time) if stats else 0
        self.end_ns = int(stats.message_end_time) if stats else 0
        self.channel_message_counts = {
            self.channels[cid].topic: int(n)
            for cid, n in (stats.channel_message_counts.items() if stats else ())
        }

    # --- description -----------------------------------------------------------------------------
    @property
    def info(self) -> dict[str, str]:
        return self.metadata[HEADER_METADATA]

    @property
    def keys(self) -> list[str]:
        """The recorded Zenoh keys (raw channels)."""
        return sorted(c.topic for c in self.channels.values() if c.metadata.get("role", ROLE_RAW) == ROLE_RAW)

    @property
    def counts(self) -> dict[str, int]:
        """Samples per key as counted by the recorder (falls back to the MCAP statistics)."""
        md = self.metadata.get(COUNTS_METADATA)
        if md:
            return {k: int(v) for k, v in md.items()}
        return {k: self.channel_message_counts.get(k, 0) for k in self.keys}

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9

    def scenario(self):
        """The recorded Scenario, or None if the bag has no ``sightline.scenario`` record."""
        md = self.metadata.get(SCENARIO_METADATA)
        if not md or "json" not in md:
            return None
        from common.scenario import drop_retired_keys, scenario_from_dict

        data = drop_retired_keys(json.loads(md["json"]))  # recorded by an older version
        return scenario_from_dict(data, source=f"{self.path}#{SCENARIO_METADATA}")

    def key_for(self, suffix: str) -> str | None:
        """The recorded key ending with ``suffix`` (e.g. ``/control/cmd``), or None."""
        hits = [k for k in self.keys if k.endswith(suffix)]
        return hits[0] if hits else None

    # --- messages --------------------------------------------------------------------------------
    def messages(
        self,
        keys: Sequence[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[BagMessage]:
        """Raw samples in recorded (file) order, attachments re-joined. ``keys``: key expressions
        (``*`` one chunk, ``**`` any number) or None for all; times are log times [ns], end exclusive."""
        raw = [k for k in self.keys if keys is None or any(key_matches(g, k) for g in keys)]
        if not raw:
            return
        topics = raw + [k + ATTACHMENT_SUFFIX for k in raw]
        pending: dict[str, tuple[int, bytes]] = {}
        it = self._reader.iter_messages(
            topics=topics, log_time_order=False, starting_at=start_ns, ending_before=end_ns
        )
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except Exception as exc:
                raise BagError(str(self.path), f"corrupt chunk ({type(exc).__name__}: {exc})") from None
            _, channel, msg = item
            role = channel.metadata.get("role", ROLE_RAW)
            key = channel.metadata.get("zenoh_key", channel.topic)
            if role == ROLE_ATTACHMENT:
                pending[key] = (msg.sequence, bytes(msg.data))
                continue
            att = pending.pop(key, None)
            yield BagMessage(
                key,
                bytes(msg.data),
                int(msg.log_time),
                int(msg.publish_time),
                int(msg.sequence),
                channel.message_encoding,
                att[1] if att is not None and att[0] == msg.sequence else None,
            )

    def decoded(self, suffix: str) -> list[tuple[BagMessage, dict]]:
        """(message, decoded msgpack map) of the key ending with ``suffix``; undecodable ones skipped."""
        key = self.key_for(suffix)
        if key is None:
            return []
        out = []
        for m in self.messages([key]):
            try:
                obj = msgpack.unpackb(m.payload, raw=False, strict_map_key=False)
            except Exception:  # a corrupt sample is reported by count, not fatal for a report
                continue
            if isinstance(obj, dict):
                out.append((m, obj))
        return out

    def derived(self, topic: str) -> Iterator[tuple[int, dict]]:
        """(log_time_ns, JSON object) of a derived Foxglove channel (e.g. ``/foxglove/cmd``)."""
        names = {c.topic for c in self.channels.values()}
        if topic not in names:
            return
        try:
            for _s, _c, msg in self._reader.iter_messages(topics=[topic], log_time_order=False):
                yield int(msg.log_time), json.loads(msg.data)
        except (ValueError, OSError, KeyError) as exc:
            raise BagError(str(self.path), f"corrupt chunk ({type(exc).__name__}: {exc})") from None

    def verify(self) -> int:
        """Read every chunk (CRC-checked); returns the message count. Raises BagError if corrupt."""
        n = 0
        it = self._reader.iter_messages(log_time_order=False)
        while True:
            try:
                next(it)
            except StopIteration:
                return n
            except Exception as exc:
                raise BagError(str(self.path), f"corrupt chunk ({type(exc).__name__}: {exc})") from None
            n += 1

    def close(self) -> None:
        f = getattr(self, "_file", None)
        if f is not None:
            f.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
