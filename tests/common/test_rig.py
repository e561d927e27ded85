"""The rig model (common/rig.py): the [rig] table, its presets and seeded draws, and where it acts:
the edge's noise and publish stamps (perception_edge/delay.py, pipeline.py), the robot's command latency
and mount error (robot_sim/sim.py), the 24-byte feature attachment."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest

from common.errors import DecodeError, InvalidArgumentError, ScenarioError
from common.rig import (
    IDEAL_RIG,
    EdgeLatency,
    RigSpec,
    controller_intrinsics,
    mount_error,
    mpc_solve_s,
    twist_through_mount,
)
from common.scenario import load_scenario, scenario_from_dict
from common.wire.features import TagRecord, attachment_published_ns, decode_attachment, encode_attachment
from perception_edge.delay import DelayedPublisher
from perception_edge.noise import FeatureNoise
from robot_sim.sim import Simulation


def test_rig_table_presets_and_errors():
    assert load_scenario("three-static").rig == RigSpec()  # shipped scenarios run the hardware rig
    rig = scenario_from_dict({"name": "x", "rig": {"preset": "ideal", "corner_noise_px": 0.3}}).rig
    assert rig == IDEAL_RIG.__class__(**{**IDEAL_RIG.__dict__, "corner_noise_px": 0.3})
    assert scenario_from_dict({"name": "x", "rig": {"mpc_solve": 0.03}}).rig.mpc_solve == 0.03
    for bad, key in (
        ({"latency": 1}, "rig.latency"),
        ({"preset": "lab"}, "rig.preset"),
        ({"mpc_solve": "fast"}, "rig.mpc_solve"),
        ({"edge_latency_s": -0.01}, "rig.edge_latency_s"),
        ({"corner_noise_px": float("nan")}, "rig.corner_noise_px"),
        ({"command_latency_s": 2.0}, "rig.edge_latency_s"),
    ):
        with pytest.raises(ScenarioError) as ei:
            scenario_from_dict({"name": "x", "rig": bad})
        assert key in str(ei.value), (bad, str(ei.value))


def test_table1_solve_times_and_seeded_scenario():
    rig = RigSpec()
    assert mpc_solve_s(rig, 1, False) == pytest.approx(0.023721)
    assert mpc_solve_s(rig, 3, False) == pytest.approx(0.041338)
    assert mpc_solve_s(rig, 3, True) == pytest.approx(0.042515)
    sc = load_scenario("dynamic")
    a, b = sc.with_seed(5), sc.with_seed(6)
    drag = [t.id for t in sc.occluders if t.motion.type == "drag"]
    assert drag and a.seed == 5
    seeds_a = {t.id: t.motion.seed for t in a.occluders}
    assert seeds_a == {t.id: t.motion.seed for t in sc.with_seed(5).occluders}  # reproducible
    assert all(seeds_a[i] != {t.id: t.motion.seed for t in b.occluders}[i] for i in drag)


def test_calibration_and_mount_draws_are_seeded_and_sized():
    intr = load_scenario("three-static").intrinsics
    rig = RigSpec()
    fx = np.array([controller_intrinsics(intr, rig, s).fx / intr.fx - 1.0 for s in range(400)])
    assert controller_intrinsics(intr, rig, 3) == controller_intrinsics(intr, rig, 3)
    assert controller_intrinsics(intr, IDEAL_RIG, 3) == intr
    assert 0.008 < fx.std() < 0.012 and abs(fx.mean()) < 0.002  # 1 % relative, as specified
    R, p = mount_error(rig, 4)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.norm(p) < 0.02
    assert mount_error(IDEAL_RIG, 4) is None


def test_twist_through_mount_is_the_rigid_body_velocity():
    """Move a rigid body for dt with the believed frame's twist; compare the true frame's displacement."""
    R, p = mount_error(RigSpec(mount_rotation_error_deg=5.0, mount_translation_error_m=0.05), 1)
    tw = np.array([0.1, -0.05, 0.02, 0.3, -0.2, 0.4])
    true = twist_through_mount(tw, (R, p))
    dt = 1e-6
    # believed frame C' at (R, p) in C; the body rotates by omega_C dt about C' origin and C' moves v_C' dt
    w_c = R @ tw[3:]
    origin_of_c_after = R @ tw[:3] * dt + (np.eye(3) + dt * np.cross(np.eye(3), w_c)) @ (-p) + p
    assert np.allclose(true[:3], origin_of_c_after / dt, atol=1e-5)
    assert np.allclose(true[3:], w_c)


def test_edge_latency_jitter_and_feature_noise():
    lat = EdgeLatency(RigSpec(), 2)
    xs = np.array([lat.next_s() for _ in range(3000)])
    assert abs(xs.mean() - 0.075) < 3e-4 and 0.0015 < xs.std() < 0.0025
    assert xs.min() >= 0.075 - 3 * 0.002 - 1e-12 and xs.max() <= 0.075 + 3 * 0.002 + 1e-12
    rec = TagRecord.from_arrays(
        0, 7, [[100, 100], [200, 100], [200, 200], [100, 200]], [0, 0, 0.8], [0, 0, 0, 1]
    )
    noise = FeatureNoise(RigSpec(), 3)
    out = [noise.apply([rec])[0] for _ in range(2000)]
    dc = np.array([np.asarray(r.corners) - np.asarray(rec.corners) for r in out])
    dz = np.array([r.position[2] / 0.8 - 1.0 for r in out])
    assert 0.47 < dc.std() < 0.53 and 0.009 < dz.std() < 0.011
    assert all(r.capture_ns == 7 and r.quaternion == rec.quaternion for r in out)
    assert FeatureNoise(IDEAL_RIG, 3).apply([rec])[0] == rec


def test_attachment_carries_the_publish_time():
    att = encode_attachment(4, 1000, 76_000_000)
    assert (
        len(att) == 24 and decode_attachment(att) == (4, 1000) and attachment_published_ns(att) == 76_000_000
    )
    assert attachment_published_ns(encode_attachment(4, 1000)) is None
    with pytest.raises(InvalidArgumentError):
        encode_attachment(4, 1000, 999)  # published before captured
    with pytest.raises(DecodeError):  # a corrupt 24-byte attachment that says so
        decode_attachment(struct.pack("<QQQ", 1, 1000, 999))


def test_delayed_publisher_stamps_in_lockstep_and_waits_in_realtime():
    got = []
    lock = DelayedPublisher(EdgeLatency(RigSpec(edge_latency_jitter_s=0.0), 0), "lockstep")
    lock.submit(1_000, got.append)
    assert got == [1_000 + 75_000_000]
    rt = DelayedPublisher(EdgeLatency(RigSpec(edge_latency_s=0.05, edge_latency_jitter_s=0.0), 0), "realtime")
    sent = []
    t0 = time.time_ns()
    for k in range(3):  # pipelined: three frames 10 ms apart are all in flight at once
        rt.submit(t0 + k * 10_000_000, lambda ns, k=k: sent.append((k, ns)))
    deadline = time.monotonic() + 2.0
    while len(sent) < 3 and time.monotonic() < deadline:
        time.sleep(0.005)
    rt.close()
    assert [k for k, _ in sent] == [0, 1, 2]
    for k, ns in sent:
        assert ns >= t0 + k * 10_000_000 + 50_000_000  # never before its due time


def test_robot_applies_a_command_command_latency_after_its_stamp():
    sc = load_scenario("one-static").replace(rig=RigSpec(command_latency_s=0.005))
    sim = Simulation(sc)
    sim.step(10)  # t = 10 ms
    cmd = {
        "session": 1,
        "seq": 1,
        "stamp_ns": sim.time_ns,
        "frame_stamp_ns": 0,
        "twist": [0.05, 0, 0, 0, 0, 0],
    }
    sim.receive_command(cmd)
    assert sim.last_applied is None
    sim.step(5)  # t = 15 ms: due now, taken up by the next physics step
    assert sim.last_applied is None and not sim.controller.twist_cam.any()
    sim.step(1)
    assert sim.last_applied["applied_ns"] == sim.last_applied["stamp_ns"] + 5_000_000
    assert sim.controller.twist_cam[0] != 0.0
