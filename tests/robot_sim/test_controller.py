"""Velocity tracking (tau = C dq + G + D J^+ (...)), saturation, watchdog stop, command rejection."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from common.scenario import load_scenario
from common.wire import protocol
from robot_sim.model import DQ_MAX, Q_MAX, Q_MIN, TAU_MAX
from robot_sim.sim import Simulation
from robot_sim.watchdog import CommandGate


def _rodrigues(w) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = np.asarray(w) / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def drive(sim: Simulation, V, steps: int) -> None:
    """Command V every 10 ms (a controller at 100 Hz keeps the 100 ms watchdog fed) for ``steps`` ms."""
    for _ in range(steps // 10):
        assert sim.set_command(V)
        sim.step(10)


# the shipped scenarios' start (camera at (0.45, 0.08, 0.50) m looking along world +x), fixed here so that
# tuning the scenario files does not change what these tests exercise
Q_START = (0.169, -0.056, 0.267, -2.6327, 0.5049, 4.2014, 2.1085)


@pytest.fixture
def sim():
    sc = load_scenario("one-static")
    return Simulation(sc.replace(robot=dataclasses.replace(sc.robot, q0=Q_START)))


@pytest.mark.parametrize(
    "twist",
    [
        (0.05, -0.03, 0.02, 0.0, 0.1, -0.1),  # mixed
        (0.0, 0.0, 0.08, 0.0, 0.0, 0.0),  # along the optical axis
        (0.0, 0.0, 0.0, -0.2, 0.0, 0.3),  # pure rotation
    ],
)
def test_constant_twist_is_tracked_within_2_percent(sim, twist):
    V = np.array(twist)
    drive(sim, V, 300)  # transient: K = 20 1/s -> e^-6 after 0.3 s
    p0, R0 = sim.camera_pose()
    worst = 0.0
    for _ in range(1200):
        sim.set_command(V)
        sim.step(1)
        worst = max(worst, np.linalg.norm(sim.controller.measured_cam - V) / np.linalg.norm(V))
    assert worst < 0.02
    # and the camera really moved that way: integrate the ideal camera kinematics independently
    # (p' = R v, R' = R [omega]x, twist in the camera frame) over the same 1.2 s and compare poses
    p, R = p0.copy(), R0.copy()
    for _ in range(1200):
        p = p + R @ V[:3] * 1e-3
        R = R @ _rodrigues(V[3:] * 1e-3)
    p1, R1 = sim.camera_pose()
    assert np.linalg.norm(p1 - p) < 0.02 * max(np.linalg.norm(V[:3]) * 1.2, 0.01)
    angle = math.acos(min(1.0, (np.trace(R.T @ R1) - 1.0) / 2.0))
    assert angle < 0.02 * max(np.linalg.norm(V[3:]) * 1.2, 0.01)


def test_twist_tracking_error_decays_after_a_step(sim):
    V = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    errs = []
    for _ in range(10):
        drive(sim, V, 20)
        errs.append(np.linalg.norm(sim.controller.measured_cam - V) / 0.1)
    # first order with K = 20 1/s: e(t) ~ exp(-20 t) (one step of measurement lag)
    assert errs[0] == pytest.approx(math.exp(-20 * 0.019), rel=0.1)
    assert errs[4] == pytest.approx(math.exp(-20 * 0.099), rel=0.15)
    assert errs[-1] < 0.02


def test_joint_and_torque_limits_hold_when_commanded_into_a_limit(sim):
    # spin about the optical axis: joint 7 runs into its limit band after ~1 s, is weighted down there and
    # the other joints take over what they can; limits, speeds and torques hold throughout
    V = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    q_lo, q_hi, tau_max, dq_max = np.inf, -np.inf, 0.0, 0.0
    for k in range(3000):
        sim.set_command(V)
        sim.step(1)
        if k == 300:  # before any limit: tracked
            assert sim.controller.measured_cam[5] == pytest.approx(1.0, abs=0.02)
        q = sim.data.qpos[:7]
        q_lo, q_hi = min(q_lo, float(np.min(q - Q_MIN))), max(q_hi, float(np.max(q - Q_MAX)))
        tau_max = max(tau_max, float(np.max(np.abs(sim.controller.tau) / TAU_MAX)))
        dq_max = max(dq_max, float(np.max(np.abs(sim.data.qvel[:7]) / DQ_MAX)))
    assert q_lo >= 0.0 and q_hi <= 0.0
    assert tau_max <= 1.0 and dq_max <= 1.0
    assert Q_MAX[6] - 0.3 < sim.data.qpos[6] < Q_MAX[6]  # joint 7 went into its limit band, not past it
    assert abs(sim.data.qvel[6]) < 0.2  # and is (almost) stopped there


def test_singular_stretch_degrades_smoothly(sim):
    # drive the camera away from the base until the arm is stretched out: no violent motion, bounded speeds
    V = np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0])  # along the optical axis = world +x (away from the base)
    speed, spin = [], []
    for _ in range(4000):
        sim.set_command(V)
        sim.step(1)
        speed.append(np.linalg.norm(sim.controller.measured_cam[:3]))
        spin.append(np.linalg.norm(sim.controller.measured_cam[3:]))
    assert max(spin) < 0.25  # no rotation was commanded: at most the 0.2 rad/s speed-cap margin
    assert max(speed) < 0.35  # never much faster than commanded, also while crossing the singular region
    assert speed[-1] < 0.1  # at the workspace boundary it has slowed down
    assert np.all(np.abs(sim.data.qvel[:7]) < DQ_MAX)


def test_watchdog_decelerates_to_zero_and_holds(sim):
    V = np.array([0.1, 0.05, 0.0, 0.0, 0.0, 0.2])
    drive(sim, V, 290)
    assert sim.set_command(V)
    t_last = sim.time_s  # last valid command
    assert sim.watchdog.state == "ok"
    dq_prev = sim.data.qvel[:7].copy()
    max_decel = 0.0
    while sim.watchdog.state != "stopped" and sim.time_s < t_last + 2.0:
        sim.step(1)
        max_decel = max(max_decel, float(np.max(np.abs(sim.data.qvel[:7] - dq_prev))) / 1e-3)
        dq_prev = sim.data.qvel[:7].copy()
    assert sim.watchdog.trips == 1
    trip = next(e for e in sim.events if e["event"] == "watchdog_trip")
    assert trip["t"] == pytest.approx(t_last + 0.1, abs=1.5e-3)
    assert sim.watchdog.state == "stopped"
    assert max_decel < 10.0  # FR3 joint acceleration limit [rad/s^2]
    q_stop = sim.data.qpos[:7].copy()
    sim.step(500)  # holding
    assert np.max(np.abs(sim.data.qpos[:7] - q_stop)) < 1e-3
    assert sim.state_message()["applied_twist"] == [0.0] * 6
    # a new valid command resumes tracking
    assert sim.set_command(V)
    assert sim.watchdog.state == "ok"


def test_invalid_twists_are_counted_never_applied(sim):
    for bad in (
        [math.nan, 0, 0, 0, 0, 0],
        [0, 0, 0, 0, math.inf, 0],
        [0.6, 0, 0, 0, 0, 0],
        [0, 0, 0, 0, 0, 2.0],
    ):
        assert not sim.set_command(bad)
    sim.step(50)
    c = sim.counters()
    assert c["rejected_non_finite"] == 2 and c["rejected_over_speed"] == 2 and c["accepted"] == 0
    assert sim.watchdog.state == "stopped" and np.max(np.abs(sim.data.qvel[:7])) < 1e-3


def _cmd(session=1, seq=1, stamp=10**9, twist=(0.01, 0, 0, 0, 0, 0)):
    return {
        "v": 1,
        "session": session,
        "seq": seq,
        "stamp_ns": stamp,
        "frame_stamp_ns": stamp,
        "twist": list(twist),
    }


def test_command_gate_reasons():
    g = CommandGate(0.5, 1.5, stale_s=0.1, future_s=0.05)
    now = 10**9
    assert g.accept(_cmd(seq=1), now)[1] is None
    assert g.accept(_cmd(seq=1), now)[1] == "old_seq"
    assert g.accept(_cmd(seq=0), now)[1] == "old_seq"
    assert g.accept(_cmd(seq=2), now)[1] is None
    assert g.accept(_cmd(session=2, seq=1), now)[1] is None  # controller restart: new session
    assert g.accept(_cmd(seq=5, stamp=now - 200_000_000), now)[1] == "stale"
    assert g.accept(_cmd(seq=6, stamp=now + 100_000_000), now)[1] == "future"
    assert g.accept(_cmd(seq=7, twist=(0, 0, 0, 1.6, 0, 0)), now)[1] == "over_speed"
    assert g.accept(_cmd(seq=8, twist=(0, 0, 0)), now)[1] == "bad_field"
    assert g.accept({**_cmd(seq=9), "seq": "9"}, now)[1] == "bad_field"
    assert g.accept_payload(b"\x00\x01garbage", now)[1] in ("bad_msgpack", "not_a_map")
    assert g.accept_payload(protocol.pack({"session": 1}), now)[1] == "missing_field"
    assert g.counters["accepted"] == 3
    assert g.counters["rejected_old_seq"] == 2 and g.counters["rejected_stale"] == 1
