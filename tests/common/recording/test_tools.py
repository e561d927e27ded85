"""Bag tooling: re-timing, `bag diff`, `bag filter`, `bag merge`, several bags replayed in time order with
a remapped robot id, pause/step through the Zenoh queryable, and a quiet exit into a closed pipe."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from common.app import cli
from common.errors import InvalidArgumentError
from common.recording.bag import BagReader, BagWriter
from common.recording.bagdiff import diff_bags
from common.recording.bagedit import filter_bag, merge_bags
from common.recording.format import FEATURES_ENCODING, MSGPACK_ENCODING, stamp_of
from common.recording.replay import Replayer, parse_remap, remap_key
from common.recording.replay_control import QueryableControl, ReplayControl
from common.recording.retime import Retimer
from common.wire.features import (
    ATTACHMENT,
    ATTACHMENT_PUBLISHED,
    TagRecord,
    attachment_fields,
    decode_frame,
    encode_attachment,
    encode_frame,
)
from common.wire.keys import Keys
from common.wire.session import build_config, free_tcp_port

ROOT = Path(__file__).resolve().parents[3]
BAG = ROOT / "bags" / "one-static-hierarchical.mcap"


def _frame(cap: int) -> tuple[bytes, bytes]:
    rec = TagRecord.from_arrays(
        0, cap, [[100, 200], [150, 200], [150, 250], [100, 250]], [0, 0, 1], [0, 0, 0, 1]
    )
    return encode_frame([rec]), encode_attachment(7, cap)


def test_retimer_shifts_every_stamp_by_one_offset():
    rt = Retimer(1.0)
    rt.reanchor(5_000_000_000_000, 1_000_000_000)  # recorded 1 s is now 5000 s
    payload, att = _frame(1_033_000_000)
    p2, a2 = rt.apply("sightline/x/perception/features", FEATURES_ENCODING, payload, att)
    assert decode_frame(p2)[0].capture_ns == 5_000_033_000_000
    assert ATTACHMENT.unpack(a2) == (7, 5_000_033_000_000)
    assert decode_frame(p2)[0].corners == decode_frame(payload)[0].corners
    cmd = msgpack.packb({"v": 1, "t": 1.05, "stamp_ns": 1_050_000_000, "frame_stamp_ns": 1_033_000_000})
    out, none = rt.apply("sightline/x/control/cmd", MSGPACK_ENCODING, cmd, None)
    m = msgpack.unpackb(out)
    assert none is None and m["t"] == 1.05  # sim time is not a stamp
    assert (m["stamp_ns"], m["frame_stamp_ns"]) == (5_000_050_000_000, 5_000_033_000_000)
    assert m["stamp_ns"] - m["frame_stamp_ns"] == 17_000_000  # intervals kept
    assert rt.apply("k", MSGPACK_ENCODING, b"\xc1\xc1", None) == (b"\xc1\xc1", None)  # corrupt: as recorded
    assert rt.apply("a/perception/features", FEATURES_ENCODING, b"abc", b"xy") == (b"abc", b"xy")
    fast = Retimer(2.0)
    fast.reanchor(100, 0)
    assert fast.stamp(1_000) == 600  # rate 2: stamps advance with the replay clock


def test_retimer_and_stamp_of_read_the_edge_attachment_with_its_publish_time():
    """The edge sends the 24-byte attachment (capture + publish time, rig model): both stamps are re-timed
    (the glass-to-features latency stays the recorded 75 ms), and the bag's publish_time is the capture
    time, as for the 16-byte one."""
    payload, _ = _frame(1_033_000_000)
    att = encode_attachment(7, 1_033_000_000, 1_108_000_000)
    assert len(att) == 24
    assert stamp_of("sightline/x/perception/features", payload, att) == 1_033_000_000
    rt = Retimer(1.0)
    rt.reanchor(5_000_000_000_000, 1_000_000_000)
    p2, a2 = rt.apply("sightline/x/perception/features", FEATURES_ENCODING, payload, att)
    assert decode_frame(p2)[0].capture_ns == 5_000_033_000_000
    assert attachment_fields(a2) == (7, 5_000_033_000_000, 5_000_108_000_000)
    bad = ATTACHMENT_PUBLISHED.pack(7, 1_033_000_000, 1_000_000_000)  # published before capture
    assert rt.apply("a/perception/features", FEATURES_ENCODING, payload, bad)[1] == bad  # as recorded


def test_remap_robot_id():
    assert remap_key("sightline/fr3/control/cmd", parse_remap("fr3b")) == "sightline/fr3b/control/cmd"
    assert remap_key("sightline/fr3/control/cmd", parse_remap("other=x")) == "sightline/fr3/control/cmd"
    assert remap_key("sightline/fr3/control/cmd", parse_remap("fr3=x")) == "sightline/x/control/cmd"
    with pytest.raises(InvalidArgumentError):
        parse_remap("fr3=a/b")


def _small_bag(path: Path, twists, flags=(), session=1, extra_key=False) -> Path:
    with BagWriter(path, {"clock": "realtime"}) as w:
        for i, tw in enumerate(twists):
            msg = {
                "v": 1,
                "session": session,
                "seq": i + 1,
                "stamp_ns": 10 + i,
                "twist": tw,
                "flags": list(flags),
            }
            w.write("sightline/fr3/control/cmd", msgpack.packb(msg), 1_000 + i)
        if extra_key:
            w.write("sightline/fr3/robot/events", msgpack.packb({"v": 1, "event": "x"}), 5_000)
    return path


def test_bag_diff_counts_fields_tolerance_and_exit_status(tmp_path, capsys):
    a = _small_bag(tmp_path / "a.mcap", [[0.1, 0.2], [0.3, 0.4]])
    b = _small_bag(tmp_path / "b.mcap", [[0.1, 0.2], [0.3, 0.41]], session=99)  # session: ignored
    d = diff_bags(a, b, tolerance=0.001)
    k = d.keys[0]
    assert not d.equal and (k.count_a, k.count_b) == (2, 2)
    assert k.max_abs["twist[1]"] == pytest.approx(0.01) and k.max_abs["twist[0]"] == 0.0
    assert "session" not in k.max_abs
    assert diff_bags(a, b, tolerance=0.02).equal
    assert not diff_bags(a, b, tolerance=0.02, default_ignored=False).equal  # session 1 vs 99
    assert diff_bags(a, b, ignore=["twist[1]"]).equal
    c = _small_bag(tmp_path / "c.mcap", [[0.1, 0.2], [0.3, 0.4]], flags=["cbf_active"])
    d2 = diff_bags(a, c)
    assert not d2.equal and d2.keys[0].mismatches == {"flags": 2}
    e = _small_bag(tmp_path / "e.mcap", [[0.1, 0.2]], extra_key=True)
    d3 = diff_bags(a, e)
    assert {k.key: (k.count_a, k.count_b) for k in d3.keys} == {
        "sightline/fr3/control/cmd": (2, 1),
        "sightline/fr3/robot/events": (0, 1),
    }
    assert diff_bags(a, e, keys=["**/control/cmd"], tolerance=1).keys[0].count_b == 1
    assert cli.main(["bag", "diff", str(a), str(b), "--tolerance", "0.02"]) == 0
    assert cli.main(["bag", "diff", str(a), str(b), "--json"]) == 1
    out = capsys.readouterr().out
    js = json.loads(out[out.index("{") :])
    assert js["equal"] is False and js["keys"][0]["max_abs_diff"]["twist[1]"] == pytest.approx(0.01)
    assert cli.main(["bag", "diff", str(a), str(tmp_path / "missing.mcap")]) == 2


def test_filter_and_merge_keep_every_selected_sample(tmp_path):
    with BagReader(BAG) as r:
        t0 = r.start_ns
        feats = [m for m in r.messages(["**/perception/features"])]
        cmds = [m for m in r.messages(["**/control/cmd"])]
        scenario_md = r.metadata["sightline.scenario"]
    mid_s = (feats[90].log_time_ns - t0) * 1e-9
    first = filter_bag(BAG, tmp_path / "first.mcap", ["**/perception/*", "**/control/cmd"], end_s=mid_s)
    second = filter_bag(BAG, tmp_path / "second.mcap", ["**/perception/*", "**/control/cmd"], start_s=mid_s)
    f_key, c_key = feats[0].key, cmds[0].key
    assert first[f_key] + second[f_key] == len(feats) and first[f_key] == 90
    assert first[c_key] + second[c_key] == len(cmds)
    with BagReader(tmp_path / "first.mcap") as r:
        assert (
            r.metadata["sightline.scenario"] == scenario_md and r.info["derived_by"] == "sightline bag filter"
        )
        got = list(r.messages([f_key]))
        assert r.counts == first and "/foxglove/features" in {c.topic for c in r.channels.values()}
    assert [(m.payload, m.attachment, m.log_time_ns, m.publish_time_ns) for m in got] == [
        (m.payload, m.attachment, m.log_time_ns, m.publish_time_ns) for m in feats[:90]
    ]
    merged = merge_bags([tmp_path / "second.mcap", tmp_path / "first.mcap"], tmp_path / "merged.mcap")
    assert merged == {k: first[k] + second[k] for k in first}
    with BagReader(tmp_path / "merged.mcap") as r:
        again = list(r.messages([f_key]))
    assert [(m.payload, m.attachment) for m in again] == [(m.payload, m.attachment) for m in feats]
    assert diff_bags(tmp_path / "merged.mcap", BAG, keys=[f_key, c_key]).equal
    with pytest.raises(Exception, match="output must differ"):
        filter_bag(BAG, BAG)


def test_replay_of_two_bags_in_time_order_remapped_paused_and_stepped(tmp_path):
    """Two bags (one key each, interleaved in time) replayed as one stream into another robot id; the
    replay starts paused, three samples are stepped through the Zenoh queryable, then it resumes."""
    k_a, k_b = "sightline/fr3/robot/events", "sightline/fr3/control/diag"
    base = time.time_ns()
    for name, key, off in (("a", k_a, 0), ("b", k_b, 5_000_000)):
        with BagWriter(tmp_path / f"{name}.mcap", {"clock": "realtime"}) as w:
            for i in range(10):
                t = base + off + i * 10_000_000
                w.write(key, msgpack.packb({"v": 1, "i": i, "src": name, "stamp_ns": t}), t + 1_000)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    sub_s = zenoh.open(build_config("peer", listen=[ep]))
    rp_s = zenoh.open(build_config("peer", connect=[ep]))
    got: list = []
    sub = sub_s.declare_subscriber(
        "sightline/robot2/**", lambda s: got.append((str(s.key_expr), msgpack.unpackb(s.payload.to_bytes())))
    )
    readers = [BagReader(tmp_path / "a.mcap"), BagReader(tmp_path / "b.mcap")]
    control = ReplayControl(start_paused=True)
    key = Keys("robot2").replay_control
    qc = QueryableControl(rp_s, key, control)
    import threading

    try:
        rp = Replayer(rp_s, readers, rate=1.0, remap_robot_id="robot2", control=control)
        assert rp.timeline == "log" and len(rp.window) == 20
        assert rp.wait_for_subscribers(5.0)
        th = threading.Thread(target=rp.run)
        th.start()
        time.sleep(0.3)
        assert got == []  # paused
        replies = list(sub_s.get(f"{key}?cmd=step;n=3", timeout=5.0))
        status = json.loads(replies[0].ok.payload.to_string())
        assert status["paused"] is True
        deadline = time.monotonic() + 5
        while len(got) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        assert len(got) == 3
        bad = list(sub_s.get(f"{key}?cmd=jump", timeout=5.0))
        assert bad[0].err is not None and "expected one of" in bad[0].err.payload.to_string()
        list(sub_s.get(f"{key}?cmd=resume", timeout=5.0))
        th.join(10)
        time.sleep(0.3)
        status = json.loads(list(sub_s.get(f"{key}?cmd=status", timeout=5.0))[0].ok.payload.to_string())
    finally:
        qc.close()
        sub.undeclare()
        rp_s.close()
        sub_s.close()
        for r in readers:
            r.close()
    assert status["published"] == 20 and status["paused"] is False
    assert [m["src"] for _, m in got] == ["a", "b"] * 10  # merged in time order
    assert {k for k, _ in got} == {"sightline/robot2/robot/events", "sightline/robot2/control/diag"}
    stamps = [m["stamp_ns"] for _, m in got]
    assert stamps[3:] == sorted(stamps[3:]) and stamps[-1] > base + 10**9 * 0.2  # re-timed to "now"
    gaps = [b - a for a, b in zip(stamps[3:], stamps[4:], strict=False)]
    assert all(abs(g - 5_000_000) < 1_000 for g in gaps)  # intervals kept after the resume


def test_bag_info_into_a_closed_pipe_exits_quietly():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "common.app.cli", "bag", "info", str(BAG)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, env=env,
    )  # fmt: skip
    proc.stdout.close()  # the reader (`head`) is gone before the first line
    err = proc.stderr.read().decode()
    assert proc.wait(30) == 141 and "Traceback" not in err and err == ""


def test_terminal_keys_pause_step_and_stop():
    """The keyboard front end on a real pseudo-terminal: space pauses, s steps, space resumes, q stops."""
    import pty
    import termios

    from common.recording.replay_control import KeyboardControl

    master, slave = pty.openpty()
    stream = os.fdopen(slave, "rb", buffering=0)
    before = termios.tcgetattr(slave)
    ctl = ReplayControl()
    kb = KeyboardControl(ctl, stream)

    def until(cond):  # cond may consume what it checks (take_step): stop at its first True
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            if cond():
                return True
            time.sleep(0.01)
        return False

    try:
        assert kb.start()
        assert termios.tcgetattr(slave)[3] != before[3]  # cbreak: no line buffering, no echo
        os.write(master, b" ")
        assert until(lambda: ctl.paused)
        os.write(master, b"s")
        assert until(lambda: ctl.take_step())
        os.write(master, b" ")
        assert until(lambda: not ctl.paused)
        os.write(master, b"q")
        assert until(lambda: ctl.stopped)
    finally:
        kb.close()
        assert termios.tcgetattr(slave)[3] == before[3]  # the terminal is restored
        stream.close()
        os.close(master)
    assert KeyboardControl(ReplayControl(), open(os.devnull, "rb")).start() is False  # not a terminal


def test_offline_rerun_to_a_bag_then_bag_diff(tmp_path, capsys):
    """The offline golden check: `rerun -o` writes the commands as the service would have sent them; the
    diff against the recorded ones is exit 0 unchanged and exit 1 after a gain change."""
    same, changed = tmp_path / "same.mcap", tmp_path / "changed.mcap"
    assert cli.main(["rerun", str(BAG), "-o", str(same)]) == 0
    assert cli.main(["rerun", str(BAG), "-o", str(changed), "--set", "control.mpc.q_terminal=25"]) == 0
    with BagReader(same) as r:
        assert r.info["derived_by"] == "sightline rerun" and r.scenario() is not None
    capsys.readouterr()
    diff = ["bag", "diff", str(BAG), "--keys", "**/control/cmd", "--tolerance", "1e-6"]
    assert cli.main(diff[:2] + [str(BAG), str(same)] + diff[3:]) == 0
    assert "180 vs 180 samples" in capsys.readouterr().out
    assert cli.main(diff[:2] + [str(BAG), str(changed)] + diff[3:]) == 1
    assert "max |a-b|" in capsys.readouterr().out
