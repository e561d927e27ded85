"""common/recording/bag.py, writer.py, foxglove.py, keymatch.py: what a recording holds, exactly."""

from __future__ import annotations

import json
import threading
import time

import msgpack
import pytest

from common.recording.bag import BagReader, BagWriter
from common.recording.format import FEATURES_ENCODING, MSGPACK_ENCODING
from common.recording.keymatch import key_matches
from common.wire.features import decode_attachment, decode_frame
from tests.common.recording.bag_session import K_CMD, K_FEAT, K_TRUTH, PREFIX


def test_counts_payloads_and_attachments_are_exact(recorded):
    path, sent, counts = recorded
    assert counts == {k: len(v) for k, v in sent.items()}
    assert len(sent[K_TRUTH]) > 500
    with BagReader(path) as r:
        assert r.counts == counts
        assert set(r.keys) == set(sent)
        got: dict[str, list] = {k: [] for k in sent}
        for m in r.messages():
            got[m.key].append((m.payload, m.attachment))
        assert got == sent  # byte-identical payloads and attachments, in order
        enc = {c.topic: c.message_encoding for c in r.channels.values()}
        assert enc[K_FEAT] == FEATURES_ENCODING and enc[K_TRUTH] == MSGPACK_ENCODING
        # publish_time is the sender's stamp, log_time the receive time (increasing, wall clock)
        feats = list(r.messages([f"{PREFIX}/perception/*"]))
        assert [m.publish_time_ns for m in feats] == [decode_attachment(a)[1] for _, a in sent[K_FEAT]]
        logs = [m.log_time_ns for m in r.messages([K_TRUTH])]
        assert all(b >= a for a, b in zip(logs, logs[1:], strict=False))
        assert abs(logs[-1] * 1e-9 - time.time()) < 60
        assert r.metadata["sightline"]["scenario"] == "unit"
        assert "/foxglove/features" in r.channel_message_counts


def test_key_matches():
    assert key_matches("sightline/**", "sightline/fr3/robot/state")
    assert key_matches("sightline/**", "sightline")
    assert key_matches("sightline/*/robot/*", "sightline/fr3/robot/truth")
    assert not key_matches("sightline/*/robot/*", "sightline/fr3/control/cmd")
    assert key_matches("sightline/fr3/robot/st*", "sightline/fr3/robot/state")
    assert not key_matches("sightline/*", "sightline/fr3/robot")


def test_writer_is_thread_safe(tmp_path):
    path = tmp_path / "mt.mcap"
    w = BagWriter(path, flush_interval_s=0.001)
    threads = [
        threading.Thread(
            target=lambda k=k: [
                w.write(f"{PREFIX}/k{k}", msgpack.packb({"v": 1, "i": i}), i) for i in range(300)
            ]
        )
        for k in range(3)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert w.close() == {f"{PREFIX}/k{k}": 300 for k in range(3)}
    with BagReader(path) as r:
        assert r.verify() == 900


def test_foxglove_json_views_beside_the_raw_channels(recorded):
    path, sent, _ = recorded
    with BagReader(path) as r:
        schemas = {
            c.topic: r.schemas[c.schema_id] for c in r.channels.values() if c.topic.startswith("/foxglove/")
        }
        assert set(schemas) == {"/foxglove/features", "/foxglove/cmd", "/foxglove/distances"}
        assert all(
            s.encoding == "jsonschema" and json.loads(s.data)["type"] == "object" for s in schemas.values()
        )
        feats = [obj for _, obj in r.derived("/foxglove/features")]
        cmds = [obj for _, obj in r.derived("/foxglove/cmd")]
        dists = [obj for _, obj in r.derived("/foxglove/distances")]
    assert len(feats) == len(sent[K_FEAT]) and len(cmds) == len(sent[K_CMD])
    assert len(dists) == (len(sent[K_TRUTH]) + 4) // 5  # 100 Hz view of the 500 Hz truth
    for obj, (payload, att) in zip(feats, sent[K_FEAT], strict=True):
        recs = decode_frame(payload)
        assert obj["frame_seq"] == decode_attachment(att)[0]
        assert [t["id"] for t in obj["tags"]] == [rec.tag_id for rec in recs]
        for t, rec in zip(obj["tags"], recs, strict=True):
            assert [x for c in t["corners"] for x in (c["u"], c["v"])] == pytest.approx(
                [x for c in rec.corners for x in c]
            )
    assert [c["vx"] for c in cmds] == pytest.approx([msgpack.unpackb(p)["twist"][0] for p, _ in sent[K_CMD]])
    assert dists[1]["distances"]["1"] == pytest.approx(msgpack.unpackb(sent[K_TRUTH][5][0])["distances"]["1"])
