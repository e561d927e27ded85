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

from common.recording.format import BagMessage, scenario_metadata, stamp_of, versions
from common.recording.reader import BagReader
from common.recording.writer import BagWriter

__all__ = ["BagMessage", "BagReader", "BagWriter", "scenario_metadata", "stamp_of", "versions"]
