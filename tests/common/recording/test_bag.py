"""Recording, replay, recovery and bad files, over real Zenoh sessions on loopback.

Timing tolerance of replay at rate 1 (stated, asserted): the median error of the inter-sample intervals
is below TIMING_TOL_INTERVAL_S (2 ms) and 75 % of the intervals are reproduced within it; after removing
the constant transport latency, the median error of a sample's arrival time relative to its recorded
receive time is below TIMING_TOL_OFFSET_S (20 ms; a 2 % rate error would already exceed it over the 1.2 s
recording). No bound on the tail: this 2-core machine is shared with other jobs, and a replayer or
receiver descheduled for 40-80 ms delays every sample of that stretch (measured, idle to loaded:
interval error median 0.03-0.07 ms; arrival error median 0.05-5 ms, p95 4-50 ms, max 25-85 ms).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.writer import Writer

from common.app import cli
from common.errors import BagError
from common.recording.bag import BagReader, BagWriter
from common.recording.bagtool import recover_bag
from common.recording.format import FEATURES_ENCODING, MSGPACK_ENCODING
from common.recording.keymatch import key_matches
from common.recording.record import Recorder
from common.recording.replay import Replayer
from common.wire.features import TagRecord, decode_attachment, decode_frame, encode_attachment, encode_frame
from common.wire.session import build_config, free_tcp_port

TIMING_TOL_INTERVAL_S = 0.002
TIMING_TOL_OFFSET_S = 0.020
ROOT = Path(__file__).resolve().parents[3]
PREFIX = "sightline/test"
K_TRUTH, K_FEAT, K_CMD, K_BIN = (
    f"{PREFIX}/robot/truth",
    f"{PREFIX}/perception/features",
    f"{PREFIX}/control/cmd",
    f"{PREFIX}/raw/blob",
)


def _open(listen: list[str] = (), connect: list[str] = ()):
    return zenoh.open(build_config("peer", connect=connect, listen=listen))


def _wait_matching(pubs, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(p.matching_status.matching for p in pubs):
            return
        time.sleep(0.01)
    raise AssertionError("publishers never matched the subscriber")


def _frame(i: int) -> tuple[bytes, bytes]:
    cap = 1_000_000_000 + i * 33_333_333
    recs = (
        []
        if i % 7 == 3
        else [
            TagRecord.from_arrays(
                0, cap, [[100 + i, 200], [150, 200], [150, 250], [100, 250]], [0, 0, 1], [0, 0, 0, 1]
            )
        ]
    )
    return encode_frame(recs), encode_attachment(i, cap)


def _publish(session, seconds: float) -> dict[str, list]:
    """Publish truth 500 Hz, features + cmd 30 Hz, a binary blob 10 Hz for ``seconds``; returns what was sent."""
    pubs = {k: session.declare_publisher(k) for k in (K_TRUTH, K_FEAT, K_CMD, K_BIN)}
    _wait_matching(pubs.values())
    sent: dict[str, list] = {k: [] for k in pubs}
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < seconds:
        stamp = 1_000_000_000 + i * 2_000_000
        p = msgpack.packb({"v": 1, "t": i * 0.002, "stamp_ns": stamp, "distances": {"1": 40.0 - i * 0.01}})
        pubs[K_TRUTH].put(p)
        sent[K_TRUTH].append((p, None))
        if i % 17 == 0:
            j = len(sent[K_FEAT])
            payload, att = _frame(j)
            pubs[K_FEAT].put(payload, attachment=att)
            sent[K_FEAT].append((payload, att))
            c = msgpack.packb(
                {"v": 1, "seq": j, "stamp_ns": stamp, "frame_stamp_ns": stamp, "twist": [0.01 * j] * 6}
            )
            pubs[K_CMD].put(c)
            sent[K_CMD].append((c, None))
        if i % 50 == 0:
            b = bytes([0xC1, i % 256]) * 5  # 0xC1 is never valid msgpack
            pubs[K_BIN].put(b)
            sent[K_BIN].append((b, None))
        i += 1
        time.sleep(max(0.0, i * 0.002 - (time.monotonic() - t0)))
    for p in pubs.values():
        p.undeclare()
    return sent


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A bag recorded in-process from a second Zenoh session: (path, what was sent)."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    rec_s = _open(listen=[ep])
    pub_s = _open(connect=[ep])
    try:
        rec = Recorder(
            rec_s, BagWriter(path, {"scenario": "unit"}), [f"{PREFIX}/**"], f"{PREFIX}/alive/recorder"
        ).start()
        sent = _publish(pub_s, 1.2)
        time.sleep(0.3)
        counts = rec.stop()
    finally:
        pub_s.close()
        rec_s.close()
    return path, sent, counts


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


def _receive(session, key_expr, out: list):
    return session.declare_subscriber(
        key_expr,
        lambda s: out.append(
            (
                time.monotonic(),
                str(s.key_expr),
                s.payload.to_bytes(),
                None if s.attachment is None else s.attachment.to_bytes(),
            )
        ),
    )


@pytest.mark.parametrize("rate", [1.0, 0.0])
def test_replay_reproduces_samples_and_timing(recorded, rate):
    path, sent, _ = recorded
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    sub_s = _open(listen=[ep])
    rp_s = _open(connect=[ep])
    got: list = []
    try:
        sub = _receive(sub_s, f"{PREFIX}/**", got)
        with BagReader(path) as r:
            rp = Replayer(rp_s, r, rate=rate, retime=False, timeline="log")
            assert rp.wait_for_subscribers(5.0)
            time.sleep(0.2)
            stats = rp.run()
            time.sleep(0.3)
            rp.close()
            recorded_msgs = list(r.messages())
        sub.undeclare()
    finally:
        rp_s.close()
        sub_s.close()
    assert stats.published == {k: len(v) for k, v in sent.items()}
    assert len(got) == len(recorded_msgs)
    assert [(k, p, a) for _, k, p, a in got] == [(m.key, m.payload, m.attachment) for m in recorded_msgs]
    if rate == 1.0:
        rec_t = np.array([m.log_time_ns for m in recorded_msgs]) * 1e-9
        rx_t = np.array([t for t, *_ in got])
        err = (rx_t - rx_t[0]) - (rec_t - rec_t[0])
        err = np.abs(err - np.median(err))  # the constant transport latency is not a timing error
        interval_err = np.abs(np.diff(rx_t) - np.diff(rec_t))
        print(
            f"replay timing: |err| median {np.median(err) * 1e3:.3f} ms, p95 {np.percentile(err, 95) * 1e3:.2f} ms, p99 {np.percentile(err, 99) * 1e3:.2f} ms, "
            f"max {np.max(err) * 1e3:.2f} ms; median interval err {np.median(interval_err) * 1e3:.3f} ms; "
            f"replayer max lateness {stats.max_late_s * 1e3:.2f} ms"
        )
        assert np.median(interval_err) < TIMING_TOL_INTERVAL_S
        assert np.median(err) < TIMING_TOL_OFFSET_S
        assert np.mean(interval_err < TIMING_TOL_INTERVAL_S) >= 0.75


def test_replay_window_and_key_filter(recorded):
    path, sent, _ = recorded
    with BagReader(path) as r:
        all_truth = [m for m in r.messages([K_TRUTH])]
        win = list(r.messages([f"{PREFIX}/robot/*"], r.start_ns + 200_000_000, r.start_ns + 500_000_000))
    assert 0 < len(win) < len(all_truth)
    assert all(m.key == K_TRUTH for m in win)
    assert abs(len(win) - 150) < 40  # 0.3 s of 500 Hz


def _spawn_recorder(out: Path, ep: str, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "common.app.cli",
            "record",
            "-o",
            str(out),
            "--keys",
            f"{PREFIX}/**",
            "-m",
            "peer",
            "-l",
            ep,
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
    )
    line = proc.stdout.readline()
    assert line.startswith("recording"), line + proc.stderr.read()
    return proc


def _publish_seq(ep: str, seconds: float, hz: float = 100.0) -> list[float]:
    """Publish payload = index at ``hz`` to the recorder at ``ep``; returns the send times (monotonic)."""
    s = _open(connect=[ep])
    try:
        pub = s.declare_publisher(K_TRUTH)
        _wait_matching([pub])
        times = []
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < seconds:
            pub.put(msgpack.packb({"v": 1, "i": i}))
            times.append(time.monotonic())
            i += 1
            time.sleep(max(0.0, i / hz - (time.monotonic() - t0)))
        return times
    finally:
        s.close()


def test_sigkilled_recorder_is_recovered_but_the_last_second(tmp_path):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path / "killed.mcap"
    proc = _spawn_recorder(out, ep, "--flush-interval", "0.5")
    try:
        times = _publish_seq(ep, 2.5)
        time.sleep(0.05)
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
    finally:
        if proc.poll() is None:
            proc.kill()
    with pytest.raises(BagError) as ei:
        BagReader(out)
    assert str(out) in str(ei.value) and "recover" in str(ei.value)
    res = recover_bag(out, tmp_path / "fixed.mcap")
    with BagReader(tmp_path / "fixed.mcap") as r:
        idx = [msgpack.unpackb(m.payload)["i"] for m in r.messages([K_TRUTH])]
        assert r.counts[K_TRUTH] == len(idx) == res.counts[K_TRUTH]
    assert idx == list(range(len(idx)))  # a gap-free prefix
    lost = times[len(idx) :]
    print(
        f"recovered {len(idx)}/{len(times)} samples ({len(idx) / len(times):.1%}); lost the last {t_kill - times[len(idx)] if lost else 0:.2f} s"
    )
    assert len(idx) >= 0.5 * len(times)
    assert not lost or t_kill - lost[0] <= 1.1  # only samples of the last ~second before the kill are lost


def test_sigterm_finishes_the_file_with_counts(tmp_path):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path / "term.mcap"
    proc = (
        _spawn_recorder(out, ep, "--scenario", "three-static")
        if _has_scenario("three-static")
        else _spawn_recorder(out, ep)
    )
    try:
        times = _publish_seq(ep, 0.5)
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    with BagReader(out) as r:
        assert r.counts == {K_TRUTH: len(times)}
        assert r.metadata["sightline.end"]["reason"] == "SIGTERM"
        if _has_scenario("three-static"):
            assert r.scenario().name == "three-static"
    assert f"{len(times)}" in stdout


def _has_scenario(name: str) -> bool:
    from common.scenario import list_scenarios

    return name in list_scenarios()


def _finished_bag(path: Path) -> Path:
    with BagWriter(path, {"scenario": "unit"}, flush_interval_s=0.0) as w:
        for i in range(400):
            w.write(K_TRUTH, msgpack.packb({"v": 1, "i": i, "pad": os.urandom(64)}), 10_000 + i)
    return path


@pytest.mark.parametrize("kind", ["truncated", "corrupt", "foreign", "not_mcap", "missing"])
def test_bad_files_get_a_clear_error(tmp_path, kind, capsys):
    path = tmp_path / f"{kind}.mcap"
    if kind == "truncated":
        data = _finished_bag(tmp_path / "ok.mcap").read_bytes()
        path.write_bytes(data[: len(data) // 2])
        expect = "truncated or unfinished"
    elif kind == "corrupt":
        ok = _finished_bag(tmp_path / "ok.mcap")
        with open(ok, "rb") as f:
            chunks = make_reader(f).get_summary().chunk_indexes
        ci = chunks[len(chunks) // 2]
        end = ci.chunk_start_offset + ci.chunk_length
        data = bytearray(ok.read_bytes())
        data[end - 16 : end] = bytes(16)  # the tail of a chunk's zstd data (CRC-checked when read)
        path.write_bytes(bytes(data))
        expect = "corrupt"
    elif kind == "foreign":
        with open(path, "wb") as f:
            w = Writer(f)
            w.start(profile="ros2", library="someone else")
            cid = w.register_channel("/chatter", "json", 0)
            w.add_message(cid, 1, b"{}", 1)
            w.finish()
        expect = "not a Sightline bag"
    elif kind == "not_mcap":
        path.write_text("hello, I am a text file\n")
        expect = "not an MCAP file"
    else:
        expect = "no such file"
    with pytest.raises(BagError) as ei:
        with BagReader(path) as r:
            r.verify()
    msg = str(ei.value)
    assert str(path) in msg and expect in msg, msg
    assert cli.main(["bag", "info", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and expect in err


def test_recover_cli_on_truncated_file(tmp_path, capsys):
    data = _finished_bag(tmp_path / "ok.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.4)])
    assert cli.main(["bag", "recover", str(cut), "-o", str(tmp_path / "back.mcap")]) == 0
    with BagReader(tmp_path / "back.mcap") as r:
        idx = [msgpack.unpackb(m.payload)["i"] for m in r.messages()]
        assert r.metadata["sightline"]["scenario"] == "unit"
    assert idx == list(range(len(idx))) and 50 < len(idx) < 400
    assert cli.main(["bag", "info", str(tmp_path / "back.mcap")]) == 0
    assert "sightline.recovery" in capsys.readouterr().out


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


def test_replay_cli_and_loop(recorded, capsys):
    path, sent, _ = recorded
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    sub_s = _open(listen=[ep])
    got: list = []
    try:
        sub = _receive(sub_s, K_CMD, got)
        args = [
            "replay",
            str(path),
            "--rate",
            "0",
            "--keys",
            K_CMD,
            "-m",
            "peer",
            "-e",
            ep,
            "--wait-subscribers",
            "5",
            "--keep-stamps",
            "--timeline",
            "log",
        ]
        assert cli.main(args) == 0
        assert [p for _, _, p, _ in got] == [p for p, _ in sent[K_CMD]]
        assert f"replayed {len(sent[K_CMD])} samples on 1 keys" in capsys.readouterr().out
        got.clear()
        rp_s = _open(connect=[ep])
        with BagReader(path) as r:
            rp = Replayer(
                rp_s, r, rate=0, duration_s=0.25, keys=[K_CMD], loop=True, retime=False, timeline="log"
            )
            assert rp.wait_for_subscribers(5.0)
            per_pass = len(list(r.messages([K_CMD], r.start_ns, r.start_ns + 250_000_000)))
            stop = threading.Event()
            th = threading.Thread(target=rp.run, args=(stop,))  # the reader is the thread's alone now
            th.start()
            deadline = time.monotonic() + 5
            while len(got) < 3 * per_pass and time.monotonic() < deadline:
                time.sleep(0.01)
            stop.set()
            th.join(5)
            rp.close()
        rp_s.close()
        sub.undeclare()
    finally:
        sub_s.close()
    assert per_pass > 0 and rp.stats.passes >= 2 and len(got) >= 3 * per_pass
    assert [p for _, _, p, _ in got[: 2 * per_pass]] == [p for p, _ in sent[K_CMD][:per_pass]] * 2
