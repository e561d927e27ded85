"""executed_twist (control_host/executed_twist.py): the camera twist the EKF and the CBF's prediction use is
the one the robot measured where robot/state gives it, a robot-side stop is zero, the loop stays
deterministic. Closed loops run the real in-process Simulation and the edge's synthetic pipeline."""

import numpy as np
import pytest

from common.scenario import load_scenario
from common.tags import matrix_to_quat
from control_host.camera_pose import CameraPose, CameraPoseTrack, advance
from control_host.command_timeline import CommandTimeline
from control_host.core import ControlCore
from control_host.executed_twist import MEASURED, MODELLED, executed_timeline, mean_twist
from perception_edge.pipeline import EdgePipeline
from robot_sim.sim import Simulation

SCENARIO = load_scenario("two-static")
R0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # camera looking down


def _state(stamp_ns, R, p, twist, applied, watchdog="ok") -> dict:
    return {
        "stamp_ns": stamp_ns,
        "camera": {"p": list(p), "q": matrix_to_quat(R).tolist()},
        "camera_twist": list(twist),
        "applied_twist": list(applied),
        "watchdog": watchdog,
    }


def test_mean_twist_inverts_the_pose_motion():
    twist = np.array([0.03, -0.02, 0.01, 0.2, -0.1, 0.3])  # [m/s, rad/s]
    p0 = np.array([0.4, 0.1, 0.6])
    R1, p1 = advance(R0, p0, twist, 0.04)
    a = CameraPose(R0, p0, 0, 0, np.zeros(6), np.zeros(6))
    b = CameraPose(R1, p1, 40_000_000, 40_000_000, np.zeros(6), np.zeros(6))
    np.testing.assert_allclose(mean_twist(a, b), twist, atol=1e-9)
    still = CameraPose(R0, p0, 40_000_000, 40_000_000, twist, twist)
    np.testing.assert_array_equal(mean_twist(a, still), np.zeros(6))  # a robot that did not move: zero
    assert mean_twist(a, CameraPose(R1, p1, 40_000_000, -1)) is None  # dead-reckoned: not measured
    assert mean_twist(b, a) is None  # not forward in time


def test_a_watchdog_stop_is_zero_executed_twist():
    """The commands say 2 cm/s; the robot reports its watchdog stopping it: the executed model brakes from
    the measured twist to zero, the command model would keep 2 cm/s."""
    u = np.array([0.02, 0, 0, 0, 0, 0])
    timeline = CommandTimeline(0.002, 0.05)
    for k in range(10):
        timeline.record(k * 0.033, u)
    track = CameraPoseTrack()
    assert track.add_state(_state(300_000_000, R0, [0.4, 0, 0.5], 0.5 * u, u, watchdog="stopping"))
    pose = track.at(300_000_000)
    np.testing.assert_array_equal(pose.applied, np.zeros(6))
    executed, _ = executed_timeline(timeline, pose)
    np.testing.assert_allclose(executed.velocity_at(300_000_000 * 1e-9), 0.5 * u)  # measured, at the state
    assert np.linalg.norm(executed.velocity_at(0.6)) < 1e-4  # then braking to rest
    np.testing.assert_allclose(timeline.velocity_at(0.6), u, atol=1e-6)  # what the command model says
    # tracking: the robot converges to the applied twist it reports
    track.add_state(_state(310_000_000, R0, [0.4, 0, 0.5], 0.5 * u, u))
    tracking, _ = executed_timeline(timeline, track.at(310_000_000))
    np.testing.assert_allclose(tracking.velocity_at(0.6), u, atol=1e-4)  # lag tau = 50 ms from 0.5 u
    assert not track.add_state(_state(320_000_000, R0, [0.4, 0, 0.5], u, [np.nan] * 6))  # counted


def test_a_lagging_host_predicts_with_the_motion_the_states_measured_since_the_capture():
    """Captured at 0.3 s, answered at 0.45 s (a starved host). The commands say 2 cm/s all along; the
    robot/states since the capture say the arm stood still from 0.31 s (braked). The prediction to now
    follows the states: the features stay where they were; the command model alone moves them."""
    u = np.array([0.02, 0, 0, 0, 0, 0])
    timeline = CommandTimeline(0.002, 0.05)
    for k in range(15):
        timeline.record(k * 0.033, u)
    track = CameraPoseTrack()
    p = [0.4, 0.0, 0.5]
    track.add_state(_state(300_000_000, R0, p, u, u))
    track.add_state(_state(440_000_000, R0, p, np.zeros(6), np.zeros(6), watchdog="stopped"))
    pose = track.at(300_000_000)
    latest = track.newest(450_000_000)
    assert latest.source_ns == latest.t_ns == 440_000_000
    assert track.newest(299_000_000) is None
    intr = SCENARIO.intrinsics
    eta = np.array([[600.0, 300.0, 0.5], [700.0, 300.0, 0.5], [700.0, 400.0, 0.5], [600.0, 400.0, 0.5]])
    w = np.zeros((4, 3))
    measured_tl, used = executed_timeline(timeline, pose, latest)
    assert used == 440_000_000
    np.testing.assert_allclose(measured_tl.mean_twist(0.3, 0.44), np.zeros(6), atol=1e-12)
    still = measured_tl.predict(eta, w, 0.3, 0.452, intr)
    # after the newest state: the model restarts from it (stopped: applied zero), nothing moves
    np.testing.assert_allclose(still, eta, atol=1e-9)
    modelled = executed_timeline(timeline, pose)[0].predict(eta, w, 0.3, 0.452, intr)
    assert np.abs(modelled[:, :2] - eta[:, :2]).max() > 5.0  # 3 mm at 0.5 m: ~6 px the arm never moved
    # a newest state no newer than the capture's own changes nothing
    same = executed_timeline(timeline, pose, track.newest(300_000_000))[0].predict(eta, w, 0.3, 0.452, intr)
    np.testing.assert_array_equal(same, modelled)


def test_the_core_says_which_newer_state_its_prediction_used():
    """A frame answered 60 ms after its capture with the states of those 60 ms: the diag names the newest
    one; answered without it (lockstep), the field is absent."""
    sim = Simulation(SCENARIO)
    pipe = EdgePipeline.from_scenario(SCENARIO, "synthetic")
    track = CameraPoseTrack()
    track.add_state(sim.state_message())
    fr = pipe.process(sim.world_message())
    sim.set_command([0.02, 0, 0, 0, 0, 0])
    for _ in range(6):
        sim.step(10)
        track.add_state(sim.state_message())
    now = fr.capture_ns + 60_000_000
    lagging, lockstep = ControlCore(SCENARIO, "hierarchical"), ControlCore(SCENARIO, "hierarchical")
    a = lagging.on_frame(list(fr.records), fr.capture_ns, now, track.at(fr.capture_ns), track.newest(now))
    b = lockstep.on_frame(list(fr.records), fr.capture_ns, now, track.at(fr.capture_ns))
    lagging.close(), lockstep.close()
    assert a.diag.motion_pose_stamp_ns == fr.capture_ns + 60_000_000
    assert "motion_pose_stamp_ns" in a.diag.to_wire() and "motion_pose_stamp_ns" not in b.diag.to_wire()
    assert np.all(np.isfinite(a.twist)) and np.all(np.isfinite(b.twist))


def _loop(frames: int, starve_from: int | None, with_states: bool = True):
    """Closed loop; from frame ``starve_from`` the robot gets no commands (its watchdog stops it) while
    the core keeps answering. -> (outputs, the core's poses, the core)."""
    sim = Simulation(SCENARIO)
    pipe = EdgePipeline.from_scenario(SCENARIO, "synthetic")
    core = ControlCore(SCENARIO, "hierarchical")
    track = CameraPoseTrack()
    track.add_state(sim.state_message())

    def on_step(s):
        if s.steps % 10 == 0:
            track.add_state(s.state_message())

    outputs, poses, occluder_w = [], [], []
    for k in range(frames):
        fr = pipe.process(sim.world_message())
        pose = track.at(fr.capture_ns) if with_states else None
        out = core.on_frame(list(fr.records), fr.capture_ns, fr.capture_ns, pose)
        outputs.append(out)
        poses.append(core.poses.last)
        occluder_w.append(np.abs(core.tracker.get(1).w).max())
        if starve_from is None or k < starve_from:
            sim.set_command(out.twist)
        sim.camera_period_step(on_step)
    core.close()
    return outputs, poses, np.array(occluder_w), sim


@pytest.fixture(scope="module")
def starved():
    return _loop(75, starve_from=45)


def test_the_ekf_is_propagated_with_the_measured_twist(starved):
    outputs, poses, _w, sim = starved
    assert outputs[0].diag.executed_twist_source == MODELLED  # no previous pose yet
    for k in range(1, len(outputs)):
        assert outputs[k].diag.executed_twist_source == MEASURED
        np.testing.assert_array_equal(outputs[k].diag.executed_twist, mean_twist(poses[k - 1], poses[k]))
    assert sim.watchdog.trips == 1 and sim.watchdog.state != "ok"
    moving = np.linalg.norm(outputs[44].diag.executed_twist[:3])
    assert moving > 5e-3  # the arm was moving when it was starved [m/s]
    for out in outputs[60:]:  # ~0.35 s after its stop the robot is at rest, whatever the core sends
        assert np.linalg.norm(out.diag.executed_twist) < 1e-3
        assert np.all(np.isfinite(out.twist)) and np.all(np.isfinite(out.diag.executed_twist))


def test_a_robot_side_stop_does_not_become_occluder_velocity(starved):
    """The static occluder's EKF velocity stays within the CBF's w_error while the robot is stopped with
    the measured twist; with the modelled one (no robot/state) the stop shows up as object motion."""
    _out, _p, w_measured, _sim = starved
    _out2, _p2, w_modelled, _sim2 = _loop(75, starve_from=45, with_states=False)
    w_error = SCENARIO.control.cbf.w_error
    assert w_measured[50:].max() < w_error, w_measured[50:].max()
    assert w_modelled[50:].max() > 2 * w_error, w_modelled[50:].max()


def test_same_inputs_and_states_give_the_same_run(starved):
    outputs, _p, _w, _sim = starved
    again, _p2, _w2, _sim2 = _loop(75, starve_from=45)
    timing = ("mpc_ms", "cbf_ms")  # wall-clock solve times
    for a, b in zip(outputs, again, strict=True):
        np.testing.assert_array_equal(a.twist, b.twist)
        wire_a, wire_b = a.diag.to_wire(), b.diag.to_wire()
        assert {k: v for k, v in wire_a.items() if k not in timing} == {
            k: v for k, v in wire_b.items() if k not in timing
        }
