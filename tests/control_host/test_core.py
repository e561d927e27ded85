"""ControlCore (transport-free): determinism, finiteness, target loss, non-finite input, stale frames.

Frames come from the real in-process Simulation and the edge's synthetic pipeline (true projections).
"""

import dataclasses
import math

import numpy as np
import pytest

from common.modes import Controller
from common.scenario import load_scenario
from common.wire.features import TagRecord
from control_host.core import ControlCore
from perception_edge.pipeline import EdgePipeline
from robot_sim.sim import Simulation

SCENARIO = load_scenario("two-static")
FRAME_NS = int(round(1e9 / SCENARIO.camera.rate_hz))


def _closed_loop(controller: str, frames: int):
    """Run the loop in-process; returns the inputs fed to the core and its outputs."""
    sim = Simulation(SCENARIO)
    pipe = EdgePipeline.from_scenario(SCENARIO, "synthetic")
    core = ControlCore(SCENARIO, controller)
    inputs, outputs = [], []
    for _ in range(frames):
        fr = pipe.process(sim.world_message())
        out = core.on_frame(list(fr.records), fr.capture_ns, fr.capture_ns)
        inputs.append((list(fr.records), fr.capture_ns))
        outputs.append(out)
        sim.set_command(out.twist)
        sim.camera_period_step()
    core.close()
    return inputs, outputs


@pytest.fixture(scope="module")
def hierarchical_run():
    return _closed_loop("hierarchical", 45)


def _finite(x) -> bool:
    if isinstance(x, dict):
        return all(_finite(v) for v in x.values())
    if isinstance(x, (list, tuple)):
        return all(_finite(v) for v in x)
    if isinstance(x, float):
        return math.isfinite(x)
    return True


def test_same_inputs_give_the_same_commands(hierarchical_run):
    inputs, outputs = hierarchical_run
    replay = ControlCore(SCENARIO, "hierarchical")
    again = [replay.on_frame(recs, cap, cap) for recs, cap in inputs]
    replay.close()
    for a, b in zip(outputs, again, strict=True):
        assert np.array_equal(a.twist, b.twist)
        assert a.flags == b.flags
    assert sum(o.diag.mpc_ms is not None for o in outputs) == 15  # 10 Hz of 30 Hz frames


def test_every_output_is_finite_and_within_robot_limits(hierarchical_run):
    _inputs, outputs = hierarchical_run
    moved = 0
    for out in outputs:
        assert out.publish
        assert np.all(np.isfinite(out.twist))
        assert np.linalg.norm(out.twist[:3]) < SCENARIO.robot.max_linear_speed
        assert np.linalg.norm(out.twist[3:]) < SCENARIO.robot.max_angular_speed
        assert _finite(out.diag.to_wire())
        assert set(out.diag.h) == {str(t.id) for t in SCENARIO.occluders}
        moved += np.linalg.norm(out.twist) > 1e-4
    assert moved > len(outputs) // 2  # it does servo


@pytest.mark.parametrize("controller", Controller.values())
def test_lost_target_is_predicted_then_zero(hierarchical_run, controller):
    inputs, _ = hierarchical_run
    core = ControlCore(SCENARIO, controller)
    recs, cap = inputs[0]
    out = core.on_frame(recs, cap, cap)
    without_target = [r for r in recs if r.tag_id != 0]
    timeout_ns = SCENARIO.control.estimator.target_timeout_s * 1e9
    k, saw_predicted = 1, False
    while k * FRAME_NS <= timeout_ns + 2 * FRAME_NS:
        out = core.on_frame(without_target, cap + k * FRAME_NS, cap + k * FRAME_NS)
        if k * FRAME_NS < timeout_ns - FRAME_NS:
            assert "target_predicted" in out.flags
            saw_predicted = True
        k += 1
    core.close()
    assert saw_predicted
    assert "target_lost" in out.flags
    assert np.array_equal(out.twist, np.zeros(6))


def test_non_finite_record_gives_zero_and_a_flag(hierarchical_run):
    inputs, _ = hierarchical_run
    core = ControlCore(SCENARIO, "ibvs")
    recs, cap = inputs[0]
    assert np.linalg.norm(core.on_frame(recs, cap, cap).twist) > 0
    bad = dataclasses.replace(recs[0], corners=((math.nan, 1.0),) + tuple(recs[0].corners[1:]))
    out = core.on_frame([bad, *recs[1:]], cap + FRAME_NS, cap + FRAME_NS)
    assert "nonfinite_input" in out.flags
    assert np.array_equal(out.twist, np.zeros(6))
    assert np.array_equal(core.last_twist, np.zeros(6))  # the EKF is told the truth: zero was sent
    bad_pose = dataclasses.replace(recs[0], position=(0.0, 0.0, math.inf))
    out = core.on_frame([bad_pose], cap + 2 * FRAME_NS, cap + 2 * FRAME_NS)
    assert "nonfinite_input" in out.flags and np.array_equal(out.twist, np.zeros(6))
    core.close()


def test_stale_and_out_of_order_frames_are_dropped(hierarchical_run):
    inputs, _ = hierarchical_run
    core = ControlCore(SCENARIO, "ibvs")
    (recs, cap), (recs2, cap2) = inputs[1], inputs[2]
    stale_ns = int(SCENARIO.control.estimator.stale_frame_s * 1e9)
    out = core.on_frame(recs, cap, cap + stale_ns + 1)
    assert not out.publish and out.flags == ("stale_frame",)
    assert core.on_frame(recs2, cap2, cap2).publish
    old = core.on_frame(recs, cap, cap2)
    assert not old.publish and old.flags == ("out_of_order",)
    core.close()


def test_unknown_tags_are_ignored_and_flagged(hierarchical_run):
    inputs, _ = hierarchical_run
    recs, cap = inputs[0]
    stranger = TagRecord.from_arrays(
        42, cap, np.asarray(recs[0].corners) + 5.0, recs[0].position, recs[0].quaternion
    )
    core = ControlCore(SCENARIO, "ibvs")
    ref = ControlCore(SCENARIO, "ibvs")
    out = core.on_frame([*recs, stranger], cap, cap)
    assert "unknown_tag:42" in out.flags
    np.testing.assert_array_equal(out.twist, ref.on_frame(recs, cap, cap).twist)


def test_rejects_unknown_controller():
    with pytest.raises(ValueError, match="controller"):
        ControlCore(SCENARIO, "pid")


def test_late_frames_are_predicted_to_now_in_realtime(hierarchical_run):
    inputs, _ = hierarchical_run
    (r0, c0), (r1, c1) = inputs[0], inputs[1]
    on_time, late = ControlCore(SCENARIO, "ibvs"), ControlCore(SCENARIO, "ibvs")
    for core in (on_time, late):
        assert np.linalg.norm(core.on_frame(r0, c0, c0).twist) > 0  # a non-zero command is being applied
    a = on_time.on_frame(r1, c1, c1)
    b = late.on_frame(r1, c1, c1 + 50_000_000)  # processed 50 ms after capture
    assert a.diag.latency_ms == 0.0 and b.diag.latency_ms == pytest.approx(50.0)
    assert b.publish and not np.allclose(a.twist, b.twist)
    assert b.diag.predicted_ms == pytest.approx(50.0 + 1e3 * SCENARIO.rig.command_latency_s)
    # how well the prediction matches the real arm: tests/control_host/test_command_timeline.py


def test_the_sent_twist_is_the_twist_the_cbf_certified():
    """Every CBF row the filter kept (slack 0) holds at the twist actually sent, and the sent twist is the
    filter's output: the robot's speed limits are rows of the QP, nothing rescales the command after it
    (the old post-QP rescale into the limits broke active rows whenever it fired). Tight robot limits
    (2 cm/s, 0.1 rad/s) make the limits bind while occluders are near."""
    sc = load_scenario("three-static")
    sc = sc.replace(robot=dataclasses.replace(sc.robot, max_linear_speed=0.02, max_angular_speed=0.1))
    sim = Simulation(sc)
    pipe = EdgePipeline.from_scenario(sc, "synthetic")
    core = ControlCore(sc, "ibvs-cbf")
    results = []
    filt = core.cbf.filter

    def keep(*a, **k):
        results.append(filt(*a, **k))
        return results[-1]

    core.cbf.filter = keep
    checked = bound = 0
    for _ in range(150):
        fr = pipe.process(sim.world_message())
        out = core.on_frame(list(fr.records), fr.capture_ns, fr.capture_ns)
        res = results[-1] if results else None
        if res is not None and not res.nonfinite and "target_lost" not in out.flags:
            np.testing.assert_array_equal(out.twist, res.v_cbf)  # nothing but a stop changes it
            for j, p1 in res.psi1.items():
                if res.slack.get(j, 0.0) == 0.0:  # a kept row of (37)
                    lhs = res.psi0[j] + float(p1 @ out.twist) - res.margin[j]
                    assert lhs >= -1e-6 * max(1.0, float(np.linalg.norm(p1))), (j, lhs)
                    checked += 1
            bound += "cbf_bounded" in out.flags
        assert np.linalg.norm(out.twist[:3]) <= 0.02 and np.linalg.norm(out.twist[3:]) <= 0.1
        sim.set_command(out.twist)
        sim.camera_period_step()
    core.close()
    assert checked > 100 and bound > 0  # rows were checked while the limits bound the QP


def test_object_map_anchors_in_the_world_and_reanchors_from_dead_reckoning():
    """Without robot/state the map runs in a dead-reckoned frame (diag says so); when poses arrive it is moved
    into the world frame: the anchored tag centres then match the scenario's within 1 cm. A target hidden
    for a few frames is predicted in 3D through the camera motion, within 1 px of its true image."""
    from control_host.camera_pose import CameraPoseTrack

    # the map's geometry, so without the rig's calibration error and feature noise (tests/common/test_rig.py)
    ideal = SCENARIO.with_rig("ideal")
    sim = Simulation(ideal)
    pipe = EdgePipeline.from_scenario(ideal, "synthetic")
    core = ControlCore(ideal, "hierarchical")
    track = CameraPoseTrack()
    track.add_state(sim.state_message())

    def on_step(s):
        if s.steps % 10 == 0:
            track.add_state(s.state_message())

    for k in range(40):
        fr = pipe.process(sim.world_message())
        recs = list(fr.records)
        pose = track.at(fr.capture_ns) if k >= 20 else None
        hide = 30 <= k < 36
        out = core.on_frame(
            [r for r in recs if not (hide and r.tag_id == 0)], fr.capture_ns, fr.capture_ns, pose
        )
        assert (out.diag.camera_pose_stamp_ns == -1) == (k < 20)
        if hide:
            assert "target_predicted" in out.flags and out.diag.unseen == {"0": "missed"}
            uv, _z, _d = sim.image_truth()
            pred = core.object_map.predict({}, core.poses.last, fr.capture_ns * 1e-9, exact=(0,))[0]
            assert np.abs(pred.eta_bar[:, :2] - uv[0]).max() < 1.0
        sim.set_command(out.twist)
        sim.camera_period_step(on_step)
    core.close()
    moved = np.linalg.norm(track.at(sim.stamp_ns()).p_wc - core.object_map._objects[1].kf.x[:3, 0])
    assert moved > 0.2  # sanity: the tag is well away from the camera
    for tag in SCENARIO.occluders:
        anchored = core.object_map._objects[tag.id].kf.x[:3, 0]
        assert np.linalg.norm(anchored - np.asarray(tag.position)) < 0.01, tag.id


@pytest.mark.parametrize("controller", ["hierarchical", "ibvs"])
def test_repeated_target_or_occluder_id_holds_still_then_servoing_resumes(hierarchical_run, controller):
    inputs, _ = hierarchical_run
    # ideal rig: the MPC's plan exists at once (under the hardware rig it acts after its Table I solve time)
    core = ControlCore(SCENARIO.with_rig("ideal"), controller)
    (recs, cap), (recs2, cap2), (recs3, cap3) = inputs[0], inputs[1], inputs[2]
    assert np.linalg.norm(core.on_frame(recs, cap, cap).twist) > 0
    target = next(r for r in recs2 if r.tag_id == SCENARIO.target.id)
    twin = dataclasses.replace(target, corners=tuple((u + 60.0, v) for u, v in target.corners))
    out = core.on_frame([*recs2, twin], cap2, cap2)  # a second tag with the target's id
    assert out.publish and np.array_equal(out.twist, np.zeros(6))
    assert "duplicate_target" in out.flags and out.diag.duplicate_ids == (SCENARIO.target.id,)
    assert core.duplicate_frames == 1 and np.array_equal(core.last_twist, np.zeros(6))
    occluder = next(r for r in recs3 if r.tag_id != SCENARIO.target.id)
    out = core.on_frame([*recs3, occluder], cap3, cap3)  # an ambiguous occluder: no safety guarantee
    assert np.array_equal(out.twist, np.zeros(6)) and f"duplicate_occluder:{occluder.tag_id}" in out.flags
    assert core.duplicate_frames == 2
    (recs4, cap4) = inputs[3]
    out = core.on_frame(recs4, cap4, cap4)  # one target again: servoing resumes
    assert not any(f.startswith("duplicate") for f in out.flags) and np.linalg.norm(out.twist) > 0
    core.close()
