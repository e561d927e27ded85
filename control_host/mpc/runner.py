"""The MPC in its own process (realtime clock).

Why a process and not a thread: the solver (CasADi function calls, quadprog, IPOPT) holds the GIL for
milliseconds at a time, so an MPC *thread* in the control process delayed the 30 Hz CBF step by up to
64 ms (measured in a realtime three-static run: CBF max 64 ms, 3 robot watchdog trips). In a separate
process a slow or stuck solve can never delay the CBF; the control process only exchanges two small
pickled dataclasses (MpcRequest in, MpcOutcome out) over a pipe.

Semantics match the threaded runner: ``submit`` never blocks; a request not yet started is superseded by
a newer one (latest wins); ``poll`` returns the newest result not returned before, or None. If the worker
dies, ``poll`` keeps returning None (the core then holds/decays its last nominal and flags it) and
``alive`` turns False.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time

from common.scenario import Scenario

log = logging.getLogger("sightline.control.mpc")


def _worker(scenario: Scenario, conn) -> None:
    """Child process: build the MPC once, then answer requests until None or EOF (parent gone)."""
    from control_host.core import MpcRunner, build_mpc

    runner = MpcRunner(build_mpc(scenario, deterministic=False), threaded=False)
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

    threaded = True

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
