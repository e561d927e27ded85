"""``sightline rerun``: a shipped lockstep bag rerun through a fresh ControlCore reproduces its commands;
a changed gain changes them (so the reproduction check can fail)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.app import cli
from common.errors import InvalidArgumentError
from common.recording.bag import BagReader
from control_host.rerun import apply_sets, rerun_bag

BAG = Path(__file__).resolve().parents[2] / "bags" / "one-static-hierarchical.mcap"
WINDOW_S = 2.0  # rerun the first seconds only (CI time); 60 frames, 20 MPC solves
SOLVER_TOL = 1e-6  # [m/s, rad/s]: same inputs, same synchronous solver -> same twist

pytestmark = pytest.mark.skipif(not BAG.exists(), reason="shipped bag missing: run `make bags`")


@pytest.fixture(scope="module")
def reader():
    with BagReader(BAG) as r:
        yield r


def test_rerun_reproduces_the_recorded_commands(reader):
    res = rerun_bag(reader, duration_s=WINDOW_S)
    assert res["recorded_controller"] == res["controller"] == "hierarchical"
    assert res["clock"] == "lockstep"
    assert res["commands_compared"] >= int(WINDOW_S * 30) - 2
    assert res["commands_only_recorded"] == 0 and res["commands_only_new"] == 0
    assert res["max_abs_diff"] <= SOLVER_TOL, res["per_component"]


def test_changing_a_gain_changes_the_commands(reader):
    res = rerun_bag(reader, sets=["control.mpc.q_terminal=25.0"], duration_s=WINDOW_S)
    assert res["commands_compared"] >= int(WINDOW_S * 30) - 2
    assert res["max_abs_diff"] > 1e-4, res


def test_rerun_cli_writes_the_summary(tmp_path):
    out = tmp_path / "rerun.json"
    assert (
        cli.main(["rerun", str(BAG), "--controller", "ibvs", "--duration", "1", "--summary", str(out)]) == 0
    )
    res = json.loads(out.read_text())
    assert res["controller"] == "ibvs" and res["recorded_controller"] == "hierarchical"
    assert set(res["per_component"]) == {"vx", "vy", "vz", "wx", "wy", "wz"}
    assert res["max_abs_diff"] > 1e-4  # another controller answers differently


def test_apply_sets(reader):
    sc = reader.scenario()
    changed = apply_sets(sc, ["control.cbf.gamma=2.5", "occluders[0].size_m=0.12", "description=x y"])
    assert (
        changed.control.cbf.gamma == 2.5
        and changed.occluders[0].size_m == 0.12
        and changed.description == "x y"
    )
    assert changed.control.mpc == sc.control.mpc
    with pytest.raises(InvalidArgumentError, match="no such scenario key"):
        apply_sets(sc, ["control.cbf.gama=2"])
    with pytest.raises(InvalidArgumentError, match="out of range"):
        apply_sets(sc, ["occluders[7].size_m=0.1"])


def test_replay_into_a_live_control_service_answers_as_the_offline_rerun(reader, tmp_path):
    """`sightline replay` of the bag's feature frames and robot states into a live `sightline control` (separate process,
    lockstep clock, real Zenoh, ``ibvs-cbf``: no MPC to build, so it starts fast) answers every frame with
    exactly the command the offline rerun computes for it."""
    import os
    import subprocess
    import sys
    import time

    import msgpack
    import numpy as np
    import zenoh

    from common.recording.replay import Replayer
    from common.wire.keys import Keys
    from common.wire.session import build_config, free_tcp_port

    controller = "ibvs-cbf"
    toml = tmp_path / "scenario.toml"
    toml.write_text(reader.metadata["sightline.scenario"]["toml"])  # the scenario as recorded
    keys = Keys("fr3")
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = zenoh.open(build_config("peer", listen=[ep]))
    got: dict[int, np.ndarray] = {}
    sub = session.declare_subscriber(
        keys.control_cmd,
        lambda s: got.setdefault(
            (m := msgpack.unpackb(s.payload.to_bytes()))["frame_stamp_ns"], np.array(m["twist"])
        ),
    )
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen(
        [sys.executable, "-m", "common.app.cli", "control", "--scenario", str(toml), "--clock", "lockstep",
         "--controller", controller, "-m", "peer", "-e", ep],
        cwd=root, env=dict(os.environ, PYTHONPATH=str(root)), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any(
            r.ok is not None for r in session.liveliness().get(keys.liveliness("control"), timeout=0.5)
        ):
            assert proc.poll() is None, proc.stderr.read().decode()
        rp = Replayer(
            session,
            reader,
            rate=0,
            duration_s=WINDOW_S,
            # the robot's states too: the core propagates its EKF with the twist they measure
            keys=[keys.perception_features, keys.robot_state],
            retime=False,
        )
        assert rp.wait_for_subscribers(10.0)
        stats = rp.run()
        n = stats.published[keys.perception_features]
        while len(got) < n and time.monotonic() < deadline + 20:
            time.sleep(0.05)
    finally:
        proc.terminate()
        proc.wait(10)
        sub.undeclare()
        session.close()
    assert n >= 20 and len(got) == n  # the window is wall time of the recording: lockstep ran slower
    offline = rerun_bag(reader, controller=controller, return_commands=True)["commands"]
    assert max(float(np.max(np.abs(got[k] - offline[k]))) for k in got) <= SOLVER_TOL
