"""The MPC runners: synchronous (lockstep) or in its own process (realtime clock).

Why a process and not a thread: the solver (CasADi function calls, quadprog, IPOPT) holds the GIL for
milliseconds at a time, so an MPC *thread* in the control process delayed the 30 Hz CBF step by up to
64 ms (measured in a realtime three-static run: CBF max 64 ms, 3 robot watchdog trips). In a separate
process a slow or stuck solve can never delay the CBF; the control process only exchanges two small
pickled dataclasses (MpcRequest in, MpcOutcome out) over a pipe.

Two runners with one interface (``submit``, ``poll``, ``close``): :class:`MpcRunner` solves in the
caller's thread (lockstep and ``sightline rerun``: deterministic), :class:`MpcProcessRunner` in a spawned
worker (realtime): ``submit`` never blocks; a request not yet started is superseded by a newer one
(latest wins); ``poll`` returns the newest result not returned before, or None. If the worker dies,
``poll`` keeps returning None (the core then holds/decays its last nominal and flags it) and ``alive``
turns False.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import time
from dataclasses import dataclass

import numpy as np

from common.scenario import Scenario

log = logging.getLogger("sightline.control.mpc")


@dataclass(frozen=True)
class MpcRequest:
    """The MPC problem data of one 10 Hz step (the latest estimate)."""

    t: float  # time of the estimate [s]
    target_eta: np.ndarray  # (4,3) eta_bar [px, px, m]
    target_w: np.ndarray  # (4,3) estimated point velocity [m/s]
    occluders: dict  # {id: ((4,3) eta_bar, (4,3) w)}
    desired: np.ndarray  # (4,2) [px]


@dataclass(frozen=True)
class MpcOutcome:
    """The part of an MpcResult the core uses (plain data, safe to hand across threads)."""

    t: float  # time of the estimate it was solved from [s]
    v0: np.ndarray  # V(0|k) (6,) [m/s, rad/s]
    success: bool
    fallback: bool
    status: str
    iterations: int
    solve_time_s: float  # wall time of the whole solve call [s]
    error: str = ""  # exception text if the solver raised (v0 is then zero)


def build_mpc(scenario: Scenario, deterministic: bool = True):
    """Mpc (19) from the scenario's MPC spec and d_min.

    ``deterministic``: no wall-clock time budget (a solve is never declared "late" because the machine
    was busy), so lockstep runs and ``sightline rerun`` give the same commands for the same frames.
    """
    from control_host.mpc.options import MpcParams
    from control_host.mpc.solver import Mpc

    ctl = scenario.control
    # every wall-clock cap of the solver, whatever the mpc module calls it (time_budget_s, sqp_time_cap_s)
    caps = [f.name for f in dataclasses.fields(MpcParams) if f.name.endswith(("time_budget_s", "time_cap_s"))]
    overrides = dict.fromkeys(caps, 10.0) if deterministic else {}
    return Mpc(MpcParams.from_spec(ctl.mpc, ctl.d_min_px, **overrides), scenario.intrinsics)


class MpcRunner:
    """Runs the MPC synchronously, in the caller's thread (lockstep, ``sightline rerun``: deterministic).

    ``submit`` solves at once; ``poll`` returns that result once. The same interface as
    :class:`MpcProcessRunner`, which the core uses in realtime.
    """

    def __init__(self, mpc):
        self.mpc = mpc
        self._result: MpcOutcome | None = None

    def solve(self, req: MpcRequest) -> MpcOutcome:
        t0 = time.perf_counter()
        try:
            r = self.mpc.solve(req.target_eta, req.target_w, req.occluders, req.desired)
        except Exception as exc:  # a solver crash must never take the control loop down
            return MpcOutcome(
                req.t, np.zeros(6), False, True, "error", 0, time.perf_counter() - t0, repr(exc)
            )
        return MpcOutcome(
            req.t,
            np.asarray(r.v0, dtype=float).copy(),
            bool(r.success),
            bool(r.fallback),
            str(r.status),
            int(r.iterations),
            time.perf_counter() - t0,
        )

    def submit(self, req: MpcRequest) -> None:
        self._result = self.solve(req)

    def poll(self) -> MpcOutcome | None:
        """The newest result not returned before, or None."""
        out, self._result = self._result, None
        return out

    def close(self) -> None:
        pass


def _worker(scenario: Scenario, conn) -> None:
    """Child process: build the MPC once, then answer requests until None or EOF (parent gone)."""

    runner = MpcRunner(build_mpc(scenario, deterministic=False))
    if hasattr(runner.mpc, "prebuild"):
        runner.mpc.prebuild()
    conn.send("ready")
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            return
        if req is None:
            return
        conn.send(runner.solve(req))


class MpcProcessRunner:
    """Runs the MPC in a spawned child process; same submit/poll/close interface as MpcRunner."""

    def __init__(self, scenario: Scenario):
        ctx = mp.get_context("spawn")  # never fork a process that has Zenoh threads running
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_worker, args=(scenario, child), name="sightline-mpc", daemon=True)
        self._proc.start()
        child.close()
        self._ready = False
        self._busy = False
        self._pending = None
        self._result = None

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def wait_ready(self, timeout_s: float = 300.0) -> bool:
        """Block until the worker has built its problems (or died / timed out)."""
        deadline = time.monotonic() + timeout_s
        while not self._ready and time.monotonic() < deadline and self._proc.is_alive():
            if self._conn.poll(0.1):
                self._receive()
        return self._ready

    def _receive(self) -> None:
        try:
            msg = self._conn.recv()
        except (EOFError, OSError):
            return
        if msg == "ready":
            self._ready = True
            return
        self._result = msg
        self._busy = False

    def _drain(self) -> None:
        try:
            while self._conn.poll(0):
                self._receive()
            if not self._busy and self._pending is not None and self._ready:
                req, self._pending = self._pending, None
                self._conn.send(req)
                self._busy = True
        except (EOFError, OSError, BrokenPipeError):
            pass  # worker gone: poll() returns None from now on

    def submit(self, req) -> None:
        self._pending = req  # latest wins
        self._drain()

    def poll(self):
        self._drain()
        out, self._result = self._result, None
        return out

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (EOFError, OSError, BrokenPipeError):
            pass
        self._proc.join(timeout=3.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=2.0)
        self._conn.close()
