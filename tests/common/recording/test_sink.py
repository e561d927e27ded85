"""Split recordings and the black-box recorder (common/recording/sink.py, triggers.py) over real Zenoh:
every sample read back is accounted for, per key, in order, with its attachment."""

from __future__ import annotations

import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from common.app.launch import RunOptions, run_loop
from common.recording.bag import BagReader
from common.recording.record import Recorder
from common.recording.sink import SNAPSHOT_METADATA, SnapshotSink, SplitWriter
from common.recording.triggers import TriggerDetector
from common.wire.features import encode_attachment
from common.wire.session import build_config, free_tcp_port

PREFIX = "sightline/sink"
K_TRUTH, K_FEAT, K_EVENTS, K_TRIG = (
    f"{PREFIX}/robot/truth",
    f"{PREFIX}/perception/features",
    f"{PREFIX}/robot/events",
    f"{PREFIX}/record/trigger",
)


def _record(sink, script, seconds: float) -> tuple[dict[str, list], dict[str, int]]:
    """Publish truth at 500 Hz and an empty feature frame (with attachment) every 15th step for
    ``seconds`` into a Recorder writing to ``sink``; ``script(i, pubs)`` may publish more at step i.
    Returns (what was sent per key, the recorder's counts)."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    rec_s = zenoh.open(build_config("peer", listen=[ep]))
    pub_s = zenoh.open(build_config("peer", connect=[ep]))
    sent: dict[str, list] = {K_TRUTH: [], K_FEAT: [], K_EVENTS: [], K_TRIG: []}
    try:
        rec = Recorder(rec_s, sink, [f"{PREFIX}/**"]).start()
        pubs = {k: pub_s.declare_publisher(k) for k in sent}
        deadline = time.monotonic() + 5
        while not all(p.matching_status.matching for p in pubs.values()) and time.monotonic() < deadline:
            time.sleep(0.01)

        def put(key, payload, att=None):
            pubs[key].put(payload, attachment=att) if att else pubs[key].put(payload)
            sent[key].append((payload, att))

        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < seconds:
            put(K_TRUTH, msgpack.packb({"v": 1, "i": i, "stamp_ns": i * 2_000_000, "distances": {"1": 50.0}}))
            if i % 15 == 0:
                put(K_FEAT, b"", encode_attachment(i // 15, i * 2_000_000))
            script(i, put)
            i += 1
            time.sleep(max(0.0, i * 0.002 - (time.monotonic() - t0)))
        time.sleep(0.3)
        counts = rec.stop()
    finally:
        pub_s.close()
        rec_s.close()
    return {k: v for k, v in sent.items() if v}, counts


def _read(path: Path) -> dict[str, list]:
    with BagReader(path) as r:
        out: dict[str, list] = {}
        for m in r.messages():
            out.setdefault(m.key, []).append((m.payload, m.attachment, m.log_time_ns))
        return out


@pytest.mark.parametrize("how", ["duration", "size"])
def test_split_files_are_complete_bags_holding_every_sample(tmp_path, how):
    kw = {"split_duration_s": 0.4} if how == "duration" else {"split_size_mb": 0.01}
    sink = SplitWriter(tmp_path / "run.mcap", {"scenario": "unit", "robot_id": "sink"}, **kw)
    sent, counts = _record(sink, lambda i, put: None, 1.5)
    assert counts == {k: len(v) for k, v in sent.items()}
    assert len(sink.files) >= 3 and [p.name for p in sink.files[:2]] == ["run_000.mcap", "run_001.mcap"]
    joined: dict[str, list] = {}
    for idx, path in enumerate(sink.files):
        with BagReader(path) as r:
            assert r.info["scenario"] == "unit" and r.info["split_index"] == str(idx)
            assert r.counts == {k: len(v) for k, v in _read(path).items()}
        for key, items in _read(path).items():
            joined.setdefault(key, []).extend(items)
            if how == "duration":
                assert items[-1][2] - items[0][2] < 0.4e9
    for key, items in sent.items():  # every sample exactly once, in order, attachments re-joined
        assert [(p, a) for p, a, _ in joined[key]] == items
    if how == "size":
        sizes = [p.stat().st_size for p in sink.files]
        print(f"split sizes [B]: {sizes}")
        assert all(0.01e6 <= s < 0.01e6 + 6000 for s in sizes[:-1])  # + one 4 KiB chunk + the summary


def test_snapshot_keeps_the_window_before_each_trigger(tmp_path):
    window_s = 0.4

    def script(i, put):
        if i == 300:  # 0.6 s
            put(K_EVENTS, msgpack.packb({"v": 1, "event": "watchdog_trip", "detail": "test"}))
        if i == 450:
            put(K_TRIG, b"operator")
        if i == 500:
            sink.trigger("SIGUSR1")

    sink = SnapshotSink(tmp_path / "bb.mcap", window_s, {"robot_id": "sink"}, detector=TriggerDetector())
    sent, counts = _record(sink, script, 1.4)
    assert counts == {k: len(v) for k, v in sent.items()}
    reasons = [s["reason"] for s in sink.snapshots]
    assert reasons == ["watchdog_trip", "record_trigger", "SIGUSR1"], reasons
    covered: dict[str, set] = {}  # indices (into what was sent) found in some snapshot
    for snap, path in zip(sink.snapshots, sink.files, strict=True):
        got = _read(path)
        with BagReader(path) as r:
            md = r.metadata[SNAPSHOT_METADATA]
            assert md["reason"] == snap["reason"] and r.counts == snap["counts"]
        trig = int(md["trigger_log_time_ns"])
        first = min(v[0][2] for v in got.values())
        last = max(v[-1][2] for v in got.values())
        assert first >= trig - window_s * 1e9 and last <= trig + 0.3e9
        # the whole window before the trigger: the recording ran > window_s before each of them
        assert (trig - first) * 1e-9 >= window_s - 0.05 or snap["reason"] == "SIGUSR1"
        for key, items in got.items():  # a contiguous run of what was sent
            payloads = [(p, a) for p, a, _ in items]
            start = sent[key].index(payloads[0])
            assert sent[key][start : start + len(payloads)] == payloads
            covered.setdefault(key, set()).update(range(start, start + len(payloads)))
    wd = _read(sink.files[0])
    span = (wd[K_EVENTS][-1][2] - wd[K_TRUTH][0][2]) * 1e-9
    assert window_s - 0.05 <= span <= window_s + 1e-3
    assert wd[K_EVENTS][-1][0] == sent[K_EVENTS][0][0]
    # every received sample is in some snapshot or counted as discarded
    for key, items in sent.items():
        assert len(covered.get(key, ())) + sink.discarded.get(key, 0) == len(items), key


def test_trigger_detector_fires_on_rising_edges():
    det = TriggerDetector(d_min_px=20.0)
    truth = lambda d: msgpack.packb({"v": 1, "distances": {"1": 50.0, "2": d}})  # noqa: E731
    assert det.check("sightline/x/robot/truth", truth(25.0), 1) is None
    t = det.check("sightline/x/robot/truth", truth(19.0), 2)
    assert t is not None and t.reason == "occlusion_violation" and "19.00" in t.detail
    assert det.check("sightline/x/robot/truth", truth(10.0), 3) is None  # still violating: no new trigger
    assert det.check("sightline/x/robot/truth", truth(30.0), 4) is None
    assert det.check("sightline/x/robot/truth", truth(0.0), 5) is not None  # a second violation
    diag = lambda h: msgpack.packb({"v": 1, "h": {"1": h}})  # noqa: E731
    assert det.check("sightline/x/control/diag", diag(5.0), 6) is None
    assert det.check("sightline/x/control/diag", diag(-1.0), 7).reason == "occlusion_violation"
    assert det.check("sightline/x/robot/truth", b"\xc1 not msgpack", 8) is None
    ev = msgpack.packb({"v": 1, "event": "started"})
    assert det.check("sightline/x/robot/events", ev, 9) is None
    assert TriggerDetector(kinds=("key",)).check("sightline/x/robot/truth", truth(0.0), 1) is None
    assert TriggerDetector().check("sightline/x/robot/truth", truth(0.0), 1) is not None  # overlap, no d_min


def test_realtime_run_with_a_forced_watchdog_trip_leaves_the_3s_before_it(tmp_path):
    """`sightline run --clock realtime` (15 s scenario) with `record --snapshot 3`; the control process is
    SIGKILLed at 8 s of sim time, the robot's watchdog trips, and the black box writes the 3 s before."""
    out = tmp_path / "bb.mcap"
    summary = run_loop(
        RunOptions(
            scenario="three-static",
            clock="realtime",
            record=str(out),
            kill_control_at=8.0,
            duration=15.0,
            log_dir=str(tmp_path / "logs"),
            progress=False,
            extra_args={"record": ["--snapshot", "3", "--snapshot-on", "watchdog"]},
        )
    )
    snaps = sorted(tmp_path.glob("bb_snapshot_*.mcap"))
    assert snaps, (summary.get("ended_by"), summary.get("services"))
    # the forced trip is the last (a loaded machine may trip the 0.1 s watchdog earlier too)
    print(f"{len(snaps)} snapshot(s); ended by {summary.get('ended_by')}")
    with BagReader(snaps[-1]) as r:
        md = r.metadata[SNAPSHOT_METADATA]
        events = [msgpack.unpackb(m.payload) for m in r.messages(["**/robot/events"])]
        truth = list(r.messages(["**/robot/truth"]))
        cmds = list(r.messages(["**/control/cmd"]))
        keys = r.keys
    assert md["reason"] == "watchdog_trip" and events[-1]["event"] == "watchdog_trip"
    trip_ns = int(md["trigger_log_time_ns"])
    span_s = (trip_ns - int(md["first_log_time_ns"])) * 1e-9  # the oldest sample of any key
    truth_s = (trip_ns - truth[0].log_time_ns) * 1e-9
    print(
        f"snapshot {snaps[-1].name}: {span_s:.3f} s before the trip (truth {truth_s:.3f} s), {len(truth)} truth samples, keys {keys}"
    )
    assert 2.9 <= span_s <= 3.0 + 1e-3 and 2.8 <= truth_s <= span_s
    assert truth[-1].log_time_ns <= trip_ns
    assert trip_ns - cmds[-1].log_time_ns >= 0.09e9  # the commands had stopped: the control was killed
    # truth arrives at >= 500 Hz of sim time; realtime sim under load runs somewhat slower than wall time
    assert len(truth) >= 0.5 * 500 * 3.0
    assert any(k.endswith("/control/cmd") for k in keys) and any(
        k.endswith("/perception/features") for k in keys
    )


def _spawn_record(ep: str, out: Path, *extra: str):
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[3]
    proc = subprocess.Popen(
        [sys.executable, "-m", "common.app.cli", "record", "-o", str(out), "--keys", f"{PREFIX}/**", "-m", "peer",
         "-l", ep, "--robot-id", "sink", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=root, env=dict(os.environ, PYTHONPATH=str(root)),
    )  # fmt: skip
    line = proc.stdout.readline()
    assert line.startswith("recording"), line + proc.stderr.read()
    return proc


def _put_truth(ep: str, seconds: float, hz: float = 200.0) -> int:
    s = zenoh.open(build_config("peer", connect=[ep]))
    try:
        pub = s.declare_publisher(K_TRUTH)
        deadline = time.monotonic() + 5
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        t0, i = time.monotonic(), 0
        while time.monotonic() - t0 < seconds:
            pub.put(msgpack.packb({"v": 1, "i": i}))
            i += 1
            time.sleep(max(0.0, i / hz - (time.monotonic() - t0)))
        time.sleep(0.2)
        return i
    finally:
        s.close()


def test_record_cli_split_and_snapshot_on_sigusr1_and_trigger_key(tmp_path):
    import signal

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = _spawn_record(ep, tmp_path / "split.mcap", "--split-duration", "0.3")
    n = _put_truth(ep, 1.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    files = sorted(tmp_path.glob("split_*.mcap"))
    assert proc.returncode == 0, err
    assert len(files) >= 3 and sum(BagReader(f).counts.get(K_TRUTH, 0) for f in files) == n

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = _spawn_record(ep, tmp_path / "bb.mcap", "--snapshot", "0.5", "--keys", f"{PREFIX}/robot/*")
    _put_truth(ep, 0.8)
    proc.send_signal(signal.SIGUSR1)
    time.sleep(0.5)
    s = zenoh.open(build_config("peer", connect=[ep]))
    try:  # not under --keys: the recorder subscribes to the trigger key of its robot id on its own
        pub = s.declare_publisher(K_TRIG)
        deadline = time.monotonic() + 5
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        pub.put(b"operator")
        time.sleep(0.3)
    finally:
        s.close()
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    snaps = sorted(tmp_path.glob("bb_snapshot_*.mcap"))
    reasons = [BagReader(f).metadata[SNAPSHOT_METADATA]["reason"] for f in snaps]
    assert reasons == ["SIGUSR1", "record_trigger"], out + err
    with BagReader(snaps[0]) as r:  # the 0.5 s before the signal; publishing had stopped ~0.2 s before it
        md = r.metadata[SNAPSHOT_METADATA]
        first, trig = int(md["first_log_time_ns"]), int(md["trigger_log_time_ns"])
        assert 0 < trig - first <= 0.5e9 and r.counts[K_TRUTH] >= 0.2 * 200
    assert "2 snapshot(s)" in out
