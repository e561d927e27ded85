"""The FR3 driver without an FR3: its frame algebra against the MuJoCo arm, the shared gate, the
one-line errors, and (when franky-sim is installed) the driver end to end against a libfranka-protocol
simulator over real sockets."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import zenoh

from common.scenario import load_scenario
from common.tags import quat_to_matrix
from common.wire.keys import Keys
from common.wire.protocol import pack, unpack
from common.wire.session import build_config, free_tcp_port
from robot_sim.franka import camera_pose, camera_twist, twist_to_base
from robot_sim.model import flange_to_camera
from robot_sim.sim import Simulation
from robot_sim.watchdog import command_gate

ROOT = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def _rot(w) -> np.ndarray:
    R = np.zeros(9)
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(w) / np.linalg.norm(w), float(np.linalg.norm(w)))
    mujoco.mju_quat2Mat(R, q)
    return R.reshape(3, 3)


def test_camera_pose_matches_the_mujoco_camera_site():
    """T_O_C from a flange pose (through an arbitrary franky EE frame) and the mount = the sim's site."""
    sim = Simulation(load_scenario("three-static"))
    site = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_SITE, "flange")
    mujoco.mj_kinematics(sim.model, sim.data)
    T_O_F = np.eye(4)
    T_O_F[:3, :3] = sim.data.site_xmat[site].reshape(3, 3)
    T_O_F[:3, 3] = sim.data.site_xpos[site]
    T_F_EE = np.eye(4)
    T_F_EE[:3, :3], T_F_EE[:3, 3] = _rot([0.0, 0.0, -np.pi / 4]), (0.0, 0.0, 0.1034)  # the Franka hand's TCP
    T = camera_pose(T_O_F @ T_F_EE, T_F_EE, flange_to_camera(sim.scenario.robot.camera_mount))
    p, R = sim.camera_pose()
    assert np.allclose(T[:3, 3], p, atol=1e-9) and np.allclose(T[:3, :3], R, atol=1e-9)


def test_camera_twist_is_the_rigid_body_velocity():
    rng = np.random.default_rng(4)
    T_EE_C = flange_to_camera((0.02, -0.06, 0.05, 5.0, -3.0, -45.0))
    R0, p0 = _rot(rng.normal(size=3)), rng.normal(size=3)
    v, w = rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.3
    dt = 1e-6

    def T_O_C(t):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _rot(w * t) @ R0 if t else R0, p0 + v * t
        return T @ T_EE_C

    T0, T1 = T_O_C(0.0), T_O_C(dt)
    measured = camera_twist(T0, p0, v, w)
    v_fd = T0[:3, :3].T @ (T1[:3, 3] - T0[:3, 3]) / dt
    assert np.allclose(measured[:3], v_fd, atol=1e-6) and np.allclose(
        measured[3:], T0[:3, :3].T @ w, atol=1e-12
    )
    v_O, w_O = twist_to_base(T0[:3, :3], measured)  # back to the base frame: the camera origin's velocity
    assert np.allclose(v_O, (T1[:3, 3] - T0[:3, 3]) / dt, atol=1e-6) and np.allclose(w_O, w)


def test_mount_in_the_scenario_is_the_built_in_bracket_by_default():
    assert np.array_equal(flange_to_camera(), flange_to_camera((0.0, -0.06, 0.035, 0.0, 0.0, -45.0)))
    sc = load_scenario("one-static")
    mounted = Simulation(
        sc.replace(
            robot=sc.robot.__class__(
                **{**sc.robot.__dict__, "camera_mount": (0.0, -0.06, 0.035, 0.0, 0.0, -45.0)}
            )
        )
    )
    assert mounted.world_message()["camera"] == Simulation(sc).world_message()["camera"]


def test_the_driver_gate_is_the_sims():
    r = load_scenario("three-static").robot
    a, b = command_gate(r), Simulation(load_scenario("three-static")).gate
    assert (a.max_lin, a.max_ang, a.stale_ns, a.future_ns) == (b.max_lin, b.max_ang, b.stale_ns, b.future_ns)


def test_franka_without_a_robot_is_one_clear_line():
    res = subprocess.run(
        [sys.executable, "-m", "common.app.cli", "robot", "--driver", "franka", "--robot-ip", "127.0.0.1"],
        cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert "franky-control" in lines[0] or "cannot connect to the FR3 at 127.0.0.1" in lines[0]
    res = subprocess.run(
        [sys.executable, "-m", "common.app.cli", "robot", "--driver", "franka"],
        cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2 and "--robot-ip" in res.stderr and len(res.stderr.strip().splitlines()) == 1


HAVE_SIM = (
    importlib.util.find_spec("franky_sim") is not None and importlib.util.find_spec("franky") is not None
)


@pytest.fixture
def fr3_sim():
    """A libfranka-protocol FR3 simulator (franky-sim, MuJoCo) serving on 127.0.0.1."""
    if not HAVE_SIM:
        pytest.skip("needs the franka-sim extra: pip install -e '.[franka-sim]'")
    from franky_sim import SimulationServer
    from franky_sim.mujoco_simulator import MujocoSimulator

    with MujocoSimulator(enable_visualization=False) as sim:
        model = sim.add_robot()
        with SimulationServer(sim) as server:
            server.run_async()
            yield model.hostname


class Driver:
    """``sightline robot --driver franka`` as a process, and a Zenoh session talking to it."""

    def __init__(self, ip: str, *extra: str):
        self.keys = Keys("fr3sim")
        port = free_tcp_port()
        cmd = [
            sys.executable,
            "-m",
            "common.app.cli",
            "robot",
            "--driver",
            "franka",
            "--robot-ip",
            ip,
            "--no-realtime",
        ]
        cmd += [*extra, "--scenario", "three-static", "-m", "peer", "-l", f"tcp/127.0.0.1:{port}"]
        cmd += ["--robot-id", self.keys.robot_id]
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.session = zenoh.open(build_config("peer", connect=[f"tcp/127.0.0.1:{port}"]))
        self.states, self.events = [], []
        self.session.declare_subscriber(
            self.keys.robot_state, lambda s: self.states.append(unpack(s.payload.to_bytes()))
        )
        self.session.declare_subscriber(
            self.keys.robot_events, lambda s: self.events.append(unpack(s.payload.to_bytes()))
        )
        self.cmd = self.session.declare_publisher(self.keys.control_cmd)
        deadline = time.monotonic() + 30
        while not self.states and time.monotonic() < deadline and self.proc.poll() is None:
            time.sleep(0.05)
        assert self.states, self.proc.stderr.read() if self.proc.poll() is not None else "no robot/state"

    def drive(self, twist, seconds: float, seq0: int = 0) -> int:
        n = int(seconds * 30)
        for k in range(n):
            now = time.time_ns()
            self.cmd.put(
                pack(
                    {
                        "v": 1,
                        "session": 7,
                        "seq": seq0 + k,
                        "stamp_ns": now,
                        "frame_stamp_ns": now,
                        "twist": list(twist),
                    }
                )
            )
            time.sleep(1 / 30)
        return seq0 + n

    def close(self) -> str:
        self.proc.terminate()
        _, err = self.proc.communicate(timeout=20)
        self.session.close()
        return err


def test_driver_moves_the_camera_as_commanded_and_the_watchdog_stops_it(fr3_sim):
    d = Driver(fr3_sim)
    try:
        p0 = np.array(d.states[-1]["camera"]["p"])
        R0 = quat_to_matrix(d.states[-1]["camera"]["q"])
        d.drive([0.0, 0.0, 0.03, 0.0, 0.0, 0.0], 1.5)  # along the optical axis
        moving = d.states[-1]
        assert moving["watchdog"] == "ok" and moving["counters"]["accepted"] >= 40
        assert moving["camera_twist"][2] == pytest.approx(0.03, abs=0.005)  # reached the commanded speed
        # it moved along its own optical axis (how far depends on how fast the simulator keeps up with the
        # wall clock: franky-sim's 1 kHz physics runs in Python and lags on a loaded machine)
        step = np.array(moving["camera"]["p"]) - p0
        along = step @ R0[:, 2]
        assert along > 0.005 and np.linalg.norm(step - along * R0[:, 2]) < 0.1 * along, step
        deadline = time.monotonic() + 5.0  # no more commands: the watchdog stops the arm (watchdog_s 0.1)
        while time.monotonic() < deadline and d.states[-1]["watchdog"] != "stopped":
            time.sleep(0.05)
        assert any(e["event"] == "watchdog_trip" for e in d.events)
        last = d.states[-1]
        assert last["watchdog"] == "stopped" and max(abs(x) for x in last["dq"]) < 1e-3
        # an over-speed command is rejected by the same gate as the sim's
        d.drive([0.9, 0.0, 0.0, 0.0, 0.0, 0.0], 0.2, seq0=1000)
        assert d.states[-1]["counters"].get("rejected_over_speed", 0) >= 5
    finally:
        err = d.close()
    assert d.proc.returncode == 0, err


def test_dry_run_streams_state_and_never_moves(fr3_sim):
    d = Driver(fr3_sim, "--dry-run")
    try:
        q0 = np.array(d.states[-1]["q"])
        d.drive([0.0, 0.0, 0.05, 0.0, 0.0, 0.0], 1.0)
        last = d.states[-1]
        assert last["driver"] == "franka-dry-run" and last["counters"]["refused_dry_run"] >= 25
        assert np.abs(np.array(last["q"]) - q0).max() < 1e-4
    finally:
        err = d.close()
    assert d.proc.returncode == 0, err
