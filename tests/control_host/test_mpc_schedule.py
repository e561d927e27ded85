"""control_host/mpc_schedule.py: a solve every [control.mpc] dt; lockstep holds each plan for the rig's
solve time; the MPC's prediction horizon reaches the first frame after a plan exists. Real MPC solves."""

from __future__ import annotations

import numpy as np
import pytest

from common.scenario import load_scenario
from control_host.mpc.runner import MpcRequest, MpcRunner, build_mpc
from control_host.mpc_schedule import MpcSchedule

SCENARIO = load_scenario("one-static")
PERIOD = 1.0 / SCENARIO.camera.rate_hz  # [s]


def test_plan_wait_rounds_up_to_the_next_frame():
    for solve_s, frames in ((0.0, 0), (0.001, 1), (PERIOD, 1), (0.024, 1), (PERIOD + 0.001, 2)):
        assert MpcSchedule(None, False, solve_s, PERIOD, 0.1).plan_wait_s() == pytest.approx(frames * PERIOD)


def test_lockstep_holds_each_plan_for_the_solve_time():
    desired = np.asarray(SCENARIO.control.desired_px, dtype=float)
    eta = np.column_stack((desired + 40.0, np.full(4, 0.6)))  # the target off its desired corners
    solve_s = 0.05  # [s]: a plan is usable two frames after its solve started
    schedule = MpcSchedule(MpcRunner(build_mpc(SCENARIO)), False, solve_s, PERIOD, 0.1)
    used = {}  # frame -> capture time [s] of the solve whose plan became usable there
    for k in range(9):
        t = k * PERIOD
        out = schedule.step(t, t, MpcRequest(t, eta, np.zeros((4, 3)), {}, desired))
        if out is not None:
            assert out.success and np.linalg.norm(out.v0) > 0
            used[k] = round(out.t / PERIOD)
    assert used == {2: 0, 5: 3, 8: 6}  # solves every 0.1 s (3 frames), each used 2 frames later
    schedule = MpcSchedule(MpcRunner(build_mpc(SCENARIO)), False, solve_s, PERIOD, 0.1)
    used = {}
    for k in range(5):
        if k == 1:
            schedule.replan()  # e.g. the target came back: solve on this very frame
        t = k * PERIOD
        out = schedule.step(t, t, MpcRequest(t, eta, np.zeros((4, 3)), {}, desired))
        if out is not None:
            used[k] = round(out.t / PERIOD)
    assert used == {2: 0, 3: 1}  # the next regular solve is 0.1 s after the re-plan (frame 4)
