"""common/recording/record.py: the recorder process under SIGKILL and SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from common.errors import BagError
from common.recording.bag import BagReader
from common.recording.bagtool import recover_bag
from common.wire.session import free_tcp_port
from tests.common.recording.bag_session import K_TRUTH, PREFIX, ROOT, _has_scenario, _open, _wait_matching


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
