"""Live replay of a shipped bag into a running `sightline control` (separate process, real Zenoh on
loopback): re-timed into the realtime clock, and with its recorded stamps into the lockstep clock
followed by `sightline bag diff` of the recorded against the new commands (the golden-bag workflow)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from common.app import cli
from common.recording.bag import BagReader, BagWriter
from common.recording.record import Recorder
from common.recording.replay import Replayer
from common.wire.keys import Keys
from common.wire.session import build_config, free_tcp_port

ROOT = Path(__file__).resolve().parents[3]
BAG = ROOT / "bags" / "three-static-hierarchical.mcap"
KEYS = Keys("fr3")
SOLVER_TOL = 1e-6  # [m/s, rad/s]: same frames, same synchronous solver -> same twist (tests/control_host/test_rerun.py)


def _spawn_control(ep: str, scenario: str, clock: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "common.app.cli", "control", "--scenario", scenario, "--clock", clock,
         "-m", "peer", "-e", ep],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip


def _wait_alive(session, proc: subprocess.Popen, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.liveliness().get(KEYS.liveliness("control"), timeout=0.5)):
            return
        assert proc.poll() is None, proc.stderr.read().decode()
    raise AssertionError("control never became alive")


def _stop(proc: subprocess.Popen) -> str:
    proc.terminate()
    try:
        _, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return err.decode()


@pytest.fixture(scope="module")
def scenario_toml(tmp_path_factory):
    with BagReader(BAG) as r:
        text = r.metadata["sightline.scenario"]["toml"]
    path = tmp_path_factory.mktemp("scn") / "three-static.toml"
    path.write_text(text)
    return path


def test_retimed_replay_into_a_realtime_controller_is_answered(scenario_toml):
    """The README's example: the default replay re-times the capture stamps, so the realtime control host
    answers (nearly) every frame instead of dropping them all as stale."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = zenoh.open(build_config("peer", listen=[ep]))
    answered: set[int] = set()
    flags: list = []

    def on_cmd(s):
        m = msgpack.unpackb(s.payload.to_bytes())
        if "no_frames" not in m["flags"]:
            answered.add(m["frame_stamp_ns"])
            flags.append(m["flags"])

    sub = session.declare_subscriber(KEYS.control_cmd, on_cmd)
    proc = _spawn_control(ep, str(scenario_toml), "realtime")
    try:
        _wait_alive(session, proc)
        with BagReader(BAG) as reader:
            rp = Replayer(session, reader, rate=1.0, keys=[KEYS.perception_features])
            assert rp.timeline == "stamp"  # a lockstep bag: scheduled by its sim-time stamps
            assert rp.wait_for_subscribers(10.0)
            stats = rp.run()
            rp.close()
        time.sleep(0.5)
    finally:
        err = _stop(proc)
        sub.undeclare()
        session.close()
    n = stats.published[KEYS.perception_features]
    done = [ln for ln in err.splitlines() if "control done" in ln]
    print(
        f"realtime replay: {len(answered)}/{n} frames answered, replay max lateness {stats.max_late_s * 1e3:.1f} ms"
    )
    print(done[-1] if done else err[-500:], f"(load {os.getloadavg()[0]:.1f})")
    assert n == 180
    assert len(answered) >= 0.99 * n, err[-2000:]
    assert "stale_frame" not in err


def test_stale_frames_are_warned_about_while_running(scenario_toml):
    """Recorded stamps into a realtime controller: every frame is stale, and the service says so at once
    (a counted warning while running, not only at exit)."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = zenoh.open(build_config("peer", listen=[ep]))
    proc = subprocess.Popen(
        [sys.executable, "-m", "common.app.cli", "control", "--scenario", str(scenario_toml), "--controller",
         "ibvs-cbf", "--clock", "realtime", "-m", "peer", "-e", ep],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        _wait_alive(session, proc)
        with BagReader(BAG) as reader:
            rp = Replayer(
                session, reader, rate=1, duration_s=1.0, keys=[KEYS.perception_features], retime=False
            )
            assert rp.wait_for_subscribers(10.0)
            n = rp.run().published[KEYS.perception_features]
            rp.close()
        time.sleep(1.0)
        assert proc.poll() is None
        os.set_blocking(proc.stderr.fileno(), False)
        live = (proc.stderr.read() or b"").decode()  # what it said before being asked to stop
    finally:
        rest = _stop(proc)
        session.close()
    assert n == 30
    assert "dropped 1 feature frame(s) as stale_frame so far" in live and "--clock lockstep" in live
    assert "'stale_frame': 30" in live + rest


@pytest.mark.parametrize("change", [False, True], ids=["same-scenario", "gain-changed"])
def test_lockstep_replay_then_bag_diff_is_the_golden_check(scenario_toml, tmp_path, change, capsys):
    """replay (recorded stamps) -> lockstep control -> record -> `bag diff` against the bag's commands:
    exit 0 with the recorded scenario, exit 1 once a gain (the MPC's R of (19a)) is changed."""
    toml = scenario_toml
    if change:
        text = scenario_toml.read_text()
        changed = text.replace("r = [1.5e5, 1.5e5, 1.5e5,", "r = [4.5e5, 4.5e5, 4.5e5,")
        assert changed != text
        toml = tmp_path / "changed.toml"
        toml.write_text(changed)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = zenoh.open(build_config("peer", listen=[ep]))
    new_bag = tmp_path / "new.mcap"
    rec = Recorder(session, BagWriter(new_bag, {"clock": "lockstep"}), [KEYS.control_cmd]).start()
    proc = _spawn_control(ep, str(toml), "lockstep")
    try:
        _wait_alive(session, proc)
        with BagReader(BAG) as reader:
            rp = Replayer(
                session, reader, rate=0, keys=[KEYS.perception_features, KEYS.robot_state], retime=False
            )
            assert rp.wait_for_subscribers(10.0)
            n = rp.run().published[KEYS.perception_features]
            rp.close()
        deadline = time.monotonic() + 60
        while rec.writer.counts.get(KEYS.control_cmd, 0) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)
    finally:
        counts = rec.stop()
        _stop(proc)
        session.close()
    assert counts[KEYS.control_cmd] == n == 180
    capsys.readouterr()
    rc = cli.main(
        ["bag", "diff", str(BAG), str(new_bag), "--keys", "**/control/cmd", "--tolerance", str(SOLVER_TOL)]
    )
    out = capsys.readouterr().out
    print(out)
    assert "180 vs 180 samples" in out
    if change:
        assert rc == 1 and "DIFFERS" in out and "twist[" in out
    else:
        assert rc == 0 and "bags are equal" in out
