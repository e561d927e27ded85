"""CommandTimeline (control_host/command_timeline.py): the modelled camera twist, exact means, and the
feature prediction against the real MuJoCo arm tracking a late command."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.rig import RigSpec
from common.scenario import load_scenario
from control_host.command_timeline import CommandTimeline
from robot_sim.sim import Simulation


def test_velocity_follows_each_command_late_and_lagged():
    tl = CommandTimeline(command_latency_s=0.002, tracking_tau_s=0.05)
    u = np.array([0.1, 0, 0, 0, 0, 0.2])
    tl.record(1.0, u)
    assert not tl.velocity_at(1.0019).any()  # not yet at the robot
    assert tl.velocity_at(1.002 + 0.05) == pytest.approx(u * (1 - math.exp(-1.0)))
    tl.record(1.1, np.zeros(6))
    v_switch = u * (1 - math.exp(-0.1 / 0.05))
    assert tl.velocity_at(1.102 + 0.05) == pytest.approx(v_switch * math.exp(-1.0))


def test_mean_twist_is_the_exact_integral():
    tl = CommandTimeline(0.0, 0.05)
    tl.record(0.0, np.ones(6))
    tl.record(0.03, -np.ones(6))
    t0, t1 = 0.01, 0.08
    ts = np.linspace(t0, t1, 20001)
    numeric = np.trapezoid([tl.velocity_at(t)[0] for t in ts], ts) / (t1 - t0)
    assert tl.mean_twist(t0, t1)[0] == pytest.approx(numeric, abs=1e-7)
    assert CommandTimeline(0.0, 0.0).mean_twist(-1.0, 0.0).any() == 0  # before any command: still


def test_prediction_matches_the_arm_far_better_than_the_stale_image():
    """Command a twist at t = 0.2 s (it acts 5 ms later, the arm lags ~50 ms); predict the target's
    features from the image at 0.2 s to 0.3 s; compare with the truth at 0.3 s."""
    sc = load_scenario("one-static").replace(rig=RigSpec(command_latency_s=0.005))
    sim = Simulation(sc)
    sim.step(200)
    intr = sc.intrinsics
    uv, z, _ = sim.image_truth()
    eta0 = np.column_stack((uv[0], z[0]))
    twist = np.array([0.08, -0.06, 0.03, 0.1, 0.15, -0.2])
    sim.receive_command(
        {"session": 1, "seq": 1, "stamp_ns": sim.time_ns, "frame_stamp_ns": sim.time_ns, "twist": list(twist)}
    )
    tl = CommandTimeline(0.005, 1.0 / sc.robot.gain)
    tl.record(sim.time_s, twist)
    t0 = sim.time_s
    sim.step(100)
    uv1, z1, _ = sim.image_truth()
    predicted = tl.predict(eta0, np.zeros((4, 3)), t0, sim.time_s, intr)
    err_pred = np.abs(predicted[:, :2] - uv1[0]).max()
    err_stale = np.abs(eta0[:, :2] - uv1[0]).max()
    # naive: the command acting at once, no lag (what the core did before the rig model)
    naive = CommandTimeline(0.0, 0.0)
    naive.record(t0, twist)
    err_naive = np.abs(naive.predict(eta0, np.zeros((4, 3)), t0, sim.time_s, intr)[:, :2] - uv1[0]).max()
    assert err_stale > 5.0, err_stale  # the camera really moved
    # measured: 1.7 px predicted vs 10.9 px stale vs 12.9 px naive (the arm is not exactly first order:
    # its task acceleration is bounded); deterministic in-process physics
    assert err_pred < 0.2 * err_stale and err_pred < 0.2 * err_naive, (err_pred, err_naive, err_stale)
    assert np.abs(predicted[:, 2] - z1[0]).max() < 1e-3  # depth too [m]
