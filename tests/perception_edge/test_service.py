"""``sightline perception`` as a real process over real Zenoh on loopback (peer, no multicast)."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from common.wire.features import decode_attachment, decode_frame
from common.wire.keys import Keys
from common.wire.protocol import pack, unpack
from common.wire.session import build_config, free_tcp_port
from perception_edge.scene import four_tag_scene

ROOT = Path(__file__).resolve().parents[2]
KEYS = Keys("pt")


def _spawn(mode: str, port: int) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "common.app.cli",
        "perception",
        "--mode",
        mode,
        "--diag-period",
        "0.2",
        "-m",
        "peer",
        "-l",
        f"tcp/127.0.0.1:{port}",
        "--robot-id",
        KEYS.robot_id,
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


class Edge:
    """A perception process and a client session connected to it."""

    def __init__(self, mode: str):
        port = free_tcp_port()
        self.proc = _spawn(mode, port)
        self.session = zenoh.open(build_config("peer", connect=[f"tcp/127.0.0.1:{port}"]))
        self.frames: queue.Queue = queue.Queue()
        self.diags: queue.Queue = queue.Queue()
        self.alive: queue.Queue = queue.Queue()
        self._subs = [
            self.session.declare_subscriber(
                KEYS.perception_features, lambda s: self.frames.put((s.payload.to_bytes(), s.attachment))
            ),
            self.session.declare_subscriber(
                KEYS.perception_diag, lambda s: self.diags.put(s.payload.to_bytes())
            ),
            self.session.liveliness().declare_subscriber(
                KEYS.liveliness("perception"), lambda s: self.alive.put(str(s.kind)), history=True
            ),
        ]
        self.world = self.session.declare_publisher(KEYS.robot_world)
        try:
            self.alive.get(timeout=20)  # the token is declared after the subscriber
        except queue.Empty:
            self.proc.kill()
            pytest.fail(f"perception did not come up: {self.proc.communicate()[1][-2000:]}")

    def frame_for(self, stamp_ns: int, timeout: float = 10.0):
        """Publish world messages with ``stamp_ns`` until the frame answering it arrives."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.world.put(pack(four_tag_scene(stamp_ns=stamp_ns)))
            try:
                while True:
                    payload, att = self.frames.get(timeout=0.3)
                    seq, capture = decode_attachment(att.to_bytes())
                    if capture == stamp_ns:
                        return seq, payload
            except queue.Empty:
                continue
        pytest.fail(f"no frame for stamp {stamp_ns}")

    def diag_until(self, pred, timeout: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                d = unpack(self.diags.get(timeout=0.5))
            except queue.Empty:
                continue
            if pred(d):
                return d
        pytest.fail("no matching perception/diag message")

    def close(self) -> tuple[int, str]:
        self.proc.send_signal(signal.SIGTERM)
        try:
            _, err = self.proc.communicate(timeout=10)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            self.session.close()
        return self.proc.returncode, err


@pytest.fixture(params=["synthetic", "rendered"])
def edge(request):
    e = Edge(request.param)
    e.mode = request.param
    yield e
    if e.proc.poll() is None:
        e.close()


def test_world_in_feature_frame_out(edge):
    stamp = 1_700_000_000_123_456_789
    seq, payload = edge.frame_for(stamp)
    records = decode_frame(payload, known_ids={0, 1, 2, 3})
    assert len(payload) == 72 * len(records)
    assert sorted(r.tag_id for r in records) == [0, 1, 2, 3]
    assert all(r.capture_ns == stamp for r in records)
    tag0 = next(r for r in records if r.tag_id == 0)
    assert tag0.position[2] == pytest.approx(0.60, rel=0.01)
    # the next world message gives the next frame seq
    seq2, _ = edge.frame_for(stamp + 33_333_333)
    assert seq2 > seq
    d = edge.diag_until(lambda d: d["frames"] >= 2)
    assert d["mode"] == edge.mode and d["tags_seen"]["0"] >= 2 and d["detect_ms_median"] > 0
    assert (d["detector"].get("full_searches", 0) >= 1) == (edge.mode == "rendered")
    code, err = edge.close()
    assert code == 0, err[-2000:]


@pytest.mark.parametrize("edge", ["synthetic"], indirect=True)
def test_malformed_world_is_counted_not_fatal(edge):
    edge.frame_for(10)
    bad_world = four_tag_scene(stamp_ns=11)
    bad_world["camera"]["q"] = [0, 0, 0, 0]
    # one at a time: the edge keeps only the newest pending world message (older ones count as dropped)
    for n, junk in enumerate((b"\xc1\x00garbage", pack({"stamp_ns": 5}), pack(bad_world)), start=1):
        edge.world.put(junk)
        d = edge.diag_until(lambda d, n=n: sum(d["malformed"].values()) >= n)
    assert d["malformed"].get("bad_msgpack", 0) >= 1 and d["malformed"].get("bad_quaternion", 0) >= 1
    assert d["decode_errors"] == sum(d["malformed"].values())
    _, payload = edge.frame_for(12)  # still serving
    assert len(decode_frame(payload)) == 4
    assert edge.proc.poll() is None
    code, _ = edge.close()
    assert code == 0


@pytest.mark.parametrize("edge", ["rendered"], indirect=True)
def test_stale_world_messages_are_dropped_newest_wins(edge):
    edge.frame_for(100)
    burst = [1000 + k for k in range(40)]
    for stamp in burst:  # far faster than render + detect: most wait in the one-slot queue
        edge.world.put(pack(four_tag_scene(stamp_ns=stamp)))
    captures = []
    deadline = time.monotonic() + 10
    while (not captures or captures[-1] != burst[-1]) and time.monotonic() < deadline:
        try:
            payload, att = edge.frames.get(timeout=0.5)
        except queue.Empty:
            continue
        capture = decode_attachment(att.to_bytes())[1]
        if capture in burst:
            captures.append(capture)
    assert captures and captures[-1] == burst[-1]  # the newest world message is always answered
    assert captures == sorted(captures) and len(captures) < len(burst)  # in order, stale ones skipped
    d = edge.diag_until(lambda d: d["frames_dropped"] >= len(burst) - len(captures))
    assert d["frames_dropped"] > 0


def test_diag_reports_frames_with_repeated_ids():
    # in-process service on a real session; the image (two id-0 tags) goes through the service's own
    # detector, as a camera frame source would send it
    import numpy as np

    from common.camera import CameraIntrinsics
    from perception_edge.pipeline import EdgePipeline
    from perception_edge.render import TagRenderer
    from perception_edge.scene import facing_rotation
    from perception_edge.service import PerceptionService
    from perception_edge.world import WorldView, camera_tag

    session = zenoh.open(build_config("peer", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]))
    try:
        pipe = EdgePipeline("rendered", known_sizes={0: 0.1})
        service = PerceptionService(session, KEYS, pipe)
        assert service.diag_message()["duplicate_id"] == 0
        tags = [
            camera_tag(0, 0.1, facing_rotation(0.2, 0.0), (x, 0.0, 1.0), np.eye(3), np.zeros(3))
            for x in (-0.2, 0.2)
        ]
        intr = CameraIntrinsics()
        image = TagRenderer(seed=2).render(WorldView(0, 0, intr, tuple(tags)))
        assert [d.tag_id for d in pipe.detector.detect(image, intr)] == [0, 0]
        diag = service.diag_message()
        assert diag["duplicate_id"] == 1
        assert diag["detector"]["duplicate_records"] == 1 and diag["detector"]["duplicate_id_frames"] == 1
        service.close()
    finally:
        session.close()
