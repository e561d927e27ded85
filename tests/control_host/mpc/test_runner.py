"""The realtime MPC worker process: answers requests, latest wins, never blocks, leaves no process behind."""

import time

import numpy as np

from common.scenario import load_scenario
from control_host.mpc.runner import MpcProcessRunner, MpcRequest


def _request(t: float, shift_px: float) -> MpcRequest:
    sc = load_scenario("one-static")
    desired = np.asarray(sc.control.desired_px, dtype=float)
    target = np.column_stack((desired + shift_px, np.full(4, 0.8)))  # (4,3) eta_bar [px, px, m]
    return MpcRequest(t, target, np.zeros((4, 3)), {}, desired)


def test_worker_solves_and_closes_cleanly():
    runner = MpcProcessRunner(load_scenario("one-static"))
    try:
        assert runner.wait_ready(timeout_s=240.0)
        t0 = time.perf_counter()
        runner.submit(_request(0.0, 40.0))
        assert time.perf_counter() - t0 < 0.05  # submit never waits for the solve
        out = None
        deadline = time.monotonic() + 30.0
        while out is None and time.monotonic() < deadline:
            out = runner.poll()
            time.sleep(0.005)
        assert out is not None and out.success and not out.fallback
        assert np.all(np.isfinite(out.v0))
        # features 40 px right/down of the goal: the camera must move to bring them back (non-zero twist)
        assert np.linalg.norm(out.v0) > 1e-4
        # latest wins: two quick requests give at most one result per solve, the newest last
        runner.submit(_request(1.0, 30.0))
        runner.submit(_request(2.0, 20.0))
        seen = []
        deadline = time.monotonic() + 30.0
        while (not seen or seen[-1].t != 2.0) and time.monotonic() < deadline:
            r = runner.poll()
            if r is not None:
                seen.append(r)
            time.sleep(0.005)
        assert seen and seen[-1].t == 2.0
    finally:
        runner.close()
    assert not runner.alive
