"""When the 10 Hz MPC (19) is solved and when its plan may be used (step 5 of control_host/core.py).

A solve is started from a frame when one is due (every ``[control.mpc] dt``, or at once after
``replan``). Its plan exists only after the solve time: lockstep holds each outcome for the rig's solve
time (Table I by default, ``common/rig.mpc_solve_s``), so runs are deterministic; realtime (the MPC in
its own process) uses an outcome as soon as it arrives and estimates the solve time as the 80th
percentile of the recent real ones. ``plan_wait_s`` is how far ahead the MPC's features are predicted:
to the first frame after a solve started now can have finished.
"""

from __future__ import annotations

import math

import numpy as np

from control_host.mpc.runner import MpcOutcome, MpcRequest

RECENT_SOLVES = 20  # realtime: solve times kept for the estimate


class MpcSchedule:
    """Submit/collect for an MPC runner (MpcRunner or MpcProcessRunner) on the frame clock."""

    def __init__(self, runner, threaded: bool, solve_s: float, frame_period_s: float, mpc_dt: float):
        self.runner = runner
        self.threaded = threaded  # realtime: the runner's solves take real time
        self.solve_s = solve_s  # lockstep: a plan exists this long after its solve started [s]
        self.frame_period_s = frame_period_s  # [s]
        self.mpc_dt = mpc_dt  # [s] between solves
        self._due_s: float | None = None  # frame time [s] at which the next solve is due
        self._solve_times: list[float] = []  # realtime: recent real solve times [s]
        self._held: list[tuple[float, MpcOutcome]] = []  # lockstep: (exists at [s], outcome), in order

    def replan(self) -> None:
        """Solve on the next frame (the target is back, or the frame was held)."""
        self._due_s = None

    def plan_wait_s(self) -> float:
        """From now until the plan of a solve started now is first used: the first frame after it exists."""
        solve = self.solve_s
        if self.threaded and self._solve_times:
            solve = float(np.percentile(self._solve_times, 80))
        return math.ceil(solve / self.frame_period_s - 1e-6) * self.frame_period_s

    def step(self, t: float, t_now: float, request: MpcRequest) -> MpcOutcome | None:
        """Submit ``request`` if a solve is due at frame time ``t`` [s]; the newest plan that exists at
        ``t_now`` [s], None if none has become usable since the last call."""
        if self._due_s is None or t >= self._due_s - 0.5 * self.frame_period_s:
            self._due_s = t + self.mpc_dt
            self.runner.submit(request)
        return self._poll(t_now)

    def _poll(self, t_now: float) -> MpcOutcome | None:
        result = self.runner.poll()
        if self.threaded:
            if result is not None:
                self._solve_times = (self._solve_times + [result.solve_time_s])[-RECENT_SOLVES:]
            return result
        if result is not None:
            self._held.append((t_now + self.solve_s, result))
        out = None
        while self._held and t_now >= self._held[0][0] - 1e-9:
            out = self._held.pop(0)[1]  # the newest plan that exists by now wins
        return out
