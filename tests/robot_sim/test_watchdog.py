"""The command gate's frame-age check (robot_sim/watchdog.py): a lagging controller cannot keep the arm moving
on frames captured before the features were lost."""

from __future__ import annotations

import numpy as np
import pytest

from common.scenario import load_scenario
from robot_sim.sim import Simulation
from robot_sim.watchdog import CommandGate, max_frame_age_s

MS = 1_000_000  # [ns]
V = (0.05, 0.0, 0.0, 0.0, 0.0, 0.1)  # [m/s, rad/s]


def _cmd(seq: int, stamp_ns: int, frame_stamp_ns: int, twist=V) -> dict:
    return {
        "session": 7,
        "seq": seq,
        "stamp_ns": stamp_ns,
        "frame_stamp_ns": frame_stamp_ns,
        "twist": list(twist),
    }


def test_a_fresh_command_from_a_stale_frame_is_rejected():
    g = CommandGate(0.5, 1.5, stale_s=0.1, max_frame_age_s=0.161)
    now = 10**10
    assert g.accept(_cmd(1, now, now - 161 * MS), now)[1] is None  # exactly at the limit: obeyed
    assert g.accept(_cmd(2, now, now - 162 * MS), now)[1] == "stale_frame"
    # a stop is never stale: the control host commands zero with the last frame it had
    assert g.accept(_cmd(3, now, now - 900 * MS, twist=(0.0,) * 6), now)[1] is None
    # the rejected command did not consume its seq: seq 2 is still older than the accepted 3
    assert g.accept(_cmd(2, now, now), now)[1] == "old_seq"
    assert g.counters == {"accepted": 2, "rejected_stale_frame": 1, "rejected_old_seq": 1}
    # a bare gate (no limit) takes any frame age
    assert CommandGate(0.5, 1.5).accept(_cmd(1, now, 0), now)[1] is None


def test_the_limit_is_the_rigs_edge_latency_plus_the_budget():
    sc = load_scenario("three-static")
    assert max_frame_age_s(sc.robot, sc.rig) == pytest.approx(0.075 + 3 * 0.002 + sc.robot.frame_age_budget_s)
    ideal = sc.with_rig("ideal")
    assert max_frame_age_s(ideal.robot, ideal.rig) == pytest.approx(sc.robot.frame_age_budget_s)


def _lagging_controller(sim: Simulation, last_frame_ns: int, until_ns: int) -> float | None:
    """Frames are captured every 33 ms until ``last_frame_ns``; the controller keeps answering the newest one
    it has, 1 ms after each 10 ms tick, with a fresh stamp (a host that lags behind its input). -> sim time
    of the watchdog trip [s] (None: none)."""
    seq = 0
    while sim.time_ns < until_ns:
        if sim.time_ns % (10 * MS) == MS:
            seq += 1
            frame = min(sim.time_ns - sim.time_ns % (33 * MS), last_frame_ns)
            sim.handle_command(_cmd(seq, sim.stamp_ns(), frame))
        sim.step(1)
        trip = next((e for e in sim.events if e["event"] == "watchdog_trip"), None)
        if trip is not None:
            return trip["t"]
    return None


def test_the_arm_stops_within_frame_age_plus_watchdog_of_the_last_frame():
    sc = load_scenario("three-static")
    sim = Simulation(sc)
    last_frame_ns = 33 * MS * 15  # 0.495 s
    trip_s = _lagging_controller(sim, last_frame_ns, 3000 * MS)
    limit_s = max_frame_age_s(sc.robot, sc.rig)
    assert trip_s is not None
    # the last obeyed command came within 10 ms (one answer period) before the frame aged out
    assert (
        last_frame_ns * 1e-9 + limit_s - 0.011
        <= trip_s - sc.robot.watchdog_s
        <= last_frame_ns * 1e-9 + limit_s
    )
    assert sim.counters()["rejected_stale_frame"] > 0
    assert np.all(np.isfinite(sim.data.qpos[:7]))


def test_without_the_frame_age_check_the_lagging_controller_keeps_the_arm_moving():
    sim = Simulation(load_scenario("three-static"))
    sim.gate.max_frame_age_ns = None  # the gate as it was: only the send stamp is checked
    assert _lagging_controller(sim, 33 * MS * 15, 3000 * MS) is None
    assert sim.watchdog.state == "ok" and np.linalg.norm(sim.controller.measured_cam[:3]) > 0.03
