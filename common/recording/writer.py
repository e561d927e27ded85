"""BagWriter: Zenoh samples -> an MCAP file (layout in :mod:`common.recording.bag`)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Mapping
from pathlib import Path

from mcap.writer import CompressionType, Writer

from common.errors import BagError
from common.recording import foxglove
from common.recording.format import (
    ATTACHMENT_ENCODING,
    ATTACHMENT_SCHEMA_DOC,
    ATTACHMENT_SUFFIX,
    COUNTS_METADATA,
    DOC_SCHEMA_ENCODING,
    END_METADATA,
    FEATURES_ENCODING,
    FEATURES_SCHEMA_DOC,
    HEADER_METADATA,
    ROLE_ATTACHMENT,
    ROLE_DERIVED,
    ROLE_RAW,
    SCENARIO_METADATA,
    encoding_for,
    scenario_metadata,
    stamp_of,
    versions,
)
from common.recording.foxglove_image import ImageViews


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
        control = getattr(scenario, "control", None)
        self._image_views = ImageViews(control.d_min_px if control is not None else 20.0)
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
        enc = encoding_for(key, payload)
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
                views = foxglove.derive(key, payload, attachment, seq) + self._image_views.derive(
                    key, payload, attachment
                )
                for topic, schema, obj in views:
                    # the schema's title is its name: the topic for ours, foxglove.* for the image views
                    sid = self._schema(schema.get("title", topic), "jsonschema", json.dumps(schema).encode())
                    did = self._channel(topic, "json", ROLE_DERIVED, key, sid)
                    self._mcap.add_message(
                        did, log_time_ns, json.dumps(obj).encode(), publish_time_ns, seq & 0xFFFFFFFF
                    )
        self.maybe_flush()

    @property
    def bytes_written(self) -> int:
        """Bytes in the file so far (flushed chunks; the chunk in progress is not counted) [B]."""
        with self._lock:
            return self._file.tell() if not self._closed else self.path.stat().st_size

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
