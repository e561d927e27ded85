"""Sightline bags: MCAP files with one channel per Zenoh key, written and read in-process.

Layout (documented for users in docs/protocol.md, section ``## recording``):

- one *raw* channel per Zenoh key; topic = the key; payload = the sample's bytes exactly as received;
  ``log_time`` = receive time (wall clock) [ns]; ``publish_time`` = the Zenoh sample timestamp if set,
  else the message's own ``stamp_ns`` (msgpack) or the frame's capture time (features), else log_time
  [ns]; ``sequence`` = 1-based receive count of the channel. Message encoding ``msgpack`` for msgpack
  maps, :data:`FEATURES_ENCODING` for the 72-byte feature frames, ``application/octet-stream`` else.
- a *companion* channel ``<key>#attachment`` (encoding :data:`ATTACHMENT_ENCODING`) carrying the Zenoh
  attachment of each sample that had one, written immediately before that sample with the same
  log_time and sequence (replay re-joins them by sequence).
- optional *derived* JSON channels under ``/foxglove/`` (see :mod:`common.recording.foxglove`): views
  for Foxglove, never replayed, never counted.
- metadata records: ``sightline`` (versions, configuration; first record), ``sightline.scenario``
  (the scenario as JSON + TOML text), and at the end ``sightline.counts`` (samples per key) and
  ``sightline.end`` (why and when the recording ended).

Chunks are zstd-compressed and flushed at least every ``flush_interval_s`` (default 0.5 s), so a
writer killed with SIGKILL loses at most that much; :func:`common.recording.bagtool.recover_bag`
rewrites such a file.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import msgpack
from mcap.reader import make_reader
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC
from mcap.writer import CompressionType, Writer

from common.errors import BagError
from common.recording import foxglove
from common.recording.keymatch import key_matches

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
    "'<Q Q' (frame_seq, capture_time_ns) is on the companion channel '<key>#attachment'."
)
ATTACHMENT_SCHEMA_DOC = (
    "The Zenoh attachment bytes of the sample with the same sequence on channel <key> (for feature "
    "frames: 16 bytes '<Q Q' = frame_seq, capture_time_ns)."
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
        if attachment is not None and len(attachment) == 16:
            return int.from_bytes(attachment[8:16], "little")
        return None
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # not msgpack: no stamp of its own
        return None
    stamp = msg.get("stamp_ns") if isinstance(msg, dict) else None
    return int(stamp) if isinstance(stamp, int) and not isinstance(stamp, bool) and stamp >= 0 else None


def _encoding_for(key: str, payload: bytes) -> str:
    if key.endswith(FEATURES_SUFFIX):
        return FEATURES_ENCODING
    try:
        msgpack.unpackb(payload, raw=False, strict_map_key=False)
        return MSGPACK_ENCODING
    except Exception:
        return BINARY_ENCODING


class BagWriter:
    """Writes Zenoh samples to an MCAP file (thread-safe; one instance per file).

    ``write(key, payload, log_time_ns, publish_time_ns=None, attachment=None)`` appends one sample;
    ``maybe_flush()`` closes the chunk in progress if ``flush_interval_s`` has passed; ``close()``
    writes the counts and the summary. Usable as a context manager.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, str] | None = None,
        scenario=None,
        flush_interval_s: float = 0.5,
        chunk_size: int = 1 << 20,
        foxglove_channels: bool = True,
    ):
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self.foxglove_channels = foxglove_channels
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._closed = False
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise BagError(str(self.path), f"cannot create: {exc.strerror}") from None
        self._mcap = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        from common import __version__

        self._mcap.start(profile="", library=f"sightline {__version__} (mcap-python)")
        header = {**versions(), "created_ns": str(time.time_ns())}
        header.update({str(k): str(v) for k, v in (metadata or {}).items()})
        self._mcap.add_metadata(HEADER_METADATA, header)
        if scenario is not None:
            self._mcap.add_metadata(SCENARIO_METADATA, scenario_metadata(scenario))
        self._mcap.flush()
        self._last_flush = time.monotonic()

    # --- channels --------------------------------------------------------------------------------
    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._mcap.register_schema(name=name, encoding=encoding, data=data)
        return self._schemas[name]

    def _channel(self, topic: str, encoding: str, role: str, key: str, schema_id: int = 0) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._mcap.register_channel(
                topic=topic,
                message_encoding=encoding,
                schema_id=schema_id,
                metadata={"zenoh_key": key, "role": role},
            )
            self._channels[topic] = cid
        return cid

    def _raw_channel(self, key: str, payload: bytes) -> int:
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        enc = _encoding_for(key, payload)
        sid = (
            self._schema(FEATURES_ENCODING, DOC_SCHEMA_ENCODING, FEATURES_SCHEMA_DOC.encode())
            if enc == FEATURES_ENCODING
            else 0
        )
        return self._channel(key, enc, ROLE_RAW, key, sid)

    # --- writing ---------------------------------------------------------------------------------
    def write(
        self,
        key: str,
        payload: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        attachment: bytes | None = None,
    ) -> None:
        """Append one sample. ``publish_time_ns`` None -> the message's own stamp (or log time)."""
        payload = bytes(payload)
        if publish_time_ns is None:
            publish_time_ns = stamp_of(key, payload, attachment)
            if publish_time_ns is None:
                publish_time_ns = log_time_ns
        with self._lock:
            if self._closed:
                raise BagError(str(self.path), "write after close")
            cid = self._raw_channel(key, payload)
            seq = self.counts.get(key, 0) + 1
            self.counts[key] = seq
            if attachment is not None:
                sid = self._schema(ATTACHMENT_ENCODING, DOC_SCHEMA_ENCODING, ATTACHMENT_SCHEMA_DOC.encode())
                aid = self._channel(key + ATTACHMENT_SUFFIX, ATTACHMENT_ENCODING, ROLE_ATTACHMENT, key, sid)
                self._mcap.add_message(aid, log_time_ns, bytes(attachment), publish_time_ns, seq & 0xFFFFFFFF)
            self._mcap.add_message(cid, log_time_ns, payload, publish_time_ns, seq & 0xFFFFFFFF)
            if self.foxglove_channels:
                for topic, schema, obj in foxglove.derive(key, payload, attachment, seq):
                    sid = self._schema(topic, "jsonschema", json.dumps(schema).encode())
                    did = self._channel(topic, "json", ROLE_DERIVED, key, sid)
                    self._mcap.add_message(
                        did, log_time_ns, json.dumps(obj).encode(), publish_time_ns, seq & 0xFFFFFFFF
                    )
        self.maybe_flush()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        with self._lock:
            self._mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def maybe_flush(self) -> None:
        """Flush the chunk in progress if ``flush_interval_s`` has passed since the last flush."""
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._mcap.flush()
            self._last_flush = time.monotonic()

    def close(self, end: Mapping[str, str] | None = None) -> dict[str, int]:
        """Write the counts, the end record and the summary; returns the per-key counts."""
        with self._lock:
            if self._closed:
                return dict(self.counts)
            self._mcap.add_metadata(COUNTS_METADATA, {k: str(v) for k, v in sorted(self.counts.items())})
            end_md = {"end_ns": str(time.time_ns()), "total": str(sum(self.counts.values()))}
            end_md.update({str(k): str(v) for k, v in (end or {}).items()})
            self._mcap.add_metadata(END_METADATA, end_md)
            self._mcap.finish()
            self._file.close()
            self._closed = True
        return dict(self.counts)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close({"reason": "exception" if exc[0] else "closed"})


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
        from common.scenario import scenario_from_dict

        return scenario_from_dict(json.loads(md["json"]), source=f"{self.path}#{SCENARIO_METADATA}")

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
