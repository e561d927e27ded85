"""`sightline robot` as a real process over real Zenoh on loopback (peer mode, no multicast, explicit TCP)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.scenario import load_scenario
from common.wire import protocol
from common.wire.keys import Keys
from common.wire.session import build_config, free_tcp_port

REPO = Path(__file__).resolve().parents[2]
KEYS = Keys("svc-test")


class Peer:
    """The test's own Zenoh session: records robot outputs, sends commands."""

    def __init__(self):
        self.port = free_tcp_port()
        self.session = zenoh.open(build_config("peer", listen=[f"tcp/127.0.0.1:{self.port}"]))
        self.lock = threading.Lock()
        self.msgs: dict[str, list[dict]] = {"world": [], "state": [], "truth": [], "events": []}
        self.subs = [
            self.session.declare_subscriber(getattr(KEYS, f"robot_{name}"), self._cb(name))
            for name in self.msgs
        ]
        self.cmd_pub = self.session.declare_publisher(KEYS.control_cmd)
        self.on_world = None

    def _cb(self, name):
        def cb(sample):
            msg = protocol.unpack(sample.payload.to_bytes())
            with self.lock:
                self.msgs[name].append(msg)
            if name == "world" and self.on_world is not None:
                self.on_world(msg)

        return cb

    def events(self) -> list[str]:
        with self.lock:
            return [e["event"] for e in self.msgs["events"]]

    def send(self, **fields) -> None:
        self.cmd_pub.put(protocol.pack(fields))

    def close(self):
        for s in self.subs:
            s.undeclare()
        self.session.close()


def spawn_robot(peer: Peer, *args: str) -> subprocess.Popen:
    argv = [
        sys.executable,
        "-m",
        "common.app.cli",
        "robot",
        "-m",
        "peer",
        "-e",
        f"tcp/127.0.0.1:{peer.port}",
        "-l",
        f"tcp/127.0.0.1:{free_tcp_port()}",
        "--robot-id",
        KEYS.robot_id,
        *args,
    ]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


@pytest.fixture
def peer():
    p = Peer()
    yield p
    p.close()


def finish(proc: subprocess.Popen, timeout: float = 60.0) -> str:
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out
    return out


def test_lockstep_commands_in_state_and_truth_out(peer):
    twist = [0.03, -0.02, 0.0, 0.0, 0.0, 0.05]
    seq = [0]

    def answer(world):
        seq[0] += 1
        peer.send(
            session=11,
            seq=seq[0],
            stamp_ns=world["stamp_ns"],
            frame_stamp_ns=world["stamp_ns"],
            twist=twist,
            controller="test",
            flags=[],
        )

    peer.on_world = answer
    proc = spawn_robot(peer, "--scenario", "one-static", "--clock", "lockstep", "--duration", "1.0")
    finish(proc)
    m = peer.msgs
    assert "finished" in peer.events()
    # lockstep: one world per camera period of sim time, stamps = sim time
    ts = [w["t"] for w in m["world"]]
    assert len(ts) == 30 and ts[0] == 0.0
    assert np.allclose(np.diff(ts), 1 / 30, atol=1e-3)
    assert all(w["stamp_ns"] == round(w["t"] * 1e9) and w["clock"] == "lockstep" for w in m["world"])
    assert set(m["world"][0]["tags"]) == {"0", "1"} and m["world"][0]["intrinsics"]["fx"] == 910.4
    # truth at 500 Hz and state at 100 Hz of sim time
    assert len(m["truth"]) >= 495 and len(m["state"]) >= 99
    tr = m["truth"][-1]
    assert len(tr["tags"]["0"]) == 4 and len(tr["depth"]["1"]) == 4 and tr["distances"]["1"] >= 0.0
    last = m["state"][-1]
    assert last["counters"]["accepted"] == 30 and last["counters"]["dropouts"] == 0
    assert last["watchdog"] == "ok"
    err = np.linalg.norm(np.array(last["camera_twist"]) - twist) / np.linalg.norm(twist)
    assert err < 0.02
    assert len(last["q"]) == 7 and len(last["tau"]) == 7


# The answers to frames 0..8 must reach the robot within its lockstep timeout however loaded the machine is
# (a late answer is a dropout and, applied later, re-arms the watchdog): a timeout far above any stall of
# this test's peer, and a run just long enough for the robot to stop (it is stopped by t = 0.3 s) so the
# three unanswered frames cost 3 x 0.45 s of wall time.
LATE_ANSWER_TIMEOUT_S = "0.45"


def test_lockstep_rejects_bad_commands_and_watchdog_stops(peer):
    good = [0.05, 0.0, 0.0, 0.0, 0.0, 0.0]
    bad_frames = {
        5: dict(twist=[math.nan, 0, 0, 0, 0, 0]),  # non-finite
        6: dict(twist=[2.0, 0, 0, 0, 0, 0]),  # over speed (limit 0.5 m/s)
        7: dict(stale=True),  # stamp far in the past
        8: dict(old_seq=True),
        9: dict(malformed=True),
    }
    seq = [0]

    def answer(world):
        k, stamp = world["seq"], world["stamp_ns"]
        if k < 5:
            seq[0] += 1
            peer.send(session=3, seq=seq[0], stamp_ns=stamp, frame_stamp_ns=stamp, twist=good)
        elif k in bad_frames:
            b = bad_frames[k]
            if b.get("malformed"):
                peer.cmd_pub.put(b"\xc1 definitely not msgpack")
                return
            seq[0] += 1
            peer.send(
                session=3,
                seq=1 if b.get("old_seq") else seq[0],
                stamp_ns=stamp - 10**9 if b.get("stale") else stamp,
                frame_stamp_ns=stamp,
                twist=b.get("twist", good),
            )
        # from frame 10 on: silence -> dropouts -> watchdog

    peer.on_world = answer
    proc = spawn_robot(
        peer,
        "--scenario",
        "one-static",
        "--clock",
        "lockstep",
        "--duration",
        "0.4",
        "--lockstep-timeout",
        LATE_ANSWER_TIMEOUT_S,
    )
    finish(proc)
    ev = peer.events()
    assert "watchdog_trip" in ev and "finished" in ev
    reasons = {e["detail"] for e in peer.msgs["events"] if e["event"] == "command_rejected"}
    assert {"non_finite", "over_speed", "stale", "old_seq", "bad_msgpack"} <= reasons
    last = peer.msgs["state"][-1]
    c = last["counters"]
    assert c["accepted"] == 5 and c["watchdog_trips"] == 1
    for r in ("non_finite", "over_speed", "stale", "old_seq", "bad_msgpack"):
        assert c[f"rejected_{r}"] == 1
    assert c["dropouts"] == 12 - 9  # frames 9..11 unanswered (a malformed answer is no answer)
    assert last["watchdog"] == "stopped"
    assert max(abs(v) for v in last["dq"]) < 1e-3
    # the trip happened ~watchdog_s after the last valid command (frame 4 at t = 0.133 s) took effect,
    # the rig's command latency after its stamp
    lat = load_scenario("one-static").rig.command_latency_s
    trip_t = next(e["t"] for e in peer.msgs["events"] if e["event"] == "watchdog_trip")
    assert 0.133 + lat + 0.1 <= trip_t <= 0.133 + lat + 0.1 + 0.002


def test_realtime_runs_on_wall_clock_and_stops_on_sigterm(peer):
    proc = spawn_robot(peer, "--scenario", "two-static", "--clock", "realtime", "--duration", "30")
    deadline = time.monotonic() + 30
    while not peer.msgs["state"] and time.monotonic() < deadline:
        time.sleep(0.02)
    assert peer.msgs["state"], "no state from the robot"
    t_wall0 = time.monotonic()
    seq = 0
    while time.monotonic() - t_wall0 < 1.0:  # a controller at ~30 Hz on the wall clock
        seq += 1
        peer.send(
            session=5,
            seq=seq,
            stamp_ns=time.time_ns(),
            frame_stamp_ns=time.time_ns(),
            twist=[0.0, 0.02, 0.0, 0.0, 0.0, 0.0],
        )
        time.sleep(1 / 30)
    replies = list(peer.session.liveliness().get(KEYS.liveliness("robot"), timeout=2.0))
    assert any(getattr(r, "ok", None) is not None for r in replies), "no liveliness token"
    proc.send_signal(signal.SIGTERM)
    finish(proc, timeout=20)
    assert "stopped" in peer.events() and "finished" not in peer.events()
    states = peer.msgs["state"]
    assert abs(states[-1]["stamp_ns"] - time.time_ns()) < 5e9  # wall-clock stamps
    sim_span = states[-1]["t"] - states[0]["t"]
    assert sim_span > 0.6  # paced by the wall clock (loaded machine: allow some lag)
    assert len(states) >= 0.9 * sim_span * 100
    assert len(peer.msgs["truth"]) >= 0.9 * sim_span * 500
    assert states[-1]["counters"]["accepted"] >= 20
    assert len(peer.msgs["world"]) >= sim_span * 30 * 0.9
